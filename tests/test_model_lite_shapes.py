"""lite's cheaper shapes (lirafusion/model/lite_shapes.py): lite itself untouched, every shape builds for
every CenterHead variant with the maps' sizes unchanged, saves and loads as a config, paper presets refused."""

from __future__ import annotations

import pytest

from lirafusion.config import DetectorConfig, preset
from lirafusion.model.detector import build_detector, count_parameters
from lirafusion.model.lite_shapes import SHAPE_NAMES, LiteShape, lite_shape


def test_today_is_lite_itself():
    cfg = preset("lite", "full")
    assert lite_shape(cfg, LiteShape.TODAY) is cfg
    assert lite_shape(cfg, "today") is cfg


@pytest.mark.parametrize("shape", [s for s in SHAPE_NAMES if s != "today"])
@pytest.mark.parametrize("fusion", ["lo", "early", "full", "paint"])
def test_every_shape_builds_smaller_with_the_same_grids(shape, fusion):
    base = preset("lite", fusion)
    cfg = lite_shape(base, shape)
    assert cfg.input == base.input and cfg.lidar.voxel == base.lidar.voxel and cfg.radar.pillar == base.radar.pillar
    assert cfg.lidar.backbone_strides == base.lidar.backbone_strides
    assert cfg.lidar.sparse_out_channels == base.lidar.sparse_out_channels  # the BEV width
    model, ref = build_detector(cfg), build_detector(base)
    assert count_parameters(model) < count_parameters(ref)
    assert model.head.grid == ref.head.grid
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg


def test_paper_presets_and_the_trans_head_are_refused():
    with pytest.raises(ValueError, match="paper presets keep the paper's shapes"):
        lite_shape(preset("nuscenes", "full"), "lean")
    with pytest.raises(ValueError, match="lite CenterHead preset"):
        lite_shape(preset("lite", "lo", head="trans"), "lean")
    with pytest.raises(ValueError, match="unknown lite shape 'wide'; choose one of today"):
        lite_shape(preset("lite", "lo"), "wide")


def test_train_takes_a_lite_shape_and_refuses_it_at_a_paper_preset(tmp_path, caplog):
    # `train --lite-shape` is how the shape pilot trains one (assets/zoo_queue.txt's pilot lines).
    from commands import main

    assert main(["train", "--preset", "lite", "--fusion", "lo", "--lite-shape", "lean64", "--print-recipe"]) == 0
    assert main(["train", "--preset", "nuscenes_center", "--fusion", "lo", "--lite-shape", "lean64",
                 "--out", str(tmp_path / "run")]) != 0
    assert "--lite-shape lean64" in caplog.text and "lite CenterHead preset" in caplog.text
    assert not (tmp_path / "run").exists()
