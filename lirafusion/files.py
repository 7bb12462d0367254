"""Reading the files a user names and writing the project's outputs: bounded reads that refuse what is
not a file, writes that never lose what was there, and safe paths from names that come from data.

Every input file the project reads goes through `open_input` / `read_input` (or `check_input`, where a
library opens the path itself: safetensors, torch.load): the path must be a regular file (a FIFO would
hang the read, /dev/zero never ends it) no bigger than its kind's `ReadCap`, checked before a byte is
read, and no read goes past that cap even if the file grows meanwhile (docs/design.md §4 "Failing cleanly").

Every output goes through `atomic_write_*`: the bytes go to a temporary file in the same folder, are
flushed to disk, take the mode the target had (or the umask's, for a new file), and replace the
target in one `os.replace`, so a crash mid-write leaves the old file intact (never a truncated one).
"""

from __future__ import annotations

import errno
import json
import os
import re
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lirafusion.errors import DataFileError, LiraFusionError

# Characters kept in a name that came from data (a scene name, a token); anything else becomes "_".
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]")

MiB = 1 << 20
GiB = 1 << 30


@dataclass(frozen=True)
class ReadCap:
    """The most bytes an input of one kind may have, and why (said in the refusal)."""

    max_bytes: int
    why: str


# The kinds of input and their caps. JSON the project reads (poses, calibration, checkpoint JSON,
# metrics, previous reports) is small: a few hundred MB is far beyond any real one.
JSON_CAP = ReadCap(256 * MiB, "a JSON input")
# A results file may hold 500 boxes for each of nuScenes' 6019 val samples (~3 M boxes).
RESULTS_CAP = ReadCap(2 * GiB, "a results file")
# nuScenes tables are the largest JSON there is (trainval's sample_data and sample_annotation).
TABLE_CAP = ReadCap(4 * GiB, "a nuScenes table")
TEXT_CAP = ReadCap(1 * MiB, "a text list")  # the queue's run list
WEIGHTS_CAP = ReadCap(4 * GiB, "checkpoint weights")  # nuscenes `full`: 16.3 M fp32 parameters, 65 MB
STATE_CAP = ReadCap(8 * GiB, "a training state")  # weights + AdamW's two moments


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


# ----- reading ---------------------------------------------------------------------------------------


def _mib(n: int) -> str:
    return f"{n / GiB:.1f} GiB" if n >= GiB else f"{n / MiB:.1f} MiB"


def _file_kind(mode: int) -> str | None:
    """What a non-regular file is, for the refusal; None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a plain file"


def _checked(path: Path, st: os.stat_result, what: str, cap: ReadCap) -> os.stat_result:
    kind = _file_kind(st.st_mode)
    if kind is not None:
        raise DataFileError(path, f"{what} is {kind}, not a regular file")
    if st.st_size > cap.max_bytes:
        raise DataFileError(path, f"{what} is {st.st_size} bytes ({_mib(st.st_size)}), over the cap of "
                                  f"{cap.max_bytes} bytes ({_mib(cap.max_bytes)}) for {cap.why}")
    return st


def _os_error(path: Path, e: OSError, what: str, missing_hint: str = "") -> DataFileError:
    if isinstance(e, FileNotFoundError):
        return DataFileError(path, f"{what} does not exist{missing_hint}")
    if e.errno == errno.ENXIO:  # open() of a socket
        return DataFileError(path, f"{what} is a socket, not a regular file")
    if isinstance(e, NotADirectoryError):
        return DataFileError(path, f"{what}: a folder on its path is a file")
    return DataFileError(path, f"cannot read {what}: {e.strerror or e}")


def check_input(path: str | Path, what: str, cap: ReadCap, missing_hint: str = "") -> os.stat_result:
    """The stat of an input file that a library will open itself: a regular file within `cap`, else
    DataFileError naming the path, what it is, and (too big) its size and the cap."""
    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as e:
        raise _os_error(path, e, what, missing_hint) from None
    return _checked(path, st, what, cap)


def open_input(path: str | Path, what: str, cap: ReadCap, missing_hint: str = "") -> tuple[int, os.stat_result]:
    """(descriptor, stat) of an input file, checked as `check_input` on the open descriptor. Non-blocking
    open: opening a FIFO for reading would wait for a writer for ever. The caller closes the descriptor."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_BINARY", 0))
    except OSError as e:
        raise _os_error(path, e, what, missing_hint) from None
    try:
        return fd, _checked(path, os.fstat(fd), what, cap)
    except BaseException:
        os.close(fd)
        raise


def read_input(path: str | Path, what: str, cap: ReadCap, missing_hint: str = "") -> bytes:
    """An input file's bytes: `open_input`'s checks, then reads of the size it has (+1 to see the end:
    a raw descriptor, no buffered reader); a file grown past `cap` meanwhile is refused, unread."""
    path = Path(path)
    fd, st = open_input(path, what, cap, missing_hint)
    try:
        return _read_bounded(path, fd, st.st_size, what, cap)
    except OSError as e:
        raise _os_error(path, e, what) from None
    finally:
        os.close(fd)


# One read() returns at most ~2 GiB on Linux: bigger files take several.
_READ_CHUNK = 1 << 30


def _read_bounded(path: Path, fd: int, size: int, what: str, cap: ReadCap) -> bytes:
    data = os.read(fd, min(size + 1, _READ_CHUNK))
    if len(data) <= size and len(data) < _READ_CHUNK:
        return data  # the common case: one read of a small file
    chunks, total = [data], len(data)
    while chunk := os.read(fd, min(_READ_CHUNK, cap.max_bytes + 1 - total)):
        chunks.append(chunk)
        total += len(chunk)
        if total > cap.max_bytes:
            raise DataFileError(path, f"{what} grew past the cap of {cap.max_bytes} bytes "
                                      f"({_mib(cap.max_bytes)}) for {cap.why} while being read")
    return b"".join(chunks)


def decode_text(path: Path, data: bytes, what: str) -> str:
    """UTF-8 text of an input's bytes, or DataFileError naming the file and the first bad byte."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise DataFileError(path, f"{what} is not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})") from None


def read_text(path: str | Path, what: str, cap: ReadCap = TEXT_CAP, missing_hint: str = "") -> str:
    path = Path(path)
    return decode_text(path, read_input(path, what, cap, missing_hint), what)


def _unique_pairs(path: Path, what: str):
    def hook(pairs: list[tuple[str, Any]]) -> dict:
        d = dict(pairs)
        if len(d) != len(pairs):
            seen: set[str] = set()
            key = next(k for k, _ in pairs if k in seen or seen.add(k))
            raise DataFileError(path, f"{what} has the key {key!r} twice in one object (JSON readers keep only one)")
        return d
    return hook


# What a JSON document of ours starts with, after whitespace: every file the project reads as JSON
# is an object or a list.
_JSON_START = frozenset(b"{[")
_JSON_SPACE = b" \t\r\n"
_SNIFF = 4096


def read_json(path: str | Path, what: str, missing_hint: str = "", cap: ReadCap = JSON_CAP,
              unique_keys: bool = False) -> Any:
    """A JSON file's content (an object or a list), or DataFileError naming the file: missing, not a
    regular file, over `cap`, not starting like JSON (checked on its first bytes, before the rest is
    read: a sparse or zero-filled file is refused unread), not UTF-8, not JSON, nested too deeply for
    the parser (a damaged or hostile sidecar), or (with `unique_keys`) an object with a repeated key,
    which a plain read would silently collapse."""
    path = Path(path)
    fd, st = open_input(path, what, cap, missing_hint)
    try:
        head = os.pread(fd, _SNIFF, 0)
        first = head.lstrip(_JSON_SPACE)[:1]
        # Only a file too big to just parse is refused here; a small one gets the parser's message.
        if st.st_size > _SNIFF and (not first or first[0] not in _JSON_START):
            shown = f"byte 0x{first[0]:02x}" if first else f"only whitespace in its first {len(head)} bytes"
            raise DataFileError(path, f"{what} is not a JSON object or list (starts with {shown})")
        data = _read_bounded(path, fd, st.st_size, what, cap)
    except OSError as e:
        raise _os_error(path, e, what) from None
    finally:
        os.close(fd)
    text = decode_text(path, data, what)
    try:
        if unique_keys:
            return json.loads(text, object_pairs_hook=_unique_pairs(path, what))
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DataFileError(path, f"{what} is not valid JSON: {e}") from None
    except ValueError as e:  # an integer of more digits than Python converts (sys.get_int_max_str_digits)
        raise DataFileError(path, f"{what} cannot be read as JSON: {e}") from None
    except RecursionError:
        raise DataFileError(path, f"{what} is nested too deeply to read") from None


# ----- writing ---------------------------------------------------------------------------------------


def _umask() -> int:
    """The process umask, read without changing it (os.umask sets it: a race with other threads' files)."""
    try:
        with open("/proc/self/status", "rb") as f:
            for line in f:
                if line.startswith(b"Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def _new_file_mode(path: Path) -> int:
    """The mode the written file gets: the target's permission bits if it exists (never its set-id
    bits), else what open() would give a new file."""
    try:
        return os.stat(path).st_mode & 0o777
    except OSError:
        return 0o666 & ~_umask()


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    mode = _new_file_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)  # mkstemp makes 0600: a rewritten 0644 file would turn owner-only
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
