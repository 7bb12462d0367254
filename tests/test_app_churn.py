"""Tabs that open and close at once leak nothing, and malformed websocket messages log one line.

viser runs its connect and disconnect callbacks on a thread pool, so a tab closed while its session is still
being built gets its disconnect callback first. The churn test opens and closes 200 browser-less tabs
(viser's websocket protocol, `HeadlessTab`), many of them within milliseconds, beside two that stay open:
afterwards the app holds exactly two sessions, no other `ViewerSession` is alive, the warm-up has two
listeners, and RSS is bounded. Prints the figures.
"""

from __future__ import annotations

import gc
import logging
import os
import threading
import time

import msgspec
import numpy as np
import pytest
from app_fixtures import HeadlessTab, _camera_message, tiny_zoo
from drive_factory import write_tiny_dataset

from app.frame_source import open_dataset
from app.server import InspectionApp
from app.viewer_session import ViewerSession

CYCLES = int(os.environ.get("LIRAFUSION_CHURN_CYCLES", "200"))
THREADS = 4
KEEP_OPEN = 2
WAIT_S = 120
# RSS growth allowed over the churn: each leaked session of the tiny preset holds a few MB (its scene, panels,
# runners), so 200 leaks overshoot this, while allocator noise stays well inside it.
MAX_RSS_GROWTH_MB = 150


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _alive_sessions() -> int:
    gc.collect()
    return sum(isinstance(o, ViewerSession) for o in gc.get_objects())


def _wait(cond, timeout: float = WAIT_S) -> bool:
    t_end = time.monotonic() + timeout
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.05)
    return cond()


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("churn"), n_scenes=1, n_keyframes=2)
    zoo = tiny_zoo(root)
    a = InspectionApp(open_dataset(root, drive.version, zoo.input_config), zoo, port=0)
    a.start()
    a.ctx.warmup.wait(WAIT_S)
    yield a
    a.stop()


def _open_close(url: str, hold_s: float) -> None:
    import viser
    from websockets.sync.client import connect

    ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                 open_timeout=30)
    try:
        ws.send(_camera_message())
        time.sleep(hold_s)
    finally:
        ws.close()


def _churn(app: InspectionApp, n: int, seed: int) -> None:
    """n open/close cycles over THREADS threads: most closed within 50 ms, some after their session is up."""
    rng = np.random.default_rng(seed)
    holds = np.where(rng.random(n) < 0.8, rng.uniform(0.0, 0.05, n), rng.uniform(0.2, 0.6, n))
    errors: list[BaseException] = []

    def run(part):
        for h in part:
            try:
                _open_close(app.url, float(h))
            except BaseException as e:  # noqa: BLE001 - reported below
                errors.append(e)

    threads = [threading.Thread(target=run, args=(holds[i::THREADS],)) for i in range(THREADS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[:3]


def test_fast_open_close_leaks_no_session(app):
    tabs = [HeadlessTab(app.url).__enter__() for _ in range(KEEP_OPEN)]
    try:
        assert _wait(lambda: len(app.sessions) == KEEP_OPEN)
        _churn(app, 20, seed=1)  # the allocator's working set: sessions were built and freed before the baseline
        assert _wait(lambda: app.open_sessions() == KEEP_OPEN)
        gc.collect()
        rss0, t0 = _rss_mb(), time.monotonic()
        _churn(app, CYCLES, seed=2)
        churn_s = time.monotonic() - t0
        settled = _wait(lambda: app.open_sessions() == KEEP_OPEN and len(app.server.get_clients()) == KEEP_OPEN)
        assert settled, f"{app.open_sessions()} sessions for {len(app.server.get_clients())} open sockets"
        assert len(app.sessions) == KEEP_OPEN
        assert _alive_sessions() == KEEP_OPEN  # the closed tabs' sessions are garbage: nothing holds them
        assert len(app.ctx.warmup._listeners) == KEEP_OPEN  # each closed session unsubscribed
        growth = _rss_mb() - rss0
        print(f"{CYCLES} open/close cycles in {churn_s:.1f} s: {app.open_sessions()} sessions for "
              f"{KEEP_OPEN} open tabs, RSS {rss0:.0f} -> {rss0 + growth:.0f} MB")
        assert growth < MAX_RSS_GROWTH_MB
    finally:
        for t in tabs:
            t.__exit__(None, None, None)
    assert _wait(lambda: app.open_sessions() == 0)


def _send_on_fresh_tab(app: InspectionApp, payload_of) -> None:
    """A new tab (its session up) sends one message, then closes."""
    import viser
    from websockets.sync.client import connect

    before = set(app.sessions)
    ws = connect(app.url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
    try:
        ws.send(_camera_message())
        assert _wait(lambda: set(app.sessions) - before)
        (cid,) = set(app.sessions) - before
        ws.send(payload_of(app.sessions[cid]))
        time.sleep(0.5)
    finally:
        ws.close()
    assert _wait(lambda: not (set(app.sessions) - before))


def _update(handle, value) -> bytes:
    return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})


MALFORMED = {
    "not msgpack": lambda s: b"\xc1garbage",
    "not a message": lambda s: msgspec.msgpack.encode([1, 2]),
    "no type": lambda s: msgspec.msgpack.encode({"uuid": "x"}),
    "unknown type": lambda s: msgspec.msgpack.encode({"type": "NoSuchMessage"}),
    "missing fields": lambda s: msgspec.msgpack.encode({"type": "GuiUpdateMessage"}),
    "text frame": lambda s: "hello",
    "unknown property": lambda s: msgspec.msgpack.encode(
        {"type": "GuiUpdateMessage", "uuid": s.panels.model.radar._impl.uuid, "updates": {"no_such": 1}}),
    "slider text": lambda s: _update(s.panels.frames.frame, "abc"),
    "threshold list": lambda s: _update(s.panels.model.threshold, [1, 2]),
    "unknown scene": lambda s: _update(s.panels.frames.scene, "no such scene"),
    "fps NaN": lambda s: _update(s.panels.frames.fps, float("nan")),
}


def test_malformed_messages_log_one_line(app, caplog, capfd):
    caplog.set_level(logging.INFO)
    for name, payload in MALFORMED.items():
        _send_on_fresh_tab(app, payload)
    gc.collect()  # asyncio reports a failed task's exception when the task is collected
    time.sleep(0.5)
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err
    problems = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert all(r.exc_info is None and "\n" not in r.getMessage() for r in problems), [r.getMessage() for r in problems]
    # One line per message that was not a valid edit (the NaN fps is refused too): no more, no fewer.
    assert len(problems) == len(MALFORMED), [r.getMessage() for r in problems]
    assert app.open_sessions() == 0
    # The server still serves: a new tab gets a session.
    with HeadlessTab(app.url):
        assert _wait(lambda: len(app.sessions) == 1)
