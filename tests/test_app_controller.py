"""The detection controller every frontend shares, without any GUI: the real `InferenceWorker` with a
predictor that blocks until released, so each test decides when a result arrives."""

from __future__ import annotations

import queue
import threading

import pytest

from lirafusion.config import FusionMode
from lirafusion.data.frame import Boxes
from lirafusion.model.timings import StageTimings

from app.controller import DetectionController, Slot, SlotChange
from app.inference import InferenceKey, InferenceWorker
from app.prediction import ModelSettings, Prediction

WAIT_S = 30
FULL, EARLY, MIDDLE = ModelSettings(True, FusionMode.FULL), ModelSettings(True, FusionMode.EARLY), ModelSettings(True, FusionMode.MIDDLE)


class HeldPredictor:
    """Each call records its key and blocks until `release()`; keys in `fail` raise."""

    def __init__(self, fail: frozenset[str] = frozenset()):
        self.calls: list[InferenceKey] = []
        self.fail = fail
        self._release = threading.Semaphore(0)
        self._started = threading.Semaphore(0)

    def __call__(self, key: InferenceKey) -> Prediction:
        self.calls.append(key)
        self._started.release()
        assert self._release.acquire(timeout=WAIT_S)
        if key.sample_token in self.fail:
            raise RuntimeError(f"corrupt frame {key.sample_token}")
        return Prediction(key.sample_token, key.settings, "stub", Boxes.empty(), None, StageTimings({"decode": 1.0}), 1, 0)

    def release(self, n: int = 1) -> None:
        for _ in range(n):
            self._release.release()

    def wait_started(self) -> None:
        assert self._started.acquire(timeout=WAIT_S)


@pytest.fixture
def predictor():
    return HeldPredictor(fail=frozenset({"bad"}))


@pytest.fixture
def worker(predictor):
    w = InferenceWorker(predictor)
    yield w
    predictor.release(20)
    w.close()


class Recorder:
    def __init__(self):
        self.changes: list[SlotChange] = []

    def __call__(self, change: SlotChange) -> None:
        self.changes.append(change)

    def shown(self, slot: Slot = Slot.A) -> list[tuple[str, ModelSettings] | None]:
        """Per change of `slot`: what it showed ((token, settings), or None when dropped or failed)."""
        return [None if c.prediction is None else (c.prediction.sample_token, c.prediction.settings)
                for c in self.changes if c.slot is slot]


def busy(worker: InferenceWorker, predictor: HeldPredictor):
    """Occupy the worker with another requester's run, so the next requests queue."""
    fut = worker.request("someone else", InferenceKey.of("blocker", FULL))
    predictor.wait_started()
    return fut


def test_shows_the_wanted_frame_and_drops_it_when_the_frame_changes(worker, predictor):
    rec = Recorder()
    c = DetectionController(worker, rec)
    c.set_settings(Slot.A, FULL)
    c.set_frame("t0")
    assert c.pending() == [Slot.A] and c.shown(Slot.A) is None
    predictor.release()
    assert c.wait_for_predictions(WAIT_S)
    assert c.shown(Slot.A).sample_token == "t0" and rec.shown() == [("t0", FULL)]
    c.set_frame("t1")
    # Dropped at once, before t1 is computed: no boxes of another frame stay up.
    assert c.shown(Slot.A) is None and rec.shown()[-1] is None
    predictor.release()
    assert c.wait_for_predictions(WAIT_S) and rec.shown() == [("t0", FULL), None, ("t1", FULL)]
    c.close()


def test_stale_results_are_never_shown(worker, predictor):
    rec = Recorder()
    c = DetectionController(worker, rec)
    c.set_frame("t0")
    predictor.wait_started()  # t0 / FULL is running
    c.set_settings(Slot.A, EARLY)  # the tab moved on while it runs
    predictor.release()  # t0 / FULL finishes: cached, not shown
    predictor.wait_started()
    assert c.shown(Slot.A) is None and rec.shown() == []
    assert worker.cached(InferenceKey.of("t0", FULL)) is not None
    predictor.release()
    assert c.wait_for_predictions(WAIT_S)
    assert rec.shown() == [("t0", EARLY)]
    # Back to the cached setting: shown at once, in this thread, without a model run.
    runs = worker.runs
    c.set_settings(Slot.A, FULL)
    assert c.shown(Slot.A).settings == FULL and worker.runs == runs and rec.shown()[-2:] == [None, ("t0", FULL)]
    c.close()


def test_latest_request_wins(worker, predictor):
    c = DetectionController(worker, Recorder())
    blocker = busy(worker, predictor)
    c.set_frame("t0")
    for s in (EARLY, MIDDLE, ModelSettings(False), FULL):
        c.set_settings(Slot.A, s)
    predictor.release(2)
    assert blocker.result(WAIT_S) and c.wait_for_predictions(WAIT_S)
    # The blocker, then only the last setting: the ones in between never ran.
    assert [(k.sample_token, k.settings) for k in predictor.calls] == [("blocker", FULL), ("t0", FULL)]
    c.close()


def test_slot_b_is_cancelled_when_compare_is_off(worker, predictor):
    rec = Recorder()
    c = DetectionController(worker, rec)
    blocker = busy(worker, predictor)
    c.set_frame("t0")
    c.set_settings(Slot.B, EARLY)
    assert set(c.pending()) == {Slot.A, Slot.B}
    c.set_settings(Slot.B, None)  # compare off before B ran
    assert c.pending() == [Slot.A] and c.wanted(Slot.B) is None
    predictor.release(2)
    assert blocker.result(WAIT_S) and c.wait_for_predictions(WAIT_S)
    assert worker.wait_idle(WAIT_S)
    assert InferenceKey.of("t0", EARLY) not in predictor.calls, "a cancelled B request must not run"
    # On again: B computes; off again: its boxes are dropped.
    c.set_settings(Slot.B, EARLY)
    predictor.release()
    assert c.wait_for_predictions(WAIT_S) and c.shown(Slot.B).settings == EARLY
    c.set_settings(Slot.B, None)
    assert c.shown(Slot.B) is None and rec.shown(Slot.B) == [("t0", EARLY), None]
    c.close()


def test_a_and_b_do_not_displace_each_other(worker, predictor):
    c = DetectionController(worker, Recorder())
    blocker = busy(worker, predictor)
    c.set_settings(Slot.B, EARLY)
    c.set_frame("t0")
    predictor.release(3)
    assert blocker.result(WAIT_S) and c.wait_for_predictions(WAIT_S)
    assert c.shown(Slot.A).settings == FULL and c.shown(Slot.B).settings == EARLY


def test_a_failure_is_reported_and_ends_the_wait(worker, predictor):
    rec = Recorder()
    c = DetectionController(worker, rec)
    c.set_frame("bad")
    predictor.release()
    assert c.wait_for_predictions(WAIT_S) is False
    assert isinstance(c.error(Slot.A), RuntimeError) and c.pending() == []
    assert isinstance(rec.changes[-1].error, RuntimeError) and rec.changes[-1].prediction is None
    c.set_frame("t0")  # the next frame clears the error
    assert c.error(Slot.A) is None
    predictor.release()
    assert c.wait_for_predictions(WAIT_S)


def test_dispatch_delivers_on_the_frontends_thread_and_checks_staleness_there(worker, predictor):
    posted: queue.Queue = queue.Queue()
    rec = Recorder()
    c = DetectionController(worker, rec, dispatch=posted.put)
    c.set_frame("t0")
    predictor.release()
    deliver = posted.get(timeout=WAIT_S)  # t0's result, not yet handed over
    assert c.shown(Slot.A) is None
    c.set_frame("t1")  # the GUI thread moved on before it ran the posted call
    deliver()
    assert c.shown(Slot.A) is None and rec.shown() == []
    predictor.release()
    posted.get(timeout=WAIT_S)()
    assert c.shown(Slot.A).sample_token == "t1" and rec.shown() == [("t1", FULL)]


def test_compute_and_prefetch_leave_the_slots_alone(worker, predictor):
    rec = Recorder()
    c = DetectionController(worker, rec)
    predictor.release(3)
    assert c.compute("t5", EARLY, timeout=WAIT_S).sample_token == "t5"
    c.set_frame("t0", upcoming=("t1",))
    assert c.wait_for_predictions(WAIT_S) and worker.wait_idle(WAIT_S)
    assert worker.cached(InferenceKey.of("t1", FULL)) is not None
    assert rec.shown() == [("t0", FULL)]


def test_closed_controller_ignores_late_results(worker, predictor):
    rec = Recorder()
    c = DetectionController(worker, rec)
    c.set_frame("t0")
    predictor.wait_started()
    c.close()
    predictor.release()
    assert worker.wait_idle(WAIT_S)
    assert rec.changes == [] and c.shown(Slot.A) is None
