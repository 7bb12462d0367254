"""What the subcommands share: argument types that refuse bad values with the reason, and the one
rule for `--dataroot` / `--version`."""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass
from pathlib import Path

from app.defaults import MAX_PORT
from lirafusion.errors import DatasetError, LiraFusionError

VERSION_GLOB = "v1.0-*"
EXIT_BAD_INPUT = 2  # a bad argument or input file: one line naming it, no traceback


class BadInput(LiraFusionError):
    """A command-line path or value that cannot be used."""


class BadOutput(BadInput):
    """An output path that cannot be written, or that would overwrite an input."""


def _parse(text: str, kind: type):
    try:
        return kind(text)
    except ValueError:  # also an integer of more digits than Python converts
        shown = text if len(text) <= 40 else text[:37] + "..."
        raise argparse.ArgumentTypeError(f"expected {'a whole number' if kind is int else 'a number'}, got {shown!r}") from None


def _shown(text: str) -> str:
    return text if len(text) <= 40 else f"{text[:37]}... ({len(text)} characters)"


@dataclass(frozen=True)
class IntRange:
    """An argparse type: a whole number in lo..hi. The refusal names the value and the range; argparse
    puts the flag before it ("argument --workers: must be a whole number in 0 .. 64, got -1")."""

    lo: int
    hi: int

    def __call__(self, text: str) -> int:
        n = _parse(text, int)
        if not self.lo <= n <= self.hi:
            raise argparse.ArgumentTypeError(f"must be a whole number in {self.lo} .. {self.hi}, got {_shown(text)}")
        return n

    def __repr__(self) -> str:  # argparse's fallback name of a type
        return f"a whole number in {self.lo} .. {self.hi}"


@dataclass(frozen=True)
class FloatRange:
    """An argparse type: a finite number in (lo, hi] (`lo_open`) or [lo, hi]."""

    lo: float
    hi: float
    lo_open: bool = False

    def __call__(self, text: str) -> float:
        x = _parse(text, float)
        above = x > self.lo if self.lo_open else x >= self.lo
        if not (math.isfinite(x) and above and x <= self.hi):
            raise argparse.ArgumentTypeError(f"must be a number in {self._range()}, got {_shown(text)}")
        return x

    def _range(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"

    def __repr__(self) -> str:
        return f"a number in {self._range()}"


# Every numeric flag's range, one place (issue 26: a flag out of range is refused where it is parsed,
# before it overflows a C integer or silently means nothing).
INT32_MAX = 2**31 - 1
positive_int = IntRange(1, INT32_MAX)  # a count with no tighter bound
non_negative_int = IntRange(0, INT32_MAX)
SEED = IntRange(0, INT32_MAX)  # numpy, torch and the data order all take it
WORKERS = IntRange(0, 64)  # data-loading processes
THREADS = IntRange(1, 256)  # torch threads
PARALLEL = IntRange(1, 64)  # runs or jobs side by side
EPOCHS = IntRange(1, 10_000)
EPOCH_COUNT = IntRange(0, 10_000)  # epochs of something, none allowed
BATCH_SIZE = IntRange(1, 4096)
STEPS = IntRange(1, 10**9)  # optimizer steps
WARMUP_ITERS = IntRange(0, 10**9)
SCENES = IntRange(1, 10_000)  # simulated scenes (nuScenes has 1000)
FRAME_INDEX = IntRange(0, 10**6)
IMAGE_PIXELS = IntRange(16, 8192)  # a rendered image's side: 8192^2 RGBA is 256 MB
LEARNING_RATE = FloatRange(0.0, 10.0, lo_open=True)
SECONDS = FloatRange(0.0, 7 * 24 * 3600.0, lo_open=True)
probability = FloatRange(0.0, 1.0)
positive_float = FloatRange(0.0, 1e12, lo_open=True)


def port_number(text: str) -> int:
    return IntRange(1, MAX_PORT)(text)


def _writable_folder(folder: Path, flag: str, target: Path) -> None:
    """The nearest existing ancestor of `folder` is a writable folder (the rest is created on write)."""
    while not folder.exists() and folder.parent != folder:
        folder = folder.parent
    if not folder.is_dir():
        raise BadOutput(f"{flag} {target}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise BadOutput(f"{flag} {target}: folder {folder} is not writable")


def check_output_file(path: Path, flag: str, inputs: tuple[Path, ...] = ()) -> Path:
    """Refuse, before any work, an output file that is a folder, lies under a file, is not writable, or is one of `inputs`."""
    path = Path(path)
    if path.is_dir():
        raise BadOutput(f"{flag} {path}: is a folder; name a file")
    if path.exists() and not os.access(path, os.W_OK):
        raise BadOutput(f"{flag} {path}: not writable")
    _writable_folder(path.parent, flag, path)
    for i in inputs:
        if Path(i).resolve() == path.resolve():
            raise BadOutput(f"{flag} {path}: is an input of this command; it would be overwritten")
    return path


def check_output_dir(path: Path, flag: str) -> Path:
    """Refuse, before any work, an output folder that is a file or lies where nothing can be written."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise BadOutput(f"{flag} {path}: is a file; name a folder")
    _writable_folder(path, flag, path)
    return path


def add_dataset_args(p: argparse.ArgumentParser, default: str) -> None:
    """`--dataroot` / `--version`; without --dataroot the simulator's `default` dataset (made on first use)."""
    p.add_argument("--dataroot", type=Path, default=None,
                   help=f"a nuScenes folder (default: the simulator's {default} data, generated on first use)")
    p.add_argument("--version", default=None,
                   help="its tables' folder, e.g. v1.0-mini (default: the only v1.0-* folder in --dataroot)")


def resolve_dataset(dataroot: Path | None, version: str | None, default: str) -> tuple[Path, str]:
    """(dataroot, version) the arguments name.

    No --dataroot: the simulator's `default` dataset (generated on first use). A --dataroot without
    --version: its one `v1.0-*` table folder. Raises DatasetError naming the folder otherwise.
    """
    if dataroot is None:
        if version is not None:
            raise DatasetError(f"--version {version} needs --dataroot (the folder that holds {version}/)")
        from lirafusion.sim.datasets import DATA_ENV, data_home, ensure_dataset

        if data_home().exists() and not data_home().is_dir():
            raise DatasetError(f"${DATA_ENV} {data_home()}: not a folder (the simulated datasets' home)")
        return ensure_dataset(default)
    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise DatasetError(f"--dataroot {dataroot}: no such folder")
    if version is None:
        found = sorted(p.name for p in dataroot.glob(VERSION_GLOB) if p.is_dir())
        if len(found) != 1:
            raise DatasetError(f"{dataroot}: pass --version (found {', '.join(found) or f'no {VERSION_GLOB} table folder'})")
        version = found[0]
    if not (dataroot / version).is_dir():
        raise DatasetError(f"{dataroot / version}: no such folder; a nuScenes dataroot holds its tables in <dataroot>/<version>/")
    return dataroot, version
