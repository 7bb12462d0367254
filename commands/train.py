"""`main.py train`: train a detector (one process, or data-parallel under torchrun)."""

from __future__ import annotations

import argparse
import dataclasses

from commands.args import add_dataset_args, non_negative_int, positive_float, positive_int, probability, resolve_dataset
from lirafusion.config import (
    ONE_CYCLE_LR,
    PRESET_NAMES,
    FusionMode,
    GateMode,
    HeadKind,
    LrSchedule,
    TrainConfig,
    preset,
    step_recipe,
)

TRAIN_DATASET = "bench"


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("train", parents=[common], help="train a detector (torchrun for DDP)",
                              description="Train a LiRaFusion variant or baseline; resumes when --out holds a run.")
    p.add_argument("--preset", choices=PRESET_NAMES, default="lite")
    p.add_argument("--fusion", choices=[m.value for m in FusionMode], default="full",
                   help="lo / early / middle / full: the paper's ablation; paint: EZFusion-LR*; "
                        "query: FUTR3D-LR (needs --head trans)")
    p.add_argument("--gate", choices=[g.value for g in GateMode], default="channel_specific")
    p.add_argument("--head", choices=[k.value for k in HeadKind], default=HeadKind.CENTER.value,
                   help="center: SECONDFPN + CenterHead; trans: FPN + TransHead (FUTR3D's decoder)")
    p.add_argument("--seven-classes", action="store_true", help="the paper's 7-class CenterHead setting")
    add_dataset_args(p, TRAIN_DATASET)
    p.add_argument("--out", required=True, help="run folder (resumed if it holds a run)")
    p.add_argument("--overwrite", action="store_true",
                   help="train into a folder that holds a finished checkpoint and no state to resume, replacing it")
    d = TrainConfig()
    p.add_argument("--schedule", choices=[s.value for s in LrSchedule],
                   help="lr schedule (default: the head's, one_cycle for center, step for trans)")
    p.add_argument("--epochs", type=positive_int,
                   help=f"default: {d.epochs} (one_cycle), the preset's recipe with step (nuscenes: "
                        f"{step_recipe('nuscenes').epochs})")
    p.add_argument("--batch-size", type=positive_int, default=d.batch_size, help="per process")
    p.add_argument("--lr", type=positive_float,
                   help=f"peak (one_cycle, default {ONE_CYCLE_LR:g}) or base lr (step, default the preset's recipe: "
                        f"nuscenes {step_recipe('nuscenes').lr:g})")
    p.add_argument("--warmup-iters", type=non_negative_int,
                   help="step schedule: linear warm-up iterations from lr/3 (default: the preset's recipe, nuscenes "
                        f"{step_recipe('nuscenes').schedule.warmup_iters})")
    p.add_argument("--decay-epochs", type=positive_int, nargs="+", metavar="EPOCH",
                   help="step schedule: lr x 0.1 from each of these (0-based) epochs on (default: the preset's recipe, "
                        f"nuscenes {' '.join(map(str, step_recipe('nuscenes').schedule.decay_epochs))})")
    p.add_argument("--workers", type=non_negative_int, default=d.workers)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast in training")
    p.add_argument("--no-gt-paste", action="store_true")
    p.add_argument("--paste-epochs", type=non_negative_int,
                   help="paste GT objects in the first N epochs (default: all but the last ~18 %%, the paper's fade-out)")
    p.add_argument("--paste-lidar-only", action="store_true", help="GT paste without the objects' radar returns (the paper)")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--class-balanced", action="store_true", help="CBGS class-balanced sampling")
    p.add_argument("--radar-dropout", type=probability, default=d.radar_dropout,
                   help="probability that a training frame has no radar (robustness to radar failure; default 0)")
    p.add_argument("--max-steps", type=positive_int)
    p.add_argument("--val-every", type=positive_int, default=d.val_every, help="validate every N epochs (and after the last)")
    p.add_argument("--train-split", default=d.train_split)
    p.add_argument("--val-split", default=d.val_split)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lirafusion.train import default_schedule, train

    det = preset(args.preset, args.fusion, args.gate, seven_classes=args.seven_classes, head=args.head)
    det.check_fusion_head()  # e.g. --fusion query without --head trans: say so before reading any data
    schedule = LrSchedule(args.schedule) if args.schedule else default_schedule(det.head_kind)
    step = None
    if args.warmup_iters is not None or args.decay_epochs is not None:
        if schedule is not LrSchedule.STEP:
            raise ValueError(f"--warmup-iters / --decay-epochs shape the step schedule; this run uses {schedule.value}")
        recipe = step_recipe(args.preset).schedule
        step = dataclasses.replace(
            recipe, warmup_iters=recipe.warmup_iters if args.warmup_iters is None else args.warmup_iters,
            decay_epochs=recipe.decay_epochs if args.decay_epochs is None else tuple(sorted(args.decay_epochs)))
    epochs = args.epochs
    if epochs is None:
        epochs = step_recipe(args.preset).epochs if schedule is LrSchedule.STEP else TrainConfig.epochs
    dataroot, version = resolve_dataset(args.dataroot, args.version, TRAIN_DATASET)
    cfg = TrainConfig(
        epochs=epochs, batch_size=args.batch_size, lr=args.lr, schedule=schedule, step=step, workers=args.workers,
        seed=args.seed,
        bf16=args.bf16, gt_paste=not args.no_gt_paste, paste_epochs=args.paste_epochs, paste_radar=not args.paste_lidar_only,
        augment=not args.no_augment, class_balanced=args.class_balanced, radar_dropout=args.radar_dropout,
        max_steps=args.max_steps, val_every=args.val_every, train_split=args.train_split, val_split=args.val_split,
    )
    train(cfg, det, dataroot, version, args.out, overwrite=args.overwrite)
    return 0
