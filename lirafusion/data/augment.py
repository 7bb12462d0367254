"""Global training augmentations that keep radar consistent with the LiDAR and the boxes.

One affine map of the BEV plane moves everything: LiDAR xyz, radar xy, box centres, yaws and sizes,
and the velocities (radar vx_comp/vy_comp and box velocity) rotate and mirror with it. What stays:
LiDAR intensity and dt, radar rcs and dt, and the radar height (a constant set by the loader because
the ARS 408 measures no elevation, so no augmentation may move it).

Conventions follow mmdetection3d, which the paper's code uses (`GlobalRotScaleTrans_radar` and
`RandomFlip3D_radar` in LiRaFusion's `plugin/lirafusion/datasets/radar_points.py`, on top of
mmdet3d's `LiDARInstance3DBoxes`):
- rotation about +z by θ: points and velocities rotate, yaw += θ;
- scale s: positions, sizes and box velocities are multiplied by s (mmdet3d's
  `BaseInstance3DBoxes.scale` scales `tensor[:, 7:]`, the velocity, too). LiRaFusion scales only
  radar xyz, not radar velocity ("only scale xyz" in its `RadarPoints.scale`), which leaves radar
  and box velocities disagreeing by the factor s; we scale radar velocity as well by default
  (`scale_radar_velocity`), since a scene stretched by s under the same clock moves s times faster;
- flips: `FlipAxis.X` mirrors across the x axis (y -> -y, vy -> -vy, yaw -> -yaw; mmdet3d's
  'horizontal'), `FlipAxis.Y` across the y axis (x -> -x, vx -> -vx, yaw -> pi - yaw; 'vertical').

Augmented frames are for training only. Their `lidar_to_ego` / `ego_to_global` still describe the
un-augmented sensor: a scaled or mirrored frame has no rigid pose, and a rigid-looking 4x4 with a
reflection in it would silently break `geometry.invert_transform` and quaternion conversions.
Metrics are computed on un-augmented frames; `AugmentParams.bev_affine()` maps back if needed.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.geometry import wrap_angle

if TYPE_CHECKING:  # for the annotation only: gt_database must stay importable without this module
    from lirafusion.data.gt_database import GTPaste

log = logging.getLogger(__name__)

# The paper's augmentation numbers (docs/design.md §1), as in LiRaFusion's
# `lidar_radar_lirafusion_futr3d.py` train pipeline and mmdet3d's nuScenes CenterPoint configs.
PAPER_ROTATION_RANGE_RAD = (-0.3925, 0.3925)  # GlobalRotScaleTrans rot_range, about ±pi/8
PAPER_SCALE_RANGE = (0.95, 1.05)  # scale_ratio_range
PAPER_FLIP_PROB = 0.5  # RandomFlip3D flip_ratio_bev_horizontal = flip_ratio_bev_vertical
# translation_std [0, 0, 0]: mmdet3d's nuScenes CenterPoint and LiRaFusion (which asserts it is 0).
PAPER_TRANSLATION_STD_M = (0.0, 0.0, 0.0)
# LiRaFusion switches GT paste off for the last 7 of its 40 epochs (`FadeOjectSampleHook`,
# num_last_epochs=7), so the model ends on the real distribution. One fraction for every schedule
# length: the zoo's and the tests' schedules are shorter than the paper's.
PAPER_GT_PASTE_FADE_FRACTION = 7 / 40


def gt_paste_epochs(epochs: int, fade_fraction: float = PAPER_GT_PASTE_FADE_FRACTION) -> int:
    """How many of a schedule's first epochs paste GT objects (the rest fade paste out)."""
    if epochs < 1 or not 0.0 <= fade_fraction <= 1.0:
        raise ValueError(f"need epochs >= 1 and a fade fraction in [0, 1], got {epochs}, {fade_fraction}")
    return epochs - round(epochs * fade_fraction)

_LX, _LY, _LZ = LIDAR.indices("x", "y", "z")
_RX, _RY = RADAR.indices("x", "y")
_RVX, _RVY = RADAR.indices("vx_comp", "vy_comp")


class FlipAxis(str, Enum):
    """The mirror line of a BEV flip."""

    X = "x"  # mirror across the x axis: y -> -y, yaw -> -yaw (mmdet3d 'horizontal')
    Y = "y"  # mirror across the y axis: x -> -x, yaw -> pi - yaw (mmdet3d 'vertical')


def _check_range(name: str, r: Sequence[float], positive: bool = False) -> tuple[float, float]:
    if len(r) != 2 or not np.all(np.isfinite(r)) or r[0] > r[1]:
        raise ValueError(f"AugmentConfig.{name} must be a finite (low, high) pair with low <= high, got {r!r}")
    if positive and r[0] <= 0:
        raise ValueError(f"AugmentConfig.{name} must be > 0, got {r!r}")
    return (float(r[0]), float(r[1]))


@dataclass(frozen=True)
class AugmentConfig:
    """What `GlobalAugment` draws per training sample. Defaults are the paper's."""

    rotation_range: tuple[float, float] = PAPER_ROTATION_RANGE_RAD  # rad, uniform
    scale_range: tuple[float, float] = PAPER_SCALE_RANGE  # uniform
    flip_x_prob: float = PAPER_FLIP_PROB  # probability of FlipAxis.X
    flip_y_prob: float = PAPER_FLIP_PROB  # probability of FlipAxis.Y
    translation_std: tuple[float, float, float] = PAPER_TRANSLATION_STD_M  # m, Gaussian per axis
    gt_paste: bool = True  # paste database objects first (mmdet3d's ObjectSample runs before the rest)
    scale_radar_velocity: bool = True  # see the module docstring; False reproduces LiRaFusion's code

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation_range", _check_range("rotation_range", self.rotation_range))
        object.__setattr__(self, "scale_range", _check_range("scale_range", self.scale_range, positive=True))
        for name in ("flip_x_prob", "flip_y_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be a probability in [0, 1], got {p!r}")
        std = tuple(float(s) for s in self.translation_std)
        if len(std) != 3 or any(not np.isfinite(s) or s < 0 for s in std):
            raise ValueError(f"AugmentConfig.translation_std must be three finite values >= 0 (m), got {self.translation_std!r}")
        object.__setattr__(self, "translation_std", std)

    @classmethod
    def identity(cls) -> "AugmentConfig":
        """No augmentation at all (evaluation, debugging)."""
        return cls((0.0, 0.0), (1.0, 1.0), 0.0, 0.0, (0.0, 0.0, 0.0), gt_paste=False)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AugmentConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"AugmentConfig: unknown keys {sorted(unknown)}; known keys are {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@dataclass(frozen=True)
class AugmentParams:
    """One draw of the global augmentation, applied in mmdet3d's order: rotate, scale, translate, flip."""

    angle: float = 0.0  # rad about +z
    scale: float = 1.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, after scaling
    flip_x: bool = False
    flip_y: bool = False

    def bev_affine(self) -> tuple[np.ndarray, np.ndarray]:
        """(2, 2) linear part and (2,) offset with xy_new = L @ xy + t (z: s * z + t_z)."""
        c, s = np.cos(self.angle), np.sin(self.angle)
        flip = np.diag([-1.0 if self.flip_y else 1.0, -1.0 if self.flip_x else 1.0])
        linear = flip @ (self.scale * np.array([[c, -s], [s, c]]))
        return linear, flip @ np.asarray(self.translation[:2], dtype=np.float64)


def _affine_columns(points: np.ndarray, ix: int, iy: int, linear: np.ndarray, shift: np.ndarray) -> None:
    """In place: (x, y) <- linear @ (x, y) + shift on two columns (column-wise: ~2x faster than a
    fancy-indexed (N, 2) @ (2, 2) matmul on these machines)."""
    x, y = points[:, ix].copy(), points[:, iy].copy()
    (a, b), (c, d) = linear.astype(np.float32)
    points[:, ix] = a * x + b * y + np.float32(shift[0])
    points[:, iy] = c * x + d * y + np.float32(shift[1])


def transform_frame(frame: Frame, params: AugmentParams, scale_radar_velocity: bool = True) -> Frame:
    """Apply one global augmentation to every point, box and velocity of `frame`; returns a new frame."""
    linear, shift_xy = params.bev_affine()
    tz = float(params.translation[2])
    s = float(params.scale)

    lidar = frame.lidar.copy()
    _affine_columns(lidar, _LX, _LY, linear, shift_xy)
    lidar[:, _LZ] *= np.float32(s)
    lidar[:, _LZ] += np.float32(tz)

    radar = frame.radar.copy()
    _affine_columns(radar, _RX, _RY, linear, shift_xy)
    # Radar z is the loader's constant: neither scaled nor translated.
    _affine_columns(radar, _RVX, _RVY, linear if scale_radar_velocity else linear / s, np.zeros(2))

    b = frame.gt.boxes
    center = b.center.copy()
    center[:, :2] = b.center[:, :2] @ linear.T + shift_xy
    center[:, 2] = b.center[:, 2] * s + tz
    # The heading vector maps through the same linear part; its angle is the new yaw. This gives
    # yaw + θ for rotations, -yaw for FlipAxis.X and pi - yaw for FlipAxis.Y.
    heading = np.stack([np.cos(b.yaw), np.sin(b.yaw)], axis=1) @ linear.T
    yaw = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    boxes = Boxes(
        center, b.lwh * s, yaw, b.velocity @ linear.T, b.labels.copy(),
        None if b.scores is None else b.scores.copy(), b.classes,
    )
    return frame.copy(lidar=lidar, radar=radar, gt=frame.gt.copy(boxes))


def rotate_frame(frame: Frame, angle: float) -> Frame:
    """Rotate the whole scene about the LiDAR's +z axis by `angle` rad (counter-clockwise from above)."""
    return transform_frame(frame, AugmentParams(angle=float(angle)))


def scale_frame(frame: Frame, s: float, scale_radar_velocity: bool = True) -> Frame:
    """Scale positions, box sizes and velocities by `s` about the LiDAR origin (radar z kept)."""
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"scale factor must be a finite number > 0, got {s!r}")
    return transform_frame(frame, AugmentParams(scale=float(s)), scale_radar_velocity)


def flip_frame(frame: Frame, axis: FlipAxis | str) -> Frame:
    """Mirror the scene across the x axis (`FlipAxis.X`: y -> -y) or the y axis (`FlipAxis.Y`: x -> -x)."""
    axis = FlipAxis(axis)
    return transform_frame(frame, AugmentParams(flip_x=axis is FlipAxis.X, flip_y=axis is FlipAxis.Y))


def translate_frame(frame: Frame, t: Sequence[float]) -> Frame:
    """Shift LiDAR points and boxes by `t` (m); radar moves in x and y only (its z is a constant)."""
    t = tuple(float(v) for v in t)
    if len(t) != 3:
        raise ValueError(f"translation must be 3 values (m), got {t!r}")
    return transform_frame(frame, AugmentParams(translation=t))


class GlobalAugment:
    """`GlobalAugment(config, paste)(frame, rng)`: GT paste (when on), then one random global transform.

    The order is mmdet3d's nuScenes pipeline (ObjectSample, GlobalRotScaleTrans, RandomFlip3D).
    Range filtering and point shuffling come after, in the dataset. With `gt_paste=False` a given
    `paste` is ignored, so a trainer can fade GT paste out for the last epochs (`gt_paste_epochs`) by
    swapping the config only.
    """

    def __init__(self, config: AugmentConfig = AugmentConfig(), paste: "GTPaste | None" = None):
        if config.gt_paste and paste is None:
            raise ValueError(
                "AugmentConfig.gt_paste is on but no GTPaste was given: build a database with "
                "lirafusion.data.gt_database.build_gt_database and pass GTPaste(database), or set gt_paste=False"
            )
        self.config = config
        self.paste = paste if config.gt_paste else None

    def sample_params(self, rng: np.random.Generator) -> AugmentParams:
        c = self.config
        return AugmentParams(
            angle=float(rng.uniform(*c.rotation_range)),
            scale=float(rng.uniform(*c.scale_range)),
            translation=tuple(float(v) for v in rng.normal(0.0, 1.0, 3) * np.asarray(c.translation_std)),
            flip_x=bool(rng.random() < c.flip_x_prob),
            flip_y=bool(rng.random() < c.flip_y_prob),
        )

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        return self.augment(frame, rng)[0]

    def augment(self, frame: Frame, rng: np.random.Generator) -> tuple[Frame, AugmentParams]:
        """The augmented frame and the global transform drawn for it (to map results back)."""
        if self.paste is not None:
            frame = self.paste(frame, rng)
        params = self.sample_params(rng)
        return transform_frame(frame, params, self.config.scale_radar_velocity), params


def class_balanced_indices(
    frames_labels: Sequence[np.ndarray], rng: np.random.Generator, classes: Sequence[str] = CLASSES
) -> list[int]:
    """CBGS resampling (Zhu et al. 2019, arXiv:1908.09492) as mmdet3d's `CBGSDataset` does it.

    Each frame counts once for every class it contains. With n_c such frames for class c and
    D = sum_c n_c, class c gets int(n_c * (1/C) / (n_c / D)) frames drawn with replacement from its
    n_c, so every class ends up with about D / C draws. The indices come grouped by class, as in
    mmdet3d; shuffle them per epoch in the sampler. Classes with no frame are skipped (mmdet3d
    would divide by zero there).

    `frames_labels` hold CLASSES indices; `classes` are the classes the model predicts
    (`DetectorConfig.classes`), C = len(classes). Boxes of other classes are not counted, as in
    mmdet3d, whose 7-class dataset drops the other GT before CBGS sees it.
    """
    unknown = [c for c in classes if c not in CLASS_INDEX]
    if unknown or not classes:
        raise ValueError(f"class_balanced_indices: need classes out of {CLASSES}, got {tuple(classes)}")
    num_classes = len(classes)
    lengths = np.array([len(np.asarray(l).reshape(-1)) for l in frames_labels], dtype=np.int64)
    if lengths.sum() == 0:
        return []
    labels = np.concatenate([np.asarray(l, dtype=np.int64).reshape(-1) for l in frames_labels])
    frame_of = np.repeat(np.arange(len(lengths)), lengths)
    bad = (labels < 0) | (labels >= len(CLASSES))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"frame {frame_of[i]} has label {labels[i]}, outside 0..{len(CLASSES) - 1}")
    position = np.full(len(CLASSES), -1, dtype=np.int64)  # each label's index in `classes`, -1: not counted
    position[[CLASS_INDEX[c] for c in classes]] = np.arange(num_classes)
    label_pos = position[labels]
    counted = label_pos >= 0
    pairs = np.unique(frame_of[counted] * num_classes + label_pos[counted])  # one (frame, class) pair per class present
    pair_frame, pair_class = pairs // num_classes, pairs % num_classes
    n_c = np.bincount(pair_class, minlength=num_classes)
    total = int(n_c.sum())
    frac = 1.0 / num_classes
    out: list[int] = []
    for c in np.flatnonzero(n_c):
        ratio = frac / (n_c[c] / total)
        out += rng.choice(pair_frame[pair_class == c], int(n_c[c] * ratio)).tolist()
    log.info("CBGS: %d frames -> %d samples over %d of %d classes present", len(lengths), len(out),
             int((n_c > 0).sum()), num_classes)
    return out


# ----- the paper's training protocol beyond the global transform (issue 11) --------------------------


def drop_invalid_boxes(frame: Frame) -> Frame:
    """The frame without the GT boxes that no LiDAR and no radar point hits (training only).

    mmdet3d's nuScenes training with `use_valid_flag=True`, as LiRaFusion trains: its info files set
    valid_flag = num_lidar_pts + num_radar_pts > 0 (the annotation's counts) and the dataset drops the
    other boxes when it loads the annotations, before any augmentation. Evaluation keeps every box
    and the devkit's own filters.
    """
    gt = frame.gt
    keep = np.flatnonzero((gt.num_lidar_pts + gt.num_radar_pts) > 0)
    valid = dataclasses.replace(
        gt, boxes=gt.boxes.select(keep), tokens=[gt.tokens[i] for i in keep],
        instance_tokens=[gt.instance_tokens[i] for i in keep], attributes=[gt.attributes[i] for i in keep],
        num_lidar_pts=gt.num_lidar_pts[keep], num_radar_pts=gt.num_radar_pts[keep], visibility=gt.visibility[keep],
    )
    return frame.copy(gt=valid)


def shuffle_lidar(frame: Frame, rng: np.random.Generator) -> Frame:
    """The frame with its LiDAR rows in a random order from `rng` (mmdet3d's PointShuffle; training only).

    Voxelization keeps a full voxel's first points and, over the cap, the first voxels hit, so in the
    loader's order (keyframe rows first) it would always drop the same, older-sweep points. Radar is
    not permuted: early fusion stacks it after the LiDAR and the voxelizer reserves its slots
    (model/voxelize.py). The result no longer has the keyframe rows first, which GT paste relies on:
    shuffle last, after `GlobalAugment`.
    """
    return frame.copy(lidar=np.take(frame.lidar, rng.permutation(len(frame.lidar)), axis=0))
