"""What the app asks of a model and what it gets back: `ModelSettings` in, a `Prediction` out.

Plain data shared by the zoo adapter (`models`), the worker, the controller and every frontend; no torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.data.frame import Boxes
from lirafusion.model.timings import StageTimings
from lirafusion.zoo.variants import Variant, variant_for


@dataclass(frozen=True)
class ModelSettings:
    """What decides a frame's detections: the model variant (head, fusion, gate, classes) and whether it is
    fed radar."""

    radar: bool = True
    fusion: FusionMode = FusionMode.FULL
    gate: GateMode = GateMode.CHANNEL_SPECIFIC
    head: HeadKind = HeadKind.CENTER
    seven_classes: bool = False  # CenterPoint-7's classes (the baseline selector sets it)

    def __post_init__(self) -> None:
        object.__setattr__(self, "fusion", FusionMode(self.fusion))
        object.__setattr__(self, "gate", GateMode(self.gate))
        object.__setattr__(self, "head", HeadKind(self.head))

    @classmethod
    def of_variant(cls, variant: Variant, radar: bool = True) -> ModelSettings:
        return cls(radar, variant.fusion, variant.gate, variant.head, variant.seven_classes)

    def canonical(self) -> ModelSettings:
        """Settings that run the same weights on the same input compare equal (one cache entry): the
        variant's own, and radar only where it reads any.

        The gate only exists with middle fusion; a LiDAR-only model reads no radar either way; a fusion only
        the TransHead reads takes it, and seven classes exist only where trained (`variant_for`).
        """
        v = self.variant
        return ModelSettings(self.radar and v.fusion.uses_radar, v.fusion, v.gate, v.head, v.seven_classes)

    def normalized(self) -> ModelSettings:
        """These settings with the head and classes their variant has, the radar and gate choices kept: what
        a viewer's state holds after a toggle (its head widget then shows the head a `query` fusion forces)."""
        v = self.variant
        return replace(self, head=v.head, seven_classes=v.seven_classes)

    @property
    def variant(self) -> Variant:
        return variant_for(self.fusion, self.gate, self.head, self.seven_classes)

    @property
    def label(self) -> str:
        """The variant's name and, for a model that reads radar, whether it is fed any."""
        c = self.canonical()
        if not c.fusion.uses_radar:
            return c.variant.name
        return f"{c.variant.name}, {'radar on' if c.radar else 'radar OFF'}"

    @property
    def slug(self) -> str:
        """A file-name-safe name of the canonical settings: `full_cc-radar`, `early-no-radar`, `lo-no-radar`."""
        c = self.canonical()
        return f"{c.variant.name}-{'radar' if c.radar else 'no-radar'}"


@dataclass
class GateArrays:
    """One frame's gates as numpy: per scale (C or 1, H, W) float32 in [0, 1]; rows are BEV y, columns x."""

    lidar: list[np.ndarray]
    radar: list[np.ndarray]

    @property
    def num_scales(self) -> int:
        return len(self.lidar)

    @property
    def nbytes(self) -> int:
        return sum(g.nbytes for g in self.lidar) + sum(g.nbytes for g in self.radar)


@dataclass
class Prediction:
    """One frame's detections under one setting, with what the model was fed and how long it took."""

    sample_token: str
    settings: ModelSettings  # canonical
    model_name: str
    boxes: Boxes  # with scores; LiDAR frame
    gates: GateArrays | None
    timings: StageTimings
    lidar_points_in: int
    radar_points_in: int
    wall_ms: float = 0.0
    point_range: tuple[float, ...] = field(default_factory=tuple)
    # Sweeps the model read (keyframe included; fewer than wanted at a scene's start; radar 0 when off) and
    # those its input config asks for; 0 where unknown (stub predictions).
    lidar_sweeps_in: int = 0
    radar_sweeps_in: int = 0
    lidar_sweeps_wanted: int = 0
    radar_sweeps_wanted: int = 0

    @property
    def model_input(self) -> str:
        """What the model was fed, e.g. `model input: 2 LiDAR sweeps (34,012 pts), 4 radar sweeps (120 pts)`."""
        return "model input: " + describe_input(self.lidar_points_in, self.radar_points_in, self.lidar_sweeps_in,
                                                self.radar_sweeps_in, self.lidar_sweeps_wanted, self.radar_sweeps_wanted,
                                                self.settings)


def _sweeps(n_in: int, n_wanted: int, what: str) -> str:
    if n_in and n_wanted and n_in < n_wanted:
        return f"{n_in} of {n_wanted} {what} sweeps"  # a scene's first keyframes have fewer
    n = n_in or n_wanted
    return f"{n} {what} sweep{'s' if n != 1 else ''}" if n else what


def describe_input(lidar_points: int, radar_points: int, lidar_sweeps: int = 0, radar_sweeps: int = 0,
                   lidar_wanted: int = 0, radar_wanted: int = 0, settings: ModelSettings | None = None) -> str:
    lidar = f"{_sweeps(lidar_sweeps, lidar_wanted, 'LiDAR')} ({lidar_points:,} pts)"
    if settings is not None and not settings.fusion.uses_radar:
        return f"{lidar}, no radar (LiDAR-only model)"
    if settings is not None and not settings.radar:
        return f"{lidar}, radar off (0 pts)"
    return f"{lidar}, {_sweeps(radar_sweeps, radar_wanted, 'radar')} ({radar_points:,} pts)"
