"""The metrics panel: per-frame TP/FP/FN, matched errors and AP, per-stage latency, and the scene's mAP/NDS.

Per-frame numbers come from `lirafusion.eval.per_frame` and the scene's from `lirafusion.eval.evaluate`
(the devkit's protocol). A frame's numbers are gathered once into typed rows (`FrameSummary`) that the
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

from app.prediction import ModelSettings, Prediction
from lirafusion.data.frame import Frame
from lirafusion.eval.breakdowns import breakdowns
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

    @property
    def model_input(self) -> str:
        return self.input_text or f"model input: {self.lidar_points_in} LiDAR, {self.radar_points_in} radar points"


def per_frame_metrics(frame: Frame, pred: Prediction, score_threshold: float):
    """`lirafusion.eval.per_frame` metrics: TP/FP/FN at the threshold, AP over all scores."""
    return compute(frame, pred.boxes, score_threshold=score_threshold)


def frame_table(m) -> FrameTable:
    rows = tuple(ClassRow(name, c.tp, c.fp, c.fn, c.ap, c.ate, c.ave) for name, c in m.classes.items())
    return FrameTable(m.dist_th, m.score_threshold, rows, ClassRow("all", m.tp, m.fp, m.fn, m.mean_ap, m.ate, m.ave))


def frame_summary(frame: Frame, pred: Prediction, score_threshold: float) -> FrameSummary:
    table, problem = None, None
    try:
        table = frame_table(per_frame_metrics(frame, pred, score_threshold))
    except Exception as e:  # a metric bug must not take the panel down
        log.exception("per-frame metrics failed for %s", frame.sample_token)
        problem = f"per-frame metrics failed: {type(e).__name__}: {e}"
    return FrameSummary(
        pred.model_name, pred.settings.label, table, problem,
        tuple(LatencyRow(stage, ms) for stage, ms in pred.timings), pred.timings.total,
        pred.lidar_points_in, pred.radar_points_in, pred.model_input,
    )


def summary_markdown(s: FrameSummary) -> str:
    """The web viewer's panel: head line, the per-class table, the latency table, the model input."""
    lines = [f"**{s.model_name}** · {s.settings_label}", ""]
    if s.table is None:
        lines.append(s.problem or "")
    else:
        t = s.table
        lines += [f"at {t.dist_th:g} m, score ≥ {t.score_threshold:.2f}:", "",
                  "| class | TP | FP | FN | AP | ATE m | AVE m/s |", "|---|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {c.name} | {c.tp} | {c.fp} | {c.fn} | {_fmt(c.ap)} | {_fmt(c.ate, 2)} | {_fmt(c.ave, 2)} |"
                  for c in t.classes]
        a = t.total
        lines.append(f"| **all** | **{a.tp}** | **{a.fp}** | **{a.fn}** | **{_fmt(a.ap)}** | {_fmt(a.ate, 2)} | {_fmt(a.ave, 2)} |")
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
        lines.append(f"frame AP {_fmt(t.total.ap)}")
    lines.append("")
    lines += [f"{r.stage}: {r.ms:.1f}" for r in s.latency]
    lines += [f"total: {s.total_ms:.1f}", s.model_input]
    return "\n".join(lines)


def frame_metrics_dict(frame: Frame, pred: Prediction, score_threshold: float) -> dict:
    """JSON-able per-frame metrics and latency (the headless render writes it beside the PNGs)."""
    d = per_frame_metrics(frame, pred, score_threshold).to_dict()
    for k in ("pred_match", "gt_matched", "gt_evaluated"):  # per-box arrays: not a report's business
        d.pop(k, None)
    return {
        "sample_token": frame.sample_token, "scene": frame.scene_name, "model": pred.model_name,
        "settings": pred.settings.label, "score_threshold": score_threshold,
        "num_predictions": len(pred.boxes), "num_gt": len(frame.gt),
        "lidar_points_in": pred.lidar_points_in, "radar_points_in": pred.radar_points_in,
        "timings_ms": pred.timings.to_dict(), "metrics": d,
    }


@dataclass(frozen=True)
class SceneMetrics:
    mean_ap: float
    nds: float
    num_samples: int
    table: str
    # mAP per distance band (`lirafusion.eval.breakdowns.DISTANCE_BANDS`: 0-20, 20-30, 30-50 m), NaN where a
    # band holds no GT; () where not computed.
    distance_map: tuple[tuple[str, float], ...] = ()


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
    return SceneMetrics(float(m.mean_ap), float(m.nd_score), int(m.num_samples), m.table(),
                        tuple((band, float(d.mean_ap)) for band, d in b.by_distance.items()))


def scene_metrics_markdown(result: Future | None, scene: str, settings: ModelSettings) -> str:
    if result is None:
        return f"scene {scene}: press *scene mAP/NDS* to evaluate all keyframes ({settings.label})"
    if not result.done():
        return f"scene {scene}: evaluating all keyframes ({settings.label}) …"
    err = result.exception()
    if err is not None:
        return f"scene metrics failed: {type(err).__name__}: {err}"
    m: SceneMetrics = result.result()
    return (f"**scene {scene}** ({settings.label}): mAP **{_fmt(m.mean_ap)}**, NDS **{_fmt(m.nds)}** "
            f"over {m.num_samples} keyframes (nuScenes detection_cvpr_2019 protocol)")
