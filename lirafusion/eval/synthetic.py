"""Random GT and detector-like predictions in the global frame, for the metric tests and the benchmark.

Built to reach the protocol's corner cases: boxes beyond the class ranges, GT with no points,
unknown (NaN) GT velocity, missing attributes, tied scores, duplicate GT positions (tied
distances), duplicate detections, false positives, classes with no GT, optional bike racks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.eval.bike_racks import RackTable
from lirafusion.eval.config import ATTRIBUTE_INDEX, ATTRIBUTES, CLASS_ATTRIBUTES, NO_ATTRIBUTE
from lirafusion.eval.eval_set import BoxTable, GroundTruthSet, PredictionSet, SampleInfo, default_attributes
from lirafusion.geometry import matrix_to_quaternion, quaternion_to_matrix, rotz, yaw_to_quaternion

# Typical nuScenes sizes (w, l, h) per class, m; only their rough scale matters here.
TYPICAL_SIZE: dict[str, tuple[float, float, float]] = {
    "car": (1.9, 4.6, 1.7), "truck": (2.5, 6.5, 2.8), "construction_vehicle": (2.8, 6.4, 3.2),
    "bus": (2.9, 11.0, 3.5), "trailer": (2.9, 12.0, 3.9), "barrier": (2.5, 0.5, 1.0),
    "motorcycle": (0.8, 2.1, 1.5), "bicycle": (0.6, 1.7, 1.3), "pedestrian": (0.7, 0.7, 1.8),
    "traffic_cone": (0.4, 0.4, 1.1),
}


@dataclass(frozen=True)
class ScenarioSpec:
    n_samples: int = 20
    gt_per_sample: int = 30
    fp_per_sample: int = 20
    max_range: float = 60.0  # m; beyond every class range, so the range filter has work
    detect_prob: float = 0.8
    duplicate_prob: float = 0.15  # a second detection of the same object
    centre_noise: float = 0.6  # m, std of the predicted centre error
    score_levels: int = 0  # >0: scores quantized to this many levels (ties)
    absent_classes: tuple[str, ...] = ("construction_vehicle",)  # never in the GT (their predictions stay)
    racks_per_sample: int = 0
    seed: int = 0


def _rotations(yaw: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """Quaternions of a heading plus a small tilt about x (so yaw extraction sees a non-upright box)."""
    rz = quaternion_to_matrix(yaw_to_quaternion(yaw))
    c, s = np.cos(tilt), np.sin(tilt)
    rx = np.zeros((len(yaw), 3, 3))
    rx[:, 0, 0] = 1
    rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = c, -s, s, c
    return matrix_to_quaternion(rz @ rx)


def make_scenario(spec: ScenarioSpec = ScenarioSpec()) -> tuple[GroundTruthSet, PredictionSet]:
    rng = np.random.default_rng(spec.seed)
    s_n = spec.n_samples
    tokens = tuple(f"{rng.integers(1 << 62):016x}{i:016x}" for i in range(s_n))
    ego = np.column_stack([rng.uniform(-1e3, 1e3, s_n), rng.uniform(-1e3, 1e3, s_n), np.zeros(s_n)])
    l2g = np.tile(np.eye(4), (s_n, 1, 1))
    for i in range(s_n):
        l2g[i, :3, :3] = rotz(rng.uniform(-np.pi, np.pi))
        l2g[i, :3, 3] = ego[i] + [0.9, 0.0, 1.8]
    present = [c for c in CLASSES if c not in spec.absent_classes]

    n = s_n * spec.gt_per_sample
    sample = np.repeat(np.arange(s_n), spec.gt_per_sample)
    label = np.array([CLASS_INDEX[c] for c in rng.choice(present, n)], dtype=np.int64)
    r, phi = spec.max_range * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(-np.pi, np.pi, n)
    xyz = ego[sample] + np.column_stack([r * np.cos(phi), r * np.sin(phi), rng.normal(1.0, 0.3, n)])
    dup = rng.uniform(size=n) < 0.03  # copies of the previous GT of the sample: tied distances
    dup[np.r_[True, sample[1:] != sample[:-1]]] = False
    xyz[dup] = xyz[np.flatnonzero(dup) - 1]
    label[dup] = label[np.flatnonzero(dup) - 1]
    base = np.array([TYPICAL_SIZE[CLASSES[k]] for k in label])
    size = base * rng.uniform(0.8, 1.2, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    rot = _rotations(yaw, rng.normal(0, 0.02, n))
    speed = np.where(rng.uniform(size=n) < 0.5, 0.0, rng.uniform(0, 12, n))
    vel = np.column_stack([speed * np.cos(yaw), speed * np.sin(yaw)])
    vel[rng.uniform(size=n) < 0.1] = np.nan  # a track's only annotation: velocity unknown
    attr = np.full(n, NO_ATTRIBUTE)
    for k, name in enumerate(CLASSES):
        opts = CLASS_ATTRIBUTES[name]
        sel = label == k
        if opts and sel.any():
            attr[sel] = [ATTRIBUTE_INDEX[a] for a in rng.choice(opts, sel.sum())]
    attr[rng.uniform(size=n) < 0.03] = NO_ATTRIBUTE  # ~0.4 % of real annotations lack one
    num_pts = rng.integers(0, 50, n)
    num_pts[rng.uniform(size=n) < 0.1] = 0
    gt = BoxTable(sample, xyz, size, rot, vel, label, attr, np.full(n, -1.0), num_pts)

    # Detections: noisy copies of detected objects, some twice, plus false positives anywhere.
    det = np.flatnonzero(rng.uniform(size=n) < spec.detect_prob)
    det = np.concatenate([det, det[rng.uniform(size=len(det)) < spec.duplicate_prob]])
    m = len(det)
    p_xyz = xyz[det] + rng.normal(0, spec.centre_noise, (m, 3)) * np.array([1, 1, 0.3])
    p_size = size[det] * rng.uniform(0.85, 1.15, (m, 3))
    p_yaw = yaw[det] + rng.normal(0, 0.3, m) + np.where(rng.uniform(size=m) < 0.1, np.pi, 0)
    p_vel = np.nan_to_num(vel[det]) + rng.normal(0, 0.8, (m, 2))
    p_label = label[det].copy()
    flip = rng.uniform(size=m) < 0.05
    p_label[flip] = rng.integers(0, len(CLASSES), flip.sum())
    p_score = np.clip(rng.beta(4, 2, m), 1e-3, 1.0)

    f = s_n * spec.fp_per_sample
    f_sample = np.repeat(np.arange(s_n), spec.fp_per_sample)
    fr, fphi = spec.max_range * np.sqrt(rng.uniform(0, 1, f)), rng.uniform(-np.pi, np.pi, f)
    f_label = rng.integers(0, len(CLASSES), f)
    f_xyz = ego[f_sample] + np.column_stack([fr * np.cos(fphi), fr * np.sin(fphi), np.ones(f)])
    f_size = np.array([TYPICAL_SIZE[CLASSES[k]] for k in f_label]) * rng.uniform(0.8, 1.2, (f, 3))
    f_yaw = rng.uniform(-np.pi, np.pi, f)
    f_vel = rng.normal(0, 2, (f, 2))
    f_score = np.clip(rng.beta(2, 4, f), 1e-3, 1.0)

    p_sample = np.concatenate([sample[det], f_sample])
    scores = np.concatenate([p_score, f_score])
    if spec.score_levels:
        scores = np.ceil(scores * spec.score_levels) / spec.score_levels
    labels = np.concatenate([p_label, f_label])
    velocity = np.concatenate([p_vel, f_vel])
    attrs = default_attributes(labels, velocity)
    wrong = (rng.uniform(size=len(labels)) < 0.2) & (attrs != NO_ATTRIBUTE)
    attrs[wrong] = (attrs[wrong] + 1) % len(ATTRIBUTES)
    order = np.lexsort((rng.uniform(size=len(p_sample)), p_sample))  # grouped by sample, shuffled within
    pred = BoxTable(
        p_sample[order], np.concatenate([p_xyz, f_xyz])[order], np.concatenate([p_size, f_size])[order],
        yaw_to_quaternion(np.concatenate([p_yaw, f_yaw]))[order], velocity[order], labels[order], attrs[order],
        scores[order], np.full(len(order), -1),
    )

    racks = RackTable.empty()
    if spec.racks_per_sample:
        k = s_n * spec.racks_per_sample
        # Racks around some bikes' centres, so the filter removes real boxes.
        bikes = np.flatnonzero(np.isin(label, [CLASS_INDEX["bicycle"], CLASS_INDEX["motorcycle"]]))
        pick = rng.choice(bikes, min(k, len(bikes)), replace=False) if len(bikes) else np.zeros(0, np.int64)
        racks = RackTable(
            sample[pick], xyz[pick] + rng.normal(0, 0.3, (len(pick), 3)),
            np.column_stack([rng.uniform(1, 3, len(pick)), rng.uniform(3, 8, len(pick)), rng.uniform(1, 2, len(pick))]),
            yaw_to_quaternion(rng.uniform(-np.pi, np.pi, len(pick))),
        )
    samples = SampleInfo(tokens, ego, l2g, np.arange(s_n) % 3 == 0, tuple(f"scene-{i // 5:04d}" for i in range(s_n)))
    return GroundTruthSet(samples, gt, racks), PredictionSet(tokens, pred)

