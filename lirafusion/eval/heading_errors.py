"""Where orientation error comes from: per matched pair heading errors over [0, pi], split by motion
and range, and a check that annotated headings follow the direction of motion.

A detector that cannot tell an object's front from its back puts its heading errors near 0 and
near pi (mAOE ~ pi/2 on average); a random heading spreads them flat; a bug in the box convention
shows up as a peak elsewhere (pi/2 for swapped axes). docs/design.md §6 "Front and back".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lirafusion.data.frame import Boxes, Frame

MATCH_DISTANCE_M = 2.0  # the nuScenes TP threshold the orientation error is reported at
MOVING_SPEED_MPS = 1.0  # a GT speed above this counts as moving here (well above velocity noise)
RANGE_BANDS_M = ((0.0, 20.0), (20.0, 30.0), (30.0, 50.0))  # the distance breakdown's bands
N_BINS = 18  # 10 degree bins over [0, pi]


@dataclass
class HeadingPairs:
    """Matched (GT, prediction) pairs of one class over a split."""

    error: np.ndarray  # (K,) |heading difference| wrapped to [0, pi]
    gt_speed: np.ndarray  # (K,) m/s, NaN where unknown
    gt_range: np.ndarray  # (K,) m, from the LiDAR
    score: np.ndarray  # (K,)

    def subset(self, mask: np.ndarray) -> "HeadingPairs":
        return HeadingPairs(self.error[mask], self.gt_speed[mask], self.gt_range[mask], self.score[mask])

    def histogram(self, bins: int = N_BINS) -> np.ndarray:
        return np.histogram(self.error, bins=bins, range=(0.0, np.pi))[0]

    def summary(self) -> dict[str, float]:
        """Pair count, mean error, and the shares near 0 (< 30 deg), near pi (> 150 deg) and between."""
        n = len(self.error)
        if n == 0:
            return {"pairs": 0, "mean_rad": float("nan"), "near_0": float("nan"), "near_pi": float("nan"),
                    "between": float("nan")}
        near0 = float(np.mean(self.error < np.radians(30)))
        nearpi = float(np.mean(self.error > np.radians(150)))
        return {"pairs": n, "mean_rad": float(self.error.mean()), "near_0": near0, "near_pi": nearpi,
                "between": 1.0 - near0 - nearpi}


def wrapped_abs_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| on the circle, in [0, pi]."""
    d = (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi
    return np.abs(d)


def greedy_matches(gt: Boxes, preds: Boxes | None, class_name: str, distance_m: float = MATCH_DISTANCE_M,
                   min_score: float = 0.0) -> list[tuple[int, int]]:
    """(GT index, prediction index) pairs of one frame and class: greedy by descending score, each
    prediction (scoring at least `min_score`) taking the nearest unmatched GT centre within `distance_m`
    (xy), the nuScenes matching rule."""
    if preds is None or not len(preds) or not len(gt):
        return []
    g_sel = np.flatnonzero(np.array(gt.label_names(), dtype=object) == class_name)
    p_sel = np.flatnonzero((np.array(preds.label_names(), dtype=object) == class_name) & (preds.scores >= min_score))
    if not len(g_sel) or not len(p_sel):
        return []
    p_sel = p_sel[np.argsort(-preds.scores[p_sel], kind="stable")]
    d = np.linalg.norm(preds.center[p_sel, None, :2] - gt.center[None, g_sel, :2], axis=2)
    taken = np.zeros(len(g_sel), bool)
    pairs = []
    for i, pi in enumerate(p_sel):
        cand = np.where(taken, np.inf, d[i])
        j = int(np.argmin(cand))
        if cand[j] < distance_m:
            taken[j] = True
            pairs.append((int(g_sel[j]), int(pi)))
    return pairs


def match_pairs(frames: list[Frame], preds: dict[str, Boxes], class_name: str,
                distance_m: float = MATCH_DISTANCE_M) -> HeadingPairs:
    """Every frame's `greedy_matches` of one class, with their heading errors."""
    err, speed, rng, score = [], [], [], []
    for f in frames:
        gt, p = f.gt.boxes, preds.get(f.sample_token)
        for g, pi in greedy_matches(gt, p, class_name, distance_m):
            err.append(wrapped_abs_diff(p.yaw[pi], gt.yaw[g]))
            speed.append(float(np.hypot(*gt.velocity[g])))
            rng.append(float(np.hypot(*gt.center[g, :2])))
            score.append(float(p.scores[pi]))
    return HeadingPairs(np.array(err, np.float64), np.array(speed, np.float64), np.array(rng, np.float64),
                        np.array(score, np.float64))


def motion_heading_offsets(frames: list[Frame], class_name: str, min_speed: float = MOVING_SPEED_MPS) -> np.ndarray:
    """For GT boxes moving faster than `min_speed`: |yaw - direction of the annotated velocity| in [0, pi].
    Forward-driving agents give ~0 (a few degrees from finite-difference velocities on curves)."""
    out = []
    for f in frames:
        gt = f.gt.boxes
        if not len(gt):
            continue
        sel = np.array(gt.label_names(), dtype=object) == class_name
        v = gt.velocity
        sp = np.hypot(v[:, 0], v[:, 1])
        sel &= np.isfinite(sp) & (sp > min_speed)
        out.append(wrapped_abs_diff(gt.yaw[sel], np.arctan2(v[sel, 1], v[sel, 0])))
    return np.concatenate(out) if out else np.zeros(0)
