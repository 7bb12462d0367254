"""The live ablation, GUI-free: for a tab's current scene, every selectable zoo variant's scene mAP / NDS (with
radar on and off where the variant reads radar) computed in the background as the user browses, beside the
paper's published numbers, plus its table and bar chart. Variants without weights (not trained yet) have no
row: the table names them below it (`AppContext.ablation_settings`, docs/design.md §4 "The app").

Every model run goes through the one `InferenceWorker` at `Priority.ABLATION` (a user's toggle preempts
it mid-forward), and the evaluations are `SceneMetricsCache` entries, so the *scene mAP/NDS* button and
other tabs share them. Settings are evaluated one after the other (the tab's own first), so the table
fills in row by row. The ablation's frames are not cached (a 40-frame scene under 11 settings would
evict what the tabs show), except the tab's current frame, whose other settings are also computed first
(`Priority.SPECULATE`): a toggle after a few idle seconds is a cache hit.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass

import cv2
import numpy as np

from app.evaluation_chain import EvaluationChain
from app.inference import InferenceKey, InferenceWorker, Priority
from app.metrics_panel import SceneMetrics, SceneMetricsCache, normalisation_note
from app.prediction import ModelSettings
from lirafusion.data.frame import Frame
from lirafusion.paper_tables import TABLE_II, TABLE_VII, TABLE_VIII, PaperTable
from lirafusion.zoo.variants import VARIANTS, Variant

log = logging.getLogger(__name__)

# On this many usable cores or fewer the live ablation starts off: its model runs share the cores with the
# tab's own (a toggle preempts it only at the next layer), and every new tab or scene would start them.
LIVE_MIN_CPUS = 3


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def live_by_default(cpus: int | None = None) -> bool:
    """Whether a new tab's live ablation starts running: only with LIVE_MIN_CPUS cores or more."""
    return (usable_cpus() if cpus is None else cpus) >= LIVE_MIN_CPUS


def ablation_settings(variants: Sequence[Variant] = VARIANTS) -> tuple[ModelSettings, ...]:
    """The variants in the zoo's order (the paper's ablation rows, per head, then its baselines), each with
    radar on then off (a LiDAR-only one once: it reads no radar)."""
    out: list[ModelSettings] = []
    for v in variants:
        for radar in (True, False):
            s = ModelSettings.of_variant(v, radar).canonical()
            if s not in out:
                out.append(s)
    return tuple(out)


ABLATION_SETTINGS = ablation_settings()  # the six committed CenterHead variants'

# Which published row each variant is (radar on): Tables VII and VIII, the paper's fusion and gate
# ablations (TransHead; the CenterHead rows are set beside them too), and Table II's CenterPoint-7. The
# channel-constant full models have none (the paper's full model is channel-specific), nor do the
# baselines whose rows `lirafusion.paper_tables` does not quote (FUTR3D-LR, EZFusion-LR*).
_ABLATION_ROWS: dict[str, tuple[PaperTable, str]] = {
    "lo": (TABLE_VII, "FUTR3D-LO"),
    "early": (TABLE_VII, "LiRaFusion-early"),
    "middle_cs": (TABLE_VIII, "LiRaFusion-middle (channel-specific)"),
    "middle_cc": (TABLE_VIII, "LiRaFusion-middle (channel-constant)"),
    "full_cs": (TABLE_VII, "LiRaFusion"),
}
PAPER_ROWS: dict[str, tuple[PaperTable, str]] = {
    **_ABLATION_ROWS,
    **{f"trans_{name}": row for name, row in _ABLATION_ROWS.items()},
    "centerpoint_7": (TABLE_II, "CenterPoint-7"),
}


@dataclass(frozen=True)
class PaperNumbers:
    table: str  # "VII"
    method: str
    mean_ap: float  # fractions, as ours (the paper prints %)
    nds: float


def paper_numbers(settings: ModelSettings) -> PaperNumbers | None:
    """The published mAP / NDS of this setting's variant (radar on only; the paper has no radar-off runs)."""
    s = settings.canonical()
    if s.fusion.uses_radar and not s.radar:
        return None
    entry = PAPER_ROWS.get(s.variant.name)
    if entry is None:
        return None
    table, method = entry
    v = table.row(method).values
    return PaperNumbers(table.number, method, v["mAP"] / 100.0, v["NDS"] / 100.0)


def row_label(settings: ModelSettings) -> str:
    """The row's name in the table and the "show this variant" dropdown: `full_cs, radar on`, `lo`."""
    s = settings.canonical()
    if not s.fusion.uses_radar:
        return s.variant.name
    return f"{s.variant.name}, radar {'on' if s.radar else 'off'}"


def settings_of_label(label: str, settings: Sequence[ModelSettings] = ABLATION_SETTINGS) -> ModelSettings:
    for s in settings:
        if row_label(s) == label:
            return s
    raise ValueError(f"no ablation row {label!r}")


class RowState:
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class AblationRow:
    settings: ModelSettings
    state: str  # RowState
    metrics: SceneMetrics | None
    error: str | None
    paper: PaperNumbers | None
    frames_done: int = 0

    @property
    def label(self) -> str:
        return row_label(self.settings)


@dataclass(frozen=True)
class AblationStatus:
    scene: str | None
    rows: tuple[AblationRow, ...]
    frames_done: int  # model runs finished, over every row
    frames_total: int
    running: bool
    paused: bool = False  # live updating off, the finished rows kept

    @property
    def fraction(self) -> float:
        return self.frames_done / self.frames_total if self.frames_total else 0.0


def _fmt(v: float | None, digits: int = 3) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


_HEAD_NAMES = {"center": "CenterHead", "trans": "TransHead"}
RADAR_OFF_MARK = "†"  # marks a radar-off row of a model trained with radar in every frame
RADAR_OFF_MARK_ASCII = "*"  # the chart's (OpenCV's font has ASCII only)


def short_label(settings: ModelSettings, ascii_only: bool = False) -> str:
    """A row's name in the narrow tables and the chart: `full_cs +r`, `full_cs −r`, `lo`."""
    s = settings.canonical()
    if not s.fusion.uses_radar:
        return s.variant.name
    off = "-r" if ascii_only else "−r"
    return f"{s.variant.name} {'+r' if s.radar else off}"


def _trained_with_radar_dropout(settings: ModelSettings) -> bool:
    return "--radar-dropout" in settings.variant.train_args


def _row_name(r: AblationRow, ascii_only: bool = False) -> str:
    s = r.settings
    marked = s.fusion.uses_radar and not s.radar and not _trained_with_radar_dropout(s)
    mark = (RADAR_OFF_MARK_ASCII if ascii_only else RADAR_OFF_MARK) if marked else ""
    return f"{short_label(s, ascii_only)}{mark}"


def ablation_markdown(status: AblationStatus, untrained: Sequence[str] = (), preset: str = "") -> str:
    """The panel's tables, narrow enough for the control panel at 1280 px: ours beside the paper's per setting,
    then ours by distance band; then footnotes (normalisation, what the paper's rows are, radar-off rows) and
    the variants left out because they have no weights."""
    skipped = (f"\n\nNot trained, so not in the table: {', '.join(untrained)} (the model panel gives the command "
               "that trains each).") if untrained else ""
    if status.scene is None:
        cores = "" if live_by_default() else (
            f" It starts off on this machine ({usable_cpus()} cores): its model runs would share them with your "
            "toggles.")
        return ("live ablation: off. Tick *run ablation toggles live* to evaluate every trained variant on this "
                "scene in the background (results are kept when you untick it)." + cores + skipped)
    done = sum(r.metrics is not None for r in status.rows)
    live = not status.paused
    state = ("" if live else f" · live updating off, {done} of {len(status.rows)} rows kept (cached); tick to go on")
    lines = [f"**scene {status.scene}**: {status.frames_done}/{status.frames_total} detections{state}", "",
             "| setting | mAP | NDS | paper mAP | paper NDS |", "|---|---:|---:|---:|---:|"]
    for r in status.rows:
        m = r.metrics
        if m is not None:
            ours = [_fmt(m.mean_ap), _fmt(m.nds)]
        else:
            note = {RowState.RUNNING: f"{r.frames_done} fr…", RowState.FAILED: "failed"}.get(
                r.state, "…" if live else "paused")
            ours = [note, ""]
        paper = [_fmt(r.paper.mean_ap), _fmt(r.paper.nds)] if r.paper is not None else ["–", "–"]
        lines.append("| " + " | ".join([_row_name(r), *ours, *paper]) + " |")
    if not status.rows:
        lines.append("| no variant with weights | | | | |")
    bands = next((tuple(b for b, _ in r.metrics.distance_map) for r in status.rows if r.metrics and r.metrics.distance_map), ())
    if bands:
        lines += ["", "| setting | mAP present | " + " | ".join(bands) + " |", "|---|" + "---:|" * (len(bands) + 1)]
        for r in status.rows:
            if r.metrics is None:
                continue
            dist = dict(r.metrics.distance_map)
            lines.append("| " + " | ".join([_row_name(r), _fmt(r.metrics.mean_ap_present),
                                            *(_fmt(dist.get(b)) for b in bands)]) + " |")
    first = next((r.metrics for r in status.rows if r.metrics is not None), None)
    lines += ["", f"*{normalisation_note(first)}*"]
    tables = sorted({r.paper.table for r in status.rows if r.paper is not None}, key=_ROMAN.index)
    heads = sorted({_HEAD_NAMES.get(r.settings.head.value, r.settings.head.value) for r in status.rows})
    if tables:
        heads_quoted = sorted({_TABLE_HEADS[t] for t in tables})
        lines += ["", f"*Paper rows: Table{'s' if len(tables) > 1 else ''} {', '.join(tables)}: the paper's "
                      f"{' / '.join(heads_quoted)} models, full size, trained and evaluated on real nuScenes (val), "
                      "radar on. Our rows: the app's "
                      f"{' / '.join(heads)} models{f' ({preset} preset)' if preset else ''} on this scene's "
                      f"{status.frames_total // max(len(status.rows), 1)} keyframes (the simulator's data unless "
                      "`--dataroot` names real nuScenes). Other data, head and size: compare the order of the rows, "
                      "not the values.*"]
    if any(RADAR_OFF_MARK in _row_name(r) for r in status.rows):
        lines += ["", f"*{RADAR_OFF_MARK} radar off on a model trained with radar in every frame (no radar "
                      "dropout): its fusion has never seen a frame without radar, so empty radar features pull it "
                      "off what it learned, and it can score below `lo`, which was trained on LiDAR alone. "
                      "`full_cs_radar_dropout` (the report's sensor-failure table) is the model trained for a lost radar.*"]
    return "\n".join(lines) + skipped


_ROMAN = ("I", "II", "III", "IV", "V", "VI", "VII", "VIII", "IX")
_TABLE_HEADS = {table.number: table.head for table, _ in PAPER_ROWS.values()}


# ----- bar chart -----

CHART_WIDTH_PX = 560
CHART_ROW_PX = 22  # one row per setting: an mAP bar over an NDS bar
CHART_COLORS = {"mAP": (0, 114, 178), "NDS": (230, 159, 0)}  # RGB, Okabe-Ito blue and orange
_TEXT = (20, 20, 20)
_GRID = (225, 225, 225)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def nice_max(v: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k at or above v (an axis end); 1 for nothing to show."""
    if not v or v <= 0 or math.isnan(v):
        return 1.0
    k = math.floor(math.log10(v))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * 10 ** k >= v - 1e-12:
            return m * 10 ** k
    return 10.0 ** (k + 1)


def _axis(img: np.ndarray, x0: int, x1: int, y_top: int, y_bottom: int, vmax: float, title: str) -> None:
    """Vertical grid lines at 0, 1/4 .. vmax between x0 and x1, their values below, a title above."""
    for f in (0.0, 0.25, 0.5, 0.75, 1.0):
        x = round(x0 + f * (x1 - x0))
        cv2.line(img, (x, y_top), (x, y_bottom), _GRID, 1)
        text = f"{f * vmax:.2f}".rstrip("0").rstrip(".") if f else "0"
        tw = cv2.getTextSize(text, _FONT, 0.33, 1)[0][0]
        cv2.putText(img, text, (min(max(x - tw // 2, x0 - 4), x1 - tw + 4), y_bottom + 12), _FONT, 0.33, _TEXT, 1,
                    cv2.LINE_AA)
    cv2.putText(img, title, (x0, y_top - 6), _FONT, 0.38, _TEXT, 1, cv2.LINE_AA)


def ablation_chart(status: AblationStatus, width: int = CHART_WIDTH_PX) -> np.ndarray:
    """(H, W, 3) uint8 RGB, one row per setting: our mAP and NDS as horizontal bars on an axis scaled to our
    values, and the paper's on an axis of their own (its values are 5-20 times ours), so neither is a sliver."""
    rows = status.rows
    names = [_row_name(r, ascii_only=True) for r in rows]
    label_w = 8 + max((cv2.getTextSize(n, _FONT, 0.36, 1)[0][0] for n in names), default=60)
    gap, top, bottom = 18, 44, 22
    h = top + max(len(rows), 1) * CHART_ROW_PX + bottom
    img = np.full((h, width, 3), 255, np.uint8)
    ours = [v for r in rows if r.metrics is not None for v in (r.metrics.mean_ap, r.metrics.nds) if not math.isnan(v)]
    paper = [v for r in rows if r.paper is not None for v in (r.paper.mean_ap, r.paper.nds)]
    ours_max, paper_max = nice_max(max(ours, default=0.0)), nice_max(max(paper, default=0.0))
    has_paper = bool(paper)
    plot_w = width - label_w - 8
    ours_w = int(plot_w * (0.62 if has_paper else 1.0)) - (gap if has_paper else 0)
    ax = (label_w, label_w + ours_w)
    px = (label_w + ours_w + gap, width - 8)
    y_bottom = top + len(rows) * CHART_ROW_PX
    scene = "" if status.scene is None else f", {status.scene}"
    cv2.putText(img, f"ablation{scene}", (4, 13), _FONT, 0.4, _TEXT, 1, cv2.LINE_AA)
    for k, (name, color) in enumerate(CHART_COLORS.items()):
        lx = width - 120 + k * 60
        cv2.rectangle(img, (lx, 4), (lx + 10, 14), color, -1)
        cv2.putText(img, name, (lx + 13, 13), _FONT, 0.35, _TEXT, 1, cv2.LINE_AA)
    _axis(img, *ax, top, y_bottom, ours_max, "ours (this scene)")
    if has_paper:
        _axis(img, *px, top, y_bottom, paper_max, "paper (nuScenes val)")
    bar_h = (CHART_ROW_PX - 6) // 2
    for i, r in enumerate(rows):
        y = top + i * CHART_ROW_PX + 3
        cv2.putText(img, names[i], (4, y + bar_h + 4), _FONT, 0.36, _TEXT, 1, cv2.LINE_AA)
        for (x0, x1), vmax, vals in ((ax, ours_max, (r.metrics.mean_ap, r.metrics.nds) if r.metrics else None),
                                     (px, paper_max, (r.paper.mean_ap, r.paper.nds) if r.paper and has_paper else None)):
            if vals is None:
                continue
            for j, (name, v) in enumerate(zip(CHART_COLORS, vals)):
                if math.isnan(v):
                    continue
                xe = round(x0 + min(max(v, 0.0), vmax) / vmax * (x1 - x0))
                yb = y + j * bar_h
                cv2.rectangle(img, (x0, yb), (max(xe, x0 + 1), yb + bar_h - 1), CHART_COLORS[name], -1)
    return img


class Throttle:
    """Calls `fn` at most once per `interval_s`: a call within the interval is deferred to its end (one
    timer), so the last change always shows. The ablation's progress ticks every model run; sending each
    to the browser would flood it (every GUI update re-renders the page)."""

    def __init__(self, fn: Callable[[], None], interval_s: float):
        self._fn = fn
        self._interval = interval_s
        self._last = -math.inf
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()
        self._closed = False

    def __call__(self) -> None:
        with self._lock:
            if self._closed or self._timer is not None:
                return
            wait = self._last + self._interval - time.monotonic()
            if wait > 0:
                self._timer = threading.Timer(wait, self._fire)
                self._timer.daemon = True
                self._timer.start()
                return
            self._last = time.monotonic()
        self._fn()

    def _fire(self) -> None:
        with self._lock:
            self._timer = None
            if self._closed:
                return
            self._last = time.monotonic()
        self._fn()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None


# ----- the runner -----


class AblationRunner(EvaluationChain):
    """One tab's live ablation: `start(scene)` evaluates every setting on it, one after the other;
    `set_frame` computes the current frame's other settings first. `on_change()` is called (from worker
    or evaluation threads) whenever a row or the progress changes; `status()` says what there is."""

    THREAD_NAME = "ablation-next"

    def __init__(self, worker: InferenceWorker, scene_metrics: SceneMetricsCache, load_frame: Callable[[str], Frame],
                 on_change: Callable[[], None] = lambda: None, settings: Sequence[ModelSettings] = ABLATION_SETTINGS):
        self._worker = worker
        self._cache = scene_metrics
        self._load_frame = load_frame
        super().__init__(on_change)  # its generation is bumped by start / stop
        self.settings = tuple(s.canonical() for s in settings)
        self._scene: str | None = None
        self._tokens: tuple[str, ...] = ()
        self._order: list[ModelSettings] = []
        self._futures: dict[ModelSettings, Future] = {}
        self._progress: dict[ModelSettings, int] = {}
        self._retries: dict[ModelSettings, int] = {}
        self._current: str | None = None
        self._paused = False  # stopped with its finished rows kept (`stop(keep=True)`)
        self._owner = object()  # this runner's background jobs (cancelled on a new scene / stop)
        self._spec_owner = object()  # its speculative jobs of the current frame

    # ----- control -----

    @property
    def scene(self) -> str | None:
        with self._lock:
            return self._scene

    def start(self, scene: str, tokens: Sequence[str], current: ModelSettings | None = None,
              current_token: str | None = None) -> None:
        """Evaluate every setting on `scene` (`current` first); a run on another scene is cancelled. After
        `stop(keep=True)` on the same scene it goes on from the rows it kept."""
        with self._lock:
            same = self._scene == scene and self._tokens == tuple(tokens)
            if same and self._generation and not self._paused:
                if current_token is not None:
                    self.set_frame(current_token, current)
                return
            self._cancel()
            self._generation += 1
            resume, self._paused = same and self._paused, False
            self._scene, self._tokens = scene, tuple(tokens)
            order = list(self.settings)
            if current is not None and current.canonical() in order:
                order.remove(current.canonical())
                order.insert(0, current.canonical())
            self._order = order
            if not resume:
                self._futures, self._progress, self._retries = {}, {}, {}
            if current_token is not None:
                self.set_frame(current_token, current)
            self._start_next(self._generation)
        self._notify()

    def stop(self, keep: bool = True) -> None:
        """Cancel the background work. `keep`: the finished rows stay (paused: `status` still shows them, and
        `start` on the same scene goes on from them); else everything is forgotten."""
        with self._lock:
            self._cancel()
            self._generation += 1
            self._current = None
            if keep and self._scene is not None:
                self._paused = True
                self._futures = {s: f for s, f in self._futures.items() if f.done() and f.exception() is None}
                self._progress = {s: n for s, n in self._progress.items() if s in self._futures}
            else:
                self._paused = False
                self._scene, self._tokens, self._order = None, (), []
                self._futures, self._progress = {}, {}
        self._notify()

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    def set_frame(self, token: str, current: ModelSettings | None = None) -> None:
        """The tab shows `token` now: compute its other settings before the rest of the scene (cached)."""
        with self._lock:
            if self._scene is None or self._paused:
                return
            self._current = token
            self._worker.cancel_background(self._spec_owner)
            self._spec_owner = object()
            for s in _toggle_order(self.settings, current):
                self._worker.background(InferenceKey.of(token, s), Priority.SPECULATE, owner=self._spec_owner)

    def _cancel(self) -> None:
        self._worker.cancel_background(self._owner)
        self._worker.cancel_background(self._spec_owner)
        self._owner, self._spec_owner = object(), object()

    # ----- what there is -----

    def status(self) -> AblationStatus:
        with self._lock:
            rows, done = [], 0
            n = len(self._tokens)
            for s in self.settings:
                fut = self._futures.get(s)
                metrics, error, state = None, None, RowState.QUEUED
                frames = self._progress.get(s, 0)
                if fut is not None:
                    if not fut.done():
                        state = RowState.RUNNING
                    elif fut.exception() is None:
                        state, metrics, frames = RowState.DONE, fut.result(), n
                    else:
                        state, error = RowState.FAILED, f"{type(fut.exception()).__name__}: {fut.exception()}"
                done += frames
                rows.append(AblationRow(s, state, metrics, error, paper_numbers(s), frames))
            running = (self._scene is not None and not self._paused
                       and any(r.state in (RowState.QUEUED, RowState.RUNNING) for r in rows))
            return AblationStatus(self._scene, tuple(rows), done, n * len(self.settings) if self._scene else 0, running,
                                  self._paused)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until every row is done or failed (tests, benchmarks)."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            st = self.status()
            if st.scene is not None and not st.running:
                return True
            if t_end is not None and time.monotonic() > t_end:
                return False
            time.sleep(0.05)

    # ----- the chain of evaluations -----

    def _predictor(self, settings: ModelSettings, generation: int) -> Callable[[str], object]:
        owner = self._owner

        def predict(token: str):
            with self._lock:
                if generation != self._generation:
                    raise CancelledError()
                store = token == self._current  # only the shown frame's results are worth the cache
            return self._worker.background(InferenceKey.of(token, settings), Priority.ABLATION, owner=owner,
                                           store=store).result()

        return predict

    def _start_next(self, generation: int) -> None:
        """(Under the lock.) Start the first setting without an evaluation; chain the next on its end."""
        if generation != self._generation or self._scene is None or self._paused:
            return
        for s in self._order:
            fut = self._futures.get(s)
            if fut is not None and not (fut.done() and fut.exception() is not None and self._retry(s)):
                continue
            scene = self._scene

            def progress(i, n, s=s):
                with self._lock:
                    if generation == self._generation:
                        self._progress[s] = i
                self._notify()

            fut = self._cache.evaluate(scene, s, self._tokens, self._load_frame, self._predictor(s, generation), progress)
            self._futures[s] = fut
            fut.add_done_callback(lambda f, g=generation: self._one_done(g))
            return

    def _retry(self, s: ModelSettings) -> bool:
        """A failed row is retried once when it failed by cancellation (another tab's run left the scene)."""
        fut = self._futures[s]
        if isinstance(fut.exception(), CancelledError) and self._retries.get(s, 0) < 1:
            self._retries[s] = self._retries.get(s, 0) + 1
            return True
        return False



def _toggle_order(settings: Sequence[ModelSettings], current: ModelSettings | None) -> list[ModelSettings]:
    """The settings a user most likely toggles to next first: the radar flip, then the same radar with
    other variants, then the rest."""
    if current is None:
        return list(settings)
    c = current.canonical()

    def rank(s: ModelSettings) -> int:
        if s == c:
            return 3  # shown already (requested at the top priority)
        if s.variant == c.variant:
            return 0
        return 1 if s.radar == c.radar else 2

    return sorted(settings, key=rank)
