"""Background inference: one worker thread, the latest request per requester wins, results cached per key.

GUI callbacks must return quickly (viser runs them on a small thread pool) and the two CPU cores are
best used by one model run at a time, so every frontend's requests go to one worker thread. Each
requester (a tab's slot, see `DetectionController`) holds at most one queued request: a newer one
replaces it and the older one's Future is cancelled, so toggling fast never queues stale work. Results
go into an LRU cache keyed by (sample token, canonical settings) and complete the requests' Futures;
idle time is spent on prefetch requests (the next frames during playback).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from dataclasses import dataclass

from app.prediction import ModelSettings, Prediction

log = logging.getLogger(__name__)

# Cached predictions: a few scenes under a few settings. Boxes are a few kB; the gates dominate: a `lite`
# frame's channel-specific gates are 2 x (64 x 64^2 + 128 x 32^2) float32 = 3 MB, the paper's `nuscenes`
# 2 x (128 x 128^2 + 256 x 64^2) = 25 MB -- so the cache is bounded by bytes as well as entries.
CACHE_ENTRIES = 256
CACHE_BYTES = 1_500_000_000


@dataclass(frozen=True)
class InferenceKey:
    sample_token: str
    settings: ModelSettings  # canonical

    @classmethod
    def of(cls, sample_token: str, settings: ModelSettings) -> "InferenceKey":
        return cls(sample_token, settings.canonical())


Predictor = Callable[[InferenceKey], Prediction]


def prediction_bytes(p: Prediction) -> int:
    n = p.boxes.as_array().nbytes + 64 * len(p.boxes)
    return n + (p.gates.nbytes if p.gates is not None else 0)


def _done_future(p: Prediction) -> Future:
    f: Future = Future()
    f.set_result(p)
    return f


class InferenceWorker:
    """Runs `predictor(key)` off the callback threads, the oldest requester's latest request first."""

    def __init__(self, predictor: Predictor, cache_entries: int = CACHE_ENTRIES, cache_bytes: int = CACHE_BYTES):
        self._predictor = predictor
        self._cache: OrderedDict[InferenceKey, Prediction] = OrderedDict()
        self._cache_entries = cache_entries
        self._cache_bytes = cache_bytes
        self._bytes = 0
        self._pending: OrderedDict[Hashable, tuple[InferenceKey, Future]] = OrderedDict()  # requester -> request
        self._prefetch: OrderedDict[InferenceKey, None] = OrderedDict()
        self._running: InferenceKey | None = None
        self._cv = threading.Condition()
        self._closed = False
        self.runs = 0  # model runs (cache misses), for the tests and the benchmark
        self.hits = 0  # requests answered from the cache
        self.failures = 0
        self._thread = threading.Thread(target=self._loop, name="lirafusion-inference", daemon=True)
        self._thread.start()

    # ----- API -----

    def cached(self, key: InferenceKey) -> Prediction | None:
        with self._cv:
            p = self._cache.get(key)
            if p is not None:
                self._cache.move_to_end(key)
            return p

    def request(self, requester: Hashable, key: InferenceKey) -> Future:
        """A Future of `key`'s prediction on behalf of `requester`, replacing (cancelling) its queued one.

        A cached result comes back as an already finished Future.
        """
        with self._cv:
            displaced = self._pending.pop(requester, None)
            p = self._cache.get(key)
            if p is not None:
                self._cache.move_to_end(key)
                self.hits += 1
                fut = _done_future(p)
            else:
                fut = Future()
                self._pending[requester] = (key, fut)
                self._cv.notify_all()
        if displaced is not None:
            displaced[1].cancel()  # outside the lock: its callbacks run here
        return fut

    def submit(self, key: InferenceKey) -> Future:
        """A Future of `key`'s prediction that displaces no one's request (scene metrics, exports, renders)."""
        return self.request(object(), key)

    def compute(self, key: InferenceKey, timeout: float | None = None) -> Prediction:
        """Blocking: the cached result or a fresh run in the worker; raises the predictor's error."""
        fut = self.submit(key)
        try:
            return fut.result(timeout)
        except TimeoutError:
            raise TimeoutError(f"inference of {key.sample_token} ({key.settings.label}) took over {timeout} s") from None

    def cancel(self, requester: Hashable) -> None:
        with self._cv:
            pending = self._pending.pop(requester, None)
        if pending is not None:
            pending[1].cancel()

    def prefetch(self, keys: list[InferenceKey]) -> None:
        """Compute these when idle (oldest first), unless cached; replaces earlier prefetch requests."""
        with self._cv:
            self._prefetch.clear()
            for k in keys:
                if k not in self._cache:
                    self._prefetch[k] = None
            self._cv.notify_all()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: not self._pending and not self._prefetch and self._running is None, timeout)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            pending = [f for _, f in self._pending.values()]
            self._pending.clear()
            self._cv.notify_all()
        for f in pending:
            f.cancel()
        self._thread.join(timeout=30)

    def stats(self) -> dict[str, int]:
        with self._cv:
            return {"runs": self.runs, "hits": self.hits, "failures": self.failures, "cached": len(self._cache), "cache_bytes": self._bytes}

    # ----- worker -----

    def _next(self) -> tuple[InferenceKey, list[Future]] | None:
        """Pop the next job (under the lock): the oldest requester's request, else a prefetch."""
        if self._pending:
            _, (key, fut) = self._pending.popitem(last=False)
            futures = [fut]
            # Other requesters waiting on the same key share the run.
            for r in [r for r, (k, _) in self._pending.items() if k == key]:
                futures.append(self._pending.pop(r)[1])
            self._prefetch.pop(key, None)
            return key, futures
        while self._prefetch:
            key, _ = self._prefetch.popitem(last=False)
            if key not in self._cache:
                return key, []
        return None

    def _loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._closed or self._pending or self._prefetch)
                if self._closed:
                    return
                job = self._next()
                if job is None:  # only cached prefetches were left
                    self._cv.notify_all()
                    continue
                key, futures = job
                # A Future cancelled by its owner (not by `request`) is dropped here.
                futures = [f for f in futures if f.set_running_or_notify_cancel()]
                cached = self._cache.get(key)
                self._running = key
            pred, err = cached, None
            if pred is None:
                t0 = time.perf_counter()
                try:
                    pred = self._predictor(key)
                except Exception as e:  # a bad frame or a model bug: report it to the requesters, keep serving
                    err = e
                    log.exception("inference failed for %s (%s)", key.sample_token, key.settings.label)
                with self._cv:
                    if err is None:
                        self.runs += 1
                        self._store(key, pred)
                        log.debug("inference %s %s: %.0f ms", key.sample_token, key.settings.label,
                                  (time.perf_counter() - t0) * 1e3)
                    else:
                        self.failures += 1
            # Done-callbacks run here; concurrent.futures logs (and swallows) their exceptions.
            for f in futures:
                if err is None:
                    f.set_result(pred)
                else:
                    f.set_exception(err)
            with self._cv:
                self._running = None
                self._cv.notify_all()

    def _store(self, key: InferenceKey, pred: Prediction) -> None:
        self._cache[key] = pred
        self._bytes += prediction_bytes(pred)
        while self._cache and (len(self._cache) > self._cache_entries or self._bytes > self._cache_bytes):
            _, old = self._cache.popitem(last=False)
            self._bytes -= prediction_bytes(old)
