"""What every frontend of one process shares: the data, the models, the inference worker, the scene metrics,
which variants have weights (warm-up and the live ablation run those only), and the warm-up that builds and
runs each of them once at start."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

from app.ablation import ablation_settings
from app.frame_source import FrameSource
from app.inference import InferenceKey, InferenceWorker, Priority
from app.metrics_panel import SceneMetricsCache
from app.models import ModelRunner
from app.prediction import ModelSettings, Prediction
from lirafusion.zoo.variants import APP_VARIANTS, VARIANTS, Variant

log = logging.getLogger(__name__)


class Warmup:
    """Every given variant's model built and run once (on `token`, the frame a new tab opens on), as
    background work on the one worker: a user's request preempts it, and its results are cached, so the
    first tab's detections of any variant are ready. Listeners hear `(done, total)` after each model.
    `variants`: those with weights (an untrained one has no model to warm)."""

    def __init__(self, worker: InferenceWorker, default: ModelSettings | None = None,
                 variants: tuple[Variant, ...] = VARIANTS):
        self._worker = worker
        # The default setting's variant first: it is what every tab asks for first.
        first = (default or ModelSettings()).canonical()
        others = [ModelSettings.of_variant(v).canonical() for v in variants if v != first.variant]
        self.settings: tuple[ModelSettings, ...] = tuple(([first] if first.variant in variants else []) + others)
        self._done = 0
        self._failed: list[str] = []
        self._listeners: list[Callable[[int, int], None]] = []
        self._lock = threading.Lock()
        self._finished = threading.Event()
        self._t0: float | None = None
        self.seconds: float | None = None  # start to the last model warmed
        self.started = False

    @property
    def total(self) -> int:
        return len(self.settings)

    def progress(self) -> tuple[int, int]:
        with self._lock:
            return self._done, self.total

    @property
    def finished(self) -> bool:
        return self._finished.is_set()

    @property
    def failed(self) -> list[str]:
        with self._lock:
            return list(self._failed)

    def wait(self, timeout: float | None = None) -> bool:
        return self._finished.wait(timeout)

    def subscribe(self, fn: Callable[[int, int], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def unsubscribe(self, fn: Callable[[int, int], None]) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def start(self, token: str) -> None:
        with self._lock:
            if self.started:
                return
            self.started = True
            self._t0 = time.perf_counter()
        log.info("warming %d models on %s", self.total, token)
        if not self.settings:  # nothing has weights: done at once, so nobody waits for it
            self.seconds = 0.0
            self._finished.set()
        for s in self.settings:
            fut = self._worker.background(InferenceKey.of(token, s), Priority.WARMUP, owner=self)
            fut.add_done_callback(lambda f, s=s: self._one_done(s, f))

    def _one_done(self, settings: ModelSettings, fut: Future) -> None:
        err = None if fut.cancelled() else fut.exception()
        with self._lock:
            self._done += 1
            if fut.cancelled() or err is not None:
                self._failed.append(f"{settings.variant.name}: {'cancelled' if err is None else err}")
            done, listeners = self._done, list(self._listeners)
            if done == self.total:
                self.seconds = time.perf_counter() - (self._t0 or time.perf_counter())
                log.info("warmed %d models in %.1f s", self.total, self.seconds)
                self._finished.set()
        for fn in listeners:
            try:
                fn(done, self.total)
            except Exception:  # one tab's failure must not stop the others hearing
                log.exception("warm-up listener failed")


@dataclass
class AppContext:
    source: FrameSource
    zoo: ModelRunner
    worker: InferenceWorker
    scene_metrics: SceneMetricsCache = field(default_factory=SceneMetricsCache)
    warmup: Warmup | None = None
    live_ablation: bool = False  # whether a new tab's live ablation panel starts running
    # The live ablation's rows: every selectable variant with weights, radar on and off (`ablation_settings`).
    ablation_settings: tuple[ModelSettings, ...] = ()
    untrained: tuple[str, ...] = ()  # the selectable variants without weights, which warm-up and ablation skip

    @classmethod
    def create(cls, source: FrameSource, zoo: ModelRunner, live_ablation: bool = False) -> AppContext:
        def predict(key: InferenceKey) -> Prediction:
            # Each model reads the sample assembled with its own sweep counts, not the displayed ones.
            frame = source.frame(key.sample_token, zoo.input_for(key.settings, key.checkpoint))
            return zoo.predict(frame, key.settings, key.checkpoint)

        worker = InferenceWorker(predict)
        # Decided once at start (docs/design.md §4 "The app"): a checkpoint published while the app runs
        # backs its toggle at once, and joins warm-up and the ablation at the next start.
        runnable = zoo.runnable_variants(APP_VARIANTS)
        untrained = tuple(v.name for v in APP_VARIANTS if v not in runnable)
        if untrained:
            log.info("not trained (no detections, skipped by warm-up and the live ablation): %s", ", ".join(untrained))
        return cls(source, zoo, worker, warmup=Warmup(worker, variants=runnable), live_ablation=live_ablation,
                   ablation_settings=ablation_settings(runnable), untrained=untrained)

    def start_warmup(self) -> Warmup:
        """Build and run every zoo model once in the background, on the frame a new tab opens on."""
        assert self.warmup is not None
        self.warmup.start(self.source.token(0, 0))
        return self.warmup

    def close(self) -> None:
        self.worker.close()
