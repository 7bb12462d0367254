"""Typed detector configuration: one dataclass per stage, four named presets, JSON round trip.

`preset("nuscenes")` carries the paper's TransHead-setting numbers (docs/design.md §1, from the
LiRaFusion code's `lidar_radar_lirafusion_futr3d.py` config), `preset("nuscenes_center")` its
CenterHead setting (`centerpoint_7.py`: ±54 m, 0.075 m voxels, DCN heads); `lite` trades resolution
and channels for speed on 2 CPU cores; `tiny` exists for tests. Every variant of the paper's
ablation is the same config with another `FusionMode` / `GateMode`; so are its baselines (EZFusion-LR*'s
radar painting, FUTR3D-LR's radar-reading queries; docs/design.md §1 "Baselines").
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any

from lirafusion.classes import CLASSES, CLASSES_7
from lirafusion.errors import ConfigError


class FusionMode(str, Enum):
    """Which of the paper's fusion stages a model uses (its ablation table), or which of its baselines
    (docs/design.md §1 "Baselines")."""

    LO = "lo"  # LiDAR only: mean voxel encoder, no radar
    EARLY = "early"  # joint voxel encoder over stacked LiDAR + radar points, no radar BEV stream
    MIDDLE = "middle"  # LiDAR-only voxels + radar pillar stream, gated fusion of the two BEV maps
    FULL = "full"  # early + middle: LiRaFusion
    # Baselines: neither early nor middle fusion, and no gates.
    PAINT = "paint"  # EZFusion-LR*: a radar pillar BEV gathered per LiDAR point (5 + C columns), LiDAR-only detector
    QUERY = "query"  # FUTR3D-LR: the TransHead's queries read their nearest radar points (TransHead only)

    @property
    def early_fusion(self) -> bool:
        return self in (FusionMode.EARLY, FusionMode.FULL)

    @property
    def middle_fusion(self) -> bool:
        return self in (FusionMode.MIDDLE, FusionMode.FULL)

    @property
    def uses_radar(self) -> bool:
        return self is not FusionMode.LO

    @property
    def baseline(self) -> bool:
        """One of the paper's baselines rather than a row of its ablation (lo / early / middle / full)."""
        return self in (FusionMode.PAINT, FusionMode.QUERY)

    @property
    def needs_trans_head(self) -> bool:
        """The radar reaches the model only through the TransHead's queries."""
        return self is FusionMode.QUERY


class GateMode(str, Enum):
    """Gate shape of the middle fusion (the paper's code has both; channel-specific is its default)."""

    CHANNEL_SPECIFIC = "channel_specific"  # B x C x H x W gates
    CHANNEL_CONSTANT = "channel_constant"  # B x 1 x H x W gates, broadcast over C


class HeadKind(str, Enum):
    """Which detection head a model has (docs/design.md §1 "Neck and heads")."""

    CENTER = "center"  # SECONDFPN + CenterHead (CenterPoint): the paper's Table II setting
    TRANS = "trans"  # FPN + TransHead (FUTR3D's query decoder): the paper's main table


class Preset(str, Enum):
    TINY = "tiny"
    LITE = "lite"
    NUSCENES = "nuscenes"  # the paper's TransHead setting (Table I): ±51.2 m, 0.1 m voxels
    NUSCENES_CENTER = "nuscenes_center"  # its CenterHead setting (Table II): ±54 m, 0.075 m voxels, DCN heads


# --- range checks: a config read from a checkpoint JSON is data; refuse values that would silently give
# no boxes (NaN threshold, negative caps) or try to allocate terabytes (huge channels, tiny voxels).
MAX_CHANNELS = 4096
MAX_COUNT = 1_000_000  # voxels, boxes, candidates
MAX_GRID_CELLS = 8192  # per axis of the voxel grid
MAX_SWEEPS = 50
MIN_VOXEL_M = 0.01
MAX_QUERIES = 10_000  # TransHead self-attention memory grows with the square


def _fail(owner: object, name: str, value: Any, want: str) -> None:
    raise ConfigError(f"{type(owner).__name__}.{name} must be {want}, got {value!r}")


def _check_int(owner: object, name: str, lo: int, hi: int) -> None:
    v = getattr(owner, name)
    values = v if isinstance(v, tuple) else (v,)
    if not values or not all(isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi for x in values):
        _fail(owner, name, v, f"{'integers' if isinstance(v, tuple) else 'an integer'} in [{lo}, {hi}]")


def _check_float(owner: object, name: str, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False) -> None:
    v = getattr(owner, name)
    values = v if isinstance(v, tuple) else (v,)
    ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
             and (lo < x if lo_open else lo <= x) and x <= hi for x in values)
    if not ok:
        bounds = f" in {'(' if lo_open else '['}{lo}, {hi}]" if math.isfinite(lo) or math.isfinite(hi) else ""
        _fail(owner, name, v, f"finite{bounds}")


def _check_range(owner: object, name: str) -> None:
    r = getattr(owner, name)
    _check_float(owner, name)
    if not all(r[i] < r[i + 3] for i in range(3)):
        _fail(owner, name, r, "x0 y0 z0 x1 y1 z1 with x0 < x1, y0 < y1, z0 < z1")


@dataclass(frozen=True)
class InputConfig:
    """What the frame loader must deliver and the region the model sees (LiDAR frame, metres)."""

    point_range: tuple[float, float, float, float, float, float]  # x0 y0 z0 x1 y1 z1
    lidar_sweeps: int  # keyframe included
    radar_sweeps: int  # per radar sensor, keyframe included

    def __post_init__(self) -> None:
        _check_range(self, "point_range")
        _check_int(self, "lidar_sweeps", 1, MAX_SWEEPS)
        _check_int(self, "radar_sweeps", 1, MAX_SWEEPS)


@dataclass(frozen=True)
class VoxelConfig:
    """Hard voxelization settings (mmcv `Voxelization` semantics)."""

    voxel_size: tuple[float, float, float]
    max_points_per_voxel: int
    max_voxels_train: int
    max_voxels_test: int

    def __post_init__(self) -> None:
        _check_float(self, "voxel_size", MIN_VOXEL_M, 100.0)
        _check_int(self, "max_points_per_voxel", 1, 1024)
        _check_int(self, "max_voxels_train", 1, MAX_COUNT)
        _check_int(self, "max_voxels_test", 1, MAX_COUNT)

    def max_voxels(self, training: bool) -> int:
        return self.max_voxels_train if training else self.max_voxels_test


@dataclass(frozen=True)
class LidarStreamConfig:
    """Voxels -> SECOND sparse encoder -> BEV -> SECOND 2D backbone (two scales)."""

    voxel: VoxelConfig
    stem_channels: int
    stage_channels: tuple[int, int, int, int]
    sparse_out_channels: int
    blocks_per_stage: int
    backbone_out: tuple[int, int]
    backbone_layers: tuple[int, int]  # 3x3 convs after the first conv of each block
    backbone_strides: tuple[int, int]
    # Each voxel's mean x y z intensity dt is multiplied by these before the sparse encoder (docs/design.md §1,
    # the input-scale pilot). All ones: the raw values, as mmdet3d's HardSimpleVFE feeds them (every preset).
    feature_scale: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("stem_channels", "stage_channels", "sparse_out_channels", "backbone_out"):
            _check_int(self, name, 1, MAX_CHANNELS)
        _check_int(self, "blocks_per_stage", 0, 16)
        _check_int(self, "backbone_layers", 0, 64)
        _check_int(self, "backbone_strides", 1, 16)
        _check_float(self, "feature_scale", 0.0, 1e6, lo_open=True)
        if len(self.feature_scale) != 5:
            _fail(self, "feature_scale", self.feature_scale, "5 factors (x y z intensity dt)")


@dataclass(frozen=True)
class RadarStreamConfig:
    """Pillars -> pillar feature net -> scatter -> SECOND 2D backbone aligned with the LiDAR scales."""

    pillar: VoxelConfig  # z size = the whole z range: one cell per pillar
    pfn_channels: tuple[int, int]
    backbone_out: tuple[int, int]
    backbone_layers: tuple[int, int]
    backbone_strides: tuple[int, int]

    def __post_init__(self) -> None:
        _check_int(self, "pfn_channels", 1, MAX_CHANNELS)
        _check_int(self, "backbone_out", 1, MAX_CHANNELS)
        _check_int(self, "backbone_layers", 0, 64)
        _check_int(self, "backbone_strides", 1, 16)


@dataclass(frozen=True)
class FusionConfig:
    mode: FusionMode
    gate: GateMode


@dataclass(frozen=True)
class PaintConfig:
    """EZFusion-LR*'s radar painting (FusionMode.PAINT; docs/design.md §1 "Baselines"): radar pillars on their
    own coarse grid -> pillar feature net -> BEV canvas, whose cell under each LiDAR point is appended to it."""

    pillar: VoxelConfig  # z size = the whole z range: one cell per pillar
    pfn_channels: tuple[int, int]  # the last is the painted feature width (5 + it point columns)

    def __post_init__(self) -> None:
        _check_int(self, "pfn_channels", 1, MAX_CHANNELS)


@dataclass(frozen=True)
class QueryRadarConfig:
    """FUTR3D-LR's radar branch of the TransHead (FusionMode.QUERY; docs/design.md §1 "Baselines"): a point-wise
    MLP over each radar return, and per decoder layer each query's `top_k` nearest returns."""

    point_channels: int  # the MLP's width = the radar feature each query reads (FUTR3D's radar_dims)
    top_k: int  # nearest radar points per query and layer (FUTR3D's radar_topk)

    def __post_init__(self) -> None:
        _check_int(self, "point_channels", 1, MAX_CHANNELS)
        _check_int(self, "top_k", 1, 1024)


@dataclass(frozen=True)
class NeckConfig:
    """SECONDFPN: each backbone scale to `out_channels[i]` at the first scale's resolution, concatenated."""

    out_channels: tuple[int, int]
    upsample_strides: tuple[int, int]

    def __post_init__(self) -> None:
        _check_int(self, "out_channels", 1, MAX_CHANNELS)
        _check_int(self, "upsample_strides", 1, 16)


@dataclass(frozen=True)
class HeadConfig:
    """CenterHead (CenterPoint, mmdet3d's `CenterHead` settings used by the paper's configs)."""

    tasks: tuple[tuple[str, ...], ...]  # class groups, one heatmap head each
    share_channels: int  # shared 3x3 conv out
    head_channels: int  # per-output-head hidden channels
    head_convs: int  # convs per output head, the final one included (mmdet3d's `(out, 2)`)
    heatmap_init_bias: float  # -2.19: sigmoid = 0.1 prior (CenterNet)
    gaussian_overlap: float
    min_radius: int  # heatmap radius floor, cells
    max_objs: int  # boxes per task per frame that get regression targets
    code_weights: tuple[float, ...]  # reg 2, height 1, dim 3, rot 2, vel 2
    bbox_loss_weight: float
    top_k: int  # decode: candidates per task per frame (mmdet3d `max_num`)
    score_threshold: float
    nms_min_radius: tuple[float, ...]  # circle NMS, one per task: SQUARED centre distance, m^2
    post_max_size: int  # boxes kept per task after NMS
    post_center_range: tuple[float, float, float, float, float, float]
    # CenterPoint's `DCNSeparateHead`: per task, a deformable 3x3 conv (mmcv `DCN`, i.e. DCN v1,
    # `dcn_groups` conv groups) adapts the shared features separately for the heatmap and for the
    # regression heads (docs/design.md §1). Off: mmdet3d's plain `SeparateHead`. Configs saved before
    # these fields existed load with the defaults (`_from_jsonable`).
    dcn_heads: bool = False
    dcn_groups: int = 4
    # A 2-bin direction classifier per task (SECOND's `dir_cls`, not in CenterPoint or the paper): it picks
    # which half turn the regressed yaw lies in, against the sin/cos regression's front/back flips
    # (docs/design.md §1 "Budgeted protocol", the direction pilot). Off in every preset.
    direction_classifier: bool = False
    direction_weight: float = 0.2  # its cross-entropy's weight beside the box loss (SECOND's 0.2)

    def __post_init__(self) -> None:
        if not self.tasks or not all(task and all(c in CLASSES for c in task) for task in self.tasks):
            _fail(self, "tasks", self.tasks, f"non-empty groups of the classes {CLASSES}")
        if len(self.classes) != len(set(self.classes)):
            _fail(self, "tasks", self.tasks, "groups that name each class once")
        for name in ("share_channels", "head_channels"):
            _check_int(self, name, 1, MAX_CHANNELS)
        _check_int(self, "head_convs", 1, 16)
        _check_float(self, "heatmap_init_bias")
        _check_float(self, "gaussian_overlap", 0.0, 1.0, lo_open=True)
        _check_int(self, "min_radius", 0, 1024)
        for name in ("max_objs", "top_k", "post_max_size"):
            _check_int(self, name, 1, MAX_COUNT)
        _check_float(self, "code_weights", 0.0)
        if len(self.code_weights) != 10:
            _fail(self, "code_weights", self.code_weights, "10 weights (reg 2, height 1, dim 3, rot 2, vel 2)")
        _check_float(self, "bbox_loss_weight", 0.0)
        _check_float(self, "score_threshold", 0.0, 1.0)
        _check_float(self, "nms_min_radius", 0.0)
        if len(self.nms_min_radius) != len(self.tasks):
            _fail(self, "nms_min_radius", self.nms_min_radius, f"one radius per task ({len(self.tasks)})")
        _check_range(self, "post_center_range")
        _check_int(self, "dcn_groups", 1, MAX_CHANNELS)
        _check_float(self, "direction_weight", 0.0)

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(c for task in self.tasks for c in task)


class CrossAttention(str, Enum):
    """How the TransHead's queries read the FPN maps (docs/design.md §1 "Neck and heads")."""

    # LiRaFusion's (FUTR3D's LiDAR attention with num_points=1): every level once at the reference point,
    # one sigmoid weight per level, no value projection.
    REFERENCE_POINT = "reference_point"
    # Deformable DETR's (FUTR3D master's): num_points learned offsets per head and level, softmax weights
    # over levels x points, a value projection.
    DEFORMABLE = "deformable"


@dataclass(frozen=True)
class TransHeadConfig:
    """FPN + TransHead (FUTR3D's `DeformableFUTR3DHead` with box refinement; docs/design.md §1).

    The box code is cx cy cz (metres, LiDAR frame) log-l log-w log-h sin-yaw cos-yaw vx vy; `code_weights`
    weight its L1 loss (FUTR3D: 1, velocity 0.2). Matching cost: cls_cost_weight x focal cost +
    bbox_cost_weight x L1 over the first 8 code values.
    """

    classes: tuple[str, ...]  # label order of the classification outputs (names in CLASSES)
    fpn_channels: int  # every FPN level's width = the decoder's embedding width
    fpn_levels: int  # the 2 fused scales plus stride-2 extra levels
    num_queries: int
    decoder_layers: int
    num_heads: int  # self-attention heads, and the deformable cross-attention's
    num_points: int  # cross-attention samples per head per level (reference_point: 1, the point itself)
    ffn_channels: int
    dropout: float  # on every residual branch and inside the FFN
    attention_dropout: float  # on the self-attention weights (mmcv's MultiheadAttention drops both)
    focal_alpha: float
    focal_gamma: float
    cls_loss_weight: float
    bbox_loss_weight: float
    cls_cost_weight: float
    bbox_cost_weight: float
    code_weights: tuple[float, ...]  # cx cy cz, log l w h, sin cos, vx vy
    top_k: int  # decode: best (query, class) pairs per frame, no NMS
    score_threshold: float
    post_center_range: tuple[float, float, float, float, float, float]
    # Added after the first TransHead runs, which were built with the deformable attention: a config
    # saved without it loads as what it was trained with (`_from_jsonable`). The presets set it.
    cross_attention: CrossAttention = CrossAttention.DEFORMABLE

    def __post_init__(self) -> None:
        if not self.classes or not all(c in CLASSES for c in self.classes):
            _fail(self, "classes", self.classes, f"a non-empty selection of {CLASSES}")
        if len(self.classes) != len(set(self.classes)):
            _fail(self, "classes", self.classes, "classes named once each")
        _check_int(self, "fpn_channels", 1, MAX_CHANNELS)
        _check_int(self, "fpn_levels", 2, 8)
        _check_int(self, "num_queries", 1, MAX_QUERIES)
        _check_int(self, "decoder_layers", 1, 32)
        _check_int(self, "num_heads", 1, 64)
        _check_int(self, "num_points", 1, 64)
        if not isinstance(self.cross_attention, CrossAttention):
            _fail(self, "cross_attention", self.cross_attention, f"one of {[k.value for k in CrossAttention]}")
        if self.cross_attention is CrossAttention.REFERENCE_POINT and self.num_points != 1:
            _fail(self, "num_points", self.num_points, "1 with the reference_point cross-attention (it reads the point itself)")
        _check_int(self, "ffn_channels", 1, 4 * MAX_CHANNELS)
        if self.fpn_channels % self.num_heads:
            _fail(self, "num_heads", self.num_heads, f"a divisor of fpn_channels ({self.fpn_channels})")
        _check_float(self, "dropout", 0.0, 0.99)
        _check_float(self, "attention_dropout", 0.0, 0.99)
        _check_float(self, "focal_alpha", 0.0, 1.0)
        _check_float(self, "focal_gamma", 0.0, 10.0)
        for name in ("cls_loss_weight", "bbox_loss_weight", "cls_cost_weight", "bbox_cost_weight", "code_weights"):
            _check_float(self, name, 0.0)
        if len(self.code_weights) != 10:
            _fail(self, "code_weights", self.code_weights, "10 weights (cx cy cz, log l w h, sin cos, vx vy)")
        _check_int(self, "top_k", 1, MAX_COUNT)
        _check_float(self, "score_threshold", 0.0, 1.0)
        _check_range(self, "post_center_range")


@dataclass(frozen=True)
class DetectorConfig:
    preset: str
    input: InputConfig
    lidar: LidarStreamConfig
    radar: RadarStreamConfig
    fusion: FusionConfig
    # SECONDFPN + CenterHead: set exactly when head_kind is CENTER. A TRANS model has no use for them (its
    # FPN and head numbers are in `trans_head`), so they are null there: a config describes what is built.
    neck: NeckConfig | None
    head: HeadConfig | None
    # Added with the TransHead; configs saved before (the zoo's) load as CenterHead models (`_from_jsonable`).
    head_kind: HeadKind = HeadKind.CENTER
    trans_head: TransHeadConfig | None = None
    # The baselines' radar settings, each set exactly when its fusion mode is (a config describes what is
    # built); added with them, so older configs load with both null.
    paint: PaintConfig | None = None
    query_radar: QueryRadarConfig | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.head_kind, HeadKind):
            _fail(self, "head_kind", self.head_kind, f"one of {[k.value for k in HeadKind]}")
        if self.head_kind is HeadKind.CENTER:
            if self.neck is None or self.head is None:
                raise ConfigError("DetectorConfig: head_kind 'center' needs neck (SECONDFPN) and head (CenterHead) settings")
            if self.trans_head is not None:
                raise ConfigError("DetectorConfig: trans_head must be null for head_kind 'center'")
        else:
            if self.trans_head is None:
                raise ConfigError("DetectorConfig: head_kind 'trans' needs trans_head settings")
            if self.neck is not None or self.head is not None:
                raise ConfigError("DetectorConfig: neck and head (SECONDFPN / CenterHead settings) must be null for "
                                  "head_kind 'trans'; its FPN and head sizes are in trans_head")
        mode = self.fusion.mode
        for name, value, wanted in (("paint", self.paint, FusionMode.PAINT), ("query_radar", self.query_radar, FusionMode.QUERY)):
            if (value is not None) != (mode is wanted):
                raise ConfigError(f"DetectorConfig: {name} must be set exactly when fusion.mode is {wanted.value!r} "
                                  f"(fusion.mode {mode.value!r}, {name} {'set' if value is not None else 'null'})")
        # The dense voxel grid the sparse encoder and the BEV maps are sized by.
        r = self.input.point_range
        grids = [("lidar.voxel", self.lidar.voxel), ("radar.pillar", self.radar.pillar)]
        if self.paint is not None:
            grids.append(("paint.pillar", self.paint.pillar))
        for stream, cfg in grids:
            cells = [round((r[i + 3] - r[i]) / cfg.voxel_size[i]) for i in range(3)]
            if max(cells) > MAX_GRID_CELLS:
                raise ConfigError(f"{stream}.voxel_size {cfg.voxel_size} over input.point_range {r} gives a "
                                  f"{' x '.join(map(str, cells))} grid; at most {MAX_GRID_CELLS} cells per axis")
        if self.paint is not None:
            size = self.paint.pillar.voxel_size
            cells = [round((r[i + 3] - r[i]) / size[i]) for i in range(3)]
            if cells[2] != 1:
                raise ConfigError(f"paint.pillar.voxel_size z {size[2]} gives {cells[2]} cells over the z range "
                                  f"{r[2]}..{r[5]}; painting pillars span it in one cell")
            # The grid rounds the cell count (grid_shape): rounded down, the range's far strip has no pillar,
            # and its LiDAR points would silently get no radar feature.
            short = [("x", "y")[i] for i in range(2) if cells[i] * size[i] < (r[i + 3] - r[i]) - 1e-6]
            if short:
                raise ConfigError(f"paint.pillar.voxel_size {size} leaves part of input.point_range {r} outside the "
                                  f"pillar grid along {', '.join(short)}; choose a size whose cell count rounds up")

    def check_fusion_head(self) -> None:
        """Raise ValueError unless the fusion mode works with the head (FUTR3D-LR's radar needs the TransHead).

        Not a construction check: a config is data, and `preset(name, 'query')` stays a valid description
        (its JSON round trips); `build_detector` and `train` call this before building anything."""
        if self.fusion.mode.needs_trans_head and self.head_kind is not HeadKind.TRANS:
            raise ValueError(f"fusion mode {self.fusion.mode.value!r} (FUTR3D-LR) feeds the radar points to the TransHead's "
                             f"queries and has no use without them; it needs head_kind 'trans', got "
                             f"{self.head_kind.value!r} (preset(..., head='trans'), main.py train --head trans)")

    @property
    def classes(self) -> tuple[str, ...]:
        if self.trans_head is not None:
            return self.trans_head.classes
        assert self.head is not None
        return self.head.classes

    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DetectorConfig":
        return _from_jsonable(cls, d, "config")

    def replace(self, **changes: Any) -> "DetectorConfig":
        return dataclasses.replace(self, **changes)

    @property
    def velocity_weight(self) -> float:
        """The box code's velocity weight (vx and vy share it): the paper's configs use 0.2."""
        head = self.trans_head if self.trans_head is not None else self.head
        assert head is not None
        return head.code_weights[8]

    def with_lidar_feature_scale(self, scale: tuple[float, float, float, float, float]) -> "DetectorConfig":
        """This config with each voxel's x y z intensity dt multiplied by `scale` (`train --lidar-feature-scale`)."""
        return self.replace(lidar=dataclasses.replace(self.lidar, feature_scale=tuple(float(s) for s in scale)))

    def with_velocity_weight(self, weight: float) -> "DetectorConfig":
        """This config with vx and vy weighted `weight` in the box loss, either head (`train --velocity-weight`;
        docs/design.md §1 "Budgeted protocol" says why a pilot tried another weight than the paper's 0.2)."""
        head = self.trans_head if self.trans_head is not None else self.head
        assert head is not None
        weighted = dataclasses.replace(head, code_weights=(*head.code_weights[:8], weight, weight))
        return self.replace(**{"trans_head" if self.trans_head is not None else "head": weighted})


# `train --lidar-feature-scale o1`: every voxel column to order 1 on bench: x, y in 10 m, z in m, intensity / 10,
# dt in sweep periods (0.05 s). Raw, dt is 0.2 % of what the stem reads (`benchmarks/voxel_features.py`;
# docs/design.md §1, the input-scale pilot).
O1_FEATURE_SCALE = (0.1, 0.1, 1.0, 0.1, 20.0)


# --- Paper numbers (docs/design.md §1; LiRaFusion `lidar_radar_lirafusion_futr3d.py`, `centerpoint_7.py`) ---
NUSCENES_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
NUSCENES_LIDAR_SWEEPS = 10  # keyframe + 9 sweeps (LoadPointsFromMultiSweeps sweeps_num=9)
NUSCENES_RADAR_SWEEPS = 4  # keyframe + 3 (LoadRadarPointsMultiSweeps_lirafusion sweeps_num=4)
FUTR3D_LO_MAX_POINTS = 10  # FUTR3D-LO's voxel cap (its config's max_num_points; LiRaFusion's is 15)
# mmdet3d CenterPoint nuScenes settings, kept by the paper's configs.
CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
POST_CENTER_RANGE = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
# Circle-NMS thresholds per class group (CenterPoint's nuScenes test_cfg `min_radius`), squared m.
NMS_MIN_RADIUS_BY_FIRST_CLASS = {
    "car": 4.0, "truck": 12.0, "bus": 10.0, "barrier": 1.0, "motorcycle": 0.85, "pedestrian": 0.175,
}

TASKS_10 = (
    ("car",), ("truck", "construction_vehicle"), ("bus", "trailer"), ("barrier",),
    ("motorcycle", "bicycle"), ("pedestrian", "traffic_cone"),
)
# The paper's 7-class CenterHead (centerpoint_7.py). Its config reuses the 10-class min_radius list by
# position (giving motorcycle/bicycle 1.0 and pedestrian 0.85); we map thresholds by class instead.
TASKS_7 = (("car",), ("truck",), ("bus", "trailer"), ("motorcycle", "bicycle"), ("pedestrian",))
assert tuple(c for t in TASKS_10 for c in t) == CLASSES  # task order = label order
assert set(c for t in TASKS_7 for c in t) == set(CLASSES_7)


def _head(tasks: tuple[tuple[str, ...], ...], top_k: int) -> HeadConfig:
    return HeadConfig(
        tasks=tasks,
        share_channels=64,  # share_conv_channel=64
        head_channels=64,
        head_convs=2,  # common_heads (out, 2)
        heatmap_init_bias=-2.19,
        gaussian_overlap=0.1,
        min_radius=2,
        max_objs=500,
        code_weights=CODE_WEIGHTS,
        bbox_loss_weight=0.25,
        top_k=top_k,
        score_threshold=0.1,
        nms_min_radius=tuple(NMS_MIN_RADIUS_BY_FIRST_CLASS[t[0]] for t in tasks),
        post_max_size=83,
        post_center_range=POST_CENTER_RANGE,
    )


# --- The baselines' radar settings (docs/design.md §1 "Baselines"), used only by their fusion modes ---
# EZFusion-LR*: 0.6 m radar pillars with 32 channels (the paper's EZFusion-LR* code projects every LiDAR point
# onto a 0.6 m, 32-channel radar BEV; docs/design.md §1 "Baselines"). At most 32 returns per pillar: 4 sweeps of 5 radars put a
# few per 0.6 m cell; the pillar caps are the radar stream's (a frame has a few thousand returns).
PAINT_PILLAR_M = 0.6
PAINT_CHANNELS = 32
NUSCENES_PAINT = PaintConfig(VoxelConfig((PAINT_PILLAR_M, PAINT_PILLAR_M, 8.0), 32, 30000, 40000),
                             (PAINT_CHANNELS, PAINT_CHANNELS))
LITE_PAINT = PaintConfig(VoxelConfig((PAINT_PILLAR_M, PAINT_PILLAR_M, 8.0), 32, 10000, 10000),
                         (PAINT_CHANNELS, PAINT_CHANNELS))
TINY_PAINT = PaintConfig(VoxelConfig((0.8, 0.8, 8.0), 16, 2000, 2000), (8, 8))
# FUTR3D-LR: FUTR3D's radar settings (its camera-radar config: radar_dims 64, radar_topk 30). Radar is cheap:
# lite keeps them (300 queries x 30 neighbours x 64 channels per layer).
NUSCENES_QUERY_RADAR = QueryRadarConfig(point_channels=64, top_k=30)
LITE_QUERY_RADAR = NUSCENES_QUERY_RADAR
TINY_QUERY_RADAR = QueryRadarConfig(point_channels=16, top_k=4)


def _baseline_radar(fusion: FusionConfig, paint: PaintConfig, query: QueryRadarConfig) -> dict[str, Any]:
    """The `paint` / `query_radar` fields of a preset: each set only for its own fusion mode."""
    return {"paint": paint if fusion.mode is FusionMode.PAINT else None,
            "query_radar": query if fusion.mode is FusionMode.QUERY else None}


def _nuscenes(tasks: tuple[tuple[str, ...], ...], fusion: FusionConfig) -> DetectorConfig:
    return DetectorConfig(
        preset=Preset.NUSCENES.value,
        input=InputConfig(NUSCENES_RANGE, NUSCENES_LIDAR_SWEEPS, NUSCENES_RADAR_SWEEPS),
        lidar=LidarStreamConfig(
            voxel=VoxelConfig((0.1, 0.1, 0.2), 15, 90000, 120000),
            stem_channels=16, stage_channels=(16, 32, 64, 128), sparse_out_channels=128, blocks_per_stage=2,
            backbone_out=(128, 256), backbone_layers=(5, 5), backbone_strides=(1, 2),
        ),
        radar=RadarStreamConfig(
            pillar=VoxelConfig((0.2, 0.2, 8.0), 64, 30000, 40000),
            pfn_channels=(64, 64), backbone_out=(128, 256), backbone_layers=(5, 5), backbone_strides=(4, 2),
        ),
        fusion=fusion,
        neck=NeckConfig(out_channels=(256, 256), upsample_strides=(1, 2)),
        head=_head(tasks, top_k=500),
        **_baseline_radar(fusion, NUSCENES_PAINT, NUSCENES_QUERY_RADAR),
    )


# --- The paper's CenterHead setting (LiRaFusion `centerpoint_7.py` = mmdet3d's CenterPoint 0.075 m nuScenes
# config with DCN heads and circle NMS; Table II and CenterPoint-7 use it) ---
NUSCENES_CENTER_RANGE = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
# 0.075 x 0.075 x 0.2 m: 1440 x 1440 x 40 voxels, sparse shape 41 x 1440 x 1440. At most 10 points per
# voxel and 90k / 120k voxels (train / test), as `centerpoint_7.py` and mmdet3d's 0.075 m config (which
# inherits them from its 0.1 m base) set them; CenterPoint's own det3d config raises the voxel cap to
# 120k / 160k.
NUSCENES_CENTER_VOXEL = VoxelConfig((0.075, 0.075, 0.2), 10, 90000, 120000)
# Radar pillars: the paper publishes no LiDAR-radar CenterHead config, so the radar stream is the
# `nuscenes` one with the pillar resized to keep the scales aligned. The LiDAR maps are 1440 / 8 = 180
# cells (0.6 m) and 90; the radar backbone's strides (4, 2) need a 720 x 720 canvas, i.e. 108 m / 720 =
# 0.15 m pillars (0.2 m would give 540 -> 135, which does not fuse). Max pillars as in `nuscenes`: a
# frame has a few thousand radar returns, far below them.
NUSCENES_CENTER_PILLAR = VoxelConfig((0.15, 0.15, 8.0), 64, 30000, 40000)


def _nuscenes_center(tasks: tuple[tuple[str, ...], ...], fusion: FusionConfig) -> DetectorConfig:
    base = _nuscenes(tasks, fusion)
    return base.replace(
        preset=Preset.NUSCENES_CENTER.value,
        input=InputConfig(NUSCENES_CENTER_RANGE, NUSCENES_LIDAR_SWEEPS, NUSCENES_RADAR_SWEEPS),
        lidar=dataclasses.replace(base.lidar, voxel=NUSCENES_CENTER_VOXEL),
        radar=dataclasses.replace(base.radar, pillar=NUSCENES_CENTER_PILLAR),
        # The same CenterHead numbers (out_size_factor 8, post_center_range ±61.2 m, circle NMS with
        # squared radii car 4, truck 12, bus 10, barrier 1, motorcycle 0.85, pedestrian 0.175 m^2, 83
        # boxes per task, top 500, score > 0.1), plus DCNSeparateHead with 4 conv groups. EZFusion-LR*'s
        # 0.6 m painting pillars are `nuscenes`' (108 m / 0.6 = 180 cells, as that code's CenterPoint grid).
        head=dataclasses.replace(base.head, dcn_heads=True, dcn_groups=4),
    )


def _lite(tasks: tuple[tuple[str, ...], ...], fusion: FusionConfig) -> DetectorConfig:
    # Chosen by measurement on these 2-core machines (benchmarks/bench_detector.py). The sparse encoder
    # and voxelization dominate: its residual SubM blocks cost 2-3x the rest of the encoder, so lite
    # has none (stem SubM + the strided convs); z cells of 0.25 m (33 layers -> 1 in BEV) cut voxels
    # further; LITE_LIDAR_SWEEPS says why 5 sweeps. 0.2 m voxels give a 64 x 64 BEV (1.6 m cells); 0.4 m
    # radar pillars keep the radar maps aligned (256 / 4 = 64). The dense part and the sparse middle stages
    # are lirafusion/model/lite_shapes.py's `lean64` (one 3x3 conv after each block's first, 64-channel
    # scales, a 64 + 64 neck, 8 channels a head branch): 1.7x cheaper a training step than the first zoo's
    # (`wide`) and ahead of it at equal core-minutes (docs/design.md §2, issue 23's pilot).
    return DetectorConfig(
        preset=Preset.LITE.value,
        input=InputConfig(NUSCENES_RANGE, LITE_LIDAR_SWEEPS, LITE_RADAR_SWEEPS),
        lidar=LidarStreamConfig(
            voxel=VoxelConfig((0.2, 0.2, 0.25), 10, 60000, 60000),
            stem_channels=16, stage_channels=(16, 32, 32, 64), sparse_out_channels=64, blocks_per_stage=0,
            backbone_out=(64, 64), backbone_layers=(1, 1), backbone_strides=(1, 2),
        ),
        radar=RadarStreamConfig(
            pillar=VoxelConfig((0.4, 0.4, 8.0), 32, 10000, 10000),
            pfn_channels=(32, 32), backbone_out=(64, 64), backbone_layers=(1, 1), backbone_strides=(4, 2),
        ),
        fusion=fusion,
        neck=NeckConfig(out_channels=(64, 64), upsample_strides=(1, 2)),
        head=dataclasses.replace(_head(tasks, top_k=300), share_channels=32, head_channels=8),
        **_baseline_radar(fusion, LITE_PAINT, LITE_QUERY_RADAR),
    )


# Keyframe + 4 sweeps (200 ms). With 2 (50 ms: a car at 7 m/s moves 0.35 m, under two 0.2 m voxels) the
# first zoo learned no velocity: its full_cs predicted 0.10 m/s on average for moving val cars (GT 7.0 m/s;
# 278 matched moving cars in 60 bench val frames), car velocity error 4.2 m/s. 5 sweeps cost +8 % a
# training step (batch 4, 1 thread: 45k -> 84k points a frame, measured on bench train frames).
LITE_LIDAR_SWEEPS = 5
LITE_RADAR_SWEEPS = NUSCENES_RADAR_SWEEPS  # radar is cheap: keep the paper's 4
TINY_RANGE = (-12.8, -12.8, -5.0, 12.8, 12.8, 3.0)


def _tiny(tasks: tuple[tuple[str, ...], ...], fusion: FusionConfig) -> DetectorConfig:
    return DetectorConfig(
        preset=Preset.TINY.value,
        input=InputConfig(TINY_RANGE, 1, 1),
        lidar=LidarStreamConfig(
            voxel=VoxelConfig((0.2, 0.2, 0.2), 8, 20000, 20000),
            stem_channels=8, stage_channels=(8, 8, 16, 16), sparse_out_channels=16, blocks_per_stage=1,
            backbone_out=(16, 32), backbone_layers=(1, 1), backbone_strides=(1, 2),
        ),
        radar=RadarStreamConfig(
            pillar=VoxelConfig((0.4, 0.4, 8.0), 16, 2000, 2000),
            pfn_channels=(16, 16), backbone_out=(16, 32), backbone_layers=(1, 1), backbone_strides=(4, 2),
        ),
        fusion=fusion,
        neck=NeckConfig(out_channels=(32, 32), upsample_strides=(1, 2)),
        head=dataclasses.replace(_head(tasks, top_k=100), share_channels=16, head_channels=16),
        **_baseline_radar(fusion, TINY_PAINT, TINY_QUERY_RADAR),
    )


# --- TransHead settings (docs/design.md §1; LiRaFusion `lidar_radar_lirafusion_futr3d.py`: FPNV2 to 4 x 256,
# DeformableFUTR3DHead with 600 queries, 6 layers, 8 heads, FFN 512, dropout 0.1, box refinement, focal
# loss 2.0 (alpha 0.25, gamma 2) + L1 0.25 with velocity code weight 0.2, matching costs 2.0 / 0.25,
# NMSFreeCoder top 300 with post_center_range +-61.2 m, z +-10, no score threshold) ---


def _trans_head(classes: tuple[str, ...], channels: int, queries: int, layers: int, heads: int, points: int,
                ffn: int, dropout: float, attention_dropout: float, attention: CrossAttention) -> TransHeadConfig:
    return TransHeadConfig(
        classes=classes, fpn_channels=channels, fpn_levels=4, num_queries=queries, decoder_layers=layers,
        num_heads=heads, num_points=points, ffn_channels=ffn, dropout=dropout, attention_dropout=attention_dropout,
        focal_alpha=0.25, focal_gamma=2.0, cls_loss_weight=2.0, bbox_loss_weight=0.25,
        cls_cost_weight=2.0, bbox_cost_weight=0.25, code_weights=CODE_WEIGHTS,
        top_k=300, score_threshold=0.0, post_center_range=POST_CENTER_RANGE, cross_attention=attention,
    )


def _trans_nuscenes(classes: tuple[str, ...]) -> TransHeadConfig:
    # The paper's LiDAR cross-attention (its config's `FUTR3DCrossAtten` with num_points=1): every level
    # read once at the reference point, sigmoid weights, no value projection.
    return _trans_head(classes, channels=256, queries=600, layers=6, heads=8, points=1, ffn=512, dropout=0.1,
                       attention_dropout=0.1, attention=CrossAttention.REFERENCE_POINT)


def _trans_lite(classes: tuple[str, ...]) -> TransHeadConfig:
    # Measured here (2-core Xeon, no AMX, 1 thread, load ~1.5-2; FPN + head forward, loss and backward on
    # lite full-fusion maps, batch 4, 30 boxes a frame, min of 5): SECONDFPN + CenterHead 1226 ms; at 128
    # channels (the lite neck's width, as FUTR3D's 256 is the paper's) 150 / 300 / 600 queries x 3 layers
    # 867 / 1152 / 2041 ms, 300 x 6 1928 ms, 600 x 6 3264 ms; 64 channels x 300 x 3 951 ms. 300 queries x
    # 3 layers costs what the CenterHead costs (inference, batch 1: 148 against 99 ms) and still exceeds
    # the objects of a frame several times. The self-attention's weight dropout is off: its random mask
    # over B x heads x Q x Q weights took ~70 ms a layer at batch 4 (a third of the head's forward).
    # (Those timings had the deformable attention.) The paper's reference-point attention, measured against
    # it (benchmarks/bench_trans_attention.py, docs/design.md §1 "Neck and heads"): 390 against 675 ms a
    # training step of FPN + head, and the lower loss in a 100-step overfit of 2 frames.
    return _trans_head(classes, channels=128, queries=300, layers=3, heads=8, points=1, ffn=256, dropout=0.1,
                       attention_dropout=0.0, attention=CrossAttention.REFERENCE_POINT)


def _trans_tiny(classes: tuple[str, ...]) -> TransHeadConfig:
    # The smallest that still overfits one frame (tests/test_trans_head.py); no dropout, so it does so fast.
    # It keeps the deformable attention, so the suite's tiny-model tests cover the other kind too
    # (tests/test_trans_head_attention.py builds tiny models with the paper's).
    return _trans_head(classes, channels=32, queries=50, layers=2, heads=4, points=2, ffn=64, dropout=0.0,
                       attention_dropout=0.0, attention=CrossAttention.DEFORMABLE)


_PRESETS = {Preset.TINY: _tiny, Preset.LITE: _lite, Preset.NUSCENES: _nuscenes, Preset.NUSCENES_CENTER: _nuscenes_center}
_TRANS_PRESETS = {Preset.TINY: _trans_tiny, Preset.LITE: _trans_lite, Preset.NUSCENES: _trans_nuscenes}
PRESET_NAMES: tuple[str, ...] = tuple(p.value for p in Preset)


def preset(
    name: str | Preset,
    fusion: FusionMode | str = FusionMode.FULL,
    gate: GateMode | str = GateMode.CHANNEL_SPECIFIC,
    seven_classes: bool = False,
    head: HeadKind | str = HeadKind.CENTER,
) -> DetectorConfig:
    """A named preset with the given fusion variant; `seven_classes` gives the 7 classes of the paper's
    CenterHead models (with `nuscenes_center`: the Table II setting; `lo` with them is CenterPoint-7); `head`
    picks CenterHead or TransHead (`nuscenes` + TRANS is the paper's Table I setting). The baselines are
    fusion variants too: `paint` (EZFusion-LR*, either head) and `query` (FUTR3D-LR, whose config is valid
    data with either head but builds only with the TransHead: `DetectorConfig.check_fusion_head`)."""
    try:
        p = Preset(name)
    except ValueError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESET_NAMES)}") from None
    try:
        fc = FusionConfig(FusionMode(fusion), GateMode(gate))
    except ValueError as e:
        raise ValueError(
            f"{e}; fusion is one of {[m.value for m in FusionMode]}, gate one of {[g.value for g in GateMode]}"
        ) from None
    try:
        kind = HeadKind(head)
    except ValueError:
        raise ValueError(f"unknown head {head!r}; choose one of {[k.value for k in HeadKind]}") from None
    tasks = TASKS_7 if seven_classes else TASKS_10
    cfg = _PRESETS[p](tasks, fc)
    if kind is HeadKind.CENTER:
        return cfg
    if p not in _TRANS_PRESETS:
        raise ValueError(f"preset {p.value!r} is the paper's CenterHead setting; its TransHead setting is 'nuscenes'")
    classes = tuple(c for t in tasks for c in t)
    cfg = cfg.replace(neck=None, head=None, head_kind=HeadKind.TRANS, trans_head=_TRANS_PRESETS[p](classes))
    if p is Preset.NUSCENES and fc.mode is FusionMode.LO:
        # FUTR3D-LO's official config (`futr3d-lo.py`) caps voxels at 10 points; the LiRaFusion config at 15
        # (docs/design.md §1 "Recipes").
        cfg = cfg.replace(lidar=dataclasses.replace(cfg.lidar, voxel=dataclasses.replace(
            cfg.lidar.voxel, max_points_per_voxel=FUTR3D_LO_MAX_POINTS)))
    return cfg


# --- JSON round trip -------------------------------------------------------------------------------


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, Enum):
        return obj.value
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_jsonable(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_to_jsonable(v) for v in obj]
    return obj


def _from_jsonable(tp: Any, value: Any, where: str) -> Any:
    """Rebuild a value of (resolved) type `tp` from JSON, naming the field on any mismatch."""
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        # `X | None`: null, or an X (the only unions the configs use).
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            if len(args) < len(typing.get_args(tp)):
                return None
            raise ValueError(f"{where}: must not be null")
        if len(args) != 1:
            raise ValueError(f"{where}: unsupported union type {tp}")
        return _from_jsonable(args[0], value, where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object for {tp.__name__}, got {type(value).__name__}")
        hints = typing.get_type_hints(tp)
        names = {f.name for f in fields(tp)}
        # A field with a default was added after configs were first saved: absent, it takes the default.
        required = {f.name for f in fields(tp)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
        missing = sorted(required - value.keys())
        unknown = sorted(value.keys() - names)
        if missing or unknown:
            raise ValueError(f"{where}: {tp.__name__} fields missing {missing}, unknown {unknown}")
        built = {n: _from_jsonable(hints[n], value[n], f"{where}.{n}") for n in names if n in value}
        try:
            return tp(**built)
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None
    if isinstance(tp, type) and issubclass(tp, Enum):
        try:
            return tp(value)
        except ValueError:
            raise ValueError(f"{where}: {value!r} is not one of {[m.value for m in tp]}") from None
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_jsonable(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_from_jsonable(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def config_differences(a: DetectorConfig, b: DetectorConfig) -> list[str]:
    """Dotted names of the fields where two configs differ, with both values."""
    out: list[str] = []

    def walk(x: Any, y: Any, path: str) -> None:
        if isinstance(x, dict) and isinstance(y, dict):
            for k in sorted(x.keys() | y.keys()):
                walk(x.get(k), y.get(k), f"{path}.{k}" if path else k)
        elif x != y:
            out.append(f"{path}: {x!r} != {y!r}")

    walk(a.to_dict(), b.to_dict(), "")
    return out


__all__ = [
    "FusionMode", "GateMode", "HeadKind", "Preset", "InputConfig", "VoxelConfig", "LidarStreamConfig",
    "RadarStreamConfig", "FusionConfig", "PaintConfig", "QueryRadarConfig", "NeckConfig", "HeadConfig",
    "CrossAttention", "TransHeadConfig", "DetectorConfig", "preset", "PRESET_NAMES", "config_differences", "LrSchedule",
    "StepSchedule", "StepRecipe", "step_recipe", "TrainConfig",

]


# --- training -------------------------------------------------------------------------------------


class LrSchedule(str, Enum):
    """How the learning rate moves over a run (both with AdamW, the paper's optimiser)."""

    ONE_CYCLE = "one_cycle"  # one cycle over the run (mmdet3d's cyclic CenterPoint schedule): the CenterHead default
    STEP = "step"  # linear warm-up, then x gamma at given epochs (FUTR3D's and the paper's TransHead recipe)


# Without --schedule: the head's own recipe (lirafusion/train.py resolves it).
DEFAULT_SCHEDULE = {HeadKind.CENTER: LrSchedule.ONE_CYCLE, HeadKind.TRANS: LrSchedule.STEP}
ONE_CYCLE_LR = 1e-3  # the one-cycle peak the zoo was trained with


@dataclass(frozen=True)
class StepSchedule:
    """mmcv's `step` lr policy with linear warm-up, as FUTR3D / LiRaFusion's TransHead configs use it.

    Iteration i (0-based, counted over the run) of epoch e (0-based) trains at
    lr x gamma^(#decay epochs <= e) x w(i), with w(i) = 1 - (1 - i / warmup_iters)(1 - warmup_ratio) for
    i < warmup_iters (so the first step runs at warmup_ratio x lr) and 1 after.
    """

    warmup_iters: int
    warmup_ratio: float
    decay_epochs: tuple[int, ...]  # mmcv's `step`: from these epochs on (0-based) the lr is multiplied by gamma
    gamma: float = 0.1

    def __post_init__(self) -> None:
        _check_int(self, "warmup_iters", 0, MAX_COUNT)
        _check_float(self, "warmup_ratio", 0.0, 1.0, lo_open=True)
        if not isinstance(self.decay_epochs, tuple) or not all(
                isinstance(e, int) and not isinstance(e, bool) and 0 < e <= 10_000 for e in self.decay_epochs):
            _fail(self, "decay_epochs", self.decay_epochs, "a tuple of epochs in [1, 10000]")
        _check_float(self, "gamma", 0.0, 1.0, lo_open=True)

    def factor(self, step: int, steps_per_epoch: int) -> float:
        """The lr multiplier of 0-based optimizer step `step`."""
        epoch = step // max(steps_per_epoch, 1)
        f = self.gamma ** sum(epoch >= e for e in self.decay_epochs)
        if step < self.warmup_iters:
            f *= 1.0 - (1.0 - step / self.warmup_iters) * (1.0 - self.warmup_ratio)
        return f


@dataclass(frozen=True)
class StepRecipe:
    """A preset's step-schedule defaults: the run length and lr they were chosen for, and the schedule."""

    epochs: int
    lr: float
    schedule: StepSchedule
    note: str


STEP_RECIPES: dict[Preset, StepRecipe] = {
    # The paper's TransHead recipe (its TransHead config, as FUTR3D's LiDAR ones; docs/design.md §1 "Baselines"):
    # AdamW 2e-4, weight decay 0.01, clip 35, 40 epochs, 500 warm-up iterations from lr / 3, x 0.1 from
    # epoch 37 on (the last 3 epochs), batch 8 per GPU.
    Preset.NUSCENES: StepRecipe(40, 2e-4, StepSchedule(500, 1.0 / 3.0, (37,)), "the paper's 40-epoch recipe"),
    # A plain `--schedule step` run's defaults: the paper's shape over the TrainConfig default of 20 epochs
    # (decay for the last 2). The zoo does not use them: its runs pass their flags (`zoo.zoo_schedule`,
    # whose length the convergence study picks; 200 warm-up steps of 280 an epoch).
    Preset.LITE: StepRecipe(20, 2e-4, StepSchedule(500, 1.0 / 3.0, (18,)), "the paper's shape over 20 epochs"),
    # Tests: a few steps of warm-up, one decay.
    Preset.TINY: StepRecipe(3, 1e-3, StepSchedule(4, 1.0 / 3.0, (2,)), "tests"),
}


def step_recipe(preset_name: str | Preset) -> StepRecipe:
    """The step-schedule defaults of a preset (`nuscenes_center`, the CenterHead setting, takes `nuscenes`')."""
    p = Preset(preset_name)
    return STEP_RECIPES.get(p, STEP_RECIPES[Preset.NUSCENES])


@dataclass
class TrainConfig:
    """Optimisation settings. The paper: AdamW 2e-4, wd 0.01, clip 35, 40 epochs, batch 64 on 8 GPUs
    (the TransHead's step recipe, `STEP_RECIPES`); the zoo's CenterHead models: one-cycle.

    `schedule`, `lr` and `step` left None take the head's and preset's defaults (`lirafusion.train.resolve_schedule`,
    which `train` applies first, so a run folder records the values it used).
    """

    epochs: int = 20
    batch_size: int = 4  # per process
    lr: float | None = None  # one-cycle peak (ONE_CYCLE_LR) / step base lr (the preset's recipe)
    weight_decay: float = 0.01
    grad_clip: float = 35.0
    schedule: LrSchedule | None = None  # None: DEFAULT_SCHEDULE[head kind]
    pct_start: float = 0.4  # one-cycle: mmdet3d's cyclic schedule for CenterPoint peaks at 40 %
    div_factor: float = 10.0
    final_div_factor: float = 1e4
    # One-cycle: AdamW's beta1 at the lr peak and at both ends (it cycles against the lr). None: torch's
    # OneCycleLR default, 0.85 / 0.95; the paper presets' CenterHead runs take CenterPoint-7's 0.805 / 0.9
    # (`lirafusion.zoo.schedule`, docs/design.md §1 "Recipes"). Added later: absent in older run configs.
    beta1: tuple[float, float] | None = None
    step: StepSchedule | None = None  # step: None = the preset's recipe (STEP_RECIPES)
    bf16: bool = False  # autocast the forward in bf16 (CPU AMX / GPU); measured per machine
    workers: int = 2
    seed: int = 0
    gt_paste: bool = True
    # Epochs (from the first) that paste GT objects; None: all but the paper's fade-out share at the end
    # (`gt_paste_epochs`). The zoo fixes it, so a run extended epoch by epoch pastes as a fresh one would.
    paste_epochs: int | None = None
    paste_radar: bool = True  # paste each object's radar returns with its LiDAR points (the paper: LiDAR only)
    augment: bool = True
    class_balanced: bool = False
    # Samples per epoch, drawn from the epoch's shuffled order (CBGS's resampled list, or the frames): None takes
    # them all. A CBGS epoch holds several plain epochs' samples; capped at the frame count it costs what a plain
    # epoch does, so a pilot compares the two at equal steps and the same schedule (docs/design.md §1).
    epoch_frames: int | None = None
    # Probability that a training frame comes without radar (sensor failure); 0 in the zoo, so its
    # fusion models show what radar-always training gives when the radar fails (assets/RESULTS.md).
    radar_dropout: float = 0.0
    max_steps: int | None = None  # stop early (tests, smoke runs)
    val_every: int = 1  # epochs
    train_split: str = "train"
    val_split: str = "val"
    log_every: int = 1
    # Warm start (`train --init-from`, lirafusion/warm_start.py): a checkpoint or run folder whose matching
    # tensors a fresh run starts from; a resumed run ignores it (its state holds the weights).
    init_from: str | None = None
    extra: dict = field(default_factory=dict)
