"""Writing files without losing what was there, reading JSON with errors that name the file, and turning
names that come from data into safe paths.

Every output the project writes goes through `atomic_write_*`: the bytes go to a temporary file in the
same folder, are flushed to disk, and replace the target in one `os.replace`, so a crash mid-write
leaves the old file intact (never a truncated one).
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any

from lirafusion.errors import DataFileError, LiraFusionError

# Characters kept in a name that came from data (a scene name, a token); anything else becomes "_".
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]")


class UnsafeName(LiraFusionError):
    """A name from data that cannot become a file name (empty, `.`/`..`, or only separators)."""


def safe_name(name: str, what: str = "name") -> str:
    """A single path component for `name`: separators and other unsafe characters replaced, never `..`."""
    cleaned = _SAFE_NAME.sub("_", str(name)).strip(".")
    if not cleaned:
        raise UnsafeName(f"{what} {name!r} cannot be used in a file name")
    return cleaned


def check_inside(path: Path, folder: Path) -> Path:
    """`path` resolved, refusing one outside `folder` (a name from data must not escape the output folder)."""
    resolved, root = Path(path).resolve(), Path(folder).resolve()
    if resolved != root and root not in resolved.parents:
        raise UnsafeName(f"{path}: outside the output folder {folder}")
    return resolved


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any, **dumps_kwargs) -> Path:
    return atomic_write_text(path, json.dumps(obj, **dumps_kwargs))


def read_json(path: str | Path, what: str, missing_hint: str = "") -> Any:
    """A JSON file's content, or DataFileError naming the file: missing, unreadable (a folder, bad
    bytes), not JSON, or nested too deeply for the parser (a damaged or hostile sidecar)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataFileError(path, f"{what} does not exist{missing_hint}") from None
    except json.JSONDecodeError as e:
        raise DataFileError(path, f"{what} is not valid JSON: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataFileError(path, f"cannot read {what}: {e}") from None
    except RecursionError:
        raise DataFileError(path, f"{what} is nested too deeply to read") from None
