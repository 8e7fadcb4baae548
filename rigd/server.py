"""The command socket: one JSON object per line over a Unix stream socket.

Request ``{"id": 7, "cmd": "start", "args": {...}}``; reply ``{"id": 7, "ok": true,
"result": {...}}`` or ``{"id": 7, "ok": false, "error": {"code": ..., "message": ...}}``;
after ``subscribe``, events ``{"event": "state", ...}``. A bare word on a line (``estop``) is
``{"cmd": "estop"}``. Lines are UTF-8, at most 64 KiB.

``estop`` is handled the moment its line is read — inline in the client's reader, never behind
another request — and is accepted from every peer. Other commands run as tasks of their own,
so a slow ``start`` never holds up the same client's ``estop``. ``start``, ``reset`` and an
``abort`` that would move a held rig are allowed only to peers whose SO_PEERCRED uid or gid the
config allows. Bad input gets an error reply and the connection stays usable; a client that
never reads its replies is dropped once its unread output passes the configured limit.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import socket
import struct
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from rigd.config import ServerSettings
from rigd.errors import CommandError, RigError

log = logging.getLogger("rigd.server")

MAX_LINE = 64 * 1024
COMMANDS = ("status", "start", "abort", "estop", "reset", "subscribe", "history", "version")
#: Commands that need an allowed peer (abort only when it would move a held rig; see daemon).
PRIVILEGED = frozenset({"start", "reset"})
#: Requests of one client running at once; more get a ``busy`` reply (estop never does).
MAX_INFLIGHT = 64


@dataclass(frozen=True)
class Peer:
    """Credentials of a connected client (SO_PEERCRED)."""

    pid: int
    uid: int
    gid: int

    def __str__(self) -> str:
        return f"uid={self.uid} gid={self.gid} pid={self.pid}"


Handler = Callable[[str, dict[str, Any], Peer], Awaitable[dict[str, Any]]]
EstopHandler = Callable[[Peer], Awaitable[dict[str, Any]]]
#: The ``status`` result, already JSON-encoded (the daemon caches it; see Server.status_json).
StatusJson = Callable[[], bytes]
Subscribe = Callable[[], "asyncio.Queue[dict[str, Any] | None]"]
Unsubscribe = Callable[["asyncio.Queue[dict[str, Any] | None]"], None]


def peer_credentials(sock: socket.socket) -> Peer:
    """Read SO_PEERCRED of a connected Unix socket."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return Peer(pid, uid, gid)


class Server:
    """Serves the command protocol on a Unix socket."""

    def __init__(self, settings: ServerSettings, path: str, mode: int, handler: Handler,
                 estop: EstopHandler, subscribe: Subscribe, unsubscribe: Unsubscribe,
                 status_json: StatusJson | None = None) -> None:
        self.settings = settings
        #: Fast path for ``status``: answered inline from pre-encoded bytes, so a client flood
        #: of ``status`` costs a write per request and cannot starve the devices' I/O.
        self.status_json = status_json
        self.path = path
        self.mode = mode
        self.handler = handler
        self.estop = estop
        self.subscribe = subscribe
        self.unsubscribe = unsubscribe
        self._server: asyncio.AbstractServer | None = None
        self._clients: set[Client] = set()
        self.daemon_uid = os.getuid()

    def allowed(self, peer: Peer) -> bool:
        """Whether ``peer`` may start cycles and reset latches."""
        s = self.settings
        return ((s.allow_daemon_user and peer.uid == self.daemon_uid)
                or peer.uid in s.allow_uids or peer.gid in s.allow_gids)

    async def start(self) -> None:
        """Bind the socket (replacing a stale socket file, never another kind of file)."""
        if os.path.lexists(self.path):  # noqa: ASYNC240 - one stat at start-up
            if not _is_socket(self.path):
                raise CommandError("socket", f"{self.path} exists and is not a socket")
            if await _socket_alive(self.path):
                raise CommandError("socket", f"another daemon is serving {self.path}")
            os.unlink(self.path)
        parent = os.path.dirname(self.path) or "."
        if not os.path.isdir(parent):  # noqa: ASYNC240
            raise CommandError("socket", f"socket folder {parent} does not exist")
        self._server = await asyncio.start_unix_server(self._serve, path=self.path,
                                                       limit=MAX_LINE + 2)
        os.chmod(self.path, self.mode)

    async def close(self) -> None:
        """Stop accepting, drop every client, remove the socket file (only if this server
        bound it: a daemon that failed to start must not unlink another daemon's socket)."""
        if self._server is None:
            return
        self._server.close()
        for c in list(self._clients):
            c.drop("daemon stopping")
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._server.wait_closed(), 2.0)
        self._server = None
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    @property
    def client_count(self) -> int:
        """Connected clients."""
        return len(self._clients)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        try:
            peer = peer_credentials(sock)
        except OSError:
            peer = Peer(-1, -1, -1)
        client = Client(self, reader, writer, peer)
        if len(self._clients) >= self.settings.max_clients:
            client.send({"id": None, "ok": False, "error": {
                "code": "busy", "message": f"too many clients ({self.settings.max_clients})"}})
            client.drop("too many clients")
            return
        self._clients.add(client)
        try:
            await client.run()
        finally:
            self._clients.discard(client)


def _is_socket(path: str) -> bool:
    import stat
    return stat.S_ISSOCK(os.lstat(path).st_mode)


async def _socket_alive(path: str) -> bool:
    try:
        _, w = await asyncio.wait_for(asyncio.open_unix_connection(path), 0.5)
    except (OSError, TimeoutError):
        return False
    w.close()
    return True


class Client:
    """One connection: reads lines, dispatches requests, writes replies and events."""

    def __init__(self, server: Server, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter, peer: Peer) -> None:
        self.server = server
        self.reader = reader
        self.writer = writer
        self.peer = peer
        self.tasks: set[asyncio.Task[None]] = set()
        self.closed = False
        self.events: asyncio.Queue[dict[str, Any] | None] | None = None
        self.event_task: asyncio.Task[None] | None = None

    # -- output ---------------------------------------------------------------------------
    def send(self, obj: dict[str, Any]) -> None:
        """Queue one line; a client that lets its output pile up is dropped."""
        if self.closed:
            return
        self.send_bytes(json.dumps(obj, separators=(",", ":"), default=_jsonable).encode()
                        + b"\n")

    def send_bytes(self, data: bytes) -> None:
        """Queue one encoded line (see :meth:`send`)."""
        if self.closed:
            return
        try:
            self.writer.write(data)
        except (ConnectionError, RuntimeError):
            self.drop("write failed")
            return
        transport = self.writer.transport
        if transport.get_write_buffer_size() > self.server.settings.max_send_buffer_bytes:
            self.drop("client does not read its replies")

    def drop(self, why: str) -> None:
        """Close the connection (the daemon carries on)."""
        if self.closed:
            return
        self.closed = True
        log.info("dropping client %s: %s", self.peer, why)
        if self.events is not None:
            self.server.unsubscribe(self.events)
        self.writer.transport.abort()
        for t in self.tasks:
            t.cancel()
        if self.event_task is not None:
            self.event_task.cancel()

    def error(self, rid: Any, code: str, message: str) -> None:
        """Send an error reply."""
        self.send({"id": rid, "ok": False, "error": {"code": code, "message": message}})

    # -- input ----------------------------------------------------------------------------
    async def run(self) -> None:
        """Read lines until the client goes away."""
        buf = b""
        discarding = False
        try:
            while not self.closed:
                chunk = await self.reader.read(65536)
                if not chunk:
                    break
                buf += chunk
                while True:
                    nl = buf.find(b"\n")
                    if nl < 0:
                        if len(buf) > MAX_LINE:
                            if not discarding:
                                self.error(None, "line_too_long",
                                           f"line longer than {MAX_LINE} bytes; discarded")
                            discarding = True
                            buf = b""
                        break
                    line, buf = buf[:nl], buf[nl + 1:]
                    if discarding:
                        discarding = False
                        continue
                    if len(line) > MAX_LINE:
                        self.error(None, "line_too_long", f"line longer than {MAX_LINE} bytes")
                        continue
                    await self.line(line)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            if self.tasks:
                await asyncio.gather(*self.tasks, return_exceptions=True)
            self.drop("disconnected")

    async def line(self, raw: bytes) -> None:
        """Parse and dispatch one line."""
        raw = raw.strip()
        if not raw:
            return
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            self.error(None, "bad_utf8", f"line is not UTF-8 (byte {exc.start})")
            return
        rid: Any = None
        if text.isascii() and text.replace("_", "").isalpha():
            cmd, args = text.lower(), {}
        else:
            try:
                req = json.loads(text)
            except (json.JSONDecodeError, RecursionError) as exc:
                self.error(None, "bad_json", f"not JSON: {exc}")
                return
            if not isinstance(req, dict):
                self.error(None, "bad_request", "a request is a JSON object")
                return
            rid = req.get("id")
            if not (rid is None or (isinstance(rid, (int, str)) and not isinstance(rid, bool))):
                self.error(None, "bad_request", "id must be an integer or a string")
                return
            raw_cmd = req.get("cmd")
            args = req.get("args", {})
            if not isinstance(raw_cmd, str):
                self.error(rid, "bad_request", "cmd must be a string")
                return
            cmd = raw_cmd
            if not isinstance(args, dict):
                self.error(rid, "bad_args", "args must be an object")
                return
            extra = set(req) - {"id", "cmd", "args"}
            if extra:
                self.error(rid, "bad_request", f"unknown fields: {', '.join(sorted(extra))}")
                return
        if cmd not in COMMANDS:
            self.error(rid, "unknown_command", f"unknown command {cmd!r} (commands: "
                       f"{', '.join(COMMANDS)})")
            return
        if cmd == "estop":
            # inline, before anything else this client sent later, never queued
            log.warning("estop from %s", self.peer)
            result = await self.server.estop(self.peer)
            self.send({"id": rid, "ok": True, "result": result})
            return
        if cmd == "status" and not args and self.server.status_json is not None:
            log.debug("status from %s", self.peer)  # debug: status is polled
            rid_json = json.dumps(rid).encode()
            self.send_bytes(b'{"id":' + rid_json + b',"ok":true,"result":'
                            + self.server.status_json() + b"}\n")
            return
        log.info("%s from %s", cmd, self.peer)
        if cmd in PRIVILEGED and not self.server.allowed(self.peer):
            self.error(rid, "forbidden", f"{cmd} is not allowed for uid {self.peer.uid} "
                       f"gid {self.peer.gid} (see [server] in the config)")
            return
        if cmd == "subscribe":
            self.start_events(rid)
            return
        if len(self.tasks) >= MAX_INFLIGHT:
            self.error(rid, "busy", f"more than {MAX_INFLIGHT} requests in flight")
            return
        task = asyncio.create_task(self.request(rid, cmd, args))
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)

    async def request(self, rid: Any, cmd: str, args: dict[str, Any]) -> None:
        """Run one command and send its reply."""
        try:
            result = await self.server.handler(cmd, args, self.peer)
        except CommandError as exc:
            self.error(rid, exc.code, exc.message)
        except RigError as exc:
            self.error(rid, exc.code, str(exc))
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug answers the client and leaves the daemon running
            log.exception("command %s failed", cmd)
            self.error(rid, "internal", f"internal error: {exc!r}")
        else:
            self.send({"id": rid, "ok": True, "result": result})

    def start_events(self, rid: Any) -> None:
        """Send every later event to this client."""
        if self.events is None:
            self.events = self.server.subscribe()
            self.event_task = asyncio.create_task(self._forward(self.events))
        self.send({"id": rid, "ok": True, "result": {"subscribed": True}})

    async def _forward(self, q: asyncio.Queue[dict[str, Any] | None]) -> None:
        while not self.closed:
            ev = await q.get()
            if ev is None:
                self.drop("event queue overflow")
                return
            self.send(ev)


def _jsonable(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
