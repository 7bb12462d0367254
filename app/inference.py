"""Background inference: one worker thread, the latest request per requester wins, results cached per key.

GUI callbacks must return quickly (viser runs them on a small thread pool) and the two CPU cores are
best used by one model run at a time, so every frontend's requests go to one worker thread. Each
requester (a tab's slot, see `DetectionController`) holds at most one queued request: a newer one
replaces it and the older one's Future is cancelled, so toggling fast never queues stale work. Results
go into an LRU cache keyed by (sample token, canonical settings) and complete the requests' Futures.

Work comes in three tiers, most urgent first: requests (what a tab shows now), prefetch (the next frames
during playback), background (`Priority`: the zoo's warm-up, the current frame's other toggle settings,
the current variant's training seeds, the live ablation). A prefetch or background run gives way to a
request mid-forward: while it runs the worker thread's `check_preempted` (which the zoo's models call
before every layer) raises `Preempted` as soon as a request waits, and the interrupted job is queued
again where it was. A request therefore waits for at most one layer of low-priority work, never for a
whole forward. A key may name another checkpoint of its settings' variant (`InferenceKey.checkpoint`: a
training seed's, for the metrics panel's seed spread); None is the model the toggles load.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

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
    # The weights, when not those backing `settings`: another checkpoint (stem) of the settings' variant, e.g.
    # one of its other training seeds (`app.seed_spread`). None: the model the toggles load.
    checkpoint: Path | None = None

    @classmethod
    def of(cls, sample_token: str, settings: ModelSettings, checkpoint: Path | None = None) -> InferenceKey:
        return cls(sample_token, settings.canonical(), checkpoint)


Predictor = Callable[[InferenceKey], Prediction]


class Priority(IntEnum):
    """Background work, most urgent first; all of it below requests and playback prefetch."""

    WARMUP = 0  # one forward per zoo model at start: builds it
    SPECULATE = 1  # the current frame under the other toggle settings: the next toggle is a cache hit
    SEEDS = 2  # the scene evaluations of the current variant's training seeds (the metrics panel's spread)
    ABLATION = 3  # the live ablation's scene evaluations


class Preempted(Exception):
    """A prefetch or background run gave way to a waiting request (the worker queues it again)."""


_thread_state = threading.local()


def check_preempted() -> None:
    """Raise `Preempted` when this thread runs low-priority work and a request waits; else a no-op.

    The zoo's models call it before every layer (a forward pre-hook), so any thread may call it."""
    should_yield = getattr(_thread_state, "should_yield", None)
    if should_yield is not None and should_yield():
        raise Preempted()


def prediction_bytes(p: Prediction) -> int:
    n = p.boxes.as_array().nbytes + 64 * len(p.boxes)
    return n + (p.gates.nbytes if p.gates is not None else 0)


def _done_future(p: Prediction) -> Future:
    f: Future = Future()
    f.set_result(p)
    return f


@dataclass
class _Waiter:
    """A background Future: who asked (for `cancel_background`) and whether its result is worth caching."""

    future: Future
    owner: Hashable
    store: bool


@dataclass
class _BackgroundJob:
    priority: int
    seq: int  # FIFO within a priority; kept when a preempted job is queued again
    waiters: list[_Waiter] = field(default_factory=list)


@dataclass
class _Run:
    """The job the worker thread runs now."""

    key: InferenceKey
    requests: list[Future]  # requesters' Futures (set running: no longer cancellable)
    waiters: list[_Waiter]  # background Futures
    store: bool
    low: bool  # prefetch or background only: preemptible
    tier: str  # "request", "prefetch" or "background", to queue it again when preempted
    priority: int = 0
    seq: int = 0


class InferenceWorker:
    """Runs `predictor(key)` off the callback threads: the oldest requester's latest request first, then
    prefetch, then background work by `Priority`."""

    def __init__(self, predictor: Predictor, cache_entries: int = CACHE_ENTRIES, cache_bytes: int = CACHE_BYTES):
        self._predictor = predictor
        self._cache: OrderedDict[InferenceKey, Prediction] = OrderedDict()
        self._cache_entries = cache_entries
        self._cache_bytes = cache_bytes
        self._bytes = 0
        self._pending: OrderedDict[Hashable, tuple[InferenceKey, Future]] = OrderedDict()  # requester -> request
        self._prefetch: OrderedDict[InferenceKey, None] = OrderedDict()
        self._background: dict[InferenceKey, _BackgroundJob] = {}
        self._seq = itertools.count()
        self._run: _Run | None = None
        self._cv = threading.Condition()
        self._closed = False
        self.runs = 0  # model runs (cache misses), for the tests and the benchmark
        self.hits = 0  # requests answered from the cache
        self.failures = 0
        self.preemptions = 0  # low-priority runs interrupted by a request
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

        A cached result comes back as an already finished Future; a key being computed now shares that run.
        """
        with self._cv:
            displaced = self._pending.pop(requester, None)
            p = self._cache.get(key)
            if p is not None:
                self._cache.move_to_end(key)
                self.hits += 1
                fut = _done_future(p)
            elif self._run is not None and self._run.key == key:
                fut = Future()
                fut.set_running_or_notify_cancel()
                self._run.requests.append(fut)
                self._run.store = True
                self._run.low = False  # a requester waits on it now: never preempt it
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

    def background(self, key: InferenceKey, priority: Priority, owner: Hashable = None, store: bool = True) -> Future:
        """A Future of `key`'s prediction computed when no request or prefetch waits (and preempted by
        requests). `store` False: hand the result to the Future without caching it (the ablation's scene
        sweeps would otherwise evict what the tabs show). `owner`: what `cancel_background` cancels."""
        with self._cv:
            p = self._cache.get(key)
            if p is not None:
                return _done_future(p)
            fut: Future = Future()
            waiter = _Waiter(fut, owner, store)
            if self._run is not None and self._run.key == key:
                self._run.waiters.append(waiter)
                self._run.store |= store
                return fut
            job = self._background.get(key)
            if job is None:
                job = self._background[key] = _BackgroundJob(int(priority), next(self._seq))
            elif priority < job.priority:
                job.priority, job.seq = int(priority), next(self._seq)
            job.waiters.append(waiter)
            self._cv.notify_all()
        return fut

    def cancel_background(self, owner: Hashable) -> int:
        """Cancel `owner`'s queued background Futures (a job nobody else waits for is dropped); returns how
        many. A run in progress finishes (its other waiters may want it)."""
        cancelled = []
        with self._cv:
            for key in list(self._background):
                job = self._background[key]
                mine = [w for w in job.waiters if w.owner == owner]
                if mine:
                    job.waiters = [w for w in job.waiters if w.owner != owner]
                    cancelled += mine
                    if not job.waiters:
                        del self._background[key]
            self._cv.notify_all()
        for w in cancelled:
            w.future.cancel()
        return len(cancelled)

    def queued_background(self, owner: Hashable = None) -> int:
        """Background jobs queued (of `owner`, or all)."""
        with self._cv:
            return sum(1 for j in self._background.values() if owner is None or any(w.owner == owner for w in j.waiters))

    def wait_idle(self, timeout: float = 60.0) -> bool:
        with self._cv:
            return self._cv.wait_for(
                lambda: not self._pending and not self._prefetch and not self._background and self._run is None, timeout)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            pending = [f for _, f in self._pending.values()]
            pending += [w.future for j in self._background.values() for w in j.waiters]
            self._pending.clear()
            self._background.clear()
            self._cv.notify_all()
        for f in pending:
            f.cancel()
        self._thread.join(timeout=30)

    def stats(self) -> dict[str, int]:
        with self._cv:
            return {"runs": self.runs, "hits": self.hits, "failures": self.failures, "preemptions": self.preemptions,
                    "cached": len(self._cache), "cache_bytes": self._bytes, "background": len(self._background)}

    # ----- worker -----

    def _take(self, key: InferenceKey) -> tuple[list[Future], list[_Waiter]]:
        """(Under the lock.) Every queued request and background waiter of `key`, off their queues."""
        requests = []
        for r in [r for r, (k, _) in self._pending.items() if k == key]:
            requests.append(self._pending.pop(r)[1])
        self._prefetch.pop(key, None)
        job = self._background.pop(key, None)
        return requests, (job.waiters if job is not None else [])

    def _next(self) -> _Run | None:
        """(Under the lock.) The next job: the oldest requester's request, else a prefetch, else the most
        urgent background job. Jobs whose result is cached by now just complete their Futures."""
        if self._pending:
            key = next(iter(self._pending.values()))[0]
            requests, waiters = self._take(key)
            return _Run(key, requests, waiters, True, False, "request")
        while self._prefetch:
            key, _ = self._prefetch.popitem(last=False)
            if key not in self._cache:
                requests, waiters = self._take(key)
                return _Run(key, requests, waiters, True, True, "prefetch")
        if self._background:
            key = min(self._background, key=lambda k: (self._background[k].priority, self._background[k].seq))
            job = self._background[key]
            _, waiters = self._take(key)
            return _Run(key, [], waiters, any(w.store for w in waiters), True, "background", job.priority, job.seq)
        return None

    def _requeue(self, run: _Run) -> None:
        """(Under the lock.) A preempted run back where it was."""
        if run.tier == "prefetch":
            self._prefetch[run.key] = None
            self._prefetch.move_to_end(run.key, last=False)
        if run.waiters:
            job = self._background.get(run.key)
            if job is None:
                self._background[run.key] = _BackgroundJob(run.priority, run.seq, list(run.waiters))
            else:
                job.waiters = list(run.waiters) + job.waiters
                job.priority, job.seq = min(job.priority, run.priority), min(job.seq, run.seq)

    def _should_yield(self) -> bool:
        run = self._run  # read without the lock: a stale answer costs one more layer at most
        return run is not None and run.low and bool(self._pending)

    def _loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._closed or self._pending or self._prefetch or self._background)
                if self._closed:
                    return
                run = self._next()
                if run is None:  # only cached prefetches were left
                    self._cv.notify_all()
                    continue
                # A Future cancelled by its owner (not by `request`) is dropped here.
                run.requests = [f for f in run.requests if f.set_running_or_notify_cancel()]
                run.waiters = [w for w in run.waiters if not w.future.cancelled()]
                cached = self._cache.get(run.key)
                if cached is None and run.tier == "background" and not run.waiters:
                    continue  # everyone who wanted it cancelled
                self._run = run
            pred, err = cached, None
            if pred is None:
                t0 = time.perf_counter()
                outcome = self._compute(run)
                if outcome is None:  # preempted and queued again
                    continue
                pred, err = outcome
                with self._cv:
                    if err is None:
                        self.runs += 1
                        if run.store:
                            self._store(run.key, pred)
                        log.debug("inference %s %s: %.0f ms", run.key.sample_token, run.key.settings.label,
                                  (time.perf_counter() - t0) * 1e3)
                    else:
                        self.failures += 1
            with self._cv:
                self._run = None  # later requests of this key find the cache (or queue anew)
                futures = run.requests + [w.future for w in run.waiters]
            # Done-callbacks run here; concurrent.futures logs (and swallows) their exceptions.
            for f in futures:
                if f.cancelled():
                    continue
                if err is None:
                    f.set_result(pred)
                else:
                    f.set_exception(err)
            with self._cv:
                self._cv.notify_all()

    def _compute(self, run: _Run) -> tuple[Prediction | None, Exception | None] | None:
        """(prediction, error) of the run, or None when it gave way to a request and is queued again."""
        while True:
            _thread_state.should_yield = self._should_yield
            try:
                return self._predictor(run.key), None
            except Preempted:
                with self._cv:
                    if run.low:
                        self.preemptions += 1
                        self._requeue(run)
                        self._run = None
                        self._cv.notify_all()
                        log.debug("%s run of %s gave way to a request", run.tier, run.key.settings.label)
                        return None
                # A request attached itself to this run as it gave way: run it again, not preemptible now.
            except Exception as e:  # a bad frame or a model bug: report it to the requesters, keep serving
                log.exception("inference failed for %s (%s)", run.key.sample_token, run.key.settings.label)
                return None, e
            finally:
                _thread_state.should_yield = None

    def _store(self, key: InferenceKey, pred: Prediction) -> None:
        if key in self._cache:
            return
        self._cache[key] = pred
        self._bytes += prediction_bytes(pred)
        while self._cache and (len(self._cache) > self._cache_entries or self._bytes > self._cache_bytes):
            _, old = self._cache.popitem(last=False)
            self._bytes -= prediction_bytes(old)
