"""A user's sweep files for `main.py detect`, checked before any model loads (and before torch is
imported, so a refusal costs well under a second): which files (`--lidar`/`--radar` files and folders),
each sweep's time (its --poses entry, else the number ending a nuScenes-style name
`..._<timestamp_us>.pcd.bin`), the --poses file itself, and the calibration files. The sweeps are put
together afterwards by `lirafusion/model/detect.py`.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

from lirafusion.data.calibration import load_calibration_json
from lirafusion.data.drive import Pose
from lirafusion.data.pointfiles import RADAR_CAP, lidar_bin_points
from lirafusion.data.pose_json import MAX_EGO_TRANSLATION_M, MAX_TIMESTAMP_US, pose_from_json, timestamp_us
from lirafusion.data.sensors import RADAR_CHANNELS
from lirafusion.errors import DataFileError, LiraFusionError
from lirafusion.files import check_input, read_json

log = logging.getLogger(__name__)

LIDAR_SUFFIX = ".pcd.bin"
RADAR_SUFFIX = ".pcd"
# nuScenes names a sweep <log>__<CHANNEL>__<timestamp µs>.pcd(.bin): the number before the suffix.
NAME_TIMESTAMP = re.compile(r"_(\d+)\.pcd(?:\.bin)?$")
# The widest spread of sweep times one frame may have: the model is trained on sweeps within ~0.5 s
# (9 older LiDAR sweeps at 20 Hz); seconds further the dt column is far outside anything it saw.
MAX_SWEEP_SPAN_S = 5.0


class UsageError(LiraFusionError):
    """A bad command-line value (exit code 2, no traceback)."""


@dataclass(frozen=True)
class EgoPose:
    """One --poses entry: the ego vehicle (ego -> global) when the sweep was taken."""

    pose: Pose
    timestamp_us: int | None


@dataclass(frozen=True)
class EgoPoses:
    """A --poses file: {file name: EgoPose}."""

    source: Path
    entries: dict[str, EgoPose]

    def get(self, path: Path) -> EgoPose:
        entry = self.entries.get(path.name)
        if entry is None:
            raise UsageError(f"--poses {self.source}: no entry for {path.name}; every sweep used needs its ego pose")
        return entry


@dataclass(frozen=True)
class TimedFile:
    path: Path
    timestamp_us: int | None  # None only for a sensor's single sweep whose time nothing gives


def channel_files(values: list[str], what: str, allowed: tuple[str, ...]) -> dict[str, Path]:
    """`CHANNEL=FILE` arguments -> {channel: path}, refusing unknown or repeated channels."""
    out: dict[str, Path] = {}
    for channel, path in _channel_pairs(values, what, allowed):
        if channel in out:
            raise UsageError(f"--{what}: channel {channel} given twice")
        out[channel] = path
    return out


def _channel_pairs(values: list[str], what: str, allowed: tuple[str, ...]) -> list[tuple[str, Path]]:
    out = []
    for v in values:
        channel, sep, file = v.partition("=")
        if not sep or not channel or not file:
            raise UsageError(f"--{what} {v!r}: expected CHANNEL=FILE, e.g. RADAR_FRONT=front.pcd")
        if channel not in allowed:
            raise UsageError(f"--{what} {v!r}: unknown channel {channel!r}; channels are {', '.join(allowed)}")
        out.append((channel, Path(file)))
    return out


def expand_files(values: Sequence[Path], suffix: str, what: str) -> list[Path]:
    """Files and folders (each meaning its `*suffix` files) -> the files, each checked to exist once."""
    out: list[Path] = []
    for v in values:
        if v.is_dir():
            found = sorted(v.glob(f"*{suffix}"))
            if not found:
                raise UsageError(f"{v}: folder holds no {suffix} files")
            out.extend(found)
        elif v.exists():
            out.append(v)
        else:
            raise DataFileError(v, f"{what} file does not exist")
    seen: set[Path] = set()
    for p in out:
        if p.resolve() in seen:
            raise UsageError(f"{p}: {what} file given twice")
        seen.add(p.resolve())
    return out


def radar_files(values: list[str]) -> dict[str, list[Path]]:
    """`CHANNEL=FILE|FOLDER` arguments, repeatable per channel -> {channel: files}."""
    grouped: dict[str, list[Path]] = {}
    for channel, path in _channel_pairs(values, "radar", RADAR_CHANNELS):
        grouped.setdefault(channel, []).append(path)
    return {ch: expand_files(paths, RADAR_SUFFIX, "radar") for ch, paths in grouped.items()}


def read_poses(path: Path) -> EgoPoses:
    """A --poses JSON: {file name: {"translation": [x, y, z], "rotation": [w, x, y, z], "timestamp": µs}}
    (timestamp optional); a key's folders are ignored, so nuScenes' `filename` works as a key. Every
    number is checked before any work (`lirafusion/data/pose_json.py`): finite, a unit quaternion,
    timestamps in range."""
    raw = read_json(path, "poses file", unique_keys=True)
    if not isinstance(raw, dict):
        raise DataFileError(path, "poses must be a JSON object {file name: {translation, rotation, timestamp}}")
    entries: dict[str, EgoPose] = {}
    for key, rec in raw.items():
        name = Path(key).name
        if not isinstance(rec, dict):
            raise DataFileError(path, f"entry {key!r} must be an object with translation, rotation (w x y z), timestamp")
        if name in entries:
            raise DataFileError(path, f"two entries for the file name {name}")
        where = f"entry {key!r}:"
        stamp = rec.get("timestamp")
        stamp = None if stamp is None else timestamp_us(path, where, stamp)
        entries[name] = EgoPose(pose_from_json(path, where, rec, MAX_EGO_TRANSLATION_M), stamp)
    return EgoPoses(path, entries)


def name_timestamp(path: Path) -> int | None:
    m = NAME_TIMESTAMP.search(path.name)
    if not m:
        return None
    stamp = int(m.group(1))
    if stamp >= MAX_TIMESTAMP_US:
        raise UsageError(f"{path}: the timestamp {m.group(1)} in its name is out of range: µs since 1970, below 2^53")
    return stamp


def order_sweeps(paths: list[Path], poses: EgoPoses | None, what: str) -> list[TimedFile]:
    """One sensor's sweeps, newest first, each with its time (--poses entry, else the file name)."""
    files = []
    for p in paths:
        entry = poses.entries.get(p.name) if poses is not None else None
        stamp = entry.timestamp_us if entry is not None else None
        files.append(TimedFile(p, stamp if stamp is not None else name_timestamp(p)))
    if len(files) == 1:
        return files
    for f in files:
        if f.timestamp_us is None:
            raise UsageError(f"{f.path}: no timestamp: with several {what} sweeps each needs one, in its name "
                             "(..._<timestamp_us>.pcd.bin or .pcd) or in its --poses entry")
    files.sort(key=lambda f: f.timestamp_us, reverse=True)
    for a, b in pairwise(files):
        if a.timestamp_us == b.timestamp_us:
            raise UsageError(f"{a.path} and {b.path}: the same timestamp {a.timestamp_us}")
    _check_span(files[0], files[-1], what)
    return files


def _check_span(a: TimedFile, b: TimedFile, what: str) -> None:
    if a.timestamp_us is None or b.timestamp_us is None:
        return
    span = abs(a.timestamp_us - b.timestamp_us) * 1e-6
    if span > MAX_SWEEP_SPAN_S:
        raise UsageError(f"{a.path} and {b.path}: {what} sweeps {span:.6g} s apart; the sweeps of one frame lie "
                         f"within {MAX_SWEEP_SPAN_S:g} s (nuScenes' are ~0.5 s); check their timestamps")


def check_radar_times(lidar: list[TimedFile], radar: dict[str, list[TimedFile]]) -> None:
    """Each radar channel's newest sweep within MAX_SWEEP_SPAN_S of the LiDAR keyframe (both timed)."""
    for ch, files in radar.items():
        _check_span(lidar[0], files[0], f"the LiDAR keyframe and {ch}'s newest")


def check_files(lidar: list[TimedFile], radar: dict[str, list[TimedFile]], poses: EgoPoses | None,
                calibrations: dict[str, Path]) -> None:
    """Everything `assemble_files` will read, checked before the model loads: each point file is a
    regular file within its cap (a LiDAR file of whole points), each sweep has its --poses entry, each
    calibration is a valid mount, and each radar channel's newest sweep lies near the LiDAR keyframe."""
    for f in lidar:
        if lidar_bin_points(f.path) == 0:
            log.warning("%s: empty LiDAR file (no points); expect no boxes from it", f.path)
    for files in radar.values():
        for f in files:
            check_input(f.path, "radar file", RADAR_CAP)
    if poses is not None:
        for f in [*lidar, *(f for files in radar.values() for f in files)]:
            poses.get(f.path)
    for path in calibrations.values():
        load_calibration_json(path)
    check_radar_times(lidar, radar)
