"""Ground truth and predictions as per-box arrays in the global frame, and the protocol's box filters.

The devkit keeps one Python object per box (`DetectionBox` in `EvalBoxes`); here a whole split
is one `BoxTable` of arrays with a `sample` index column, so the metrics never loop over boxes.
Row order matters and is kept: predictions stay in results-file order (the devkit breaks score
ties by it) and GT stays in annotation order within a sample (it breaks distance ties).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.frame import Boxes, Frame
from lirafusion.eval.bike_racks import RACK_FILTERED_CLASSES, RackBoxes, RackTable, centres_in_racks
from lirafusion.eval.config import ATTRIBUTE_INDEX, DetectionConfig
from lirafusion.geometry import lidar_boxes_to_global, quaternion_yaw

log = logging.getLogger(__name__)

# mmdetection3d's NuScenesDataset._format_bbox (also the LiRaFusion plugin's copy): a model that
# predicts no attribute gets one from its class and speed; "moving" above 0.2 m/s.
MOVING_SPEED = 0.2  # m/s
_MOVING_ATTRIBUTE = {
    "car": "vehicle.moving", "truck": "vehicle.moving", "construction_vehicle": "vehicle.moving",
    "bus": "vehicle.moving", "trailer": "vehicle.moving",
    "motorcycle": "cycle.with_rider", "bicycle": "cycle.with_rider",
    "pedestrian": "pedestrian.moving", "barrier": "", "traffic_cone": "",
}
_STILL_ATTRIBUTE = {
    "car": "vehicle.parked", "truck": "vehicle.parked", "construction_vehicle": "vehicle.parked",
    "bus": "vehicle.stopped", "trailer": "vehicle.parked",
    "motorcycle": "cycle.without_rider", "bicycle": "cycle.without_rider",
    "pedestrian": "pedestrian.standing", "barrier": "", "traffic_cone": "",
}
_RACK_FILTERED = np.isin(np.arange(len(CLASSES)), [CLASS_INDEX[c] for c in RACK_FILTERED_CLASSES])
MOVING_ATTRIBUTE = np.array([ATTRIBUTE_INDEX[_MOVING_ATTRIBUTE[c]] for c in CLASSES], dtype=np.int64)
STILL_ATTRIBUTE = np.array([ATTRIBUTE_INDEX[_STILL_ATTRIBUTE[c]] for c in CLASSES], dtype=np.int64)


def default_attributes(labels: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """(N,) attribute indices derived from class (CLASSES index) and global xy velocity, as mmdet3d does."""
    speed = np.sqrt(velocity[:, 0] ** 2 + velocity[:, 1] ** 2)
    return np.where(speed > MOVING_SPEED, MOVING_ATTRIBUTE[labels], STILL_ATTRIBUTE[labels])


@dataclass
class BoxTable:
    """Boxes of many samples in the global frame, nuScenes conventions, one row per box."""

    sample: np.ndarray  # (N,) int64 index into the owning set's sample list
    translation: np.ndarray  # (N, 3) box centre
    size: np.ndarray  # (N, 3) w l h
    rotation: np.ndarray  # (N, 4) w x y z
    velocity: np.ndarray  # (N, 2) vx vy; NaN where unknown
    label: np.ndarray  # (N,) int64 index into CLASSES
    attribute: np.ndarray  # (N,) int64 index into ATTRIBUTES, NO_ATTRIBUTE for ""
    score: np.ndarray  # (N,) detection score; -1 for GT
    num_pts: np.ndarray  # (N,) LiDAR + radar points inside (GT), -1 for predictions
    yaw: np.ndarray | None = None  # (N,) heading of the rotated +x axis (the devkit's quaternion_yaw)

    def __post_init__(self) -> None:
        n = len(self.sample)
        self.sample = np.asarray(self.sample, dtype=np.int64).reshape(n)
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(n, 3)
        self.size = np.asarray(self.size, dtype=np.float64).reshape(n, 3)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(n, 4)
        self.velocity = np.asarray(self.velocity, dtype=np.float64).reshape(n, 2)
        self.label = np.asarray(self.label, dtype=np.int64).reshape(n)
        self.attribute = np.asarray(self.attribute, dtype=np.int64).reshape(n)
        self.score = np.asarray(self.score, dtype=np.float64).reshape(n)
        self.num_pts = np.asarray(self.num_pts, dtype=np.int64).reshape(n)
        self.yaw = quaternion_yaw(self.rotation) if self.yaw is None else np.asarray(self.yaw, np.float64).reshape(n)

    def __len__(self) -> int:
        return len(self.sample)

    @classmethod
    def empty(cls) -> "BoxTable":
        z = np.zeros(0)
        return cls(z, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 2)), z, z, z, z, z)

    @classmethod
    def _trusted(cls, **columns: np.ndarray) -> "BoxTable":
        """Columns already of the right dtypes and shapes (from another table): no re-checking."""
        out = object.__new__(cls)
        out.__dict__.update(columns)
        return out

    def select(self, mask: np.ndarray) -> "BoxTable":
        return BoxTable._trusted(**{name: getattr(self, name)[mask] for name in _COLUMNS})

    def with_sample(self, sample: np.ndarray) -> "BoxTable":
        columns = {name: getattr(self, name) for name in _COLUMNS}
        columns["sample"] = np.asarray(sample, dtype=np.int64).reshape(len(self))
        return BoxTable._trusted(**columns)

    @classmethod
    def concat(cls, tables: Sequence["BoxTable"]) -> "BoxTable":
        if not tables:
            return cls.empty()
        if len(tables) == 1:
            return tables[0]
        return cls._trusted(**{name: np.concatenate([getattr(t, name) for t in tables]) for name in _COLUMNS})


_COLUMNS: tuple[str, ...] = (
    "sample", "translation", "size", "rotation", "velocity", "label", "attribute", "score", "num_pts", "yaw",
)


def _labels_in_classes(boxes: Boxes) -> np.ndarray:
    """A Boxes' labels as CLASSES indices, whatever class tuple the Boxes carries."""
    if boxes.classes == CLASSES:
        return boxes.labels
    try:
        remap = np.array([CLASS_INDEX[c] for c in boxes.classes], dtype=np.int64)
    except KeyError as e:
        raise ValueError(f"boxes carry class {e.args[0]!r}, not a nuScenes detection class {CLASSES}") from None
    return remap[boxes.labels] if len(boxes) else boxes.labels


def lidar_boxes_to_table(
    boxes: Boxes, lidar_to_global: np.ndarray, sample: int, attributes: np.ndarray | None = None,
    num_pts: np.ndarray | None = None, is_gt: bool = False,
) -> BoxTable:
    """LiDAR-frame Boxes of one sample -> global BoxTable rows (attributes derived when not given)."""
    n = len(boxes)
    translation, size, rotation, velocity = lidar_boxes_to_global(
        boxes.center, boxes.lwh, boxes.yaw, boxes.velocity, lidar_to_global
    )
    labels = _labels_in_classes(boxes)
    if is_gt:
        score = np.full(n, -1.0)
    elif boxes.scores is None:
        if n:
            raise ValueError(f"predicted boxes of sample #{sample} have no scores")
        score = np.zeros(0)
    else:
        score = boxes.scores
    if attributes is None:
        attributes = default_attributes(labels, velocity)
    # The global heading of the rotated +x axis, what quaternion_yaw(rotation) gives, without a
    # second quaternion -> matrix pass.
    r = lidar_to_global[:3, :3]
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    yaw = np.arctan2(r[1, 0] * c + r[1, 1] * s, r[0, 0] * c + r[0, 1] * s)
    return BoxTable(
        np.full(n, sample), translation, size, rotation, velocity, labels, attributes, score,
        np.full(n, -1) if num_pts is None else num_pts, yaw,
    )


@dataclass
class SampleInfo:
    """Per-sample facts the protocol and the breakdowns need, index-aligned with BoxTable.sample."""

    tokens: tuple[str, ...]
    ego_translation: np.ndarray  # (S, 3) ego position at the LIDAR_TOP keyframe, global
    lidar_to_global: np.ndarray  # (S, 4, 4)
    is_rain: np.ndarray  # (S,) bool
    scene_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.tokens)

    def index(self) -> dict[str, int]:
        return {t: i for i, t in enumerate(self.tokens)}

    def select(self, keep: np.ndarray) -> "SampleInfo":
        idx = np.flatnonzero(keep)
        return SampleInfo(
            tuple(self.tokens[i] for i in idx), self.ego_translation[idx], self.lidar_to_global[idx],
            self.is_rain[idx], tuple(self.scene_names[i] for i in idx),
        )


@dataclass
class GroundTruthSet:
    """The GT of a split: samples, their annotated boxes and bicycle racks."""

    samples: SampleInfo
    boxes: BoxTable
    racks: RackTable

    @classmethod
    def from_frames(cls, frames: Sequence[Frame], racks: Mapping[str, RackBoxes] | None = None) -> "GroundTruthSet":
        tokens = tuple(f.sample_token for f in frames)
        if len(set(tokens)) != len(tokens):
            raise ValueError("frames: the same sample token appears twice")
        tables = []
        for i, f in enumerate(frames):
            gt = f.gt
            try:
                attrs = np.array([ATTRIBUTE_INDEX[a] for a in gt.attributes], dtype=np.int64)
            except KeyError as e:
                raise ValueError(f"frame {f.sample_token}: unknown GT attribute {e.args[0]!r}") from None
            if len(attrs) != len(gt.boxes):
                raise ValueError(f"frame {f.sample_token}: {len(attrs)} attributes for {len(gt.boxes)} GT boxes")
            num_pts = np.asarray(gt.num_lidar_pts, np.int64) + np.asarray(gt.num_radar_pts, np.int64)
            tables.append(lidar_boxes_to_table(gt.boxes, f.lidar_to_global, i, attrs, num_pts, is_gt=True))
        samples = SampleInfo(
            tokens,
            np.array([f.ego_to_global[:3, 3] for f in frames]).reshape(-1, 3),
            np.array([f.lidar_to_global for f in frames]).reshape(-1, 4, 4),
            np.array([f.is_rain for f in frames], dtype=bool),
            tuple(f.scene_name for f in frames),
        )
        return cls(samples, BoxTable.concat(tables), RackTable.from_mapping(racks, tokens))


@dataclass
class PredictionSet:
    """Predictions of a split in the global frame; `tokens` in results-file order."""

    tokens: tuple[str, ...]
    boxes: BoxTable  # .sample indexes `tokens`

    @classmethod
    def from_lidar_boxes(
        cls, predictions: Mapping[str, Boxes], lidar_to_global: Mapping[str, np.ndarray]
    ) -> "PredictionSet":
        """LiDAR-frame predictions per sample token; attributes derived from class and speed."""
        tokens = tuple(predictions)
        missing = [t for t in tokens if t not in lidar_to_global]
        if missing:
            raise ValueError(f"predictions for {len(missing)} unknown sample tokens, e.g. {missing[:3]}")
        tables = [lidar_boxes_to_table(predictions[t], lidar_to_global[t], i) for i, t in enumerate(tokens)]
        return cls(tokens, BoxTable.concat(tables))


@dataclass
class EvalSet:
    """GT and predictions over the same samples, ready for the metrics; `filtered` once the
    protocol's filters (class range, empty GT boxes, bike racks) have been applied."""

    samples: SampleInfo
    gt: BoxTable
    pred: BoxTable  # .sample indexes `samples` (remapped from the prediction file's order)
    racks: RackTable
    filtered: bool = False

    @classmethod
    def build(cls, gt: GroundTruthSet, pred: PredictionSet, config: DetectionConfig) -> "EvalSet":
        """Pair predictions with GT; every GT sample needs an entry (maybe empty) and no others, as in the devkit."""
        index = gt.samples.index()
        extra = [t for t in pred.tokens if t not in index]
        if extra:
            raise ValueError(f"predictions name {len(extra)} samples that are not in the ground truth, e.g. {extra[:3]}")
        present = set(pred.tokens)
        missing = [t for t in gt.samples.tokens if t not in present]
        if missing:
            raise ValueError(
                f"predictions lack {len(missing)} of {len(gt.samples)} samples, e.g. {missing[:3]}; every sample "
                "must be present (with an empty list where nothing was detected)"
            )
        remap = np.array([index[t] for t in pred.tokens], dtype=np.int64)
        counts = np.bincount(pred.boxes.sample, minlength=len(pred.tokens))
        over = np.flatnonzero(counts > config.max_boxes_per_sample)
        if len(over):
            raise ValueError(
                f"sample {pred.tokens[over[0]]} has {counts[over[0]]} predicted boxes; at most "
                f"{config.max_boxes_per_sample} per sample are allowed ({len(over)} samples over)"
            )
        # The devkit walks predictions sample by sample in file order (EvalBoxes.all), and that
        # order breaks score ties: group the rows the same way.
        boxes = pred.boxes.select(np.argsort(pred.boxes.sample, kind="stable"))
        return cls(gt.samples, gt.boxes, boxes.with_sample(remap[boxes.sample]), gt.racks)

    def ego_dist(self, boxes: BoxTable) -> np.ndarray:
        """(N,) xy distance of each box centre from its sample's ego position (loaders.add_center_dist)."""
        d = boxes.translation - self.samples.ego_translation[boxes.sample]
        return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])

    def keep_mask(self, boxes: BoxTable, config: DetectionConfig, is_gt: bool) -> np.ndarray:
        """(N,) bool: which of `boxes` (this set's GT or predictions) pass the protocol's filters."""
        max_dist = np.full(len(CLASSES), -np.inf)  # classes outside the config never pass
        for name, r in config.class_range.items():
            max_dist[CLASS_INDEX[name]] = r
        keep = self.ego_dist(boxes) < max_dist[boxes.label]
        if is_gt:
            keep &= boxes.num_pts != 0
        bike = _RACK_FILTERED[boxes.label] & keep
        if bike.any() and len(self.racks):
            idx = np.flatnonzero(bike)
            keep[idx[centres_in_racks(boxes.sample[idx], boxes.translation[idx], self.racks)]] = False
        return keep

    def filter(self, config: DetectionConfig) -> "EvalSet":
        """The devkit's filter_eval_boxes on both sides: class range from the ego, GT boxes with no
        LiDAR or radar point, bicycles and motorcycles in a rack."""
        if self.filtered:
            return self
        gk, pk = self.keep_mask(self.gt, config, True), self.keep_mask(self.pred, config, False)
        log.debug("filter: GT %d -> %d boxes, predictions %d -> %d", len(gk), gk.sum(), len(pk), pk.sum())
        return EvalSet(self.samples, self.gt.select(gk), self.pred.select(pk), self.racks, filtered=True)

    def within_band(self, lo: float, hi: float) -> "EvalSet":
        """GT and predictions whose ego distance lies in [lo, hi) m (applied on top of the filters)."""
        g, p = self.ego_dist(self.gt), self.ego_dist(self.pred)
        return replace(self, gt=self.gt.select((g >= lo) & (g < hi)), pred=self.pred.select((p >= lo) & (p < hi)))

    def subset(self, keep: np.ndarray) -> "EvalSet":
        """The samples where `keep` (S,) is True, with their boxes."""
        keep = np.asarray(keep, dtype=bool)
        new_index = np.cumsum(keep) - 1
        g, p = keep[self.gt.sample], keep[self.pred.sample]
        return EvalSet(
            self.samples.select(keep),
            self.gt.select(g).with_sample(new_index[self.gt.sample[g]]),
            self.pred.select(p).with_sample(new_index[self.pred.sample[p]]),
            self.racks.select_samples(keep, new_index), self.filtered,
        )


def build_eval_set(
    frames_or_gt: Sequence[Frame] | GroundTruthSet,
    predictions: Mapping[str, Boxes] | PredictionSet,
    config: DetectionConfig,
    racks: Mapping[str, RackBoxes] | None = None,
) -> EvalSet:
    """GT from frames (or a GroundTruthSet) + predictions (LiDAR-frame Boxes per token, or a global
    PredictionSet), filtered by the protocol."""
    gt = frames_or_gt if isinstance(frames_or_gt, GroundTruthSet) else GroundTruthSet.from_frames(frames_or_gt, racks)
    if not isinstance(predictions, PredictionSet):
        l2g = dict(zip(gt.samples.tokens, gt.samples.lidar_to_global))
        predictions = PredictionSet.from_lidar_boxes(predictions, l2g)
    return EvalSet.build(gt, predictions, config).filter(config)
