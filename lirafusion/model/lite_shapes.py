"""Cheaper shapes of the `lite` preset: fewer FLOPs in its dense part, chosen by measured step time, for
a pilot to compare by val NDS at equal core-minutes (docs/design.md §5, "Lite shapes").

`lite` itself is unchanged (LiteShape.TODAY). A shape changes only widths and depths: of the dense 2D part
(LiDAR and radar SECOND blocks, SECONDFPN, CenterHead branches) and of the sparse encoder's middle stages;
voxels, strides, the BEV width and every grid stay lite's, so the maps keep their sizes and a shape applies
to every fusion variant alike.
The numbers per shape are in docs/design.md (benchmarks/bench_train.py --lite-shapes).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import Enum

from lirafusion.config import DetectorConfig, HeadKind, Preset


@dataclass(frozen=True)
class ShapeKnobs:
    """Dense-part widths and depths; None keeps lite's value."""

    head_channels: int | None = None  # hidden channels of each of the 36 CenterHead branches (lite 16)
    share_channels: int | None = None  # the head's shared 3x3 conv (lite 32)
    lidar_layers: tuple[int, int] | None = None  # 3x3 convs after each LiDAR block's first conv (lite 3, 3)
    radar_layers: tuple[int, int] | None = None  # the same for the radar stream (lite 2, 2)
    neck_channels: tuple[int, int] | None = None  # SECONDFPN outputs per scale (lite 128, 128)
    stage_channels: tuple[int, int, int, int] | None = None  # sparse encoder stages (lite 16, 32, 64, 64)
    block_channels: tuple[int, int] | None = None  # LiDAR and radar SECOND outputs per scale (lite 64, 128)


class LiteShape(str, Enum):
    TODAY = "today"  # lite as it is
    HEAD8 = "head8"  # 8 hidden channels per head branch
    BEV2 = "bev2"  # one 3x3 conv fewer per LiDAR and per radar block
    NECK64 = "neck64"  # a 64 + 64 channel neck (the head's shared conv reads 128)
    SLIM = "slim"  # head8 + bev2 + neck64
    SLIM1 = "slim1"  # slim with one 3x3 conv per block (LiDAR and radar)
    SPARSE32 = "sparse32"  # sparse stages 16, 32, 32, 64: the two deepest strided convs read half the channels
    LEAN = "lean"  # slim1 + sparse32
    LEAN64 = "lean64"  # lean with 64-channel second scales (LiDAR and radar; the fusion's 32^2 gates read 128)


KNOBS: dict[LiteShape, ShapeKnobs] = {
    LiteShape.TODAY: ShapeKnobs(),
    LiteShape.HEAD8: ShapeKnobs(head_channels=8),
    LiteShape.BEV2: ShapeKnobs(lidar_layers=(2, 2), radar_layers=(1, 1)),
    LiteShape.NECK64: ShapeKnobs(neck_channels=(64, 64)),
    LiteShape.SLIM: ShapeKnobs(head_channels=8, lidar_layers=(2, 2), radar_layers=(1, 1), neck_channels=(64, 64)),
    LiteShape.SLIM1: ShapeKnobs(head_channels=8, lidar_layers=(1, 1), radar_layers=(1, 1), neck_channels=(64, 64)),
    LiteShape.SPARSE32: ShapeKnobs(stage_channels=(16, 32, 32, 64)),
    LiteShape.LEAN: ShapeKnobs(head_channels=8, lidar_layers=(1, 1), radar_layers=(1, 1), neck_channels=(64, 64),
                               stage_channels=(16, 32, 32, 64)),
    LiteShape.LEAN64: ShapeKnobs(head_channels=8, lidar_layers=(1, 1), radar_layers=(1, 1), neck_channels=(64, 64),
                                 stage_channels=(16, 32, 32, 64), block_channels=(64, 64)),
}
SHAPE_NAMES: tuple[str, ...] = tuple(s.value for s in LiteShape)


def lite_shape(config: DetectorConfig, shape: LiteShape | str) -> DetectorConfig:
    """`config` (a `lite` CenterHead preset) with a shape's dense part; TODAY returns it unchanged."""
    try:
        shape = LiteShape(shape)
    except ValueError:
        raise ValueError(f"unknown lite shape {shape!r}; choose one of {', '.join(SHAPE_NAMES)}") from None
    if shape is LiteShape.TODAY:
        return config
    if config.preset != Preset.LITE.value or config.head_kind is not HeadKind.CENTER:
        raise ValueError(f"lite shapes apply to the lite CenterHead preset, not {config.preset!r} with a "
                         f"{config.head_kind.value} head (the paper presets keep the paper's shapes)")
    k = KNOBS[shape]
    assert config.head is not None and config.neck is not None  # a CenterHead config has both
    lidar, radar, neck, head = config.lidar, config.radar, config.neck, config.head
    if k.lidar_layers is not None:
        lidar = dataclasses.replace(lidar, backbone_layers=k.lidar_layers)
    if k.stage_channels is not None:
        lidar = dataclasses.replace(lidar, stage_channels=k.stage_channels)
    if k.radar_layers is not None:
        radar = dataclasses.replace(radar, backbone_layers=k.radar_layers)
    if k.block_channels is not None:
        lidar = dataclasses.replace(lidar, backbone_out=k.block_channels)
        radar = dataclasses.replace(radar, backbone_out=k.block_channels)
    if k.neck_channels is not None:
        neck = dataclasses.replace(neck, out_channels=k.neck_channels)
    if k.head_channels is not None:
        head = dataclasses.replace(head, head_channels=k.head_channels)
    if k.share_channels is not None:
        head = dataclasses.replace(head, share_channels=k.share_channels)
    return config.replace(lidar=lidar, radar=radar, neck=neck, head=head)
