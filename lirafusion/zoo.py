"""The model zoo: one `Variant` per model the app can show, by name, and how each is trained and checked.

Three families, each a zoo folder per variant (docs/design.md §1 "Neck and heads", "Variants"):

    VARIANTS           the six committed `lite` CenterHead variants of the paper's ablation (lo, early, middle and
                       full fusion, both gate modes), trained here
    TRANS_VARIANTS     the same six with the TransHead (FUTR3D's head; `trans_lo` is the paper's FUTR3D-LO)
    BASELINE_VARIANTS  the paper's other baselines: FUTR3D-LR (radar read by the TransHead's queries),
                       EZFusion-LR* (radar BEV painted onto the LiDAR points, either head), CenterPoint-7

plus one trained for the report's sensor-failure table (EXTRA_VARIANTS). A variant not trained yet has no
folder (`checkpoint_dir` is None); `train_command` says how to make it, `publish` copies the run in:

    assets/zoo/<variant>/model.safetensors + model.json   the checkpoint (config inside)
    assets/zoo/<variant>/train.log, train_config.json      how it was trained
    assets/zoo/<variant>/val_metrics.json                  its validation metrics at the end of training

`python main.py eval --checkpoint assets/zoo/<variant>` recomputes the metrics from the checkpoint and
the data and reports the largest difference to the committed ones.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from lirafusion.classes import CLASSES_7
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.eval.validation import read_history, write_history
from lirafusion.files import atomic_write_bytes
from lirafusion.model.checkpoint_files import checkpoint_paths, folder_checkpoint, read_checkpoint_meta
from lirafusion.run_files import HISTORY_FILE, RUN_CONFIG, RUN_LOG, VAL_HISTORY_FILE, VAL_METRICS_FILE

log = logging.getLogger(__name__)

ZOO_DIR = Path(__file__).resolve().parent.parent / "assets" / "zoo"

CS, CC = GateMode.CHANNEL_SPECIFIC, GateMode.CHANNEL_CONSTANT
CENTER, TRANS = HeadKind.CENTER, HeadKind.TRANS


@dataclass(frozen=True)
class Variant:
    name: str
    fusion: FusionMode
    gate: GateMode  # meaningful with middle fusion only; channel-specific elsewhere
    train_args: str = ""  # on top of ZOO_SCHEDULE (and TRANS_SCHEDULE for a TransHead)
    head: HeadKind = CENTER
    baseline: str | None = None  # the paper's name of the method when it is one of its baselines, else None
    seven_classes: bool = False  # the 7 classes of the paper's CenterHead models (Table II), not the 10

    @property
    def is_baseline(self) -> bool:
        return self.baseline is not None


# The paper's ablation rows with the CenterHead; the gate mode of `lo` and `early` is irrelevant (they have
# no gated fusion). Committed in assets/zoo/ under these names.
VARIANTS: tuple[Variant, ...] = (
    Variant("lo", FusionMode.LO, CS),
    Variant("early", FusionMode.EARLY, CS),
    Variant("middle_cs", FusionMode.MIDDLE, CS),
    Variant("middle_cc", FusionMode.MIDDLE, CC),
    Variant("full_cs", FusionMode.FULL, CS),
    Variant("full_cc", FusionMode.FULL, CC),
)

# The same rows with the TransHead: the head of the paper's main tables (I, III-IX).
TRANS_VARIANTS: tuple[Variant, ...] = (
    Variant("trans_lo", FusionMode.LO, CS, head=TRANS, baseline="FUTR3D-LO"),
    Variant("trans_early", FusionMode.EARLY, CS, head=TRANS),
    Variant("trans_middle_cs", FusionMode.MIDDLE, CS, head=TRANS),
    Variant("trans_middle_cc", FusionMode.MIDDLE, CC, head=TRANS),
    Variant("trans_full_cs", FusionMode.FULL, CS, head=TRANS),
    Variant("trans_full_cc", FusionMode.FULL, CC, head=TRANS),
)


def fusion_mode(value: str) -> FusionMode | None:
    """The fusion mode of this value, None while `lirafusion.config.FusionMode` has none: `paint`
    (EZFusion-LR*) and `query` (FUTR3D-LR) arrive with their model code, and their variants with them."""
    try:
        return FusionMode(value)
    except ValueError:
        return None


# (name, fusion value, head, the paper's name, seven classes): the baselines beside LiRaFusion's own rows.
_BASELINES: tuple[tuple[str, str, HeadKind, str, bool], ...] = (
    ("futr3d_lr", "query", TRANS, "FUTR3D-LR", False),  # radar points read by the TransHead's queries
    ("ezfusion_lr", "paint", CENTER, "EZFusion-LR*", False),  # radar BEV painted onto the LiDAR points
    ("trans_ezfusion_lr", "paint", TRANS, "EZFusion-LR* (TransHead)", False),
    ("centerpoint_7", "lo", CENTER, "CenterPoint-7", True),  # Table II's LiDAR-only CenterHead model
)
BASELINE_VARIANTS: tuple[Variant, ...] = tuple(
    Variant(name, fusion_mode(f), CS, head=head, baseline=paper, seven_classes=seven)
    for name, f, head, paper, seven in _BASELINES if fusion_mode(f) is not None
)
# Baselines whose fusion mode `lirafusion.config` does not have yet (they appear once it does).
PENDING_BASELINES: tuple[str, ...] = tuple(name for name, f, *_ in _BASELINES if fusion_mode(f) is None)

# Every variant the app's head x fusion x gate (x classes) selectors reach: `variant_for`'s range.
APP_VARIANTS: tuple[Variant, ...] = VARIANTS + TRANS_VARIANTS + BASELINE_VARIANTS
# The paper's baselines, in the app's baseline selector's order.
BASELINES: tuple[Variant, ...] = tuple(v for v in APP_VARIANTS if v.is_baseline)

# Trained beside the six for the report's sensor-failure question, not behind an app toggle: full_cs
# with a quarter of its training frames stripped of radar (`--radar-dropout 0.25`).
EXTRA_VARIANTS: tuple[Variant, ...] = (
    Variant("full_cs_radar_dropout", FusionMode.FULL, CS, "--radar-dropout 0.25"),
)
# The committed checkpoints (the report and the committed-zoo tests read each of them).
ALL_VARIANTS = VARIANTS + EXTRA_VARIANTS
# Every name the zoo knows, trained or not (`publish` accepts these).
KNOWN_VARIANTS: tuple[Variant, ...] = APP_VARIANTS + EXTRA_VARIANTS


def variant_for(fusion: FusionMode | str, gate: GateMode | str, head: HeadKind | str = CENTER,
                seven_classes: bool = False) -> Variant:
    """The one variant behind a head x fusion x gate (x classes) choice; every combination has one.

    The gate counts with middle fusion only. A fusion only one head reads (`query`: the TransHead's queries)
    takes that head, and seven classes exist only where the paper trained them (CenterPoint-7): elsewhere
    the 10-class variant. `ModelSettings.canonical` in the app is this choice.
    """
    fusion, gate, head = FusionMode(fusion), GateMode(gate), HeadKind(head)
    candidates = [v for v in APP_VARIANTS if v.fusion is fusion]
    if not candidates:
        raise ValueError(f"no zoo variant for fusion {fusion.value}")
    if not any(v.head is head for v in candidates):
        head = candidates[0].head
    same_head = [v for v in candidates if v.head is head]
    same_classes = [v for v in same_head if v.seven_classes == seven_classes] or [v for v in same_head if not v.seven_classes]
    for v in same_classes:
        if v.gate is gate or not fusion.middle_fusion:
            return v
    raise ValueError(f"no zoo variant for fusion {fusion.value} / gate {gate.value} / head {head.value}")


def heads_for(fusion: FusionMode | str) -> tuple[HeadKind, ...]:
    """The heads a fusion mode has variants with (both, except `query`: the TransHead only)."""
    fusion = FusionMode(fusion)
    return tuple(h for h in HeadKind if any(v.fusion is fusion and v.head is h for v in APP_VARIANTS))


def baseline_variant(name: str) -> Variant:
    """The variant of one of the paper's baselines, by its name in the paper (`FUTR3D-LR`)."""
    for v in BASELINES:
        if v.baseline == name:
            return v
    raise ValueError(f"no baseline {name!r}; baselines are {[v.baseline for v in BASELINES]}"
                     + (f" ({', '.join(PENDING_BASELINES)} wait for their fusion mode)" if PENDING_BASELINES else ""))


def variant_named(name: str) -> Variant:
    for v in KNOWN_VARIANTS:
        if v.name == name:
            return v
    raise ValueError(f"unknown zoo variant {name!r}; variants are {[v.name for v in KNOWN_VARIANTS]}")


def checkpoint_dir(variant: Variant, zoo: Path = ZOO_DIR) -> Path | None:
    """The variant's folder when its checkpoint is committed, else None (not trained yet)."""
    d = Path(zoo) / variant.name
    return d if folder_checkpoint(d) is not None else None


# The zoo's one schedule for every variant (same seed, data order and augmentation draws). Three epochs
# of the bench's 1120 training frames is what two variants trained side by side on the two CPU cores
# here finish in about half an hour each (validation after the last epoch only, to save ~100 s an
# epoch); bf16 autocast makes a training step ~1.7x faster there.
ZOO_SCHEDULE = "--epochs 3 --bf16 --seed 0 --val-every 3"
# What a TransHead variant adds: the paper's TransHead learning-rate schedule (warm-up, then a step decay;
# docs/design.md §1 "Training recipe"). The one place that spells the flag: its name is confirmed when the
# TransHead's training lands in `main.py train`.
TRANS_SCHEDULE = "--schedule step"


def train_command(variant: Variant, preset: str = "lite") -> str:
    """The command that trains a variant (on the bench data, made on first use) into runs/<name>."""
    head = f" --head {variant.head.value}" if variant.head is not CENTER else ""
    classes = " --seven-classes" if variant.seven_classes else ""
    schedule = ZOO_SCHEDULE + (f" {TRANS_SCHEDULE}" if variant.head is TRANS else "")
    extra = f" {variant.train_args}" if variant.train_args else ""
    return (f"python main.py train --preset {preset}{head} --fusion {variant.fusion.value} --gate {variant.gate.value}"
            f"{classes} {schedule}{extra} --out runs/{variant.name}")


def publish_command(variant: Variant) -> str:
    """The command that copies the finished run of `train_command` into the zoo."""
    return f"python -c \"from lirafusion.zoo import publish; publish('runs/{variant.name}', '{variant.name}')\""


def publish(run_dir: str | Path, name: str, zoo: Path = ZOO_DIR) -> Path:
    """Copy a finished run's checkpoint, log, config and final validation metrics into the zoo."""
    run_dir = Path(run_dir)
    variant = variant_named(name)  # a known name, else a clear error
    weights, meta = checkpoint_paths(run_dir)
    needed = (weights, meta, run_dir / RUN_LOG, run_dir / HISTORY_FILE)
    missing = [p.name for p in needed if not p.exists()]
    if missing:
        raise FileNotFoundError(f"{run_dir}: not a finished run, missing {', '.join(missing)}")
    history = read_history(run_dir / HISTORY_FILE)
    if not history:
        raise ValueError(f"{run_dir / HISTORY_FILE}: the run was never validated")
    # The checkpoint records the validation it ended with; an older last entry means that one never finished.
    val_epoch = read_checkpoint_meta(meta).extra.get("val", {}).get("epoch")
    if val_epoch != history[-1].epoch:
        raise ValueError(f"{meta}: the checkpoint's validation (epoch {val_epoch}) is not the run's last "
                         f"({history[-1].epoch} in {HISTORY_FILE}); resume the run to finish it")
    config = read_checkpoint_meta(meta).config
    if _identity(config) != _identity(variant):
        raise ValueError(f"{meta}: the run is {_describe(*_identity(config))}, zoo variant {name} is "
                         f"{_describe(*_identity(variant))}")
    out = Path(zoo) / name
    out.mkdir(parents=True, exist_ok=True)
    for p in (weights, meta, run_dir / RUN_LOG, run_dir / RUN_CONFIG):
        if p.exists():  # atomic copies: an interrupted publish leaves the old variant readable
            atomic_write_bytes(out / p.name, p.read_bytes())
    history[-1].write(out / VAL_METRICS_FILE)
    write_history(out / VAL_HISTORY_FILE, history)
    log.info("published %s as zoo variant %s", run_dir, out)
    return out


def _identity(model) -> tuple[HeadKind, FusionMode, GateMode | None, bool]:
    """What makes a model one variant: head, fusion, gate (with middle fusion), 7 or 10 classes. `model` is
    a `Variant` or a `DetectorConfig`."""
    if isinstance(model, Variant):
        head, fusion, gate, seven = model.head, model.fusion, model.gate, model.seven_classes
    else:
        head, fusion, gate = model.head_kind, model.fusion.mode, model.fusion.gate
        seven = len(model.classes) == len(CLASSES_7) and set(model.classes) == set(CLASSES_7)
    return head, fusion, gate if fusion.middle_fusion else None, seven


def _describe(head: HeadKind, fusion: FusionMode, gate: GateMode | None, seven: bool) -> str:
    return (f"head {head.value}, fusion {fusion.value}" + (f", gate {gate.value}" if gate is not None else "")
            + f", {7 if seven else 10} classes")
