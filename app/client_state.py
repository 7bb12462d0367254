"""One browser tab's state: where it is in the data, what it asked the model for, and how it draws.

Plain frozen data (no viser, no torch): the viewer's callbacks replace it (`dataclasses.replace`), the
drawing reads it, and the tests check it. Values that change what the model computes live in
`ModelSettings` (handed to the tab's `DetectionController`); everything else is display-only and never
triggers inference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from app.prediction import ModelSettings
from lirafusion.classes import CLASSES
from lirafusion.model.radar_velocity import RadarVelocity


class ColorMode(str, Enum):
    """How LiDAR points are coloured."""

    HEIGHT = "height"
    INTENSITY = "intensity"
    SWEEP_TIME = "sweep time"
    SENSOR = "sensor"


class GateView(str, Enum):
    """What the gate panel shows of a (C, H, W) gate tensor."""

    MEAN = "channel mean"
    CHANNEL = "one channel"
    GRID = "most different channels"


class GateModality(str, Enum):
    LIDAR = "lidar"
    RADAR = "radar"


# Defaults a new tab starts with.
DEFAULT_SCORE_THRESHOLD = 0.3  # above the head's 0.1 decode floor (docs/design.md §1), so the view is not cluttered
DEFAULT_POINT_SIZE_M = 0.06  # world units: about a LiDAR return's footprint at 20 m
DEFAULT_FPS = 2.0  # nuScenes keyframes are 2 Hz: real time
MIN_FPS = 0.1
MAX_FPS = 20.0


@dataclass(frozen=True)
class ClientState:
    scene_index: int = 0
    frame_index: int = 0
    model: ModelSettings = field(default_factory=ModelSettings)
    # Slot A's box velocities: the head's (the paper's), or the radar Doppler read-out (a post-process, not in
    # the paper; docs/design.md §4). Display-side: the model's cached result is read out, never re-run.
    velocity: RadarVelocity = RadarVelocity.MODEL
    score_threshold: float = DEFAULT_SCORE_THRESHOLD
    classes: frozenset[str] = frozenset(CLASSES)
    show_gt: bool = True
    show_pred: bool = True
    # Off until asked: each label is a scene node, and in software WebGL they cost about a third of every
    # render (benchmarks/bench_app.py --trace).
    show_labels: bool = False
    color_mode: ColorMode = ColorMode.HEIGHT
    point_size: float = DEFAULT_POINT_SIZE_M
    show_radar: bool = True
    show_radar_arrows: bool = True
    playing: bool = False
    fps: float = DEFAULT_FPS
    gate_scale: int = 0
    gate_modality: GateModality = GateModality.LIDAR
    gate_view: GateView = GateView.MEAN
    gate_channel: int = 0
    drape_gates: bool = False
    compare: bool = False
    compare_model: ModelSettings = field(default_factory=lambda: ModelSettings(radar=False))


def step_frame(state: ClientState, n_frames: int, delta: int, wrap: bool) -> int:
    """The frame index `delta` keyframes away, wrapping (playback) or clamped (buttons)."""
    if n_frames <= 0:
        return 0
    i = state.frame_index + delta
    return i % n_frames if wrap else min(max(i, 0), n_frames - 1)
