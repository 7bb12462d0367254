"""The shapes of the `lite` preset's dense part, each as complete numbers: the first zoo's (`wide`), the cheaper
ones a pilot compared against it, and `lean64`, which `lite` is now (docs/design.md §2 and §5 "Lite shapes":
chosen by val NDS at equal core-minutes, issue 23's pilot).

A shape sets only widths and depths: of the dense 2D part (LiDAR and radar SECOND blocks, SECONDFPN,
CenterHead branches) and of the sparse encoder's middle stages; voxels, strides, the BEV width and every grid
stay lite's, so the maps keep their sizes and a shape applies to every fusion variant alike.
The step times per shape are in docs/design.md §5 (benchmarks/bench_train.py --lite-shapes).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import Enum

from lirafusion.config import DetectorConfig, HeadKind, Preset


@dataclass(frozen=True)
class ShapeKnobs:
    """Dense-part widths and depths of one shape, all of them."""

    head_channels: int  # hidden channels of each of the 36 CenterHead branches
    share_channels: int  # the head's shared 3x3 conv
    lidar_layers: tuple[int, int]  # 3x3 convs after each LiDAR block's first conv
    radar_layers: tuple[int, int]  # the same for the radar stream
    neck_channels: tuple[int, int]  # SECONDFPN outputs per scale
    stage_channels: tuple[int, int, int, int]  # sparse encoder stages
    block_channels: tuple[int, int]  # LiDAR and radar SECOND outputs per scale


class LiteShape(str, Enum):
    WIDE = "wide"  # the first zoo's lite
    HEAD8 = "head8"  # wide with 8 hidden channels per head branch
    BEV2 = "bev2"  # wide with one 3x3 conv fewer per LiDAR and per radar block
    NECK64 = "neck64"  # wide with a 64 + 64 channel neck (the head's shared conv reads 128)
    SLIM = "slim"  # head8 + bev2 + neck64
    SLIM1 = "slim1"  # slim with one 3x3 conv per block (LiDAR and radar)
    SPARSE32 = "sparse32"  # wide with sparse stages 16, 32, 32, 64: the two deepest strided convs read half
    LEAN = "lean"  # slim1 + sparse32
    LEAN64 = "lean64"  # lean with 64-channel second scales (LiDAR and radar; the fusion's 32^2 gates read 128): lite


LITE_SHAPE = LiteShape.LEAN64  # what `preset("lite", ...)` builds (lirafusion/config.py `_lite`)
_WIDE = ShapeKnobs(head_channels=16, share_channels=32, lidar_layers=(3, 3), radar_layers=(2, 2),
                   neck_channels=(128, 128), stage_channels=(16, 32, 64, 64), block_channels=(64, 128))
_SLIM = dataclasses.replace(_WIDE, head_channels=8, lidar_layers=(2, 2), radar_layers=(1, 1), neck_channels=(64, 64))
_LEAN = dataclasses.replace(_SLIM, lidar_layers=(1, 1), stage_channels=(16, 32, 32, 64))
KNOBS: dict[LiteShape, ShapeKnobs] = {
    LiteShape.WIDE: _WIDE,
    LiteShape.HEAD8: dataclasses.replace(_WIDE, head_channels=8),
    LiteShape.BEV2: dataclasses.replace(_WIDE, lidar_layers=(2, 2), radar_layers=(1, 1)),
    LiteShape.NECK64: dataclasses.replace(_WIDE, neck_channels=(64, 64)),
    LiteShape.SLIM: _SLIM,
    LiteShape.SLIM1: dataclasses.replace(_SLIM, lidar_layers=(1, 1)),
    LiteShape.SPARSE32: dataclasses.replace(_WIDE, stage_channels=(16, 32, 32, 64)),
    LiteShape.LEAN: _LEAN,
    LiteShape.LEAN64: dataclasses.replace(_LEAN, block_channels=(64, 64)),
}
SHAPE_NAMES: tuple[str, ...] = tuple(s.value for s in LiteShape)


def lite_shape(config: DetectorConfig, shape: LiteShape | str) -> DetectorConfig:
    """`config` (a `lite` CenterHead preset) with a shape's dense part (LITE_SHAPE: `config` as it is)."""
    try:
        shape = LiteShape(shape)
    except ValueError:
        raise ValueError(f"unknown lite shape {shape!r}; choose one of {', '.join(SHAPE_NAMES)}") from None
    if config.preset != Preset.LITE.value or config.head_kind is not HeadKind.CENTER:
        raise ValueError(f"lite shapes apply to the lite CenterHead preset, not {config.preset!r} with a "
                         f"{config.head_kind.value} head (the paper presets keep the paper's shapes)")
    k = KNOBS[shape]
    assert config.head is not None and config.neck is not None  # a CenterHead config has both
    return config.replace(
        lidar=dataclasses.replace(config.lidar, backbone_layers=k.lidar_layers, stage_channels=k.stage_channels,
                                  backbone_out=k.block_channels),
        radar=dataclasses.replace(config.radar, backbone_layers=k.radar_layers, backbone_out=k.block_channels),
        neck=dataclasses.replace(config.neck, out_channels=k.neck_channels),
        head=dataclasses.replace(config.head, head_channels=k.head_channels, share_channels=k.share_channels),
    )
