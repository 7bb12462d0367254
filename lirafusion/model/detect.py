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
record. Each sensor keeps the newest sweeps up to the model's count (`config.input`). Which files,
their times and poses, and every check made before the model loads: `lirafusion/data/user_sweeps.py`.

A sample. `--sample TOKEN` loads the frame with `NuScenesFrames.for_inputs`, exactly as validation.

Velocity. The boxes carry the model's velocity unless `RadarVelocity.DOPPLER` asks for the radar's Doppler
read-out (`radar_velocity_boxes`; a post-process not in the paper, docs/design.md §4): each box written
then says where its velocity came from.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lirafusion.config import DetectorConfig, InputConfig
from lirafusion.data.calibration import load_calibration_json, standard_mounts
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.pointfiles import RadarFilter
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.data.sweeps import KeyframeReference, SweepFile, assemble_lidar, assemble_radar
from lirafusion.data.user_sweeps import (  # noqa: F401  (main.py detect's file handling, re-exported)
    LIDAR_SUFFIX, RADAR_SUFFIX, EgoPoses, TimedFile, UsageError, channel_files, check_files, expand_files,
    order_sweeps, radar_files, read_poses,
)
from lirafusion.geometry import lwh_to_wlh, transform_matrix
from lirafusion.model.detector import Detections
from lirafusion.model.inputs import Batch, crop_to_range
from lirafusion.model.radar_velocity import DopplerReadout, RadarVelocity, read_out_boxes

log = logging.getLogger(__name__)


@dataclass
class DetectInputs:
    lidar: np.ndarray  # (N, 5) LIDAR schema, LiDAR frame
    radar: np.ndarray  # (M, 7) RADAR schema, LiDAR frame
    num_lidar_sweeps: int  # keyframe included
    num_radar_sweeps: dict[str, int]  # per channel, keyframe sweep included; 0 for a channel not given

    @classmethod
    def from_frame(cls, frame: Frame) -> "DetectInputs":
        return cls(frame.lidar, frame.radar, frame.num_lidar_sweeps, dict(frame.num_radar_sweeps))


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


def sample_inputs(dataroot: Path, version: str, sample_token: str, inputs: InputConfig, nusc=None) -> DetectInputs:
    """One sample of a nuScenes dataset, loaded as validation loads it (`nusc`: its tables, if loaded)."""
    return DetectInputs.from_frame(NuScenesFrames.for_inputs(dataroot, version, inputs, nusc=nusc).frame(sample_token))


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


# `velocity_source` of a box written with the read-out on: read from the radar, or the model's kept.
SOURCE_RADAR, SOURCE_MODEL = "radar_doppler", "model"


def boxes_to_json(boxes: Boxes, readout: DopplerReadout | None = None) -> list[dict]:
    """nuScenes-style sizes (w, l, h) in the LiDAR frame, one dict per box, best score first; with the
    Doppler read-out's record, each box also says where its velocity came from (`velocity_source`)."""
    order = np.argsort(-boxes.scores) if boxes.scores is not None else np.arange(len(boxes))
    wlh = lwh_to_wlh(boxes.lwh)
    names = boxes.label_names()
    rows = []
    for i in order:
        row = {
            "center": [float(v) for v in boxes.center[i]],
            "size": [float(v) for v in wlh[i]],
            "yaw": float(boxes.yaw[i]),
            "velocity": [float(v) for v in boxes.velocity[i]],
            "label": names[i],
            "score": float(boxes.scores[i]) if boxes.scores is not None else None,
        }
        if readout is not None:
            row["velocity_source"] = SOURCE_RADAR if readout.decided[i] else SOURCE_MODEL
            row["heading_turned_by_radar"] = bool(readout.flipped[i])
        rows.append(row)
    return rows


def radar_velocity_boxes(boxes: Boxes, inputs: DetectInputs, mode: RadarVelocity) -> tuple[Boxes, DopplerReadout | None]:
    """The boxes with their velocity as `mode` says: the model's (unchanged, no record), or read out from
    the inputs' radar returns (all of them, as the frame holds them: a box at the range's edge keeps its
    returns just outside)."""
    if mode is RadarVelocity.MODEL:
        return boxes, None
    return read_out_boxes(boxes, inputs.radar)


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
