"""Bird's-eye pictures of a keyframe: LiDAR by intensity, radar with compensated-velocity arrows and
the annotated boxes, all in the LIDAR_TOP frame; the same renderer draws a real nuScenes sweep so
the two can be compared by eye."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure  # not pyplot: no global figure state, no GUI backend

from lirafusion.data.drive import Scene
from lirafusion.data.pointfiles import RadarFilter, read_lidar_bin
from lirafusion.data.schema import LIDAR_FILE
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.geometry import bev_corners, invert_transform, quaternion_yaw, transform_matrix
from lirafusion.sim.datasets import preset_config, scene_seed
from lirafusion.sim.scenes import SceneRequest, simulate_scene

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


def save_look(out_dir: str | Path, seed: int = 0, seconds: float = 2.0) -> list[Path]:
    """The comparison pictures: a clear and a rainy simulated keyframe, and the real fixture sweep."""
    out_dir = Path(out_dir)
    paths = []
    demo = {e.name: e for e in preset_config("demo").scenes}
    for name, tag in (("scene-0061", "clear"), ("scene-0103", "rain")):
        e = demo[name]
        scene = simulate_scene(SceneRequest(e.name, e.rain, scene_seed(seed, e.name), seconds, e.location))
        k = len(scene.keyframe_timestamps) - 1
        n = len(next(s for s in scene.sweeps if s.channel == LIDAR_CHANNEL and s.keyframe == k).points)
        title = f"simulated {tag}: {scene.name} keyframe {k}, {n} LiDAR points\n{scene.description}"
        paths.append(render_keyframe(scene, k, out_dir / f"sim_{tag}_keyframe.png", title))
    real = Path(__file__).resolve().parents[2] / "tests" / "data" / "nuscenes-real" / \
        "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
    pts = read_lidar_bin(real)
    paths.append(render_bev(pts, out_dir / "real_fixture_lidar.png",
                            f"real nuScenes LIDAR_TOP sweep (scene-0061 keyframe, {len(pts)} points; data (c) Motional, "
                            f"CC BY-NC-SA 4.0)"))
    return paths


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Save the simulator's look pictures (BEV, LIDAR_TOP frame).")
    ap.add_argument("--out", default="assets/sim_look")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    for p in save_look(a.out, a.seed):
        print(p)
