"""`main.py simulate`: generate a simulated nuScenes-format dataset."""

from __future__ import annotations

import argparse
import logging

from commands.args import PARALLEL, SCENES, SEED, check_output_dir

# lirafusion.sim.datasets.Preset's values, written out: importing the simulator (OpenCV) would slow --help.
SIM_PRESETS = ("demo", "bench")

log = logging.getLogger(__name__)


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser(
        "simulate", parents=[common], help="generate a simulated nuScenes-format LiDAR + radar dataset",
        description="Simulate a nuScenes-format dataset (LIDAR_TOP + five radars, annotations, maps). "
                    "Resumable: rerun the same command after an interruption.",
    )
    p.add_argument("--preset", choices=SIM_PRESETS, default="demo",
                   help="demo: 4 v1.0-mini scenes (the app's default data); bench: v1.0-trainval train/val scenes")
    p.add_argument("--out", required=True, help="dataroot to write (created if missing)")
    p.add_argument("--seed", type=SEED, default=0, help=f"dataset seed, {SEED!r} (default 0); the same seed gives identical files")
    p.add_argument("--scenes", type=SCENES, default=None,
                   help="number of scenes (bench keeps its 7:3 train/val proportion; demo takes the first N)")
    p.add_argument("--jobs", type=PARALLEL, default=1,
                   help="scenes simulated in parallel worker processes (default 1); the files do not depend on it")
    p.add_argument("--keep-cache", action="store_true", help="keep the per-scene cache after writing")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lirafusion.sim.datasets import generate, preset_config

    check_output_dir(args.out, "--out")
    cfg = preset_config(args.preset, args.scenes, args.seed)
    n_rain = sum(e.rain for e in cfg.scenes)
    log.info("simulating %s: %s, %d scenes of %.0f s (%d rainy), seed %d -> %s", cfg.preset, cfg.version,
             len(cfg.scenes), cfg.duration_s, n_rain, args.seed, args.out)
    root = generate(cfg, args.out, args.seed, progress=not args.no_progress, keep_cache=args.keep_cache,
                    jobs=args.jobs)
    log.info("done: NuScenes(version=%r, dataroot=%r)", cfg.version, str(root))
    return 0
