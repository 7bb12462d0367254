"""The first run: the server answers before its data is ready (the demo is generated behind it), a tab
connected meanwhile shows the progress and gets its viewer when the data is ready, and a failed load ends
`serve_forever` with its error."""

from __future__ import annotations

import threading
import time

import pytest
from app_fixtures import HeadlessTab, tiny_zoo
from drive_factory import write_tiny_dataset

from app.frame_source import open_dataset
from app.server import InspectionApp, Loading, serve_forever
from lirafusion.errors import DatasetError

WAIT_S = 120


def _wait(cond, timeout: float = WAIT_S) -> bool:
    t_end = time.monotonic() + timeout
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.05)
    return cond()


def test_a_tab_waits_with_progress_then_gets_its_viewer(tmp_path):
    root, drive = write_tiny_dataset(tmp_path, n_scenes=1, n_keyframes=2)
    zoo = tiny_zoo(root)
    release = threading.Event()

    def load():
        assert release.wait(WAIT_S)
        return open_dataset(root, drive.version, zoo.input_config)

    app = InspectionApp(None, zoo, port=0, warmup=False, load=load, loading=lambda: Loading("**first run**: 1/2", 0.5))
    app.start()
    try:
        with HeadlessTab(app.url):
            assert _wait(lambda: len(app._waiting) == 1)
            (client, (md, bar)) = next(iter(app._waiting.values()))
            assert "first run" in md.content and bar.value == pytest.approx(50.0)
            assert not app.sessions and not app.ready.is_set()
            release.set()
            assert _wait(lambda: len(app.sessions) == 1)  # the same tab, now with its viewer
            session = next(iter(app.sessions.values()))
            assert session.controller.wait_for_predictions(WAIT_S)
            assert not app._waiting
        assert _wait(lambda: app.open_sessions() == 0)
    finally:
        app.stop()


def test_a_failed_load_ends_serving_with_its_error(tmp_path):
    zoo = tiny_zoo(tmp_path)

    def load():
        raise DatasetError("--dataroot /nowhere: no such folder")

    app = InspectionApp(None, zoo, port=0, warmup=False, load=load)
    with pytest.raises(DatasetError, match="no such folder"):
        serve_forever(app)
