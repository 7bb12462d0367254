"""Load: 8 browser-less tabs on one `InspectionApp`, each sending 200 random widget edits over viser's
websocket protocol (what a browser sends), concurrently. Every tab must end showing the prediction of its
last wanted key (or, for a variant the tests' zoo leaves untrained, saying so and waiting for nothing), with
no error logged and memory bounded. Prints the figures the closing note quotes.

`LIRAFUSION_LOAD_STEPS` sets the edits per tab (default 200).
"""

from __future__ import annotations

import logging
import os
import resource
import threading
import time

import numpy as np
import pytest
from app_fixtures import HeadlessTab, tiny_zoo
from drive_factory import write_tiny_dataset

from app.client_state import ClientState
from app.controller import Slot
from app.frame_source import open_dataset
from app.prediction import ModelSettings
from app.server import InspectionApp
from lirafusion.config import FusionMode, GateMode, HeadKind

CLIENTS = 8
STEPS = int(os.environ.get("LIRAFUSION_LOAD_STEPS", "200"))
WAIT_S = 120
# Peak RSS growth allowed over the run: tiny models, a 6-frame dataset and 8 tabs' scenes need far less.
MAX_RSS_GROWTH_MB = 1500


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("load"), n_scenes=2, n_keyframes=3, rain_scene=1)
    zoo = tiny_zoo(root)  # random init: no committed weights needed
    a = InspectionApp(open_dataset(root, drive.version, zoo.input_config), zoo, port=0)
    a.start()
    yield a
    a.stop()


def _connect(app: InspectionApp, n: int):
    """n tabs, each paired with the server-side session it got (tabs connect one at a time to pair them)."""
    tabs, sessions = [], []
    for _ in range(n):
        before = set(app.sessions)
        tab = HeadlessTab(app.url).__enter__()
        t_end = time.monotonic() + WAIT_S
        while set(app.sessions) == before and time.monotonic() < t_end:
            time.sleep(0.02)
        (new,) = set(app.sessions) - before
        tabs.append(tab)
        sessions.append(app.sessions[new])
    return tabs, sessions


def _wait(cond, timeout: float = WAIT_S) -> bool:
    t_end = time.monotonic() + timeout
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.02)
    return cond()


def _drive(tab: HeadlessTab, session, seed: int, out: dict) -> None:
    """STEPS random toggles and frame steps, a few ms apart; records the last values sent."""
    rng = np.random.default_rng(seed)
    st = ClientState()
    radar, head, fusion, gate, frame = st.model.radar, st.model.head, st.model.fusion, st.model.gate, st.frame_index
    n_frames = len(session.ctx.source.scenes[session.state.scene_index].sample_tokens)
    p = session.panels
    for _ in range(STEPS):
        what = rng.integers(5)
        if what == 0:
            radar = bool(rng.integers(2))
            tab.set_value(p.model.radar, radar)
        elif what == 1:
            fusion = list(FusionMode)[rng.integers(len(FusionMode))]
            tab.set_value(p.model.fusion, fusion.value)
        elif what == 2:
            gate = list(GateMode)[rng.integers(len(GateMode))]
            tab.set_value(p.model.gate, gate.value)
        elif what == 3:
            head = list(HeadKind)[rng.integers(len(HeadKind))]
            tab.set_value(p.model.head, head.value)
        else:
            frame = int(np.clip(frame + rng.choice((-1, 1)), 0, n_frames - 1))
            tab.set_value(p.frames.frame, frame)
        time.sleep(rng.uniform(0.0, 0.004))  # a fast user, not a flood
    out[seed] = (ModelSettings(radar, fusion, gate, head), frame)


def test_eight_tabs_toggling_at_once(app, caplog, capfd):
    worker = app.ctx.worker
    rss0, peak0 = _rss_mb(), _peak_rss_mb()
    tabs, sessions = _connect(app, CLIENTS)
    try:
        for i, (tab, s) in enumerate(zip(tabs, sessions)):  # half the tabs browse the rainy scene
            s.panels.model.threshold.value = 0.0
            tab.set_value(s.panels.frames.scene, app.ctx.source.scenes[i % 2].label)
        assert _wait(lambda: all(s.state.scene_index == i % 2 for i, s in enumerate(sessions)))
        runs0, hits0 = worker.runs, worker.hits
        final: dict[int, tuple[ModelSettings, int]] = {}
        threads = [threading.Thread(target=_drive, args=(tab, s, i, final)) for i, (tab, s) in enumerate(zip(tabs, sessions))]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        sent_s = time.perf_counter() - t0
        assert len(final) == CLIENTS

        def arrived(s, want, frame) -> bool:
            # The head is the last one sent unless a `query` fusion overrode it later (the tab's head widget
            # then shows the override): the state agrees with its widget and is its variant's own.
            m = s.state.model
            return ((m.radar, m.fusion, m.gate, s.state.frame_index) == (want.radar, want.fusion, want.gate, frame)
                    and m.head.value == s.panels.model.head.value and m == m.normalized())

        for i, s in enumerate(sessions):
            want, frame = final[i]
            assert _wait(lambda s=s, want=want, frame=frame: arrived(s, want, frame)), \
                f"tab {i}: the last edits never arrived: {s.state.model}, frame {s.state.frame_index}, not {want}, {frame}"
        for i, s in enumerate(sessions):
            if not s.ctx.zoo.spec(s.state.model).runnable:  # untrained in the tests' zoo: nothing to wait for
                assert s.controller.settings(Slot.A) is None and not s.controller.pending(), f"tab {i}"
                assert "not trained" in s.status.content and s.controller.shown(Slot.A) is None
                continue
            assert s.controller.wait_for_predictions(WAIT_S), f"tab {i}: its last toggle was never answered"
            shown = s.controller.shown(Slot.A)
            assert shown.settings == s.state.model.canonical() and shown.sample_token == s.current_token()
            assert s.frame.sample_token == s.current_token()
        settled_s = time.perf_counter() - t0
    finally:
        for tab in tabs:
            tab.__exit__(None, None, None)

    rss1, peak1 = _rss_mb(), _peak_rss_mb()
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not errors, f"errors logged under load: {[r.getMessage() for r in errors[:5]]}"
    captured = capfd.readouterr()
    assert "Traceback" not in captured.err + captured.out, "a viser callback raised:\n" + captured.err[-3000:]
    assert worker.failures == 0
    runs, hits = worker.runs - runs0, worker.hits - hits0
    edits = CLIENTS * STEPS
    with capfd.disabled():
        print(f"\nload: {CLIENTS} tabs x {STEPS} edits = {edits} in {sent_s:.1f} s ({edits / sent_s:.0f} edits/s sent), "
              f"all answered after {settled_s:.1f} s ({edits / settled_s:.0f} edits/s end to end); "
              f"worker: {runs} model runs, {hits} cache hits; "
              f"RSS {rss0:.0f} -> {rss1:.0f} MB, peak {peak0:.0f} -> {peak1:.0f} MB")
    assert peak1 - peak0 < MAX_RSS_GROWTH_MB and rss1 - rss0 < MAX_RSS_GROWTH_MB
