"""The zoo's training queue (`main.py queue`): the budgeted protocol's run list, a few runs at a time, resumable.

The run list (assets/zoo_queue.txt, written by `schedule.protocol_queue_text`) has one run a line, `#` comments:

    pretrain lo 1              seed 1's lo pretrain (schedule.Stage.PRETRAIN)
    early 1                    a fine-tune from its source (seed 1's lo pretrain; FUTR3D-LR: trans_lo's run);
                               `lo 1` is the control, lo continued as long
    pilot vel02 full_cs 0 --epochs 2 --class-balanced
                               a pilot: that variant's protocol run (`lo-pretrain` for the pretrain stage) with
                               extra or overriding train flags, into runs/pilot/<name>, never published

Each run's command is `schedule.ProtocolRun.command` (docs/design.md §1 "Budgeted protocol"); seed 0's
pretrain validates every epoch (its curve is the pilot's evidence for PRETRAIN_EPOCHS), every other run once
at its end. A fine-tune waits until its source has finished, and starts `--init-from` the source's run folder,
or, where runs/ lacks it (a new machine), from the source's committed checkpoint. A source that failed, or that
is neither in the list nor finished nor committed, fails only the runs that start from it, saying why.

Every run is a `main.py train` process of its own, one torch thread each (`--parallel` of them side by side:
the two cores here), logging to runs/logs/<run>.out. Nothing is kept in memory between runs: what is done is
read back from the folders, so stopping the queue (or losing the machine) and starting it again resumes every
run from its last finished epoch, and skips what is already committed.

When a run ends, it lands (with `--commit`, committed with git, path by path, at once): a fine-tune is
published into the zoo (`zoo.store.publish`: seed 0 the variant's folder, seed k its seed<k>/); a pretrain
into assets/zoo/lo-pretrain[/seed<k>] (the app never toggles it; the fine-tunes of a new machine start from
it); a pilot's train_config.json, metrics and train.log (gzipped when large) into assets/pilot/<name>/.

The convergence study that came before the protocol is over: its curves stay in assets/convergence/ (read by
the report and benchmarks/training_curves.py), and its logs are one of the figures `--status` estimates from.
"""

from __future__ import annotations

import dataclasses
import fcntl
import gzip
import json
import logging
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import torch

from lirafusion.config import DetectorConfig
from lirafusion.errors import DataFileError, LiraFusionError
from lirafusion.eval.validation import ValidationResult, read_history
from lirafusion.files import TEXT_CAP, atomic_write_bytes, atomic_write_json, atomic_write_text, read_json, read_text
from lirafusion.model.checkpoint_files import checkpoint_paths, folder_checkpoint, read_checkpoint_meta
from lirafusion.run_files import HISTORY_FILE, RUN_CONFIG, RUN_LOG, VAL_METRICS_FILE
from lirafusion.train import device_name
from lirafusion.zoo import costs, schedule, store, variants
from lirafusion.zoo.schedule import ProtocolRun, Stage, protocol_run
from lirafusion.zoo.variants import MAX_SEED

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parent.parent.parent
QUEUE_FILE = schedule.QUEUE_FILE
RUNS_DIR = REPO / "runs"
PILOT_DIR = REPO / "assets" / "pilot"  # each pilot's record, committed (runs/pilot/<name> is not)
CONVERGENCE_DIR = schedule.CONVERGENCE_DIR  # the study's committed curves and logs, one folder a variant
PILOT_RECORD = "pilot.json"  # in a pilot's committed folder: its line (variant, seed, flags)
PILOT_PREFIX = "pilot-"  # a pilot's lock and log name: pilot-<name>
LOG_GZIP_BYTES = 1 << 20  # a pilot's train.log over this is committed gzipped (one line a step)
BUDGET_CORE_HOURS = 20.0  # the whole campaign's budget (docs/design.md §1 "Budgeted protocol")
POLL_S = 5.0
_PILOT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_LINES = ("`pretrain lo <seed>`, `<variant> <seed>` or `pilot <name> <variant|lo-pretrain> <seed> [train flags]`")


def pilot_lock_name(name: str) -> str:
    """The lock (and pause record, log) name of the pilot `name`: runs/locks/pilot-<name>.*"""
    return f"{PILOT_PREFIX}{name}"


@dataclass(frozen=True)
class Pilot:
    """A pilot line: its name (runs/pilot/<name>, assets/pilot/<name>) and the train flags it adds or overrides."""

    name: str
    flags: tuple[str, ...]

    def record(self, run: ProtocolRun) -> dict:
        return {"name": self.name, "variant": run.variant.name, "stage": run.stage.value, "seed": run.seed,
                "flags": list(self.flags)}


@dataclass(frozen=True)
class QueuedRun:
    protocol: ProtocolRun
    line: int  # in the queue file, for messages
    pilot: Pilot | None = None

    @property
    def variant(self) -> variants.Variant:
        return self.protocol.variant

    @property
    def seed(self) -> int:
        return self.protocol.seed

    @property
    def stage(self) -> Stage:
        return self.protocol.stage

    @property
    def source(self) -> ProtocolRun | None:
        return self.protocol.source

    @property
    def name(self) -> str:
        """Its lock and log name (unique in a queue): the protocol run's folder name, `pilot-<name>` for a pilot."""
        return pilot_lock_name(self.pilot.name) if self.pilot else self.protocol.name

    @property
    def folder(self) -> str:
        """Its folder under the runs folder."""
        return f"pilot/{self.pilot.name}" if self.pilot else self.protocol.name


def _seed(word: str) -> int:
    if not (word.isascii() and word.isdigit()):
        raise ValueError(f"seed {word!r} is not a non-negative integer")
    if int(word) > MAX_SEED:
        raise ValueError(f"seed {word} is out of range (0 .. {MAX_SEED})")
    return int(word)


def _parse_line(words: list[str], n: int) -> QueuedRun:
    if words[0] == "study":
        raise ValueError("the convergence study is over (its curves are in assets/convergence/); the queue runs the "
                         f"budgeted protocol: {_LINES}")
    if words[0] == "pretrain":
        if len(words) != 3:
            raise ValueError("expected `pretrain lo <seed>`")
        return QueuedRun(protocol_run(variants.variant_named(words[1]), _seed(words[2]), Stage.PRETRAIN), n)
    if words[0] == "pilot":
        if len(words) < 4:
            raise ValueError("expected `pilot <name> <variant|lo-pretrain> <seed> [train flags]`")
        name, which, seed, flags = words[1], words[2], _seed(words[3]), tuple(words[4:])
        if not _PILOT_NAME.fullmatch(name):
            raise ValueError(f"pilot name {name!r}: letters, digits, '_', '.', '-' (64 at most), not starting "
                             "with a '.' or '-'")
        if flags and not flags[0].startswith("--"):
            raise ValueError(f"pilot flags start with a --flag, not {flags[0]!r}")
        if "--out" in flags:
            raise ValueError(f"a pilot trains into runs/pilot/{name}; --out is not its to set")
        stage = Stage.PRETRAIN if which == schedule.PRETRAIN_NAME else Stage.FINETUNE
        variant = variants.variant_named("lo" if stage is Stage.PRETRAIN else which)
        return QueuedRun(protocol_run(variant, seed, stage), n, Pilot(name, flags))
    if len(words) != 2:
        raise ValueError(f"expected {_LINES}")
    return QueuedRun(protocol_run(variants.variant_named(words[0]), _seed(words[1]), Stage.FINETUNE), n)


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
            run = _parse_line(words, n)
        except ValueError as e:
            raise DataFileError(Path(path), f"line {n}: {raw.strip()!r}: {e}") from None
        if any(r.name == run.name for r in runs):
            raise DataFileError(Path(path), f"line {n}: {run.name} is listed twice")
        runs.append(run)
    if not runs:
        raise DataFileError(Path(path), f"queue file lists no runs (one a line: {_LINES})")
    return runs


# ----- what the folders say ---------------------------------------------------------------------------


def _trains(run_dir: Path, config) -> bool:
    """Whether a run folder's `train_config.json` trains the model `config` describes (its loss weights aside)."""
    try:
        got = DetectorConfig.from_dict(read_json(run_dir / RUN_CONFIG, "run config")["detector"])
    except (LiraFusionError, OSError, ValueError, KeyError, TypeError):
        return False
    return got.with_velocity_weight(config.velocity_weight) == config


def history_of(run_dir: Path) -> list[ValidationResult]:
    path = run_dir / HISTORY_FILE
    return read_history(path) if path.exists() else []


def trained_epochs(run_dir: Path) -> int:
    """Epochs a run folder has finished and validated."""
    return len(history_of(run_dir))


def finished_run(run_dir: Path, command: str) -> bool:
    """Whether a run folder holds the finished checkpoint of `command`'s schedule (its epochs, validated)."""
    weights, meta = checkpoint_paths(run_dir / "model")
    if not (weights.exists() and meta.exists()):
        return False
    epochs = int(_flag(command, "--epochs"))
    extra = read_checkpoint_meta(meta).extra
    return extra.get("val", {}).get("epoch") == epochs and extra.get("train", {}).get("epochs") == epochs


def committed_as(folder: Path, command: str, seed: int, warm: bool) -> bool:
    """Whether `folder` holds a checkpoint trained with `command`'s schedule and seed, started `--init-from` a
    source when `warm` (a fine-tune) and from scratch otherwise: not an older zoo model of the same variant."""
    if folder_checkpoint(folder) is None:
        return False
    try:
        train = read_checkpoint_meta(folder / "model.json").extra.get("train", {})
    except (LiraFusionError, OSError, ValueError):
        return False
    return (train.get("epochs") == int(_flag(command, "--epochs")) and train.get("seed") == seed
            and train.get("schedule") == "step" and train.get("paste_epochs") == int(_flag(command, "--paste-epochs"))
            and (train.get("init_from") is not None) == warm)


def _flag(command: str, flag: str) -> str:
    words = shlex.split(command)
    return words[words.index(flag) + 1]


def set_flags(command: str, flags: tuple[str, ...] | list[str]) -> str:
    """`command` with each `--flag [value]` of `flags` set: a flag it has gets the new value (or, given none,
    stays as it is), one it lacks is added before --out."""
    words = shlex.split(command)
    out_at = words.index("--out") if "--out" in words else len(words)
    head, tail = words[:out_at], words[out_at:]
    i = 0
    while i < len(flags):
        flag = flags[i]
        value = flags[i + 1] if i + 1 < len(flags) and not flags[i + 1].startswith("--") else None
        i += 2 if value is not None else 1
        if flag in head:
            at = head.index(flag)
            if value is not None and at + 1 < len(head) and not head[at + 1].startswith("--"):
                head[at + 1] = value
            elif value is not None:
                head.insert(at + 1, value)
        else:
            head += [flag] if value is None else [flag, value]
    return shlex.join(head + tail)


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
    pilot_dir: Path = PILOT_DIR
    convergence_dir: Path = CONVERGENCE_DIR
    preset: str = store.ZOO_PRESET
    parallel: int = 2
    threads: int = 1
    workers: int = 1
    commit: bool = False
    extra_args: str = ""  # appended to every `main.py train` (another --dataroot, splits, batch size)

    def __post_init__(self) -> None:
        self.failed: dict[str, str] = {}  # run name -> why
        self._figures: dict[variants.Variant, costs.StepCost | None] = {}  # `_figure`, once per queue
        self._own_figures: dict[variants.Variant, costs.StepCost | None] = {}

    # ----- where a protocol run lives -----

    def committed_dir(self, run: ProtocolRun) -> Path:
        """Where a protocol run lands: the zoo's seed folder of a fine-tune, lo-pretrain[/seed<k>] of a pretrain."""
        if run.stage is Stage.PRETRAIN:
            d = Path(self.zoo_dir) / schedule.PRETRAIN_NAME
            return d if run.seed == 0 else d / f"{store.SEED_PREFIX}{run.seed}"
        return store.seed_folder(run.variant, self.zoo_dir, run.seed)

    def protocol_command(self, run: ProtocolRun) -> str:
        """A protocol run's `main.py train` as this queue runs it, `--init-from` its source's run folder."""
        cmd = run.command(self.preset)
        if run.stage is Stage.PRETRAIN and run.seed == 0:  # the pilot's evidence for PRETRAIN_EPOCHS: every epoch
            cmd = set_flags(cmd, ("--val-every", "1"))
        if run.source is not None:
            cmd = set_flags(cmd, ("--init-from", f"{self._runs_arg}/{run.source.name}"))
        return self._here(cmd, run.name)

    def landed(self, run: QueuedRun) -> bool:
        """Whether the run is committed (published, for a fine-tune) with the protocol's schedule."""
        if run.pilot is not None:
            record = Path(self.pilot_dir) / run.pilot.name / PILOT_RECORD
            try:
                return record.exists() and read_json(record, "pilot record") == run.pilot.record(run.protocol)
            except LiraFusionError:
                return False
        return self._protocol_landed(run.protocol)

    def _protocol_landed(self, run: ProtocolRun) -> bool:
        return committed_as(self.committed_dir(run), self.protocol_command(run), run.seed, run.source is not None)

    def source_weights(self, source: ProtocolRun) -> str | None:
        """What a run starting from `source` passes to --init-from: the source's finished run folder, else its
        committed checkpoint (a new machine); None while it has neither."""
        cmd = self.protocol_command(source)
        if finished_run(self._out_dir(cmd), cmd):
            return _flag(cmd, "--out")
        if self._protocol_landed(source):
            return self._repo_arg(self.committed_dir(source))
        return None

    # What each run does next: a command, or None (landed).
    def next_command(self, run: QueuedRun) -> str | None:
        if self.landed(run):
            return None
        return self.command(run)

    def command(self, run: QueuedRun) -> str:
        """The run's `main.py train`: its protocol run's, with a pilot's flags; `--init-from` where the source's
        weights are now (its run folder until it has finished)."""
        cmd = self.protocol_command(run.protocol)
        if run.source is not None:
            where = self.source_weights(run.source)
            if where is not None:
                cmd = set_flags(cmd, ("--init-from", where))
        if run.pilot is not None:
            cmd = set_flags(cmd, run.pilot.flags)
            cmd = self._here(cmd.rpartition(" --out ")[0] + " --out x", run.folder, workers=False)
        return cmd

    def waits_on(self, run: QueuedRun) -> tuple[str | None, str | None]:
        """(the source it waits for, why it cannot start at all): (None, None) when it can start now."""
        src = run.source
        if src is None or (run.pilot is not None and "--init-from" in run.pilot.flags):
            return None, None
        if self.source_weights(src) is not None:
            return None, None
        if src.name in self.failed:
            return src.name, f"its source {src.name} failed ({self.failed[src.name]})"
        if not any(r.pilot is None and r.protocol == src for r in self.runs):
            return src.name, (f"its source {src.name} is not in this queue and has neither a finished run folder "
                              f"({store.display_path(self._out_dir(self.protocol_command(src)))}) nor a committed "
                              f"checkpoint ({store.display_path(self.committed_dir(src))})")
        return src.name, None

    def _here(self, command: str, folder: str, workers: bool = True) -> str:
        """A zoo command as this queue runs it: its workers and extra flags, into its runs folder."""
        head, _, _ = command.rpartition(" --out ")
        more = f" --workers {self.workers}{self._extra}" if workers else ""
        return f"{head}{more} --out {self._runs_arg}/{folder}"

    @property
    def _extra(self) -> str:
        return f" {self.extra_args}" if self.extra_args else ""

    @property
    def _runs_arg(self) -> str:
        return self._repo_arg(self.runs_dir)

    @staticmethod
    def _repo_arg(path: Path) -> str:
        """A path as the commands spell it: relative to the repository when inside it."""
        try:
            return str(Path(path).resolve().relative_to(REPO))
        except ValueError:
            return str(Path(path).resolve())

    def _out_dir(self, command: str) -> Path:
        out = Path(_flag(command, "--out"))
        return out if out.is_absolute() else REPO / out

    # ----- landing a finished run -----

    def finish(self, job: Job) -> None:
        """After a run's process ended: land it, or fail it saying why."""
        run, code = job.run, job.process.returncode
        if code != 0:
            self._fail(run, f"exit {code}; see {store.display_path(job.out)}")
            return
        self.land(run, job.command)

    def land(self, run: QueuedRun, command: str) -> None:
        """Commit a finished run's files where they belong (module docstring); a run that is not finished fails."""
        out_dir = self._out_dir(command)
        if run.pilot is not None:
            history = history_of(out_dir)
            if not history:
                self._fail(run, f"exited 0 without a validation in {store.display_path(out_dir)}")
                return
            written = self._land_pilot(run, out_dir, history)
            val = history[-1]
            message = f"pilot {run.pilot.name}: {run.variant.name} seed {run.seed} {' '.join(run.pilot.flags)}".rstrip()
        elif finished_run(out_dir, command):
            p = run.protocol
            dst = store.publish(out_dir, p.variant.name, self.zoo_dir, p.seed,
                                folder=self.committed_dir(p) if p.stage is Stage.PRETRAIN else None)
            written, val = [dst], history_of(out_dir)[-1]
            what = (f"lo pretrain seed {p.seed} ({p.epochs} epochs)" if p.stage is Stage.PRETRAIN else
                    f"{p.variant.name} seed {p.seed} fine-tuned from {p.source.name} ({p.epochs} epochs)")
            message = f"zoo: {what}"
        else:
            self._fail(run, f"exited 0 without a finished checkpoint of its schedule in {store.display_path(out_dir)}")
            return
        log.info("queue: %s landed in %s", run.name, ", ".join(store.display_path(p) for p in written))
        if self.commit:
            git_commit(written, f"{message}: val NDS {val.nd_score} mAP {val.mean_ap}")

    def _land_pilot(self, run: QueuedRun, out_dir: Path, history: list[ValidationResult]) -> list[Path]:
        dst = Path(self.pilot_dir) / run.pilot.name
        dst.mkdir(parents=True, exist_ok=True)
        written = []
        if (out_dir / RUN_CONFIG).exists():
            atomic_write_bytes(dst / RUN_CONFIG, (out_dir / RUN_CONFIG).read_bytes())
            written.append(dst / RUN_CONFIG)
        history[-1].write(dst / VAL_METRICS_FILE)
        atomic_write_bytes(dst / HISTORY_FILE, (out_dir / HISTORY_FILE).read_bytes())
        written += [dst / VAL_METRICS_FILE, dst / HISTORY_FILE]
        if (out_dir / RUN_LOG).exists():
            data = (out_dir / RUN_LOG).read_bytes()
            big = len(data) > LOG_GZIP_BYTES
            name = RUN_LOG + ".gz" if big else RUN_LOG
            atomic_write_bytes(dst / name, gzip.compress(data, mtime=0) if big else data)
            (dst / (RUN_LOG if big else RUN_LOG + ".gz")).unlink(missing_ok=True)
            written.append(dst / name)
        atomic_write_json(dst / PILOT_RECORD, run.pilot.record(run.protocol), indent=2)
        return [*written, dst / PILOT_RECORD]

    # ----- running -----

    def run(self) -> int:
        """Run until every run has landed or failed; 0 when everything landed, 1 otherwise.

        One run's trouble (a bad folder, a failed publish, a failed source) fails that run and its dependants,
        logged, and the queue goes on with the others."""
        jobs: list[Job] = []
        try:
            while True:
                failed_before = len(self.failed)
                busy = {j.run.name for j in jobs}
                for run in self.runs:
                    if len(jobs) >= self.parallel:
                        break
                    if run.name in busy or run.name in self.failed:
                        continue
                    cmd = self._startable(run)
                    if cmd is None:
                        continue
                    lock = run_lock(self.runs_dir, run.name)
                    if lock is None:
                        continue  # trained elsewhere right now
                    jobs.append(_spawn(run, cmd, self.runs_dir, self.threads, lock))
                    busy.add(run.name)
                if not jobs and len(self.failed) > failed_before:
                    continue  # a run listed before its source that just failed: fail it too, saying why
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
                        self._fail(job.run, f"{type(e).__name__}: {e}")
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
        log.info("queue: every run has landed")
        return 0

    def _startable(self, run: QueuedRun) -> str | None:
        """The command to start `run` with now; None when it has landed, waits on its source, or failed (then
        recorded). A run already finished in its folder (a queue stopped before landing it) lands here."""
        try:
            if self.landed(run):
                return None
            source, why = self.waits_on(run)
            if why is not None:
                self._fail(run, why)
                return None
            if source is not None:
                return None
            cmd = self.command(run)
            if run.pilot is None and finished_run(self._out_dir(cmd), cmd):
                self.land(run, cmd)
                return None
            return cmd
        except Exception as e:  # noqa: BLE001 - one run's trouble must not stop the others
            self._fail(run, f"{type(e).__name__}: {e}")
            return None

    def _fail(self, run: QueuedRun, why: str) -> None:
        why = (why.splitlines() or ["failed"])[0]
        log.error("queue: %s failed: %s. It is skipped until the queue is started again", run.name, why)
        self.failed[run.name] = why

    def _done(self, run: QueuedRun) -> bool:
        try:
            return self.landed(run)
        except (LiraFusionError, OSError, ValueError):
            return False

    def _held_elsewhere(self) -> bool:
        """Whether a run this queue could still do is locked by another process (then wait for it)."""
        for run in self.runs:
            if run.name in self.failed or self._done(run):
                continue
            lock = run_lock(self.runs_dir, run.name)
            if lock is None:
                return True
            os.close(lock)
        return False

    # ----- where each run stands, and what it costs (`main.py queue --status`) -----

    def training_now(self) -> frozenset[str]:
        """The runs whose process is training now (`running_runs`: lock held, pid file matching)."""
        return frozenset(r.name for r in running_runs(self.runs_dir))

    def run_status(self, run: QueuedRun, training: frozenset[str] | None = None) -> RunStatus:
        """Where one run stands, its measured and estimated core-minutes (`costs`). Never raises: a run whose
        folders cannot be read is a status saying why (a warning), and the others are still told."""
        try:
            return self._run_status(run, training)
        except (LiraFusionError, OSError, ValueError) as e:
            problem = (str(e).splitlines() or [type(e).__name__])[0]
            log.warning("queue: %s: %s", run.name, problem)
            return RunStatus(run.name, "cannot tell", None, None, problem=problem)

    def _run_status(self, run: QueuedRun, training: frozenset[str] | None) -> RunStatus:
        cmd = self.command(run)
        landed = self.landed(run)
        measured = self._measured(run, cmd, landed)
        if landed:
            return RunStatus(run.name, "committed" if run.pilot or run.stage is Stage.PRETRAIN else "published",
                             measured, 0.0)
        figure = self._figure(run.variant)
        total, every = int(_flag(cmd, "--epochs")), int(_flag(cmd, "--val-every"))
        done = measured.epochs_done if measured is not None and self._out_dir(cmd).exists() else 0
        done = min(done, total)
        vals = sum(1 for e in range(done + 1, total + 1) if e % every == 0 or e == total)
        if training is None:
            training = self.training_now()
        if run.name in training:  # its lock held by its own process
            where = f"training epoch {done + 1} of {total}"
        else:
            where = f"{done} of {total} epochs" if done else "not started"
        source, why = self.waits_on(run)
        if why is not None:
            where = f"cannot start: {why}"
        elif source is not None:
            where += f", after {source}"
        est = None
        if figure is not None:
            est = figure.core_minutes(total - done, vals)
            if "--max-steps" in cmd:  # a pilot cut short: at most that many steps, one validation
                steps = int(_flag(cmd, "--max-steps"))
                est = min(est, (steps * figure.core_s_per_step + figure.core_s_per_validation) / 60)
        return RunStatus(run.name, where, measured, est, figure=figure)

    def _measured(self, run: QueuedRun, cmd: str, landed: bool) -> costs.MeasuredLog | None:
        """The run's own training log: its run folder's, else (landed, or a fresh clone) the committed one."""
        folders = [self._out_dir(cmd)]
        if landed:
            folders.append(Path(self.pilot_dir) / run.pilot.name if run.pilot else self.committed_dir(run.protocol))
        for d in folders:
            if (d / RUN_LOG).exists():
                return costs.measure_run(d, _locks(self.runs_dir), run.name)  # its pauses are under its lock name
        return None

    def _figure(self, variant: variants.Variant) -> costs.StepCost | None:
        """The variant's measured cost per step (`costs.StepCost`): its own runs' logs, this machine's first,
        then the committed ones; else the nearest measured variant's (same head, radar and middle fusion, whose
        second radar backbone and gates cost most, then fewer of these alike)."""
        if variant not in self._figures:
            own = self._own_figure(variant)
            if own is None:
                ranked = sorted((v for v in variants.KNOWN_VARIANTS if v != variant),
                                key=lambda v: (v.head is not variant.head, v.fusion.uses_radar != variant.fusion.uses_radar,
                                               v.fusion.middle_fusion != variant.fusion.middle_fusion))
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
        names = {variant.name, f"study-{variant.name}"}  # the convergence study's run folders were study-<v>
        prefixes = (f"{variant.name}-{store.SEED_PREFIX}",)
        if variant.name == "lo":
            names.add(schedule.PRETRAIN_NAME)
            prefixes += (f"{schedule.PRETRAIN_NAME}-{store.SEED_PREFIX}",)
        folders = []
        if Path(self.runs_dir).is_dir():
            folders += sorted(d for d in Path(self.runs_dir).iterdir()
                              if d.is_dir() and (d.name in names or d.name.startswith(prefixes)))
        pilots = Path(self.runs_dir) / "pilot"
        if pilots.is_dir():
            folders += sorted(d for d in pilots.iterdir() if d.is_dir())
        folders.append(Path(self.convergence_dir) / variant.name)
        folders += list(store.seed_dirs(variant, self.zoo_dir).values())
        if variant.name == "lo":
            folders.append(Path(self.zoo_dir) / schedule.PRETRAIN_NAME)
        # Only a run of the model the queue trains now costs what its runs will: not the first zoo's shape
        # (`--lite-shape wide`), not another variant's pilot. A log that does not name its device (the first
        # zoo's: another machine, bf16) is no figure for here.
        want = variant.config(self.preset)
        folders = [d for d in folders if _trains(d, want)]
        found = [c for d in folders if (d / RUN_LOG).exists()
                 and (m := costs.measure_run(d, _locks(self.runs_dir), self._lock_name(d))) is not None
                 and (c := costs.step_cost(m)) and c.device != "?"]
        here = [c for c in found if c.device == _THIS_DEVICE]  # the same CPU first: another's steps cost otherwise
        self._own_figures[variant] = (here or found or [None])[0]
        return self._own_figures[variant]

    def _lock_name(self, folder: Path) -> str | None:
        """The lock name a run folder's pauses are recorded under: `pilot-<name>` for runs/pilot/<name>, the
        folder's name for runs/<run>; None (the folder's name) elsewhere."""
        if Path(folder).parent == Path(self.runs_dir) / "pilot":
            return pilot_lock_name(Path(folder).name)
        return None

    def status(self) -> list[str]:
        """One line a run: where it stands and its core-minutes, measured and estimated; then the total left,
        whether it fits the campaign's budget, and where each estimate's figure comes from (`queue --status`)."""
        lines, total, spent, unknown, figures = [], 0.0, 0.0, [], {}
        training = self.training_now()  # read once for every run's line
        for run in self.runs:
            st = self.run_status(run, training)
            lines.append(st.line())
            if st.measured is not None and st.measured.epochs:
                spent += st.measured.core_minutes
            if st.left is None:
                unknown.append(run.name)
            elif st.left:
                total += st.left
            if st.figure is not None and st.left:
                figures[run.variant.name] = st.figure
        lines.append(f"total left: est. {total:.0f} core-min ({total / 60:.1f} core-hours) over "
                     f"{len(self.runs) - len(unknown)} runs" + (
                         f"; not estimated: {', '.join(unknown)}" if unknown else ""))
        # The budget is the whole list's: what its runs have spent (their logs, measured) and what is left.
        hours = (spent + total) / 60
        verdict = (f"fits: {BUDGET_CORE_HOURS - hours:.1f} core-hours to spare" if hours <= BUDGET_CORE_HOURS
                   else f"does not fit: {hours - BUDGET_CORE_HOURS:.1f} core-hours over")
        lines.append(f"budget {BUDGET_CORE_HOURS:g} core-hours for the whole list (spent {spent / 60:.1f} + left "
                     f"{total / 60:.1f} = {hours:.1f}): {verdict}"
                     + (" (without the runs not estimated)" if unknown else ""))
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
    figure: costs.StepCost | None = None  # what the estimate is made of
    problem: str | None = None  # why where it stands cannot be told

    def line(self) -> str:
        cost = [f"measured {self.measured.core_minutes:.0f} core-min" if self.measured and self.measured.epochs
                else "measured -"]
        if self.left is None:
            cost.append("est. - left" + (" (no measured run to go by)" if self.problem is None else ""))
        elif self.left:
            cost.append(f"est. {self.left:.0f} core-min left")
        where = self.where if self.problem is None else f"{self.where}: {self.problem}"
        return f"{self.name:<28} {where:<36} {'; '.join(cost)}"


def load_queue(path: Path = QUEUE_FILE, **kwargs) -> Queue:
    return Queue(read_queue(path), **kwargs)
