"""Checks of the velocity chain on a dataset's frames, one per link (no model involved).

    python benchmarks/velocity_chain.py [--dataroot DIR --version V] [--every 12] [--train-every 56]

On val keyframes as the loader gives them, and on train keyframes as training gives them (global
augmentation, GT paste, point shuffle: `train.augmentation_schedule` of a lite full-fusion run), per GT box:
- LiDAR: the least-squares slope of each sweep's point centroid (along the motion) against the sweep's dt.
  Older points of a moving object lie v * dt behind (docs/design.md §6 "Motion as the sensors record it"),
  so -slope / speed is ~1 for moving objects and the slope ~0 for still ones (ego compensation).
- Radar: (vx_comp, vy_comp) of the returns within the box + 0.5 m against the GT velocity's component
  along the line of sight from that radar's mount: equal where the frame, the ego compensation and the
  meaning (radial, as in real nuScenes) are right.
- Heading: the 90th-percentile point height of the box's first and last 0.8 m (keyframe sweep): the
  simulated cars' front (bonnet) is lower than their back (docs/design.md §6 "Front and back"), so the
  rear end is higher where the annotated yaw points to the front; and GT yaw against the direction of
  GT motion.
- How well the raw points alone tell moving (> 1 m/s) from still: the balanced accuracy of |slope| above
  the best of a few thresholds (what a model could read from the sweeps).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

MOVING_MPS = 1.0
STILL_MPS = 0.05
TRAIL_S = 0.3  # a box is extended backwards along its motion by speed * this (5 sweeps span 0.2 s)
MIN_POINTS = 40
RADAR_MARGIN_M = 0.5
END_M = 0.8  # the length of each end whose height is compared
CLASSES_SHOWN = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle")


@dataclass
class Tally:
    moving: list = field(default_factory=list)  # (class, speed, slope)
    still: list = field(default_factory=list)  # (class, slope)
    radar: list = field(default_factory=list)  # (speed, comp x, comp y, radial GT x, radial GT y)
    ends: list = field(default_factory=list)  # (range, speed, front height, rear height)
    yaw_vs_motion: list = field(default_factory=list)  # rad


def radar_mounts(nusc, frame) -> dict[int, np.ndarray]:
    """{radar channel index: the mount's xy in the keyframe's LiDAR frame}."""
    from lirafusion.data.sensors import RADAR_CHANNELS
    from lirafusion.geometry import invert_transform, transform_matrix

    sample = nusc.get("sample", frame.sample_token)
    lidar_from_global = invert_transform(frame.lidar_to_global)
    out = {}
    for ci, ch in enumerate(RADAR_CHANNELS):
        if ch not in sample["data"]:
            continue
        sd = nusc.get("sample_data", sample["data"][ch])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        m = lidar_from_global @ transform_matrix(ep["translation"], ep["rotation"]) @ transform_matrix(cs["translation"], cs["rotation"])
        out[ci] = m[:2, 3]
    return out


def check_frame(frame, mounts: dict[int, np.ndarray], tally: Tally) -> None:
    from lirafusion.data.schema import LIDAR, RADAR

    pts, boxes = frame.lidar, frame.gt.boxes
    dt = np.round(LIDAR.col(pts, "dt").astype(np.float64), 2)  # one value per sweep (timestamps jitter ~1 ms)
    xy, z = pts[:, :2].astype(np.float64), pts[:, 2]
    key = dt == 0
    radar, channel = frame.radar, frame.radar_channel
    names = boxes.label_names()
    for i in range(len(boxes)):
        v = boxes.velocity[i]
        if not np.isfinite(v).all():
            continue
        speed = float(np.hypot(*v))
        c, s = np.cos(boxes.yaw[i]), np.sin(boxes.yaw[i])
        length, width, height = boxes.lwh[i]
        d = xy - boxes.center[i, :2]
        u, q = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        zr = z - (boxes.center[i, 2] - height / 2)
        forward = float(np.array([c, s]) @ v)  # speed along the heading
        trail = abs(forward) * TRAIL_S + 0.3
        lo = -length / 2 - (trail if forward >= 0 else 0.3)
        hi = length / 2 + (trail if forward < 0 else 0.3)
        sel = (u > lo) & (u < hi) & (np.abs(q) < width / 2 + 0.2) & (zr > 0.2) & (zr < height + 0.2)
        if speed > MOVING_MPS:
            tally.yaw_vs_motion.append(abs((boxes.yaw[i] - np.arctan2(v[1], v[0]) + np.pi) % (2 * np.pi) - np.pi))
        if sel.sum() >= MIN_POINTS:
            along = d[sel] @ (v / speed if speed > 0.5 else np.array([c, s]))
            sweeps = np.unique(dt[sel])
            if len(sweeps) >= 4:
                centroid = np.array([along[dt[sel] == k].mean() for k in sweeps])
                slope = float(np.polyfit(sweeps, centroid, 1)[0])
                if speed > MOVING_MPS:
                    tally.moving.append((names[i], speed, slope))
                elif speed < STILL_MPS:
                    tally.still.append((names[i], slope))
        if names[i] == "car":
            inside = key & (np.abs(u) < length / 2) & (np.abs(q) < width / 2) & (zr > 0.3) & (zr < height + 0.1)
            front, rear = inside & (u > length / 2 - END_M), inside & (u < -length / 2 + END_M)
            if inside.sum() >= 30 and front.sum() >= 3 and rear.sum() >= 3:
                tally.ends.append((float(np.hypot(*boxes.center[i, :2])), speed, np.percentile(zr[front], 90),
                                   np.percentile(zr[rear], 90)))
        rd = radar[:, :2].astype(np.float64) - boxes.center[i, :2]
        ru, rq = rd[:, 0] * c + rd[:, 1] * s, -rd[:, 0] * s + rd[:, 1] * c
        near = (np.abs(ru) < length / 2 + RADAR_MARGIN_M + 0.25 * speed) & (np.abs(rq) < width / 2 + RADAR_MARGIN_M)
        for j in np.flatnonzero(near):
            mount = mounts.get(int(channel[j]))
            if mount is None:
                continue
            los = radar[j, :2] - mount
            los = los / np.linalg.norm(los)
            comp = RADAR.cols(radar[j : j + 1], "vx_comp", "vy_comp")[0].astype(np.float64)
            tally.radar.append((speed, *comp, *((v @ los) * los)))


def report(title: str, t: Tally) -> None:
    print(title)
    mc = np.array([m[0] for m in t.moving])
    ms = np.array([m[2] for m in t.moving])
    sp = np.array([m[1] for m in t.moving])
    sc = np.array([m[0] for m in t.still])
    ss = np.array([m[1] for m in t.still])
    for c in CLASSES_SHOWN:
        k = mc == c
        if k.any():
            print(f"  LiDAR moving {c:<20} n={k.sum():4d} speed {sp[k].mean():5.2f} m/s  -slope/speed median "
                  f"{np.median(-ms[k] / sp[k]):.2f} (1: the trail matches the GT velocity)")
    for c in CLASSES_SHOWN + ("barrier",):
        k = sc == c
        if k.any():
            print(f"  LiDAR still  {c:<20} n={k.sum():4d} slope median {np.median(ss[k]):6.2f} m/s, |slope| median "
                  f"{np.median(np.abs(ss[k])):.2f}")
    for c in CLASSES_SHOWN:
        a, b = np.abs(ms[mc == c]), np.abs(ss[sc == c])
        if len(a) >= 3 and len(b) >= 3:
            bal, th = max((0.5 * (np.mean(a > th) + np.mean(b <= th)), th) for th in (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0))
            print(f"  raw points tell moving from still: {c:<20} balanced accuracy {bal:.2f} (|slope| > {th:g} m/s; "
                  f"{len(a)} moving, {len(b)} still)")
    r = np.array(t.radar).reshape(-1, 5)
    for name, k in (("moving", r[:, 0] > MOVING_MPS), ("still", r[:, 0] < STILL_MPS)):
        if k.any():
            comp, radial = r[k, 1:3], r[k, 3:5]
            diff = np.linalg.norm(comp - radial, axis=1)
            line = (f"  radar {name:<7} n={k.sum():5d} |comp| {np.linalg.norm(comp, axis=1).mean():.2f} m/s, |radial GT| "
                    f"{np.linalg.norm(radial, axis=1).mean():.2f}, |comp - radial GT| median {np.median(diff):.2f}")
            if name == "moving":
                cos = (comp * radial).sum(1) / (np.linalg.norm(comp, axis=1) * np.linalg.norm(radial, axis=1) + 1e-9)
                line += f", cos median {np.median(cos):.2f}, cos > 0.9 for {np.mean(cos > 0.9):.0%}"
                line += f"; radial GT / speed median {np.median(np.linalg.norm(radial, axis=1) / r[k, 0]):.2f}"
            print(line)
    e = np.array(t.ends).reshape(-1, 4)
    if len(e):
        dz = e[:, 3] - e[:, 2]
        print(f"  car ends (n={len(e)}): 90th-pct height front {np.median(e[:, 2]):.2f} m, rear {np.median(e[:, 3]):.2f} m; "
              f"rear higher by > 0.1 m for {np.mean(dz > 0.1):.0%}, front higher for {np.mean(dz < -0.1):.0%}")
    if t.yaw_vs_motion:
        off = np.degrees(np.array(t.yaw_vs_motion))
        print(f"  GT yaw vs direction of motion (moving GT, n={len(off)}): median {np.median(off):.2f} deg, max {off.max():.2f} deg")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", type=Path, default=None)
    ap.add_argument("--version", default=None)
    ap.add_argument("--every", type=int, default=12, help="every k-th val keyframe")
    ap.add_argument("--train-every", type=int, default=56, help="every k-th train keyframe (0: skip the training check)")
    args = ap.parse_args(argv)

    from commands.args import resolve_dataset
    from lirafusion.config import TrainConfig, preset
    from lirafusion.data.augment import drop_invalid_boxes, shuffle_lidar
    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.eval.official import eval_split_for
    from lirafusion.train import augmentation_schedule

    config = preset("lite", "full")
    dataroot, version = resolve_dataset(args.dataroot, args.version, "bench")
    frames = NuScenesFrames.for_inputs(dataroot, version, config.input)
    val = frames.sample_tokens(frames.split_scene_names(eval_split_for(version)))[:: args.every]
    t = Tally()
    for token in val:
        f = frames.frame(token)
        check_frame(f, radar_mounts(frames.nusc, f), t)
    report(f"val, as loaded ({len(val)} keyframes)", t)
    if args.train_every <= 0:
        return 0
    train = frames.sample_tokens(frames.split_scene_names("train"))
    # The zoo's fine-tune recipe with its augmentation and GT paste (epoch 0: paste on).
    recipe = TrainConfig(gt_paste=True, paste_radar=True, augment=True, epochs=4, paste_epochs=3)
    augment = augmentation_schedule(recipe, frames, train, config.classes)(0)
    plain, augmented = Tally(), Tally()
    for i, token in enumerate(train[:: args.train_every]):
        f = drop_invalid_boxes(frames.frame(token))
        mounts = radar_mounts(frames.nusc, f)
        check_frame(f, mounts, plain)
        g, params = augment.augment(f, np.random.default_rng([0, 0, i]))
        linear, shift = params.bev_affine()
        g = shuffle_lidar(g, np.random.default_rng([0, 0, i, 1]))
        # The mounts move with the scene (they are fixed in the LiDAR frame, also for pasted objects' frames).
        check_frame(g, {k: linear @ p + shift for k, p in mounts.items()}, augmented)
    n = len(train[:: args.train_every])
    report(f"train, as loaded ({n} keyframes)", plain)
    report(f"train, augmented + GT paste + shuffle (the same {n} keyframes)", augmented)
    return 0


if __name__ == "__main__":
    sys.exit(main())
