"""The e-stop bench's instrumented daemon: ``rigd`` with per-stage timestamps of each ``estop``.

    python bench/estop_trace.py TRACE.jsonl run --config … (the arguments of ``rigd``)

Runs ``rigd.cli.main`` with a few wrappers installed first (the runtime code carries no
tracing of its own), and appends one JSON line per ``estop`` to TRACE.jsonl, every time
CLOCK_MONOTONIC s (shared with the bench):

- ``t_line``: the server's client handed the ``estop`` line to the parser (socket read done);
- ``t_fan``: the daemon's estop began (the stop fan-out is created);
- ``lines``: per shared line (``drivers.line.Line``) and device: ``asked`` (urgent turn asked
  for), ``start`` (the line's thread began the job, or a ``hold`` got the line), ``end`` (the
  job returned — its reply read — or the hold was left);
- ``tx``: every ``serial.Serial.write`` during the stop (port, time, bytes): the bytes
  leaving for the wire (Dynamixel, Modbus RTU, CAN over serial);
- ``t_ack`` and ``t_reply`` (the reply built), from the daemon.

Instrumentation costs a few µs per stage; it is the bench's ``--trace`` mode only.
"""

from __future__ import annotations

import contextlib
import gc
import json
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import serial

from rigd import cli
from rigd.daemon import Daemon
from rigd.drivers.line import Line
from rigd.server import Client


class Trace:
    """The stages of the e-stop in progress (None between e-stops)."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.cur: dict[str, Any] | None = None
        self.mu = threading.Lock()
        #: device -> the line its turns last went through (any turn, urgent or not)
        self.owners: dict[str, str] = {}

    def begin(self, t: float) -> None:
        self.cur = {"t_line": t, "t_fan": None, "lines": [], "tx": [], "gc": []}

    def on_gc(self, phase: str, info: dict[str, int]) -> None:
        """gc.callbacks: each collection's (generation, start, end) during an e-stop, and the
        longest since the last e-stop."""
        now = time.monotonic()
        if phase == "start":
            self.gc_t = now
            return
        dt = now - getattr(self, "gc_t", now)
        self.gc_max = max(getattr(self, "gc_max", (0.0, 0, "")),
                          (dt, info["generation"], threading.current_thread().name))
        cur = self.cur
        if cur is not None:
            cur["gc"].append((info["generation"], self.gc_t, now))

    def line(self, name: str, device: str, kind: str, urgent: bool) -> dict[str, Any] | None:
        """Note ``device``'s line; a record of the stage times for an urgent turn taken
        during an e-stop (else None)."""
        self.owners[device] = name
        cur = self.cur
        if cur is None or not urgent:
            return None
        rec = {"line": name, "device": device, "kind": kind, "asked": time.monotonic(),
               "start": None, "end": None}
        with self.mu:
            cur["lines"].append(rec)
        return rec

    def dump(self, result: dict[str, Any]) -> None:
        cur, self.cur = self.cur, None
        if cur is None:
            return
        cur["t_ack"] = result.get("t_ack", {})
        cur["t_reply"] = time.monotonic()
        cur["owners"] = dict(self.owners)
        cur["gc_max_between"] = getattr(self, "gc_max", (0.0, 0, ""))
        cur["gc_frozen"] = gc.get_freeze_count()
        self.gc_max = (0.0, 0, "")
        with open(self.path, "a") as f:
            f.write(json.dumps(cur) + "\n")


def install(trace: Trace) -> None:
    """Wrap the stages' functions (server line, daemon estop, Line turns, serial writes)."""
    orig_line = Client.line

    async def line(self: Client, raw: bytes) -> None:
        if b"estop" in raw:
            trace.begin(time.monotonic())
        await orig_line(self, raw)

    orig_estop = Daemon.estop

    async def estop(self: Daemon, peer: Any = None) -> dict[str, Any]:
        if trace.cur is not None:
            trace.cur["t_fan"] = time.monotonic()
        result = await orig_estop(self, peer)
        trace.dump(result)
        return result

    orig_run = Line.run

    async def run(self: Line, fn: Callable[[], Any], device: str, what: str,
                  timeout_s: float, urgent: bool = False) -> Any:
        rec = trace.line(self.name, device, "run", urgent)
        if rec is None:
            return await orig_run(self, fn, device, what, timeout_s, urgent)

        def timed() -> Any:
            rec["start"] = time.monotonic()
            try:
                return fn()
            finally:
                rec["end"] = time.monotonic()

        return await orig_run(self, timed, device, what, timeout_s, urgent)

    orig_hold = Line.hold

    @contextlib.asynccontextmanager
    async def hold(self: Line, device: str, what: str, timeout_s: float,
                   urgent: bool = False) -> AsyncIterator[Any]:
        rec = trace.line(self.name, device, "hold", urgent)
        async with orig_hold(self, device, what, timeout_s, urgent) as pass_urgent:
            if rec is not None:
                rec["start"] = time.monotonic()
            try:
                yield pass_urgent
            finally:
                if rec is not None:
                    rec["end"] = time.monotonic()

    orig_write = serial.Serial.write

    def write(self: serial.Serial, data: Any) -> Any:
        cur = trace.cur
        if cur is not None:
            cur["tx"].append((str(self.port), time.monotonic(), len(data)))
        return orig_write(self, data)

    gc.callbacks.append(trace.on_gc)
    Client.line = line  # type: ignore[method-assign]
    Daemon.estop = estop  # type: ignore[method-assign]
    Line.run = run  # type: ignore[method-assign]
    Line.hold = hold  # type: ignore[method-assign]
    serial.Serial.write = write


if __name__ == "__main__":
    install(Trace(sys.argv[1]))
    sys.exit(cli.main(sys.argv[2:]))
