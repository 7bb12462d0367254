"""Where velocity error comes from: the evaluation's own true positives (matched at the TP threshold in
the filtered EvalSet), their GT and predicted velocities in the global frame, and counterfactual
prediction velocities to re-score with `compute_metrics` (benchmarks/velocity_errors.py prints them).

AVE is the mean |v_pred - v_gt| (xy, global, m/s) over the matches at 2 m, weighted along the recall
curve as the devkit does; barriers and cones have none. docs/design.md §1 (velocity in the head's code)
and §6 "Motion as the sensors record it".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lirafusion.eval.config import DetectionConfig
from lirafusion.eval.detection_metrics import match
from lirafusion.eval.eval_set import EvalSet
from lirafusion.model.radar_velocity import doppler_readout

STILL_MPS = 0.5  # GT slower than this counts as still (the simulator's parked objects have 0)
MOVING_MPS = 1.0  # GT faster than this counts as moving (for speed ratios and directions)
SPEED_BANDS_MPS = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, np.inf))
RANGE_BANDS_M = ((0.0, 20.0), (20.0, 30.0), (30.0, 50.0))


@dataclass
class VelocityPairs:
    """The TP pairs (prediction, GT) at the TP threshold whose GT velocity is known, global frame."""

    pred_row: np.ndarray  # (K,) row into es.pred
    gt_row: np.ndarray  # (K,) row into es.gt
    label: np.ndarray  # (K,) CLASSES index
    gt_v: np.ndarray  # (K, 2) m/s
    pred_v: np.ndarray  # (K, 2) m/s, as evaluated
    ego_v: np.ndarray  # (K, 2) m/s, the ego's global velocity at the keyframe
    ego_dist: np.ndarray  # (K,) m, GT centre from the ego
    pred_lidar: np.ndarray  # (K, 2) the prediction in its LiDAR frame (R^T v), read as if it were global
    pred_wrong_rot: np.ndarray  # (K, 2) the LiDAR-frame prediction rotated by R^T instead of R
    gt_yaw: np.ndarray  # (K,) global heading, rad
    pred_yaw: np.ndarray  # (K,)

    @property
    def gt_speed(self) -> np.ndarray:
        return np.hypot(self.gt_v[:, 0], self.gt_v[:, 1])

    @property
    def pred_speed(self) -> np.ndarray:
        return np.hypot(self.pred_v[:, 0], self.pred_v[:, 1])

    @property
    def error(self) -> np.ndarray:
        return np.hypot(*(self.pred_v - self.gt_v).T)

    @property
    def heading_error(self) -> np.ndarray:
        """|predicted - GT heading| on the circle, in [0, pi] (the devkit's AOE for a 2 pi period)."""
        return np.abs((self.pred_yaw - self.gt_yaw + np.pi) % (2 * np.pi) - np.pi)

    @property
    def velocity_heading_cosine(self) -> np.ndarray:
        """cos of the angle between the predicted velocity and the predicted heading (0 where the speed is 0)."""
        ps = self.pred_speed
        dot = self.pred_v[:, 0] * np.cos(self.pred_yaw) + self.pred_v[:, 1] * np.sin(self.pred_yaw)
        return np.divide(dot, ps, out=np.zeros(len(ps)), where=ps > 0)

    @property
    def cosine(self) -> np.ndarray:
        """cos of the angle between GT and predicted velocity (0 where either is zero)."""
        den = self.gt_speed * self.pred_speed
        return np.divide((self.gt_v * self.pred_v).sum(1), den, out=np.zeros(len(den)), where=den > 0)

    def _gt_dir(self) -> np.ndarray:
        s = self.gt_speed[:, None]
        return np.divide(self.gt_v, s, out=np.zeros_like(self.gt_v), where=s > 0)

    @property
    def err_along(self) -> np.ndarray:
        """(pred - GT) along the GT direction (negative: too slow)."""
        return ((self.pred_v - self.gt_v) * self._gt_dir()).sum(1)

    @property
    def err_across(self) -> np.ndarray:
        u = self._gt_dir()
        d = self.pred_v - self.gt_v
        return d[:, 1] * u[:, 0] - d[:, 0] * u[:, 1]


def match_tp_pairs(es: EvalSet, config: DetectionConfig, ego_velocity: np.ndarray) -> VelocityPairs:
    """The evaluation's matches at `config.dist_th_tp` with finite GT velocity; `ego_velocity` (S, 2) is the
    global ego velocity of each of the set's samples."""
    if not es.filtered:
        es = es.filter(config)
    matched = match(es, config).matched[config.tp_index]
    p = np.flatnonzero(matched >= 0)
    g = matched[p]
    gt_v = es.gt.velocity[g]
    ok = np.isfinite(gt_v).all(1)
    p, g, gt_v = p[ok], g[ok], gt_v[ok]
    pred_v = es.pred.velocity[p]
    rot = es.samples.lidar_to_global[es.pred.sample[p], :2, :2]  # (K, 2, 2): the xy block of LiDAR -> global
    rot_t = np.swapaxes(rot, 1, 2)
    lidar_v = np.einsum("kij,kj->ki", rot_t, pred_v)
    d = es.gt.translation[g, :2] - es.samples.ego_translation[es.gt.sample[g], :2]
    return VelocityPairs(
        p, g, es.gt.label[g], gt_v, pred_v, np.asarray(ego_velocity, np.float64)[es.pred.sample[p]],
        np.hypot(d[:, 0], d[:, 1]), lidar_v, np.einsum("kij,kj->ki", rot_t, lidar_v), es.gt.yaw[g], es.pred.yaw[p],
    )


def counterfactual_velocities(es: EvalSet, pairs: VelocityPairs, still_mps: float = STILL_MPS) -> dict[str, np.ndarray]:
    """{name: (P, 2) velocities for es.pred}: the matched rows replaced, every other row as predicted (only
    matched rows enter AVE)."""
    base = es.pred.velocity
    still = pairs.gt_speed < still_mps
    ps, gs = pairs.pred_speed[:, None], pairs.gt_speed[:, None]
    pred_dir = np.divide(pairs.pred_v, ps, out=np.zeros_like(pairs.pred_v), where=ps > 0)
    gt_dir = np.divide(pairs.gt_v, gs, out=np.zeros_like(pairs.gt_v), where=gs > 0)

    def with_rows(v: np.ndarray) -> np.ndarray:
        out = base.copy()
        out[pairs.pred_row] = v
        return out

    zero = np.zeros_like(pairs.pred_v)
    return {
        "as predicted": base.copy(),
        "zero everywhere": np.zeros_like(base),
        "GT on still, 0 on moving": with_rows(np.where(still[:, None], pairs.gt_v, zero)),
        "GT on still, as predicted on moving": with_rows(np.where(still[:, None], pairs.gt_v, pairs.pred_v)),
        "as predicted on still, GT on moving": with_rows(np.where(still[:, None], pairs.pred_v, pairs.gt_v)),
        "GT speed along the predicted direction": with_rows(np.where(still[:, None], pairs.pred_v, gs * pred_dir)),
        "predicted speed along the GT direction": with_rows(np.where(still[:, None], pairs.pred_v, ps * gt_dir)),
    }


def doppler_velocity(center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray, velocity: np.ndarray,
                     radar_xy: np.ndarray, radar_v: np.ndarray, radar_dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the radar alone says about each box's speed (LiDAR frame): the library's read-out
    (`lirafusion.model.radar_velocity.doppler_readout`, its constants and method there). Returns the
    (N, 2) velocities and an (N,) bool of the boxes the radar decided."""
    r = doppler_readout(center, lwh, yaw, velocity, radar_xy, radar_v, radar_dt)
    return r.velocity, r.decided
