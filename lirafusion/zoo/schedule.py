"""How the zoo's variants are trained: the zoo's schedule (its length the convergence study's) and the
`main.py train` / publish commands of each variant and seed (docs/design.md §1 "Zoo schedule").
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from lirafusion.config import HeadKind
from lirafusion.zoo.store import SEED_PREFIX, ZOO_DIR
from lirafusion.zoo.variants import CENTER, TRANS, Variant

log = logging.getLogger(__name__)

# The zoo's schedule (docs/design.md §1 "Zoo schedule"). Every run: AdamW on the step schedule, a short
# warm-up, then a constant lr with GT paste for `body` epochs, then FINAL_EPOCHS at lr / 10 without paste
# (the paper's 40-epoch shape: decay and paste fade-out at the end). The length `body` is the convergence
# study's (`lirafusion/zoo/queue.py`, `StudyRule`): lo and full_cs are trained epoch by epoch at the
# constant lr, validated every epoch, until their NDS gains under 0.3 points an epoch (mean of the last
# two, from the 4th epoch on); the queue writes the length it found into STUDY_FILE, and from then on
# that is the zoo's schedule.
STUDY_FILE = ZOO_DIR.parent / "convergence" / "study.json"
QUEUE_FILE = ZOO_DIR.parent / "zoo_queue.txt"  # the run list `main.py queue` trains (lirafusion/zoo/queue.py)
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
    return (f"python -c \"from lirafusion.zoo.store import publish; publish('runs/{run_name(variant, seed)}', "
            f"'{variant.name}', seed={seed})\"")
