"""Detection on your own point files (`main.py detect`): reading them into the model's frame, picking
a zoo checkpoint for them, and writing the boxes.

The LiDAR file (nuScenes `.pcd.bin`, sensor frame) defines the frame the model works in and the
boxes come back in. Each radar file (nuScenes radar PCD, sensor frame) is filtered with the
devkit's default states plus pdh0 (`RadarFilter()`), then placed by nuScenes' standard mounting
of its channel (the real calibrated_sensor table) — sensor -> ego -> LiDAR — unless a
calibrated_sensor JSON gives that sensor's (or LIDAR_TOP's) record. A single sweep each: dt is 0
for every point.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lirafusion.config import DetectorConfig
from lirafusion.data.calibration import load_calibration_json, standard_mounts
from lirafusion.data.frame import Boxes
from lirafusion.data.nuscenes_frames import radar_to_lidar_points
from lirafusion.data.pointfiles import RadarFilter, drop_nonfinite, read_lidar_bin, read_radar_pcd
from lirafusion.data.schema import LIDAR, LIDAR_FILE, RADAR
from lirafusion.data.sensors import LIDAR_CHANNEL
from lirafusion.errors import LiraFusionError
from lirafusion.geometry import invert_transform, lwh_to_wlh, transform_matrix
from lirafusion.model.checkpoint_files import folder_checkpoint
from lirafusion.model.detector import Detections
from lirafusion.model.inputs import Batch, crop_to_range

log = logging.getLogger(__name__)

SINGLE_SWEEP_DT_S = 0.0
# Zoo preference: with radar, the fullest fusion; without, the LiDAR-only model first.
ZOO_ORDER_WITH_RADAR = ("full_cs", "full_cc", "middle_cs", "middle_cc", "early", "lo")
ZOO_ORDER_LIDAR_ONLY = ("lo", "early", "full_cs", "full_cc", "middle_cs", "middle_cc")


class UsageError(LiraFusionError):
    """A bad command-line value (exit code 2, no traceback)."""


@dataclass
class DetectInputs:
    lidar: np.ndarray  # (N, 5) LIDAR schema, LiDAR frame
    radar: np.ndarray  # (M, 7) RADAR schema, LiDAR frame
    radar_counts: dict[str, int]  # channel -> points kept after filtering


def channel_files(values: list[str], what: str, allowed: tuple[str, ...]) -> dict[str, Path]:
    """`CHANNEL=FILE` arguments -> {channel: path}, refusing unknown or repeated channels."""
    out: dict[str, Path] = {}
    for v in values:
        channel, sep, file = v.partition("=")
        if not sep or not channel or not file:
            raise UsageError(f"--{what} {v!r}: expected CHANNEL=FILE, e.g. RADAR_FRONT=front.pcd")
        if channel not in allowed:
            raise UsageError(f"--{what} {v!r}: unknown channel {channel!r}; channels are {', '.join(allowed)}")
        if channel in out:
            raise UsageError(f"--{what}: channel {channel} given twice")
        out[channel] = Path(file)
    return out


def sensor_to_lidar(channel: str, calibrations: dict[str, Path]) -> np.ndarray:
    """4x4 radar sensor -> LiDAR transform: inverse(LiDAR mount) @ radar mount."""
    mounts = standard_mounts()

    def mount(ch: str) -> np.ndarray:
        spec = load_calibration_json(calibrations[ch]) if ch in calibrations else mounts[ch]
        return transform_matrix(spec.mount.translation, spec.mount.rotation)

    return invert_transform(mount(LIDAR_CHANNEL)) @ mount(channel)


def read_inputs(lidar_path: Path, radar_paths: dict[str, Path], calibrations: dict[str, Path]) -> DetectInputs:
    raw = read_lidar_bin(lidar_path)
    raw, _ = drop_nonfinite(raw, lidar_path, "LiDAR")
    lidar = np.empty((len(raw), len(LIDAR)), np.float32)
    lidar[:, LIDAR.indices("x", "y", "z", "intensity")] = LIDAR_FILE.cols(raw, "x", "y", "z", "intensity")
    lidar[:, LIDAR.index("dt")] = SINGLE_SWEEP_DT_S  # the ring column is not a model input
    parts, counts = [], {}
    for channel, path in radar_paths.items():
        pts = read_radar_pcd(path)
        r = radar_to_lidar_points(pts, sensor_to_lidar(channel, calibrations), SINGLE_SWEEP_DT_S, RadarFilter())
        r, _ = drop_nonfinite(r, path, "radar")
        log.info("%s: %d of %d radar returns kept by the state filter", path, len(r), len(pts))
        parts.append(r)
        counts[channel] = len(r)
    radar = np.concatenate(parts) if parts else RADAR.empty()
    return DetectInputs(lidar, radar.astype(np.float32, copy=False), counts)


def default_checkpoint(zoo: Path, with_radar: bool) -> Path:
    """The zoo checkpoint for these inputs, or UsageError saying how to get one."""
    order = ZOO_ORDER_WITH_RADAR if with_radar else ZOO_ORDER_LIDAR_ONLY
    for name in order:
        d = zoo / name
        if folder_checkpoint(d) is not None:
            return d
    raise UsageError(
        f"no --checkpoint given and no zoo checkpoint in {zoo} (looked for {', '.join(order)}); pass "
        "--checkpoint <stem | .safetensors | folder> or train one (python main.py train ...)"
    )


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
