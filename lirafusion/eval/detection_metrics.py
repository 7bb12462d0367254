"""nuScenes detection metrics (mAP, TP errors, NDS) on an EvalSet, number for number the devkit's.

`accumulate` gives the devkit's `DetectionMetricData` for every (class, threshold) at once as
arrays (`MetricCurves`); `calc_ap` / `calc_tp` are the devkit's formulas on them;
`compute_metrics` assembles `DetectionMetrics` (its `to_dict()` has the keys of the devkit's
metrics_summary.json). The floating-point steps that decide a number (cumulative sums,
`np.interp` on the same arrays, `np.mean` over the same slices) are the devkit's own, so AP comes
out identical and TP errors agree to rounding.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.frame import Boxes, Frame
from lirafusion.eval.bike_racks import RackBoxes
from lirafusion.eval.config import (
    DEFAULT_YAW_PERIOD, NO_ATTRIBUTE, TP_METRICS, TP_SHORT_NAMES, UNDEFINED_TP, YAW_PERIOD, DetectionConfig,
    EmptyClassPolicy,
)
from lirafusion.eval.eval_set import BoxTable, EvalSet, GroundTruthSet, PredictionSet, build_eval_set
from lirafusion.eval.matching import candidate_pairs, greedy_match, score_order, xy_distance

log = logging.getLogger(__name__)

# data_classes.DetectionMetricData.nelem: curves are sampled at 101 recall points, 0 % to 100 %.
N_RECALL_POINTS = 101
RECALL_GRID = np.linspace(0, 1, N_RECALL_POINTS)


def cummean(x: np.ndarray) -> np.ndarray:
    """The devkit's NaN-aware running mean: ones where every value is NaN, NaNs skipped otherwise."""
    nan = np.isnan(x)
    if nan.all():
        return np.ones(len(x))
    sums = np.cumsum(np.where(nan, 0.0, x))  # np.nancumsum's own steps, without its overhead
    counts = np.cumsum(~nan)
    return np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)


def angle_diff(x: np.ndarray, y: np.ndarray, period: float | np.ndarray) -> np.ndarray:
    """Signed smallest difference from y to x modulo `period`, in (-pi, pi] (the devkit's angle_diff)."""
    diff = (x - y + period / 2) % period - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


# Yaw period per CLASSES label.
_YAW_PERIOD_BY_LABEL = np.array([YAW_PERIOD.get(c, DEFAULT_YAW_PERIOD) for c in CLASSES])


def match_errors(gt: BoxTable, pred: BoxTable, g: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(5, K) raw TP errors of matched pairs (GT rows g, prediction rows p), rows in TP_METRICS order
    (algo.accumulate's match_data)."""
    trans = xy_distance(pred.translation[p], gt.translation[g])
    vel = xy_distance(pred.velocity[p], gt.velocity[g])  # NaN where the GT velocity is unknown
    sa, sr = gt.size[g], pred.size[p]
    inter = np.minimum(sa, sr)
    inter = inter[:, 0] * inter[:, 1] * inter[:, 2]
    va = sa[:, 0] * sa[:, 1] * sa[:, 2]
    vr = sr[:, 0] * sr[:, 1] * sr[:, 2]
    scale = 1 - inter / (va + vr - inter)
    orient = np.abs(angle_diff(gt.yaw[g], pred.yaw[p], _YAW_PERIOD_BY_LABEL[pred.label[p]]))
    ga = gt.attribute[g]
    attr = np.where(ga == NO_ATTRIBUTE, np.nan, 1 - (ga == pred.attribute[p]).astype(float))
    return np.stack([trans, scale, orient, vel, attr])


@dataclass
class MetricCurves:
    """The devkit's DetectionMetricData for every (class, threshold): arrays over the 101 recall points.

    Classes with no GT or no match hold the devkit's `no_predictions()` curves (precision and
    confidence 0, errors 1).
    """

    classes: tuple[str, ...]
    dist_ths: tuple[float, ...]
    precision: np.ndarray  # (C, T, 101)
    confidence: np.ndarray  # (C, T, 101)
    tp_errors: np.ndarray  # (C, T, 5, 101), TP_METRICS order
    num_gt: np.ndarray  # (C,)
    num_pred: np.ndarray  # (C,)
    num_tp: np.ndarray  # (C, T) matches over all scores
    recall: np.ndarray = field(default_factory=lambda: RECALL_GRID.copy())

    def max_recall_ind(self, c: int, t: int) -> int:
        """Index of the last non-zero confidence (the highest recall reached), 0 when none."""
        nz = np.flatnonzero(self.confidence[c, t])
        return int(nz[-1]) if len(nz) else 0


@dataclass
class Matching:
    """The greedy matching of a filtered EvalSet at every threshold."""

    order: np.ndarray  # (P,) prediction rows in walk order (descending score)
    matched: np.ndarray  # (T, P) GT row matched by each prediction at each threshold, -1 none


def match(es: EvalSet, config: DetectionConfig) -> Matching:
    """Greedy centre-distance matching of a filtered EvalSet, per sample and class, at every threshold."""
    gt, pred = es.gt, es.pred
    order = score_order(pred.score)
    rank = np.empty(len(pred), dtype=np.int64)
    rank[order] = np.arange(len(pred))
    n_labels = len(CLASSES)
    pairs = candidate_pairs(
        gt.sample * n_labels + gt.label, gt.translation, pred.sample * n_labels + pred.label, pred.translation,
        max(config.dist_ths),
    )
    return Matching(order, greedy_match(pairs, rank, config.dist_ths, len(pred), len(gt)))


def accumulate(
    es: EvalSet, config: DetectionConfig, matching: Matching | None = None, tp_curves: bool = True
) -> MetricCurves:
    """Match and accumulate every class at every threshold (algo.accumulate, all at once).

    `matching`: this (filtered) set's `match(es, config)` when the caller already has it.
    `tp_curves=False` skips the TP error curves (left at 1) when only AP is wanted.
    """
    if not es.filtered:
        es = es.filter(config)
    gt, pred = es.gt, es.pred
    classes, ths = config.classes, config.dist_ths
    n_c, n_t = len(classes), len(ths)
    precision = np.zeros((n_c, n_t, N_RECALL_POINTS))
    confidence = np.zeros((n_c, n_t, N_RECALL_POINTS))
    tp_err = np.ones((n_c, n_t, len(TP_METRICS), N_RECALL_POINTS))
    num_tp = np.zeros((n_c, n_t), dtype=np.int64)

    if matching is None:
        matching = match(es, config)
    order, matched = matching.order, matching.matched
    ordered_labels = pred.label[order]
    label_ids = np.array([CLASS_INDEX[c] for c in classes], dtype=np.int64)
    num_gt = np.bincount(gt.label, minlength=len(CLASS_INDEX))[label_ids]
    num_pred = np.bincount(pred.label, minlength=len(CLASS_INDEX))[label_ids]
    # TP errors of every match at each threshold, computed once for all classes; column_of[t][row]
    # finds a prediction row's column.
    errors, column_of = [], []
    for ti in range(n_t if tp_curves else 0):
        hit = np.flatnonzero(matched[ti] >= 0)
        errors.append(match_errors(gt, pred, matched[ti, hit], hit))
        col = np.full(len(pred), -1, dtype=np.int64)
        col[hit] = np.arange(len(hit))
        column_of.append(col)

    for ci in range(n_c):
        npos = int(num_gt[ci])
        if npos == 0:
            continue  # the devkit's no_predictions()
        rows = order[ordered_labels == label_ids[ci]]  # this class's predictions in walk order
        conf = pred.score[rows]
        is_tp = matched[:, rows] >= 0  # (T, n)
        num_tp[ci] = is_tp.sum(axis=1)
        tp_all = np.cumsum(is_tp, axis=1).astype(float)
        fp_all = np.cumsum(~is_tp, axis=1).astype(float)
        for ti in np.flatnonzero(num_tp[ci]):  # no match at a threshold: the devkit's no_predictions()
            tp, fp = tp_all[ti], fp_all[ti]
            rec = tp / float(npos)
            precision[ci, ti] = np.interp(RECALL_GRID, rec, tp / (fp + tp), right=0)
            conf_i = np.interp(RECALL_GRID, rec, conf, right=0)
            confidence[ci, ti] = conf_i
            if not tp_curves:
                continue
            hit = is_tp[ti]
            err = errors[ti][:, column_of[ti][rows[hit]]]
            match_conf_rev = conf[hit][::-1]
            conf_rev = conf_i[::-1]
            for k in range(len(TP_METRICS)):
                tp_err[ci, ti, k] = np.interp(conf_rev, match_conf_rev, cummean(err[k])[::-1])[::-1]
    return MetricCurves(classes, ths, precision, confidence, tp_err, num_gt, num_pred, num_tp)


def calc_ap(precision: np.ndarray, min_recall: float, min_precision: float) -> float:
    """algo.calc_ap: mean precision above the min-recall bin, less min_precision, renormalized."""
    prec = np.copy(precision)[round(100 * min_recall) + 1:]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_ap_all(precision: np.ndarray, min_recall: float, min_precision: float) -> np.ndarray:
    """calc_ap over the last axis of (..., 101) precision curves at once (the same steps per curve)."""
    prec = precision[..., round(100 * min_recall) + 1:] - min_precision
    prec = np.where(prec < 0, 0.0, prec)
    return np.mean(prec, axis=-1) / (1.0 - min_precision)


def calc_tp(error_curve: np.ndarray, max_recall_ind: int, min_recall: float) -> float:
    """algo.calc_tp: mean error from above min recall up to the highest recall reached; 1 if never reached."""
    first = round(100 * min_recall) + 1
    if max_recall_ind < first:
        return 1.0
    return float(np.mean(error_curve[first: max_recall_ind + 1]))


def _json_float(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


@dataclass
class DetectionMetrics:
    """What the devkit's DetectionMetrics holds, as plain data. NaN: undefined (cone orientation,
    barrier velocity, ...) or, with EmptyClassPolicy.SKIP, a class with no GT."""

    config: DetectionConfig
    label_aps: dict[str, dict[float, float]]  # class -> threshold -> AP
    label_tp_errors: dict[str, dict[str, float]]  # class -> TP metric -> error
    num_gt: dict[str, int]
    num_pred: dict[str, int]
    num_samples: int
    eval_time: float = 0.0

    @property
    def mean_dist_aps(self) -> dict[str, float]:
        return {c: float(np.mean(list(d.values()))) for c, d in self.label_aps.items()}

    def _counted(self) -> list[str]:
        if self.config.empty_classes is EmptyClassPolicy.SKIP:
            return [c for c in self.label_aps if self.num_gt[c] > 0]
        return list(self.label_aps)

    @property
    def mean_ap(self) -> float:
        counted = self._counted()
        if not counted:
            return float("nan")
        per_class = self.mean_dist_aps
        return float(np.mean([per_class[c] for c in counted]))

    @property
    def tp_errors(self) -> dict[str, float]:
        counted = self._counted()
        out = {}
        for metric in TP_METRICS:
            vals = np.array([self.label_tp_errors[c][metric] for c in counted], dtype=float)
            out[metric] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
        return out

    @property
    def tp_scores(self) -> dict[str, float]:
        return {m: max(0.0, 1.0 - e) if not math.isnan(e) else float("nan") for m, e in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        scores = self.tp_scores
        total = float(self.config.mean_ap_weight * self.mean_ap + np.sum(list(scores.values())))
        return total / float(self.config.mean_ap_weight + len(scores))

    def to_dict(self) -> dict:
        """JSON-able, with the devkit's metrics_summary.json keys (NaN written as null), plus `classes`: the
        classes scored, those mAP and NDS average over (all ten, or a model's subset)."""
        return {
            "classes": list(self.config.classes),
            "label_aps": {c: {str(t): _json_float(v) for t, v in d.items()} for c, d in self.label_aps.items()},
            "mean_dist_aps": {c: _json_float(v) for c, v in self.mean_dist_aps.items()},
            "mean_ap": _json_float(self.mean_ap),
            "label_tp_errors": {c: {m: _json_float(v) for m, v in d.items()} for c, d in self.label_tp_errors.items()},
            "tp_errors": {m: _json_float(v) for m, v in self.tp_errors.items()},
            "tp_scores": {m: _json_float(v) for m, v in self.tp_scores.items()},
            "nd_score": _json_float(self.nd_score),
            "eval_time": self.eval_time,
            "num_gt": dict(self.num_gt),
            "num_pred": dict(self.num_pred),
            "num_samples": self.num_samples,
            "cfg": self.config.to_devkit() | {"empty_classes": self.config.empty_classes.value},
        }

    def table(self) -> str:
        """The devkit's printed summary: headline numbers, then AP and TP errors per class."""
        lines = [f"mAP: {self.mean_ap:.4f}"]
        if len(self.config.classes) < len(CLASSES):  # a model's subset: say so before its numbers are read as the devkit's
            lines.insert(0, f"Scored over {len(self.config.classes)} of {len(CLASSES)} classes: {', '.join(self.config.classes)}")
        lines += [f"{TP_SHORT_NAMES[m]}: {v:.4f}" for m, v in self.tp_errors.items()]
        lines += [f"NDS: {self.nd_score:.4f}", f"Eval time: {self.eval_time:.2f}s", "", "Per-class results:"]
        lines.append(f"{'Object Class':<20}\t{'AP':<6}\t{'ATE':<6}\t{'ASE':<6}\t{'AOE':<6}\t{'AVE':<6}\t{'AAE':<6}\t#GT")
        aps = self.mean_dist_aps
        for c in self.label_aps:
            e = self.label_tp_errors[c]
            vals = "\t".join(f"{e[m]:<6.3f}" for m in TP_METRICS)
            lines.append(f"{c:<20}\t{aps[c]:<6.3f}\t{vals}\t{self.num_gt[c]}")
        return "\n".join(lines)


def compute_metrics(es: EvalSet, config: DetectionConfig) -> DetectionMetrics:
    """DetectionEval.evaluate on an EvalSet (filtered here if it is not yet)."""
    start = time.perf_counter()
    if not es.filtered:
        es = es.filter(config)
    metrics = metrics_from_curves(accumulate(es, config), config, len(es.samples))
    metrics.eval_time = time.perf_counter() - start
    return metrics


def metrics_from_curves(curves: MetricCurves, config: DetectionConfig, num_samples: int) -> DetectionMetrics:
    """APs per class and threshold, TP errors per class at dist_th_tp (DetectionEval.evaluate step 2)."""
    skip = config.empty_classes is EmptyClassPolicy.SKIP
    label_aps: dict[str, dict[float, float]] = {}
    label_tp: dict[str, dict[str, float]] = {}
    ti_tp = config.tp_index
    aps = calc_ap_all(curves.precision, config.min_recall, config.min_precision)
    for ci, name in enumerate(config.classes):
        empty = skip and curves.num_gt[ci] == 0
        label_aps[name] = {th: float("nan") if empty else float(aps[ci, ti]) for ti, th in enumerate(config.dist_ths)}
        last = curves.max_recall_ind(ci, ti_tp)
        label_tp[name] = {
            m: float("nan") if empty or m in UNDEFINED_TP.get(name, ())
            else calc_tp(curves.tp_errors[ci, ti_tp, k], last, config.min_recall)
            for k, m in enumerate(TP_METRICS)
        }
    return DetectionMetrics(
        config, label_aps, label_tp,
        {c: int(n) for c, n in zip(config.classes, curves.num_gt)},
        {c: int(n) for c, n in zip(config.classes, curves.num_pred)},
        num_samples,
    )


def evaluate(
    frames_or_gt: Sequence[Frame] | GroundTruthSet | EvalSet,
    predictions: Mapping[str, Boxes] | PredictionSet | None = None,
    config: DetectionConfig | None = None,
    racks: Mapping[str, RackBoxes] | None = None,
) -> DetectionMetrics:
    """nuScenes detection metrics.

    `frames_or_gt`: Frames (GT boxes in the LiDAR frame with their poses), a GroundTruthSet, or a
    ready EvalSet (then `predictions` is None). `predictions`: LiDAR-frame Boxes with scores per
    sample token (every sample present), or a global-frame PredictionSet (e.g. a results file).
    `racks`: bicycle racks per sample token, when the data has them (see bike_racks).
    """
    config = config or DetectionConfig.cvpr_2019()
    if isinstance(frames_or_gt, EvalSet):
        if predictions is not None:
            raise ValueError("evaluate: an EvalSet already holds its predictions; pass predictions=None")
        es = frames_or_gt
    else:
        if predictions is None:
            raise ValueError("evaluate: predictions are required with frames or a GroundTruthSet")
        es = build_eval_set(frames_or_gt, predictions, config, racks)
    metrics = compute_metrics(es, config)
    log.info("evaluated %d samples: mAP %.4f NDS %.4f", metrics.num_samples, metrics.mean_ap, metrics.nd_score)
    return metrics
