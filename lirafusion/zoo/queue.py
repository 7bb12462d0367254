"""The zoo's training queue (`main.py queue`): a run list in a file, run a few at a time, resumable.

The run list (assets/zoo_queue.txt) has one run a line, `#` comments:

    study lo            the convergence study's run of a variant (seed 0), see below
    lo 1                a zoo run: variant, seed

Every run is a `main.py train` process of its own, one torch thread each (`--parallel` of them side by
side: the two cores here), logging to runs/logs/<run>.out. Nothing is kept in memory between runs: what
is done is read back from the folders, so stopping the queue (or losing the machine) and starting it
again resumes every run from its last finished epoch, and skips what is already published.

The convergence study (docs/design.md §1 "Zoo schedule"): each study run trains at the zoo's constant lr
with GT paste (`zoo.schedule.zoo_schedule(head, None)`), one epoch per step of the queue, validated every epoch,
its state kept per epoch. A run is flat at the first epoch e where its NDS gained less than
`StudyRule.min_gain` a epoch over the last `window` epochs. Once every study run is flat (or reached
`max_epochs`), the study's length N is the largest flat epoch: the queue writes it into the study file
(zoo.schedule.STUDY_FILE), and that is the zoo's schedule from then on (zoo.schedule.ZOO_SCHEDULE). Each study run is then
forked at its epoch-N state into the zoo's seed-0 run folder, which finishes the schedule (FINAL_EPOCHS at
lr / 10 without paste): the study's runs are the zoo's seed-0 lo and full_cs. Zoo runs wait for the study.

A finished zoo run is published (`zoo.store.publish`) and, with `--commit`, committed with git, path by path.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import logging
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import torch

from lirafusion.errors import DataFileError, LiraFusionError, RunFolderError
from lirafusion.eval.validation import ValidationResult, read_history, write_history
from lirafusion.files import TEXT_CAP, atomic_write_json, atomic_write_text, read_json, read_text
from lirafusion.model.checkpoint_files import checkpoint_paths, read_checkpoint_meta
from lirafusion.run_files import HISTORY_FILE, RUN_CONFIG, RUN_LOG, STATE_FILE
from lirafusion.train import device_name, load_state
from lirafusion.zoo import costs, schedule, store, variants

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parent.parent.parent
QUEUE_FILE = schedule.QUEUE_FILE
RUNS_DIR = REPO / "runs"
STUDY_PREFIX = "study-"
EPOCH_STATE = "state-epoch{}.pt"  # a study run's state after each epoch (the fork point is picked late)
FORK_MARKER = "forked_from.json"  # in a zoo run folder started from a study run's state
POLL_S = 5.0


@dataclass(frozen=True)
class StudyRule:
    """When a study run counts as converged: over the last `window` epochs its NDS rose by less than
    `min_gain` a epoch (0.003 = the issue's 0.3 NDS points). One epoch alone is too noisy at a constant lr:
    the window averages two."""

    min_gain: float = 0.003
    window: int = 2
    min_epochs: int = 4  # never shorter than this (the first zoo's 3 epochs had every loss still falling)
    max_epochs: int = 16  # a run not flat by then counts as flat here (the study file says which)

    def flat_epoch(self, nds: list[float]) -> int | None:
        """The first epoch (1-based) at which `nds` (one value an epoch, from epoch 1) is flat, else None."""
        for e in range(max(self.window + 1, self.min_epochs), len(nds) + 1):
            if (nds[e - 1] - nds[e - 1 - self.window]) / self.window < self.min_gain:
                return e
        return None


@dataclass(frozen=True)
class QueuedRun:
    variant: variants.Variant
    seed: int
    study: bool
    line: int  # in the queue file, for messages

    @property
    def name(self) -> str:
        return f"{STUDY_PREFIX}{self.variant.name}" if self.study else schedule.run_name(self.variant, self.seed)


# The seeds `main.py train --seed` takes (numpy, torch and the data order all take them).
MAX_SEED = 2**31 - 1


def read_queue(path: Path) -> list[QueuedRun]:
    """The runs a queue file lists, in order; a bad line is an error naming the file and the line. The file is
    read through the bounded opener (`lirafusion.files`): a FIFO, a device or a folder is refused unread, and
    so is a file that is not UTF-8 or lists no run."""
    text = read_text(path, "queue file", TEXT_CAP)
    runs: list[QueuedRun] = []
    for n, raw in enumerate(text.splitlines(), 1):
        words = raw.split("#", 1)[0].split()
        if not words:
            continue
        try:
            if len(words) != 2:
                raise ValueError("expected `study <variant>` or `<variant> <seed>`")
            if words[0] == "study":
                run = QueuedRun(variants.variant_named(words[1]), 0, True, n)
                if run.variant.train_args or run.variant.seven_classes:
                    raise ValueError("a study run is one of the plain 10-class variants (no extra training flags)")
            else:
                if not (words[1].isascii() and words[1].isdigit()):
                    raise ValueError(f"seed {words[1]!r} is not a non-negative integer")
                if int(words[1]) > MAX_SEED:
                    raise ValueError(f"seed {words[1]} is out of range (0 .. {MAX_SEED})")
                run = QueuedRun(variants.variant_named(words[0]), int(words[1]), False, n)
        except ValueError as e:
            raise DataFileError(Path(path), f"line {n}: {raw.strip()!r}: {e}") from None
        if any(r.name == run.name for r in runs):
            raise DataFileError(Path(path), f"line {n}: {run.name} is listed twice")
        if not run.study and run.seed == 0 and any(r.study and r.variant == run.variant for r in runs):
            raise DataFileError(Path(path), f"line {n}: seed 0 of {run.variant.name} is its study run's")
        runs.append(run)
    if not runs:
        raise DataFileError(Path(path), "queue file lists no runs (one `<variant> <seed>` or `study <variant>` a line)")
    return runs


# ----- what the folders say ---------------------------------------------------------------------------


def history_of(run_dir: Path) -> list[ValidationResult]:
    path = run_dir / HISTORY_FILE
    return read_history(path) if path.exists() else []


def trained_epochs(run_dir: Path) -> int:
    """Epochs a run folder has finished and validated (the study validates every epoch)."""
    return len(history_of(run_dir))


def finished_run(run_dir: Path, command: str) -> bool:
    """Whether a run folder holds the finished checkpoint of `command`'s schedule (its epochs, validated)."""
    weights, meta = checkpoint_paths(run_dir / "model")
    if not (weights.exists() and meta.exists()):
        return False
    epochs = int(_flag(command, "--epochs"))
    extra = read_checkpoint_meta(meta).extra
    return extra.get("val", {}).get("epoch") == epochs and extra.get("train", {}).get("epochs") == epochs


def published(run: QueuedRun, command: str, zoo_dir: Path) -> bool:
    """Whether the zoo holds this run, trained with `command`'s schedule (not an older zoo model)."""
    d = store.checkpoint_dir(run.variant, zoo_dir, run.seed)
    if d is None:
        return False
    try:
        train = read_checkpoint_meta(d / "model.json").extra.get("train", {})
    except (OSError, ValueError):
        return False
    return (train.get("epochs") == int(_flag(command, "--epochs")) and train.get("seed") == run.seed
            and train.get("schedule") == "step" and train.get("paste_epochs") == int(_flag(command, "--paste-epochs")))


def _flag(command: str, flag: str) -> str:
    words = shlex.split(command)
    return words[words.index(flag) + 1]


# ----- the study ----------------------------------------------------------------------------------


@dataclass
class Study:
    """The convergence study's state, read from its run folders and written to `study_file`."""

    runs: list[QueuedRun]
    runs_dir: Path
    study_file: Path
    rule: StudyRule

    def curves(self) -> dict[str, list[ValidationResult]]:
        return {r.variant.name: history_of(self.runs_dir / r.name) for r in self.runs}

    @staticmethod
    def nds(history: list[ValidationResult]) -> list[float]:
        """A run's val NDS per epoch (an undefined one counts as 0)."""
        return [h.nd_score or 0.0 for h in history]

    def decided(self) -> int | None:
        return schedule.study_body_epochs(self.study_file)

    def decide(self) -> int | None:
        """The study's length once every run is flat (or at the cap), else None."""
        flats = []
        for hist in self.curves().values():
            nds = self.nds(hist)
            flat = self.rule.flat_epoch(nds)
            if flat is None and len(nds) >= self.rule.max_epochs:
                flat = self.rule.max_epochs
            if flat is None:
                return None
            flats.append(flat)
        return max(flats) if flats else None

    def write(self, body_epochs: int | None) -> None:
        """The study file: every run's curve, its flat epoch and (once decided) the length picked."""
        runs = {}
        for name, hist in self.curves().items():
            nds = self.nds(hist)
            runs[name] = {"epochs": [h.epoch for h in hist], "NDS": nds, "mAP": [h.mean_ap or 0.0 for h in hist],
                          "flat_epoch": self.rule.flat_epoch(nds), "threads": sorted({h.threads for h in hist if h.threads})}
        out = {"rule": dataclasses.asdict(self.rule), "final_epochs": schedule.FINAL_EPOCHS,
               "schedule": schedule.zoo_schedule(variants.CENTER, None), "runs": runs, "body_epochs": body_epochs,
               "written": f"{datetime.now(UTC):%Y-%m-%d %H:%M UTC}"}
        if body_epochs is not None:
            out["zoo_schedule"] = schedule.zoo_schedule(variants.CENTER, body_epochs)
        atomic_write_json(self.study_file, out, indent=2)

    def kept_dir(self, run: QueuedRun) -> Path:
        return self.study_file.parent / run.variant.name

    def committed_epochs(self, run: QueuedRun) -> int:
        """Epochs of a study run's curve kept beside the study file (committed), 0 without one."""
        path = self.kept_dir(run) / HISTORY_FILE
        return len(read_history(path)) if path.exists() else 0

    def keep(self, run: QueuedRun) -> list[Path]:
        """Copy a study run's curve and log beside the study file (committed; the run folder is not); the
        paths written."""
        src, dst = self.runs_dir / run.name, self.kept_dir(run)
        dst.mkdir(parents=True, exist_ok=True)
        written = []
        for f in (HISTORY_FILE, RUN_LOG, RUN_CONFIG):
            if (src / f).exists():
                shutil.copyfile(src / f, dst / f)
                written.append(dst / f)
        return written


def snapshot(study_dir: Path) -> int:
    """Keep a study run's state after its last validated epoch (EPOCH_STATE), once; that epoch."""
    epochs = trained_epochs(study_dir)
    kept = study_dir / EPOCH_STATE.format(epochs)
    if epochs and not kept.exists():
        state = study_dir / STATE_FILE
        saved = int(load_state(state)["epoch"])
        if saved != epochs:  # killed while validating: its resume validates first, the next call keeps it
            log.info("queue: %s is of epoch %d, validated %d; not kept yet", state, saved, epochs)
            return epochs
        tmp = kept.with_suffix(".tmp")
        shutil.copyfile(state, tmp)
        tmp.rename(kept)
    return epochs


def fork(study_dir: Path, run_dir: Path, epoch: int) -> None:
    """Start a zoo run folder from a study run's state after `epoch`: its state, its history and log up to
    that epoch. The zoo run then resumes there with the zoo's schedule."""
    state = study_dir / EPOCH_STATE.format(epoch)
    if not state.exists():
        raise FileNotFoundError(f"{state}: the study run's state after epoch {epoch} is missing; cannot fork")
    tmp = run_dir.with_name(run_dir.name + ".fork")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shutil.copyfile(state, tmp / STATE_FILE)
    write_history(tmp / HISTORY_FILE, [h for h in history_of(study_dir) if h.epoch is not None and h.epoch <= epoch])
    lines, marker = [], f"validation epoch {epoch}:"
    for line in (study_dir / RUN_LOG).read_text().splitlines(keepends=True):
        lines.append(line)
        if marker in line:
            break
    atomic_write_json(tmp / FORK_MARKER, {"study_run": str(study_dir), "epoch": epoch})
    (tmp / RUN_LOG).write_text("".join(lines) + f"{datetime.now(UTC):%Y-%m-%d %H:%M:%S} forked from "
                               f"{study_dir} after epoch {epoch} (the convergence study's length)\n")
    tmp.rename(run_dir)


# ----- running ------------------------------------------------------------------------------------


@dataclass
class Job:
    run: QueuedRun
    command: str
    process: subprocess.Popen
    started: float
    out: Path
    lock: int  # the run's lock file, held while its process runs


def run_lock(runs_dir: Path, name: str) -> int | None:
    """Take a run's lock (runs/locks/<run>.lock, flock), or None when another queue (or anything holding it,
    e.g. `flock runs/locks/<run>.lock ...` around a run started by hand) is training that run."""
    locks = runs_dir / "locks"
    locks.mkdir(parents=True, exist_ok=True)
    fd = os.open(locks / f"{name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _spawn(run: QueuedRun, command: str, runs_dir: Path, threads: int, lock: int) -> Job:
    logs = runs_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    out = logs / f"{run.name}.out"
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    argv = [sys.executable, *shlex.split(command)[1:]]
    log.info("queue: starting %s: %s", run.name, command)
    with open(out, "ab") as f:
        f.write(f"\n==== {datetime.now(UTC):%Y-%m-%d %H:%M:%S} {command}\n".encode())
        # The child inherits the lock: a queue stopped without its runs leaves them locked while they train.
        # Its own process group (with its data-loading workers): `queue --pause` stops the group, nothing else.
        process = subprocess.Popen(argv, cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT, pass_fds=(lock,),
                                   start_new_session=True)
    write_pid_file(runs_dir, run.name, process.pid, argv)
    return Job(run, command, process, time.monotonic(), out, lock)


# ----- pausing the runs (`main.py queue --pause` / `--resume`) --------------------------------------


def _locks(runs_dir: Path) -> Path:
    return Path(runs_dir) / "locks"


def pid_path(runs_dir: Path, name: str) -> Path:
    """A running run's process group and command, beside its lock (runs/locks/<run>.pid)."""
    return _locks(runs_dir) / f"{name}.pid"


def write_pid_file(runs_dir: Path, name: str, pgid: int, argv: list[str]) -> None:
    atomic_write_json(pid_path(runs_dir, name), {"pgid": pgid, "argv": list(argv)})


@dataclass(frozen=True)
class RunningRun:
    name: str
    pgid: int  # its process group: the training process and its data-loading workers


def _lock_held(runs_dir: Path, name: str) -> bool:
    fd = run_lock(runs_dir, name)
    if fd is None:
        return True
    os.close(fd)
    return False


def _cmdline(pid: int) -> list[str] | None:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return raw.decode(errors="replace").split("\0")[:-1]


def running_runs(runs_dir: Path) -> list[RunningRun]:
    """The runs training now, by their pid files: only those whose run lock is held and whose process still
    runs the recorded command (a stale file, or a pid the system gave to another program, is never signalled)."""
    locks = _locks(runs_dir)
    if not locks.is_dir():
        return []
    out = []
    for p in sorted(locks.glob("*.pid")):
        name = p.name.removesuffix(".pid")
        try:
            doc = read_json(p, "run pid file")
            pgid, argv = doc["pgid"], doc["argv"]
            if not isinstance(pgid, int) or isinstance(pgid, bool) or pgid <= 1 or not isinstance(argv, list):
                raise ValueError("pgid / argv of the wrong kind")
        except (LiraFusionError, KeyError, TypeError, ValueError) as e:
            log.warning("queue: %s: not a run's pid file (%s); skipped", p, e)
            continue
        if _lock_held(runs_dir, name) and _cmdline(pgid) == argv:
            out.append(RunningRun(name, pgid))
    return out


def signal_runs(runs_dir: Path, pause: bool) -> list[str]:
    """SIGSTOP (pause) or SIGCONT every running run's process group; the names signalled. Each pause and
    resume is recorded beside the run's lock, so measured epoch times leave the stopped time out (costs.py)."""
    done = []
    for r in running_runs(runs_dir):
        try:
            os.killpg(r.pgid, signal.SIGSTOP if pause else signal.SIGCONT)
        except ProcessLookupError:  # ended meanwhile
            continue
        record = costs.pauses_path(_locks(runs_dir), r.name)
        before = read_text(record, "pause record", TEXT_CAP) if record.exists() else ""
        atomic_write_text(record, before + json.dumps({"event": "pause" if pause else "resume", "time": time.time()}) + "\n")
        done.append(r.name)
    return done


def git_commit(paths: list[Path], message: str) -> None:
    """Commit just these paths (whatever else is staged or edited stays as it is)."""
    rel = [str(Path(p).resolve().relative_to(REPO)) for p in paths if Path(p).exists()]
    if not rel:
        return
    done = subprocess.run(["git", "add", "--", *rel], cwd=REPO, check=False)
    if done.returncode == 0:
        done = subprocess.run(["git", "commit", "-q", "-m", message, "--", *rel], cwd=REPO, check=False)
    if done.returncode != 0:
        log.warning("queue: git commit of %s failed (exit %d); the files stay in place", rel, done.returncode)


@dataclass
class Queue:
    runs: list[QueuedRun]
    runs_dir: Path = RUNS_DIR
    zoo_dir: Path = store.ZOO_DIR
    study_file: Path = schedule.STUDY_FILE
    rule: StudyRule = StudyRule()
    preset: str = store.ZOO_PRESET
    parallel: int = 2
    threads: int = 1
    workers: int = 1
    commit: bool = False
    curves_png: Path | None = None
    extra_args: str = ""  # appended to every `main.py train` (another --dataroot, splits, batch size)

    def __post_init__(self) -> None:
        self.study = Study([r for r in self.runs if r.study], self.runs_dir, self.study_file, self.rule)
        self.failed: set[str] = set()
        self._figures: dict[variants.Variant, costs.StepCost | None] = {}  # `_figure`, once per queue
        self._own_figures: dict[variants.Variant, costs.StepCost | None] = {}

    # What each run does next: a command, or None (done, or waiting).
    def next_command(self, run: QueuedRun) -> str | None:
        body = self.study.decided()
        target = None
        if body is not None:
            target = self._here(schedule.train_command(run.variant, self.preset, run.seed, body_epochs=body))
            if published(run, target, self.zoo_dir):
                return None  # also a study run whose folders are gone (another machine): nothing to redo
        if run.study:
            study_dir = self.runs_dir / run.name
            done = trained_epochs(study_dir)
            committed = self.study.committed_epochs(run)
            if done < committed:
                raise RunFolderError(f"{study_dir}: {done} epochs, but the committed study "
                                     f"({self.study.kept_dir(run)}) has {committed}; restore the run folder, or "
                                     f"remove {self.study.kept_dir(run)} and {self.study_file} to study afresh")
            forked = self._forked(run)
            if body is None and done < self.rule.max_epochs or body is not None and done < body and not forked:
                return self.study_command(run, done + 1)  # one more epoch of the study
            if body is None:
                return None  # at the cap: waits for the other study runs
        return target  # None: zoo runs wait for the study's length

    def _forked(self, run: QueuedRun) -> bool:
        """Whether a study run's zoo folder exists as its fork; another folder in that place is an error."""
        d = self.runs_dir / schedule.run_name(run.variant, 0)
        if not d.exists():
            return False
        if not (d / FORK_MARKER).exists():
            raise RunFolderError(f"{d}: a run folder that is not the convergence study's fork sits where the study "
                                 f"forks {run.variant.name}'s seed 0; move it away")
        return True

    def study_command(self, run: QueuedRun, epochs: int) -> str:
        """A study run trained to `epochs`: the zoo's open-ended schedule (constant lr, paste throughout)."""
        flags = f"{schedule.zoo_schedule(run.variant.head, None, 0)} --epochs {epochs}"
        return self._here(schedule.variant_command(run.variant, self.preset, flags, run.name))

    def _here(self, command: str) -> str:
        """A zoo command as this queue runs it: its workers and extra flags, into its runs folder."""
        head, _, out = command.rpartition(" --out ")
        return f"{head} --workers {self.workers}{self._extra} --out {self._runs_arg}/{Path(out).name}"

    @property
    def _extra(self) -> str:
        return f" {self.extra_args}" if self.extra_args else ""

    @property
    def _runs_arg(self) -> str:
        """runs_dir as the commands spell it: relative to the repository when inside it."""
        try:
            return str(Path(self.runs_dir).resolve().relative_to(REPO))
        except ValueError:
            return str(Path(self.runs_dir).resolve())

    def _out_dir(self, command: str) -> Path:
        return self.runs_dir / Path(_flag(command, "--out")).name

    def finish(self, job: Job) -> None:
        """After a run's process ended: keep a study epoch, decide the study, or publish a zoo run."""
        run, code = job.run, job.process.returncode
        if code != 0:
            log.error("queue: %s failed (exit %d); see %s. It is skipped until the queue is started again",
                      run.name, code, job.out)
            self.failed.add(run.name)
            return
        out_dir = self._out_dir(job.command)
        if run.study and out_dir.name == run.name:
            epochs = snapshot(out_dir)
            if epochs < int(_flag(job.command, "--epochs")):  # ended well without its epoch: never loop on it
                log.error("queue: %s exited 0 at %d validated epochs, short of %s; see %s. Skipped until the "
                          "queue is started again", run.name, epochs, _flag(job.command, "--epochs"), job.out)
                self.failed.add(run.name)
                return
            kept = self.study.keep(run)
            body = self.study.decided() or self.study.decide()  # once picked, the length stays
            self.study.write(body)
            written = [*kept, self.study_file]
            if self.curves_png is not None:
                written += self._plot()
            log.info("queue: study %s at epoch %d (NDS %s)%s", run.variant.name, epochs,
                     history_of(out_dir)[-1].nd_score,
                     f"; the study picked {body} epochs" if body else "")
            if self.commit:
                git_commit(written, f"convergence study: {run.variant.name} epoch {epochs}"
                           + (f"; the zoo schedule is {body} + {schedule.FINAL_EPOCHS} epochs" if body else ""))
            return
        if finished_run(out_dir, job.command):
            dst = store.publish(out_dir, run.variant.name, self.zoo_dir, run.seed)
            log.info("queue: %s published to %s", run.name, dst)
            if self.commit:
                val = history_of(out_dir)[-1]
                git_commit([dst], f"zoo: {run.variant.name} seed {run.seed} trained ({self.study.decided()}"
                           f" + {schedule.FINAL_EPOCHS} epochs): val NDS {val.nd_score} mAP {val.mean_ap}")
        else:
            log.error("queue: %s exited 0 without a finished checkpoint of its schedule in %s; see %s. Skipped "
                      "until the queue is started again", run.name, out_dir, job.out)
            self.failed.add(run.name)

    def _plot(self) -> list[Path]:
        dirs = [str(self.runs_dir / r.name) for r in self.study.runs if (self.runs_dir / r.name / RUN_LOG).exists()]
        script = REPO / "benchmarks" / "training_curves.py"
        done = subprocess.run([sys.executable, str(script), *dirs, "--study", str(self.study_file),
                               "--png", str(self.curves_png)], cwd=REPO,
                              capture_output=True, text=True, check=False)
        if done.returncode != 0:
            log.warning("queue: the curves were not drawn: %s", done.stderr.strip()[-500:])
            return []
        return [self.curves_png]

    def prepare(self, run: QueuedRun) -> None:
        """Before a study run's next step: keep its last epoch's state (a run trained by another queue, or
        by hand, has none yet), and once the study picked its length, fork the zoo run from it."""
        if run.study and (self.runs_dir / run.name / STATE_FILE).exists():
            snapshot(self.runs_dir / run.name)
        body = self.study.decided()
        if run.study and body is not None:
            run_dir = self.runs_dir / schedule.run_name(run.variant, 0)
            if not run_dir.exists() and trained_epochs(self.runs_dir / run.name) >= body:
                fork(self.runs_dir / run.name, run_dir, body)

    def run(self) -> int:
        """Run until every run is done or waits on a failed one; 0 when everything finished, 1 otherwise.

        One run's trouble (a bad folder, a failed publish) fails that run, logged, and the queue goes on."""
        jobs: list[Job] = []
        try:
            while True:
                if not any(j.run.study for j in jobs):
                    self._decide()  # also after study epochs no queue saw end (a queue stopped before its runs)
                busy = {j.run.name for j in jobs}
                for run in self.runs:
                    if len(jobs) >= self.parallel:
                        break
                    if run.name in busy or run.name in self.failed:
                        continue
                    lock = run_lock(self.runs_dir, run.name)
                    if lock is None:
                        continue  # trained elsewhere right now
                    cmd = None
                    try:
                        self.prepare(run)
                        cmd = self.next_command(run)
                    except Exception as e:  # noqa: BLE001 - one run's trouble must not stop the others
                        self._fail(run, e)
                    if cmd is None:
                        os.close(lock)
                        continue
                    jobs.append(_spawn(run, cmd, self.runs_dir, self.threads, lock))
                    busy.add(run.name)
                if not jobs and not self._held_elsewhere():
                    break
                time.sleep(POLL_S)
                for job in [j for j in jobs if j.process.poll() is not None]:
                    jobs.remove(job)
                    pid_path(self.runs_dir, job.run.name).unlink(missing_ok=True)
                    log.info("queue: %s ended (exit %d) after %.0f s", job.run.name, job.process.returncode,
                             time.monotonic() - job.started)
                    try:
                        self.finish(job)
                    except Exception as e:  # noqa: BLE001 - e.g. a publish refused: that run fails, logged
                        self._fail(job.run, e)
                    finally:
                        os.close(job.lock)
        except KeyboardInterrupt:
            log.warning("queue: interrupted; stopping %d run(s) (each resumes from its last epoch)", len(jobs))
            for job in jobs:
                job.process.terminate()
                try:
                    os.killpg(job.process.pid, signal.SIGCONT)  # a paused run gets its SIGTERM only once resumed
                except ProcessLookupError:
                    pass
            for job in jobs:
                job.process.wait()
                pid_path(self.runs_dir, job.run.name).unlink(missing_ok=True)
            raise
        waiting = [r.name for r in self.runs if r.name not in self.failed and not self._done(r)]
        if self.failed or waiting:
            log.warning("queue: stopped with %d failed (%s) and %d waiting (%s)", len(self.failed),
                        ", ".join(sorted(self.failed)), len(waiting), ", ".join(waiting[:6]))
            return 1
        log.info("queue: every run is done")
        return 0

    def _fail(self, run: QueuedRun, error: Exception) -> None:
        log.error("queue: %s: %s: %s. It is skipped until the queue is started again", run.name,
                  type(error).__name__, error)
        self.failed.add(run.name)

    def _decide(self) -> None:
        """Write the study's length once its runs' curves are flat (no-op while undecided or decided)."""
        if self.study.runs and self.study.decided() is None:
            body = self.study.decide()
            if body is not None:
                self.study.write(body)
                log.info("queue: the convergence study picked %d epochs", body)
                if self.commit:
                    git_commit([self.study_file], f"convergence study: the zoo schedule is {body} + "
                               f"{schedule.FINAL_EPOCHS} epochs")

    def _done(self, run: QueuedRun) -> bool:
        """Published at the study's schedule (a run waiting for an undecided study is not done)."""
        try:
            return self.study.decided() is not None and self.next_command(run) is None
        except (LiraFusionError, OSError, ValueError):
            return False

    def _held_elsewhere(self) -> bool:
        """Whether a run this queue could still do is locked by another process (then wait for it)."""
        for run in self.runs:
            if run.name in self.failed:
                continue
            lock = run_lock(self.runs_dir, run.name)
            if lock is None:
                return True
            os.close(lock)
        return False

    # ----- where each run stands, and what it costs (`main.py queue --status`) -----

    def run_status(self, run: QueuedRun) -> RunStatus:
        """Where one run stands, its measured and estimated core-minutes (`costs`). Never raises: a run whose
        folders cannot be read is a status saying why (a warning), and the others are still told."""
        try:
            return self._run_status(run)
        except (LiraFusionError, OSError, ValueError) as e:
            problem = (str(e).splitlines() or [type(e).__name__])[0]
            try:
                measured = self._measured(run, None)
                committed = self.study.committed_epochs(run) if run.study else 0
                done = trained_epochs(self.runs_dir / run.name) if committed else 0
            except (LiraFusionError, OSError, ValueError):
                measured, committed, done = None, 0, 0
            if isinstance(e, RunFolderError) and committed > done:  # a fresh clone: the study's folder is elsewhere
                return RunStatus(run.name, f"study: {committed} epochs committed, {done} here", measured, None,
                                 problem=f"restore {store.display_path(self.runs_dir / run.name)} to go on (the queue "
                                         "never restarts a committed study)")
            log.warning("queue: %s: %s", run.name, problem)
            return RunStatus(run.name, "cannot tell", measured, None, problem=problem)

    def _run_status(self, run: QueuedRun) -> RunStatus:
        body = self.study.decided()
        cmd = self.next_command(run)
        measured = self._measured(run, cmd)
        figure = self._figure(run.variant)

        def left(epochs: int, validations: int, bound: bool = False, where: str = "") -> RunStatus:
            est = figure.core_minutes(epochs, validations) if figure is not None else None
            return RunStatus(run.name, where, measured, est, bound, figure)

        if run.study and (body is None or cmd is not None and self._out_dir(cmd).name == run.name):
            hist = history_of(self.runs_dir / run.name)
            where = f"study: {len(hist)} epochs" + (f", NDS {hist[-1].nd_score:.4f}" if hist else "")
            if body is None:  # open-ended: to the cap at most, then the zoo run's last epoch
                rest = self.rule.max_epochs - len(hist)
                return left(rest + schedule.FINAL_EPOCHS, rest + 1, bound=True, where=where)
            return left(body - len(hist) + schedule.FINAL_EPOCHS, body - len(hist) + 1, where=where)
        if cmd is None and body is None:  # its length is the study's: at most the cap, validated once
            return left(self.rule.max_epochs + schedule.FINAL_EPOCHS, 1, bound=True,
                        where="waits for the convergence study")
        if cmd is None:
            return RunStatus(run.name, "published", measured, 0.0)
        total, every = int(_flag(cmd, "--epochs")), int(_flag(cmd, "--val-every"))
        done = measured.epochs_done if measured is not None and self._out_dir(cmd).exists() else 0
        vals = sum(1 for e in range(done + 1, total + 1) if e % every == 0 or e == total)
        return left(total - done, vals, where=f"{done} of {total} epochs" if done else "not started")

    def _measured(self, run: QueuedRun, cmd: str | None) -> costs.MeasuredLog | None:
        """The run's own training log: its run folder's, else (published, or a fresh clone) the committed one."""
        folders = [self._out_dir(cmd)] if cmd is not None else []
        folders += [self.runs_dir / run.name]
        if run.study:
            folders.append(self.study.kept_dir(run))
        committed = store.checkpoint_dir(run.variant, self.zoo_dir, run.seed)
        if committed is not None and cmd is None and self.study.decided() is not None:  # published by this queue
            folders.append(committed)
        for d in folders:
            if (d / RUN_LOG).exists():
                return costs.measure_run(d, _locks(self.runs_dir))
        return None

    def _figure(self, variant: variants.Variant) -> costs.StepCost | None:
        """The variant's measured cost per step (`costs.StepCost`): its own runs' logs, this machine's first,
        then the committed ones; else the nearest measured variant's (same head and radar, then same head)."""
        if variant not in self._figures:
            own = self._own_figure(variant)
            if own is None:
                ranked = sorted((v for v in variants.KNOWN_VARIANTS if v != variant),
                                key=lambda v: (v.head is not variant.head, v.fusion.uses_radar != variant.fusion.uses_radar))
                for v in ranked:
                    other = self._own_figure(v)
                    if other is not None:
                        own = dataclasses.replace(other, borrowed_from=v.name)
                        break
            self._figures[variant] = own
        return self._figures[variant]

    def _own_figure(self, variant: variants.Variant) -> costs.StepCost | None:
        if variant in self._own_figures:
            return self._own_figures[variant]
        folders = []
        if Path(self.runs_dir).is_dir():
            folders += sorted(d for d in Path(self.runs_dir).iterdir() if d.is_dir() and (
                d.name in (variant.name, f"{STUDY_PREFIX}{variant.name}")
                or d.name.startswith(f"{variant.name}-{store.SEED_PREFIX}")))
        folders.append(self.study_file.parent / variant.name)
        folders += list(store.seed_dirs(variant, self.zoo_dir).values())
        # A log that does not name its device (the first zoo's: another machine, bf16) is no figure for here.
        found = [c for d in folders if (d / RUN_LOG).exists()
                 and (m := costs.measure_run(d, _locks(self.runs_dir))) is not None and (c := costs.step_cost(m))
                 and c.device != "?"]
        here = [c for c in found if c.device == _THIS_DEVICE]  # the same CPU first: another's steps cost otherwise
        self._own_figures[variant] = (here or found or [None])[0]
        return self._own_figures[variant]

    def status(self) -> list[str]:
        """One line a run: where it stands and its core-minutes, measured and estimated; then the total left
        and where each estimate's figure comes from (for `main.py queue --status`)."""
        lines, total, bound, unknown, figures = [], 0.0, False, [], {}
        for run in self.runs:
            st = self.run_status(run)
            lines.append(st.line())
            if st.left is None and st.where != "published":
                unknown.append(run.name)
            elif st.left:
                total += st.left
                bound |= st.upper_bound
            if st.figure is not None and st.left:
                figures[run.variant.name] = st.figure
        le = "≤ " if bound else ""
        lines.append(f"total left: est. {le}{total:.0f} core-min ({le}{total / 60:.1f} core-hours) over "
                     f"{len(self.runs) - len(unknown)} runs" + (
                         f"; not estimated: {', '.join(unknown)}" if unknown else ""))
        if bound:
            lines.append(f"  (≤: runs waiting for the convergence study are estimated at its cap, "
                         f"{self.rule.max_epochs} + {schedule.FINAL_EPOCHS} epochs)")
        by_figure: dict[str, list[str]] = {}
        for name, f in figures.items():
            by_figure.setdefault(f.describe(), []).append(name)
        for figure, names in by_figure.items():
            lines.append(f"  estimated for {', '.join(names)}: {figure}")
        return lines


_THIS_DEVICE = device_name(torch.device("cpu"))


@dataclass(frozen=True)
class RunStatus:
    """One run of the queue as `--status` tells it."""

    name: str
    where: str
    measured: costs.MeasuredLog | None  # its own training log, measured
    left: float | None  # estimated core-minutes still to spend; None: not estimated
    upper_bound: bool = False  # estimated to the convergence study's cap (its length is not picked yet)
    figure: costs.StepCost | None = None  # what the estimate is made of
    problem: str | None = None  # why where it stands cannot be told

    def line(self) -> str:
        cost = [f"measured {self.measured.core_minutes:.0f} core-min" if self.measured and self.measured.epochs
                else "measured -"]
        if self.left is None:
            cost.append("est. - left" + (" (no measured run to go by)" if self.problem is None else ""))
        elif self.left:
            cost.append(f"est. {'≤ ' if self.upper_bound else ''}{self.left:.0f} core-min left")
        where = self.where if self.problem is None else f"{self.where}: {self.problem}"
        return f"{self.name:<28} {where:<36} {'; '.join(cost)}"


def load_queue(path: Path = QUEUE_FILE, **kwargs) -> Queue:
    return Queue(read_queue(path), **kwargs)

