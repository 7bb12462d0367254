"""The model zoo: the six committed `lite` variants the app toggles between (plus one trained for the
report's sensor-failure table), and how each is checked.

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

from lirafusion.config import FusionMode, GateMode
from lirafusion.eval.validation import read_history, write_history
from lirafusion.files import atomic_write_bytes
from lirafusion.model.checkpoint_files import checkpoint_paths, folder_checkpoint, read_checkpoint_meta
from lirafusion.run_files import HISTORY_FILE, RUN_CONFIG, RUN_LOG, VAL_HISTORY_FILE, VAL_METRICS_FILE

log = logging.getLogger(__name__)

ZOO_DIR = Path(__file__).resolve().parent.parent / "assets" / "zoo"


@dataclass(frozen=True)
class Variant:
    name: str
    fusion: FusionMode
    gate: GateMode
    train_args: str = ""  # on top of ZOO_SCHEDULE


# The paper's ablation rows; the gate mode of `lo` and `early` is irrelevant (they have no gated fusion).
VARIANTS: tuple[Variant, ...] = (
    Variant("lo", FusionMode.LO, GateMode.CHANNEL_SPECIFIC),
    Variant("early", FusionMode.EARLY, GateMode.CHANNEL_SPECIFIC),
    Variant("middle_cs", FusionMode.MIDDLE, GateMode.CHANNEL_SPECIFIC),
    Variant("middle_cc", FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT),
    Variant("full_cs", FusionMode.FULL, GateMode.CHANNEL_SPECIFIC),
    Variant("full_cc", FusionMode.FULL, GateMode.CHANNEL_CONSTANT),
)


# Trained beside the six for the report's sensor-failure question, not behind an app toggle: full_cs
# with a quarter of its training frames stripped of radar (`--radar-dropout 0.25`).
EXTRA_VARIANTS: tuple[Variant, ...] = (
    Variant("full_cs_radar_dropout", FusionMode.FULL, GateMode.CHANNEL_SPECIFIC, "--radar-dropout 0.25"),
)
ALL_VARIANTS = VARIANTS + EXTRA_VARIANTS


def variant_for(fusion: FusionMode | str, gate: GateMode | str) -> Variant:
    fusion, gate = FusionMode(fusion), GateMode(gate)
    for v in VARIANTS:
        if v.fusion is fusion and (v.gate is gate or not fusion.middle_fusion):
            return v
    raise ValueError(f"no zoo variant for fusion {fusion.value} / gate {gate.value}")


def checkpoint_dir(variant: Variant, zoo: Path = ZOO_DIR) -> Path | None:
    """The variant's folder when its checkpoint is committed, else None."""
    d = Path(zoo) / variant.name
    return d if folder_checkpoint(d) is not None else None


# The zoo's one schedule for every variant (same seed, data order and augmentation draws). Three epochs
# of the bench's 1120 training frames is what two variants trained side by side on the two CPU cores
# here finish in about half an hour each (validation after the last epoch only, to save ~100 s an
# epoch); bf16 autocast makes a training step ~1.7x faster there.
ZOO_SCHEDULE = "--epochs 3 --bf16 --seed 0 --val-every 3"


def train_command(variant: Variant, preset: str = "lite") -> str:
    """The command that trains a variant (on the bench data, made on first use)."""
    extra = f" {variant.train_args}" if variant.train_args else ""
    return (f"python main.py train --preset {preset} --fusion {variant.fusion.value} --gate {variant.gate.value} "
            f"{ZOO_SCHEDULE}{extra} --out runs/{variant.name}")


def publish(run_dir: str | Path, name: str, zoo: Path = ZOO_DIR) -> Path:
    """Copy a finished run's checkpoint, log, config and final validation metrics into the zoo."""
    run_dir = Path(run_dir)
    if name not in {v.name for v in ALL_VARIANTS}:
        raise ValueError(f"unknown zoo variant {name!r}; variants are {[v.name for v in ALL_VARIANTS]}")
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
    out = Path(zoo) / name
    out.mkdir(parents=True, exist_ok=True)
    for p in (weights, meta, run_dir / RUN_LOG, run_dir / RUN_CONFIG):
        if p.exists():  # atomic copies: an interrupted publish leaves the old variant readable
            atomic_write_bytes(out / p.name, p.read_bytes())
    history[-1].write(out / VAL_METRICS_FILE)
    write_history(out / VAL_HISTORY_FILE, history)
    log.info("published %s as zoo variant %s", run_dir, out)
    return out
