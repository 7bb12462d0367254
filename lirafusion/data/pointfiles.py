"""nuScenes point files: LIDAR_TOP `.pcd.bin` and radar binary PCD v0.7, read and written.

Both readers are vectorized numpy. The radar reader is a structured-dtype `np.frombuffer`: the
devkit's `RadarPointCloud.from_file` unpacks every field of every point with `struct` in Python
(~1.7 ms per real file here, against ~85 µs for this reader, docs/design.md §5), so we read the same
bytes ourselves and a test checks the two agree value for value.
"""

from __future__ import annotations

import logging
import math
import os
import re
import struct
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from lirafusion.data.schema import LIDAR_FILE
from lirafusion.errors import DataFileError
from lirafusion.files import ReadCap, check_input, open_input, read_input

log = logging.getLogger(__name__)

# The 18 fields of a nuScenes radar PCD, their numpy types (PCD TYPE/SIZE: F4 -> f4, I1 -> i1, I2 -> i2),
# packed: 43 bytes per point.
RADAR_FIELDS: tuple[tuple[str, str], ...] = (
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
    ("dyn_prop", "i1"), ("id", "<i2"), ("rcs", "<f4"),
    ("vx", "<f4"), ("vy", "<f4"), ("vx_comp", "<f4"), ("vy_comp", "<f4"),
    ("is_quality_valid", "i1"), ("ambig_state", "i1"), ("x_rms", "i1"), ("y_rms", "i1"),
    ("invalid_state", "i1"), ("pdh0", "i1"), ("vx_rms", "i1"), ("vy_rms", "i1"),
)
RADAR_DTYPE = np.dtype(list(RADAR_FIELDS))
assert RADAR_DTYPE.itemsize == 43 and RADAR_FIELDS[:3] == (("x", "<f4"), ("y", "<f4"), ("z", "<f4"))
RADAR_FIELD_NAMES: tuple[str, ...] = tuple(name for name, _ in RADAR_FIELDS)

_PCD_TYPE = {"f": "F", "i": "I", "u": "U"}
_FIRST_XYZ = struct.Struct("<3f")  # x y z lead every point
# The SIZE and TYPE lines a radar PCD must have, built once rather than for every file read.
_RADAR_SIZES = [str(RADAR_DTYPE[n].itemsize) for n in RADAR_FIELD_NAMES]
_RADAR_TYPES = [_PCD_TYPE[RADAR_DTYPE[n].kind] for n in RADAR_FIELD_NAMES]
LIDAR_BYTES_PER_POINT = 4 * len(LIDAR_FILE)
# The most points a sweep file may hold, known from its size before a byte is read: the detector's row
# indices ride in float32 columns, exact below 2^24 (lirafusion/model/detector.py). A real HDL-32E sweep has ~35k.
MAX_SWEEP_POINTS = 2**24
LIDAR_CAP = ReadCap(MAX_SWEEP_POINTS * LIDAR_BYTES_PER_POINT, f"a LiDAR sweep: 2^24 points of {LIDAR_BYTES_PER_POINT} bytes")
# An ARS 408 sweep reports at most a few hundred clusters; 2^20 points is far beyond any real file.
MAX_RADAR_POINTS = 2**20
RADAR_CAP = ReadCap(MAX_RADAR_POINTS * RADAR_DTYPE.itemsize + 64 * 1024,
                    f"a radar sweep: 2^20 points of {RADAR_DTYPE.itemsize} bytes and its header")


@dataclass(frozen=True)
class RadarFilter:
    """Which radar returns to keep, by state field. The devkit's defaults plus pdh0 (docs/design.md §1)."""

    invalid_states: tuple[int, ...] = (0,)
    dynprop_states: tuple[int, ...] = tuple(range(7))
    ambig_states: tuple[int, ...] = (3,)
    pdh0_states: tuple[int, ...] | None = (0, 1)

    @classmethod
    def none(cls) -> "RadarFilter":
        """Keep every return (the devkit's `range(18)` for each filter)."""
        return cls(tuple(range(-128, 128)), tuple(range(-128, 128)), tuple(range(-128, 128)), None)

    @classmethod
    def devkit_default(cls) -> "RadarFilter":
        return cls(pdh0_states=None)

    @cached_property
    def _tables(self) -> list[tuple[str, np.ndarray]]:
        # One 256-entry lookup table per int8 state field: np.isin costs ~50 µs per call on a
        # 125-point sweep, 20 sweeps a frame; a table lookup costs a few.
        out = []
        for name, keep in (("invalid_state", self.invalid_states), ("dyn_prop", self.dynprop_states),
                           ("ambig_state", self.ambig_states), ("pdh0", self.pdh0_states)):
            if keep is None:
                continue
            table = np.zeros(256, dtype=bool)
            table[(np.asarray([k for k in keep if -128 <= k < 128], dtype=np.int64) + 128)] = True
            out.append((name, table))
        return out

    def mask(self, pts: np.ndarray) -> np.ndarray:
        keep = np.ones(len(pts), dtype=bool)
        for name, table in self._tables:
            keep &= table[pts[name].astype(np.int16) + 128]
        return keep


def lidar_bin_points(path: str | Path) -> int:
    """The number of points in a `.pcd.bin`, from its size; the checks `read_lidar_bin` makes before reading
    (a regular file, at most MAX_SWEEP_POINTS points, whole points)."""
    path = path if isinstance(path, Path) else Path(path)
    size = check_input(path, "LiDAR file", LIDAR_CAP).st_size
    return _lidar_points(path, size)


def _lidar_points(path: Path, size: int) -> int:
    if size % LIDAR_BYTES_PER_POINT:
        raise DataFileError(
            path,
            f"LiDAR file is {size} bytes, not a multiple of {LIDAR_BYTES_PER_POINT} "
            f"(float32 x {len(LIDAR_FILE)} per point: {' '.join(LIDAR_FILE.columns)}); truncated or not a nuScenes .pcd.bin",
        )
    return size // LIDAR_BYTES_PER_POINT


def read_lidar_bin_into(path: str | Path, out: np.ndarray) -> None:
    """Read a `.pcd.bin` of exactly len(out) points (`lidar_bin_points`) into `out`, a C-contiguous
    (n, 5) little-endian float32 array: no allocation, so a reused buffer costs no page faults."""
    path = path if isinstance(path, Path) else Path(path)
    if out.dtype != np.dtype("<f4") or not out.flags.c_contiguous or out.shape[1:] != (len(LIDAR_FILE),):
        raise ValueError(f"{path}: the buffer must be C-contiguous (n, {len(LIDAR_FILE)}) little-endian float32, got {out.dtype} {out.shape}")
    view = out.reshape(-1).view(np.uint8)
    size = len(view)
    fd, _ = open_input(path, "LiDAR file", LIDAR_CAP)
    try:
        with open(fd, "rb", buffering=0, closefd=False) as f:
            got = 0
            while got < size:
                n = f.readinto(view[got:])
                if not n:
                    break
                got += n
            if got == size and f.read(1):
                got += 1  # grown since it was sized
    except OSError as e:
        raise DataFileError(path, f"cannot read LiDAR file: {e.strerror or e}") from None
    finally:
        os.close(fd)
    if got != size:
        raise DataFileError(path, f"LiDAR file changed while being read ({size} bytes, read {'more' if got > size else got})")


def read_lidar_bin(path: str | Path) -> np.ndarray:
    """A `.pcd.bin` as (N, 5) float32 in LIDAR_FILE columns (x y z intensity ring), sensor frame."""
    path = path if isinstance(path, Path) else Path(path)
    pts = np.empty((lidar_bin_points(path), len(LIDAR_FILE)), dtype="<f4")
    read_lidar_bin_into(path, pts)
    return pts.astype(np.float32, copy=False)


def write_lidar_bin(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 5) LIDAR_FILE points as nuScenes does: little-endian float32, row-major, no header."""
    points = np.asarray(points)
    LIDAR_FILE.check(points, f"{path}")
    Path(path).write_bytes(np.ascontiguousarray(points, dtype="<f4").tobytes())


def _header_fields(path: Path, header: dict[str, list[str]], key: str) -> list[str]:
    if key not in header:
        raise DataFileError(path, f"radar PCD header has no {key} line")
    return header[key]


def read_radar_pcd(path: str | Path) -> np.ndarray:
    """A radar PCD as a structured array of RADAR_DTYPE (all returns, unfiltered).

    The point count comes from the header (POINTS = WIDTH x HEIGHT), never the file size: real
    files carry padding after the points. A file whose first point is all-NaN is nuScenes'
    way of writing an empty sweep (the devkit reads it so) and gives zero points.
    """
    raw, offset, points = read_radar_pcd_payload(path)
    return np.frombuffer(raw, dtype=RADAR_DTYPE, count=points, offset=offset).copy()


def read_radar_pcd_payload(path: str | Path) -> tuple[bytes, int, int]:
    """A radar PCD's bytes, where its points start and how many there are (0 for nuScenes' all-NaN
    empty sweep): what `read_radar_pcd` makes its array of, for callers that join several files'
    points into one array (one concatenate of structured arrays costs more than the 20 reads)."""
    path = path if isinstance(path, Path) else Path(path)
    raw = read_input(path, "radar file", RADAR_CAP)
    width, height, points, pos = _radar_header(path, raw)
    if height != 1:
        raise DataFileError(path, f"radar PCD HEIGHT is {height}; nuScenes radar files are unorganized (HEIGHT 1)")
    if points != width * height:
        raise DataFileError(path, f"radar PCD header disagrees with itself: POINTS {points} but WIDTH x HEIGHT = {width * height}")
    if width < 0:
        raise DataFileError(path, f"radar PCD WIDTH is negative ({width})")
    need = points * RADAR_DTYPE.itemsize
    have = len(raw) - pos
    if have < need:
        raise DataFileError(
            path,
            f"radar file truncated: header says {points} points ({need} bytes of {RADAR_DTYPE.itemsize}-byte points) "
            f"but only {have} bytes follow the header",
        )
    if points and all(math.isnan(v) for v in _FIRST_XYZ.unpack_from(raw, pos)):
        points = 0
    return raw, pos, points


# The header our writer and nuScenes write, up to WIDTH: files that start with it are read without
# the line-by-line parser (measured 4.4x faster, 0.15 vs 0.65 ms for 20 headers); any other header
# goes through that parser.
_RADAR_HEADER_HEAD = (
    "# .PCD v0.7 - Point Cloud Data file format\n"
    "VERSION 0.7\n"
    f"FIELDS {' '.join(RADAR_FIELD_NAMES)}\n"
    f"SIZE {' '.join(_RADAR_SIZES)}\n"
    f"TYPE {' '.join(_RADAR_TYPES)}\n"
    f"COUNT {' '.join('1' for _ in RADAR_FIELD_NAMES)}\n"
)
_RADAR_HEADER_HEAD_BYTES = _RADAR_HEADER_HEAD.encode("ascii")
_RADAR_HEADER_TAIL = re.compile(rb"WIDTH (\d+)\nHEIGHT (\d+)\nVIEWPOINT [^\n]*\nPOINTS (\d+)\nDATA binary\n")


def _radar_header(path: Path, raw: bytes) -> tuple[int, int, int, int]:
    """WIDTH, HEIGHT, POINTS and where the points start, from a radar PCD's header, checked against
    the 18 nuScenes fields."""
    if raw.startswith(_RADAR_HEADER_HEAD_BYTES):
        m = _RADAR_HEADER_TAIL.match(raw, len(_RADAR_HEADER_HEAD_BYTES))
        if m:
            return int(m[1]), int(m[2]), int(m[3]), m.end()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DataFileError(path, "radar PCD header ends before its DATA line (truncated or not a PCD file)")
        line = raw[pos:end].strip().decode("ascii", errors="replace")
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key] = values
        if key == "DATA":
            break
        if len(header) > 20:
            raise DataFileError(path, "no DATA line in the first 20 header lines; not a PCD file")

    fields = _header_fields(path, header, "FIELDS")
    if tuple(fields) != RADAR_FIELD_NAMES:
        raise DataFileError(path, f"radar PCD FIELDS are {' '.join(fields)}; expected the 18 nuScenes fields {' '.join(RADAR_FIELD_NAMES)}")
    sizes, types = _header_fields(path, header, "SIZE"), _header_fields(path, header, "TYPE")
    if sizes != _RADAR_SIZES or types != _RADAR_TYPES:
        raise DataFileError(path, f"radar PCD SIZE/TYPE are {sizes}/{types}; expected {_RADAR_SIZES}/{_RADAR_TYPES}")
    counts = header.get("COUNT", ["1"] * len(fields))
    if any(c != "1" for c in counts):
        raise DataFileError(path, f"radar PCD COUNT must be 1 for every field, got {' '.join(counts)}")
    data = _header_fields(path, header, "DATA")
    if data != ["binary"]:
        raise DataFileError(path, f"radar PCD DATA is {' '.join(data)!r}; only 'binary' is supported")
    try:
        width = int(_header_fields(path, header, "WIDTH")[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        points = int(header.get("POINTS", [str(width * height)])[0])
    except (ValueError, IndexError):
        raise DataFileError(path, "radar PCD WIDTH/HEIGHT/POINTS are not integers") from None
    return width, height, points, pos


def write_radar_pcd(path: str | Path, points: np.ndarray) -> None:
    """Write a structured RADAR_DTYPE array as a nuScenes radar PCD.

    Zero points are written as one all-NaN point (nuScenes' empty sweep: the devkit asserts
    WIDTH > 0). One zero byte follows the data, as real files are padded: the devkit's reader
    asserts there is a byte after the last field.
    """
    points = np.asarray(points)
    if points.dtype != RADAR_DTYPE:
        raise ValueError(f"{path}: radar points must have RADAR_DTYPE fields {RADAR_FIELD_NAMES}, got {points.dtype}")
    if len(points) == 0:
        points = np.zeros(1, dtype=RADAR_DTYPE)
        for name in ("x", "y", "z", "rcs", "vx", "vy", "vx_comp", "vy_comp"):
            points[name] = np.nan
    n = len(points)
    header = (
        _RADAR_HEADER_HEAD +
        f"WIDTH {n}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\n"
        "DATA binary\n"
    )
    Path(path).write_bytes(header.encode("ascii") + np.ascontiguousarray(points).tobytes() + b"\x00")


def radar_points(n: int) -> np.ndarray:
    """A zeroed structured radar array of n points, for writers to fill field by field."""
    return np.zeros(n, dtype=RADAR_DTYPE)


def all_finite(points: np.ndarray) -> bool:
    """Whether a float array holds no NaN/Inf. A NaN or Inf anywhere makes the sum NaN or Inf, so a
    finite sum proves the array finite; a sum that overflows only sends the caller to the exact
    row-wise test (the sum is ~4x cheaper than that test on a 30k-point sweep)."""
    return bool(np.isfinite(points.sum()))


def nonfinite_rows(points: np.ndarray, path: str | Path, what: str) -> np.ndarray | None:
    """(N,) bool of the rows of a float (N, C) array with NaN/Inf, warned about with the file name
    and the count; None when there are none."""
    if all_finite(points):
        return None
    bad = ~np.isfinite(points).all(axis=1)
    n = int(np.count_nonzero(bad))
    if not n:
        return None
    log.warning("%s: dropped %d of %d %s points with NaN/Inf values", path, n, len(points), what)
    return bad


def drop_nonfinite(points: np.ndarray, path: str | Path, what: str) -> tuple[np.ndarray, int]:
    """Drop rows with NaN/Inf in a float (N, C) array; warn with the file name and the count."""
    bad = nonfinite_rows(points, path, what)
    if bad is None:
        return points, 0
    return points[~bad], int(np.count_nonzero(bad))
