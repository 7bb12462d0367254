"""A tab's chain of scene evaluations, run one after another as background work: the ablation panel's
(`app.ablation.AblationRunner`) and the Seeds block's (`app.seed_spread.SeedSpreadRunner`).

A runner starts its next evaluation in `_start_next(generation)` (under `_lock`, returning at once when
`generation` is no longer current) and chains `_one_done` on that evaluation's end. The chain goes on on a
thread of its own, so a Future that completes as its callback is added never recurses into it; after
each step the listener `on_change` is told, and a failing listener is logged, never raised into a worker.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class EvaluationChain:
    THREAD_NAME = "evaluation-next"

    def __init__(self, on_change: Callable[[], None]):
        self._on_change = on_change
        self._lock = threading.RLock()
        self._generation = 0  # bumped when the runner moves on: callbacks of an older chain are ignored

    def _start_next(self, generation: int) -> None:
        raise NotImplementedError

    def _one_done(self, generation: int) -> None:
        # Where the evaluation finished (its thread), or at once for a finished one.
        threading.Thread(target=self._continue, args=(generation,), daemon=True, name=self.THREAD_NAME).start()

    def _continue(self, generation: int) -> None:
        with self._lock:
            self._start_next(generation)
        self._notify()

    def _notify(self) -> None:
        try:
            self._on_change()
        except Exception:
            log.exception("%s listener failed", type(self).__name__)
