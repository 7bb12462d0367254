"""The scale of what the LiDAR stem reads: per-column statistics of a preset's voxel features on val frames.

    python benchmarks/voxel_features.py [--preset lite] [--frames 8] [--scale o1] [--dataroot DIR --version V]

Prints, for each voxel feature column (x y z intensity dt, the mean of each voxel's points), its mean, std and
mean |value| over the voxels of `--frames` val keyframes spread over the val scenes, each column's share of the
summed mean |value|, the share of voxels that hold points of more than one sweep, and the points the voxel cap
dropped. `--scale o1` applies `O1_FEATURE_SCALE` as the encoder would (docs/design.md §1, the input-scale
pilot). Numbers only; asserts nothing.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.config import O1_FEATURE_SCALE, preset  # noqa: E402
from lirafusion.data.schema import LIDAR  # noqa: E402
from lirafusion.model.voxel_encoders import MeanVoxelEncoder, valid_point_mask  # noqa: E402
from lirafusion.model.voxelize import voxelize  # noqa: E402

log = logging.getLogger("voxel_features")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="lite")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--scale", choices=["raw", "o1"], default="raw")
    ap.add_argument("--dataroot", type=Path, default=None)
    ap.add_argument("--version", default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from commands.args import resolve_dataset
    from lirafusion.data.nuscenes_frames import NuScenesFrames

    cfg = preset(args.preset, "lo")
    dataroot, version = resolve_dataset(args.dataroot, args.version, "bench")
    frames = NuScenesFrames.for_inputs(dataroot, version, cfg.input)
    tokens = frames.sample_tokens(frames.split_scene_names("val"))
    picks = [tokens[i] for i in np.linspace(0, len(tokens) - 1, max(1, args.frames)).round().astype(int)]
    scale = O1_FEATURE_SCALE if args.scale == "o1" else None
    encoder = MeanVoxelEncoder(len(LIDAR), scale)
    voxel = cfg.lidar.voxel
    feats, mixed, dropped, points = [], [], 0, 0
    for token in picks:
        pts = torch.from_numpy(frames.frame(token).lidar)
        v = voxelize(pts, voxel.voxel_size, cfg.input.point_range, voxel.max_points_per_voxel, voxel.max_voxels_test)
        feats.append(encoder(v.points, v.num_points))
        valid = valid_point_mask(v.num_points, v.points.shape[1])
        dt = v.points[..., LIDAR.index("dt")]
        mixed.append(torch.where(valid, dt, np.inf).amin(1) != torch.where(valid, dt, -np.inf).amax(1))
        dropped += int(v.dropped_lidar_points)
        points += len(pts)
    f = torch.cat(feats)
    absmean = f.abs().mean(0)
    print(f"{args.preset} voxel features ({args.scale}), {len(picks)} val keyframes of {dataroot}, {len(f)} voxels")
    print(f"  {'column':<10} {'mean':>9} {'std':>9} {'mean |.|':>9} {'share':>7}")
    for i, name in enumerate(LIDAR.columns):
        print(f"  {name:<10} {float(f[:, i].mean()):9.3f} {float(f[:, i].std()):9.3f} {float(absmean[i]):9.3f} "
              f"{float(absmean[i] / absmean.sum()):7.1%}")
    print(f"  voxels holding more than one sweep: {float(torch.cat(mixed).float().mean()):.1%}")
    print(f"  points dropped by the {voxel.max_points_per_voxel}-point cap: {dropped} of {points} ({dropped / points:.1%})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
