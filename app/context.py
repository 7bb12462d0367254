"""What every frontend of one process shares: the data, the models, the inference worker, the scene metrics,
and the warm-up that builds and runs every zoo model once at start."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

from app.frame_source import FrameSource
from app.inference import InferenceKey, InferenceWorker, Priority
from app.metrics_panel import SceneMetricsCache
from app.models import ModelZoo
from app.prediction import ModelSettings, Prediction
from lirafusion.zoo import VARIANTS

log = logging.getLogger(__name__)


class Warmup:
    """Every zoo variant's model built and run once (on `token`, the frame a new tab opens on), as
    background work on the one worker: a user's request preempts it, and its results are cached, so the
    first tab's detections of any variant are ready. Listeners hear `(done, total)` after each model."""

    def __init__(self, worker: InferenceWorker, default: ModelSettings | None = None):
        self._worker = worker
        # The default setting's variant first: it is what every tab asks for first.
        first = (default or ModelSettings()).canonical()
        settings = [first] + [s for s in (ModelSettings(True, v.fusion, v.gate).canonical() for v in VARIANTS)
                              if s.variant != first.variant]
        self.settings: tuple[ModelSettings, ...] = tuple(settings)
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
    zoo: ModelZoo
    worker: InferenceWorker
    scene_metrics: SceneMetricsCache = field(default_factory=SceneMetricsCache)
    warmup: Warmup | None = None
    live_ablation: bool = False  # whether a new tab's live ablation panel starts running

    @classmethod
    def create(cls, source: FrameSource, zoo: ModelZoo, live_ablation: bool = False) -> AppContext:
        def predict(key: InferenceKey) -> Prediction:
            # Each model reads the sample assembled with its own sweep counts, not the displayed ones.
            return zoo.predict(source.frame(key.sample_token, zoo.input_for(key.settings)), key.settings)

        worker = InferenceWorker(predict)
        return cls(source, zoo, worker, warmup=Warmup(worker), live_ablation=live_ablation)

    def start_warmup(self) -> Warmup:
        """Build and run every zoo model once in the background, on the frame a new tab opens on."""
        assert self.warmup is not None
        self.warmup.start(self.source.token(0, 0))
        return self.warmup

    def close(self) -> None:
        self.worker.close()
