"""What the subcommands share: argument types that refuse bad values with the reason, and the one
rule for `--dataroot` / `--version`."""

from __future__ import annotations

import argparse
from pathlib import Path

from lirafusion.errors import DatasetError

VERSION_GLOB = "v1.0-*"
EXIT_BAD_INPUT = 2  # a bad argument or input file: one line naming it, no traceback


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
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text}")
    return x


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
        from lirafusion.sim.datasets import ensure_dataset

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
