"""The voxel features' scale (LidarStreamConfig.feature_scale, `train --lidar-feature-scale o1`): the encoders
scale their LiDAR columns only, a warm start from a raw-scale model rescales the stem so the first forward is
the source's, configs saved before the field load raw, and the recipe names it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_detector import make_frame

from commands import main
from lirafusion.config import O1_FEATURE_SCALE, DetectorConfig, FusionMode, preset
from lirafusion.data.schema import FUSED
from lirafusion.model.checkpoint import save_checkpoint
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch
from lirafusion.model.voxel_encoders import JointVoxelEncoder, MeanVoxelEncoder
from lirafusion.warm_start import STEM_WEIGHT, warm_start

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_encoders_scale_the_lidar_columns_only():
    torch.manual_seed(0)
    points, num = torch.randn(7, 4, len(FUSED)), torch.tensor([1, 2, 3, 4, 4, 2, 1])
    points[..., FUSED.index("sensor_flag")] = torch.tensor([0.0, 1.0, 0.0, 1.0])  # LiDAR and radar rows
    scale = torch.tensor(O1_FEATURE_SCALE)
    raw, scaled = MeanVoxelEncoder(5)(points[..., :5], num), MeanVoxelEncoder(5, O1_FEATURE_SCALE)(points[..., :5], num)
    torch.testing.assert_close(scaled, raw * scale)
    joint = JointVoxelEncoder()
    joint_scaled = JointVoxelEncoder(O1_FEATURE_SCALE)
    joint_scaled.radar_proj.load_state_dict(joint.radar_proj.state_dict())
    a, b = joint(points, num), joint_scaled(points, num)
    torch.testing.assert_close(b[:, :5], a[:, :5] * scale)
    torch.testing.assert_close(b[:, 5:], a[:, 5:])  # the radar columns as they are


@pytest.fixture(scope="module")
def raw_lo(tmp_path_factory):
    torch.manual_seed(1)
    cfg = preset("tiny", fusion=FusionMode.LO)
    model = build_detector(cfg)
    with torch.no_grad():  # trained-looking weights
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    folder = tmp_path_factory.mktemp("lo")
    save_checkpoint(folder / "model", model, cfg)
    return folder, model.eval()


@pytest.mark.parametrize("fusion", [FusionMode.LO, FusionMode.EARLY])
def test_a_warm_start_from_raw_inputs_rescales_the_stem_and_keeps_the_first_forward(raw_lo, fusion):
    folder, lo = raw_lo
    cfg = preset("tiny", fusion=fusion).with_lidar_feature_scale(O1_FEATURE_SCALE)
    model = build_detector(cfg)
    ws = warm_start(model, cfg, folder)
    assert len(ws.rescaled) == 1 and ws.rescaled[0].startswith(STEM_WEIGHT)
    assert any(line.startswith(f"  rescaled {STEM_WEIGHT}") for line in ws.log_lines())
    assert ws.to_json()["rescaled"] == list(ws.rescaled)
    w, w_lo = model.state_dict()[STEM_WEIGHT], lo.state_dict()[STEM_WEIGHT]
    torch.testing.assert_close(w[:, :5], w_lo[:, :5] / torch.tensor(O1_FEATURE_SCALE).view(1, -1, 1, 1, 1))
    batch = frames_to_batch([make_frame(0, n_radar=0)], cfg.input)
    with torch.no_grad():
        a, b = lo(batch)[0], model.eval()(batch)[0]
    np.testing.assert_allclose(a.boxes.as_array(), b.boxes.as_array(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(a.boxes.scores, b.boxes.scores, rtol=1e-4, atol=1e-5)


def test_a_warm_start_at_the_same_scale_rescales_nothing(raw_lo):
    folder, _ = raw_lo
    cfg = preset("tiny", fusion=FusionMode.LO)
    assert warm_start(build_detector(cfg), cfg, folder).rescaled == ()


def test_the_config_keeps_it_an_older_one_loads_raw_and_bad_values_are_refused():
    cfg = preset("tiny").with_lidar_feature_scale(O1_FEATURE_SCALE)
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    old = preset("tiny").to_dict()
    del old["lidar"]["feature_scale"]
    assert DetectorConfig.from_dict(old).lidar.feature_scale == (1.0,) * 5
    for bad in ((1.0, 1.0), (1.0, 1.0, 1.0, 1.0, 0.0), (1.0, 1.0, 1.0, 1.0, float("nan"))):
        with pytest.raises(ValueError, match="feature_scale"):
            preset("tiny").with_lidar_feature_scale(bad)
    with pytest.raises(ValueError, match="painted"):
        build_detector(preset("tiny", fusion=FusionMode.PAINT).with_lidar_feature_scale(O1_FEATURE_SCALE))


def test_the_train_flag_reaches_the_recipe(capsys):
    assert main(["train", "--preset", "lite", "--fusion", "lo", "--lidar-feature-scale", "o1", "--print-recipe"]) == 0
    assert "LiDAR feature scale: 0.1 0.1 1 0.1 20 (official n/a): set by --lidar-feature-scale" in capsys.readouterr().out
    assert main(["train", "--preset", "lite", "--fusion", "lo", "--lidar-feature-scale", "raw", "--print-recipe"]) == 0
    assert "LiDAR feature scale" not in capsys.readouterr().out
