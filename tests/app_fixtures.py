"""Test support: a headless "tab" that connects to a viser server without a browser.

It speaks just enough of viser's websocket protocol to be a client -- the version subprotocol and one
camera message (viser counts a client as connected once its first camera pose arrives) -- and drains
whatever the server sends, so the server runs `on_client_connect` and builds a real per-client session
exactly as for a browser tab. `set_value` sends what a browser sends when a widget changes.
"""

from __future__ import annotations

import threading

import pytest

from app.context import AppContext
from app.frame_source import open_dataset
from app.models import ModelRunner
from lirafusion.zoo.variants import VARIANTS

# What the tests' tiny zoo backs by a random init: the six CenterHead variants. The TransHead's and the
# baselines' stay untrained there, so the same fixture shows both sides of every selector.
RANDOM_INIT = tuple(v.name for v in VARIANTS)


def tiny_zoo(root, **kw) -> ModelRunner:
    """The tiny preset over an empty zoo folder, the six CenterHead variants at random init."""
    return ModelRunner("tiny", zoo_dir=root / "no-zoo", random_init=RANDOM_INIT, **kw)


class HeadlessTab:
    """`with HeadlessTab(url): ...` keeps one websocket client connected for the block."""

    def __init__(self, url: str):
        self.url = url.replace("http://", "ws://").replace("https://", "wss://")
        self.received_bytes = 0
        self._ws = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> "HeadlessTab":
        import viser
        from websockets.sync.client import connect

        self._ws = connect(self.url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=30)
        self._ws.send(_camera_message())
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()
        return self

    def _drain(self) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                msg = self._ws.recv()
                self.received_bytes += len(msg)
        except (ConnectionClosed, OSError):
            return

    def set_value(self, handle, value) -> None:
        """A user's edit of the widget behind the server-side `handle` (its uuid is the wire name)."""
        import msgspec.msgpack
        from viser import _messages

        msg = _messages.GuiUpdateMessage(handle._impl.uuid, {"value": value})
        self._ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def __exit__(self, *exc) -> None:
        self._ws.close()
        if self._thread is not None:
            self._thread.join(timeout=10)


def _camera_message() -> bytes:
    """A msgpack'd `ViewerCameraMessage`: a 1280x720 view from (-20, 0, 15) looking at the origin."""
    import msgspec.msgpack
    from viser import _messages

    msg = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(-20.0, 0.0, 15.0), fov=1.0, near=0.01, far=1000.0,
        image_height=720, image_width=1280, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0),
    )
    return msgspec.msgpack.encode(msg.as_serializable_dict())


# Module fixtures the viewer tests share: import them into a test module that defines `dataset`
# (root, drive) and pytest finds them there.
@pytest.fixture(scope="module")
def ctx(dataset):
    """The tiny preset at random init over the module's dataset: no test depends on committed weights."""
    root, drive = dataset
    zoo = tiny_zoo(root)
    c = AppContext.create(open_dataset(root, drive.version, zoo.input_config), zoo)
    yield c
    c.close()


@pytest.fixture(scope="module")
def server():
    import viser

    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()
