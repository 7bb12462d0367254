"""Compiling the native sparse ops (`python -m lirafusion.native build`); separate from the loader
so that importing the sparse convs never imports torch's compiler tooling."""

from __future__ import annotations

import logging
from pathlib import Path

from torch.utils import cpp_extension

from lirafusion.native import CFLAGS, SOURCE, library_name, build_dir, library_path, mark_loaded

log = logging.getLogger(__name__)


def build(verbose: bool = False) -> Path:
    """Compile the ops (about 40 s on two cores) unless this machine's build exists; returns the library."""
    path = library_path()
    if path.exists():
        return path
    folder = build_dir()
    folder.mkdir(parents=True, exist_ok=True)
    log.info("compiling %s into %s", SOURCE.name, folder)
    cpp_extension.load(
        name=library_name(), sources=[str(SOURCE)], extra_cflags=list(CFLAGS), extra_ldflags=["-fopenmp"],
        build_directory=str(folder), is_python_module=False, verbose=verbose,
    )
    mark_loaded()
    return path
