"""The metrics panel: per-frame TP/FP/FN, matched errors (ATE, AOE, AVE) and AP, every matched box's heading
and velocity error, per-stage latency, and the scene's mAP/NDS.

Per-frame numbers come from `lirafusion.eval.per_frame` and the scene's from `lirafusion.eval.evaluate`
(the devkit's protocol). A box's errors follow the devkit's definitions: heading error wrapped to [0, pi]
(a barrier's modulo pi), none for cones; velocity error the xy distance of the velocities, none for cones
and barriers or where the GT velocity is unknown. A frame's numbers are gathered once into typed rows (`FrameSummary`) that the
web viewer formats as markdown and the desktop window as plain text. Scene metrics need every
keyframe's detections, so they are computed once per (scene, settings) in the background and cached
for all tabs as Futures.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass

import numpy as np

from app.prediction import ModelSettings, Prediction
from lirafusion.data.frame import Boxes, Frame
from lirafusion.eval.breakdowns import breakdowns
from lirafusion.eval.config import DEFAULT_YAW_PERIOD, UNDEFINED_TP, YAW_PERIOD
from lirafusion.eval.detection_metrics import angle_diff
from lirafusion.eval.per_frame import per_frame_metrics as compute

log = logging.getLogger(__name__)


def _fmt(v: float, digits: int = 3) -> str:
    return "–" if v is None or math.isnan(v) else f"{v:.{digits}f}"


@dataclass(frozen=True)
class ClassRow:
    """One class's per-frame numbers (or the frame's, `name` "all", `ap` its mean AP)."""

    name: str
    tp: int
    fp: int
    fn: int
    ap: float  # NaN: no GT of the class in the frame
    ate: float  # m
    ave: float  # m/s
    aoe: float = float("nan")  # rad, mean heading error of the matches (NaN: none, or cones)


# A heading error above this is a box facing backwards (heading_errors.py splits errors the same way).
BACKWARDS_RAD = math.radians(150.0)
STILL_MPS = 0.2  # a predicted speed below this is "predicted still" (the BEV's velocity-arrow threshold)
MOVING_MPS = 1.0  # a GT speed above this is moving (lirafusion.eval.heading_errors.MOVING_SPEED_MPS)
PANEL_BOX_ROWS = 10  # matched boxes listed in the panel, worst heading first


@dataclass(frozen=True)
class BoxError:
    """One matched prediction's errors against its GT box (at the TP threshold, above the score threshold)."""

    pred_index: int  # row in the prediction's Boxes
    gt_index: int  # row in the frame's GT
    name: str
    score: float
    range_m: float  # the GT centre's xy distance from the LiDAR
    center_err_m: float
    yaw_err_rad: float  # NaN: undefined (cones)
    gt_speed_mps: float  # NaN: unknown
    pred_speed_mps: float
    velocity_err_mps: float  # NaN: undefined (cones, barriers) or GT velocity unknown

    @property
    def backwards(self) -> bool:
        return not math.isnan(self.yaw_err_rad) and self.yaw_err_rad > BACKWARDS_RAD

    def to_dict(self) -> dict:
        def f(x: float) -> float | None:
            return None if math.isnan(x) else round(float(x), 4)

        return {"pred_index": self.pred_index, "gt_index": self.gt_index, "class": self.name,
                "score": f(self.score), "range_m": f(self.range_m), "center_err_m": f(self.center_err_m),
                "yaw_err_rad": f(self.yaw_err_rad), "gt_speed_mps": f(self.gt_speed_mps),
                "pred_speed_mps": f(self.pred_speed_mps), "velocity_err_mps": f(self.velocity_err_mps)}


def box_errors(frame: Frame, preds: Boxes, pred_match: np.ndarray) -> tuple[BoxError, ...]:
    """Every matched prediction's errors; `pred_match` is `FrameMetrics.pred_match` (GT row per prediction,
    negative when unmatched). Headings and velocities are compared in the LiDAR frame: the global frame's
    differ from them by one rotation, which changes neither a heading difference nor a velocity distance."""
    p = np.flatnonzero(np.asarray(pred_match) >= 0)
    if not len(p):
        return ()
    g = np.asarray(pred_match)[p]
    gt = frame.gt.boxes
    names = [preds.classes[k] for k in preds.labels[p]]
    period = np.array([YAW_PERIOD.get(n, DEFAULT_YAW_PERIOD) for n in names])
    yaw = np.abs(angle_diff(gt.yaw[g], preds.yaw[p], period))
    dv = preds.velocity[p] - gt.velocity[g]
    vel = np.hypot(dv[:, 0], dv[:, 1])
    centre = np.hypot(*(preds.center[p, :2] - gt.center[g, :2]).T)
    rng = np.hypot(*gt.center[g, :2].T)
    gt_speed = np.hypot(*gt.velocity[g].T)
    pred_speed = np.hypot(*preds.velocity[p].T)
    scores = preds.scores[p] if preds.scores is not None else np.full(len(p), np.nan)
    out = []
    for i, name in enumerate(names):  # matched boxes: tens
        undefined = UNDEFINED_TP.get(name, frozenset())
        out.append(BoxError(
            int(p[i]), int(g[i]), name, float(scores[i]), float(rng[i]), float(centre[i]),
            float("nan") if "orient_err" in undefined else float(yaw[i]), float(gt_speed[i]), float(pred_speed[i]),
            float("nan") if "vel_err" in undefined else float(vel[i]),
        ))
    return tuple(out)


def _nanmean(values) -> float:
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=float)
    return float(v.mean()) if len(v) else float("nan")


def _per_class_mean(errors: Sequence[BoxError], value: Callable[[BoxError], float]) -> tuple[dict[str, float], float]:
    per: dict[str, list[float]] = {}
    for e in errors:
        per.setdefault(e.name, []).append(value(e))
    return {c: _nanmean(v) for c, v in per.items()}, _nanmean(value(e) for e in errors)


def orientation_errors(errors: Sequence[BoxError]) -> tuple[dict[str, float], float]:
    """AOE (rad) per class and over all matched boxes (box-weighted, as the frame's ATE / AVE)."""
    return _per_class_mean(errors, lambda e: e.yaw_err_rad)


def velocity_errors(errors: Sequence[BoxError]) -> tuple[dict[str, float], float]:
    """AVE (m/s) per class and over the matched boxes, without the ones the devkit leaves out (cones,
    barriers, unknown GT velocity), from the boxes the panel and the exported JSON list, in the LiDAR frame
    (`per_frame`'s is in global xy as the devkit's: the two differ by the ego's tilt, ~1e-3 m/s)."""
    return _per_class_mean(errors, lambda e: e.velocity_err_mps)


@dataclass(frozen=True)
class FrameTable:
    dist_th: float  # m, the matching threshold of TP/FP/FN
    score_threshold: float
    classes: tuple[ClassRow, ...]
    total: ClassRow


@dataclass(frozen=True)
class LatencyRow:
    stage: str
    ms: float


@dataclass(frozen=True)
class FrameSummary:
    """What the panel shows of one frame's prediction."""

    model_name: str
    settings_label: str
    table: FrameTable | None  # None: the metrics failed (`problem` says why)
    problem: str | None
    latency: tuple[LatencyRow, ...]
    total_ms: float
    lidar_points_in: int
    radar_points_in: int
    input_text: str = ""  # the prediction's own description (sweeps and points), when it has one
    boxes: tuple[BoxError, ...] = ()  # every matched box's errors

    @property
    def model_input(self) -> str:
        return self.input_text or f"model input: {self.lidar_points_in} LiDAR, {self.radar_points_in} radar points"


def per_frame_metrics(frame: Frame, pred: Prediction, score_threshold: float):
    """`lirafusion.eval.per_frame` metrics: TP/FP/FN at the threshold, AP over all scores."""
    return compute(frame, pred.boxes, score_threshold=score_threshold)


def frame_table(m, errors: Sequence[BoxError] | None = None) -> FrameTable:
    """The panel's rows; with the matched boxes' errors, AOE and the devkit's AVE (`velocity_errors`)."""
    nan = float("nan")
    if errors is None:
        aoe, aoe_all, ave, ave_all = {}, nan, {n: c.ave for n, c in m.classes.items()}, m.ave
    else:
        (aoe, aoe_all), (ave, ave_all) = orientation_errors(errors), velocity_errors(errors)
    rows = tuple(ClassRow(name, c.tp, c.fp, c.fn, c.ap, c.ate, ave.get(name, nan), aoe.get(name, nan))
                 for name, c in m.classes.items())
    return FrameTable(m.dist_th, m.score_threshold, rows,
                      ClassRow("all", m.tp, m.fp, m.fn, m.mean_ap, m.ate, ave_all, aoe_all))


def frame_summary(frame: Frame, pred: Prediction, score_threshold: float) -> FrameSummary:
    table, problem, errors = None, None, ()
    try:
        m = per_frame_metrics(frame, pred, score_threshold)
        errors = box_errors(frame, pred.boxes, m.pred_match)
        table = frame_table(m, errors)
    except Exception as e:  # a metric bug must not take the panel down
        log.exception("per-frame metrics failed for %s", frame.sample_token)
        problem = f"per-frame metrics failed: {type(e).__name__}: {e}"
    return FrameSummary(
        pred.model_name, pred.settings.label, table, problem,
        tuple(LatencyRow(stage, ms) for stage, ms in pred.timings), pred.timings.total,
        pred.lidar_points_in, pred.radar_points_in, pred.model_input, errors,
    )


def _deg(rad: float) -> str:
    return "–" if math.isnan(rad) else f"{math.degrees(rad):.0f}°"


def heading_velocity_summary(errors: Sequence[BoxError]) -> str:
    """One line: how many matched boxes face backwards, how many moving objects are predicted still."""
    if not errors:
        return "no matched boxes"
    oriented = [e for e in errors if not math.isnan(e.yaw_err_rad)]
    moving = [e for e in errors if not math.isnan(e.gt_speed_mps) and e.gt_speed_mps > MOVING_MPS
              and not math.isnan(e.velocity_err_mps)]
    still = sum(e.pred_speed_mps < STILL_MPS for e in moving)
    return (f"{sum(e.backwards for e in oriented)} of {len(oriented)} matched boxes face backwards "
            f"(heading error > {math.degrees(BACKWARDS_RAD):.0f}°); {still} of {len(moving)} moving "
            f"(GT > {MOVING_MPS:g} m/s) are predicted still (< {STILL_MPS:g} m/s)")


def box_errors_markdown(errors: Sequence[BoxError], rows: int = PANEL_BOX_ROWS) -> list[str]:
    """The matched boxes, worst heading first (cones, which have none, last), as markdown lines."""
    lines = [heading_velocity_summary(errors)]
    if not errors:
        return lines
    order = sorted(errors, key=lambda e: -1.0 if math.isnan(e.yaw_err_rad) else -e.yaw_err_rad)
    shown = order[:rows]
    lines += ["", "| box | at m | heading err | speed GT→pred m/s | vel err m/s |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {e.name} | {e.range_m:.0f} | {_deg(e.yaw_err_rad)} | {_fmt(e.gt_speed_mps, 1)}→{e.pred_speed_mps:.1f} "
              f"| {_fmt(e.velocity_err_mps, 2)} |" for e in shown]
    if len(order) > rows:
        lines.append(f"\n{len(order) - rows} more matched boxes (all in the exported JSON)")
    return lines


def summary_markdown(s: FrameSummary) -> str:
    """The web viewer's panel: head line, the per-class table, the latency table, the model input."""
    lines = [f"**{s.model_name}** · {s.settings_label}", ""]
    if s.table is None:
        lines.append(s.problem or "")
    else:
        t = s.table
        lines += [f"at {t.dist_th:g} m, score ≥ {t.score_threshold:.2f}:", "",
                  "| class | TP | FP | FN | AP | ATE m | AOE rad | AVE m/s |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {c.name} | {c.tp} | {c.fp} | {c.fn} | {_fmt(c.ap)} | {_fmt(c.ate, 2)} | {_fmt(c.aoe, 2)} "
                  f"| {_fmt(c.ave, 2)} |" for c in t.classes]
        a = t.total
        lines.append(f"| **all** | **{a.tp}** | **{a.fp}** | **{a.fn}** | **{_fmt(a.ap)}** | {_fmt(a.ate, 2)} "
                     f"| {_fmt(a.aoe, 2)} | {_fmt(a.ave, 2)} |")
        lines += ["", *box_errors_markdown(s.boxes)]
    lines += ["", "| stage | ms |", "|---|---:|", *(f"| {r.stage} | {r.ms:.1f} |" for r in s.latency),
              f"| **total** | **{s.total_ms:.1f}** |", "", s.model_input]
    return "\n".join(lines)


def summary_text(s: FrameSummary) -> str:
    """The desktop window's panel: the same rows as plain text lines."""
    lines = [s.model_name, s.settings_label, ""]
    if s.table is None:
        lines.append(s.problem or "")
    else:
        t = s.table
        lines.append(f"at {t.dist_th:g} m, score >= {t.score_threshold:.2f}: TP {t.total.tp}  FP {t.total.fp}  FN {t.total.fn}")
        for c in t.classes:
            ap = "" if math.isnan(c.ap) else f" AP {c.ap:.3f}"
            lines.append(f"  {c.name:<12} TP {c.tp:<3} FP {c.fp:<4} FN {c.fn:<3}{ap}")
        lines.append(f"frame AP {_fmt(t.total.ap)}  ATE {_fmt(t.total.ate, 2)} m  AOE {_fmt(t.total.aoe, 2)} rad  "
                     f"AVE {_fmt(t.total.ave, 2)} m/s")
        lines.append(heading_velocity_summary(s.boxes))
    lines.append("")
    lines += [f"{r.stage}: {r.ms:.1f}" for r in s.latency]
    lines += [f"total: {s.total_ms:.1f}", s.model_input]
    return "\n".join(lines)


def frame_metrics_dict(frame: Frame, pred: Prediction, score_threshold: float) -> dict:
    """JSON-able per-frame metrics and latency (the headless render writes it beside the PNGs), with the
    orientation error (AOE, rad) per class and overall and every matched box's errors."""
    m = per_frame_metrics(frame, pred, score_threshold)
    d = m.to_dict()
    for k in ("pred_match", "gt_matched", "gt_evaluated"):  # per-box arrays: the matched boxes below say it
        d.pop(k, None)
    d.update(frame_errors_dict(frame, pred.boxes, m.pred_match))
    for name, aoe in d.pop("aoe_by_class").items():
        d["classes"][name]["aoe"] = aoe
    for name, ave in d.pop("ave_by_class").items():
        d["classes"][name]["ave"] = ave
    return {
        "sample_token": frame.sample_token, "scene": frame.scene_name, "model": pred.model_name,
        "settings": pred.settings.label, "score_threshold": score_threshold,
        "num_predictions": len(pred.boxes), "num_gt": len(frame.gt),
        "lidar_points_in": pred.lidar_points_in, "radar_points_in": pred.radar_points_in,
        "timings_ms": pred.timings.to_dict(), "metrics": d,
    }


def frame_errors_dict(frame: Frame, preds: Boxes, pred_match: np.ndarray) -> dict:
    """`aoe` (rad) and `ave` (m/s, the devkit's: `velocity_errors`) over the matched boxes, each `_by_class`
    too, and `boxes` (every matched box's errors)."""
    errors = box_errors(frame, preds, pred_match)
    (aoe_by, aoe), (ave_by, ave) = orientation_errors(errors), velocity_errors(errors)

    def f(x: float) -> float | None:
        return None if math.isnan(x) else float(x)

    return {"aoe": f(aoe), "aoe_by_class": {c: f(v) for c, v in aoe_by.items()},
            "ave": f(ave), "ave_by_class": {c: f(v) for c, v in ave_by.items()},
            "boxes": [e.to_dict() for e in errors]}


@dataclass(frozen=True)
class SceneMetrics:
    mean_ap: float
    nds: float
    num_samples: int
    table: str
    # mAP per distance band (`lirafusion.eval.breakdowns.DISTANCE_BANDS`: 0-20, 20-30, 30-50 m), NaN where a
    # band holds no GT; () where not computed. The bands skip the classes absent from them.
    distance_map: tuple[tuple[str, float], ...] = ()
    # `mean_ap` and `nds` follow the devkit: a class absent from the scene counts as AP 0 (and TP errors 1), so
    # with k of n classes present mAP is at most k / n. `mean_ap_present` averages the present classes only,
    # the bands' policy.
    classes_present: tuple[str, ...] = ()
    num_classes: int = 0
    mean_ap_present: float = float("nan")

    @property
    def ceiling(self) -> float:
        """The highest `mean_ap` this scene allows (every present class at AP 1)."""
        return len(self.classes_present) / self.num_classes if self.num_classes else float("nan")


def normalisation_note(m: SceneMetrics | None = None) -> str:
    """How the scene's numbers are normalised, in one footnote (the metrics panel's and the ablation's)."""
    ceiling = ""
    if m is not None and m.num_classes:
        ceiling = (f" This scene has {len(m.classes_present)} of {m.num_classes} classes, so mAP is at most "
                   f"{m.ceiling:.2f}.")
    return ("mAP / NDS: the devkit's policy, a class absent from the scene counts as AP 0 (and TP errors 1)." + ceiling
            + " mAP by distance band and \"mAP present\" average the classes present (in the band) only.")


class SceneMetricsCache:
    """mAP / NDS per (scene, settings, model), computed once in a background thread and shared by every tab.

    `model` None is the model the toggles load for the settings; another value names other weights of the
    settings' variant (a training seed's checkpoint, `app.seed_spread`). A failed evaluation is not kept: the
    next request tries again. Each running evaluation's progress is kept, and every requester of it hears it.
    """

    def __init__(self):
        self._futures: dict[tuple, Future] = {}
        self._progress: dict[tuple, tuple[int, int]] = {}
        self._listeners: dict[tuple, list[Callable[[int, int], None]]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _key(scene: str, settings: ModelSettings, model: Hashable) -> tuple:
        return scene, settings.canonical(), model

    def get(self, scene: str, settings: ModelSettings, model: Hashable = None) -> Future | None:
        """The evaluation's Future (running or done), or None when nobody asked for it yet."""
        with self._lock:
            return self._futures.get(self._key(scene, settings, model))

    def progress(self, scene: str, settings: ModelSettings, model: Hashable = None) -> tuple[int, int] | None:
        """(frames done, frames) of a running evaluation; None when none runs."""
        with self._lock:
            return self._progress.get(self._key(scene, settings, model))

    def evaluate(
        self,
        scene: str,
        settings: ModelSettings,
        tokens: Sequence[str],
        load_frame: Callable[[str], Frame],
        predict: Callable[[str], Prediction],
        on_progress: Callable[[int, int], None],
        model: Hashable = None,
    ) -> Future:
        """The Future of the scene's metrics: the known one, else a new evaluation in the background.
        `on_progress` hears the evaluation's progress from now on, whoever started it."""
        key = self._key(scene, settings, model)
        with self._lock:
            fut = self._futures.get(key)
            if fut is not None:
                if not fut.done():
                    self._listeners.setdefault(key, []).append(on_progress)
                return fut
            fut = self._futures[key] = Future()
            self._listeners[key] = [on_progress]
        fut.set_running_or_notify_cancel()

        def progress(i: int, n: int) -> None:
            with self._lock:
                self._progress[key] = (i, n)
                listeners = list(self._listeners.get(key, ()))
            for fn in listeners:  # outside the lock: they take their tabs' locks
                try:
                    fn(i, n)
                except Exception:  # one listener's failure must not stop the evaluation
                    log.exception("scene metrics progress listener failed")

        def run():
            try:
                result = _evaluate(tokens, load_frame, predict, progress)
            except Exception as e:
                if isinstance(e, CancelledError):  # its requester moved on (the live ablation left the scene)
                    log.debug("scene metrics for %s (%s) cancelled", scene, settings.label)
                else:
                    log.exception("scene metrics failed for %s", scene)
                with self._lock:
                    self._futures.pop(key, None)
                    self._progress.pop(key, None)
                    self._listeners.pop(key, None)
                fut.set_exception(e)
            else:
                with self._lock:
                    self._progress.pop(key, None)
                    self._listeners.pop(key, None)
                fut.set_result(result)

        threading.Thread(target=run, name=f"scene-metrics-{scene}", daemon=True).start()
        return fut


def _evaluate(tokens, load_frame, predict, on_progress) -> SceneMetrics:
    frames, preds = [], {}
    for i, t in enumerate(tokens):
        frames.append(load_frame(t))
        preds[t] = predict(t).boxes
        on_progress(i + 1, len(tokens))
    b = breakdowns(frames, preds)  # its overall metrics are `evaluate`'s (the devkit's protocol)
    m = b.overall
    log.info("evaluated %d samples: mAP %.4f NDS %.4f", m.num_samples, m.mean_ap, m.nd_score)
    present = tuple(c for c in m.label_aps if m.num_gt.get(c, 0) > 0)
    aps = m.mean_dist_aps
    return SceneMetrics(float(m.mean_ap), float(m.nd_score), int(m.num_samples), m.table(),
                        tuple((band, float(d.mean_ap)) for band, d in b.by_distance.items()),
                        present, len(m.label_aps), _nanmean(aps[c] for c in present))


def scene_metrics_markdown(result: Future | None, scene: str, settings: ModelSettings) -> str:
    if result is None:
        return f"scene {scene}: press *scene mAP/NDS* to evaluate all keyframes ({settings.label})"
    if not result.done():
        return f"scene {scene}: evaluating all keyframes ({settings.label}) …"
    err = result.exception()
    if err is not None:
        return f"scene metrics failed: {type(err).__name__}: {err}"
    m: SceneMetrics = result.result()
    bands = ", ".join(f"{b} {_fmt(v)}" for b, v in m.distance_map)
    return (f"**scene {scene}** ({settings.label}): mAP **{_fmt(m.mean_ap)}**, NDS **{_fmt(m.nds)}** "
            f"over {m.num_samples} keyframes (nuScenes detection_cvpr_2019 protocol); mAP present "
            f"{_fmt(m.mean_ap_present)}" + (f"; by distance {bands}" if bands else "")
            + f"  \n*{normalisation_note(m)}*")
