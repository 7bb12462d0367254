"""The radar Doppler velocity read-out: a post-process of a detector's boxes that replaces each box's
velocity by what the radar's ego-compensated Doppler (vx_comp, vy_comp) says along the box's heading.

Not in the paper (a CenterFusion-like radar association, hand-written, no training) and off by default:
`eval` / `detect --radar-velocity doppler` turn it on and say so, and the report shows it in its own
section beside the model alone (docs/design.md §4 "Radar Doppler velocity read-out"). It reads the
radar, not the model, so it applies to any model's boxes when the frame has radar returns: a LiDAR-only
model with it is a LiDAR + radar system ("lo + radar read-out").

For a box, the returns of each radar's two newest sweeps inside its footprint + DOPPLER_MARGIN_M give the
median radial speed r (the compensated velocity along the line of sight from the LiDAR origin). An object
moving at speed s along the heading h has radial speed s (h . u), u the line of sight to the box centre,
so s = r / (h . u). Boxes with a return and |h . u| >= DOPPLER_MIN_COS get the velocity s h; where s <
-DOPPLER_FLIP_MPS (the radar says the object moves against its predicted heading) the heading is turned
by pi, the velocity unchanged. Every other box keeps the model's velocity and heading.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import RADAR

# The constants are the diagnosis's, the sweep age aside (its 0.08 s cut the second sweep in two); each one's
# measured effect on the bench val split: docs/design.md §4 "Radar Doppler velocity read-out".
DOPPLER_MARGIN_M = 1.0  # a return this far outside a predicted box still counts as its own
DOPPLER_MIN_COS = 0.5  # |cos(heading, line of sight)| below this: r / (h . u) amplifies the noise too much
# Returns at most this old: each radar's two newest sweeps, whole (bench val: dt 0, then 0.070-0.083 s at
# 13 Hz, then >= 0.146 s), so a return is at most ~0.8 m behind a 10 m/s object, inside the margin.
DOPPLER_MAX_DT_S = 0.12
DOPPLER_FLIP_MPS = 1.0  # a backwards read-out faster than this turns the heading (still returns read ~0.2 m/s)
# Boxes x returns per block of the vectorised inside test (a few 8 MB float64 temporaries a block).
_BLOCK_ELEMENTS = 1 << 20


class RadarVelocity(enum.Enum):
    """Where a box's velocity comes from: the model's head (the paper's), or the Doppler read-out."""

    MODEL = "model"
    DOPPLER = "doppler"


@dataclass(frozen=True)
class DopplerReadout:
    """The read-out of N boxes: their new velocity (LiDAR frame, m/s) and heading, and which were changed."""

    velocity: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,)
    decided: np.ndarray  # (N,) bool: velocity read from the radar
    flipped: np.ndarray  # (N,) bool: heading turned by pi (a subset of decided)

    def count(self) -> "ReadoutCount":
        return ReadoutCount(len(self.decided), int(self.decided.sum()), int(self.flipped.sum()))


@dataclass(frozen=True)
class ReadoutCount:
    """How many boxes the read-out saw, decided and turned (summed over frames)."""

    boxes: int = 0
    decided: int = 0
    flipped: int = 0

    def __add__(self, other: "ReadoutCount") -> "ReadoutCount":
        return ReadoutCount(self.boxes + other.boxes, self.decided + other.decided, self.flipped + other.flipped)

    def to_dict(self) -> dict[str, int]:
        return {"boxes": self.boxes, "decided": self.decided, "flipped": self.flipped}

    def describe(self) -> str:
        return (f"{self.decided} of {self.boxes} boxes' velocity read from the radar's Doppler, "
                f"{self.flipped} headings turned by pi")


def _radial(radar_xy: np.ndarray, radar_v: np.ndarray) -> np.ndarray:
    rng = np.linalg.norm(radar_xy, axis=1)
    return (radar_v * radar_xy).sum(1) / np.maximum(rng, 1e-6)


def _masked_median(values: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Per row, the median of `values` where `inside` (rows with at least one), as np.median computes it:
    the middle value, or the mean of the two middle ones."""
    v = np.sort(np.where(inside, values[None, :], np.inf), axis=1)  # outside values sort last
    k = inside.sum(1)
    rows = np.arange(len(v))
    return (v[rows, (k - 1) // 2] + v[rows, k // 2]) / 2


def doppler_readout(center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray, velocity: np.ndarray,
                    radar_xy: np.ndarray, radar_v: np.ndarray, radar_dt: np.ndarray) -> DopplerReadout:
    """The read-out (module docstring) of N boxes (LiDAR frame: centres (N, 3), lwh (N, 3), yaw (N,),
    velocity (N, 2)) from M radar returns (xy (M, 2), compensated velocity (M, 2), dt (M,) in seconds).

    Vectorised over boxes and returns in blocks of _BLOCK_ELEMENTS pairs; equal to the per-box loop.
    """
    out_v = np.array(velocity, np.float64, copy=True).reshape(-1, 2)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    center = np.asarray(center, np.float64).reshape(-1, 3)
    lwh = np.asarray(lwh, np.float64).reshape(-1, 3)
    decided = np.zeros(len(out_v), bool)
    new = np.asarray(radar_dt) <= DOPPLER_MAX_DT_S
    rxy = np.asarray(radar_xy, np.float64)[new]
    rv = np.asarray(radar_v, np.float64)[new]
    if len(rxy) and len(out_v):
        radial = _radial(rxy, rv)
        c, s = np.cos(yaw), np.sin(yaw)
        u = center[:, :2] / np.maximum(np.linalg.norm(center[:, :2], axis=1), 1e-6)[:, None]
        hu = c * u[:, 0] + s * u[:, 1]
        # Side-on boxes are never decided: only the others are tested against the returns.
        todo = np.flatnonzero(np.abs(hu) >= DOPPLER_MIN_COS)
        step = max(1, _BLOCK_ELEMENTS // len(rxy))
        for a in range(0, len(todo), step):
            i = todo[a : a + step]
            dx = rxy[None, :, 0] - center[i, None, 0]
            dy = rxy[None, :, 1] - center[i, None, 1]
            ci, si = c[i, None], s[i, None]
            inside = ((np.abs(dx * ci + dy * si) <= lwh[i, 0, None] / 2 + DOPPLER_MARGIN_M)
                      & (np.abs(-dx * si + dy * ci) <= lwh[i, 1, None] / 2 + DOPPLER_MARGIN_M))
            seen = inside.any(1)
            if not seen.any():
                continue
            i, inside = i[seen], inside[seen]
            speed = _masked_median(radial, inside) / hu[i]
            out_v[i] = speed[:, None] * np.stack([c[i], s[i]], 1)
            decided[i] = True
    flipped = decided & ((out_v[:, 0] * np.cos(yaw) + out_v[:, 1] * np.sin(yaw)) < -DOPPLER_FLIP_MPS)
    new_yaw = np.where(flipped, (yaw + 2 * np.pi) % (2 * np.pi) - np.pi, yaw)  # yaw + pi, kept in [-pi, pi)
    return DopplerReadout(out_v, new_yaw, decided, flipped)


def read_out_boxes(boxes: Boxes, radar: np.ndarray) -> tuple[Boxes, DopplerReadout]:
    """A detector's boxes (LiDAR frame) with their velocity and heading read out from one frame's radar
    points (RADAR schema, the same LiDAR frame)."""
    RADAR.check(radar, "radar points for the Doppler read-out")
    r = doppler_readout(boxes.center, boxes.lwh, boxes.yaw, boxes.velocity, RADAR.cols(radar, "x", "y"),
                        RADAR.cols(radar, "vx_comp", "vy_comp"), RADAR.col(radar, "dt"))
    out = Boxes(boxes.center.copy(), boxes.lwh.copy(), r.yaw, r.velocity, boxes.labels.copy(),
                None if boxes.scores is None else boxes.scores.copy(), boxes.classes)
    return out, r


def read_out_predictions(frames: list[Frame], preds: dict[str, Boxes]) -> tuple[dict[str, Boxes], ReadoutCount]:
    """Every frame's predictions read out from that frame's radar (frames without predictions are skipped)."""
    out, total = {}, ReadoutCount()
    for f in frames:
        if f.sample_token in preds:
            out[f.sample_token], r = read_out_boxes(preds[f.sample_token], f.radar)
            total = total + r.count()
    return out, total
