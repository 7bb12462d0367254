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
import warnings
from collections.abc import Callable
from dataclasses import dataclass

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


class OneLineClientErrors(logging.Filter):
    """A tab's malformed websocket message as one log line, not a traceback.

    viser decodes a tab's messages in its connection handler (a message that does not decode ends the
    connection: websockets logs "connection handler failed") and applies GUI updates in event-loop tasks (a
    value that does not cast ends the task: asyncio logs "Task exception was never retrieved"). Both carry a
    full traceback of library code that says nothing the exception's own line does not.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        text = record.getMessage()
        if text == "connection handler failed":
            what = "a tab's connection closed on a malformed message"
        elif text.startswith("Task exception was never retrieved") and "_handle_incoming_message" in text:
            what = "a tab's message was ignored"
            exc = exc or _task_exception(text)
        else:
            return True
        record.msg, record.args = "%s: %s", (what, _one_line(exc))
        record.exc_info, record.exc_text, record.stack_info = None, None, None
        record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


def _one_line(exc) -> str:
    if isinstance(exc, BaseException):
        return f"{type(exc).__name__}: {exc}".splitlines()[0] if str(exc) else type(exc).__name__
    return str(exc or "unknown error")


def _task_exception(text: str) -> str:
    """The `exception=...` part of asyncio's task repr in its message."""
    i = text.find("exception=")
    return text[i + len("exception="):].rstrip(">").strip() if i >= 0 else "unknown error"


_CLIENT_ERROR_FILTER = OneLineClientErrors()


def quiet_client_errors() -> None:
    """Install `OneLineClientErrors` on the loggers that report a tab's malformed messages (idempotent)."""
    for name in ("websockets.server", "asyncio"):
        logger = logging.getLogger(name)
        if _CLIENT_ERROR_FILTER not in logger.filters:
            logger.addFilter(_CLIENT_ERROR_FILTER)
    # A tab closed while its session is built: the rest of the build goes to a closed connection, as it should.
    warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning)


@dataclass
class Loading:
    """What a tab shows while the app's data is prepared (the first run generates the demo): a line, a fraction."""

    text: str
    fraction: float


LOADING_REFRESH_S = 0.5


class InspectionApp:
    def __init__(self, source: FrameSource | None, zoo: ModelRunner, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 warmup: bool = True, live_ablation: bool = True,
                 load: Callable[[], FrameSource] | None = None, loading: Callable[[], Loading] | None = None):
        """`warmup`: build and run every zoo model once at start (background); `live_ablation`: whether a
        new tab's ablation panel starts evaluating the scene's variants at once.

        `source` None: `load()` opens it in the background once the server is up (the first run's demo
        generation), and until then every tab shows `loading()`; a failure there ends `serve_forever`."""
        self.ctx: AppContext | None = None
        self._zoo, self._live_ablation, self._load, self._loading = zoo, live_ablation, load, loading
        if source is not None:
            self.ctx = AppContext.create(source, zoo, live_ablation=live_ablation)
        elif load is None:
            raise ValueError("InspectionApp needs a source or a load()")
        self.ready = threading.Event()
        self.load_error: BaseException | None = None
        self._waiting: dict[int, tuple] = {}  # tabs connected before the data was ready: client, its loading widgets
        self.warmup = warmup
        self.host, self.port = host, port
        self.server = None
        self.sessions: dict[int, ViewerSession] = {}
        self._building: set[int] = set()  # client ids whose session is being built
        self._gone: set[int] = set()  # client ids that disconnected before their session was registered
        self._stopped = False
        self._lock = threading.Lock()
        self.connected = threading.Event()  # set on the first connection (tests, benchmarks)

    @property
    def url(self) -> str:
        port = self.server.get_port() if self.server is not None else self.port
        return f"http://{self.host}:{port}"

    def start(self) -> str:
        quiet_client_errors()
        self.server = viser.ViserServer(host=self.host, port=self.port, label=APP_TITLE, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False, show_share_button=False)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        if self.port and self.server.get_port() != self.port:
            log.warning("port %d could not be bound: the app is on port %d", self.port, self.server.get_port())
        if self.ctx is not None:
            self._ready()
        else:
            threading.Thread(target=self._load_in_background, name="app-load", daemon=True).start()
        return self.url

    def _ready(self) -> None:
        if self.warmup:
            self.ctx.start_warmup()
        with self._lock:
            self.ready.set()
            waiting, self._waiting = list(self._waiting.values()), {}
        for client, widgets in waiting:  # the tabs that watched the progress get their viewer now
            for w in widgets:
                try:
                    w.remove()
                except Exception:  # noqa: BLE001 - the tab closed meanwhile: its disconnect is handled
                    pass
            self._on_connect(client)

    def _load_in_background(self) -> None:
        t0 = time.monotonic()
        ticker = threading.Thread(target=self._show_loading, name="app-loading", daemon=True)
        ticker.start()
        try:
            source = self._load()
            self.ctx = AppContext.create(source, self._zoo, live_ablation=self._live_ablation)
        except BaseException as e:  # noqa: BLE001 - handed to serve_forever, which ends the command with it
            self.load_error = e
            self._show_loading(Loading(f"⚠ the app's data could not be opened: {e}", 0.0))
            return
        log.info("data ready after %.1f s", time.monotonic() - t0)
        self._ready()

    def _show_loading(self, final: Loading | None = None) -> None:
        """Refresh the waiting tabs' progress until the data is ready (or once, with `final`)."""
        while True:
            state = final or (self._loading() if self._loading is not None else Loading("preparing the data …", 0.0))
            with self._lock:
                widgets = [w for _, w in self._waiting.values()]
            for md, bar in widgets:
                try:
                    md.content = state.text
                    bar.value = float(min(max(state.fraction, 0.0), 1.0) * 100.0)
                except RuntimeError:  # removed: the tab got its viewer meanwhile
                    pass
            if final is not None or self.ready.wait(LOADING_REFRESH_S) or self.load_error is not None:
                return

    def _on_connect(self, client) -> None:
        """Build the tab's session. viser runs this and `_on_disconnect` on its thread pool, so a tab closed
        while its session is being built gets its disconnect first: the session is closed here then."""
        cid = client.client_id
        with self._lock:
            if cid in self._gone or self._stopped:
                self._gone.discard(cid)
                return  # closed before its session was started: nothing to build
            if not self.ready.is_set():
                # The data is being prepared: the tab shows the progress, and gets its viewer when ready.
                state = self._loading() if self._loading is not None else Loading("preparing the data …", 0.0)
                md = client.gui.add_markdown(state.text)
                bar = client.gui.add_progress_bar(state.fraction * 100.0, animated=False)
                self._waiting[cid] = (client, (md, bar))
                return
            self._building.add(cid)
        try:
            session = ViewerSession(client, self.ctx, client_id=cid)
        except Exception:  # one tab's failure must not take the server down
            with self._lock:
                self._building.discard(cid)
                self._gone.discard(cid)
            log.exception("tab %d: building the viewer failed", cid)
            return
        with self._lock:
            self._building.discard(cid)
            closed = cid in self._gone or self._stopped
            self._gone.discard(cid)
            if not closed:
                self.sessions[cid] = session
            n = len(self.sessions)
        if closed:
            session.close()
            log.info("tab %d closed while its viewer was built (%d open)", cid, n)
            return
        self.connected.set()
        log.info("tab %d connected (%d open)", cid, n)

    def _on_disconnect(self, client) -> None:
        cid = client.client_id
        with self._lock:
            session = self.sessions.pop(cid, None)
            if self._waiting.pop(cid, None) is not None:
                return  # it only watched the progress
            if session is None:
                # Its connect callback has not registered it yet (building, or not started): that callback
                # closes it (viser submits a client's connect before its disconnect).
                self._gone.add(cid)
            n = len(self.sessions)
        if session is not None:
            session.close()
        log.info("tab %d disconnected (%d open)", cid, n)

    def open_sessions(self) -> int:
        """Sessions alive: registered, or being built (tests)."""
        with self._lock:
            return len(self.sessions) + len(self._building)

    def stop(self) -> None:
        with self._lock:
            self._stopped = True  # a session still being built closes itself when done
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()
        if self.server is not None:
            self.server.stop()
        if self.ctx is not None:
            self.ctx.close()


def serve_forever(app: InspectionApp) -> None:
    """Start the app, print its URL, and block until Ctrl-C."""
    url = app.start()
    print(f"lirafusion inspector: open {url}", flush=True)  # the user's one line on the console
    try:
        while app.load_error is None:
            time.sleep(0.5)
        raise app.load_error
    except KeyboardInterrupt:
        log.info("stopping")
    finally:
        app.stop()
