"""Click a box to read its label: which drawn box a click's ray picks, and what the picked label says.

viser 1.1.1 reports no hover over scene nodes, and each kind's boxes are one line-segment node (scene_draw),
so a node's own click could not say which box it was either. The scene-level click gives the camera ray;
each drawn box counts as a solid (a click inside its outline picks it), the nearest along the ray first. A ray
that misses every box takes the box whose centre passes nearest it, within PICK_RADIUS_M: a far pedestrian
is a few pixels wide. Pure numpy, a few hundred boxes in well under a millisecond.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.metrics_panel import BoxError
from lirafusion.data.frame import Boxes

PICK_RADIUS_M = 1.5  # a missed ray still picks the box whose centre it passes this near
# A GT box and its prediction overlap: the ray enters both within this, and the earlier layer (the
# predictions, whose label also names their matched GT's errors) wins.
TIE_M = 0.5


@dataclass(frozen=True)
class Pick:
    kind: str  # the layer's name: "pred", "pred_b" or "gt" (scene_draw's box kinds)
    index: int  # row in that layer's drawn boxes
    distance_m: float  # along the ray to the box (or to its centre's nearest point, for a near miss)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    n = float(np.linalg.norm(v))
    if not math.isfinite(n) or n == 0.0:
        raise ValueError(f"click ray direction {tuple(v)} has no length")
    return v / n


def ray_box_distances(origin, direction, boxes: Boxes) -> np.ndarray:
    """(N,) distance along the ray to where it enters each box (0 from inside), inf where it misses."""
    if len(boxes) == 0:
        return np.zeros(0)
    d = _unit(direction)
    rel = np.asarray(origin, np.float64) - boxes.center
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    # Into each box's frame (a rotation by -yaw about z): the box is then the axis-aligned +-lwh/2.
    o = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
    v = np.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1], np.full(len(boxes), d[2])], axis=1)
    v = np.where(np.abs(v) < 1e-12, np.copysign(1e-12, v), v)  # parallel to a face: a slab of +-inf
    half = boxes.lwh / 2.0
    t1, t2 = (-half - o) / v, (half - o) / v
    near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
    return np.where((near <= far) & (far >= 0.0), np.maximum(near, 0.0), np.inf)


def ray_centre_offsets(origin, direction, boxes: Boxes) -> tuple[np.ndarray, np.ndarray]:
    """(distance from the ray to each box centre, along-ray distance of that nearest point); behind the
    camera: inf."""
    d = _unit(direction)
    rel = boxes.center - np.asarray(origin, np.float64)
    t = rel @ d
    off = np.linalg.norm(rel - t[:, None] * d, axis=1)
    return np.where(t > 0.0, off, np.inf), t


def pick_box(origin, direction, layers: Sequence[tuple[str, Boxes]], radius_m: float = PICK_RADIUS_M) -> Pick | None:
    """The box the ray hits first over all layers (earlier layers win ties within TIE_M); else the box whose
    centre it passes nearest within `radius_m`; else None."""
    hits = []  # (distance, layer, kind, row)
    for k, (kind, b) in enumerate(layers):
        t = ray_box_distances(origin, direction, b)
        hits += [(float(t[i]), k, kind, int(i)) for i in np.flatnonzero(np.isfinite(t))]
    if hits:
        first = min(h[0] for h in hits)
        dist, _, kind, i = min((h for h in hits if h[0] <= first + TIE_M), key=lambda h: (h[1], h[0]))
        return Pick(kind, i, dist)
    best: Pick | None = None
    best_off = radius_m
    for kind, b in layers:
        if not len(b):
            continue
        off, t = ray_centre_offsets(origin, direction, b)
        i = int(np.argmin(off))
        if off[i] <= best_off:
            best, best_off = Pick(kind, i, float(t[i])), float(off[i])
    return best


SLOT_NAMES = {"pred": "A", "pred_b": "B", "gt": "GT"}


def pick_label(kind: str, boxes: Boxes, index: int, error: BoxError | None, settings_label: str = "") -> str:
    """The picked box's label, one line: class, score, speed and, for a prediction, its heading error against
    the GT box it matched (or that it matched none at the TP threshold)."""
    name = boxes.classes[int(boxes.labels[index])]
    speed = float(np.hypot(*np.nan_to_num(boxes.velocity[index])))
    who = SLOT_NAMES.get(kind, kind)
    parts = [f"{name} ({who}{' ' + settings_label if settings_label and kind != 'gt' else ''})"]
    if boxes.scores is not None:
        parts.append(f"score {float(boxes.scores[index]):.2f}")
    parts.append(f"{speed:.1f} m/s")
    if kind != "gt":
        if error is None:
            parts.append("no GT match")
        elif math.isnan(error.yaw_err_rad):
            parts.append(f"heading err n/a ({error.name}), {error.center_err_m:.1f} m off its GT")
        else:
            parts.append(f"heading err {math.degrees(error.yaw_err_rad):.0f}° vs GT, {error.center_err_m:.1f} m off")
    return " · ".join(parts)
