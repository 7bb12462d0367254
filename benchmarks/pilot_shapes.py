"""Pilot: today's `lite` against a cheaper lite shape (lirafusion/model/lite_shapes.py) at equal core-minutes,
by val NDS on `bench` (issue 23: lite's shape is chosen by this comparison, not by step time alone).

    .venv/bin/python benchmarks/pilot_shapes.py --shape slim [--variants lo full_cs] [--core-minutes 60]
        [--threads 2] [--seed 0] [--out runs/pilot_shapes]

Per (variant, shape): the step time is measured first (1 warm-up + 3 steps of `train_step` on bench
training batches, at `--threads`), then the run trains for the steps the budget buys:
max_steps = core-minutes x 60 / (threads x step seconds), the one-cycle lr annealed over exactly those
steps, and validates once at the end on bench val (480 keyframes). Every run of a variant gets the same
epoch count (the largest any of its shapes needs), so the augmentation and GT-paste schedules match and
only the number of steps differs. Data loading runs in the trainer's workers on the same cores as the
steps, alike for both shapes. Prints, per variant, the steps, the measured core-minutes, and val NDS / mAP.

Wall time: 2 shapes x len(variants) x (core-minutes / threads + validation ~5-10 min + set-up ~1 min);
the default (lo and full_cs, 60 core-minutes, 2 threads) is about 2 h 20 min on the two cores.
Run it alone (`cpu-run exclusive`): the budget is turned into steps from a step time measured here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.config import TrainConfig, preset  # noqa: E402
from lirafusion.model.detector import build_detector, count_parameters  # noqa: E402
from lirafusion.model.lite_shapes import SHAPE_NAMES, LiteShape, lite_shape  # noqa: E402
from lirafusion.sim.datasets import ensure_dataset  # noqa: E402
from lirafusion.train import (  # noqa: E402
    DistInfo,
    collate,
    epoch_order,
    load_train_data,
    optimisation,
    retain_freed_memory,
    train,
    train_step,
)
from lirafusion.zoo.variants import VARIANTS  # noqa: E402

TIMED_STEPS = 3


def step_seconds(det, cfg: TrainConfig, data, threads: int) -> float:
    """Median seconds of `train_step` on the first training batches (after one warm-up step)."""
    torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)
    model = build_detector(det).train()
    optimizer, scheduler = optimisation(model, cfg, 100)
    order = epoch_order(len(data.dataset), 0, cfg.seed, DistInfo(), data.balanced)
    data.dataset.epoch = 0
    times = []
    for b in range(1 + TIMED_STEPS):
        idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
        batch = collate([data.dataset[i] for i in idx], det.input)
        t0 = time.perf_counter()
        train_step(model, model, batch, optimizer, scheduler, cfg, torch.device("cpu"), b)
        if b:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    names = [v.name for v in VARIANTS]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", choices=[s for s in SHAPE_NAMES if s != LiteShape.TODAY.value], required=True,
                    help="the candidate shape, trained beside today's lite")
    ap.add_argument("--variants", nargs="+", choices=names, default=["lo", "full_cs"])
    ap.add_argument("--core-minutes", type=float, default=60.0, help="training budget per run (steps only)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/pilot_shapes"))
    args = ap.parse_args()
    if args.core_minutes <= 0 or args.threads < 1:
        ap.error("--core-minutes must be > 0 and --threads >= 1")
    retain_freed_memory()
    root, version = ensure_dataset("bench", progress=True)
    base = TrainConfig(seed=args.seed, train_split="train", val_split="val")
    budget_s = args.core_minutes * 60 / args.threads
    summary = []
    for name in args.variants:
        variant = next(v for v in VARIANTS if v.name == name)
        shapes = [LiteShape.TODAY.value, args.shape]
        dets = {s: lite_shape(preset("lite", variant.fusion, variant.gate), s) for s in shapes}
        data = load_train_data(base, dets[shapes[0]], root, version)
        steps_per_epoch = len(data.train_tokens) // base.batch_size
        step_s = {s: step_seconds(dets[s], base, data, args.threads) for s in shapes}
        steps = {s: max(1, int(budget_s / step_s[s])) for s in shapes}
        epochs = max(math.ceil(n / steps_per_epoch) for n in steps.values())
        for s in shapes:
            cfg = dataclasses.replace(base, epochs=epochs, max_steps=steps[s], val_every=epochs)
            torch.set_num_threads(args.threads)
            t0 = time.perf_counter()
            result = train(cfg, dets[s], root, version, args.out / f"{name}-{s}", overwrite=True)
            wall = time.perf_counter() - t0
            row = {"variant": name, "shape": s, "params": count_parameters(build_detector(dets[s])),
                   "step_ms": round(step_s[s] * 1e3), "steps": steps[s], "epochs": epochs,
                   "core_minutes_with_validation": round(wall * args.threads / 60, 1),
                   "nds": None if result is None else result.nd_score,
                   "map": None if result is None else result.mean_ap}
            summary.append(row)
            print(json.dumps(row), flush=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\n{'variant':<10}{'shape':<8}{'params':>10}{'step ms':>9}{'steps':>7}{'core-min':>10}{'NDS':>8}{'mAP':>8}")
    for r in summary:
        nds = "-" if r["nds"] is None else f"{r['nds']:.4f}"
        mean_ap = "-" if r["map"] is None else f"{r['map']:.4f}"
        print(f"{r['variant']:<10}{r['shape']:<8}{r['params']:>10,}{r['step_ms']:>9}{r['steps']:>7}"
              f"{r['core_minutes_with_validation']:>10}{nds:>8}{mean_ap:>8}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
