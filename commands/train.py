"""`main.py train`: train a detector (one process, or data-parallel under torchrun)."""

from __future__ import annotations

import argparse
import dataclasses

from commands.args import (
    BATCH_SIZE,
    EPOCH_COUNT,
    EPOCHS,
    LEARNING_RATE,
    SEED,
    STEPS,
    WARMUP_ITERS,
    WORKERS,
    BadInput,
    FloatRange,
    add_dataset_args,
    probability,
    resolve_dataset,
)
from lirafusion.config import (
    O1_FEATURE_SCALE,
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
from lirafusion.model.lite_shapes import SHAPE_NAMES, lite_shape

TRAIN_DATASET = "bench"
BETA = FloatRange(0.0, 0.9999)  # AdamW's beta1
VELOCITY_WEIGHT = FloatRange(0.0, 10.0)  # 0 trains no velocity; past 10 it outweighs the box's position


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
    p.add_argument("--lite-shape", choices=SHAPE_NAMES,
                   help="another dense part for the lite CenterHead preset, e.g. wide: the first zoo's "
                        "(lirafusion/model/lite_shapes.py; default: lite as it is, lean64)")
    add_dataset_args(p, TRAIN_DATASET)
    p.add_argument("--velocity-weight", type=VELOCITY_WEIGHT, metavar="W",
                   help="the box loss's weight of vx and vy (default: the paper's 0.2)")
    p.add_argument("--lidar-feature-scale", choices=["raw", "o1"], default=None,
                   help="each voxel's x y z intensity dt as they are (raw, the paper's) or brought to order 1 (o1: "
                        "x, y / 10 m, intensity / 10, dt in sweeps; the input-scale pilot, docs/design.md §1)")
    p.add_argument("--direction-classifier", action="store_true",
                   help="a CenterHead with a 2-bin direction classifier (SECOND's), against front/back flips of "
                        "the regressed yaw; not in the paper (docs/design.md §1, the direction pilot)")
    p.add_argument("--out", help="run folder (resumed if it holds a run); required unless --print-recipe")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in a folder that holds a run: its training state and checkpoint are replaced")
    p.add_argument("--init-from", metavar="RUN_OR_CHECKPOINT",
                   help="start a fresh run from another run's or checkpoint's weights: tensors of the same name and "
                        "shape are copied, inputs a layer gains start at zero, the rest is initialised as usual "
                        "(the budgeted protocol's fine-tune from lo; ignored when --out resumes)")
    p.add_argument("--print-recipe", action="store_true",
                   help="print the run's recipe beside its official config's and every departure with its reason, "
                        "then exit")
    d = TrainConfig()
    p.add_argument("--schedule", choices=[s.value for s in LrSchedule],
                   help="lr schedule (default: the paper presets' official config's; else the head's, one_cycle for "
                        "center, step for trans)")
    p.add_argument("--epochs", type=EPOCHS,
                   help=f"default: the official config's at the paper presets; else {d.epochs} (one_cycle) or the "
                        f"preset's step recipe (lite: {step_recipe('lite').epochs})")
    p.add_argument("--batch-size", type=BATCH_SIZE, help=f"per process (default {d.batch_size})")
    p.add_argument("--lr", type=LEARNING_RATE,
                   help=f"peak (one_cycle, default {ONE_CYCLE_LR:g}) or base lr (step, default the preset's recipe: "
                        f"nuscenes {step_recipe('nuscenes').lr:g})")
    p.add_argument("--warmup-iters", type=WARMUP_ITERS,
                   help="step schedule: linear warm-up iterations from lr/3 (default: the preset's recipe, nuscenes "
                        f"{step_recipe('nuscenes').schedule.warmup_iters})")
    p.add_argument("--decay-epochs", type=EPOCHS, nargs="+", metavar="EPOCH",
                   help="step schedule: lr x 0.1 from each of these (0-based) epochs on (default: the preset's recipe, "
                        f"nuscenes {' '.join(map(str, step_recipe('nuscenes').schedule.decay_epochs))})")
    p.add_argument("--workers", type=WORKERS, default=d.workers)
    p.add_argument("--seed", type=SEED, default=d.seed)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast in training")
    p.add_argument("--no-gt-paste", action="store_true")
    p.add_argument("--paste-epochs", type=EPOCH_COUNT,
                   help="paste GT objects in the first N epochs (default: all but the last ~18 %%, the paper's fade-out)")
    p.add_argument("--paste-lidar-only", action="store_true", help="GT paste without the objects' radar returns (the paper)")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--class-balanced", action=argparse.BooleanOptionalAction, default=None,
                   help="CBGS class-balanced sampling (default: on at the paper presets, as every official config; "
                        "off at lite and tiny)")
    p.add_argument("--beta1", type=BETA, nargs=2, metavar=("AT_PEAK", "AT_ENDS"),
                   help="one_cycle: AdamW beta1 at the lr peak and at both ends (default: CenterPoint-7's 0.805 0.9 at "
                        "the paper presets, torch's 0.85 0.95 else)")
    p.add_argument("--radar-dropout", type=probability, default=d.radar_dropout,
                   help="probability that a training frame has no radar (robustness to radar failure; default 0)")
    p.add_argument("--epoch-frames", type=STEPS, metavar="N",
                   help="samples per epoch, drawn from the shuffled (CBGS: resampled) list; default all")
    p.add_argument("--max-steps", type=STEPS)
    p.add_argument("--val-every", type=EPOCHS, default=d.val_every, help="validate every N epochs (and after the last)")
    p.add_argument("--train-split", default=d.train_split)
    p.add_argument("--val-split", default=d.val_split)
    p.set_defaults(func=run)


# The flag behind each recipe item (`lirafusion.zoo.schedule.Recipe.items`): a departure it asked for names it.
ITEM_FLAGS = {"schedule": "schedule", "epochs": "epochs", "lr": "lr", "warm-up": "warmup_iters",
              "decay epochs": "decay_epochs", "beta1": "beta1", "GT paste": ("paste_epochs", "no_gt_paste"),
              "CBGS": "class_balanced", "batch per process": "batch_size", "velocity weight": "velocity_weight",
              "direction classifier": "direction_classifier", "LiDAR feature scale": "lidar_feature_scale",
              "samples per epoch": "epoch_frames"}


def flag_reasons(args: argparse.Namespace) -> dict[str, str]:
    """item -> "set by --flag" for every recipe item a flag on this command line sets."""
    out = {}
    for item, names in ITEM_FLAGS.items():
        given = []
        for n in (names,) if isinstance(names, str) else names:
            value = getattr(args, n)
            if value is False and n == "class_balanced":  # --no-class-balanced
                given.append("--no-class-balanced")
            elif value not in (None, False):
                given.append("--" + n.replace("_", "-"))
        if given:
            out[item] = "set by " + ", ".join(given)
    return out


def train_config(args: argparse.Namespace, det) -> TrainConfig:
    """The TrainConfig a command line asks for: at the paper presets the official config's schedule
    (`lirafusion.zoo.schedule.official_train_fields`), elsewhere the head's defaults; flags override either."""
    from lirafusion.train import default_schedule
    from lirafusion.zoo.schedule import PAPER_PRESETS, official_train_fields

    base = official_train_fields(det) if det.preset in {p.value for p in PAPER_PRESETS} else {}
    schedule = LrSchedule(args.schedule) if args.schedule else base.get("schedule", default_schedule(det.head_kind))
    step = base.get("step") if schedule is LrSchedule.STEP else None
    if args.warmup_iters is not None or args.decay_epochs is not None:
        if schedule is not LrSchedule.STEP:
            raise ValueError(f"--warmup-iters / --decay-epochs shape the step schedule; this run uses {schedule.value}")
        recipe = step or step_recipe(args.preset).schedule
        step = dataclasses.replace(
            recipe, warmup_iters=recipe.warmup_iters if args.warmup_iters is None else args.warmup_iters,
            decay_epochs=recipe.decay_epochs if args.decay_epochs is None else tuple(sorted(args.decay_epochs)))
    if args.beta1 is not None and schedule is not LrSchedule.ONE_CYCLE:
        raise ValueError(f"--beta1 shapes the one_cycle schedule's momentum; this run uses {schedule.value}")
    epochs = args.epochs
    if epochs is None:
        if "epochs" in base:
            epochs = base["epochs"]
        else:
            epochs = step_recipe(args.preset).epochs if schedule is LrSchedule.STEP else TrainConfig.epochs
    # An official lr goes with its own schedule only (a step run's base lr is no one-cycle peak).
    lr = args.lr if args.lr is not None else (base.get("lr") if schedule is base.get("schedule") else None)
    fields = {k: v for k, v in base.items() if k not in ("schedule", "step", "epochs", "lr")}
    if args.paste_epochs is not None:
        fields["paste_epochs"] = args.paste_epochs
    elif "paste_epochs" in fields:  # the official fade: paste off for its last N epochs, whatever the length
        fields["paste_epochs"] = max(epochs - (base["epochs"] - base["paste_epochs"]), 0)
    if args.beta1 is not None:
        fields["beta1"] = tuple(args.beta1)
    if args.class_balanced is not None:
        fields["class_balanced"] = args.class_balanced
    if args.batch_size is not None:
        fields["batch_size"] = args.batch_size
    return TrainConfig(
        epochs=epochs, lr=lr, schedule=schedule, step=step, workers=args.workers, seed=args.seed, bf16=args.bf16,
        gt_paste=not args.no_gt_paste, paste_radar=not args.paste_lidar_only, augment=not args.no_augment,
        radar_dropout=args.radar_dropout, epoch_frames=args.epoch_frames, max_steps=args.max_steps,
        val_every=args.val_every, train_split=args.train_split, val_split=args.val_split, init_from=args.init_from, **fields,
    )


def run(args: argparse.Namespace) -> int:
    from lirafusion.train import resolve_schedule, train
    from lirafusion.zoo.schedule import recipe_report

    det = preset(args.preset, args.fusion, args.gate, seven_classes=args.seven_classes, head=args.head)
    if args.lite_shape is not None:
        try:
            det = lite_shape(det, args.lite_shape)
        except ValueError as e:
            raise BadInput(f"--lite-shape {args.lite_shape}: {e}") from None
    if args.velocity_weight is not None:
        det = det.with_velocity_weight(args.velocity_weight)
    if args.lidar_feature_scale == "o1":
        det = det.with_lidar_feature_scale(O1_FEATURE_SCALE)
    if args.direction_classifier:
        if det.head is None:
            raise BadInput("--direction-classifier is a CenterHead option; this run has a TransHead")
        det = det.replace(head=dataclasses.replace(det.head, direction_classifier=True))
    det.check_fusion_head()  # e.g. --fusion query without --head trans: say so before reading any data
    cfg = train_config(args, det)
    if args.print_recipe:
        print("\n".join(recipe_report(resolve_schedule(cfg, det), det, flag_reasons(args))))
        return 0
    if args.out is None:
        raise BadInput("train: --out is required (the run folder), unless --print-recipe")
    dataroot, version = resolve_dataset(args.dataroot, args.version, TRAIN_DATASET)
    train(cfg, det, dataroot, version, args.out, overwrite=args.overwrite)
    return 0
