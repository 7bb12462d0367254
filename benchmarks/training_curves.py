"""Training curves of one or more runs: loss components per step (smoothed) and val NDS / mAP per epoch.

    python benchmarks/training_curves.py runs/lo_sim2 runs/trans_lo_probe --png assets/curves.png
    python benchmarks/training_curves.py runs/study-lo runs/study-full_cs --study assets/convergence/study.json \
        --png assets/convergence/curves.png      (what the convergence study drew after every epoch)

Reads each run folder's `train.log` (lirafusion/run_files.py RUN_LOG: every loss component per step)
and `metrics.json` (HISTORY_FILE: one validation per validated epoch); prints the final values and
writes one PNG: per run the total loss and its components, and the validation points; below, every
run's val NDS and mAP on one axis. With `--study` (the convergence study's file, assets/convergence/study.json)
each run's flat epoch is marked and the length the study picked is drawn.

    python benchmarks/training_curves.py assets/zoo/lo assets/zoo/early assets/zoo/full_cs ... \
        --protocol assets/zoo/lo-pretrain --png assets/protocol_curves.png

`--protocol PRETRAIN`: the budgeted protocol on one time axis (docs/design.md §1 "Budgeted protocol"):
the lo pretrain's loss and per-epoch validation, then each listed fine-tune after it (its steps and
epochs counted on from the pretrain's last), drawn in two panels. Zoo folders work as run folders
(their history is `val_history.json`).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.run_files import HISTORY_FILE, RUN_LOG, VAL_HISTORY_FILE  # noqa: E402

STEP_LINE = re.compile(r" step (\d+) epoch (\d+) lr (\S+) grad_norm \S+ (.*)$")
SMOOTH_STEPS = 25


def read_steps(log: Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(steps, epochs, {loss name: values}) from a train.log; components summed over tasks / layers. Where a
    resumed run logged a step again, its later (redone) line replaces the earlier ones from there on."""
    steps, epochs, rows = [], [], []
    for line in log.read_text().splitlines():
        m = STEP_LINE.search(line)
        if not m:
            continue
        step = int(m.group(1))
        if steps and step <= steps[-1]:  # a resumed run redoes its interrupted epoch: the redone steps count
            keep = next(i for i, s in enumerate(steps) if s >= step)
            del steps[keep:], epochs[keep:], rows[keep:]
        steps.append(step)
        epochs.append(int(m.group(2)))
        comp: dict[str, float] = {}
        for kv in m.group(4).split():
            name, _, value = kv.partition("=")
            key = name.split(".")[-1]  # task0.heatmap -> heatmap, layer2.cls -> cls
            comp[key] = comp.get(key, 0.0) + float(value)
        rows.append(comp)
    names = sorted({k for r in rows for k in r})
    return np.array(steps), np.array(epochs), {k: np.array([r.get(k, np.nan) for r in rows]) for k in names}


def read_history(run: Path) -> list[dict]:
    """A run folder's validations (metrics.json), or a zoo folder's copy of them (val_history.json)."""
    for name in (HISTORY_FILE, VAL_HISTORY_FILE):
        if (run / name).is_file():
            return json.loads((run / name).read_text())
    return []


def _smooth(v: np.ndarray, k: int = SMOOTH_STEPS) -> np.ndarray:
    if len(v) < k:
        return v
    return np.convolve(v, np.ones(k) / k, mode="valid")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (train.log + metrics.json)")
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--study", type=Path, default=None, help="the convergence study's JSON: marks flat epochs")
    ap.add_argument("--protocol", type=Path, default=None, metavar="PRETRAIN",
                    help="the lo pretrain the listed runs were fine-tuned from: one time axis, two panels")
    args = ap.parse_args(argv)
    if args.protocol is not None:
        args.runs = [args.protocol, *args.runs]
    study = json.loads(args.study.read_text()) if args.study and args.study.is_file() else None
    curves = []
    for run in args.runs:
        log = run / RUN_LOG
        if not log.is_file():
            print(f"{run}: no {RUN_LOG}", file=sys.stderr)
            return 2
        steps, epochs, comps = read_steps(log)
        hist = read_history(run)
        curves.append((run, steps, epochs, comps, hist))
        last = {k: float(np.nanmean(v[-SMOOTH_STEPS:])) for k, v in comps.items()}
        print(f"{run}: {len(steps)} steps; last {SMOOTH_STEPS}-step means "
              + " ".join(f"{k}={v:.3f}" for k, v in last.items()))
        for h in hist:
            print(f"  val epoch {h['epoch']}: NDS {h['NDS']:.4f} mAP {h['mAP']:.4f}")
    if args.png and args.protocol is not None:
        _plot_protocol(curves, args.png)
    elif args.png:
        _plot(curves, args.png, study)
    return 0


def _plot_protocol(curves, path: Path) -> None:
    """The pretrain (first of `curves`) and the fine-tunes after it: total loss per step, val NDS per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (pre, pre_steps, _, pre_comps, pre_hist), tunes = curves[0], curves[1:]
    step0 = int(pre_steps[-1]) if len(pre_steps) else 0
    epoch0 = pre_hist[-1]["epoch"] if pre_hist else 0
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(11, 8.5))
    s = _smooth(pre_comps["total"])
    top.plot(pre_steps[len(pre_steps) - len(s):], s, color="k", lw=1.5, label=f"{pre.name} (lo)")
    for j, (run, steps, _, comps, _) in enumerate(tunes):
        s = _smooth(comps["total"])
        top.plot(step0 + steps[len(steps) - len(s):], s, color=f"C{j}", lw=1.0, label=run.name)
    top.axvline(step0, color="k", ls=":", lw=1)
    top.set_yscale("log")
    top.set_xlabel("step")
    top.set_ylabel(f"total loss ({SMOOTH_STEPS}-step mean)")
    top.set_title(f"{pre.name}: {len(pre_steps)} steps, then each fine-tune from its last state", fontsize=9)
    top.legend(fontsize=7, ncol=4)
    top.grid(alpha=0.3)
    if pre_hist:
        bottom.plot([h["epoch"] for h in pre_hist], [100 * h["NDS"] for h in pre_hist], "o-", color="k",
                    label=f"{pre.name} NDS")
    for j, (run, _, _, _, hist) in enumerate(tunes):
        if not hist:
            continue
        e = [epoch0 + h["epoch"] for h in hist]
        nds = [100 * h["NDS"] for h in hist]
        start = [(epoch0, 100 * pre_hist[-1]["NDS"])] if pre_hist else []
        bottom.plot([p[0] for p in start] + e, [p[1] for p in start] + nds, "o-", color=f"C{j}", ms=5,
                    label=f"{run.name} {nds[-1]:.1f}")
    bottom.axvline(epoch0, color="k", ls=":", lw=1)
    from matplotlib.ticker import MaxNLocator

    bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
    bottom.set_xlabel("epoch (fine-tunes counted on from the pretrain's last)")
    bottom.set_ylabel("val NDS, %")
    bottom.set_title("validation: the pretrain every epoch, each fine-tune at its end", fontsize=9)
    bottom.legend(fontsize=7, ncol=2)
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


def _plot(curves, path: Path, study: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(curves)
    fig = plt.figure(figsize=(5.5 * max(n, 2), 10.5))
    grid = fig.add_gridspec(3, n)
    for j, (run, steps, epochs, comps, hist) in enumerate(curves):
        ax = fig.add_subplot(grid[0, j])
        for k, v in comps.items():
            s = _smooth(v)
            ax.plot(steps[len(steps) - len(s):], s, label=k, lw=1.0 if k != "total" else 2.0)
        ax.set_yscale("log")
        ax.set_title(f"{run.name}: losses ({SMOOTH_STEPS}-step mean)", fontsize=9)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
        ax = fig.add_subplot(grid[1, j])
        if hist:
            e = [h["epoch"] for h in hist]
            ax.plot(e, [h["NDS"] for h in hist], "o-", label="val NDS")
            ax.plot(e, [h["mAP"] for h in hist], "s-", label="val mAP")
            ax.set_xticks(e)
            ax.legend(fontsize=7)
        ax.set_xlabel("epoch")
        ax.set_title(f"{run.name}: validation" + ("" if hist else " (none yet)"), fontsize=9)
    ax = fig.add_subplot(grid[2, :])
    for j, (run, _, _, _, hist) in enumerate(curves):
        if not hist:
            continue
        color = f"C{j}"
        e = [h["epoch"] for h in hist]
        ax.plot(e, [100 * h["NDS"] for h in hist], "o-", color=color, label=f"{run.name} NDS")
        ax.plot(e, [100 * h["mAP"] for h in hist], "s--", color=color, alpha=0.6, label=f"{run.name} mAP")
        flat = ((study or {}).get("runs", {}).get(run.name.removeprefix("study-"), {}) or {}).get("flat_epoch")
        if flat is not None and flat in e:
            ax.plot([flat], [100 * hist[e.index(flat)]["NDS"]], "*", color=color, ms=16,
                    label=f"{run.name}: flat at epoch {flat}")
    body = (study or {}).get("body_epochs")
    if body:
        ax.axvline(body, color="k", ls=":", label=f"the zoo's constant-lr length: {body} epochs")
    if study:
        rule = study.get("rule", {})
        ax.set_title(f"validation per epoch (constant lr; flat = mean gain over {rule.get('window')} epochs "
                     f"< {100 * rule.get('min_gain', 0):.1f} NDS points)", fontsize=9)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("val, %")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
