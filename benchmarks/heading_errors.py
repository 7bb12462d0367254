"""Heading error diagnosis of a checkpoint on a dataset's val split (issue 14's first question).

    python benchmarks/heading_errors.py --checkpoint assets/zoo/lo [--dataroot DIR --version V]
                                        [--classes car pedestrian] [--png assets/sim_look/heading_errors.png]

Prints, per class, the matched pairs' heading error histogram (10 degree bins over [0, pi]) overall,
for moving vs still GT and per range band, the shares near 0 / near pi, and how far moving GT
headings are from their annotated direction of motion. Writes the histograms as a PNG.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.eval.heading_errors import (  # noqa: E402
    MOVING_SPEED_MPS, N_BINS, RANGE_BANDS_M, match_pairs, motion_heading_offsets,
)

log = logging.getLogger("heading_errors")


def _row(label: str, pairs) -> str:
    s = pairs.summary()
    hist = " ".join(f"{h:4d}" for h in pairs.histogram())
    return (f"  {label:<18} n={s['pairs']:5d} mean {s['mean_rad']:.2f} rad  near0 {s['near_0']:.2f} "
            f"near_pi {s['near_pi']:.2f} between {s['between']:.2f} | {hist}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--dataroot", type=Path, default=None)
    ap.add_argument("--version", default=None)
    ap.add_argument("--classes", nargs="+", default=["car", "pedestrian", "truck"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-frames", type=int, default=None, help="only the first N val frames (smoke runs)")
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

    from checkpoint_on_val import checkpoint_on_val
    from lirafusion.model.predict import predict

    model, config, frames, tokens, dataroot = checkpoint_on_val(args.checkpoint, args.dataroot, args.version,
                                                                args.threads, args.max_frames)
    log.info("%s on %d val frames of %s", args.checkpoint, len(tokens), dataroot)
    val_frames, preds = predict(model, frames, tokens, config.input)

    edges = np.degrees(np.linspace(0, np.pi, N_BINS + 1))
    print(f"Heading error histograms, {N_BINS} bins of {edges[1]:.0f} deg over [0, 180] deg; matched at 2 m")
    out: dict = {"checkpoint": str(args.checkpoint), "frames": len(tokens), "classes": {}}
    panels = []
    for cls in args.classes:
        pairs = match_pairs(val_frames, preds, cls)
        print(f"{cls}:")
        print(_row("all", pairs))
        moving = pairs.gt_speed > MOVING_SPEED_MPS
        rows = {"all": pairs, f"moving >{MOVING_SPEED_MPS:g} m/s": pairs.subset(moving),
                "still": pairs.subset(~moving)}
        for lo, hi in RANGE_BANDS_M:
            rows[f"{lo:.0f}-{hi:.0f} m"] = pairs.subset((pairs.gt_range >= lo) & (pairs.gt_range < hi))
        for k, v in list(rows.items())[1:]:
            print(_row(k, v))
        off = motion_heading_offsets(val_frames, cls)
        if len(off):
            print(f"  GT yaw vs direction of motion (moving GT, n={len(off)}): median {np.degrees(np.median(off)):.1f} deg, "
                  f"95th pct {np.degrees(np.percentile(off, 95)):.1f} deg, max {np.degrees(off.max()):.1f} deg")
        out["classes"][cls] = {k: {**v.summary(), "histogram": v.histogram().tolist()} for k, v in rows.items()}
        out["classes"][cls]["gt_yaw_vs_motion_deg"] = (
            {"n": int(len(off)), "median": float(np.degrees(np.median(off))),
             "p95": float(np.degrees(np.percentile(off, 95))), "max": float(np.degrees(off.max()))} if len(off) else None)
        panels.append((cls, rows))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    if args.png:
        _plot(panels, args.png, str(args.checkpoint))
    return 0


def _plot(panels, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    centers = np.degrees((np.arange(N_BINS) + 0.5) * np.pi / N_BINS)
    for ax, (cls, rows) in zip(axes[0], panels):
        for key in [k for k in rows if k != "all"][:2]:
            h = rows[key].histogram()
            ax.step(centers, h / max(h.sum(), 1), where="mid", label=f"{key} (n={h.sum()})")
        h = rows["all"].histogram()
        ax.bar(centers, h / max(h.sum(), 1), width=10, alpha=0.3, color="grey", label=f"all (n={h.sum()})")
        ax.set_title(cls)
        ax.set_xlabel("|heading error| (deg)")
        ax.set_ylabel("share of matched pairs")
        ax.set_xticks([0, 45, 90, 135, 180])
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    log.info("wrote %s", path)


if __name__ == "__main__":
    sys.exit(main())
