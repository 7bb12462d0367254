"""`train --init-from`: matching tensors copied, gained inputs zero, the rest fresh; early fusion from lo
gives lo's detections until radar arrives; a preset mismatch and a damaged source are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_model_detector import make_frame

from lirafusion.config import FusionMode, GateMode, preset
from lirafusion.errors import CheckpointError, RunFolderError
from lirafusion.model.checkpoint import save_checkpoint
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch
from lirafusion.run_files import RUN_CONFIG, STATE_FILE
from lirafusion.warm_start import warm_start

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def lo_checkpoint(tmp_path_factory):
    torch.manual_seed(1)
    cfg = preset("tiny", fusion=FusionMode.LO)
    model = build_detector(cfg)
    with torch.no_grad():  # trained-looking weights: no tensor left at its init value by chance
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    folder = tmp_path_factory.mktemp("lo")
    save_checkpoint(folder / "model", model, cfg)
    return folder, model, cfg


def test_early_fusion_from_lo_copies_pads_and_detects_as_lo_without_radar(lo_checkpoint):
    folder, lo, lo_cfg = lo_checkpoint
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.EARLY)
    model = build_detector(cfg)
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    ws = warm_start(model, cfg, folder)
    state, lo_state = model.state_dict(), lo.state_dict()
    assert ws.padded and ws.new
    for name in ws.copied:
        assert torch.equal(state[name], lo_state[name]), name
    # The first sparse conv gains the radar columns (last): LiDAR columns copied, radar columns zero.
    (padded,) = [p.split()[0] for p in ws.padded]
    w, w_lo = state[padded], lo_state[padded]
    k = w_lo.shape[1]
    assert torch.equal(w[:, :k], w_lo) and not w[:, k:].any() and w.shape[1] > k
    # Tensors lo has no counterpart for keep a fresh run's initialisation.
    new_names = [n.split()[0] for n in ws.new]
    assert new_names and all(torch.equal(state[n], fresh[n]) for n in new_names)
    assert all("radar_proj" in n for n in new_names)
    # Without radar returns the zero columns see nothing: the first forward is lo's.
    batch = frames_to_batch([make_frame(0, n_radar=0)], cfg.input)
    with torch.no_grad():
        a, b = lo.eval()(batch)[0], model.eval()(batch)[0]
    np.testing.assert_allclose(a.boxes.as_array(), b.boxes.as_array(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a.boxes.scores, b.boxes.scores, rtol=1e-5, atol=1e-6)


def test_middle_fusion_from_lo_pads_the_fused_input_and_starts_the_radar_stream_fresh(lo_checkpoint):
    folder, lo, _ = lo_checkpoint
    cfg = preset("tiny", fusion=FusionMode.FULL, gate=GateMode.CHANNEL_SPECIFIC)
    model = build_detector(cfg)
    ws = warm_start(model, cfg, folder)
    assert any(n.startswith("neck.") for n in ws.padded)
    new_names = [n.split()[0] for n in ws.new]
    assert any(n.startswith("radar_stream.") for n in new_names) and any(n.startswith("fusion.") for n in new_names)
    assert not any(n.startswith(("sparse_encoder.", "lidar_backbone.")) for n in new_names)
    assert not ws.unused


def test_trans_head_from_lo_keeps_the_encoders_and_gets_a_new_head(lo_checkpoint):
    folder, _, _ = lo_checkpoint
    cfg = preset("tiny", fusion=FusionMode.LO, head="trans")
    model = build_detector(cfg)
    ws = warm_start(model, cfg, folder)
    assert any(n.startswith("sparse_encoder.") for n in ws.copied)
    assert any(n.startswith("head.") for n in ws.new) and any(u.startswith("head.") for u in ws.unused)
    lines = ws.log_lines()
    assert lines[0].startswith(f"init-from {folder}") and any(line.startswith("  new head.") for line in lines)


def test_a_run_in_progress_starts_from_its_state(lo_checkpoint, tmp_path):
    _, lo, lo_cfg = lo_checkpoint
    torch.save({"model": lo.state_dict(), "optimizer": {}, "epoch": 3, "step": 9}, tmp_path / STATE_FILE)
    (tmp_path / RUN_CONFIG).write_text(json.dumps({"detector": lo_cfg.to_dict()}))
    cfg = preset("tiny", fusion=FusionMode.EARLY)
    ws = warm_start(build_detector(cfg), cfg, tmp_path)
    assert ws.source == tmp_path / STATE_FILE and ws.copied


def test_refusals_name_the_source(lo_checkpoint, tmp_path):
    folder, _, _ = lo_checkpoint
    cfg = preset("lite", fusion=FusionMode.EARLY)
    with pytest.raises(CheckpointError, match="preset tiny"):
        warm_start(build_detector(cfg), cfg, folder)
    with pytest.raises(RunFolderError, match=str(tmp_path)):
        warm_start(build_detector(preset("tiny")), preset("tiny"), tmp_path)
    (tmp_path / STATE_FILE).write_bytes(b"not a torch file")
    (tmp_path / RUN_CONFIG).write_text(json.dumps({"detector": preset("tiny").to_dict()}))
    with pytest.raises(RunFolderError, match="not a training state"):
        warm_start(build_detector(preset("tiny")), preset("tiny"), tmp_path)
