"""Double-flip test-time augmentation (lirafusion/model/tta.py): point and box mirrors, head-map mapping,
TTA = plain for an exactly flip-equivariant model, exact flip-equivariance of TTA on the real detector."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_model_detector import make_frame
from torch import nn

from lirafusion.config import preset
from lirafusion.data.frame import Boxes
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.model.center_head import HEAD_OUTPUTS, BevGrid, CenterHead
from lirafusion.model.detector import Detections, build_detector, decoded_to_boxes
from lirafusion.model.inputs import Batch, frames_to_batch
from lirafusion.model.predict import predict
from lirafusion.model.timings import StageTimings
from lirafusion.model.tta import (
    DOUBLE_FLIP,
    Flip,
    detect_tta,
    flip_batch,
    flip_boxes,
    flip_head_maps,
    merge_head_maps,
)

pytestmark = pytest.mark.usefixtures("one_thread")

FLIPS = [Flip(x=True), Flip(y=True), Flip(x=True, y=True)]
TINY = preset("tiny")
GRID = BevGrid(-12.8, -12.8, 1.6, 1.6)  # tiny's head raster: 16 x 16 cells of 1.6 m
CELLS = 16


def _frame_batch(seed: int = 0) -> Batch:
    """An asymmetric scene (tests/test_model_detector.py's), LiDAR and radar with velocities."""
    return frames_to_batch([make_frame(seed, n_radar=30)], TINY.input)


def _sorted(boxes: Boxes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes by label, score, then position to the mm (an untrained model, and a symmetric scene, have
    exactly tied scores; the positions of mirror twins agree to rounding)."""
    xy = np.round(boxes.center[:, :2], 3)
    order = np.lexsort((xy[:, 1], xy[:, 0], -boxes.scores, boxes.labels))
    return boxes.as_array()[order], boxes.scores[order], boxes.labels[order]


def _assert_same_boxes(a: Boxes, b: Boxes, atol: float = 1e-4) -> None:
    (xa, sa, la), (xb, sb, lb) = _sorted(a), _sorted(b)
    assert len(a) == len(b) > 0
    np.testing.assert_array_equal(la, lb)
    np.testing.assert_allclose(sa, sb, atol=1e-6)
    yaw_diff = (xa[:, 6] - xb[:, 6] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(yaw_diff, 0.0, atol=atol)
    cols = [0, 1, 2, 3, 4, 5, 7, 8]  # everything but yaw (compared wrapped)
    np.testing.assert_allclose(xa[:, cols], xb[:, cols], atol=atol)


# --- an exactly flip-equivariant model ---------------------------------------------------------


class AnalyticHead(CenterHead):
    """A CenterHead whose maps are closed-form functions of per-cell point statistics (no learned
    layers): mirroring the points mirrors every map exactly as the head's meaning requires (offsets
    1 - r, yaw pi - yaw / -yaw, velocity sign), so it stands for a perfectly symmetric detector."""

    def forward(self, stats: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        count, rx, ry, z, vx, vy = stats.unbind(1)
        occupied = count > 0
        h, w = count.shape[-2:]
        rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        # Yaw: the bearing of the cell's mean LiDAR point from the origin (never near zero length:
        # the origin is a cell corner), so mirrored scenes give mirrored yaws, well conditioned.
        bear_x = self.grid.x0 + (cols + torch.where(occupied, rx, 0.5)) * self.grid.cell_x
        bear_y = self.grid.y0 + (rows + torch.where(occupied, ry, 0.5)) * self.grid.cell_y
        norm = torch.sqrt(bear_x**2 + bear_y**2)
        out = []
        for t, task in enumerate(self.config.tasks):
            # Bounded logits (scores stay below ~0.8, distinct through the mean z); empty cells score < 0.1.
            logit = -3.0 + 4.0 * count / (count + 20.0) + 0.2 * z
            heat = torch.stack([logit - 0.3 * c - 0.05 * t for c in range(len(task))], 1)
            out.append({
                "heatmap": heat,
                "reg": torch.stack([torch.where(occupied, rx, 0.5), torch.where(occupied, ry, 0.5)], 1),
                "height": z[:, None],
                "dim": torch.log1p(0.1 * count)[:, None].expand(-1, 3, -1, -1).clone(),
                "rot": torch.stack([bear_y / norm, bear_x / norm], 1),
                "vel": torch.stack([vx, vy], 1),
            })
        return out


class EquivariantStub(nn.Module):
    """Enough of LiRaFusionDetector for detect_tta: config, head, device, detect()."""

    def __init__(self, head_config=TINY.head):
        super().__init__()
        self.config = TINY
        self.head = AnalyticHead(1, head_config, GRID)
        self._anchor = nn.Parameter(torch.zeros(()))  # gives the module a device

    @property
    def device(self) -> torch.device:
        return self._anchor.device

    @staticmethod
    def stats(batch: Batch) -> torch.Tensor:
        """(B, 6, H, W): LiDAR count, mean in-cell x / y offset, mean z; mean radar vx / vy."""
        out = torch.zeros(batch.batch_size, 6, CELLS, CELLS)
        for b, (lidar, radar) in enumerate(zip(batch.lidar, batch.radar)):
            for pts, cols, vcols in ((lidar, LIDAR.indices("x", "y", "z"), None),
                                     (radar, RADAR.indices("x", "y"), RADAR.indices("vx_comp", "vy_comp"))):
                u = (pts[:, cols[0]] - GRID.x0) / GRID.cell_x
                v = (pts[:, cols[1]] - GRID.y0) / GRID.cell_y
                col, row = u.floor().long(), v.floor().long()
                ok = (col >= 0) & (col < CELLS) & (row >= 0) & (row < CELLS)
                flat = (row * CELLS + col)[ok]
                n = torch.zeros(CELLS * CELLS).index_add_(0, flat, torch.ones(len(flat)))

                def mean(values, n=n, flat=flat):
                    return torch.zeros(CELLS * CELLS).index_add_(0, flat, values) / n.clamp(min=1)

                if vcols is None:
                    out[b, 0] = n.view(CELLS, CELLS)
                    out[b, 1] = mean((u - col)[ok]).view(CELLS, CELLS)
                    out[b, 2] = mean((v - row)[ok]).view(CELLS, CELLS)
                    out[b, 3] = mean(pts[ok, cols[2]]).view(CELLS, CELLS)
                else:
                    out[b, 4] = mean(pts[ok, vcols[0]]).view(CELLS, CELLS)
                    out[b, 5] = mean(pts[ok, vcols[1]]).view(CELLS, CELLS)
        return out

    def detect(self, batch: Batch, radar_enabled: bool = True) -> list[Detections]:
        if not radar_enabled:
            batch = batch.without_radar()
        decoded = self.head.decode(self.head(self.stats(batch)))
        return [Detections(decoded_to_boxes(d), None, StageTimings({"head": 1.0}), len(lp), len(rp))
                for d, lp, rp in zip(decoded, batch.lidar, batch.radar)]


def test_flip_batch_mirrors_positions_and_radar_velocities_only():
    batch = _frame_batch()
    lidar, radar = batch.lidar[0].clone(), batch.radar[0].clone()
    for flip in FLIPS:
        got = flip_batch(batch, flip)
        sx, sy = (-1.0 if flip.x else 1.0), (-1.0 if flip.y else 1.0)
        expect_l = lidar * torch.tensor([sx, sy, 1.0, 1.0, 1.0])
        expect_r = radar * torch.tensor([sx, sy, 1.0, 1.0, sx, sy, 1.0])  # x y z rcs vx vy dt
        assert torch.equal(got.lidar[0], expect_l) and torch.equal(got.radar[0], expect_r)
        back = flip_batch(got, flip)
        assert torch.equal(back.lidar[0], lidar) and torch.equal(back.radar[0], radar)  # its own inverse
    assert torch.equal(batch.lidar[0], lidar) and torch.equal(batch.radar[0], radar)  # input untouched
    assert flip_batch(batch, Flip()).gt is None


def test_flip_boxes_mirrors_centre_yaw_and_velocity():
    heading = np.array([0.3, 2.0, -1.0, math.pi / 2])
    b = Boxes(np.array([[1.0, 2.0, -1.0]] * 4), np.array([[4.0, 2.0, 1.5]] * 4), heading,
              np.array([[3.0, 1.0]] * 4), np.zeros(4, np.int64), np.array([0.9, 0.8, 0.7, 0.6]))
    for flip in FLIPS:
        got = flip_boxes(b, flip)
        sx, sy = (-1.0 if flip.x else 1.0), (-1.0 if flip.y else 1.0)
        np.testing.assert_allclose(got.center, b.center * [sx, sy, 1.0])
        np.testing.assert_allclose(got.velocity, b.velocity * [sx, sy])
        # The heading vector mirrors with the scene.
        np.testing.assert_allclose(np.stack([np.cos(got.yaw), np.sin(got.yaw)], 1),
                                   np.stack([sx * np.cos(heading), sy * np.sin(heading)], 1), atol=1e-12)
        assert (got.yaw >= -math.pi).all() and (got.yaw < math.pi).all()
        np.testing.assert_allclose(got.lwh, b.lwh)
        np.testing.assert_array_equal(got.scores, b.scores)
        _assert_same_boxes(flip_boxes(got, flip), b, atol=1e-12)


def test_mapping_head_maps_back_equals_mapping_the_decoded_boxes_back():
    """decode(flip_head_maps(maps)) == flip_boxes(decode(maps)): the map-level mapping of the offsets,
    yaw encoding and velocity is the box mirror."""
    head = CenterHead(1, TINY.head, GRID)
    torch.manual_seed(0)
    preds = []
    for task in TINY.head.tasks:
        p = {"heatmap": torch.randn(1, len(task), CELLS, CELLS)}
        for name, n in HEAD_OUTPUTS.items():
            p[name] = torch.rand(1, n, CELLS, CELLS) if name == "reg" else torch.randn(1, n, CELLS, CELLS)
        preds.append(p)
    plain = decoded_to_boxes(head.decode(preds)[0])
    for flip in FLIPS:
        mapped = flip_head_maps(preds, flip)
        _assert_same_boxes(decoded_to_boxes(head.decode(mapped)[0]), flip_boxes(plain, flip), atol=1e-5)
        # A hand-made cell: heatmap peak at (row 2, col 3), reg (0.25, 0.75), yaw 0.5, velocity (1, 2).
        one = [{k: torch.zeros_like(v) for k, v in preds[0].items()}]
        one[0]["heatmap"][0, 0, 2, 3] = 5.0
        one[0]["reg"][0, :, 2, 3] = torch.tensor([0.25, 0.75])
        one[0]["rot"][0, :, 2, 3] = torch.tensor([math.sin(0.5), math.cos(0.5)])
        one[0]["vel"][0, :, 2, 3] = torch.tensor([1.0, 2.0])
        m = flip_head_maps(one, flip)[0]
        r, c = (CELLS - 1 - 2 if flip.y else 2), (CELLS - 1 - 3 if flip.x else 3)
        assert float(m["heatmap"][0, 0, r, c]) == 5.0
        torch.testing.assert_close(m["reg"][0, :, r, c], torch.tensor([0.75 if flip.x else 0.25, 0.25 if flip.y else 0.75]))
        yaw = (math.pi - 0.5) if flip.x else 0.5
        yaw = -yaw if flip.y else yaw
        torch.testing.assert_close(m["rot"][0, :, r, c], torch.tensor([math.sin(yaw), math.cos(yaw)]))
        torch.testing.assert_close(m["vel"][0, :, r, c], torch.tensor([-1.0 if flip.x else 1.0, -2.0 if flip.y else 2.0]))


def test_tta_of_an_exactly_symmetric_model_equals_the_plain_detections():
    stub = EquivariantStub()
    for seed in (0, 1):
        batch = _frame_batch(seed)
        plain = stub.detect(batch)[0]
        # Each mirrored run, its boxes mirrored back, is the plain run (box-level check of yaw / velocity).
        for flip in FLIPS:
            _assert_same_boxes(flip_boxes(stub.detect(flip_batch(batch, flip))[0].boxes, flip), plain.boxes)
        tta = detect_tta(stub, batch)[0]
        _assert_same_boxes(tta.boxes, plain.boxes)
        assert (tta.lidar_points, tta.radar_points) == (plain.lidar_points, plain.radar_points)
        assert {"head", "tta_merge", "tta_decode"} <= set(tta.timings.stages)
        assert tta.timings.stages["head"] == 4.0  # summed over the four runs
    # A frame symmetric under both mirrors (the four copies of a scene): every score comes in tied
    # mirror twins, and which twin NMS or a top-K cut keeps is arbitrary; without either, the
    # detections are fully determined.
    from dataclasses import replace

    stub = EquivariantStub(replace(TINY.head, top_k=CELLS * CELLS * 2, post_max_size=10_000,
                                   nms_min_radius=(1e-6,) * len(TINY.head.tasks)))
    batch = _frame_batch(0)
    sym = Batch([torch.cat([flip_batch(batch, f).lidar[0] for f in DOUBLE_FLIP])],
                [torch.cat([flip_batch(batch, f).radar[0] for f in DOUBLE_FLIP])])
    plain = stub.detect(sym)[0].boxes
    assert len(plain) % 4 == 0  # mirror-symmetric detections
    _assert_same_boxes(detect_tta(stub, sym)[0].boxes, plain)


def test_tta_on_the_detector_is_exactly_flip_equivariant():
    """The double flip runs the same four mirrored clouds for a frame and for its mirror, so TTA of a
    mirrored frame must give the mirrored detections: any slip in the point mirror, the map mapping or
    the merge order breaks this, whatever the (random) weights."""
    torch.manual_seed(0)
    model = build_detector(preset("tiny", "full")).eval()
    with torch.no_grad():  # scores well above the 0.1 threshold: no candidate sits at the cut
        model.head.heads.final.bias.view(-1, model.head.heads.max_out)[0::6] = 0.0
    batch = _frame_batch()
    ref = detect_tta(model, batch)
    assert len(ref) == 1 and ref[0].gates is not None
    plain = model.detect(batch)[0]
    torch.testing.assert_close(ref[0].gates.lidar[0], plain.gates.lidar[0])  # the unflipped run's gates
    assert ref[0].radar_points == len(batch.radar[0]) > 0
    for flip in FLIPS:
        got = detect_tta(model, flip_batch(batch, flip))[0]
        _assert_same_boxes(got.boxes, flip_boxes(ref[0].boxes, flip), atol=1e-4)
    off = detect_tta(model, batch, radar_enabled=False)[0]
    assert off.radar_points == 0


def test_merge_is_the_mean_and_tta_refuses_an_asymmetric_range():
    a = [{"heatmap": torch.full((1, 1, 2, 2), float(v))} for v in (1, 2, 3, 6)]
    merged = merge_head_maps([[m] for m in a])
    torch.testing.assert_close(merged[0]["heatmap"], torch.full((1, 1, 2, 2), 3.0))
    from dataclasses import replace

    cfg = TINY.replace(input=replace(TINY.input, point_range=(-12.8, -10.0, -5.0, 12.8, 15.6, 3.0)))
    with pytest.raises(ValueError, match="symmetric"):
        detect_tta(build_detector(cfg).eval(), frames_to_batch([make_frame(0)], cfg.input))


def test_predict_with_tta_runs_the_double_flip():
    torch.manual_seed(0)
    model = build_detector(preset("tiny", "full")).eval()
    frames = {f.sample_token: f for f in (make_frame(0, n_radar=20), make_frame(1, n_radar=20))}

    class Frames:
        def frame(self, token):
            return frames[token]

    tokens = list(frames)
    _, plain = predict(model, Frames(), tokens, TINY.input, batch_size=2, progress=False)
    _, tta = predict(model, Frames(), tokens, TINY.input, batch_size=2, progress=False, tta=True)
    batch = frames_to_batch(list(frames.values()), TINY.input).to(model.device)
    for t, want_plain, want_tta in zip(tokens, model.detect(batch), detect_tta(model, batch)):
        np.testing.assert_array_equal(plain[t].as_array(), want_plain.boxes.as_array())
        np.testing.assert_array_equal(tta[t].as_array(), want_tta.boxes.as_array())
        assert not np.array_equal(tta[t].as_array(), plain[t].as_array())
