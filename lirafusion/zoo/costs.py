"""What a zoo run costs, in core-minutes: measured from a training log, or estimated from another run's.

`main.py queue --status` prints both (docs/design.md §1 "Zoo schedule"). A core-minute is a minute of one
torch thread: a run's wall seconds of each epoch (and of each validation) times the torch threads its log
line names, as `lirafusion/train.py` logs them:

    ... training lite/lo/center on 1120 frames (480 val), 280 steps of 4 x 1, ..., device cpu (...), 1 torch threads
    ... epoch 3 done in 566.1 s
    ... validation epoch 3: mAP ... NDS ...          (the validation: from "epoch 3 done" to here)

Time a run spent stopped by `main.py queue --pause` is taken out (the queue records each pause beside the
run's lock, `pauses_path`). An estimate is a measured log's median core-seconds per step, times the steps
left, plus its median validation times the validations left. It assumes a step costs the same core-seconds
at any thread count and on the machine that logged it: the figure says which log and which CPU it is from.
The GT database a dataset's first run builds is not counted.
"""

from __future__ import annotations

import json
import logging
import re
import statistics
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from lirafusion.errors import LiraFusionError
from lirafusion.files import TEXT_CAP, ReadCap, read_text
from lirafusion.run_files import RUN_LOG
from lirafusion.zoo.store import display_path

log = logging.getLogger(__name__)

# A training log is a few MB per epoch at most (one line a step); a zoo run's stays far below this.
LOG_CAP = ReadCap(512 * (1 << 20), "a training log")

_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) ")
_TRAINING = re.compile(r"training \S+ on (\d+) frames \(\d+ val\), \d+ steps of (\d+) x (\d+)")
# Both optional: the first zoo's logs name neither the CPU nor the threads (one thread each, README).
_DEVICE = re.compile(r", device (\S+ \(.*?\))(?:, \d+ torch threads|$)")  # "cpu" alone names no CPU
_THREADS = re.compile(r", (\d+) torch threads")
_EPOCH_DONE = re.compile(r"epoch (\d+) done in ([\d.]+) s")
_VALIDATED = re.compile(r"validation epoch (\d+):")
_LATE_VALIDATION = re.compile(r"epoch (\d+) was not validated \(interrupted\): validating it now")


@dataclass(frozen=True)
class LoggedEpoch:
    """One epoch a log says was trained (and, if it was, validated)."""

    epoch: int
    train_s: float  # wall seconds of its steps, pauses taken out
    val_s: float | None  # wall seconds of its validation, None where this log has none
    threads: int
    steps: int  # steps of the epoch: frames // (batch x processes), as the loader drops the last
    device: str


@dataclass(frozen=True)
class MeasuredLog:
    """What one training log says a run cost."""

    path: Path
    epochs: tuple[LoggedEpoch, ...]

    @property
    def core_minutes(self) -> float:
        return sum((e.train_s + (e.val_s or 0.0)) * e.threads for e in self.epochs) / 60

    @property
    def epochs_done(self) -> int:
        """The last epoch this log saw trained (a forked run's log starts with the study's epochs)."""
        return max((e.epoch for e in self.epochs if e.steps), default=0)

    @property
    def device(self) -> str:
        return self.epochs[-1].device if self.epochs else "?"

    @property
    def core_s_per_step(self) -> float | None:
        per = [e.train_s * e.threads / e.steps for e in self.epochs if e.steps > 0]
        return statistics.median(per) if per else None

    @property
    def steps_per_epoch(self) -> int | None:
        return self.epochs[-1].steps if self.epochs else None

    @property
    def core_s_per_validation(self) -> float | None:
        per = [e.val_s * e.threads for e in self.epochs if e.val_s is not None]
        return statistics.median(per) if per else None


def _when(line: str) -> float | None:
    """A log line's time (the logging module's local time) as a Unix time, None for a line without one."""
    m = _STAMP.match(line)
    if m is None:
        return None
    return time.mktime(datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").timetuple()) + int(m.group(2)) / 1000


def _overlap(start: float, end: float, pauses: list[tuple[float, float]]) -> float:
    return sum(max(0.0, min(end, b) - max(start, a)) for a, b in pauses)


def pauses_path(locks: Path, name: str) -> Path:
    """Where the queue records a run's pauses: beside its lock (runs/locks/<run>.pauses), one JSON a line."""
    return Path(locks) / f"{name}.pauses"


def read_pauses(path: Path) -> list[tuple[float, float]]:
    """(start, end) Unix times a run was stopped; a pause not resumed yet lasts until now. A damaged line is
    skipped (a warning): the figure is then an over-count, never an error."""
    if not Path(path).exists():
        return []
    try:
        text = read_text(path, "pause record", TEXT_CAP)
    except LiraFusionError as e:
        log.warning("%s; measured times keep their pauses", e)
        return []
    out: list[tuple[float, float]] = []
    start = None
    for n, line in enumerate(text.splitlines(), 1):
        try:
            doc = json.loads(line)
            kind, t = doc["event"], float(doc["time"])
        except (ValueError, KeyError, TypeError):
            log.warning("%s: line %d is not a pause record; skipped", path, n)
            continue
        if kind == "pause" and start is None:
            start = t
        elif kind == "resume" and start is not None:
            out.append((start, t))
            start = None
    if start is not None:
        out.append((start, time.time()))
    return out


def measure_log(path: Path, pauses: list[tuple[float, float]] = ()) -> MeasuredLog:
    """The epochs a training log records, with their wall times less `pauses`. Raises DataFileError naming the
    file when it cannot be read; lines it does not know are ignored."""
    return measure_text(path, read_text(path, "training log", LOG_CAP), pauses)


def measure_text(path: Path, text: str, pauses: list[tuple[float, float]] = ()) -> MeasuredLog:
    """`measure_log` of a log's text already read (e.g. decompressed), named `path`."""
    epochs: list[LoggedEpoch] = []
    threads, steps, device = 1, 0, "?"
    val_start: tuple[int, float] | None = None  # (epoch, time) its validation began
    pauses = list(pauses)
    for line in text.splitlines():
        t = _when(line)
        if t is None:
            continue
        if m := _TRAINING.search(line):
            frames, batch, world = int(m.group(1)), int(m.group(2)), int(m.group(3))
            steps = frames // max(1, batch * world)
            device = d.group(1) if (d := _DEVICE.search(line)) else "?"
            threads = int(n.group(1)) if (n := _THREADS.search(line)) else 1
        elif m := _EPOCH_DONE.search(line):
            secs = float(m.group(2))
            epochs.append(LoggedEpoch(int(m.group(1)), max(0.0, secs - _overlap(t - secs, t, pauses)), None,
                                      threads, steps, device))
            val_start = (int(m.group(1)), t)
        elif m := _LATE_VALIDATION.search(line):
            val_start = (int(m.group(1)), t)
        elif (m := _VALIDATED.search(line)) and val_start is not None and val_start[0] == int(m.group(1)):
            secs = max(0.0, t - val_start[1] - _overlap(val_start[1], t, pauses))
            done = [i for i, e in enumerate(epochs) if e.epoch == val_start[0]]
            if done:
                e = epochs[done[-1]]
                epochs[done[-1]] = LoggedEpoch(e.epoch, e.train_s, secs, e.threads, e.steps, e.device)
            else:  # validated on resume; its training is in an earlier log
                epochs.append(LoggedEpoch(val_start[0], 0.0, secs, threads, 0, device))
            val_start = None
    return MeasuredLog(Path(path), tuple(epochs))


def measure_run(run_dir: Path, locks: Path | None = None, name: str | None = None) -> MeasuredLog | None:
    """A run folder's training log, measured with the pauses `locks` records under the run's lock name `name`
    (default: the folder's name, which is it for runs/<run>; a pilot's is `pilot-<name>`, a committed seed
    folder's `<variant>-seed<k>`), None without a readable one (a warning)."""
    path = Path(run_dir) / RUN_LOG
    if not path.exists():
        return None
    try:
        pauses = read_pauses(pauses_path(locks, name or Path(run_dir).name)) if locks is not None else []
        return measure_log(path, pauses)
    except LiraFusionError as e:
        log.warning("%s; its cost is not measured", e)
        return None


@dataclass(frozen=True)
class StepCost:
    """A variant's measured cost per step (and per validation), and where the figure comes from."""

    core_s_per_step: float
    steps_per_epoch: int
    core_s_per_validation: float
    source: Path  # the training log measured
    device: str  # the CPU (or GPU) that log ran on
    borrowed_from: str | None = None  # another variant's figure, when this one has no measured run

    def core_minutes(self, epochs: int, validations: int) -> float:
        return (epochs * self.steps_per_epoch * self.core_s_per_step + validations * self.core_s_per_validation) / 60

    def describe(self) -> str:
        whose = f"{self.borrowed_from}'s " if self.borrowed_from else ""
        return (f"{whose}{self.core_s_per_step:.2f} core-s/step x {self.steps_per_epoch} steps/epoch, "
                f"{self.core_s_per_validation / 60:.1f} core-min/validation, from {display_path(self.source)} ({self.device})")


def step_cost(log_: MeasuredLog, borrowed_from: str | None = None) -> StepCost | None:
    """`log_`'s figures as a StepCost, None when it has no trained epoch (or no validation) to go by."""
    per_step, spe, per_val = log_.core_s_per_step, log_.steps_per_epoch, log_.core_s_per_validation
    if per_step is None or not spe or per_val is None:
        return None
    return StepCost(per_step, spe, per_val, log_.path, log_.device, borrowed_from)
