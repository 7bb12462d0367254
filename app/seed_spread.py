"""The metrics panel's *Seeds* block, GUI-free: the current variant's scene mAP / NDS under each of its committed
training seeds, with their mean ± sample standard deviation, so a user can tell a difference between two
settings from the scatter of training one setting again.

A variant's seeds are `lirafusion.zoo.seed_dirs`: seed 0 is the folder the toggles load, seed k its `seed<k>/`
(`ModelRunner.seed_checkpoints`). A seed's scene metrics come from running its checkpoint over every keyframe of
the scene and evaluating them as the panel's scene mAP/NDS does: they are `SceneMetricsCache` entries keyed by
(scene, canonical settings -- radar on/off included --, checkpoint), and the seed the toggles load shares the
panel's own entry (the *scene mAP/NDS* button's), so nothing is computed twice and a toggle back is instant.
Every model run is background work on the one `InferenceWorker` (`Priority.SEEDS`: a user's toggle preempts it
mid-forward); seeds are evaluated one after the other, so one other seed's model is in use at a time
(`ModelRunner.seed_model` keeps the last `SEED_MODELS`). A seed that cannot be evaluated (an unreadable file,
another preset) is a row saying why and naming the file; the other seeds go on.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass, field
from pathlib import Path

from app.evaluation_chain import EvaluationChain
from app.inference import InferenceKey, InferenceWorker, Priority
from app.metrics_panel import SceneMetrics, SceneMetricsCache
from app.models import ModelRunner, SeedCheckpoint, VariantInfo, Weights, display_path
from app.prediction import ModelSettings
from lirafusion.data.frame import Frame
from lirafusion.eval.seed_stats import Spread

log = logging.getLogger(__name__)

# Times a seed's evaluation is started again after it ended cancelled: another requester of the shared
# evaluation (a tab that moved on, the live ablation) gave it up, not this block.
CANCELLED_RETRIES = 3


class SeedState:
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    ALONE = "alone"  # the only usable seed: no spread to show, so it is not evaluated


@dataclass(frozen=True)
class SeedRow:
    seed: int
    folder: Path
    loaded: bool  # the checkpoint the toggles load
    state: str  # SeedState
    metrics: SceneMetrics | None = None
    error: str | None = None  # failed: why (the message names the file)
    frames_done: int = 0


@dataclass(frozen=True)
class SeedSpread:
    """What the block shows: one row per committed seed of the current variant on the current scene."""

    scene: str
    settings: ModelSettings  # canonical
    info: VariantInfo | None  # the toggles' variant: what backs it, its folder, how to train it (None: `problem`)
    rows: tuple[SeedRow, ...]
    n_frames: int
    problem: str | None = None  # why the seeds could not be listed

    @property
    def computing(self) -> bool:
        return any(r.state in (SeedState.QUEUED, SeedState.RUNNING) for r in self.rows)

    @property
    def evaluated(self) -> tuple[SeedRow, ...]:
        return tuple(r for r in self.rows if r.metrics is not None)

    @property
    def mean_ap(self) -> Spread | None:
        """Over the evaluated seeds (the report's `Spread`: mean, sample std); None before any is."""
        return Spread.of(r.metrics.mean_ap for r in self.evaluated)

    @property
    def nds(self) -> Spread | None:
        return Spread.of(r.metrics.nds for r in self.evaluated)


def _fmt(v: float | None, digits: int = 3) -> str:
    return "–" if v is None or math.isnan(v) else f"{v:.{digits}f}"


def _pm(s: Spread | None) -> str:
    return "–" if s is None else f"{_fmt(s.mean)} ± {_fmt(s.std)}"


def _cell(text: str) -> str:
    """Text safe inside a markdown table cell."""
    return " ".join(text.split()).replace("|", "\\|")


def _seeds(rows: Sequence[SeedRow]) -> str:
    return f"seed{'s' if len(rows) > 1 else ''} {', '.join(str(r.seed) for r in rows)}"


def seed_spread_markdown(st: SeedSpread | None) -> str:
    """The block: a header, a row per seed (mAP, NDS, or its progress or failure), then mean ± sample std."""
    if st is None:
        return ""
    info = st.info
    head = f"**Seeds** · {st.settings.label} · scene {st.scene}"
    if info is None:
        return f"{head}: cannot list the seeds: {st.problem}"
    if not st.rows:
        if info.spec.weights is Weights.UNTRAINED:
            return f"{head}: variant `{info.variant.name}` is not trained ({info.note or 'no checkpoint in ' + display_path(info.folder)}), so no seeds"
        if info.spec.weights is Weights.RANDOM_INIT:
            return f"{head}: no committed seed of `{info.variant.name}` (it runs a random init), so no seed spread"
        return (f"{head}: no committed zoo seed of `{info.variant.name}` in {display_path(info.folder)} (the toggles "
                f"load `{display_path(info.spec.checkpoint)}`), so no seed spread")
    if len(st.rows) == 1 and st.rows[0].state == SeedState.ALONE:
        return (f"{head}: 1 seed: spread unknown (one committed seed of `{info.variant.name}`; "
                "`python main.py queue` trains the others)")
    lines = [f"{head} · {st.n_frames} keyframes", "", "| seed | mAP | NDS |", "|---|---:|---:|"]
    for r in st.rows:
        name = f"{r.seed} (loaded)" if r.loaded else str(r.seed)
        if r.metrics is not None:
            cells = [_fmt(r.metrics.mean_ap), _fmt(r.metrics.nds)]
        elif r.state == SeedState.RUNNING:
            cells = [f"computing {r.frames_done}/{st.n_frames} …", ""]
        elif r.state == SeedState.FAILED:
            cells = ["failed", "–"]
        elif r.state == SeedState.ALONE:
            cells = ["not evaluated (no other usable seed)", ""]
        else:
            cells = ["queued …", ""]
        lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
    lines.append("")
    failed = [r for r in st.rows if r.state == SeedState.FAILED]
    lines += [f"⚠ seed {r.seed} failed: {_cell(r.error or 'unknown error')}  " for r in failed]
    done, n = st.evaluated, len(st.rows)
    if st.computing:
        lines.append(f"mean ± std over the seeds once every seed is evaluated ({len(done)}/{n} so far)")
    elif n == 1 and done:
        lines.append("1 seed: spread unknown")
    elif len(done) < 2:
        lines.append(f"{len(done)} of {n} seeds evaluated: spread unknown")
    else:
        of = f"{len(done)} of {n} seeds ({_seeds(failed)} failed)" if failed else f"{n} seeds"
        lines.append(f"**{of}**: mAP {_pm(st.mean_ap)}, NDS {_pm(st.nds)} (mean ± sample std)")
    if not any(r.loaded for r in st.rows) and info.spec.weights is Weights.CHECKPOINT:
        lines.append(f"  \nthe toggles load `{display_path(info.spec.checkpoint)}`, none of these seeds")
    return "\n".join(lines)


@dataclass
class _Job:
    """The block's current (scene, settings) and the evaluations of its seeds."""

    scene: str
    tokens: tuple[str, ...]
    settings: ModelSettings
    info: VariantInfo | None
    seeds: tuple[SeedCheckpoint, ...]
    problem: str | None = None  # the seeds could not be listed
    futures: dict[int, Future] = field(default_factory=dict)
    retries: dict[int, int] = field(default_factory=dict)

    def model(self, sc: SeedCheckpoint) -> Path | None:
        """The seed's `SceneMetricsCache` / `InferenceKey` model: None for the toggles' own checkpoint."""
        return None if sc.loaded else sc.checkpoint


class SeedSpreadRunner(EvaluationChain):
    """One tab's *Seeds* block: `show(scene, settings)` evaluates every committed seed of the setting's variant on
    the scene, one after the other (cached ones are there at once). `on_change()` is called (from evaluation
    threads, without this runner's lock) whenever a seed's progress or result changes; `status()` says what
    there is. Never raises from a worker thread; a failure is its seed's row."""

    THREAD_NAME = "seed-spread-next"

    def __init__(self, worker: InferenceWorker, scene_metrics: SceneMetricsCache, zoo: ModelRunner,
                 load_frame: Callable[[str], Frame], on_change: Callable[[], None] = lambda: None):
        self._worker = worker
        self._cache = scene_metrics
        self._zoo = zoo
        self._load_frame = load_frame
        super().__init__(on_change)  # its generation is bumped by show / stop
        self._job: _Job | None = None
        self._owner = object()  # this job's background model runs (cancelled when the tab moves on)

    def show(self, scene: str, tokens: Sequence[str], settings: ModelSettings) -> None:
        """The tab's scene and setting now; the same as before changes nothing."""
        s, tokens = settings.canonical(), tuple(tokens)
        with self._lock:
            job = self._job
            if job is not None and (job.scene, job.tokens, job.settings) == (scene, tokens, s):
                return
            self._cancel()
            self._generation += 1
            try:
                info, seeds, problem = self._zoo.describe_variant(s.variant), self._zoo.seed_checkpoints(s.variant), None
            except Exception as e:  # e.g. the toggles' own checkpoint's JSON is unreadable: the block says so
                log.exception("seed spread: cannot list the seeds of %s", s.variant.name)
                info, seeds, problem = None, (), f"{type(e).__name__}: {e}"
            self._job = _Job(scene, tokens, s, info, seeds, problem)
            self._start_next(self._generation)
        self._notify()

    def stop(self) -> None:
        with self._lock:
            self._cancel()
            self._generation += 1
            self._job = None

    def _cancel(self) -> None:
        self._worker.cancel_background(self._owner)
        self._owner = object()

    # ----- what there is -----

    def status(self) -> SeedSpread | None:
        with self._lock:
            job = self._job
            if job is None:
                return None
            n = len(job.tokens)
            rows = []
            for sc in job.seeds:
                if sc.checkpoint is None:
                    rows.append(SeedRow(sc.seed, sc.folder, False, SeedState.FAILED, error=sc.problem))
                    continue
                fut = job.futures.get(sc.seed)
                alone = sum(c.checkpoint is not None for c in job.seeds) < 2
                row = SeedRow(sc.seed, sc.folder, sc.loaded, SeedState.ALONE if alone else SeedState.QUEUED)
                if fut is not None and not fut.done():
                    done = self._cache.progress(job.scene, job.settings, job.model(sc))
                    row = SeedRow(sc.seed, sc.folder, sc.loaded, SeedState.RUNNING, frames_done=done[0] if done else 0)
                elif fut is not None:
                    err = fut.exception()
                    if err is None:
                        row = SeedRow(sc.seed, sc.folder, sc.loaded, SeedState.DONE, fut.result(), frames_done=n)
                    elif not (isinstance(err, CancelledError) and job.retries.get(sc.seed, 0) < CANCELLED_RETRIES):
                        row = SeedRow(sc.seed, sc.folder, sc.loaded, SeedState.FAILED,
                                      error=f"{type(err).__name__}: {err}" if str(err) else type(err).__name__)
                rows.append(row)
            return SeedSpread(job.scene, job.settings, job.info, tuple(rows), n, job.problem)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until every seed is evaluated or failed (tests, benchmarks)."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            st = self.status()
            if st is not None and not st.computing:
                return True
            if t_end is not None and time.monotonic() > t_end:
                return False
            time.sleep(0.05)

    # ----- the chain of evaluations -----

    def _start_next(self, generation: int) -> None:
        """(Under the lock.) Start the first seed without a result; its end starts the next."""
        job = self._job
        if generation != self._generation or job is None:
            return
        if sum(sc.checkpoint is not None for sc in job.seeds) < 2:
            return  # one seed has no spread: no background scene evaluation on every toggle for it
        for sc in job.seeds:
            if sc.checkpoint is None:
                continue
            fut = job.futures.get(sc.seed)
            if fut is not None:
                if not fut.done():
                    return  # running: its end continues the chain
                if not self._retry(job, sc.seed, fut):
                    continue
            fut = self._cache.evaluate(job.scene, job.settings, job.tokens, self._load_frame,
                                       self._predictor(job, sc, generation), self._progress(generation),
                                       model=job.model(sc))
            job.futures[sc.seed] = fut
            if not fut.done():
                fut.add_done_callback(lambda f, g=generation: self._one_done(g))
                return

    def _retry(self, job: _Job, seed: int, fut: Future) -> bool:
        """A seed's evaluation is started again when it ended cancelled by someone else, a few times."""
        if isinstance(fut.exception(), CancelledError) and job.retries.get(seed, 0) < CANCELLED_RETRIES:
            job.retries[seed] = job.retries.get(seed, 0) + 1
            return True
        return False

    def _predictor(self, job: _Job, sc: SeedCheckpoint, generation: int) -> Callable[[str], object]:
        owner, settings, checkpoint = self._owner, job.settings, job.model(sc)

        def predict(token: str):
            with self._lock:
                if generation != self._generation:
                    raise CancelledError()  # the tab moved on: give the evaluation up
            # The toggles' own model's frames are what the tab browses: worth the cache. Another seed's are not.
            return self._worker.background(InferenceKey.of(token, settings, checkpoint), Priority.SEEDS, owner=owner,
                                           store=sc.loaded).result()

        return predict

    def _progress(self, generation: int) -> Callable[[int, int], None]:
        def progress(i: int, n: int) -> None:
            if generation == self._generation:
                self._notify()

        return progress

