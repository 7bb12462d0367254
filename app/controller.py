"""One frontend's detections, GUI-free: what each slot wants, what it shows, and the rule between the two.

Every frontend (a browser tab, the Open3D window, the headless renderer) has one `DetectionController`.
Slot A is the frontend's model setting, slot B the A/B compare setting (None while compare is off). The
wanted key of a slot is (current frame, canonical settings); a result is shown only while its key is
still the wanted one, and the moment the wanted key changes the slot's shown prediction is dropped, so
no boxes of an old frame or setting stay on screen while the new ones compute. The frontend learns of
every change through one callback, `on_change(SlotChange)`, and only draws.

Threads: results arrive on the worker thread; `dispatch` moves them to the frontend's thread (the
Open3D window posts them to its GUI thread; viser draws from any thread). State changes and callbacks
run under `lock`, which a frontend shares when it guards its own state with it.
"""

from __future__ import annotations

import functools
import itertools
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from enum import Enum

from app.inference import InferenceKey, InferenceWorker
from app.prediction import ModelSettings, Prediction


class Slot(str, Enum):
    """A frontend's two predictions; the values name their scene nodes (`/boxes/pred`, `/boxes/pred_b`)."""

    A = "pred"  # the frontend's setting
    B = "pred_b"  # the A/B compare setting


@dataclass(frozen=True)
class SlotChange:
    """What a slot shows now: a prediction, or nothing (its wanted key changed, or it failed: `error`)."""

    slot: Slot
    prediction: Prediction | None
    error: BaseException | None = None


OnChange = Callable[[SlotChange], None]
Dispatch = Callable[[Callable[[], None]], None]

_requester_ids = itertools.count()


def _call(fn: Callable[[], None]) -> None:
    fn()


class DetectionController:
    def __init__(
        self, worker: InferenceWorker, on_change: OnChange | None = None, lock: threading.RLock | None = None,
        dispatch: Dispatch = _call,
    ):
        """`on_change` None: a frontend that only waits or computes (the headless renderer)."""
        self._worker = worker
        self._on_change = on_change or (lambda change: None)
        self._dispatch = dispatch
        self._lock = lock if lock is not None else threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._id = next(_requester_ids)
        self._token: str | None = None
        self._settings: dict[Slot, ModelSettings | None] = {Slot.A: ModelSettings(), Slot.B: None}
        self._want: dict[Slot, InferenceKey | None] = {Slot.A: None, Slot.B: None}
        self._shown: dict[Slot, Prediction] = {}
        self._errors: dict[Slot, BaseException] = {}
        self._cached: dict[Slot, bool] = {}  # whether the slot's wanted key was in the worker's cache when asked
        self._closed = False
        self.requested_at = time.perf_counter()  # when a wanted key last changed (latency benchmark)

    # ----- what the frontend wants -----

    def set_frame(self, sample_token: str, upcoming: Sequence[str] = ()) -> None:
        """Want this frame's detections in every active slot; prefetch slot A's of `upcoming` frames."""
        with self._lock:
            self._token = sample_token
            for slot in Slot:
                self._update(slot)
            settings = self._settings[Slot.A]
            if upcoming and settings is not None:
                self._worker.prefetch([InferenceKey.of(t, settings) for t in upcoming])

    def set_settings(self, slot: Slot, settings: ModelSettings | None) -> None:
        """A slot's model setting; None switches the slot off (cancels its request, drops its boxes)."""
        with self._lock:
            self._settings[slot] = settings
            self._update(slot)

    def settings(self, slot: Slot) -> ModelSettings | None:
        with self._lock:
            return self._settings[slot]

    # ----- what it shows -----

    def shown(self, slot: Slot) -> Prediction | None:
        with self._lock:
            return self._shown.get(slot)

    def wanted(self, slot: Slot) -> InferenceKey | None:
        with self._lock:
            return self._want[slot]

    def was_cached(self, slot: Slot) -> bool:
        """Whether the slot's current request was answered from the cache (no model run for it)."""
        with self._lock:
            return self._cached.get(slot, False)

    def error(self, slot: Slot) -> BaseException | None:
        with self._lock:
            return self._errors.get(slot)

    def pending(self) -> list[Slot]:
        """Active slots still computing."""
        with self._lock:
            return [s for s in Slot if self._want[s] is not None and s not in self._shown and s not in self._errors]

    def wait_for_predictions(self, timeout: float = 60.0) -> bool:
        """True once every active slot shows its wanted prediction; False on a failure or the timeout.

        Never call it from the thread `dispatch` delivers on: that thread would wait for itself.
        """
        with self._cv:
            self._cv.wait_for(lambda: self._closed or not self.pending(), timeout)
            active = [s for s in Slot if self._want[s] is not None]
            return bool(active) and all(s in self._shown for s in active)

    def compute(self, sample_token: str, settings: ModelSettings, timeout: float | None = None) -> Prediction:
        """Blocking: one frame's prediction through the shared worker and cache, touching no slot
        (scene metrics, the headless renderer)."""
        return self._worker.compute(InferenceKey.of(sample_token, settings), timeout)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._cv.notify_all()
        for slot in Slot:
            self._worker.cancel(self._requester(slot))

    # ----- the protocol -----

    def _requester(self, slot: Slot) -> tuple[int, Slot]:
        """The worker's requester: one per (controller, slot), so A and B never displace each other."""
        return self._id, slot

    def _update(self, slot: Slot) -> None:
        """(Under the lock.) Request the slot's wanted key when it changed, dropping what it showed."""
        s = self._settings[slot]
        key = None if s is None or self._token is None else InferenceKey.of(self._token, s)
        if self._closed or key == self._want[slot] and slot not in self._errors:
            return
        self._want[slot] = key
        self._errors.pop(slot, None)
        self.requested_at = time.perf_counter()
        if self._shown.pop(slot, None) is not None:
            self._on_change(SlotChange(slot, None))
        self._cv.notify_all()
        if key is None:
            self._worker.cancel(self._requester(slot))
            return
        fut = self._worker.request(self._requester(slot), key)
        self._cached[slot] = fut.done()
        fut.add_done_callback(functools.partial(self._on_done, slot, key))  # runs now when cached

    def _on_done(self, slot: Slot, key: InferenceKey, fut: Future) -> None:
        if not fut.cancelled():  # cancelled: a newer request of this slot displaced it
            self._dispatch(functools.partial(self._deliver, slot, key, fut))

    def _deliver(self, slot: Slot, key: InferenceKey, fut: Future) -> None:
        with self._lock:
            if self._closed or self._want[slot] != key or slot in self._shown:
                return  # stale: the frontend moved on; the result stays in the worker's cache
            err = fut.exception()
            if err is None:
                self._shown[slot] = fut.result()
            else:
                self._errors[slot] = err
            self._cv.notify_all()
            self._on_change(SlotChange(slot, self._shown.get(slot), err))
