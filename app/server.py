"""The one owner of the viser server: binds it, builds a `ViewerSession` per connecting tab, tears it down.

Binds 127.0.0.1 by default (viser's own default is 0.0.0.0: every interface). A tab's GUI and scene are
built in `on_client_connect` on that client's own handles, so tabs never share toggles.
"""

from __future__ import annotations

import logging
import threading
import time

import viser

from app.context import AppContext
from app.defaults import DEFAULT_HOST, DEFAULT_PORT
from app.frame_source import FrameSource
from app.models import ModelZoo
from app.viewer_session import ViewerSession

log = logging.getLogger(__name__)

APP_TITLE = "LiRaFusion inspector"


class InspectionApp:
    def __init__(self, source: FrameSource, zoo: ModelZoo, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
        self.ctx = AppContext.create(source, zoo)
        self.host, self.port = host, port
        self.server = None
        self.sessions: dict[int, ViewerSession] = {}
        self._lock = threading.Lock()
        self.connected = threading.Event()  # set on the first connection (tests, benchmarks)

    @property
    def url(self) -> str:
        port = self.server.get_port() if self.server is not None else self.port
        return f"http://{self.host}:{port}"

    def start(self) -> str:
        self.server = viser.ViserServer(host=self.host, port=self.port, label=APP_TITLE, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False, show_share_button=False)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        return self.url

    def _on_connect(self, client) -> None:
        try:
            session = ViewerSession(client, self.ctx, client_id=client.client_id)
        except Exception:  # one tab's failure must not take the server down
            log.exception("tab %d: building the viewer failed", client.client_id)
            return
        with self._lock:
            self.sessions[client.client_id] = session
        self.connected.set()
        log.info("tab %d connected (%d open)", client.client_id, len(self.sessions))

    def _on_disconnect(self, client) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()
        log.info("tab %d disconnected (%d open)", client.client_id, len(self.sessions))

    def stop(self) -> None:
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()
        if self.server is not None:
            self.server.stop()
        self.ctx.close()


def serve_forever(app: InspectionApp) -> None:
    """Start the app, print its URL, and block until Ctrl-C."""
    url = app.start()
    print(f"lirafusion inspector: open {url}", flush=True)  # the user's one line on the console
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        log.info("stopping")
    finally:
        app.stop()
