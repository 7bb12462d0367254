"""Double-flip test-time augmentation (CenterPoint's, used for the paper's CenterHead results, Table II).

The detector runs on the frame as it is, mirrored in x (x -> -x), in y (y -> -y) and in both; LiDAR
and radar points are mirrored, the radar velocities with them. Each run's head maps are mapped back
to the original frame and the four are averaged BEFORE decoding, as mmdet3d's
`CenterPoint.aug_test_pts` does; the merged maps are then decoded once (top K, threshold, circle NMS).

Mapping a head map back (the BEV raster must be mirror-symmetric about the LiDAR origin, which every
preset's range is): mirror x reverses the columns, and within a cell the x offset r becomes 1 - r;
sin and cos of the yaw encode it, and x -> -x takes yaw to pi - yaw (cos changes sign), y -> -y takes
it to -yaw (sin changes sign); the velocity component along the mirrored axis changes sign; height
and log-size are unchanged. What is averaged is what the head outputs, the heatmap LOGITS included
(mmdet3d averages the raw outputs; CenterPoint's original code averages sigmoid scores instead).

Box-level mapping (`flip_boxes`) is the same geometry for decoded boxes; TTA itself does not use it.
The head maps are read with a forward hook on `model.head`, so the detector needs no change; with a
`compile_dense`'d model the hook does not fire, and `detect_tta` says so. It is CenterHead-only: a TransHead
gives per-query boxes, not maps to average (the paper's TransHead results use no TTA), and is refused.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from lirafusion.config import HeadKind
from lirafusion.data.frame import Boxes
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.geometry import wrap_angle
from lirafusion.model.detector import Detections, LiRaFusionDetector, decoded_to_boxes
from lirafusion.model.inputs import Batch
from lirafusion.model.timings import StageTimings

# Head map channels the mirrors act on (CenterHead's outputs: reg = x, y offsets in the cell; rot = sin, cos).
REG_X, REG_Y = 0, 1
ROT_SIN, ROT_COS = 0, 1
VEL_X, VEL_Y = 0, 1
# Map axes of the head's (B, C, H, W) outputs: rows are y, columns x (BevGrid).
ROW_AXIS, COL_AXIS = -2, -1
# The grid must be symmetric to this many metres.
SYMMETRY_TOLERANCE_M = 1e-4

_LX, _LY = LIDAR.indices("x", "y")
_RX, _RY, _RVX, _RVY = RADAR.indices("x", "y", "vx_comp", "vy_comp")


@dataclass(frozen=True)
class Flip:
    """A BEV mirror about the LiDAR origin: `x` negates x (mmdet3d's 'vertical' flip, yaw -> pi - yaw),
    `y` negates y ('horizontal', yaw -> -yaw). Each is its own inverse."""

    x: bool = False
    y: bool = False

    @property
    def name(self) -> str:
        return "".join(a for a, on in (("x", self.x), ("y", self.y)) if on) or "none"


# CenterPoint's double flip: original, x-mirrored, y-mirrored, both.
DOUBLE_FLIP: tuple[Flip, ...] = (Flip(), Flip(x=True), Flip(y=True), Flip(x=True, y=True))


def flip_points(points: torch.Tensor, flip: Flip, x_col: int, y_col: int,
                vx_col: int | None = None, vy_col: int | None = None) -> torch.Tensor:
    """A mirrored copy of (N, C) points: the named position (and velocity) columns change sign."""
    out = points.clone()
    for on, cols in ((flip.x, (x_col, vx_col)), (flip.y, (y_col, vy_col))):
        if on:
            for c in cols:
                if c is not None:
                    out[:, c] = -out[:, c]
    return out


def flip_batch(batch: Batch, flip: Flip) -> Batch:
    """The batch mirrored: LiDAR x / y, radar x / y and their compensated velocities. Boxes are dropped
    (TTA is inference only)."""
    if not (flip.x or flip.y):
        return Batch(list(batch.lidar), list(batch.radar))
    return Batch([flip_points(p, flip, _LX, _LY) for p in batch.lidar],
                 [flip_points(p, flip, _RX, _RY, _RVX, _RVY) for p in batch.radar])


def flip_head_maps(preds: list[dict[str, torch.Tensor]], flip: Flip) -> list[dict[str, torch.Tensor]]:
    """CenterHead outputs of a mirrored input expressed in the unmirrored frame (its own inverse), in fp32."""
    out = []
    for task in preds:
        mapped = {}
        for key, t in task.items():
            t = t.float()
            dims = [d for d, on in ((COL_AXIS, flip.x), (ROW_AXIS, flip.y)) if on]
            t = t.flip(dims) if dims else t.clone()
            if key == "reg":
                if flip.x:
                    t[:, REG_X] = 1 - t[:, REG_X]
                if flip.y:
                    t[:, REG_Y] = 1 - t[:, REG_Y]
            elif key == "rot":
                if flip.x:
                    t[:, ROT_COS] = -t[:, ROT_COS]
                if flip.y:
                    t[:, ROT_SIN] = -t[:, ROT_SIN]
            elif key == "vel":
                if flip.x:
                    t[:, VEL_X] = -t[:, VEL_X]
                if flip.y:
                    t[:, VEL_Y] = -t[:, VEL_Y]
            mapped[key] = t
        out.append(mapped)
    return out


def _pairwise_sum(ts: list[torch.Tensor]) -> torch.Tensor:
    if len(ts) == 1:
        return ts[0]
    half = (len(ts) + 1) // 2
    return _pairwise_sum(ts[:half]) + _pairwise_sum(ts[half:])


def merge_head_maps(runs: list[list[dict[str, torch.Tensor]]]) -> list[dict[str, torch.Tensor]]:
    """The element-wise mean of several runs' head outputs (already in one frame).

    Summed pairwise, ((a + b) + (c + d)) / 4: mirroring the input permutes the double flip's runs
    within and across those pairs only, so TTA of a mirrored frame gives exactly the mirrored heatmap
    (the same boxes, scores and order; positions to rounding). Float addition is commutative but not
    associative: a running sum would differ in the last bits, enough to swap near-tied candidates.
    """
    n = len(runs)
    return [{k: _pairwise_sum([r[t][k] for r in runs]) / n for k in runs[0][t]} for t in range(len(runs[0]))]


def flip_boxes(boxes: Boxes, flip: Flip) -> Boxes:
    """Decoded boxes mirrored (its own inverse): centre x / y, yaw (pi - yaw for x, -yaw for y, wrapped
    to [-pi, pi)) and velocity; sizes, labels and scores kept."""
    center, vel, yaw = boxes.center.copy(), boxes.velocity.copy(), boxes.yaw.copy()
    if flip.x:
        center[:, 0], vel[:, 0], yaw = -center[:, 0], -vel[:, 0], math.pi - yaw
    if flip.y:
        center[:, 1], vel[:, 1], yaw = -center[:, 1], -vel[:, 1], -yaw
    return Boxes(center, boxes.lwh.copy(), wrap_angle(yaw), vel, boxes.labels.copy(),
                 None if boxes.scores is None else boxes.scores.copy(), boxes.classes)


def check_mirror_symmetric(model: LiRaFusionDetector, height: int, width: int) -> None:
    """Raise ValueError unless the model's range and head raster are symmetric about the LiDAR origin
    (otherwise a reversed map is not the mirrored scene)."""
    r, g = model.config.input.point_range, model.head.grid
    problems = []
    if abs(r[0] + r[3]) > SYMMETRY_TOLERANCE_M or abs(r[1] + r[4]) > SYMMETRY_TOLERANCE_M:
        problems.append(f"point range x {r[0]}..{r[3]}, y {r[1]}..{r[4]}")
    if abs(2 * g.x0 + width * g.cell_x) > SYMMETRY_TOLERANCE_M or abs(2 * g.y0 + height * g.cell_y) > SYMMETRY_TOLERANCE_M:
        problems.append(f"head raster from ({g.x0}, {g.y0}), {width} x {height} cells of {g.cell_x} x {g.cell_y} m")
    if problems:
        raise ValueError("double-flip TTA needs a BEV range symmetric about the LiDAR origin: " + "; ".join(problems))


@torch.no_grad()
def detect_tta(model: LiRaFusionDetector, batch: Batch, radar_enabled: bool = True,
               flips: tuple[Flip, ...] = DOUBLE_FLIP) -> list[Detections]:
    """`model.detect(batch)` with flip test-time augmentation: one forward per flip (the batch as given,
    so memory is a plain forward's), head maps mapped back and averaged, decoded once.

    Detections carry the unflipped run's gates and point counts; timings are the stages summed over
    the runs (each run's own decode included) plus `tta_merge` and `tta_decode`.
    """
    if model.config.head_kind is not HeadKind.CENTER:
        raise ValueError(f"double-flip TTA averages CenterHead heat maps before decoding; this model has a "
                         f"{model.config.head_kind.value!r} head (TransHead: per-query boxes, no maps), so it has no TTA: "
                         "run it without --tta")
    if not flips:
        raise ValueError("TTA needs at least one flip")
    captured: list[list[dict[str, torch.Tensor]]] = []
    handle = model.head.register_forward_hook(lambda _m, _i, out: captured.append(out))
    runs, plain, stages = [], None, {}
    try:
        for flip in flips:
            captured.clear()
            dets = model.detect(flip_batch(batch, flip), radar_enabled=radar_enabled)
            if len(captured) != 1:
                raise RuntimeError("TTA reads the head's maps through a forward hook, which did not fire once "
                                   f"({len(captured)} calls); a compile_dense'd model hides it: run TTA eager")
            preds = model.head.resolve_direction_maps(captured[0])  # a direction classifier's yaw, as rot
            h, w = preds[0]["heatmap"].shape[-2:]
            check_mirror_symmetric(model, h, w)
            runs.append(flip_head_maps(preds, flip))
            if plain is None or flip == Flip():
                plain = dets  # the unflipped run's, else the first run's
            for name, ms in (dets[0].timings if dets else ()):
                stages[name] = stages.get(name, 0.0) + ms
    finally:
        handle.remove()
        captured.clear()
    sync = torch.cuda.synchronize if model.device.type == "cuda" else (lambda: None)
    t0 = time.perf_counter()
    merged = merge_head_maps(runs)
    sync()
    t1 = time.perf_counter()
    decoded = model.head.decode(merged)
    t2 = time.perf_counter()
    stages["tta_merge"] = (t1 - t0) * 1e3
    stages["tta_decode"] = (t2 - t1) * 1e3
    timings = StageTimings(stages)
    assert plain is not None
    return [Detections(decoded_to_boxes(d), p.gates, timings, p.lidar_points, p.radar_points)
            for d, p in zip(decoded, plain)]


__all__ = ["Flip", "DOUBLE_FLIP", "flip_points", "flip_batch", "flip_head_maps", "merge_head_maps", "flip_boxes",
           "check_mirror_symmetric", "detect_tta"]
