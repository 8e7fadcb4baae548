"""The ``[web]`` service: the operator's page and ``/metrics`` over HTTP (aiohttp).

Served on ``bind``:``port`` (127.0.0.1:8380 by default). Endpoints:

- ``GET /`` the page (and ``/page.js``); ``GET /api/status`` (``status`` plus ``login``,
  ``controls``), ``GET /api/history`` (the last 20 cycles), ``GET /api/plots`` (two inline SVGs),
  ``GET /frame.jpg[?after=KEY]`` (the camera view, :mod:`rigd.web.view`; 204 when
  the frame is still the one named by the ``X-Frame-Key`` given before), ``GET /metrics``;
- ``GET /api/live``: a websocket pushing state events, the status and the camera view to
  the page (:mod:`rigd.web.live`); the page sends its E-STOP on it (``{"cmd": "estop"}``,
  answered by ``{"type": "estop", …}``: the reply of ``/api/estop``), no connection to set up;
- ``POST /api/estop``: no login, the socket's e-stop path (``Host.estop_from``);
- ``POST /api/login`` (``{"password": …}``), ``POST /api/logout``;
- ``POST /api/command/start|abort|reset``: a live session and the page's own origin, then
  ``Host.command`` with the socket's checks; a refusal is HTTP 409 with the socket's
  ``{"error": {"code", "message"}}``.

A bind beyond loopback needs ``password_hash`` and either TLS (``tls_cert``/``tls_key``) or
``behind_proxy = true`` (a reverse proxy terminating TLS; README).

A slow or hostile browser cannot delay ``estop``: HTTP runs on the daemon's loop but every
handler is short and non-blocking (frames are encoded on a thread of their own); a request
body is at most ``max_request_bytes``, a request line or header at most 8 KiB; every
connection is closed ``connection_lifetime_s`` after it opened (a page's websocket
``stream_lifetime_s``: the page reconnects), and at ``max_connections`` a new connection
closes the oldest, so a client holding connections open keeps nobody out for long
(:class:`ConnectionGuard`).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import ssl
import time
from collections.abc import Awaitable, Callable
from typing import Any, ClassVar, Self

from aiohttp import WSMsgType, web
from aiohttp.web_protocol import RequestHandler
from pydantic import Field, model_validator

from rigd.errors import CommandError
from rigd.services import Host, Service
from rigd.settings import Settings
from rigd.web import auth, page, plots
from rigd.web.live import MAX_MSG_BYTES, Live, Viewer, dumps, serve_viewer
from rigd.web.metrics import LiveCollector, Metrics
from rigd.web.view import FrameEncoder, frame_key

log = logging.getLogger("rigd.web")

COOKIE = "rigd_session"
CONTROL_COMMANDS = ("start", "abort", "reset")


class WebSettings(Settings):
    """``[web]``: where the page is served, its login and its bounds."""

    bind: str = "127.0.0.1"
    #: TCP port; 0 takes any free one (tests; the log names it).
    port: int = Field(default=8380, ge=0, le=65535)
    #: PBKDF2 hash of the login password (``python -m rigd.web.auth``); without it the
    #: page offers no start/abort/reset (the E-STOP needs no login).
    password_hash: str | None = None
    session_s: float = Field(default=8 * 3600.0, gt=0, le=7 * 86400.0)
    tls_cert: str | None = None
    tls_key: str | None = None
    #: A reverse proxy in front terminates TLS (required beyond loopback without tls_cert).
    behind_proxy: bool = False
    max_request_bytes: int = Field(default=4096, ge=256, le=1 << 20)
    max_connections: int = Field(default=64, ge=4, le=4096)
    connection_lifetime_s: float = Field(default=15.0, gt=0, le=600)
    jpeg_quality: int = Field(default=70, ge=10, le=95)
    #: The camera view pushed to the pages at most this many frames a second.
    stream_fps: float = Field(default=5.0, gt=0, le=30)
    #: A page's websocket is closed this long after it opened (the page reconnects).
    stream_lifetime_s: float = Field(default=300.0, gt=0, le=86400)
    #: A push to a page that takes longer closes its websocket (a stalled browser).
    write_timeout_s: float = Field(default=5.0, gt=0, le=60)

    @model_validator(mode="after")
    def _beyond_loopback(self) -> Self:
        if self.password_hash is not None:
            auth.parse_hash(self.password_hash)
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together")
        if not _loopback(self.bind):
            if self.password_hash is None:
                raise ValueError(f"bind {self.bind} is beyond loopback: set password_hash")
            if self.tls_cert is None and not self.behind_proxy:
                raise ValueError(f"bind {self.bind} is beyond loopback: set tls_cert/tls_key "
                                 "or behind_proxy = true (a reverse proxy terminating TLS)")
        return self


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ConnectionGuard:
    """Wraps aiohttp's protocol factory: bounds how long and how many connections live."""

    def __init__(self, factory: web.Server, limit: int, lifetime_s: float,
                 stream_lifetime_s: float | None = None) -> None:
        self.factory = factory
        self.limit = limit
        self.lifetime_s = lifetime_s
        self.stream_lifetime_s = stream_lifetime_s or lifetime_s
        self.opened: dict[RequestHandler, float] = {}
        #: Connections that became a page's websocket: ``stream_lifetime_s`` for them.
        self.streams: set[RequestHandler] = set()
        #: Connections closed for their age, and to make room for a new one.
        self.expired = 0
        self.evicted = 0

    def __call__(self) -> RequestHandler:
        """A new connection's handler, after closing the oldest if at the limit."""
        self.prune()
        while len(self.opened) >= self.limit:
            oldest = min(self.opened, key=self.opened.__getitem__)
            self.close(oldest)
            self.evicted += 1
        proto = self.factory()
        self.opened[proto] = time.monotonic()
        return proto

    def prune(self) -> None:
        """Forget closed connections; close those past their lifetime."""
        now = time.monotonic()
        for proto, t0 in list(self.opened.items()):
            transport = proto.transport
            if transport is None or transport.is_closing():
                if t0 < now - 0.5:  # not one the loop is still connecting
                    self.opened.pop(proto, None)
                    self.streams.discard(proto)
            elif now - t0 > (self.stream_lifetime_s if proto in self.streams
                             else self.lifetime_s):
                self.close(proto)
                self.expired += 1

    def close(self, proto: RequestHandler) -> None:
        """Close one connection now (its age, room for a new one, or shutdown)."""
        self.opened.pop(proto, None)
        self.streams.discard(proto)
        transport = proto.transport
        if transport is not None:
            transport.abort()

    async def sweep(self) -> None:
        """Prune twice a lifetime (at least every second) until cancelled."""
        while True:
            await asyncio.sleep(min(1.0, self.lifetime_s / 2))
            self.prune()


class WebService(Service):
    """The page and ``/metrics``."""

    settings_model: ClassVar[type[Settings]] = WebSettings

    def __init__(self, name: str, settings: Settings, host: Host) -> None:
        super().__init__(name, settings, host)
        assert isinstance(settings, WebSettings)
        self.s = settings
        self.metrics = Metrics(host)
        self.sessions = auth.Sessions(settings.session_s)
        self.frames = FrameEncoder(settings.jpeg_quality)
        self.live = Live(host, self.frames, settings.stream_fps)
        self.metrics.registry.register(LiveCollector(self.live))
        self.guard: ConnectionGuard | None = None
        #: ``http(s)://host:port`` once serving; set with :attr:`serving`.
        self.url = ""
        self.serving = asyncio.Event()

    async def run(self) -> None:
        """Serve until cancelled."""
        s = self.s
        runner = web.AppRunner(self.app(), handle_signals=False, access_log=None,
                               keepalive_timeout=min(5.0, s.connection_lifetime_s),
                               max_line_size=8190, max_field_size=8190, max_headers=64,
                               shutdown_timeout=1.0)
        await runner.setup()
        assert runner.server is not None
        self.guard = ConnectionGuard(runner.server, s.max_connections, s.connection_lifetime_s,
                                     s.stream_lifetime_s)
        tls = self._tls()
        loop = asyncio.get_running_loop()
        server = await loop.create_server(self.guard, s.bind, s.port, ssl=tls, backlog=128)
        port = server.sockets[0].getsockname()[1]
        self.url = f"{'https' if tls else 'http'}://{s.bind}:{port}"
        tasks = [asyncio.create_task(self.metrics.follow(), name="web-metrics"),
                 asyncio.create_task(self.live.follow(), name="web-live"),
                 asyncio.create_task(self.guard.sweep(), name="web-guard")]
        log.info("web: serving %s", self.url)
        self.serving.set()
        try:
            await asyncio.Event().wait()
        finally:
            self.serving.clear()
            server.close()
            for t in tasks:
                t.cancel()
            for proto in list(self.guard.opened):
                self.guard.close(proto)
            try:
                await asyncio.wait_for(runner.cleanup(), 2.0)
            except (TimeoutError, OSError) as exc:
                log.warning("web: shutdown of the HTTP server: %s", exc or "timed out")
            self.live.close()
            self.frames.close()

    def _tls(self) -> ssl.SSLContext | None:
        if self.s.tls_cert is None or self.s.tls_key is None:
            return None
        ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        ctx.load_cert_chain(self.s.tls_cert, self.s.tls_key)
        return ctx

    def app(self) -> web.Application:
        """The routes (see the module's docstring)."""
        app = web.Application(client_max_size=self.s.max_request_bytes)
        app.add_routes([
            web.get("/", self.page), web.get("/page.js", self.script),
            web.get("/api/status", self.api_status),
            web.get("/api/history", self.api_history), web.get("/api/plots", self.api_plots),
            web.get("/frame.jpg", self.frame), web.get("/metrics", self.metrics_text),
            web.get("/api/live", self.live_socket),
            web.post("/api/estop", self.estop), web.post("/api/login", self.login),
            web.post("/api/logout", self.logout),
            web.post("/api/command/{cmd}", self.control),
        ])
        return app

    # -- reading ---------------------------------------------------------------------------
    async def page(self, request: web.Request) -> web.Response:
        """The page."""
        return web.Response(text=page.HTML, content_type="text/html",
                            headers={"Cache-Control": "no-store",
                                     "Content-Security-Policy": page.CSP})

    async def script(self, request: web.Request) -> web.Response:
        """The page's script."""
        return web.Response(text=page.JS, content_type="application/javascript",
                            headers={"Cache-Control": "no-store"})

    async def api_status(self, request: web.Request) -> web.Response:
        """``status`` and what the browser may do."""
        st = self.host.status()
        st["login"] = self._logged_in(request)
        st["controls"] = self.s.password_hash is not None
        return _json(st)

    async def api_history(self, request: web.Request) -> web.Response:
        """The last 20 cycles."""
        return _json({"cycles": await self.host.journal.history(20)})

    async def api_plots(self, request: web.Request) -> web.Response:
        """Time per phase and placement error over the last 20 cycles, as SVG."""
        rows = await self.host.journal.history(20)
        return _json({"phases": plots.phase_bars(rows), "errors": plots.error_line(rows)})

    async def frame(self, request: web.Request) -> web.Response:
        """The camera view as a JPEG (204 before the first frame)."""
        snap = self.host.camera_view()
        key = frame_key(snap) if snap is not None else ""
        if snap is None or request.query.get("after") == key:  # nothing new
            return web.Response(status=204, headers={"Cache-Control": "no-store"})
        data = await self.frames.jpeg(snap)
        return web.Response(body=data, content_type="image/jpeg",
                            headers={"Cache-Control": "no-store", "X-Frame-Key": key,
                                     "X-Frame-Seq": str(snap.frame.seq)})

    async def live_socket(self, request: web.Request) -> web.StreamResponse:
        """The page's websocket: state events, status and the camera view pushed
        (:mod:`rigd.web.live`); the page's own origin only (a websocket has no CORS)."""
        if not _same_origin(request):
            return _error(403, "forbidden", "live view from another origin")
        ws = web.WebSocketResponse(max_msg_size=MAX_MSG_BYTES, heartbeat=None,
                                   autoping=True)
        await ws.prepare(request)
        if self.guard is not None and isinstance(request.protocol, RequestHandler):
            self.guard.streams.add(request.protocol)
        viewer = Viewer(lambda: self._logged_in(request), self.s.password_hash is not None)
        self.live.join(viewer)
        writer = asyncio.create_task(serve_viewer(ws, viewer, self.s.write_timeout_s),
                                     name="web-viewer")
        try:
            await _read_until_closed(ws, writer, lambda: self._ws_estop(request, viewer))
        finally:
            self.live.leave(viewer)
            writer.cancel()
            await ws.close()
        return ws

    async def _ws_estop(self, request: web.Request, viewer: Viewer) -> None:
        """The E-STOP sent on the page's websocket: the socket's path, as ``/api/estop``."""
        reply = await self.host.estop_from(f"web page ({request.remote})")
        viewer.send(dumps({"type": "estop", **reply}))

    async def metrics_text(self, request: web.Request) -> web.Response:
        """The Prometheus text format."""
        return web.Response(body=self.metrics.render(),
                            headers={"Content-Type": "text/plain; version=0.0.4; "
                                     "charset=utf-8"})

    # -- acting ----------------------------------------------------------------------------
    async def estop(self, request: web.Request) -> web.Response:
        """The e-stop: no login, no body needed, the socket's path."""
        reply = await self.host.estop_from(f"web page ({request.remote})")
        return _json(reply)

    async def login(self, request: web.Request) -> web.Response:
        """Check the password; set the session cookie."""
        stored = self.s.password_hash
        if stored is None:
            return _error(403, "no_login", "no password_hash in [web]: the page is read-only")
        if not _same_origin(request):
            return _error(403, "forbidden", "login from another origin")
        try:
            body = await request.json()
            password = body["password"]
            if not isinstance(password, str):
                raise TypeError
        except (ValueError, KeyError, TypeError):
            return _error(400, "bad_args", 'send {"password": "…"}')
        if not await asyncio.to_thread(auth.check_password, password, stored):
            log.warning("web: failed login from %s", request.remote)
            return _error(403, "forbidden", "wrong password")
        resp = _json({"login": True})
        resp.set_cookie(COOKIE, self.sessions.new(), httponly=True, samesite="Strict",
                        secure=self._tls() is not None or self.s.behind_proxy,
                        max_age=int(self.s.session_s))
        log.info("web: login from %s", request.remote)
        return resp

    async def logout(self, request: web.Request) -> web.Response:
        """End the session."""
        self.sessions.end(request.cookies.get(COOKIE))
        resp = _json({"login": False})
        resp.del_cookie(COOKIE)
        return resp

    async def control(self, request: web.Request) -> web.Response:
        """start / abort / reset after login, with the socket's checks."""
        cmd = request.match_info["cmd"]
        if cmd not in CONTROL_COMMANDS:
            return _error(404, "unknown_command", f"unknown command {cmd!r}")
        if not self._logged_in(request):
            return _error(401, "login_required", f"{cmd} needs a login")
        if not _same_origin(request):
            return _error(403, "forbidden", f"{cmd} from another origin")
        try:
            reply = await self.host.command(cmd, {}, f"web page ({request.remote})")
        except CommandError as exc:
            return _error(409, exc.code, exc.message)
        return _json(reply)

    def _logged_in(self, request: web.Request) -> bool:
        return self.s.password_hash is not None and self.sessions.valid(
            request.cookies.get(COOKIE))


def _same_origin(request: web.Request) -> bool:
    """A browser's POST names its Origin: it must be this server (a page elsewhere cannot
    drive the rig with the operator's cookie); a client without one (curl) is let through."""
    origin = request.headers.get("Origin")
    if origin is None:
        return True
    return origin.split("://", 1)[-1] == request.host


async def _read_until_closed(ws: web.WebSocketResponse, writer: asyncio.Task[None],
                             estop: Callable[[], Awaitable[None]]) -> None:
    """Read what the page sends until it closes or the writer ends: ``estop`` runs for
    each ``{"cmd": "estop"}``, anything else is ignored."""
    reader = asyncio.ensure_future(_read(ws, estop))
    try:
        await asyncio.wait({reader, writer}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        reader.cancel()


async def _read(ws: web.WebSocketResponse, estop: Callable[[], Awaitable[None]]) -> None:
    async for msg in ws:
        if msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
            return
        if msg.type == WSMsgType.TEXT and _is_estop(msg.data):
            await estop()


def _is_estop(text: str) -> bool:
    try:
        data = json.loads(text)
    except ValueError:
        return False
    return isinstance(data, dict) and data.get("cmd") == "estop"


def _json(data: Any, status: int = 200) -> web.Response:
    return web.Response(text=dumps(data), status=status,
                        content_type="application/json", headers={"Cache-Control": "no-store"})


def _error(status: int, code: str, message: str) -> web.Response:
    return _json({"error": {"code": code, "message": message}}, status)
