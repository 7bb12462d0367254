"""Bird's-eye pictures of a keyframe: LiDAR by intensity, radar with compensated-velocity arrows and
the annotated boxes, all in the LIDAR_TOP frame; the same renderer draws a real nuScenes sweep so
the two can be compared by eye. `save_all` adds the measured comparison (docs/design.md §6, "The
look, measured"): a simulated keyframe and the real fixture side by side at one scale, histograms,
look_stats.json and a README table, all from lirafusion.sim.look_stats."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure  # not pyplot: no global figure state, no GUI backend

from lirafusion.data.drive import Scene
from lirafusion.data.pointfiles import RadarFilter
from lirafusion.data.schema import LIDAR_FILE
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.geometry import bev_corners, invert_transform, quaternion_yaw, transform_matrix
from lirafusion.sim.datasets import preset_config, scene_seed
from lirafusion.sim.look_stats import (
    BEAM_SPACING_RAD,
    CLASS_NAMES,
    INTENSITY_HIST_EDGES,
    RANGE_HIST_EDGES,
    REAL_ATTRIBUTION,
    TRUTH_GROUPS,
    HeuristicClass,
    SegmentParams,
    SimKeyframe,
    look_stats,
    real_points,
    segment,
    simulate_keyframe,
    stats_markdown,
)
from lirafusion.sim.materials import Material

BEV_EXTENT_M = 60.0  # half width of the picture
FIGURE_INCHES = 9.0
DPI = 110


def keyframe_in_lidar_frame(scene: Scene, keyframe: int) -> dict:
    """The keyframe's LiDAR, radar (all five, filtered flags marked) and boxes in its LIDAR_TOP frame."""
    sensors = {s.channel: s for s in scene.sensors}
    lid = next(s for s in scene.sweeps if s.channel == LIDAR_CHANNEL and s.keyframe == keyframe)
    l_mount = sensors[LIDAR_CHANNEL].mount
    lidar_to_global = transform_matrix(lid.ego_pose.translation, lid.ego_pose.rotation) @ transform_matrix(
        l_mount.translation, l_mount.rotation)
    g2l = invert_transform(lidar_to_global)
    radar_xy, radar_v, radar_ok = [], [], []
    flt = RadarFilter()
    for ch in RADAR_CHANNELS:
        sw = next((s for s in scene.sweeps if s.channel == ch and s.keyframe == keyframe), None)
        if sw is None or not len(sw.points):
            continue
        m = sensors[ch].mount
        s2g = transform_matrix(sw.ego_pose.translation, sw.ego_pose.rotation) @ transform_matrix(m.translation, m.rotation)
        tf = g2l @ s2g
        p = sw.points
        xyz = np.stack([p["x"], p["y"], p["z"]], axis=1).astype(np.float64)
        radar_xy.append((xyz @ tf[:3, :3].T + tf[:3, 3])[:, :2])
        v = np.stack([p["vx_comp"], p["vy_comp"], np.zeros(len(p))], axis=1) @ tf[:3, :3].T
        radar_v.append(v[:, :2])
        radar_ok.append(flt.mask(p))
    boxes = []
    for a in scene.annotations[keyframe]:
        c = g2l[:3, :3] @ a.translation + g2l[:3, 3]
        yaw = float(quaternion_yaw(a.rotation)) + float(np.arctan2(g2l[1, 0], g2l[0, 0]))
        boxes.append((c, np.array([a.size[1], a.size[0], a.size[2]]), yaw, a.category))
    cat = (lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape))
    return {
        "lidar": np.asarray(lid.points), "radar_xy": cat(radar_xy, (0, 2)), "radar_v": cat(radar_v, (0, 2)),
        "radar_ok": cat(radar_ok, (0,)).astype(bool), "boxes": boxes,
    }


def render_bev(lidar: np.ndarray, out: str | Path, title: str, radar_xy: np.ndarray | None = None,
               radar_v: np.ndarray | None = None, radar_ok: np.ndarray | None = None, boxes: list | None = None,
               extent: float = BEV_EXTENT_M) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(FIGURE_INCHES, FIGURE_INCHES), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_facecolor("black")
    x, y = LIDAR_FILE.col(lidar, "x"), LIDAR_FILE.col(lidar, "y")
    inten = LIDAR_FILE.col(lidar, "intensity")
    sel = (np.abs(x) < extent) & (np.abs(y) < extent)
    sc = ax.scatter(x[sel], y[sel], c=np.clip(inten[sel], 0, 100), cmap="viridis", s=1.2, vmin=0, vmax=60, linewidths=0)
    fig.colorbar(sc, ax=ax, fraction=0.03, pad=0.01, label="LiDAR intensity (0-60 shown)")
    if boxes:
        for c, lwh, yaw, cat in boxes:
            corners = bev_corners(c[None], lwh[None], np.array([yaw]))[0]
            poly = np.vstack([corners, corners[:1]])
            color = "tab:orange" if cat.startswith("vehicle") else "tab:pink" if cat.startswith("human") else "white"
            ax.plot(poly[:, 0], poly[:, 1], color=color, lw=0.8)
            ax.plot(corners[:2, 0], corners[:2, 1], color="red", lw=1.2)  # front edge
    if radar_xy is not None and len(radar_xy):
        ok = radar_ok if radar_ok is not None else np.ones(len(radar_xy), bool)
        ax.scatter(radar_xy[~ok, 0], radar_xy[~ok, 1], s=10, marker="x", c="grey", linewidths=0.8,
                   label="radar, filtered out")
        ax.scatter(radar_xy[ok, 0], radar_xy[ok, 1], s=14, c="red", label="radar, kept by the standard filters")
        if radar_v is not None:
            ax.quiver(radar_xy[ok, 0], radar_xy[ok, 1], radar_v[ok, 0], radar_v[ok, 1], color="red", angles="xy",
                      scale_units="xy", scale=1.0, width=0.0015)
        ax.legend(loc="lower left", fontsize=7, facecolor="grey")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (m, LIDAR_TOP frame)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(out)
    return out


def render_keyframe(scene: Scene, keyframe: int, out: str | Path, title: str | None = None) -> Path:
    k = keyframe_in_lidar_frame(scene, keyframe)
    title = title or f"{scene.name} keyframe {keyframe}: {scene.description}"
    return render_bev(k["lidar"], out, title, k["radar_xy"], k["radar_v"], k["radar_ok"], k["boxes"])


# The simulated scenes of the look: a clear one named like the real fixture's scene, and a rainy one.
LOOK_SCENES: tuple[tuple[str, str], ...] = (("scene-0061", "clear"), ("scene-0103", "rain"))
REGENERATE = "OMP_NUM_THREADS=1 .venv/bin/python -m lirafusion.sim.look --out assets/sim_look"
# Heuristic classes' colours, in HeuristicClass order.
CLASS_COLOURS = ("#6b4f2a", "#e8e8e8", "#3cb44b", "#f58231", "#4363d8", "#555555")


def simulate_look(seed: int = 0, seconds: float = 2.0) -> dict[str, SimKeyframe]:
    """The last keyframe of each LOOK_SCENES scene, with its per-point truth and the whole scene."""
    demo = {e.name: e for e in preset_config("demo").scenes}
    out = {}
    for name, tag in LOOK_SCENES:
        e = demo[name]
        out[f"sim_{tag}"] = simulate_keyframe(e.name, e.rain, scene_seed(seed, e.name), seconds, e.location,
                                              keep_scene=True)
    return out


def save_look(out_dir: str | Path, seed: int = 0, seconds: float = 2.0,
              sims: dict[str, SimKeyframe] | None = None) -> list[Path]:
    """The comparison pictures: a clear and a rainy simulated keyframe, and the real fixture sweep."""
    out_dir = Path(out_dir)
    sims = sims if sims is not None else simulate_look(seed, seconds)
    paths = []
    for key, kf in sims.items():
        scene, k = kf.scene, kf.keyframe
        n = len(next(s for s in scene.sweeps if s.channel == LIDAR_CHANNEL and s.keyframe == k).points)
        tag = key.removeprefix("sim_")
        title = f"simulated {tag}: {scene.name} keyframe {k}, {n} LiDAR points\n{scene.description}"
        paths.append(render_keyframe(scene, k, out_dir / f"{key}_keyframe.png", title))
    pts = real_points()
    paths.append(render_bev(pts, out_dir / "real_fixture_lidar.png",
                            f"real nuScenes LIDAR_TOP sweep (scene-0061 keyframe, {len(pts)} points; "
                            f"data (c) Motional, CC BY-NC-SA 4.0)"))
    return paths


def render_side_by_side(sim: np.ndarray, real: np.ndarray, out: str | Path, sim_title: str,
                        p: SegmentParams = SegmentParams(), extent: float = BEV_EXTENT_M) -> Path:
    """Sim (left) and real (right) at one scale: top by intensity (one colour map), bottom by the
    heuristic class the statistics use."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(15.5, 15.0), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    cmap = ListedColormap(CLASS_COLOURS)
    for col, (pts, title) in enumerate(((sim, sim_title), (real, REAL_ATTRIBUTION))):
        x, y = LIDAR_FILE.col(pts, "x"), LIDAR_FILE.col(pts, "y")
        sel = (np.abs(x) < extent) & (np.abs(y) < extent)
        labels = segment(pts[:, :3], p, LIDAR_FILE.col(pts, "ring").astype(np.int64)).labels
        ax = axes[0, col]
        sc = ax.scatter(x[sel], y[sel], c=np.clip(LIDAR_FILE.col(pts, "intensity")[sel], 0, 100), cmap="viridis",
                        s=0.8, vmin=0, vmax=60, linewidths=0)
        ax.set_title(f"{title}\n{len(pts)} points, by intensity", fontsize=9)
        ax2 = axes[1, col]
        ax2.scatter(x[sel], y[sel], c=labels[sel], cmap=cmap, vmin=-0.5, vmax=len(HeuristicClass) - 0.5, s=0.8,
                    linewidths=0)
        ax2.set_title("by heuristic class (look_stats.segment)", fontsize=9)
        for a in (ax, ax2):
            a.set_facecolor("black")
            a.set_xlim(-extent, extent)
            a.set_ylim(-extent, extent)
            a.set_aspect("equal")
            a.set_xlabel("x (m, LIDAR_TOP frame)")
            a.set_ylabel("y (m)")
    fig.colorbar(sc, ax=list(axes[0]), fraction=0.02, pad=0.01, label="LiDAR intensity (0-60 shown)")
    handles = [axes[1, 0].scatter([], [], s=25, color=CLASS_COLOURS[c], label=CLASS_NAMES[c]) for c in HeuristicClass]
    axes[1, 1].legend(handles=handles, loc="lower left", fontsize=8, facecolor="grey")
    fig.savefig(out)
    return out


def render_histograms(stats: dict, out: str | Path, sim_key: str = "sim_clear") -> Path:
    """Range and per-class intensity histograms, simulated vs real, drawn from the JSON's own counts."""
    out = Path(out)
    sim, real = stats["frames"][sim_key], stats["frames"]["real"]
    fig = Figure(figsize=(15.0, 9.0), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3).ravel()
    centres = 0.5 * (RANGE_HIST_EDGES[:-1] + RANGE_HIST_EDGES[1:])
    for f, style, name in ((sim, "-", "simulated"), (real, "--", "real")):
        c = np.asarray(f["range"]["hist"]["counts"], np.float64)
        axes[0].step(centres, c / max(c.sum(), 1), style, where="mid", label=name)
        axes[1].plot(RANGE_HIST_EDGES[1:], np.cumsum(c) / max(c.sum(), 1), style, label=name)
    axes[0].set_yscale("log")
    axes[0].set_title("horizontal range: share of points per 1 m", fontsize=9)
    axes[1].set_title("horizontal range: cumulative share", fontsize=9)
    for a in axes[:2]:
        a.set_xlabel("horizontal range (m)")
        a.legend(fontsize=8)
    ie = INTENSITY_HIST_EDGES.copy()
    ie[-1] = 110.0  # the 101..255 band drawn as one bar-width
    ic = 0.5 * (ie[:-1] + ie[1:])
    # (heuristic class, the simulator's truth drawn with it: per material or per truth group)
    panels = (("ground", ("asphalt", "concrete")), ("planar_vertical", ("group facade",)),
              ("scattered", ("group vegetation",)), ("low_object", ("vehicle_paint",)))
    for a, (cls, truths) in zip(axes[2:], panels):
        for f, style, name in ((sim, "-", "simulated, heuristic"), (real, "--", "real, heuristic")):
            d = f["intensity_by_heuristic_class"].get(cls)
            if d and d.get("n"):
                h = np.asarray(d["hist"], np.float64)
                a.step(ic, h / h.sum(), style, where="mid", label=f"{name} (n {d['n']})")
        if isinstance(sim["intensity_by_material"], dict):
            for t in truths:
                d = (sim["intensity_by_truth_group"].get(t.removeprefix("group ")) if t.startswith("group ")
                     else sim["intensity_by_material"].get(t))
                if d and d.get("n"):
                    h = np.asarray(d["hist"], np.float64)
                    a.step(ic, h / h.sum(), ":", where="mid", label=f"simulated, true {t} (n {d['n']})")
        a.set_title(f"intensity, {cls} (last bar: 101-255)", fontsize=9)
        a.set_xlabel("intensity")
        a.legend(fontsize=7)
    fig.suptitle(f"{sim['label']} vs {real['label']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    return out


TRUTH_NAMES = {g: [Material(m).name.lower() for m in ms] for g, ms in TRUTH_GROUPS.items()}


def _readme(stats: dict, p: SegmentParams) -> str:
    return f"""# The simulator's look against the real fixture

Regenerate everything in this folder (pictures, `look_stats.json`, this file) from the repository root:

    {stats['command']}

`sim_clear_keyframe.png`, `sim_rain_keyframe.png`, `real_fixture_lidar.png`: each frame alone with
radar and boxes. `sim_vs_real_bev.png`: the simulated clear keyframe and the real sweep at one scale
and colour map, top by intensity, bottom by heuristic class. `sim_vs_real_histograms.png`: range and
per-class intensity histograms. The real sweep is a nuScenes LIDAR_TOP keyframe of scene-0061, data
(c) Motional, CC BY-NC-SA 4.0; the simulated scenes only borrow the names.

## Numbers

Every cell is computed by `lirafusion/sim/look_stats.py` (docs/design.md §6, "The look, measured").
Heuristic classes are the same code on every frame; "true" rows use the simulator's per-point
material (the real sweep has no labels, so they say n/a; the "vegetation" group is every plant
material the simulator has: {', '.join(TRUTH_NAMES['vegetation'])}); per-object rows pool all keyframes of the
simulated scene and use its annotations' `num_lidar_pts` (the real fixture has no boxes).
Range bands: {', '.join(f'{k} = {v[0]:g}-{v[1]:g} m' for k, v in stats['bands_m'].items())}.

{stats_markdown(stats)}
## The heuristic segmentation and its limits

- near: horizontal range < {p.near_m:g} m (the ego car and the housing; its ground ring goes with it).
  The real sweep holds a point for every ray (32 × 1084); its points under 0.3 m are mostly on the
  upward lasers 16-31 (`range_lt_0.3m_rings_16_31` in the JSON): rays that hit nothing.
- ground: RANSAC plane over {p.ransac_range_m[0]:g}-{p.ransac_range_m[1]:g} m, shifted per polar bin by the
  {p.bin_percentile:g}th percentile of heights within {p.bin_window_m:g} m of it (at most
  ±{p.bin_max_offset_m:g} m); ground is < {p.ground_tol_m:g} m above that. Kerbs and sidewalks are
  ground; a hump or ramp steeper than the bins is not; the bottom {p.ground_tol_m:g} m of walls,
  wheels and legs is.
- tall columns: {p.column_cell_m:g} m cells whose non-ground points span > {p.tall_span_m:g} m in z,
  counted from the ground (so a crown over an unseen trunk counts). Buses, trucks, lamp posts and
  cars under trees count; hedges, low walls and façades seen only in their lowest metres (close
  by, where the top lasers stop short) do not: they land in low_object.
- planar vertical / scattered: PCA of the {p.knn} nearest non-ground neighbours (within
  {p.knn_max_m:g} m): surface variation λ3/Σλ < {p.max_surface_variation:g} with |n_z| <
  {p.max_normal_z:g} is planar vertical; ≥ {p.max_surface_variation:g} is scattered if the neighbours'
  median scan-line range jitter (|r_i − (r_i−1 + r_i+1)/2| along the laser's ring) is ≥
  {p.min_scattered_jitter_m:g} m; line-like (linearity > {p.max_linearity:g}), sparse, flat-but-tilted and
  thick-but-smooth neighbourhoods (balconies, corners, railings) are tall_other.
  Vegetation cannot be told from façades without labels: dense hedges and trimmed trees can look
  planar or smooth; open lattices (fences, scaffolding, railings seen through) jitter like leaves;
  bus and truck sides are planar vertical; the jitter test needs the points in firing geometry
  (one sweep, one sensor: merged sweeps or other sensors break it). The precision/recall rows
  measure this on the simulated frame only; for the real frame the split is a proxy, not ground
  truth.
- points/m²: per point, same-class neighbours within ρ = max({p.density_min_radius_m:g} m,
  {p.density_lines:g} scan-line spacings at its range) over πρ², median per band (counts are
  integers, so medians within {p.density_min_radius_m / (p.density_lines * BEAM_SPACING_RAD):.1f} m come in steps of
  {1 / (np.pi * p.density_min_radius_m**2):.2f}). On a plane that is its areal
  density; on foliage (a volume) it is a slab density. It depends on incidence and range, so
  compare only within a band.
"""


def save_look_stats(out_dir: str | Path, seed: int = 0, seconds: float = 2.0,
                    sims: dict[str, SimKeyframe] | None = None, command: str = REGENERATE,
                    p: SegmentParams = SegmentParams()) -> list[Path]:
    """look_stats.json, README.md, sim_vs_real_bev.png and sim_vs_real_histograms.png in out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sims = sims if sims is not None else simulate_look(seed, seconds)
    real = real_points()
    stats = look_stats(sims, real, p, command)
    stats["seed"], stats["seconds"] = int(seed), float(seconds)
    js = out_dir / "look_stats.json"
    js.write_text(json.dumps(stats, indent=1) + "\n")
    md = out_dir / "README.md"
    md.write_text(_readme(stats, p))
    clear = sims["sim_clear"]
    bev = render_side_by_side(clear.points, real, out_dir / "sim_vs_real_bev.png",
                              stats["frames"]["sim_clear"]["label"], p)
    hist = render_histograms(stats, out_dir / "sim_vs_real_histograms.png")
    return [js, md, bev, hist]


def save_all(out_dir: str | Path, seed: int = 0, seconds: float = 2.0, command: str = REGENERATE) -> list[Path]:
    """Every file of assets/sim_look from one simulation of each scene (pictures and numbers agree)."""
    sims = simulate_look(seed, seconds)
    return save_look(out_dir, seed, seconds, sims) + save_look_stats(out_dir, seed, seconds, sims, command)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Save the simulator's look pictures (BEV, LIDAR_TOP frame) and the "
                                             "measured comparison with the real fixture.")
    ap.add_argument("--out", default="assets/sim_look")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated scene length (its last keyframe is used)")
    a = ap.parse_args()
    cmd = "OMP_NUM_THREADS=1 .venv/bin/python -m lirafusion.sim.look " + " ".join(shlex.quote(x) for x in sys.argv[1:])
    for path in save_all(a.out, a.seed, a.seconds, cmd.strip()):
        print(path)
