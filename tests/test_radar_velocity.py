"""The radar Doppler velocity read-out (`lirafusion/model/radar_velocity.py`) on hand-made boxes and returns:
a radial mover, a mover against its predicted heading (turned), side-on, no return and old-sweep-only boxes
(kept), equality with the diagnosis's per-box loop on many boxes and returns, the typed wrappers; and the
`--radar-velocity` flag of `eval` and `detect` (validation, messages, JSON)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

from commands import main
from lirafusion.config import FusionMode, preset
from lirafusion.data.frame import Boxes
from lirafusion.data.schema import RADAR
from lirafusion.model import radar_velocity as rv
from lirafusion.model.radar_velocity import (
    DOPPLER_FLIP_MPS, DOPPLER_MARGIN_M, DOPPLER_MAX_DT_S, DOPPLER_MIN_COS, RadarVelocity, ReadoutCount,
    doppler_readout, read_out_boxes, read_out_predictions,
)

pytestmark = pytest.mark.usefixtures("one_thread")

CAR_LWH = [4.5, 1.9, 1.6]


def _loop_readout(center, lwh, yaw, velocity, radar_xy, radar_v, radar_dt):
    """The diagnosis's per-box loop (`lirafusion/eval/velocity_errors.py` before the library took it over),
    with the library's constants: the reference the vectorised read-out must equal."""
    out = np.array(velocity, np.float64, copy=True).reshape(-1, 2)
    decided = np.zeros(len(out), bool)
    new = radar_dt <= DOPPLER_MAX_DT_S
    rxy, rvel = radar_xy[new].astype(np.float64), radar_v[new].astype(np.float64)
    if not len(rxy) or not len(out):
        return out, decided
    rng = np.linalg.norm(rxy, axis=1)
    radial = (rvel * rxy).sum(1) / np.maximum(rng, 1e-6)
    for i in range(len(out)):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        d = rxy - center[i, :2]
        inside = ((np.abs(d[:, 0] * c + d[:, 1] * s) <= lwh[i, 0] / 2 + DOPPLER_MARGIN_M)
                  & (np.abs(-d[:, 0] * s + d[:, 1] * c) <= lwh[i, 1] / 2 + DOPPLER_MARGIN_M))
        if not inside.any():
            continue
        u = center[i, :2] / max(float(np.linalg.norm(center[i, :2])), 1e-6)
        hu = c * u[0] + s * u[1]
        if abs(hu) < DOPPLER_MIN_COS:
            continue
        out[i] = float(np.median(radial[inside])) / hu * np.array([c, s])
        decided[i] = True
    return out, decided


def _one(center_xy, yaw, returns_xy, returns_v, dt=0.0, model_v=(0.3, 0.0)):
    """The read-out of one car box from a few returns (all of the same age `dt`)."""
    center = np.array([[*center_xy, 0.0]])
    n = len(returns_xy)
    return doppler_readout(center, np.array([CAR_LWH]), np.array([yaw]), np.array([model_v]),
                           np.asarray(returns_xy, float).reshape(n, 2), np.asarray(returns_v, float).reshape(n, 2),
                           np.full(n, dt))


def test_radial_mover_gets_the_doppler_speed_along_its_heading():
    # A car 10 m ahead on +x, heading +x, moving away at 6 m/s: its returns' compensated velocity is radial.
    r = _one((10.0, 0.0), 0.0, [[9.0, 0.3], [11.0, -0.4], [10.2, 0.1]], [[6.0, 0.0]] * 3)
    # Returns 0.1-0.4 m off the axis see 6 cos(< 2.3 deg): the median one, 6 cos(0.6 deg).
    np.testing.assert_allclose(r.velocity[0], [6.0, 0.0], atol=0.01)
    assert r.decided.tolist() == [True] and r.flipped.tolist() == [False] and r.yaw[0] == 0.0
    assert r.count() == ReadoutCount(1, 1, 0)


def test_second_sweep_counts_and_an_older_one_does_not():
    new = _one((10.0, 0.0), 0.0, [[10.0, 0.0]], [[6.0, 0.0]], dt=0.077)  # the second sweep at 13 Hz
    np.testing.assert_allclose(new.velocity[0], [6.0, 0.0])
    old = _one((10.0, 0.0), 0.0, [[10.0, 0.0]], [[6.0, 0.0]], dt=0.154)  # the third: where the car was
    np.testing.assert_array_equal(old.velocity[0], [0.3, 0.0])
    assert not old.decided[0] and DOPPLER_MAX_DT_S < 0.146


def test_mover_against_its_heading_has_the_heading_turned():
    # The same receding car predicted facing the ego (yaw pi): the radar says it moves backwards.
    r = _one((10.0, 0.0), np.pi, [[10.0, 0.0]], [[6.0, 0.0]])
    np.testing.assert_allclose(r.velocity[0], [6.0, 0.0], atol=1e-9)  # the world velocity, either way
    assert r.decided[0] and r.flipped[0]
    np.testing.assert_allclose(r.yaw[0], 0.0, atol=1e-12)
    # An approaching car predicted receding: turned to face the ego, yaw kept in [-pi, pi).
    r = _one((10.0, 0.0), 0.0, [[10.0, 0.0]], [[-6.0, 0.0]])
    np.testing.assert_allclose(r.velocity[0], [-6.0, 0.0])
    assert r.flipped[0] and -np.pi <= r.yaw[0] < np.pi
    np.testing.assert_allclose(abs(r.yaw[0]), np.pi)


def test_slow_backwards_reading_keeps_the_heading():
    slow = -0.5 * DOPPLER_FLIP_MPS  # below the flip threshold: a still object's Doppler noise
    r = _one((10.0, 0.0), 0.0, [[10.0, 0.0]], [[slow, 0.0]])
    np.testing.assert_allclose(r.velocity[0], [slow, 0.0])
    assert r.decided[0] and not r.flipped[0] and r.yaw[0] == 0.0


def test_side_on_and_return_less_boxes_keep_the_model():
    # Heading +x at (0, 12): the line of sight is +y, perpendicular (cos 0 < DOPPLER_MIN_COS).
    side = _one((0.0, 12.0), 0.0, [[0.5, 12.0]], [[0.0, 3.0]], model_v=(2.0, 0.0))
    np.testing.assert_array_equal(side.velocity[0], [2.0, 0.0])
    assert not side.decided[0] and not side.flipped[0]
    # A return 1.5 m beyond the box's end (2.25 + margin 1 m): not the box's.
    far = _one((10.0, 0.0), 0.0, [[10.0 + 2.25 + DOPPLER_MARGIN_M + 0.5, 0.0]], [[6.0, 0.0]], model_v=(2.0, 0.0))
    np.testing.assert_array_equal(far.velocity[0], [2.0, 0.0])
    none = _one((10.0, 0.0), 0.0, np.zeros((0, 2)), np.zeros((0, 2)), model_v=(2.0, 0.0))
    assert not none.decided.any() and none.velocity.tolist() == [[2.0, 0.0]]


def test_even_count_takes_the_mean_of_the_two_middle_returns():
    r = _one((10.0, 0.0), 0.0, [[10.0, 0.0]] * 4, [[1.0, 0.0], [2.0, 0.0], [4.0, 0.0], [40.0, 0.0]])
    np.testing.assert_allclose(r.velocity[0], [3.0, 0.0])  # median of 1, 2, 4, 40


@pytest.mark.parametrize("block", [1 << 20, 997])  # one block, and many (the boxes split across blocks)
def test_many_boxes_and_returns_equal_the_per_box_loop(block, monkeypatch):
    monkeypatch.setattr(rv, "_BLOCK_ELEMENTS", block)
    rng = np.random.default_rng(0)
    n, m = 300, 2000
    center = np.c_[rng.uniform(-50, 50, (n, 2)), np.zeros(n)]
    lwh = np.c_[rng.uniform(0.5, 12, n), rng.uniform(0.5, 3, n), np.ones(n)]
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.normal(0, 3, (n, 2))
    # Half the returns on boxes (so most boxes have several), half clutter; four sweep ages.
    on = rng.integers(0, n, m // 2)
    rxy = np.r_[center[on, :2] + rng.normal(0, 1.5, (m // 2, 2)), rng.uniform(-50, 50, (m - m // 2, 2))]
    rvel = rng.normal(0, 5, (m, 2))
    rdt = rng.choice([0.0, 0.077, 0.154, 0.231], m)
    want_v, want_dec = _loop_readout(center, lwh, yaw, vel, rxy, rvel, rdt)
    got = doppler_readout(center, lwh, yaw, vel, rxy, rvel, rdt)
    assert 50 < want_dec.sum() < n  # the case exercises decided and kept boxes both
    np.testing.assert_array_equal(got.decided, want_dec)
    np.testing.assert_array_equal(got.velocity, want_v)  # bit-equal: the same float operations
    back = want_dec & ((want_v * np.c_[np.cos(yaw), np.sin(yaw)]).sum(1) < -DOPPLER_FLIP_MPS)
    np.testing.assert_array_equal(got.flipped, back)
    np.testing.assert_allclose(np.cos(got.yaw), np.where(back, -np.cos(yaw), np.cos(yaw)), atol=1e-12)


def test_the_diagnostic_reads_the_library():
    from lirafusion.eval.velocity_errors import doppler_velocity

    rng = np.random.default_rng(1)
    center = np.c_[rng.uniform(5, 20, (20, 2)), np.zeros(20)]
    args = (center, np.tile(CAR_LWH, (20, 1)), rng.uniform(-3, 3, 20), rng.normal(0, 1, (20, 2)),
            center[:, :2] + rng.normal(0, 0.5, (20, 2)), rng.normal(0, 4, (20, 2)), np.zeros(20))
    v, dec = doppler_velocity(*args)
    r = doppler_readout(*args)
    np.testing.assert_array_equal(v, r.velocity)
    np.testing.assert_array_equal(dec, r.decided)


def _radar_rows(xy, v, dt) -> np.ndarray:
    pts = np.zeros((len(xy), len(RADAR.columns)), np.float32)
    pts[:, RADAR.indices("x", "y")] = xy
    pts[:, RADAR.indices("vx_comp", "vy_comp")] = v
    pts[:, RADAR.index("dt")] = dt
    return pts


def test_typed_boxes_keep_everything_but_velocity_and_heading():
    boxes = Boxes([[10.0, 0.0, 0.5], [0.0, 12.0, 0.5]], [CAR_LWH, CAR_LWH], [np.pi, 0.0], [[1.0, 0.0], [2.0, 0.0]],
                  [0, 0], [0.9, 0.4])
    before = boxes.copy()
    radar = _radar_rows([[10.0, 0.0], [0.0, 12.0]], [[6.0, 0.0], [0.0, 3.0]], [0.0, 0.0])
    out, r = read_out_boxes(boxes, radar)
    np.testing.assert_array_equal(boxes.velocity, before.velocity)  # the input is not changed
    np.testing.assert_allclose(out.velocity, [[6.0, 0.0], [2.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(out.yaw, [0.0, 0.0], atol=1e-12)
    for name in ("center", "lwh", "labels", "scores"):
        np.testing.assert_array_equal(getattr(out, name), getattr(before, name))
    assert r.count() == ReadoutCount(2, 1, 1)
    with pytest.raises(ValueError, match="radar points for the Doppler read-out"):
        read_out_boxes(boxes, np.zeros((2, 5), np.float32))


def test_predictions_over_frames_sum_their_counts():
    from test_model_detector import make_frame

    f0, f1 = make_frame(0), make_frame(1)
    boxes = f0.gt.boxes.copy()
    preds = {f0.sample_token: boxes, f1.sample_token: f1.gt.boxes.copy()}
    out, total = read_out_predictions([f0, f1], preds)
    assert set(out) == set(preds)
    assert total.boxes == len(boxes) + len(f1.gt.boxes)
    assert total == read_out_boxes(boxes, f0.radar)[1].count() + read_out_boxes(f1.gt.boxes, f1.radar)[1].count()


def test_flag_choices_are_the_enum_values():
    from commands import detect as detect_cmd
    from commands import eval as eval_cmd

    values = tuple(m.value for m in RadarVelocity)
    assert eval_cmd.RADAR_VELOCITY_CHOICES == values == detect_cmd.RADAR_VELOCITY_CHOICES


@pytest.mark.parametrize("argv, expect", [
    (["--results", "r.json", "--dataroot", "."], "--radar-velocity doppler goes with --checkpoint"),
    (["--checkpoint", "c", "--radar", "off"], "--radar-velocity doppler reads the radar returns: it cannot go with --radar off"),
])
def test_eval_refuses_a_read_out_it_cannot_run(argv, expect, caplog):
    with caplog.at_level(logging.ERROR):
        assert main(["eval", *argv, "--radar-velocity", "doppler"]) == 2
    assert expect in caplog.text


def test_flag_refuses_an_unknown_source(capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", "--checkpoint", "c", "--radar-velocity", "radar"])
    assert e.value.code == 2 and "invalid choice: 'radar'" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny dataset and an untrained tiny full-fusion checkpoint (its boxes sit at the score prior)."""
    from drive_factory import write_tiny_dataset
    from test_model_detector import make_frame

    from lirafusion.data.pointfiles import write_lidar_bin
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector

    d = tmp_path_factory.mktemp("readout")
    dataroot, drive = write_tiny_dataset(d / "data", n_scenes=2, n_keyframes=2, scene_names=["scene-0061", "scene-0103"])
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.FULL)
    save_checkpoint(d / "ckpt" / "model", build_detector(cfg), cfg)
    write_lidar_bin(d / "lidar.pcd.bin", make_frame(0).lidar)
    return d, dataroot, drive.version


def test_eval_applies_the_read_out_and_does_not_compare_it(tiny, capsys):
    from lirafusion.eval.validation import ValidationResult

    d, dataroot, version = tiny
    base = ["eval", "--checkpoint", str(d / "ckpt"), "--dataroot", str(dataroot), "--version", version]
    assert main([*base, "--output", str(d / "model.json")]) == 0
    plain = json.loads((d / "model.json").read_text())
    assert plain["radar_velocity"] == "model" and "radar_readout" not in plain
    m = plain["overall"]
    ValidationResult(m["mean_ap"], m["nd_score"], m, threads=1).write(d / "ckpt" / "val_metrics.json")
    capsys.readouterr()
    assert main([*base, "--radar-velocity", "doppler", "--output", str(d / "doppler.json")]) == 0
    text = capsys.readouterr().out
    got = json.loads((d / "doppler.json").read_text())
    assert "Radar Doppler velocity read-out applied (post-process, not the model's output" in text
    assert f"{got['radar_readout']['decided']} of {got['radar_readout']['boxes']} boxes" in text
    assert got["radar_readout"]["boxes"] > 0 and got["not_compared_to_committed"] == "read-out on"
    assert "not compared: read-out on" in text and "difference_to_committed" not in got
    assert got["overall"]["mean_ap"] == plain["overall"]["mean_ap"]  # boxes and scores are kept


def test_detect_writes_where_each_velocity_came_from(tiny, tmp_path, caplog):
    from test_detect_cli import _radar_file

    d, _, _ = tiny
    front = _radar_file(tmp_path / "front.pcd", [[10.0, 0.0, 0.5], [20.0, 3.0, 0.5]])
    argv = ["detect", "--lidar", str(d / "lidar.pcd.bin"), "--radar", f"RADAR_FRONT={front}",
            "--checkpoint", str(d / "ckpt"), "--precision", "fp32"]
    assert main([*argv, "--out", str(tmp_path / "model.json")]) == 0
    with caplog.at_level(logging.INFO):
        assert main([*argv, "--radar-velocity", "doppler", "--out", str(tmp_path / "doppler.json")]) == 0
    plain = json.loads((tmp_path / "model.json").read_text())
    rows = json.loads((tmp_path / "doppler.json").read_text())
    assert rows and all("velocity_source" not in r for r in plain)
    assert {r["velocity_source"] for r in rows} <= {"radar_doppler", "model"}
    assert all(isinstance(r["heading_turned_by_radar"], bool) for r in rows)
    assert "radar Doppler velocity read-out applied (post-process, not in the paper)" in caplog.text
    # The boxes the radar did not decide keep the model's velocity and heading.
    kept = [r for r in rows if r["velocity_source"] == "model"]
    by_center = {tuple(r["center"]): r for r in plain}
    for r in kept:
        assert r["velocity"] == by_center[tuple(r["center"])]["velocity"] and r["yaw"] == by_center[tuple(r["center"])]["yaw"]


def test_detect_refuses_the_read_out_without_radar_files(tiny, caplog):
    d, _, _ = tiny
    with caplog.at_level(logging.ERROR):
        rc = main(["detect", "--lidar", str(d / "lidar.pcd.bin"), "--checkpoint", str(d / "ckpt"),
                   "--radar-velocity", "doppler"])
    assert rc == 2 and "--radar-velocity doppler reads the radar returns: give --radar CHANNEL=FILE" in caplog.text
