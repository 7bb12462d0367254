"""What the subcommands share: argument types that refuse bad values with the reason, and the one
rule for `--dataroot` / `--version`."""

from __future__ import annotations

import argparse
import math
import os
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
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'a whole number' if kind is int else 'a number'}, got {text!r}") from None


def positive_int(text: str) -> int:
    n = _parse(text, int)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def non_negative_int(text: str) -> int:
    n = _parse(text, int)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {n}")
    return n


def positive_float(text: str) -> float:
    x = _parse(text, float)
    if not 0.0 < x < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {text}")
    return x


def probability(text: str) -> float:
    x = _parse(text, float)
    if math.isnan(x) or not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text}")
    return x


def port_number(text: str) -> int:
    n = _parse(text, int)
    if not 1 <= n <= MAX_PORT:
        raise argparse.ArgumentTypeError(f"must be a port in 1..{MAX_PORT}, got {n}")
    return n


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
