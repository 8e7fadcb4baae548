"""A small local OCPP 2.0.1 central system for ``rigd demo --ocpp`` (the ``ocpp`` library's
central-system side on 127.0.0.1): it accepts one station, answers its calls as a plain CSMS
would, starts a charge with RequestStartTransaction, and prints every message both ways.

Not a CSMS to run a network with: no persistence, no authentication, one station.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import json
import socket
from collections.abc import Callable
from typing import Any

from ocpp.routing import on
from ocpp.v201 import ChargePoint, call, call_result
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds") \
        .replace("+00:00", "Z")


class _Side(ChargePoint):
    def __init__(self, ident: str, ws: ServerConnection, csms: DemoCsms) -> None:
        super().__init__(ident, ws, response_timeout=30)
        self.csms = csms

    async def route_message(self, raw_msg: str | bytes) -> None:
        msg = json.loads(raw_msg)
        if msg[0] == 2:
            self.csms.show("→", msg[2], msg[3])
            self.csms.seen.append((msg[2], msg[3]))
            self.csms.arrived.set()
        await super().route_message(raw_msg)

    @on("BootNotification")
    def _boot(self, **_: Any) -> call_result.BootNotification:
        return call_result.BootNotification(current_time=_now(), interval=60,
                                            status="Accepted")

    @on("Heartbeat")
    def _heartbeat(self, **_: Any) -> call_result.Heartbeat:
        return call_result.Heartbeat(current_time=_now())

    @on("StatusNotification")
    def _status(self, **_: Any) -> call_result.StatusNotification:
        return call_result.StatusNotification()

    @on("TransactionEvent")
    def _tx(self, **_: Any) -> call_result.TransactionEvent:
        return call_result.TransactionEvent()

    @on("Authorize")
    def _authorize(self, **_: Any) -> call_result.Authorize:
        return call_result.Authorize(id_token_info={"status": "Accepted"})

    @on("SecurityEventNotification")
    def _security(self, **_: Any) -> call_result.SecurityEventNotification:
        return call_result.SecurityEventNotification()


class DemoCsms:
    """The demo's CSMS; ``show(direction, action, payload)`` prints a message."""

    def __init__(self, printer: Callable[[str], None] = print) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port: int = s.getsockname()[1]
        self.printer = printer
        self.station: _Side | None = None
        self.seen: list[tuple[str, dict[str, Any]]] = []
        self.arrived = asyncio.Event()
        self._server: Server | None = None

    @property
    def url(self) -> str:
        """The URL a station connects to."""
        return f"ws://127.0.0.1:{self.port}/ocpp"

    def show(self, arrow: str, action: str, payload: dict[str, Any]) -> None:
        """Print one message, the parts a person reads."""
        if action == "TransactionEvent":  # the parts a person reads: what, which, how much
            info = payload.get("transactionInfo", {})
            values = [sv for mv in payload.get("meterValue", []) for sv in mv["sampledValue"]]
            meter = ", ".join(f"{sv['measurand']} {sv['value']} "
                              f"{sv.get('unitOfMeasure', {}).get('unit', '')}" for sv in values)
            self.printer(f"  ocpp {arrow} {action} {payload.get('eventType')} seqNo "
                         f"{payload.get('seqNo')} {info.get('transactionId')} "
                         f"trigger {payload.get('triggerReason')}"
                         + (f" stoppedReason {info['stoppedReason']}"
                            if "stoppedReason" in info else "") + (f": {meter}" if meter else ""))
            return
        text = json.dumps(payload, separators=(",", ":"))
        self.printer(f"  ocpp {arrow} {action} {text[:160]}{'…' if len(text) > 160 else ''}")

    async def _serve(self, ws: ServerConnection) -> None:
        self.station = _Side(ws.request.path.rsplit("/", 1)[-1] if ws.request else "?", ws,
                             self)
        with contextlib.suppress(ConnectionClosed):
            await self.station.start()

    async def __aenter__(self) -> DemoCsms:
        self._server = await serve(self._serve, "127.0.0.1", self.port,
                                   subprotocols=["ocpp2.0.1"])  # type: ignore[list-item]
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    async def until(self, pred: Callable[[], bool]) -> None:
        """Wait until ``pred()`` holds (the caller bounds the wait)."""
        while not pred():
            self.arrived.clear()
            await self.arrived.wait()

    async def remote_start(self) -> str:
        """RequestStartTransaction for the connected station; its answer's status."""
        assert self.station is not None
        req = call.RequestStartTransaction(id_token={"id_token": "DEMO", "type": "Central"},
                                           remote_start_id=1)
        self.show("←", "RequestStartTransaction", {"idToken": {"idToken": "DEMO"},
                                                   "remoteStartId": 1})
        res = await self.station.call(req, suppress=False)
        self.show("→", "RequestStartTransaction (answer)", {"status": res.status})
        return str(res.status)
