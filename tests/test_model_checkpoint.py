"""Checkpoints: safetensors + JSON round trip, refusals that name the mismatch, no pickle anywhere."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from test_model_detector import make_frame

from lirafusion.config import FusionMode, GateMode, preset
from lirafusion.errors import DataFileError
from lirafusion.model.checkpoint import load_checkpoint, load_weights, save_checkpoint
from lirafusion.model.checkpoint_files import read_checkpoint_meta
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny full model after one optimizer step (so BN statistics are not the defaults), saved."""
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.FULL, gate=GateMode.CHANNEL_CONSTANT)
    model = build_detector(cfg).train()
    batch = frames_to_batch([make_frame(0)], cfg.input, with_targets=True)
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    model(batch)["total"].backward()
    opt.step()
    stem = tmp_path_factory.mktemp("ckpt") / "model"
    save_checkpoint(stem, model, cfg, {"steps": 1, "note": "test"})
    return model.eval(), cfg, stem, batch


def test_round_trip_gives_the_same_model_and_detections(trained):
    model, cfg, stem, batch = trained
    loaded, loaded_cfg = load_checkpoint(stem)
    assert loaded_cfg == cfg and not loaded.training
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    a, b = model.detect(batch)[0], loaded.detect(batch)[0]
    np.testing.assert_array_equal(a.boxes.as_array(), b.boxes.as_array())
    np.testing.assert_array_equal(a.boxes.scores, b.boxes.scores)
    # Any of the stem, the .safetensors, the .json or the folder names the checkpoint.
    for p in (stem.with_suffix(".safetensors"), stem.with_suffix(".json"), stem.parent):
        assert load_checkpoint(p)[1] == cfg


def test_json_describes_the_variant_and_keeps_extra_info(trained):
    _, cfg, stem, _ = trained
    meta = read_checkpoint_meta(stem)
    assert meta.preset == "tiny" and meta.fusion == "full" and meta.gate == "channel_constant"
    assert meta.classes == tuple(cfg.classes) and meta.config == cfg
    assert meta.extra == {"steps": 1, "note": "test"}
    with safe_open(str(stem.with_suffix(".safetensors")), framework="pt") as f:  # plain safetensors, no pickle
        assert "head.shared.0.weight" in set(f.keys())


def test_expected_config_mismatch_names_the_fields(trained):
    _, _, stem, _ = trained
    other = preset("tiny", fusion=FusionMode.LO)
    with pytest.raises(ValueError, match="fusion.mode: 'full' != 'lo'") as e:
        load_checkpoint(stem, expected_config=other)
    assert "fusion.gate" in str(e.value)


def test_weights_into_another_architecture_name_the_tensors(trained):
    _, _, stem, _ = trained
    lo = build_detector(preset("tiny", fusion=FusionMode.LO))
    with pytest.raises(ValueError, match="does not fit the model") as e:
        load_weights(lo, stem)
    msg = str(e.value)
    assert "unexpected tensor radar_stream" in msg and "unexpected tensor fusion" in msg
    wider = preset("tiny", fusion=FusionMode.FULL, gate=GateMode.CHANNEL_SPECIFIC)
    with pytest.raises(ValueError, match=r"tensor fusion.scales.0.lidar_gate.weight: checkpoint shape \(1, 32, 3, 3\) != model shape \(16, 32, 3, 3\)"):
        load_weights(build_detector(wider), stem)


def test_bad_files_raise_data_file_errors(trained, tmp_path):
    _, cfg, stem, _ = trained
    with pytest.raises(DataFileError, match="does not exist"):
        load_checkpoint(tmp_path / "nothing")
    bad = tmp_path / "bad"
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DataFileError, match="not valid JSON"):
        load_checkpoint(bad)
    (tmp_path / "bad.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(DataFileError, match="not a lirafusion checkpoint"):
        load_checkpoint(bad)
    (tmp_path / "bad.json").write_text(stem.with_suffix(".json").read_text())
    (tmp_path / "bad.safetensors").write_bytes(b"\x00" * 40)
    with pytest.raises(DataFileError, match="bad.safetensors: not a readable safetensors file"):
        load_checkpoint(bad)
    doc = json.loads(stem.with_suffix(".json").read_text())
    doc["config"]["head"]["top_k"] = "many"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(DataFileError, match="config.head.top_k"):
        load_checkpoint(bad)


def test_extra_info_must_be_plain_json(tmp_path):
    cfg = preset("tiny", fusion=FusionMode.LO)
    with pytest.raises(ValueError, match="plain JSON"):
        save_checkpoint(tmp_path / "m", build_detector(cfg), cfg, {"when": object()})
