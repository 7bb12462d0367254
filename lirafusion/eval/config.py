"""The numbers of the nuScenes detection protocol, and our few switches on top of it.

Source of every number here: nuscenes-devkit 1.2.0, `nuscenes/eval/detection/configs/
detection_cvpr_2019.json` (ranges, thresholds, recall/precision floors, box cap, mAP weight),
`evaluate.py` (which TP errors are undefined for cones and barriers), `algo.py` (barrier yaw
period), `constants.py` / `utils.py` (attribute names, attributes per class). A test checks them
against the installed devkit.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

from lirafusion.classes import CLASSES

# The five true-positive errors, in the devkit's order (TP_METRICS): NDS sums them in this order.
TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_SHORT_NAMES: dict[str, str] = {
    "trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE",
}

# evaluate.py: cones have no orientation, velocity or attribute; barriers no velocity or attribute.
UNDEFINED_TP: dict[str, frozenset[str]] = {
    "traffic_cone": frozenset({"attr_err", "vel_err", "orient_err"}),
    "barrier": frozenset({"attr_err", "vel_err"}),
}

# algo.py: a barrier's heading is only defined up to 180 degrees.
YAW_PERIOD: dict[str, float] = {"barrier": math.pi}
DEFAULT_YAW_PERIOD = 2 * math.pi

# constants.py ATTRIBUTE_NAMES: index i of an attribute array means ATTRIBUTES[i]; -1 means none ("").
ATTRIBUTES: tuple[str, ...] = (
    "pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing",
    "cycle.with_rider", "cycle.without_rider",
    "vehicle.moving", "vehicle.parked", "vehicle.stopped",
)
NO_ATTRIBUTE = -1
ATTRIBUTE_INDEX: dict[str, int] = {a: i for i, a in enumerate(ATTRIBUTES)} | {"": NO_ATTRIBUTE}

_VEHICLE = ("vehicle.moving", "vehicle.parked", "vehicle.stopped")
_CYCLE = ("cycle.with_rider", "cycle.without_rider")
# utils.py detection_name_to_rel_attributes.
CLASS_ATTRIBUTES: dict[str, tuple[str, ...]] = {
    "car": _VEHICLE, "truck": _VEHICLE, "construction_vehicle": _VEHICLE, "bus": _VEHICLE, "trailer": _VEHICLE,
    "barrier": (), "traffic_cone": (),
    "motorcycle": _CYCLE, "bicycle": _CYCLE,
    "pedestrian": ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"),
}

# detection_cvpr_2019.json, in the file's class order (the devkit averages over classes in this order).
CVPR_2019_CLASS_RANGE: dict[str, float] = {
    "car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50,
    "pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30,
}
CVPR_2019_DIST_THS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)  # m, centre distance in xy
CVPR_2019_DIST_TH_TP = 2.0  # m, the threshold the TP errors are measured at
CVPR_2019_MIN_RECALL = 0.1
CVPR_2019_MIN_PRECISION = 0.1
CVPR_2019_MAX_BOXES_PER_SAMPLE = 500
CVPR_2019_MEAN_AP_WEIGHT = 5  # NDS = (5 mAP + sum of the 5 TP scores) / 10


class EmptyClassPolicy(enum.Enum):
    """What a class with no ground truth in the evaluated set contributes to the means.

    DEVKIT: AP 0 and every TP error 1, counted in mAP and NDS (the official protocol: a split
    always has every class). SKIP: left out of the means and reported as NaN; the fair choice
    for subsets (a distance band, one frame) where a class may simply not occur.
    """

    DEVKIT = "devkit"
    SKIP = "skip"


@dataclass(frozen=True)
class DetectionConfig:
    """The detection protocol. `class_range` also fixes the evaluated classes and their order."""

    class_range: Mapping[str, float] = field(default_factory=lambda: dict(CVPR_2019_CLASS_RANGE))
    dist_ths: tuple[float, ...] = CVPR_2019_DIST_THS
    dist_th_tp: float = CVPR_2019_DIST_TH_TP
    min_recall: float = CVPR_2019_MIN_RECALL
    min_precision: float = CVPR_2019_MIN_PRECISION
    max_boxes_per_sample: int = CVPR_2019_MAX_BOXES_PER_SAMPLE
    mean_ap_weight: float = CVPR_2019_MEAN_AP_WEIGHT
    empty_classes: EmptyClassPolicy = EmptyClassPolicy.DEVKIT

    def __post_init__(self) -> None:
        unknown = [c for c in self.class_range if c not in CLASSES]
        if unknown:
            raise ValueError(f"DetectionConfig: unknown classes {unknown}; known are {CLASSES}")
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError(f"DetectionConfig: dist_th_tp {self.dist_th_tp} must be one of dist_ths {self.dist_ths}")
        if not (0 <= self.min_precision < 1 and 0 <= self.min_recall <= 1):
            raise ValueError("DetectionConfig: need 0 <= min_precision < 1 and 0 <= min_recall <= 1")
        object.__setattr__(self, "class_range", dict(self.class_range))
        object.__setattr__(self, "dist_ths", tuple(float(t) for t in self.dist_ths))

    @classmethod
    def cvpr_2019(cls) -> "DetectionConfig":
        return cls()

    @classmethod
    def for_classes(cls, classes: Sequence[str]) -> "DetectionConfig":
        """The CVPR 2019 protocol over the classes a model predicts (`DetectorConfig.classes`).

        A model trained on a subset (the paper's 7-class CenterHead, Table II) is scored over that
        subset: the classes it cannot predict would count AP 0 and pull mAP and NDS down by a constant
        factor. The classes keep the protocol file's order (the order its means run in), so all ten
        give exactly `cvpr_2019()`.
        """
        unknown = [c for c in classes if c not in CVPR_2019_CLASS_RANGE]
        if unknown or not classes:
            raise ValueError(f"DetectionConfig.for_classes: need classes out of {CLASSES}, got {tuple(classes)}")
        return cls(class_range={c: r for c, r in CVPR_2019_CLASS_RANGE.items() if c in classes})

    def to_devkit(self) -> dict:
        """The devkit's serialized form (DetectionConfig.deserialize accepts it when all 10 classes are in)."""
        return {
            "class_range": dict(self.class_range), "dist_fcn": "center_distance", "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp, "min_recall": self.min_recall, "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample, "mean_ap_weight": self.mean_ap_weight,
        }

    def with_empty_classes(self, policy: EmptyClassPolicy) -> "DetectionConfig":
        return replace(self, empty_classes=policy)

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(self.class_range)

    @property
    def tp_index(self) -> int:
        return self.dist_ths.index(self.dist_th_tp)
