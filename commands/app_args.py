"""Arguments the app's three frontends (serve, render, desktop) share, and how they open data and models."""

from __future__ import annotations

import argparse

from app.defaults import DEFAULT_PRESET
from commands.args import add_dataset_args, resolve_dataset
from lirafusion.config import PRESET_NAMES
from lirafusion.precision import PRECISION_CHOICES

APP_DATASET = "demo"  # the embedded demo data: 4 simulated scenes, 2 rainy


def add_app_args(p: argparse.ArgumentParser) -> None:
    add_dataset_args(p, APP_DATASET)
    p.add_argument("--checkpoint", default=None,
                   help="weights (<stem>.safetensors + <stem>.json, or their folder) backing the toggles of their variant")
    p.add_argument("--preset", choices=PRESET_NAMES, default=DEFAULT_PRESET,
                   help="preset of the models without a checkpoint")
    p.add_argument("--precision", choices=PRECISION_CHOICES, default="fp32",
                   help="inference arithmetic: fp32 (default: detections and metrics equal `main.py eval`'s), bf16 "
                        "(faster on CPUs with AMX or AVX512-BF16 and on GPUs; scores move by ~1e-2), auto (bf16 where native)")
    p.add_argument("--random-init", action="store_true",
                   help="back the variants without a trained checkpoint by a seeded random init (labelled as such; "
                        "for trying the app's machinery) instead of showing no detections for them")


def open_app(args: argparse.Namespace):
    """(frame source, model zoo) of the app's arguments."""
    from app.frame_source import open_dataset
    from app.models import ModelRunner

    zoo = ModelRunner(args.preset, checkpoint=args.checkpoint, precision=args.precision, random_init=args.random_init)
    dataroot, version = resolve_dataset(args.dataroot, args.version, APP_DATASET)
    return open_dataset(dataroot, version, zoo.input_config), zoo


def open_app_deferred(args: argparse.Namespace):
    """(model zoo, load, loading) for a server that is up before its data: `load()` opens the frame source,
    generating the default demo first when it is missing (its scenes in parallel: exact, each scene has its
    own seed), and `loading()` says how far that is."""
    import os
    import time

    from app.frame_source import open_dataset
    from app.models import ModelRunner
    from app.server import Loading

    zoo = ModelRunner(args.preset, checkpoint=args.checkpoint, precision=args.precision, random_init=args.random_init)
    t0 = time.monotonic()
    demo = None
    named = None
    if args.dataroot is not None or args.version is not None:
        named = resolve_dataset(args.dataroot, args.version, APP_DATASET)  # a wrong folder is refused at once
    if args.dataroot is None and args.version is None:
        from lirafusion.data.stamp import read_stamp
        from lirafusion.sim.datasets import CACHE_DIR_NAME, data_home, preset_config

        cfg = preset_config(APP_DATASET)
        root = data_home() / cfg.preset  # ensure_dataset's folder for seed 0
        if (not data_home().exists() or data_home().is_dir()) and (
                read_stamp(root) != cfg.stamp(0) or not (root / cfg.version).is_dir()):
            demo = (cfg, root, root / CACHE_DIR_NAME)

    def load():
        if demo is not None:
            from lirafusion.sim.datasets import generate

            cfg, root, _ = demo
            generate(cfg, root, 0, progress=False, jobs=min(len(cfg.scenes), os.cpu_count() or 1))
        dataroot, version = named or resolve_dataset(args.dataroot, args.version, APP_DATASET)
        return open_dataset(dataroot, version, zoo.input_config)

    def loading() -> Loading:
        s = time.monotonic() - t0
        if demo is None:
            return Loading(f"opening the data … {s:.0f} s", 0.0)
        cfg, _, cache = demo
        done = sum((cache / e.name / "DONE").exists() for e in cfg.scenes)
        return Loading(f"**first run**: simulating the demo data ({done}/{len(cfg.scenes)} scenes, {s:.0f} s); "
                       "the viewer opens here when it is written", done / max(len(cfg.scenes), 1))

    return zoo, load, loading
