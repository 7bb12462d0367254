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

import json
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


def checkpoint_dir(variant: Variant, zoo: Path = ZOO_DIR, seed: int = 0) -> Path | None:
    """The variant's folder for a training seed when its checkpoint is committed, else None (not trained yet).

    Seed 0 is the variant's folder itself (the model the app toggles); seed k > 0 is its subfolder
    `seed<k>/`, holding the same files, kept for the report's and the app's spread over seeds.
    """
    d = Path(zoo) / variant.name
    if seed != 0:
        d = d / f"{SEED_PREFIX}{seed}"
    return d if folder_checkpoint(d) is not None else None


SEED_PREFIX = "seed"


def seed_dirs(variant: Variant, zoo: Path = ZOO_DIR) -> dict[int, Path]:
    """seed -> checkpoint folder, for every committed seed of a variant (seed 0 first); {} if none is."""
    found = {}
    base = checkpoint_dir(variant, zoo)
    if base is not None:
        found[0] = base
    root = Path(zoo) / variant.name
    if root.is_dir():
        for d in sorted(root.iterdir()):
            tail = d.name[len(SEED_PREFIX):]
            if (d.is_dir() and d.name.startswith(SEED_PREFIX) and tail.isdigit() and int(tail) > 0
                    and folder_checkpoint(d) is not None):
                found[int(tail)] = d
    return dict(sorted(found.items()))


# The zoo's schedule (docs/design.md §1 "Zoo schedule"). Every run: AdamW on the step schedule, a short
# warm-up, then a constant lr with GT paste for `body` epochs, then FINAL_EPOCHS at lr / 10 without paste
# (the paper's 40-epoch shape: decay and paste fade-out at the end). The length `body` is the convergence
# study's (`lirafusion/train_queue.py`, `StudyRule`): lo and full_cs are trained epoch by epoch at the
# constant lr, validated every epoch, until their NDS gains under 0.3 points an epoch (mean of the last
# two, from the 4th epoch on); the queue writes the length it found into STUDY_FILE, and from then on
# that is the zoo's schedule.
STUDY_FILE = ZOO_DIR.parent / "convergence" / "study.json"
QUEUE_FILE = ZOO_DIR.parent / "zoo_queue.txt"  # the run list `main.py queue` trains (lirafusion/train_queue.py)
FINAL_EPOCHS = 1
# The lr and warm-up of each head: the CenterHead trains at half the one-cycle peak the first zoo used
# (1e-3 was its peak for 40 % of a run; held constant for many epochs at batch 4, half of it); the
# TransHead at the paper's 2e-4. 200 warm-up steps (of 280 an epoch) from lr / 3.
HEAD_LR = {CENTER: "--lr 0.0005 --warmup-iters 200", TRANS: "--lr 0.0002 --warmup-iters 200"}
# "No decay / paste every epoch" while the study runs (epochs far past any run's length).
OPEN_ENDED = 1000
# The committed models trained before the study (simulator v1, 3 epochs, one seed): the schedule their
# folders' train_config.json records, and the zoo's until the study has picked the new one.
LEGACY_SCHEDULE = "--epochs 3 --bf16 --seed 0 --val-every 3"
LEGACY_TRANS_SCHEDULE = "--schedule step"


def study_body_epochs(study_file: Path = STUDY_FILE) -> int | None:
    """The convergence study's constant-lr length, None while it has not picked one (or no study was run)."""
    try:
        data = json.loads(Path(study_file).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise ValueError(f"{study_file}: unreadable convergence study ({e})") from None
    body = data.get("body_epochs") if isinstance(data, dict) else None
    if body is not None and (not isinstance(body, int) or isinstance(body, bool) or body < 1):
        raise ValueError(f"{study_file}: body_epochs must be a positive integer, got {body!r}")
    return body


def zoo_schedule(head: HeadKind = CENTER, body_epochs: int | None = None, seed: int = 0) -> str:
    """The `main.py train` flags of a zoo run of `head` and `seed` whose constant-lr part is `body_epochs`
    long; None: the study's open-ended form (no decay, GT paste throughout, length set by --epochs)."""
    common = f"--schedule step {HEAD_LR[head]}"
    if body_epochs is None:
        return f"{common} --decay-epochs {OPEN_ENDED} --paste-epochs {OPEN_ENDED} --val-every 1 --seed {seed}"
    # Validated after the last epoch only: a validation costs 15-25 % of an epoch here, and only the
    # study needs the curve.
    total = body_epochs + FINAL_EPOCHS
    return (f"{common} --epochs {total} --decay-epochs {body_epochs} --paste-epochs {body_epochs} "
            f"--val-every {total} --seed {seed}")


def _committed_body_epochs() -> int | None:
    try:
        return study_body_epochs()
    except ValueError as e:  # the app and every command import the zoo: say it, and use the first schedule
        log.warning("%s; the zoo's schedule stays the first zoo's until it is fixed", e)
        return None


ZOO_BODY_EPOCHS = _committed_body_epochs()
# The flags of the zoo's seed-0 runs: the study's schedule once it has picked one, else the legacy one.
ZOO_SCHEDULE = zoo_schedule(CENTER, ZOO_BODY_EPOCHS) if ZOO_BODY_EPOCHS else LEGACY_SCHEDULE
TRANS_SCHEDULE = zoo_schedule(TRANS, ZOO_BODY_EPOCHS) if ZOO_BODY_EPOCHS else f"{LEGACY_SCHEDULE} {LEGACY_TRANS_SCHEDULE}"


def run_name(variant: Variant, seed: int = 0) -> str:
    """A zoo run's folder under runs/: the variant's name, with `-seed<k>` for another seed than 0."""
    return variant.name if seed == 0 else f"{variant.name}-{SEED_PREFIX}{seed}"


def train_command(variant: Variant, preset: str = "lite", seed: int = 0, body_epochs: int | None = None) -> str:
    """The command that trains a variant at a seed (on the bench data, made on first use) into runs/.

    The schedule is the zoo's (`ZOO_SCHEDULE`; with `body_epochs`, the study's schedule of that length)."""
    body = ZOO_BODY_EPOCHS if body_epochs is None else body_epochs
    if body:
        schedule = zoo_schedule(variant.head, body, seed)
    else:
        schedule = (LEGACY_SCHEDULE if variant.head is CENTER else f"{LEGACY_SCHEDULE} {LEGACY_TRANS_SCHEDULE}")
        schedule = schedule.replace("--seed 0", f"--seed {seed}")
    return variant_command(variant, preset, schedule, run_name(variant, seed))


def variant_command(variant: Variant, preset: str, schedule: str, out_name: str) -> str:
    """`main.py train` of a variant (head, fusion, gate, classes, its own flags) with `schedule`'s flags,
    into runs/<out_name>."""
    head = f" --head {variant.head.value}" if variant.head is not CENTER else ""
    classes = " --seven-classes" if variant.seven_classes else ""
    extra = f" {variant.train_args}" if variant.train_args else ""
    return (f"python main.py train --preset {preset}{head} --fusion {variant.fusion.value} --gate {variant.gate.value}"
            f"{classes} {schedule}{extra} --out runs/{out_name}")


def publish_command(variant: Variant, seed: int = 0) -> str:
    """The command that copies the finished run of `train_command` into the zoo."""
    return (f"python -c \"from lirafusion.zoo import publish; publish('runs/{run_name(variant, seed)}', "
            f"'{variant.name}', seed={seed})\"")


def publish(run_dir: str | Path, name: str, zoo: Path = ZOO_DIR, seed: int = 0) -> Path:
    """Copy a finished run's checkpoint, log, config and final validation metrics into the zoo: the variant's
    folder for seed 0, its `seed<k>/` subfolder for another seed (`checkpoint_dir`)."""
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
    trained_seed = read_checkpoint_meta(meta).extra.get("train", {}).get("seed")
    if trained_seed is not None and trained_seed != seed:
        raise ValueError(f"{meta}: the run was trained with seed {trained_seed}, not {seed}")
    out = Path(zoo) / name if seed == 0 else Path(zoo) / name / f"{SEED_PREFIX}{seed}"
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
