"""Metrics of one frame, for the app: TP/FP/FN per class at the TP threshold, matched errors, frame AP.

The same protocol as the split-level metrics (global frame, class ranges, GT without points
dropped, greedy matching by score), run on one sample; classes absent from the frame are left
out of its mean AP. Indices refer to the caller's own rows (the frame's GT, the predicted Boxes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lirafusion.classes import CLASS_INDEX
from lirafusion.data.frame import Boxes, Frame
from lirafusion.eval.bike_racks import RackBoxes
from lirafusion.eval.config import UNDEFINED_TP, DetectionConfig, EmptyClassPolicy
from lirafusion.eval.detection_metrics import accumulate, calc_ap_all, match, match_errors
from lirafusion.eval.eval_set import EvalSet, GroundTruthSet, PredictionSet

# Labels without a velocity error (the devkit's barriers and cones): their matches count in ATE, not AVE.
_NO_VELOCITY = np.array(["vel_err" in UNDEFINED_TP.get(c, ()) for c in sorted(CLASS_INDEX, key=CLASS_INDEX.get)])

# Row indices in FrameMetrics.pred_match: unmatched, and not evaluated (outside the class range,
# or a class outside the config).
UNMATCHED = -1
NOT_EVALUATED = -2


def _nan_to_none(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


@dataclass
class ClassFrameMetrics:
    tp: int
    fp: int
    fn: int
    ap: float  # mean over the thresholds; NaN when the frame has no GT of the class
    ate: float  # m, mean centre error of the matches; NaN without matches
    ave: float  # m/s, mean velocity error of the matches with known GT velocity; NaN without (always for
    # barriers and cones, which have no velocity error in the devkit)

    def to_dict(self) -> dict:
        return {"tp": self.tp, "fp": self.fp, "fn": self.fn, "ap": _nan_to_none(self.ap),
                "ate": _nan_to_none(self.ate), "ave": _nan_to_none(self.ave)}


@dataclass
class FrameMetrics:
    sample_token: str
    dist_th: float  # m, the matching threshold of tp/fp/fn/ate/ave
    score_threshold: float  # predictions below it are ignored in tp/fp/fn/ate/ave (not in AP)
    classes: dict[str, ClassFrameMetrics]  # the classes with GT or predictions in the frame
    tp: int
    fp: int
    fn: int
    mean_ap: float  # over the classes with GT in the frame; NaN if none
    ate: float
    ave: float
    pred_match: np.ndarray  # (P,) GT row each prediction matched, UNMATCHED, or NOT_EVALUATED
    gt_matched: np.ndarray  # (G,) bool
    gt_evaluated: np.ndarray  # (G,) bool: inside the class range and with at least one point

    def to_dict(self) -> dict:
        return {
            "sample_token": self.sample_token, "dist_th": self.dist_th, "score_threshold": self.score_threshold,
            "classes": {c: m.to_dict() for c, m in self.classes.items()},
            "tp": self.tp, "fp": self.fp, "fn": self.fn, "mean_ap": _nan_to_none(self.mean_ap),
            "ate": _nan_to_none(self.ate), "ave": _nan_to_none(self.ave),
            "pred_match": self.pred_match.tolist(), "gt_matched": self.gt_matched.tolist(),
            "gt_evaluated": self.gt_evaluated.tolist(),
        }


def _mean(x: np.ndarray) -> float:
    x = x[~np.isnan(x)]
    return float(x.mean()) if len(x) else float("nan")


def _mean_per_label(x: np.ndarray, label: np.ndarray, n_labels: int) -> np.ndarray:
    """(n_labels,) mean of the non-NaN x per label; NaN where a label has none."""
    ok = ~np.isnan(x)
    total = np.bincount(label[ok], weights=x[ok], minlength=n_labels)
    count = np.bincount(label[ok], minlength=n_labels)
    return np.divide(total, count, out=np.full(n_labels, np.nan), where=count > 0)


def per_frame_metrics(
    frame: Frame,
    preds: Boxes,
    config: DetectionConfig | None = None,
    score_threshold: float = 0.0,
    racks: RackBoxes | None = None,
) -> FrameMetrics:
    """Metrics of one frame: `frame` carries the GT (LiDAR frame) and poses, `preds` are LiDAR-frame Boxes with scores."""
    config = (config or DetectionConfig.cvpr_2019()).with_empty_classes(EmptyClassPolicy.SKIP)
    tok = frame.sample_token
    gt_set = GroundTruthSet.from_frames([frame], {tok: racks} if racks is not None else None)
    pred_set = PredictionSet.from_lidar_boxes({tok: preds}, {tok: frame.lidar_to_global})
    raw = EvalSet.build(gt_set, pred_set, config)
    gk, pk = raw.keep_mask(raw.gt, config, True), raw.keep_mask(raw.pred, config, False)
    es = EvalSet(raw.samples, raw.gt.select(gk), raw.pred.select(pk), raw.racks, filtered=True)
    gt_rows, pred_rows = np.flatnonzero(gk), np.flatnonzero(pk)

    matching = match(es, config)
    curves = accumulate(es, config, matching, tp_curves=False)
    ti = config.tp_index
    m = matching.matched[ti]  # (P_eval,) into es.gt rows
    above = es.pred.score >= score_threshold
    hit = (m >= 0) & above
    errors = match_errors(es.gt, es.pred, m[hit], np.flatnonzero(hit))
    hit_label = es.pred.label[hit]
    trans_err, vel_err = errors[0], np.where(_NO_VELOCITY[hit_label], np.nan, errors[3])

    n_labels = len(CLASS_INDEX)
    gt_count = np.bincount(es.gt.label, minlength=n_labels)
    pred_count = np.bincount(es.pred.label[above], minlength=n_labels)
    tp_count = np.bincount(hit_label, minlength=n_labels)
    ate = _mean_per_label(trans_err, hit_label, n_labels)
    ave = _mean_per_label(vel_err, hit_label, n_labels)  # NaN GT velocity: left out
    class_aps = np.mean(calc_ap_all(curves.precision, config.min_recall, config.min_precision), axis=1)
    classes: dict[str, ClassFrameMetrics] = {}
    aps = []
    for ci, name in enumerate(config.classes):
        k = CLASS_INDEX[name]
        n_gt, n_pred, tp = int(gt_count[k]), int(pred_count[k]), int(tp_count[k])
        if not n_gt and not n_pred:
            continue
        ap = float(class_aps[ci]) if n_gt else float("nan")
        if n_gt:
            aps.append(ap)
        classes[name] = ClassFrameMetrics(tp, n_pred - tp, n_gt - tp, ap, float(ate[k]), float(ave[k]))

    pred_match = np.full(len(preds), NOT_EVALUATED, dtype=np.int64)
    pred_match[pred_rows] = np.where(hit, gt_rows[np.maximum(m, 0)], UNMATCHED)
    gt_matched = np.zeros(len(frame.gt), dtype=bool)
    gt_matched[gt_rows[m[hit]]] = True
    tp = int(hit.sum())
    return FrameMetrics(
        tok, config.dist_th_tp, score_threshold, classes, tp, int(above.sum()) - tp, len(es.gt) - tp,
        float(np.mean(aps)) if aps else float("nan"), _mean(trans_err), _mean(vel_err),
        pred_match, gt_matched, gk,
    )
