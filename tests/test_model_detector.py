"""The composed detector: every fusion / gate variant trains and infers, radar off works, paper shapes."""

from __future__ import annotations

import factories
import numpy as np
import pytest
import torch

from lirafusion.classes import CLASSES
from lirafusion.config import FusionMode, GateMode, preset
from lirafusion.data.frame import Boxes, Frame
from lirafusion.model.detector import Detections, build_detector, count_parameters
from lirafusion.model.gated_fusion import GateMaps
from lirafusion.model.inputs import Batch, frames_to_batch
from lirafusion.model.voxel_encoders import JointVoxelEncoder, MeanVoxelEncoder

VARIANTS = [(FusionMode.LO, GateMode.CHANNEL_SPECIFIC), (FusionMode.EARLY, GateMode.CHANNEL_SPECIFIC)] + [
    (m, g) for m in (FusionMode.MIDDLE, FusionMode.FULL) for g in GateMode
]


# A small scene: a car, a pedestrian and a truck (LiDAR frame, metres; velocity NaN = unknown).
SCENE_BOXES = np.array([
    [5.0, 3.0, -0.9, 4.5, 1.9, 1.6, 0.4, 3.0, 1.0],
    [-4.0, -6.0, -1.0, 0.7, 0.7, 1.75, 0.0, 0.5, 0.0],
    [-6.0, 7.0, -0.5, 7.0, 2.5, 3.0, -1.2, np.nan, np.nan],
])
SCENE_LABELS = np.array([CLASSES.index("car"), CLASSES.index("pedestrian"), CLASSES.index("truck")])
SCENE = Boxes(SCENE_BOXES[:, :3], SCENE_BOXES[:, 3:6], SCENE_BOXES[:, 6], SCENE_BOXES[:, 7:9], SCENE_LABELS)


def best_matches(dets, max_err: float, boxes: np.ndarray = SCENE_BOXES, labels: np.ndarray = SCENE_LABELS
                 ) -> list[tuple[float, float]]:
    """Per GT box: (best score of a same-label detection within max_err m, its distance); the overfit
    tests of both heads read their progress from it."""
    out = []
    for box, label in zip(boxes, labels):
        d = np.linalg.norm(dets.center[:, :2] - box[:2], axis=1)
        ok = (dets.labels == label) & (d <= max_err)
        out.append((float(dets.scores[ok].max()) if ok.any() else 0.0, float(d[ok].min()) if ok.any() else np.inf))
    return out


pytestmark = pytest.mark.usefixtures("one_thread")


def make_frame(seed: int = 0, per_box: int = 300, n_ground: int = 600, n_radar: int = 12, half: float = 12.0) -> Frame:
    """The scene above with LiDAR on the boxes' surfaces and a ground plane, radar returns on the
    objects (with their velocities) plus clutter; other model tests import it."""
    return factories.make_frame(SCENE.copy(), seed=seed, points_per_box=per_box, n_ground=n_ground,
                                ground_half=half, n_radar=n_radar, token=f"tok{seed}")


@pytest.fixture(scope="module")
def tiny_batch() -> Batch:
    cfg = preset("tiny")
    # The second frame has no radar return (a scene's first frame): zero radar features, no crash.
    return frames_to_batch([make_frame(0), make_frame(1, n_radar=0)], cfg.input, with_targets=True)


@pytest.mark.parametrize("mode,gate", VARIANTS, ids=lambda v: v.value)
def test_every_variant_trains_forward_and_backward_on_tiny(mode, gate, tiny_batch):
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=mode, gate=gate)
    model = build_detector(cfg).train()
    assert isinstance(model.voxel_encoder, JointVoxelEncoder if mode.early_fusion else MeanVoxelEncoder)
    assert (model.radar_stream is not None) == mode.middle_fusion
    losses = model(tiny_batch)
    assert "total" in losses and all(torch.isfinite(v) for v in losses.values())
    assert {"task0.heatmap", "task0.bbox"} <= losses.keys()
    losses["total"].backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert not no_grad, f"parameters without gradient: {no_grad[:5]}"
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    if mode.middle_fusion:
        # The radar stream learns from the loss: its first layer receives a non-zero gradient.
        assert float(model.radar_stream.pfn.linear1.weight.grad.abs().sum()) > 0
    if mode.early_fusion:
        assert float(model.voxel_encoder.radar_proj.weight.grad.abs().sum()) > 0


@pytest.mark.parametrize("mode,gate", VARIANTS, ids=lambda v: v.value)
def test_every_variant_infers_with_radar_off_and_with_no_radar_points(mode, gate, tiny_batch):
    torch.manual_seed(0)
    model = build_detector(preset("tiny", fusion=mode, gate=gate)).eval()
    with torch.no_grad():
        on = model(tiny_batch)
        off = model(tiny_batch, radar_enabled=False)
    for dets in (on, off):
        assert len(dets) == 2 and all(isinstance(d, Detections) for d in dets)
        for d in dets:
            assert np.isfinite(d.boxes.as_array()).all() and d.boxes.scores is not None
            assert d.timings.total > 0 and "sparse_encoder" in d.timings.stages
            if mode.middle_fusion:
                assert isinstance(d.gates, GateMaps) and len(d.gates.lidar) == 2
                for g, c in zip(d.gates.lidar + d.gates.radar, 2 * model.lidar_backbone.out_channels):
                    assert g.dim() == 3 and g.shape[0] == (1 if gate is GateMode.CHANNEL_CONSTANT else c)
            else:
                assert d.gates is None
    # Frame 1 has no radar points: radar off changes nothing for it.
    np.testing.assert_array_equal(on[1].boxes.as_array(), off[1].boxes.as_array())
    if mode is FusionMode.LO:  # LiDAR-only ignores radar entirely
        np.testing.assert_array_equal(on[0].boxes.as_array(), off[0].boxes.as_array())
    elif mode.middle_fusion:  # the radar stream does see frame 0's radar: its gates change
        assert not torch.equal(on[0].gates.radar[0], off[0].gates.radar[0])


def test_detect_restores_training_mode_and_outputs_lidar_frame_boxes(tiny_batch):
    model = build_detector(preset("tiny")).train()
    dets = model.detect(tiny_batch)
    assert model.training
    b = dets[0].boxes
    assert b.classes == CLASSES and b.lwh.shape[1] == 3 and b.velocity.shape[1] == 2
    r = preset("tiny").head.post_center_range
    assert (np.abs(b.center[:, :2]) <= r[3]).all()


def test_nuscenes_preset_has_the_papers_shapes():
    cfg = preset("nuscenes", fusion=FusionMode.FULL)
    model = build_detector(cfg).eval()
    assert model.sparse_encoder.grid_shape == (41, 1024, 1024)
    assert model.sparse_encoder.out_bev_channels == 256
    assert model.sparse_encoder.out_spatial_shape[1:] == (128, 128)
    assert model.voxel_encoder.out_channels == 9
    assert model.radar_stream.bev_shape == (512, 512)
    assert model.radar_stream.pfn.linear1.in_features == 13
    assert model.fusion.out_channels == (256, 512)
    assert model.neck.out_channels == 512
    n = count_parameters(model)
    seen: dict[str, list] = {}
    model.fusion.register_forward_hook(lambda m, i, o: seen.update(fused=[tuple(t.shape) for t in o[0]]))
    model.radar_stream.backbone.register_forward_hook(lambda m, i, o: seen.update(radar=[tuple(t.shape) for t in o]))
    frame = make_frame(0, n_ground=1000, half=40.0)
    batch = frames_to_batch([frame], cfg.input)
    with torch.no_grad():
        # The sparse part runs for real; the 213-GFLOP dense part runs on meta tensors (shapes only).
        vox = model.voxelize_lidar(model.lidar_points(batch))
        bev = model.sparse_encoder(model.voxel_encoder(vox.points, vox.num_points), vox.coords, 1)
        canvas = model.radar_canvas(model.voxelize_radar(batch.radar), 1, bev)
        assert tuple(bev.shape) == (1, 256, 128, 128)
        assert tuple(canvas.shape) == (1, 64, 512, 512)
        model.to("meta")
        preds, gates = model._dense(bev.to("meta"), canvas.to("meta"))
    assert seen["radar"] == [(1, 128, 128, 128), (1, 256, 64, 64)]
    assert seen["fused"] == [(1, 256, 128, 128), (1, 512, 64, 64)]
    assert [tuple(g.shape) for g in gates.lidar] == [(1, 128, 128, 128), (1, 256, 64, 64)]
    assert len(preds) == 6 and tuple(preds[0]["heatmap"].shape) == (1, 1, 128, 128)
    n = count_parameters(model)
    print(f"nuscenes preset (full, channel_specific): {n:,} parameters")
    assert 5e6 < n < 2e7


def test_frames_to_batch_crops_to_range_and_keeps_boxes():
    cfg = preset("tiny")
    frame = make_frame(0, n_ground=2000, half=20.0)
    batch = frames_to_batch([frame], cfg.input, with_targets=True)
    x0, y0, z0, x1, y1, z1 = cfg.input.point_range
    pts = batch.lidar[0]
    assert 0 < len(pts) < len(frame.lidar)
    assert (pts[:, 0] >= x0).all() and (pts[:, 0] < x1).all() and (pts[:, 1] >= y0).all() and (pts[:, 1] < y1).all()
    assert batch.gt[0].boxes.shape == (3, 9) and batch.gt[0].labels.tolist() == SCENE_LABELS.tolist()
    # Radar off is the detector's decision (one place): it reports what it was fed.
    model = build_detector(preset("tiny", fusion=FusionMode.FULL))
    on, off = model.detect(batch, radar_enabled=True)[0], model.detect(batch, radar_enabled=False)[0]
    assert on.radar_points == len(batch.radar[0]) > 0 and off.radar_points == 0
    assert on.lidar_points == off.lidar_points == len(pts)
    with pytest.raises(ValueError, match="radar must be"):
        Batch([torch.zeros(3, 5)], [torch.zeros(3, 5)])


@pytest.mark.parametrize("mode", [FusionMode.EARLY, FusionMode.MIDDLE, FusionMode.FULL], ids=lambda m: m.value)
def test_training_on_a_batch_without_radar_keeps_every_parameter_in_the_graph(mode, tiny_batch):
    # A scene's first frames can have no radar sweep; DDP without find_unused_parameters needs a
    # gradient (zero is fine) for every parameter on every step.
    model = build_detector(preset("tiny", fusion=mode)).train()
    model(tiny_batch.without_radar())["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_bf16_inference_runs_the_sparse_encoder_in_bf16_and_stays_close_to_fp32(tiny_batch):
    from lirafusion.precision import Precision

    torch.manual_seed(0)
    model = build_detector(preset("tiny", "full")).eval()
    ref = model.detect(tiny_batch)
    vox = model.voxelize_lidar(model.lidar_points(tiny_batch))
    assert model.lidar_features(vox).dtype == torch.float32
    model.set_precision(Precision.BF16, channels_last=True)
    assert model.lidar_features(vox).dtype == torch.bfloat16
    got = model.detect(tiny_batch)
    for r, g in zip(ref, got):
        assert len(g.boxes) == len(g.boxes.scores) and np.isfinite(g.boxes.scores).all()
        # Random weights: only a loose check here (bench_detector.py measures trained weights).
        assert abs(float(r.boxes.scores.max()) - float(g.boxes.scores.max())) < 0.05
        assert all(x.dtype == torch.float32 for x in g.gates.lidar)
    model.train()  # training ignores the inference precision: fp32 sparse features
    assert model.lidar_features(vox).dtype == torch.float32


def test_nuscenes_center_preset_has_the_centerhead_settings_shapes():
    """The paper's CenterHead setting: 1440^2 LiDAR grid, 180^2 maps (0.6 m cells), 0.15 m radar pillars
    (720^2) so that the radar maps align, DCN separate heads; 7 classes as Table II."""
    from lirafusion.model.center_head import DCNHeadInput

    cfg = preset("nuscenes_center", FusionMode.FULL, GateMode.CHANNEL_SPECIFIC, seven_classes=True)
    model = build_detector(cfg).eval()
    assert model.sparse_encoder.grid_shape == (41, 1440, 1440)
    assert model.sparse_encoder.out_spatial_shape[1:] == (180, 180)
    assert model.radar_stream.bev_shape == (720, 720)
    g = model.head.grid
    assert (g.x0, g.y0) == (-54.0, -54.0) and g.cell_x == pytest.approx(0.6) and g.cell_y == pytest.approx(0.6)
    assert isinstance(model.head.heads.hidden[0], DCNHeadInput) and len(model.head.heads.hidden[0].adapt_cls) == 5
    seen: dict[str, list] = {}
    model.fusion.register_forward_hook(lambda m, i, o: seen.update(fused=[tuple(t.shape) for t in o[0]]))
    model.radar_stream.backbone.register_forward_hook(lambda m, i, o: seen.update(radar=[tuple(t.shape) for t in o]))
    batch = frames_to_batch([make_frame(0, n_ground=1000, half=40.0)], cfg.input)
    with torch.no_grad():
        # The sparse part runs for real; the dense part on meta tensors (shapes only).
        vox = model.voxelize_lidar(model.lidar_points(batch))
        bev = model.sparse_encoder(model.voxel_encoder(vox.points, vox.num_points), vox.coords, 1)
        canvas = model.radar_canvas(model.voxelize_radar(batch.radar), 1, bev)
        assert tuple(bev.shape) == (1, 256, 180, 180) and tuple(canvas.shape) == (1, 64, 720, 720)
        n = count_parameters(model)
        model.to("meta")
        preds, _ = model._dense(bev.to("meta"), canvas.to("meta"))
    assert seen["radar"] == [(1, 128, 180, 180), (1, 256, 90, 90)]
    assert seen["fused"] == [(1, 256, 180, 180), (1, 512, 90, 90)]
    assert len(preds) == 5 and tuple(preds[2]["heatmap"].shape) == (1, 2, 180, 180)
    print(f"nuscenes_center preset (full, channel_specific, 7 classes): {n:,} parameters")
    # nuscenes' 7-class model (16,024,281) + 5 tasks x 2 DCNs x (64 x 16 x 9 weights + 18 x (64 x 9 + 1) offsets).
    assert n == 16_024_281 + 5 * 2 * (64 * 16 * 9 + 18 * (64 * 9 + 1))


def _tiny_dcn(mode=FusionMode.FULL, gate=GateMode.CHANNEL_SPECIFIC):
    from dataclasses import replace

    cfg = preset("tiny", fusion=mode, gate=gate)
    return cfg.replace(head=replace(cfg.head, dcn_heads=True))


@pytest.mark.parametrize("mode", [FusionMode.LO, FusionMode.FULL], ids=lambda m: m.value)
def test_dcn_heads_train_and_infer_on_tiny(mode, tiny_batch):
    torch.manual_seed(0)
    model = build_detector(_tiny_dcn(mode)).train()
    losses = model(tiny_batch)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert not no_grad, f"parameters without gradient: {no_grad[:5]}"
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    dcn = model.head.heads.hidden[0]
    assert float(dcn.adapt_cls[0].conv_offset.weight.grad.abs().sum()) > 0
    assert float(dcn.adapt_reg[0].weight.grad.abs().sum()) > 0
    plain = count_parameters(build_detector(preset("tiny", fusion=mode)))
    # 6 tasks x 2 DCNs x (16 x 4 x 9 weights + 18 x (16 x 9 + 1) offsets) on top of the plain model.
    assert count_parameters(model) == plain + 6 * 2 * (16 * 4 * 9 + 18 * (16 * 9 + 1))
    dets = model.detect(tiny_batch)
    assert len(dets) == 2 and all(np.isfinite(d.boxes.as_array()).all() for d in dets)


def test_dcn_heads_in_bf16_inference_stay_close_to_fp32(tiny_batch):
    from lirafusion.precision import Precision

    torch.manual_seed(0)
    model = build_detector(_tiny_dcn()).eval()
    for dcn in list(model.head.heads.hidden[0].adapt_cls) + list(model.head.heads.hidden[0].adapt_reg):
        dcn.conv_offset.weight.data.normal_(0, 0.02)  # non-zero offsets: the sampling path matters
    ref = model.detect(tiny_batch)
    model.set_precision(Precision.BF16, channels_last=True)
    got = model.detect(tiny_batch)
    for r, g in zip(ref, got):
        assert abs(float(r.boxes.scores.max()) - float(g.boxes.scores.max())) < 0.05


def test_plain_presets_build_the_same_model_as_before_the_dcn_switch():
    """tiny / lite / nuscenes keep their modules and parameter counts (the zoo's lite checkpoints load
    strictly: tests/test_zoo_committed.py)."""
    from lirafusion.model.center_head import DCNHeadInput

    from lirafusion.model.lite_shapes import lite_shape

    # lite's first zoo shape (`wide`, its checkpoints) and lite as it is now (lean64, issue 23's pilot).
    for config, count in ((preset("tiny"), 249_054), (lite_shape(preset("lite"), "wide"), 2_462_630),
                          (preset("lite"), 855_414), (preset("nuscenes"), 16_253_734)):
        model = build_detector(config)
        assert not any(isinstance(m, DCNHeadInput) for m in model.modules())
        assert not any("adapt_" in k for k in model.state_dict())
        assert count_parameters(model) == count
