"""The one owner of the viser server: binds it, builds a `ViewerSession` per connecting tab, tears it down.

Binds 127.0.0.1 by default (viser's own default is 0.0.0.0: every interface). A tab's GUI and scene are
built in `on_client_connect` on that client's own handles, so tabs never share toggles.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import threading
import time

import viser

from app.context import AppContext
from app.defaults import DEFAULT_HOST, DEFAULT_PORT, MAX_PORT
from app.frame_source import FrameSource
from app.models import ModelRunner
from app.viewer_session import ViewerSession
from lirafusion.errors import LiraFusionError

log = logging.getLogger(__name__)

APP_TITLE = "LiRaFusion inspector"


class BindError(LiraFusionError):
    """A host or port the server cannot bind."""


def _addresses(host: str, port: int) -> list[tuple]:
    try:
        return [(info[0], info[4]) for info in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)]
    except (socket.gaierror, UnicodeError) as e:
        raise BindError(f"--host {host}: cannot resolve it ({e})") from None


def _binds(host: str, port: int) -> OSError | None:
    """None if every address of `host` binds `port` now, else the error of the first that does not."""
    for family, addr in _addresses(host, port):
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's server binds
            try:
                s.bind(addr)
            except OSError as e:
                return e
    return None


def check_bind(host: str, port: int) -> int:
    """The port the server will take: `port`, else the next free one as viser would take it.

    viser retries port + 1 forever on any bind error, so a host that can never be bound (not one of
    this machine's addresses) or no free port up to 65535 would hang its start: refuse those here.
    """
    error = _binds(host, 0)
    if error is not None:
        raise BindError(f"--host {host}: cannot bind it ({error.strerror or error}); use an address of this machine")
    first_error = None
    for candidate in range(port, MAX_PORT + 1):
        error = _binds(host, candidate)
        if error is None:
            return candidate
        first_error = first_error or error
    raise BindError(f"--host {host} --port {port}: no port from {port} to {MAX_PORT} binds ({first_error.strerror})")


def is_loopback(host: str) -> bool:
    """Every address `host` resolves to is this machine's loopback."""
    return all(ipaddress.ip_address(addr[0].split("%")[0]).is_loopback for _, addr in _addresses(host, 0))


class InspectionApp:
    def __init__(self, source: FrameSource, zoo: ModelRunner, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 warmup: bool = True, live_ablation: bool = True):
        """`warmup`: build and run every zoo model once at start (background); `live_ablation`: whether a
        new tab's ablation panel starts evaluating the scene's variants at once."""
        self.ctx = AppContext.create(source, zoo, live_ablation=live_ablation)
        self.warmup = warmup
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
        if self.port and self.server.get_port() != self.port:
            log.warning("port %d could not be bound: the app is on port %d", self.port, self.server.get_port())
        if self.warmup:
            self.ctx.start_warmup()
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
