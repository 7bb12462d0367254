"""lite's shapes (lirafusion/model/lite_shapes.py): lite is lean64, every other shape (the first zoo's `wide`
among them) builds larger for every CenterHead variant with the maps' sizes unchanged, saves and loads as a
config, paper presets refused."""

from __future__ import annotations

import pytest

from lirafusion.config import DetectorConfig, preset
from lirafusion.model.detector import build_detector, count_parameters
from lirafusion.model.lite_shapes import LITE_SHAPE, SHAPE_NAMES, LiteShape, lite_shape


@pytest.mark.parametrize("fusion", ["lo", "early", "middle", "full", "paint"])
def test_lean64_is_lite_itself(fusion):
    cfg = preset("lite", fusion)
    assert LITE_SHAPE is LiteShape.LEAN64 and lite_shape(cfg, "lean64") == cfg


def test_wide_is_the_first_zoos_lite():
    cfg = lite_shape(preset("lite", "full"), "wide")
    assert cfg.lidar.backbone_out == cfg.radar.backbone_out == (64, 128) and cfg.neck.out_channels == (128, 128)
    assert cfg.lidar.backbone_layers == (3, 3) and cfg.radar.backbone_layers == (2, 2)
    assert cfg.lidar.stage_channels == (16, 32, 64, 64) and (cfg.head.head_channels, cfg.head.share_channels) == (16, 32)
    assert count_parameters(build_detector(cfg)) == 2_462_630  # the first zoo's full_cs (2.46 M, docs/design.md §5)


@pytest.mark.parametrize("shape", [s for s in SHAPE_NAMES if s != LITE_SHAPE.value])
@pytest.mark.parametrize("fusion", ["lo", "early", "full", "paint"])
def test_every_other_shape_builds_larger_with_the_same_grids(shape, fusion):
    base = preset("lite", fusion)
    cfg = lite_shape(base, shape)
    assert cfg.input == base.input and cfg.lidar.voxel == base.lidar.voxel and cfg.radar.pillar == base.radar.pillar
    assert cfg.lidar.backbone_strides == base.lidar.backbone_strides
    assert cfg.lidar.sparse_out_channels == base.lidar.sparse_out_channels  # the BEV width
    model, ref = build_detector(cfg), build_detector(base)
    assert count_parameters(model) > count_parameters(ref)
    assert model.head.grid == ref.head.grid
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg


def test_paper_presets_and_the_trans_head_are_refused():
    with pytest.raises(ValueError, match="paper presets keep the paper's shapes"):
        lite_shape(preset("nuscenes", "full"), "lean")
    with pytest.raises(ValueError, match="lite CenterHead preset"):
        lite_shape(preset("lite", "lo", head="trans"), "lean")
    with pytest.raises(ValueError, match="unknown lite shape 'today'; choose one of wide"):
        lite_shape(preset("lite", "lo"), "today")


def test_train_takes_a_lite_shape_and_refuses_it_at_a_paper_preset(tmp_path, caplog):
    # `train --lite-shape` trains another shape (the shape pilot's way, assets/pilot/shape_lean64).
    from commands import main

    assert main(["train", "--preset", "lite", "--fusion", "lo", "--lite-shape", "wide", "--print-recipe"]) == 0
    assert main(["train", "--preset", "nuscenes_center", "--fusion", "lo", "--lite-shape", "lean64",
                 "--out", str(tmp_path / "run")]) != 0
    assert "--lite-shape lean64" in caplog.text and "lite CenterHead preset" in caplog.text
    assert not (tmp_path / "run").exists()
