"""The native CPU sparse-conv ops (`sparse_ops.cpp`): built once per machine, loaded when built.

`python -m lirafusion.native build` (scripts/setup.sh runs it; `build.py`) compiles the ops with
torch.utils.cpp_extension into a folder named by a hash of the source, the torch version and the
CPU's instruction-set flags, so a changed source or another CPU never loads a stale library. At
run time `available()` only loads an existing build: compiling takes ~40 s, too long to happen
silently inside the app or a training run. Without a build, the sparse convs run the pure-torch
reference path (also the GPU path), and `available()` says why once in the log.
Set LIRAFUSION_SPARSE_BACKEND=torch to force the reference path (debugging, benchmarks).

C++ rather than numba (docs/design.md §5): the ops run inside torch's own thread pool
(at::parallel_for follows torch.set_num_threads, one OpenMP runtime in the process) and call torch's
GEMMs directly; numba would add a second thread pool on two cores and convert at every call.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import threading
from pathlib import Path

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("sparse_ops.cpp")
BACKEND_ENV = "LIRAFUSION_SPARSE_BACKEND"
DIR_ENV = "LIRAFUSION_NATIVE_DIR"
# -march=native: the build is per machine (the folder name includes the CPU flags).
CFLAGS = ("-O3", "-march=native", "-fopenmp", "-std=c++17")

_lock = threading.Lock()
_state: dict[str, object] = {}


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return " ".join(sorted(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return platform.machine()


def build_tag() -> str:
    h = hashlib.sha256()
    h.update(SOURCE.read_bytes())
    h.update(torch.__version__.encode())
    h.update(" ".join(CFLAGS).encode())
    h.update(_cpu_flags().encode())
    return h.hexdigest()[:16]


def build_dir() -> Path:
    root = os.environ.get(DIR_ENV)
    base = Path(root) if root else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lirafusion" / "native"
    return base / build_tag()


def library_name() -> str:
    return f"lirafusion_native_{build_tag()}"


def library_path() -> Path:
    return build_dir() / f"{library_name()}.so"


def mark_loaded() -> None:
    """The build step loaded the library into this process."""
    with _lock:
        _state["loaded"] = True


def available() -> bool:
    """True when the native ops are loaded (loading an existing build on first call)."""
    with _lock:
        if "loaded" in _state:
            return bool(_state["loaded"])
        if os.environ.get(BACKEND_ENV, "").lower() == "torch":
            log.info("%s=torch: sparse convs use the pure-torch path", BACKEND_ENV)
            _state["loaded"] = False
            return False
        path = library_path()
        if not path.exists():
            log.warning("native sparse ops not built (%s missing): sparse convs use the slower pure-torch path; "
                        "run `python -m lirafusion.native build` (scripts/setup.sh does)", path)
            _state["loaded"] = False
            return False
        try:
            torch.ops.load_library(str(path))
        except OSError as e:
            log.warning("native sparse ops at %s do not load (%s): using the pure-torch path", path, e)
            _state["loaded"] = False
            return False
        _state["loaded"] = True
        return True


def require() -> None:
    """Raise a clear error where a caller asked for the native ops by name and they are not there."""
    if not available():
        raise RuntimeError(f"the native sparse ops are not loaded ({library_path()}): run `python -m lirafusion.native "
                           f"build`, and unset {BACKEND_ENV} if it says torch")
