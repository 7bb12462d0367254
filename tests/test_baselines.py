"""The paper's baselines as real models (docs/design.md §1 "Baselines"): EZFusion-LR* (fusion `paint`, either
head), FUTR3D-LR (fusion `query`, TransHead only), CenterPoint-7 (`lo` with the 7 classes), beside every
ablation variant; their checkpoints, and the TransHead's step lr schedule in training and resume."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from drive_factory import write_tiny_dataset
from test_model_detector import make_frame

from lirafusion.classes import CLASSES_7
from lirafusion.config import (
    DetectorConfig,
    FusionMode,
    GateMode,
    HeadKind,
    LrSchedule,
    StepSchedule,
    TrainConfig,
    VoxelConfig,
    preset,
    step_recipe,
)
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.errors import ConfigError, RunFolderError
from lirafusion.model.checkpoint import load_checkpoint, save_checkpoint
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import Batch, frames_to_batch
from lirafusion.model.trans_head import TransHead
from lirafusion.model.tta import detect_tta
from lirafusion.model.voxelize import voxelize_batch
from lirafusion.train import load_state, optimisation, resolve_schedule, train

pytestmark = pytest.mark.usefixtures("one_thread")

MINI = dict(train_split="mini_train", val_split="mini_val")
COMBOS = [(h, m, g) for h in HeadKind for m in FusionMode for g in GateMode
          if not (m.needs_trans_head and h is not HeadKind.TRANS)]


@pytest.fixture(scope="module")
def tiny_batch() -> Batch:
    # Frame 1 has no radar return: zero radar features, no crash.
    return frames_to_batch([make_frame(0), make_frame(1, n_radar=0)], preset("tiny").input, with_targets=True)


def _grads_ok(model) -> None:
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"parameters without gradient: {missing[:5]}"
    bad = [n for n, p in model.named_parameters() if not torch.isfinite(p.grad).all()]
    assert not bad, f"non-finite gradients: {bad[:5]}"


# --- every head x fusion x gate ---------------------------------------------------------------------


@pytest.mark.parametrize("head,mode,gate", COMBOS, ids=lambda v: v.value)
def test_every_head_fusion_and_gate_trains_and_infers_with_radar_on_and_off(head, mode, gate, tiny_batch):
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=mode, gate=gate, head=head)
    assert DetectorConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    model = build_detector(cfg).train()
    assert (model.painter is not None) == (mode is FusionMode.PAINT)
    assert getattr(model.head, "reads_radar", False) == (mode is FusionMode.QUERY)
    for radar in (True, False):
        model.zero_grad(set_to_none=True)
        losses = model(tiny_batch, radar_enabled=radar)
        assert all(torch.isfinite(v) for v in losses.values())
        losses["total"].backward()
        _grads_ok(model)  # radar off too: every parameter stays in the graph (DDP)
        if radar and mode is FusionMode.PAINT:
            assert float(model.painter.pfn.linear1.weight.grad.abs().sum()) > 0
        if radar and mode is FusionMode.QUERY:
            assert float(model.head.radar_encoder.mlp[0].weight.grad.abs().sum()) > 0
    model.eval()
    with torch.no_grad():
        on, off = model(tiny_batch), model(tiny_batch, radar_enabled=False)
    for dets in (on, off):
        assert len(dets) == 2 and all(np.isfinite(d.boxes.as_array()).all() for d in dets)
        assert all((d.gates is not None) == mode.middle_fusion for d in dets)
    assert (on[0].radar_points > 0) == mode.uses_radar and off[0].radar_points == 0
    # Frame 1 has no radar, so switching it off changes nothing there.
    np.testing.assert_array_equal(on[1].boxes.as_array(), off[1].boxes.as_array())


def test_new_fusion_modes_and_their_configs():
    assert [m.value for m in FusionMode][-2:] == ["paint", "query"]
    for m in (FusionMode.PAINT, FusionMode.QUERY):
        assert m.uses_radar and m.baseline and not m.early_fusion and not m.middle_fusion
    assert not any(m.baseline for m in (FusionMode.LO, FusionMode.EARLY, FusionMode.MIDDLE, FusionMode.FULL))
    assert FusionMode.QUERY.needs_trans_head and not FusionMode.PAINT.needs_trans_head
    # EZFusion-LR*: 0.6 m, 32-channel radar pillars, 5 + 32 = 37 point columns at lite and nuscenes.
    for name in ("lite", "nuscenes", "nuscenes_center"):
        c = preset(name, "paint")
        assert c.paint.pillar.voxel_size[:2] == (0.6, 0.6) and c.paint.pfn_channels[-1] == 32 and c.query_radar is None
    assert build_detector(preset("lite", "paint")).voxel_encoder.out_channels == len(LIDAR) + 32
    tiny = preset("tiny", "paint")
    assert tiny.paint.pfn_channels[-1] < 32 and tiny.paint.pillar.max_voxels_train < preset("lite", "paint").paint.pillar.max_voxels_train
    assert preset("nuscenes", "query", head="trans").query_radar.top_k == 30
    # Each baseline's settings exist exactly in its own mode; configs saved before them load.
    d = preset("tiny", "full").to_dict()
    del d["paint"], d["query_radar"]
    assert DetectorConfig.from_dict(d) == preset("tiny", "full")
    with pytest.raises(ConfigError, match="paint must be set exactly when fusion.mode is 'paint'"):
        preset("tiny", "full").replace(paint=tiny.paint)
    with pytest.raises(ConfigError, match="query_radar must be set exactly"):
        preset("tiny", "query").replace(query_radar=None)
    bad = tiny.to_dict()
    bad["paint"]["pillar"]["voxel_size"] = [0.65, 0.65, 8.0]  # 25.6 / 0.65 rounds down: a strip without pillars
    with pytest.raises(ConfigError, match="outside the pillar grid"):
        DetectorConfig.from_dict(bad)


def test_query_needs_the_trans_head():
    cfg = preset("tiny", "query")  # valid data (its JSON round trips) ...
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="needs head_kind 'trans'"):  # ... that does not build
        build_detector(cfg)
    with pytest.raises(ValueError, match="needs head_kind 'trans'"):
        train(TrainConfig(), cfg, "/nonexistent", "v1.0-mini", "/nonexistent/run")  # before touching any folder
    with pytest.raises(ValueError, match="reads no radar"):
        build_detector(preset("tiny", "lo", head="trans")).head([torch.zeros(1, 32, 8, 8)] * 4, [torch.zeros(0, 7)])


def test_centerpoint_7_is_the_lidar_only_centerhead_over_seven_classes():
    for name in ("lite", "nuscenes_center"):
        cfg = preset(name, "lo", seven_classes=True)
        assert cfg.head_kind is HeadKind.CENTER and not cfg.fusion.mode.uses_radar
        assert set(cfg.classes) == set(CLASSES_7)
    assert preset("nuscenes_center", "lo", seven_classes=True).head.dcn_heads
    assert not preset("lite", "lo", seven_classes=True).head.dcn_heads  # lite: plain heads (docs/design.md §2)


def test_tta_refuses_the_trans_head(tiny_batch):
    model = build_detector(preset("tiny", "lo", head="trans")).eval()
    with pytest.raises(ValueError, match="CenterHead heat maps.*without --tta"):
        detect_tta(model, tiny_batch)


# --- checkpoints --------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode,head", [(FusionMode.PAINT, HeadKind.CENTER), (FusionMode.QUERY, HeadKind.TRANS)],
                         ids=["paint", "query"])
def test_baseline_checkpoints_round_trip(mode, head, tmp_path, tiny_batch):
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=mode, head=head)
    model = build_detector(cfg).train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    model(tiny_batch)["total"].backward()
    opt.step()  # weights (and BN statistics) away from their init
    stem = tmp_path / "model"
    save_checkpoint(stem, model, cfg, {"steps": 1})
    doc = json.loads(stem.with_suffix(".json").read_text())
    assert doc["fusion"] == mode.value and doc["config"]["fusion"]["mode"] == mode.value
    loaded, loaded_cfg = load_checkpoint(stem, expected_config=cfg)
    assert loaded_cfg == cfg
    a, b = model.state_dict(), loaded.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
    model.eval()
    for radar in (True, False):
        for x, y in zip(model.detect(tiny_batch, radar), loaded.detect(tiny_batch, radar)):
            np.testing.assert_array_equal(x.boxes.as_array(), y.boxes.as_array())
            np.testing.assert_array_equal(x.boxes.scores, y.boxes.scores)
    with pytest.raises(ValueError, match="fusion.mode"):
        load_checkpoint(stem, expected_config=preset("tiny", "lo", head=head))


# --- EZFusion-LR*: painting inside the detector -----------------------------------------------------------


def test_paint_gives_each_lidar_point_the_feature_of_its_radar_pillar_inside_the_detector(tiny_batch, monkeypatch):
    torch.manual_seed(0)
    model = build_detector(preset("tiny", "paint")).eval()
    seen = []
    voxelize = model.voxelize_lidar
    monkeypatch.setattr(model, "voxelize_lidar", lambda points: seen.append(points) or voxelize(points))
    model.detect(tiny_batch)
    (painted,) = seen  # what the detector's forward voxelized
    pc, r = model.config.paint, model.config.input.point_range
    with torch.no_grad():
        pillars = model.voxelize_paint_radar(tiny_batch.radar)
        feats = model.painter.pfn(pillars.points, pillars.num_points, pillars.coords)
    table = {(int(c[0]), int(c[2]), int(c[3])): feats[k] for k, c in enumerate(pillars.coords)}
    n_hit = 0
    for b, (pts, out) in enumerate(zip(tiny_batch.lidar, painted)):
        assert out.shape == (len(pts), len(LIDAR) + pc.pfn_channels[-1])
        torch.testing.assert_close(out[:, : len(LIDAR)], pts)
        ix = torch.floor((pts[:, 0] - r[0]) / pc.pillar.voxel_size[0]).long()
        iy = torch.floor((pts[:, 1] - r[1]) / pc.pillar.voxel_size[1]).long()
        for i in range(len(pts)):
            want = table.get((b, int(iy[i]), int(ix[i])))
            if want is None:
                assert torch.count_nonzero(out[i, len(LIDAR):]) == 0
            else:
                torch.testing.assert_close(out[i, len(LIDAR):], want)
                n_hit += 1
        if b == 1:  # no radar in frame 1: nothing painted
            assert torch.count_nonzero(out[:, len(LIDAR):]) == 0
    assert n_hit > 10  # enough points fell into radar pillars for the check to mean something
    assert "radar_paint" in model.detect(tiny_batch)[0].timings.to_dict()


def test_painted_voxels_are_those_of_the_painted_points_and_keep_the_gradient(tiny_batch):
    """The detector voxelizes x y z + row index and gathers the painted rows: the same voxels (caps included)
    as voxelizing the painted points themselves, with a gradient back to the radar pillar net."""
    cfg = preset("tiny", "paint")
    capped = cfg.replace(lidar=dataclasses.replace(cfg.lidar, voxel=VoxelConfig((0.2, 0.2, 0.2), 2, 300, 300)))
    for c in (cfg, capped):
        torch.manual_seed(0)
        model = build_detector(c).train()
        points = model.lidar_points(tiny_batch)
        got = model.voxelize_lidar(points)
        v = c.lidar.voxel
        want = voxelize_batch([p.detach() for p in points], v.voxel_size, c.input.point_range, v.max_points_per_voxel,
                              v.max_voxels(True))
        assert torch.equal(got.points.detach(), want.points) and torch.equal(got.coords, want.coords)
        assert torch.equal(got.num_points, want.num_points) and got.dropped_voxels == want.dropped_voxels
        got.points.sum().backward()
        assert float(model.painter.pfn.linear1.weight.grad.abs().sum()) > 0
    assert want.dropped_voxels > 0  # the caps did bite


# --- FUTR3D-LR: queries read their nearest radar points --------------------------------------------------


def _radar_batch(points: list[list[float]]) -> Batch:
    lidar = torch.from_numpy(make_frame(0).lidar).float()
    lidar = lidar[(lidar[:, :2].abs() < 12.0).all(1)]
    radar = torch.zeros((len(points), len(RADAR)))
    radar[:, :2] = torch.tensor(points)
    radar[:, RADAR.index("z")] = 1.0
    radar[:, RADAR.index("rcs")] = 10.0
    return Batch([lidar], [radar])


def test_a_radar_point_next_to_a_query_changes_that_query_only():
    torch.manual_seed(0)
    model = build_detector(preset("tiny", "query", head="trans")).eval()
    head: TransHead = model.head
    k = head.layers[0].radar_sampler.k
    with torch.no_grad():  # the first layer's reference points, in metres (the same for every input)
        pos = head.query_embedding.weight[:, : head.embed_dims]
        ref = head.range_lo[:2] + head.reference_points(pos).sigmoid()[:, :2] * (head.range_hi - head.range_lo)[:2]
    d = torch.cdist(ref, ref)
    a, b = divmod(int(d.argmax()), len(ref))  # the two queries farthest apart
    assert float(d[a, b]) > 4.0
    # k returns around query b: its k nearest whatever happens elsewhere.
    cluster = [[float(ref[b, 0]) + 0.1 * i, float(ref[b, 1])] for i in range(k)]
    far = [[float(ref[b, 0]) + 0.05, float(ref[b, 1]) - 3.0]]  # farther from b than the cluster, far from a
    near_a = [[float(ref[a, 0]) + 0.2, float(ref[a, 1])]]
    captured = []
    handle = head.register_forward_hook(lambda _m, _i, out: captured.append(out))
    with torch.no_grad():
        model.detect(_radar_batch(cluster + far))
        model.detect(_radar_batch(cluster + near_a))
        model.detect(_radar_batch(cluster + near_a), radar_enabled=False)
    handle.remove()
    before, after, off = captured
    # Layer 0 (self-attention runs before the radar is read, so only the radar separates queries there):
    # query a now reads the moved point; query b's k nearest are the cluster both times.
    assert not torch.allclose(before.codes[0, 0, a], after.codes[0, 0, a])
    torch.testing.assert_close(before.codes[0, 0, b], after.codes[0, 0, b], rtol=0, atol=1e-6)
    torch.testing.assert_close(before.logits[0, 0, b], after.logits[0, 0, b], rtol=0, atol=1e-6)
    assert torch.isfinite(off.codes).all() and torch.isfinite(off.logits).all()


def test_radar_off_gives_a_zero_radar_feature_and_gradients_everywhere(tiny_batch):
    torch.manual_seed(0)
    model = build_detector(preset("tiny", "query", head="trans")).train()
    feats = []
    hooks = [layer.radar_sampler.register_forward_hook(lambda _m, _i, out: feats.append(out))
             for layer in model.head.layers]
    model(tiny_batch, radar_enabled=False)["total"].backward()
    for h in hooks:
        h.remove()
    assert len(feats) == len(model.head.layers)
    assert all(torch.isfinite(f).all() and torch.count_nonzero(f) == 0 for f in feats)
    _grads_ok(model)


# --- the TransHead's step schedule ------------------------------------------------------------------------


def test_step_schedule_follows_futr3d_warmup_and_decay():
    s = StepSchedule(warmup_iters=4, warmup_ratio=1 / 3, decay_epochs=(2, 3))
    got = [s.factor(i, steps_per_epoch=3) for i in range(12)]
    want = [1 - (1 - i / 4) * (2 / 3) for i in range(4)] + [1, 1] + [0.1] * 3 + [0.01] * 3
    np.testing.assert_allclose(got, want)
    assert got[0] == pytest.approx(1 / 3)
    recipe = step_recipe("nuscenes")
    assert (recipe.epochs, recipe.lr, recipe.schedule) == (40, 2e-4, StepSchedule(500, 1 / 3, (37,), 0.1))
    assert step_recipe("nuscenes_center") == recipe and "20 epochs" in step_recipe("lite").note
    # Defaults per head: CenterHead one-cycle at 1e-3, TransHead step at its preset's recipe.
    center = resolve_schedule(TrainConfig(), preset("lite"))
    trans = resolve_schedule(TrainConfig(), preset("nuscenes", head="trans"))
    assert (center.schedule, center.lr, center.step) == (LrSchedule.ONE_CYCLE, 1e-3, None)
    assert (trans.schedule, trans.lr, trans.step) == (LrSchedule.STEP, 2e-4, recipe.schedule)
    mine = resolve_schedule(TrainConfig(lr=5e-4, schedule=LrSchedule.STEP), preset("lite"))
    assert mine.lr == 5e-4 and mine.step == step_recipe("lite").schedule
    model = build_detector(preset("tiny", head="trans"))
    opt, sched = optimisation(model, TrainConfig(lr=1e-3, schedule=LrSchedule.STEP, step=s), 12, steps_per_epoch=3)
    lrs = []
    for _ in range(12):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    np.testing.assert_allclose(lrs, [1e-3 * w for w in want])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # scene-0061 is in mini_train, scene-0103 in mini_val (4 frames each: 2 steps of 2 an epoch).
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("baselines"), n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    return root, drive.version


def _logged_lrs(run_dir: Path) -> list[float]:
    return [float(line.split(" lr ")[1].split()[0]) for line in (run_dir / "train.log").read_text().splitlines()
            if " step " in line and " lr " in line]


def test_trans_training_with_the_step_schedule_runs_and_resumes(dataset, tmp_path):
    root, version = dataset
    det = preset("tiny", "query", head="trans")
    sched = StepSchedule(warmup_iters=3, warmup_ratio=1 / 3, decay_epochs=(2,))
    cfg = TrainConfig(epochs=3, batch_size=2, workers=0, gt_paste=False, augment=False, val_every=100, step=sched, **MINI)
    train(cfg, det, root, version, tmp_path / "whole")
    whole = load_state(tmp_path / "whole" / "state.pt")
    assert whole["schedule"] == "step" and whole["step"] == 6
    lr = step_recipe("tiny").lr  # the TransHead's default schedule, at the preset's lr
    np.testing.assert_allclose(_logged_lrs(tmp_path / "whole"), [lr * sched.factor(i, 2) for i in range(1, 7)], rtol=5e-3)
    meta = json.loads((tmp_path / "whole" / "model.json").read_text())
    assert meta["extra"]["train"]["schedule"] == "step" and meta["extra"]["train"]["lr"] == lr

    # Stopped after 2 epochs, resumed for the third: the scheduler continues where it was, and the run
    # ends where the uninterrupted one did.
    cfg.epochs = 2
    train(cfg, det, root, version, tmp_path / "split")
    assert load_state(tmp_path / "split" / "state.pt")["scheduler"]["last_epoch"] == 4
    cfg.epochs = 3
    train(cfg, det, root, version, tmp_path / "split")
    split = load_state(tmp_path / "split" / "state.pt")
    assert split["step"] == 6 and split["scheduler"]["last_epoch"] == whole["scheduler"]["last_epoch"] == 6
    assert split["scheduler"]["_last_lr"] == whole["scheduler"]["_last_lr"]
    assert _logged_lrs(tmp_path / "split") == _logged_lrs(tmp_path / "whole")
    for k, v in whole["model"].items():
        torch.testing.assert_close(split["model"][k], v, rtol=1e-5, atol=1e-6, msg=k)
    # Resuming under the other schedule is refused, naming both.
    with pytest.raises(RunFolderError, match="step lr schedule.*one_cycle"):
        train(TrainConfig(epochs=4, batch_size=2, workers=0, schedule=LrSchedule.ONE_CYCLE, gt_paste=False,
                          augment=False, **MINI), det, root, version, tmp_path / "split")


def test_train_command_line_takes_head_and_schedule(dataset, tmp_path, capsys, caplog):
    from commands import main

    root, _ = dataset
    base = ["train", "--preset", "tiny", "--dataroot", str(root), "--batch-size", "2", "--workers", "0",
            "--no-gt-paste", "--no-augment", "--train-split", "mini_train", "--val-split", "mini_val", "--max-steps", "1"]
    assert main([*base, "--head", "trans", "--fusion", "paint", "--out", str(tmp_path / "run")]) == 0
    meta = json.loads((tmp_path / "run" / "model.json").read_text())
    train_cfg = meta["extra"]["train"]
    assert (meta["fusion"], meta["config"]["head_kind"]) == ("paint", "trans")
    assert (train_cfg["schedule"], train_cfg["lr"], train_cfg["epochs"]) == ("step", 1e-3, step_recipe("tiny").epochs)
    assert main([*base, "--schedule", "one_cycle", "--epochs", "1", "--out", str(tmp_path / "oc")]) == 0
    train_cfg = json.loads((tmp_path / "oc" / "model.json").read_text())["extra"]["train"]
    assert (train_cfg["schedule"], train_cfg["lr"], train_cfg["step"]) == ("one_cycle", 1e-3, None)
    assert main([*base, "--head", "trans", "--warmup-iters", "2", "--decay-epochs", "1", "--epochs", "2",
                 "--lr", "5e-4", "--out", str(tmp_path / "shaped")]) == 0
    train_cfg = json.loads((tmp_path / "shaped" / "model.json").read_text())["extra"]["train"]
    assert train_cfg["step"]["warmup_iters"] == 2 and train_cfg["step"]["decay_epochs"] == [1] and train_cfg["lr"] == 5e-4
    assert main([*base, "--decay-epochs", "1", "--out", str(tmp_path / "oc2")]) != 0  # one-cycle has no decay epochs
    assert "shape the step schedule" in caplog.text
    assert main([*base, "--fusion", "query", "--out", str(tmp_path / "q")]) != 0  # CenterHead: refused
    assert "needs head_kind 'trans'" in caplog.text
    assert not (tmp_path / "q").exists()  # before any folder or data
    for bad in (["--schedule", "cosine"], ["--head", "yolo"]):
        with pytest.raises(SystemExit):
            main([*base, "--out", str(tmp_path / "bad"), *bad])
        assert "invalid choice" in capsys.readouterr().err
