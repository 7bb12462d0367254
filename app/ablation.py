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
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass

import cv2
import numpy as np

from app.evaluation_chain import EvaluationChain
from app.inference import InferenceKey, InferenceWorker, Priority
from app.metrics_panel import SceneMetrics, SceneMetricsCache
from app.prediction import ModelSettings
from lirafusion.data.frame import Frame
from lirafusion.paper_tables import TABLE_II, TABLE_VII, TABLE_VIII, PaperTable
from lirafusion.zoo import VARIANTS, Variant

log = logging.getLogger(__name__)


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

    @property
    def fraction(self) -> float:
        return self.frames_done / self.frames_total if self.frames_total else 0.0


def _fmt(v: float | None, digits: int = 3) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def ablation_markdown(status: AblationStatus, untrained: Sequence[str] = ()) -> str:
    """The panel's table: ours per setting (with the distance split) and the paper's, `–` where none (yet);
    then the variants left out because they have no weights."""
    skipped = (f"\n\nNot trained, so not in the table: {', '.join(untrained)} (the model panel gives the command "
               "that trains each).") if untrained else ""
    if status.scene is None:
        return "live ablation: off" + skipped
    bands = next((tuple(b for b, _ in r.metrics.distance_map) for r in status.rows if r.metrics and r.metrics.distance_map), ())
    head = ["variant", "radar", "mAP", "NDS", *(f"mAP {b}" for b in bands), "paper mAP", "paper NDS"]
    lines = [f"**scene {status.scene}**: {status.frames_done}/{status.frames_total} detections", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---", "---"] + ["---:"] * (len(head) - 2)) + "|"]
    for r in status.rows:
        s = r.settings
        radar = ("on" if s.radar else "off") if s.fusion.uses_radar else "–"
        m = r.metrics
        if m is not None:
            ours = [_fmt(m.mean_ap), _fmt(m.nds)]
            dist = dict(m.distance_map)
            ours += [_fmt(dist.get(b)) for b in bands]
        else:
            note = {RowState.RUNNING: f"{r.frames_done} frames…", RowState.FAILED: "failed"}.get(r.state, "…")
            ours = [note, ""] + [""] * len(bands)
        paper = [_fmt(r.paper.mean_ap), _fmt(r.paper.nds)] if r.paper is not None else ["–", "–"]
        lines.append("| " + " | ".join([s.variant.name, radar, *ours, *paper]) + " |")
    if not status.rows:
        lines.append("| no variant with weights | | | |" + " |" * (len(head) - 4))
    tables = sorted({r.paper.table for r in status.rows if r.paper is not None}, key=_ROMAN.index)
    quoted = ", ".join(f"{t} ({_TABLE_HEADS[t]})" for t in tables)
    paper = f"Paper: Table{'s' if len(tables) > 1 else ''} {quoted}, nuScenes val, radar on; " if tables else ""
    lines += ["", f"{paper}ours: this scene's keyframes, nuScenes protocol."]
    return "\n".join(lines) + skipped


_ROMAN = ("I", "II", "III", "IV", "V", "VI", "VII", "VIII", "IX")
_TABLE_HEADS = {table.number: table.head for table, _ in PAPER_ROWS.values()}


# ----- bar chart -----

CHART_SIZE = (300, 560)  # (height, width) px
CHART_COLORS = {"mAP": (40, 110, 200), "NDS": (230, 140, 30)}  # RGB
PAPER_COLOR = (30, 30, 30)
_TEXT = (20, 20, 20)


def ablation_chart(status: AblationStatus, size: tuple[int, int] = CHART_SIZE) -> np.ndarray:
    """(H, W, 3) uint8 RGB: per row an mAP and an NDS bar (ours), the paper's values as black ticks over
    them; rows without a result yet are left empty."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 34, 8, 36, 80
    ph, pw = h - top - bottom, w - left - right
    rows = status.rows
    vmax = 1.0
    for v in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = round(top + ph * (1 - v / vmax))
        cv2.line(img, (left, y), (w - right, y), (225, 225, 225), 1)
        cv2.putText(img, f"{v:.2f}", (2, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.33, _TEXT, 1, cv2.LINE_AA)
    cv2.putText(img, f"mAP / NDS per setting{'' if status.scene is None else ', ' + status.scene} (+r radar on, -r off)",
                (left, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _TEXT, 1, cv2.LINE_AA)
    if not rows:
        return img
    group = pw / len(rows)
    bar = max(2, int(group * 0.35))
    for i, r in enumerate(rows):
        x0 = int(left + i * group + group * 0.12)
        ours = (r.metrics.mean_ap, r.metrics.nds) if r.metrics is not None else (None, None)
        paper = (r.paper.mean_ap, r.paper.nds) if r.paper is not None else (None, None)
        for j, (name, v, pv) in enumerate(zip(("mAP", "NDS"), ours, paper)):
            xa = x0 + j * bar
            if v is not None and not math.isnan(v):
                y = round(top + ph * (1 - min(max(v, 0.0), vmax) / vmax))
                cv2.rectangle(img, (xa, y), (xa + bar - 1, top + ph), CHART_COLORS[name], -1)
            if pv is not None:
                y = round(top + ph * (1 - pv / vmax))
                cv2.line(img, (xa, y), (xa + bar - 1, y), PAPER_COLOR, 2)
        # Rotated row label under the group.
        s = r.settings
        label = s.variant.name + ((" +r" if s.radar else " -r") if s.fusion.uses_radar else "")
        tw = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.33, 1)[0][0]
        tile = np.full((14, tw + 4, 3), 255, np.uint8)
        cv2.putText(tile, label, (2, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.33, _TEXT, 1, cv2.LINE_AA)
        tile = np.rot90(tile)  # text bottom-up
        th, tww = min(tile.shape[0], bottom - 4), tile.shape[1]
        xc = int(left + i * group + group / 2 - tww / 2)
        if 0 <= xc and xc + tww <= w:
            img[top + ph + 3: top + ph + 3 + th, xc: xc + tww] = tile[-th:]
    lx = w - right - 190
    for k, (name, color) in enumerate(CHART_COLORS.items()):
        cv2.rectangle(img, (lx + k * 60, 19), (lx + k * 60 + 10, 29), color, -1)
        cv2.putText(img, name, (lx + k * 60 + 13, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _TEXT, 1, cv2.LINE_AA)
    cv2.line(img, (lx + 120, 24), (lx + 132, 24), PAPER_COLOR, 2)
    cv2.putText(img, "paper", (lx + 135, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _TEXT, 1, cv2.LINE_AA)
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
        self._owner = object()  # this runner's background jobs (cancelled on a new scene / stop)
        self._spec_owner = object()  # its speculative jobs of the current frame

    # ----- control -----

    @property
    def scene(self) -> str | None:
        with self._lock:
            return self._scene

    def start(self, scene: str, tokens: Sequence[str], current: ModelSettings | None = None,
              current_token: str | None = None) -> None:
        """Evaluate every setting on `scene` (`current` first); a run on another scene is cancelled."""
        with self._lock:
            if self._scene == scene and self._generation and self._tokens == tuple(tokens):
                if current_token is not None:
                    self.set_frame(current_token, current)
                return
            self._cancel()
            self._generation += 1
            self._scene, self._tokens = scene, tuple(tokens)
            order = list(self.settings)
            if current is not None and current.canonical() in order:
                order.remove(current.canonical())
                order.insert(0, current.canonical())
            self._order = order
            self._futures, self._progress, self._retries = {}, {}, {}
            if current_token is not None:
                self.set_frame(current_token, current)
            self._start_next(self._generation)
        self._notify()

    def stop(self) -> None:
        with self._lock:
            self._cancel()
            self._generation += 1
            self._scene, self._tokens, self._order = None, (), []
            self._futures, self._progress = {}, {}
            self._current = None
        self._notify()

    def set_frame(self, token: str, current: ModelSettings | None = None) -> None:
        """The tab shows `token` now: compute its other settings before the rest of the scene (cached)."""
        with self._lock:
            if self._scene is None:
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
            running = self._scene is not None and any(r.state in (RowState.QUEUED, RowState.RUNNING) for r in rows)
            return AblationStatus(self._scene, tuple(rows), done, n * len(self.settings) if self._scene else 0, running)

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
        if generation != self._generation or self._scene is None:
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
