"""TransHead (FUTR3D's query decoder) and its FPN: box code, losses, decoding, every variant, overfitting,
bf16, checkpoints, and the config that selects it."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from test_model_detector import SCENE_BOXES, SCENE_LABELS, VARIANTS, best_matches, make_frame

from lirafusion.classes import CLASSES, CLASSES_7
from lirafusion.config import CrossAttention, DetectorConfig, FusionMode, GateMode, HeadKind, preset
from lirafusion.errors import ConfigError
from lirafusion.model.checkpoint import load_checkpoint, save_checkpoint
from lirafusion.model.checkpoint_files import read_checkpoint_meta
from lirafusion.model.deformable_attention import ReferencePointAttention
from lirafusion.model.detector import build_detector
from lirafusion.model.fpn import FPN
from lirafusion.model.inputs import Batch, GtBoxes, frames_to_batch
from lirafusion.model.trans_head import TransHead, TransPreds, decode_codes, encode_boxes, inverse_sigmoid
from lirafusion.precision import Precision

log = logging.getLogger(__name__)
pytestmark = pytest.mark.usefixtures("one_thread")

ZOO = Path(__file__).resolve().parents[1] / "assets" / "zoo"


@pytest.fixture(scope="module")
def tiny_batch() -> Batch:
    cfg = preset("tiny", head=HeadKind.TRANS)
    # Frame 1 has no radar return: zero radar features, no crash.
    return frames_to_batch([make_frame(0), make_frame(1, n_radar=0)], cfg.input, with_targets=True)


def _tiny_head(classes=CLASSES) -> TransHead:
    cfg = preset("tiny", head=HeadKind.TRANS)
    return TransHead(dataclasses.replace(cfg.trans_head, classes=tuple(classes)), cfg.input.point_range)


def _maps(head: TransHead, bsz: int = 2, size: int = 16) -> list[torch.Tensor]:
    return [torch.randn(bsz, head.embed_dims, size >> i, size >> i) for i in range(head.config.fpn_levels)]


# --- box code ------------------------------------------------------------------------------------


def test_box_code_round_trips():
    rng = np.random.default_rng(0)
    boxes = np.concatenate([rng.uniform(-50, 50, (64, 2)), rng.uniform(-3, 1, (64, 1)), rng.uniform(0.3, 12, (64, 3)),
                            rng.uniform(-math.pi + 1e-3, math.pi, (64, 1)), rng.normal(0, 5, (64, 2))], 1)
    t = torch.from_numpy(boxes).float()
    code = encode_boxes(t)
    assert code.shape == (64, 10)
    torch.testing.assert_close(code[:, 3:6], t[:, 3:6].log())
    torch.testing.assert_close(code[:, 6] ** 2 + code[:, 7] ** 2, torch.ones(64))
    torch.testing.assert_close(decode_codes(code), t, rtol=1e-5, atol=1e-4)
    # An unknown velocity stays unknown; inverse_sigmoid undoes the sigmoid.
    t[0, 7:] = float("nan")
    assert torch.isnan(encode_boxes(t)[0, 8:]).all() and torch.isfinite(encode_boxes(t)[0, :8]).all()
    x = torch.linspace(-6, 6, 25)
    torch.testing.assert_close(inverse_sigmoid(x.sigmoid()), x, rtol=1e-4, atol=1e-4)


# --- the head on its own ------------------------------------------------------------------------


def test_head_outputs_every_layer_and_centres_stay_in_the_point_range():
    torch.manual_seed(0)
    head = _tiny_head().eval()
    preds = head(_maps(head))
    cfg = head.config
    assert preds.logits.shape == (cfg.decoder_layers, 2, cfg.num_queries, len(CLASSES))
    assert preds.codes.shape == (cfg.decoder_layers, 2, cfg.num_queries, 10)
    lo, hi = torch.tensor(head.point_range[:3]), torch.tensor(head.point_range[3:])
    assert ((preds.codes[..., :3] >= lo) & (preds.codes[..., :3] <= hi)).all()
    # The class prior: sigmoid 0.01 before training.
    assert abs(float(preds.logits.detach().sigmoid().mean()) - 0.01) < 0.01


def test_loss_per_layer_ignores_unknown_velocity_and_handles_frames_without_boxes():
    torch.manual_seed(0)
    head = _tiny_head().train()
    maps = _maps(head)
    preds = head(maps)
    codes = preds.codes
    codes.retain_grad()
    nan_box = torch.tensor([[2.0, -3.0, -1.0, 4.0, 1.8, 1.5, 0.3, float("nan"), float("nan")]])
    gt = [GtBoxes(nan_box, torch.tensor([CLASSES.index("car")])), GtBoxes(torch.zeros(0, 9), torch.zeros(0, dtype=torch.long))]
    losses = head.loss(preds, gt)
    layers = head.config.decoder_layers
    assert set(losses) == {f"layer{i}.{k}" for i in range(layers) for k in ("cls", "bbox")} | {"total"}
    assert all(torch.isfinite(v) and v.ndim == 0 for v in losses.values())
    torch.testing.assert_close(losses["total"], sum(v for k, v in losses.items() if k != "total"))
    losses["total"].backward()
    # One matched query per layer in frame 0, none in frame 1; the NaN velocity trains toward 0 as a known one
    # (docs/design.md §1 "Recipes").
    assert codes.grad[:, 0, :, :8].abs().sum() > 0
    assert codes.grad[:, 0, :, 8:].abs().sum() > 0
    assert codes.grad[:, 1].abs().max() == 0
    assert all(p.grad is not None for p in head.parameters())


def test_loss_of_a_batch_without_boxes_keeps_every_parameter_in_the_graph():
    head = _tiny_head().train()
    empty = GtBoxes(torch.zeros(0, 9), torch.zeros(0, dtype=torch.long))
    # A box of a class the head does not predict, and one outside the point range, are dropped too.
    dropped = GtBoxes(torch.tensor([[1.0, 1.0, -1.0, 0.5, 0.5, 1.0, 0.0, 0.0, 0.0],
                                    [99.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]]),
                      torch.tensor([CLASSES.index("traffic_cone"), CLASSES.index("car")]))
    seven = _tiny_head(CLASSES_7).train()
    for h, gt in ((head, [empty, empty]), (seven, [dropped, empty])):
        losses = h.loss(h(_maps(h)), gt)
        assert all(float(losses[f"layer{i}.bbox"].detach()) == 0 for i in range(h.config.decoder_layers))
        assert float(losses["total"].detach()) > 0  # every query is a negative
        losses["total"].backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in h.parameters())


def test_decode_takes_the_top_k_query_class_pairs_and_filters_the_range():
    head = _tiny_head(CLASSES_7).eval()
    q, nc = head.config.num_queries, len(CLASSES_7)
    logits = torch.full((2, 1, q, nc), -10.0)
    codes = torch.zeros(2, 1, q, 10)
    codes[..., 3:6] = math.log(2.0)
    codes[..., 7] = 1.0
    codes[-1, 0, :, 0] = torch.linspace(-5, 5, q)
    logits[-1, 0, 3, CLASSES_7.index("pedestrian")] = 3.0
    logits[-1, 0, 3, CLASSES_7.index("bicycle")] = 1.0  # the same query, a second class
    logits[-1, 0, 7, 0] = 2.0
    codes[-1, 0, 7, 0] = 70.0  # outside post_center_range (+-61.2 m)
    out = head.decode(TransPreds(logits, codes))
    assert len(out) == 1
    d = out[0]
    # Top 300 of the 350 pairs; query 7's pairs (one of them the second best) lie out of range.
    assert d.boxes.shape[1] == 9 and len(d.boxes) <= head.config.top_k - 1 and (d.boxes[:, 0] != 70.0).all()
    torch.testing.assert_close(d.scores[:2], torch.tensor([3.0, 1.0]).sigmoid())
    assert d.labels[0] == CLASSES.index("pedestrian") and d.labels[1] == CLASSES.index("bicycle")  # into CLASSES
    assert (d.scores[:-1] >= d.scores[1:]).all()
    torch.testing.assert_close(d.boxes[0], torch.tensor([float(codes[-1, 0, 3, 0]), 0, 0, 2, 2, 2, 0, 0, 0]))
    assert (d.boxes[:, 0].abs() <= 61.2).all()


def test_fpn_gives_four_levels_with_extra_strided_convs():
    fpn = FPN((256, 512), 256, 4)
    out = fpn([torch.randn(1, 256, 32, 32), torch.randn(1, 512, 16, 16)])
    assert [tuple(o.shape) for o in out] == [(1, 256, 32, 32), (1, 256, 16, 16), (1, 256, 8, 8), (1, 256, 4, 4)]
    assert fpn.extra[0][0].in_channels == 512  # the first extra level reads the coarsest input
    with pytest.raises(ValueError, match="num_outs"):
        FPN((8, 16), 8, 1)
    small = FPN((16, 32), 32, 3)
    odd = small([torch.randn(2, 16, 9, 7), torch.randn(2, 32, 5, 4)])
    assert [o.shape[-2:] for o in odd] == [(9, 7), (5, 4), (3, 2)]


# --- the detector -------------------------------------------------------------------------------


@pytest.mark.parametrize("mode,gate", VARIANTS, ids=lambda v: v.value)
def test_every_variant_with_the_trans_head_trains_and_infers_with_and_without_radar(mode, gate, tiny_batch):
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=mode, gate=gate, head=HeadKind.TRANS)
    model = build_detector(cfg).train()
    assert isinstance(model.head, TransHead) and isinstance(model.neck, FPN)
    for radar in (True, False):
        model.zero_grad(set_to_none=True)
        losses = model(tiny_batch, radar_enabled=radar)
        assert {"layer0.cls", "layer0.bbox", "total"} <= losses.keys()
        assert all(torch.isfinite(v) for v in losses.values())
        losses["total"].backward()
        missing = [n for n, p in model.named_parameters() if p.grad is None]
        assert not missing, f"parameters without gradient: {missing[:5]}"
        assert all(torch.isfinite(p.grad).all() for p in model.parameters())
        if mode.middle_fusion and radar:
            assert float(model.radar_stream.pfn.linear1.weight.grad.abs().sum()) > 0
    model.eval()
    with torch.no_grad():
        on, off = model(tiny_batch), model(tiny_batch, radar_enabled=False)
    for dets in (on, off):
        assert len(dets) == 2
        for d in dets:
            b = d.boxes
            assert b.classes == CLASSES and len(b) == len(b.scores) <= cfg.trans_head.top_k
            assert np.isfinite(b.as_array()).all() and (np.abs(b.center[:, :2]) <= 61.2).all()
            assert (d.gates is not None) == mode.middle_fusion
    np.testing.assert_array_equal(on[1].boxes.as_array(), off[1].boxes.as_array())  # frame 1 has no radar


def test_bf16_training_autocast_and_bf16_inference_run_on_cpu(tiny_batch):
    torch.manual_seed(0)
    model = build_detector(preset("tiny", head=HeadKind.TRANS)).train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = model(tiny_batch)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    model.eval()
    ref = model.detect(tiny_batch)
    model.set_precision(Precision.BF16, channels_last=True)
    got = model.detect(tiny_batch)
    for r, g in zip(ref, got):
        assert len(g.boxes) == len(r.boxes) and np.isfinite(g.boxes.as_array()).all()
        assert abs(float(r.boxes.scores.max()) - float(g.boxes.scores.max())) < 0.05


def test_tiny_trans_model_overfits_one_frame():
    """Measured here (1 thread): ~180 steps, ~30 s, to scores > 0.5 within 0.25 m of every centre."""
    max_steps, check_every, min_score, max_err, stop_err = 500, 20, 0.5, 0.5, 0.25
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.FULL, head=HeadKind.TRANS)
    model = build_detector(cfg)
    for m in model.modules():  # the paper's BN momentum needs ~500 steps to follow; 0.1 as test_model_overfit.py
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.1
    batch = frames_to_batch([make_frame(0)], cfg.input, with_targets=True)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    first = last = matched = None
    t0 = time.perf_counter()
    for step in range(1, max_steps + 1):
        model.train()
        loss = model(batch)["total"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        opt.step()
        last = float(loss.detach())
        first = last if first is None else first
        if step % check_every == 0:
            matched = best_matches(model.detect(batch)[0].boxes, max_err)
            log.info("step %d loss %.3f matches %s", step, last, matched)
            if all(s > min_score and e <= stop_err for s, e in matched):
                break
    print(f"trans overfit: {step} steps in {time.perf_counter() - t0:.1f} s, loss {first:.2f} -> {last:.2f}, "
          f"(score, centre error m) per box: {matched}")
    assert last < 0.2 * first
    assert all(s > min_score and e <= max_err for s, e in matched), matched
    dets = model.detect(batch)[0].boxes
    for box, label in zip(SCENE_BOXES, SCENE_LABELS):
        d = np.linalg.norm(dets.center[:, :2] - box[:2], axis=1)
        d[dets.labels != label] = np.inf
        best = int(np.argmin(d))
        np.testing.assert_allclose(dets.lwh[best], box[3:6], rtol=0.35)
        assert abs(np.angle(np.exp(1j * (dets.yaw[best] - box[6])))) < 0.5


def test_checkpoint_round_trip_with_the_trans_head(tmp_path, tiny_batch):
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.MIDDLE, gate=GateMode.CHANNEL_CONSTANT, head=HeadKind.TRANS)
    model = build_detector(cfg).train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    model(tiny_batch)["total"].backward()
    opt.step()
    stem = tmp_path / "model"
    save_checkpoint(stem, model, cfg, {"steps": 1})
    doc = json.loads(stem.with_suffix(".json").read_text())
    assert doc["config"]["head_kind"] == "trans" and doc["config"]["head"] is None and doc["config"]["neck"] is None
    assert doc["config"]["trans_head"]["num_queries"] == cfg.trans_head.num_queries
    assert read_checkpoint_meta(stem).classes == CLASSES
    loaded, loaded_cfg = load_checkpoint(stem)
    assert loaded_cfg == cfg and isinstance(loaded.head, TransHead)
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    model.eval()
    a, b = model.detect(tiny_batch), loaded.detect(tiny_batch)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.boxes.as_array(), y.boxes.as_array())
        np.testing.assert_array_equal(x.boxes.scores, y.boxes.scores)
    # A CenterHead config is refused for these weights, naming the fields.
    with pytest.raises(ValueError, match="head_kind"):
        load_checkpoint(stem, expected_config=preset("tiny", fusion=FusionMode.MIDDLE, gate=GateMode.CHANNEL_CONSTANT))


def test_nuscenes_trans_model_has_the_papers_shapes():
    """FPN 256 @ 128², 512 @ 64² -> 4 x 256 @ 128², 64², 32², 16²; 600 queries x 6 layers, 10 classes."""
    torch.manual_seed(0)
    cfg = preset("nuscenes", head=HeadKind.TRANS)
    model = build_detector(cfg).eval()
    assert model.neck.in_channels == (256, 512) and len(model.head.layers) == 6
    attn = model.head.layers[0].cross_attn  # the paper's: each of the 4 levels read at the reference point
    assert isinstance(attn, ReferencePointAttention) and attn.num_levels == 4
    assert model.head.layers[0].self_attn.num_heads == 8
    assert model.head.layers[0].ffn[0].out_features == 512 and model.head.query_embedding.num_embeddings == 600
    with torch.no_grad():
        maps = model.neck([torch.randn(1, 256, 128, 128), torch.randn(1, 512, 64, 64)])
        assert [tuple(m.shape) for m in maps] == [(1, 256, s, s) for s in (128, 64, 32, 16)]
        preds = model.head(maps)
    assert preds.logits.shape == (6, 1, 600, 10) and preds.codes.shape == (6, 1, 600, 10)
    assert len(model.head.decode(preds)[0].scores) == 300


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_trans_model_trains_under_bf16_autocast_and_infers_in_bf16_on_cuda(tiny_batch):
    torch.manual_seed(0)
    model = build_detector(preset("tiny", head=HeadKind.TRANS)).cuda().train()
    batch = tiny_batch.to("cuda")
    with torch.autocast("cuda", dtype=torch.bfloat16):
        losses = model(batch)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    model.eval()
    ref = model.detect(batch)
    model.set_precision(Precision.BF16)
    got = model.detect(batch)
    for r, g in zip(ref, got):
        assert len(g.boxes) == len(r.boxes) and np.isfinite(g.boxes.as_array()).all()
        assert abs(float(r.boxes.scores.max()) - float(g.boxes.scores.max())) < 0.05


# --- config -------------------------------------------------------------------------------------


def test_trans_presets_carry_the_papers_numbers_and_round_trip_through_json():
    cfg = preset("nuscenes", head=HeadKind.TRANS)
    t = cfg.trans_head
    assert cfg.head_kind is HeadKind.TRANS and cfg.head is None and cfg.neck is None
    assert (t.fpn_channels, t.fpn_levels, t.num_queries, t.decoder_layers, t.num_heads, t.num_points, t.ffn_channels) == \
        (256, 4, 600, 6, 8, 1, 512)
    assert t.cross_attention is CrossAttention.REFERENCE_POINT
    assert (t.cls_loss_weight, t.bbox_loss_weight, t.cls_cost_weight, t.bbox_cost_weight) == (2.0, 0.25, 2.0, 0.25)
    assert (t.focal_alpha, t.focal_gamma, t.dropout, t.top_k) == (0.25, 2.0, 0.1, 300)
    assert t.code_weights == (1.0,) * 8 + (0.2, 0.2) and t.post_center_range == (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    assert cfg.classes == CLASSES and preset("lite", head="trans", seven_classes=True).classes == CLASSES_7
    # Everything before the head is the CenterHead preset's.
    center = preset("nuscenes")
    assert (cfg.input, cfg.lidar, cfg.radar, cfg.fusion) == (center.input, center.lidar, center.radar, center.fusion)
    for name in ("tiny", "lite", "nuscenes"):
        for mode in FusionMode:
            c = preset(name, fusion=mode, gate=GateMode.CHANNEL_CONSTANT, head=HeadKind.TRANS)
            assert DetectorConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    with pytest.raises(ValueError, match="CenterHead setting"):
        preset("nuscenes_center", head=HeadKind.TRANS)
    with pytest.raises(ValueError, match="unknown head"):
        preset("tiny", head="yolo")


def test_trans_config_values_are_checked():
    good = preset("tiny", head=HeadKind.TRANS).to_dict()
    for field, value, named in (("num_heads", 5, "num_heads"), ("num_queries", 10**7, "num_queries"),
                                ("code_weights", [1.0] * 9, "code_weights"), ("classes", ["car", "tank"], "classes"),
                                ("dropout", 1.5, "dropout"), ("fpn_levels", 1, "fpn_levels")):
        d = json.loads(json.dumps(good))
        d["trans_head"][field] = value
        with pytest.raises(ConfigError, match=f"config.trans_head.*{named}"):
            DetectorConfig.from_dict(d)
    d = json.loads(json.dumps(good))
    d["trans_head"] = None
    with pytest.raises(ConfigError, match="needs trans_head"):
        DetectorConfig.from_dict(d)
    d = json.loads(json.dumps(good))
    d["head_kind"] = "center"
    with pytest.raises(ConfigError, match="needs neck"):
        DetectorConfig.from_dict(d)
    d["head_kind"] = "detr"
    with pytest.raises(ValueError, match="head_kind"):
        DetectorConfig.from_dict(d)


def test_committed_zoo_configs_load_as_centerhead_models_unchanged():
    """The first zoo's JSON predates head_kind / trans_head: it loads with CenterHead, and writes back what it
    said plus the fields added since (with their defaults). Every committed config round-trips."""

    def within(saved, written, where="config"):
        if isinstance(saved, dict):
            for k, v in saved.items():
                within(v, written[k], f"{where}.{k}")
        else:
            assert saved == written, where

    docs = sorted(ZOO.glob("*/model.json"))
    assert docs, f"no committed checkpoints under {ZOO}"
    legacy = [{k: v for k, v in preset("lite", "full").to_dict().items() if k not in ("head_kind", "trans_head")}]
    for path in docs:
        saved = json.loads(path.read_text())["config"]
        if "head_kind" not in saved:
            legacy.append(saved)
        else:  # what it said, plus any field added since at its default (a new model's default config)
            written = DetectorConfig.from_dict(saved).to_dict()
            within(saved, written, str(path))
            added = {k for k in written.get("head") or {} if k not in (saved.get("head") or {})}
            default_head = preset("lite", "full").to_dict()["head"]
            assert {k: written["head"][k] for k in added} == {k: default_head[k] for k in added}, path
    for saved in legacy:
        assert "head_kind" not in saved and "trans_head" not in saved
        cfg = DetectorConfig.from_dict(saved)
        assert cfg.head_kind is HeadKind.CENTER and cfg.trans_head is None
        written = cfg.to_dict()
        within(saved, written)
        assert (written["head_kind"], written["trans_head"]) == ("center", None)
