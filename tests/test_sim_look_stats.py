"""The look's statistics (docs/design.md §6, "The look, measured"): the heuristic segmentation on
point sets whose answer is known, the JSON's keys on the real fixture and on a tiny simulated
keyframe, and the files the CLI writes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lirafusion.sim.look import save_look_stats
from lirafusion.sim.look_stats import (
    FRAME_KEYS,
    HeuristicClass,
    SegmentParams,
    fit_ground_plane,
    frame_stats,
    look_stats,
    real_points,
    scan_line_jitter,
    segment,
    simulate_keyframe,
    stats_markdown,
    surface_density,
)

SENSOR_HEIGHT = 1.8  # the LiDAR sits ~1.8 m above the road, as in the real fixture


def _ground(rng: np.random.Generator, n: int = 15000, r_max: float = 40.0, slope: float = 0.0) -> np.ndarray:
    """Points on a road plane around the sensor, 3..r_max m away, thinning as 1/r^2 like a spinning
    LiDAR's rings (~9 per m^2 at 10 m), 2 cm noise (the HDL-32E's)."""
    r = np.exp(rng.uniform(np.log(3.0), np.log(r_max), n))
    a = rng.uniform(-np.pi, np.pi, n)
    x, y = r * np.cos(a), r * np.sin(a)
    return np.c_[x, y, -SENSOR_HEIGHT + slope * x + rng.normal(0, 0.02, n)]


def _wall(rng: np.random.Generator, x0: float = 10.0, per_m2: float = 100.0) -> np.ndarray:
    """A 10 m wide, 6 m tall vertical wall at x = x0, uniformly random at `per_m2` points per m^2
    (random, not a grid: a lattice puts points exactly on the counting circle)."""
    n = round(per_m2 * 60.0)
    return np.c_[x0 + rng.normal(0, 0.01, n), rng.uniform(-5.0, 5.0, n), rng.uniform(-SENSOR_HEIGHT, 4.2, n)]


def _blob(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """A crown-like volume of random points 3 x 3 x 4 m, from 1 m to 5 m above the road."""
    lo = np.array([-14.5, 8.5, -SENSOR_HEIGHT + 1.0])
    return lo + rng.random((n, 3)) * np.array([3.0, 3.0, 4.0])


@pytest.mark.parametrize("slope", [0.0, 0.03])
def test_a_plane_is_ground(slope: float) -> None:
    pts = _ground(np.random.default_rng(0), slope=slope)
    seg = segment(pts)
    assert (seg.labels == HeuristicClass.GROUND).mean() > 0.99
    plane = fit_ground_plane(pts)
    assert abs(plane[2]) > 0.99 and abs(-plane[3] / plane[2] + SENSOR_HEIGHT) < 0.05


def test_points_close_to_the_sensor_are_near() -> None:
    rng = np.random.default_rng(1)
    near = np.c_[rng.uniform(-1.5, 1.5, (200, 2)), rng.uniform(-1.0, 0.0, 200)]
    seg = segment(np.vstack([_ground(rng), near]))
    assert (seg.labels[-200:] == HeuristicClass.NEAR).all()


def test_a_vertical_wall_is_planar_vertical_with_its_density() -> None:
    rng = np.random.default_rng(2)
    wall = _wall(rng)
    pts = np.vstack([_ground(rng), wall])
    seg = segment(pts)
    w = seg.labels[-len(wall):]
    upper = wall[:, 2] > -SENSOR_HEIGHT + 0.5  # the bottom rows are within the ground tolerance
    assert (w[upper] == HeuristicClass.PLANAR_VERTICAL).mean() > 0.95
    assert (seg.labels[:-len(wall)] == HeuristicClass.GROUND).mean() > 0.98
    dens = surface_density(pts, seg.labels == HeuristicClass.PLANAR_VERTICAL)
    interior = (np.abs(wall[:, 1]) < 4.0) & (wall[:, 2] > -0.8) & (wall[:, 2] < 3.2)
    assert np.nanmedian(dens[-len(wall):][interior]) == pytest.approx(100.0, rel=0.06)


def test_the_density_estimate_scales_with_the_grid() -> None:
    wall = _wall(np.random.default_rng(3), per_m2=25.0)
    dens = surface_density(wall, np.ones(len(wall), bool))
    interior = (np.abs(wall[:, 1]) < 4.0) & (wall[:, 2] > -0.8) & (wall[:, 2] < 3.2)
    assert np.median(dens[interior]) == pytest.approx(25.0, rel=0.12)


def test_a_random_blob_is_scattered() -> None:
    rng = np.random.default_rng(4)
    blob = _blob(rng)
    seg = segment(np.vstack([_ground(rng), blob]))
    assert (seg.labels[-len(blob):] == HeuristicClass.SCATTERED).mean() > 0.9


def test_scan_line_jitter_is_small_on_a_wall_and_large_in_a_blob() -> None:
    rng = np.random.default_rng(7)
    wall, blob = _wall(rng), _blob(rng)
    assert np.nanmedian(scan_line_jitter(wall)) < 0.05
    assert np.nanmedian(scan_line_jitter(blob)) > 0.3


def test_a_crown_without_a_trunk_is_still_a_tall_column() -> None:
    rng = np.random.default_rng(8)
    # 2 m thick, from 3 m to 5 m above the road, nothing below: its own span is under 2.5 m
    crown = np.array([-14.5, 8.5, -SENSOR_HEIGHT + 3.0]) + rng.random((2000, 3)) * np.array([3.0, 3.0, 2.0])
    seg = segment(np.vstack([_ground(rng), crown]))
    assert (seg.labels[-len(crown):] == HeuristicClass.SCATTERED).mean() > 0.9


def test_a_low_box_is_a_low_object_not_a_column() -> None:
    rng = np.random.default_rng(5)
    car = np.c_[rng.uniform(8, 12, 1500), rng.uniform(-1, 1, 1500), rng.uniform(-1.5, -0.3, 1500)]
    seg = segment(np.vstack([_ground(rng), car]))
    assert (seg.labels[-len(car):] == HeuristicClass.LOW_OBJECT).mean() > 0.95


def _synthetic_frame() -> np.ndarray:
    rng = np.random.default_rng(6)
    xyz = np.vstack([_ground(rng), _wall(rng), _blob(rng)])
    return np.c_[xyz, rng.integers(0, 60, len(xyz)), rng.integers(0, 32, len(xyz))].astype(np.float32)


def test_frame_stats_has_every_key_and_says_what_it_cannot_know() -> None:
    st = frame_stats(_synthetic_frame(), "synthetic")
    assert set(FRAME_KEYS) <= set(st)
    assert st["returns_per_object"].startswith("not available")
    assert st["intensity_by_material"].startswith("not available")
    assert st["density_per_m2_heuristic"]["planar_vertical"]["10m"]["n_points"] > 1000
    json.dumps(st)  # plain JSON types only


def test_the_real_fixture_stats() -> None:
    real = real_points()
    st = frame_stats(real, "real")
    assert st["point_count"]["all"] == 34688
    assert st["returned_ray_share"] < 1.0  # the no-echo rays near the sensor are not returns
    assert sum(st["heuristic_class_share"].values()) == pytest.approx(1.0, abs=1e-3)
    assert abs(st["ground_plane"]["height_m"] + 1.8) < 0.2
    assert {"ground", "planar_vertical", "scattered"} <= set(st["intensity_by_heuristic_class"])


def test_a_tiny_simulated_keyframe(tmp_path) -> None:
    kf = simulate_keyframe("scene-0061", False, (0, 61), seconds=0.5, location="singapore-onenorth", keep_scene=True)
    assert kf.material is not None and kf.source is not None, kf.truth_note
    assert len(kf.material) == len(kf.source) == len(kf.points) > 10000
    stats = look_stats({"sim_clear": kf}, real_points(), SegmentParams(), command="the command")
    for f in stats["frames"].values():
        assert set(FRAME_KEYS) <= set(f)
    sim = stats["frames"]["sim_clear"]
    assert isinstance(sim["returns_per_object"], dict) and isinstance(sim["heuristic_vs_material"], dict)
    assert "asphalt" in sim["intensity_by_material"]
    assert sim["intensity_by_truth_group"]["facade"]["n"] > 0
    table = stats_markdown(stats)
    assert table.count("\n") > 30 and "not available (no boxes)" in table
    paths = save_look_stats(tmp_path, seconds=0.5, sims={"sim_clear": kf}, command="the command")
    assert {p.name for p in paths} == {"look_stats.json", "README.md", "sim_vs_real_bev.png",
                                       "sim_vs_real_histograms.png"}
    assert json.loads((tmp_path / "look_stats.json").read_text())["command"] == "the command"
    assert "the command" in (tmp_path / "README.md").read_text()
