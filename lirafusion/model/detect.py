"""Detection on your own point files or on one dataset sample (`main.py detect`): the sweeps put
together by the loader's own code (`lirafusion/data/sweeps.py`), the boxes written (which zoo checkpoint
runs without --checkpoint is `lirafusion.zoo.store.default_checkpoint`).

Files. The newest LiDAR sweep is the keyframe: its sensor frame is the frame the model works in and
the boxes come back in. A sweep's time is the "timestamp" of its --poses entry, else the number that
ends a nuScenes-style name (`..._<timestamp_us>.pcd.bin`, `.pcd`); a sensor with several sweeps
needs every time (they order the sweeps and give dt = keyframe time - sweep time). Given ego poses
(a JSON object: file name -> {"translation": [x, y, z], "rotation": [w, x, y, z], "timestamp": µs},
the timestamp optional, as nuScenes' ego_pose records), every sweep goes sensor -> ego(t_sweep) ->
global -> ego(t_key) -> LiDAR, as in training; without them the ego is taken to stand still. Each
radar file (nuScenes radar PCD) is filtered with the devkit's default states plus pdh0
(`RadarFilter()`); sensors are placed by nuScenes' standard mounting of their channel (the real
calibrated_sensor table) unless a calibrated_sensor JSON gives that sensor's (or LIDAR_TOP's)
record. Each sensor keeps the newest sweeps up to the model's count (`config.input`).

A sample. `--sample TOKEN` loads the frame with `NuScenesFrames.for_inputs`, exactly as validation.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np
import torch

from lirafusion.config import DetectorConfig, InputConfig
from lirafusion.data.calibration import load_calibration_json, standard_mounts
from lirafusion.data.drive import Pose
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.pointfiles import RADAR_CAP, RadarFilter, lidar_bin_points
from lirafusion.data.pose_json import MAX_EGO_TRANSLATION_M, MAX_TIMESTAMP_US, pose_from_json, timestamp_us
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.data.sweeps import KeyframeReference, SweepFile, assemble_lidar, assemble_radar
from lirafusion.errors import DataFileError, LiraFusionError
from lirafusion.files import check_input, read_json
from lirafusion.geometry import lwh_to_wlh, transform_matrix
from lirafusion.model.detector import Detections
from lirafusion.model.inputs import Batch, crop_to_range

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


@dataclass
class DetectInputs:
    lidar: np.ndarray  # (N, 5) LIDAR schema, LiDAR frame
    radar: np.ndarray  # (M, 7) RADAR schema, LiDAR frame
    num_lidar_sweeps: int  # keyframe included
    num_radar_sweeps: dict[str, int]  # per channel, keyframe sweep included; 0 for a channel not given

    @classmethod
    def from_frame(cls, frame: Frame) -> "DetectInputs":
        return cls(frame.lidar, frame.radar, frame.num_lidar_sweeps, dict(frame.num_radar_sweeps))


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


def _mount(channel: str, calibrations: dict[str, Path]) -> np.ndarray:
    """4x4 sensor -> ego: the channel's calibration JSON, else its standard nuScenes mount."""
    spec = load_calibration_json(calibrations[channel]) if channel in calibrations else standard_mounts()[channel]
    return transform_matrix(spec.mount.translation, spec.mount.rotation)


def _newest(files: list[TimedFile], n: int, what: str) -> list[TimedFile]:
    if len(files) > n:
        log.info("%s: using the newest %d of %d sweeps (the model's count)", what, n, len(files))
    return files[:n]


def assemble_files(lidar: list[TimedFile], radar: dict[str, list[TimedFile]], inputs: InputConfig,
                   poses: EgoPoses | None, calibrations: dict[str, Path]) -> DetectInputs:
    """A user's sweeps (each sensor's newest first) -> the model's points, by the loader's own assembly."""
    lidar = _newest(lidar, inputs.lidar_sweeps, "LiDAR")
    radar = {ch: _newest(files, inputs.radar_sweeps, ch) for ch, files in radar.items()}

    def global_from_ego(f: TimedFile) -> np.ndarray:
        if poses is None:
            return np.eye(4)  # no poses: the ego stood still
        p = poses.get(f.path).pose
        return transform_matrix(p.translation, p.rotation)

    lidar_mount = _mount(LIDAR_CHANNEL, calibrations)
    ref = KeyframeReference.at(lidar_mount, global_from_ego(lidar[0]))

    def sweep(f: TimedFile, mount: np.ndarray) -> SweepFile:
        return SweepFile(f.path, f.timestamp_us or 0, ref.from_sensor(mount, global_from_ego(f)))

    n_older = len(lidar) - 1 + sum(len(files) - 1 for files in radar.values())
    if poses is None and n_older:
        log.warning("no --poses: %d older sweeps are stacked without ego-motion compensation (the ego is taken "
                    "to stand still)", n_older)
    points = assemble_lidar(lidar[0].path, lidar[0].timestamp_us or 0, [sweep(f, lidar_mount) for f in lidar[1:]])
    returns = assemble_radar(
        {ch: [sweep(f, _mount(ch, calibrations)) for f in files] for ch, files in radar.items()}, RadarFilter()
    )
    per_channel = np.bincount(returns.channel, minlength=len(RADAR_CHANNELS))
    for ci, ch in enumerate(RADAR_CHANNELS):
        if returns.num_sweeps[ch]:
            log.info("%s: %d sweeps, %d returns kept by the state filter", ch, returns.num_sweeps[ch], per_channel[ci])
    return DetectInputs(points.points, returns.points, points.num_sweeps, returns.num_sweeps)


def sample_inputs(dataroot: Path, version: str, sample_token: str, inputs: InputConfig) -> DetectInputs:
    """One sample of a nuScenes dataset, loaded as validation loads it."""
    return DetectInputs.from_frame(NuScenesFrames.for_inputs(dataroot, version, inputs).frame(sample_token))


def fewer_sweeps_warning(inputs: InputConfig, got: DetectInputs, uses_radar: bool) -> str | None:
    """A one-line warning when the model gets fewer LiDAR or radar sweeps than it was trained with."""
    short = []
    if got.num_lidar_sweeps < inputs.lidar_sweeps:
        short.append(f"with {inputs.lidar_sweeps} LiDAR sweeps but gets {got.num_lidar_sweeps}")
    radar = [n for n in got.num_radar_sweeps.values() if n]  # the sensors given; the fewest counts
    if uses_radar and radar and min(radar) < inputs.radar_sweeps:
        short.append(f"with {inputs.radar_sweeps} radar sweeps per sensor but gets {min(radar)}")
    if not short:
        return None
    return f"the model was trained {' and '.join(short)} (keyframe included): expect lower accuracy"


def boxes_to_json(boxes: Boxes) -> list[dict]:
    """nuScenes-style sizes (w, l, h) in the LiDAR frame, one dict per box, best score first."""
    order = np.argsort(-boxes.scores) if boxes.scores is not None else np.arange(len(boxes))
    wlh = lwh_to_wlh(boxes.lwh)
    names = boxes.label_names()
    return [
        {
            "center": [float(v) for v in boxes.center[i]],
            "size": [float(v) for v in wlh[i]],
            "yaw": float(boxes.yaw[i]),
            "velocity": [float(v) for v in boxes.velocity[i]],
            "label": names[i],
            "score": float(boxes.scores[i]) if boxes.scores is not None else None,
        }
        for i in order
    ]


def format_table(rows: list[dict]) -> str:
    head = f"{'#':>3}  {'label':<20} {'score':>5}  {'x':>7} {'y':>7} {'z':>6}  {'w':>5} {'l':>5} {'h':>5}  {'yaw':>6}  {'vx':>6} {'vy':>6}"
    lines = [head, "-" * len(head)]
    for i, r in enumerate(rows):
        (x, y, z), (w, l, h), (vx, vy) = r["center"], r["size"], r["velocity"]
        lines.append(f"{i:>3}  {r['label']:<20} {r['score']:>5.2f}  {x:>7.2f} {y:>7.2f} {z:>6.2f}  {w:>5.2f} {l:>5.2f} "
                     f"{h:>5.2f}  {r['yaw']:>6.2f}  {vx:>6.2f} {vy:>6.2f}")
    if not rows:
        lines.append("(no detections above the score threshold)")
    return "\n".join(lines)


def detect_inputs(model, config: DetectorConfig, inputs: DetectInputs, radar_enabled: bool,
                  device: str | torch.device = "cpu") -> Detections:
    """Run a model on one frame's inputs (cropped to its range here, as frames_to_batch does for datasets)."""
    lidar = crop_to_range(inputs.lidar, config.input.point_range, LIDAR)
    radar = crop_to_range(inputs.radar, config.input.point_range, RADAR)
    log.info("%d of %d LiDAR points and %d of %d radar points inside the model's range %s", len(lidar), len(inputs.lidar),
             len(radar), len(inputs.radar), config.input.point_range)
    batch = Batch([torch.from_numpy(lidar)], [torch.from_numpy(radar)]).to(device)
    return model.detect(batch, radar_enabled=radar_enabled)[0]
