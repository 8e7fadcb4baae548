"""Modbus servo drives and displacement sensor of the alignment platform (pymodbus 3.x, async).

Transports: Modbus TCP (``transport = "tcp"``, ``host``/``port``) and Modbus RTU on RS-485
(``transport = "rtu"``, ``serial_port``/``baudrate``/``parity``/``stopbits``). Several devices on
one RS-485 line or one TCP endpoint (a gateway) share one pymodbus client: :class:`SharedLine`
holds it, reference-counted in a per-endpoint registry, so the line is opened once, and its
:class:`~rigd.drivers.line.Line` serialises every transaction on it; a stop (``force``) goes
ahead of every queued transaction of every device on the line. A device that stops answering is
put on a short back-off (``offline_backoff_s``) during which its non-stop calls fail fast
without occupying the line, so a dead drive does not starve the live ones (its ``stop()``
always tries the line).

Timeouts are explicit: each attempt waits ``response_timeout_s`` and rigd repeats a request
``retries`` times itself (pymodbus's defaults, 3 s × 4, take ~12 s to notice a dead drive);
every device call is bounded as a whole by ``timeout_s`` (the wait for the line plus the
transaction).

Reads cover mapped registers only: :func:`register_runs` merges a map's addresses into
contiguous runs (``read_gap_registers`` unmapped ones may sit inside a run, default 0), so a
drive that answers exception 02 for unimplemented addresses is never asked for one.

Late replies. RTU frames carry no transaction id, so a reply that comes after its request
timed out meets the next request of that unit, and a late reply to an identical read has
every field the next read expects. After a request of a unit went unanswered (or got a reply
of the wrong shape), its next request on RTU is preceded by a resynchronisation
(``resync``): "echo" (default) sends Return Query Data (FC 8/0) with a fresh random token and
accepts only its echo (or an exception to FC 8, from a unit without diagnostics): a serial unit
answers in order, so every earlier reply of it has arrived by then; "guard" keeps the line
silent for ``resync_guard_s`` after the failure, which is sound only for replies less late
than that (measured in ``bench/late_reply_bench.py``). From pymodbus 3.16 the client itself
drops a reply of another function code than the waiting request's (a late reply meeting the
resync or a stop: ``SharedLine.dropped``); before, the request gets it and rigd rejects it
(``SharedLine.resyncs``). Replies of other units are told apart by their unit id. A reading
is stamped with the time its answered request was sent, so its age is never understated.
Errors (rigd/errors.py):

- no reply within the attempts → :class:`~rigd.errors.DeviceTimeout`;
- the line cannot be opened / the TCP connection is gone → :class:`~rigd.errors.Disconnected`;
- a Modbus exception reply → :class:`ModbusExceptionReply` (a DeviceFault) naming the code;
- a drive alarm → :class:`~rigd.errors.DeviceFault` naming the alarm code;
- a reply that does not answer the request (other unit, function, length, address or echoed
  value) → the line is resynchronised (above) and the request repeated; when every attempt
  got a wrong reply → :class:`~rigd.errors.ProtocolError`. A value is never taken from another
  request's reply.

Register map
------------
Vendors differ, so which register holds what is data (the ``register_map`` table of the config
section; omitted keys take the default below). Each entry: ``address`` (0-based PDU address),
``type`` (``u16``/``s16``/``u32``/``s32``/``float32``), ``word_order`` (``"big"``: high word at the
lower address, Modbus convention; ``"little"``: low word first), ``scale`` (SI units per count:
``value_SI = raw × scale``) and ``table`` (``"holding"``: FC 3/6/16, or ``"input"``: FC 4,
read-only).
:func:`parse_register_map` validates a map and raises :class:`~rigd.errors.ConfigError` naming the
key. The default drive map (:data:`DEFAULT_DRIVE_MAP`, rigd's generic servo profile; the
emulator in ``rigd.mocks.modbus_emu`` implements it) is:

==================  =======  =======  ==========  ==========================================
key                 address  type     scale       meaning
==================  =======  =======  ==========  ==========================================
control_word        0        u16      1           bits: 0 enable, 1 start (each write with the
                                                  bit set starts a move), 2 stop, 3 alarm reset
mode                1        u16      1           1 = position mode
target_position     2        s32      1e-6 m      target (µm)
speed               4        u32      1e-6 m/s    profile speed (µm/s)
accel               6        u32      1e-6 m/s²   profile acceleration (µm/s²)
status_word         16       u16      1           bits: 0 ready, 1 enabled, 2 moving,
                                                  3 in position, 4 alarm
actual_position     17       s32      1e-6 m      present position (µm)
actual_speed        19       s32      1e-6 m/s    present speed (µm/s)   (optional)
alarm_code          21       u16      1           0 = no alarm
model               256      u16      1           identity (optional)
firmware            257      u16      1           identity (optional)
serial              258      u32      1           identity (optional)
==================  =======  =======  ==========  ==========================================

The bit positions are the ``control_bits``/``status_bits`` tables of the map; the position-mode
value is ``position_mode``. The default sensor map (:data:`DEFAULT_SENSOR_MAP`): ``value`` input
register 0, s32, 1e-6 m; ``status`` input 2 (bit 0 out of measuring range, bit 1 sensor error);
``sequence`` input 3, u16, counts new measurements; identity as the drive's (holding 256..259).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import secrets
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pymodbus import FramerType
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from rigd import devices as dev
from rigd.drivers.line import Line
from rigd.errors import (
    ConfigError,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    Disconnected,
    ProtocolError,
)

log = logging.getLogger("rigd.drivers.modbus")

# ---------------------------------------------------------------------------------------------
# Protocol constants (Modbus Application Protocol Specification V1.1b3, §7 "MODBUS Exception
# Responses", table of exception codes).
EXCEPTION_NAMES: dict[int, str] = {
    0x01: "ILLEGAL FUNCTION",
    0x02: "ILLEGAL DATA ADDRESS",
    0x03: "ILLEGAL DATA VALUE",
    0x04: "SERVER DEVICE FAILURE",
    0x05: "ACKNOWLEDGE",
    0x06: "SERVER DEVICE BUSY",
    0x08: "MEMORY PARITY ERROR",
    0x0A: "GATEWAY PATH UNAVAILABLE",
    0x0B: "GATEWAY TARGET DEVICE FAILED TO RESPOND",
}

#: Modbus application protocol §6: at most 125 registers per read (FC 3/4), 123 per write (FC 16).
MAX_READ_REGISTERS = 125

#: Register types: struct format (big-endian within each 16-bit word) and width in registers.
REGISTER_TYPES: dict[str, tuple[str, int]] = {
    "u16": (">H", 1),
    "s16": (">h", 1),
    "u32": (">I", 2),
    "s32": (">i", 2),
    "float32": (">f", 2),
}


class ModbusExceptionReply(DeviceFault):
    """The device answered with a Modbus exception response.

    ``exception_code`` is the code (1 illegal function, 2 illegal data address, 3 illegal data
    value, 4 server device failure, ...), ``function_code`` the request's function code.
    """

    code = "modbus_exception"

    def __init__(self, device: str, function_code: int, exception_code: int, what: str) -> None:
        name = EXCEPTION_NAMES.get(exception_code, "UNKNOWN")
        super().__init__(
            device,
            f"{what}: Modbus exception {exception_code:#04x} ({name}) to function "
            f"{function_code & 0x7F}",
        )
        self.function_code = function_code & 0x7F
        self.exception_code = exception_code


# ---------------------------------------------------------------------------------------------
# Register map: models, defaults, parser, codec


class RegisterSpec(BaseModel):
    """One register (or register pair) of a map."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    address: int = Field(ge=0, le=0xFFFF)
    type: Literal["u16", "s16", "u32", "s32", "float32"] = "u16"
    word_order: Literal["big", "little"] = "big"
    #: SI units per count: value_SI = raw × scale.
    scale: float = 1.0
    table: Literal["holding", "input"] = "holding"

    @field_validator("scale")
    @classmethod
    def _scale(cls, v: float) -> float:
        if not math.isfinite(v) or v == 0.0:
            raise ValueError("scale must be a finite non-zero number (SI units per count)")
        return v

    @model_validator(mode="after")
    def _fits(self) -> RegisterSpec:
        if self.address + self.width > 0x10000:
            raise ValueError(f"a {self.type} register at {self.address} runs past 65535")
        return self

    @property
    def width(self) -> int:
        """Number of 16-bit registers."""
        return REGISTER_TYPES[self.type][1]

    def decode(self, words: Sequence[int]) -> float:
        """Registers (``width`` words as read) → SI value."""
        w = list(words[: self.width])
        if self.word_order == "little":
            w.reverse()
        raw = struct.unpack(REGISTER_TYPES[self.type][0], struct.pack(f">{len(w)}H", *w))[0]
        return float(raw) * self.scale

    def decode_raw(self, words: Sequence[int]) -> int | float:
        """Registers → the raw (unscaled) number."""
        w = list(words[: self.width])
        if self.word_order == "little":
            w.reverse()
        raw: int | float = struct.unpack(
            REGISTER_TYPES[self.type][0], struct.pack(f">{len(w)}H", *w)
        )[0]
        return raw

    def encode(self, value_si: float) -> list[int]:
        """SI value → registers. Raises OverflowError if it does not fit the type."""
        raw = value_si / self.scale
        fmt = REGISTER_TYPES[self.type][0]
        try:
            packed = struct.pack(fmt, raw if self.type == "float32" else round(raw))
        except struct.error as exc:
            raise OverflowError(f"{value_si!r} does not fit a {self.type} register") from exc
        words = list(struct.unpack(f">{self.width}H", packed))
        if self.word_order == "little":
            words.reverse()
        return words


def _bits_unique(bits: Mapping[str, int]) -> None:
    seen: dict[int, str] = {}
    for name, b in bits.items():
        if b in seen:
            raise ValueError(f"bits {seen[b]!r} and {name!r} both use bit {b}")
        seen[b] = name


class ControlBits(BaseModel):
    """Bit positions in the control word."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enable: int = Field(default=0, ge=0, le=15)
    start: int = Field(default=1, ge=0, le=15)
    stop: int = Field(default=2, ge=0, le=15)
    reset: int = Field(default=3, ge=0, le=15)

    @model_validator(mode="after")
    def _unique(self) -> ControlBits:
        _bits_unique(self.model_dump())
        return self


class StatusBits(BaseModel):
    """Bit positions in the status word."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ready: int = Field(default=0, ge=0, le=15)
    enabled: int = Field(default=1, ge=0, le=15)
    moving: int = Field(default=2, ge=0, le=15)
    in_position: int = Field(default=3, ge=0, le=15)
    alarm: int = Field(default=4, ge=0, le=15)

    @model_validator(mode="after")
    def _unique(self) -> StatusBits:
        _bits_unique(self.model_dump())
        return self


class SensorStatusBits(BaseModel):
    """Bit positions in the sensor's status register."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    out_of_range: int = Field(default=0, ge=0, le=15)
    error: int = Field(default=1, ge=0, le=15)

    @model_validator(mode="after")
    def _unique(self) -> SensorStatusBits:
        _bits_unique(self.model_dump())
        return self


_WORD_KEYS_16 = ("control_word", "status_word", "mode", "alarm_code", "status", "sequence")


class _MapBase(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    WRITABLE: ClassVar[tuple[str, ...]] = ()

    def registers(self) -> dict[str, RegisterSpec]:
        """Every register present in the map, by key."""
        return {k: v for k, v in self if isinstance(v, RegisterSpec)}

    @model_validator(mode="after")
    def _check(self) -> _MapBase:
        regs = self.registers()
        for key in self.WRITABLE:
            if key in regs and regs[key].table != "holding":
                raise ValueError(f"{key}: is written, so it must be in the holding table")
        for key in _WORD_KEYS_16:
            if key in regs and regs[key].type != "u16":
                raise ValueError(f"{key}: must be type u16 (a bit field or code)")
        taken: dict[tuple[str, int], str] = {}
        for key, spec in regs.items():
            for a in range(spec.address, spec.address + spec.width):
                other = taken.get((spec.table, a))
                if other is not None:
                    raise ValueError(
                        f"{key}: {spec.table} register {a} is already used by {other}")
                taken[(spec.table, a)] = key
        return self


class DriveRegisterMap(_MapBase):
    """Register map of a servo drive (see the module docstring for the default)."""

    WRITABLE: ClassVar[tuple[str, ...]] = (
        "control_word", "mode", "target_position", "speed", "accel")

    control_word: RegisterSpec
    mode: RegisterSpec
    target_position: RegisterSpec
    speed: RegisterSpec
    accel: RegisterSpec
    status_word: RegisterSpec
    actual_position: RegisterSpec
    alarm_code: RegisterSpec
    actual_speed: RegisterSpec | None = None
    model: RegisterSpec | None = None
    firmware: RegisterSpec | None = None
    serial: RegisterSpec | None = None
    control_bits: ControlBits = ControlBits()
    status_bits: StatusBits = StatusBits()
    #: Value written to ``mode`` for position mode.
    position_mode: int = Field(default=1, ge=0, le=0xFFFF)


class SensorRegisterMap(_MapBase):
    """Register map of a displacement sensor."""

    value: RegisterSpec
    status: RegisterSpec | None = None
    sequence: RegisterSpec | None = None
    model: RegisterSpec | None = None
    firmware: RegisterSpec | None = None
    serial: RegisterSpec | None = None
    status_bits: SensorStatusBits = SensorStatusBits()


#: rigd's generic servo-drive profile (module docstring); what the emulator implements.
DEFAULT_DRIVE_MAP: dict[str, Any] = {
    "control_word": {"address": 0, "type": "u16"},
    "mode": {"address": 1, "type": "u16"},
    "target_position": {"address": 2, "type": "s32", "scale": 1e-6},
    "speed": {"address": 4, "type": "u32", "scale": 1e-6},
    "accel": {"address": 6, "type": "u32", "scale": 1e-6},
    "status_word": {"address": 16, "type": "u16"},
    "actual_position": {"address": 17, "type": "s32", "scale": 1e-6},
    "actual_speed": {"address": 19, "type": "s32", "scale": 1e-6},
    "alarm_code": {"address": 21, "type": "u16"},
    "model": {"address": 256, "type": "u16"},
    "firmware": {"address": 257, "type": "u16"},
    "serial": {"address": 258, "type": "u32"},
}

#: rigd's generic displacement-sensor profile.
DEFAULT_SENSOR_MAP: dict[str, Any] = {
    "value": {"address": 0, "type": "s32", "scale": 1e-6, "table": "input"},
    "status": {"address": 2, "type": "u16", "table": "input"},
    "sequence": {"address": 3, "type": "u16", "table": "input"},
    "model": {"address": 256, "type": "u16"},
    "firmware": {"address": 257, "type": "u16"},
    "serial": {"address": 258, "type": "u32"},
}


def _merge(default: Mapping[str, Any], given: Mapping[str, Any] | None) -> dict[str, Any]:
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in default.items()}
    for k, v in (given or {}).items():
        out[k] = v  # a key given replaces the default entry as a whole
    return out


def _loc(err: Mapping[str, Any]) -> str:
    return ".".join(str(p) for p in err.get("loc", ()))


def parse_register_map(
    data: Mapping[str, Any] | None, kind: Literal["drive", "sensor"] = "drive",
    key: str = "register_map",
) -> DriveRegisterMap | SensorRegisterMap:
    """Validate a register map table; entries not given take the default map's.

    ``data`` is the ``register_map`` table of a config section (or None for the default).
    Raises ConfigError naming the key (e.g. ``register_map.speed.type``) and what was expected.
    """
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(f"{key}: expected a table, got {type(data).__name__}")
    model: type[DriveRegisterMap] | type[SensorRegisterMap] = (
        DriveRegisterMap if kind == "drive" else SensorRegisterMap)
    default = DEFAULT_DRIVE_MAP if kind == "drive" else DEFAULT_SENSOR_MAP
    try:
        return model.model_validate(_merge(default, data))
    except ValidationError as exc:
        first = exc.errors()[0]
        where = _loc(first)
        msg = str(first.get("msg", "invalid"))
        got = first.get("input")
        detail = "" if isinstance(got, Mapping) or got is None else f" (got {got!r})"
        raise ConfigError(f"{key}{'.' + where if where else ''}: {msg}{detail}") from None


# ---------------------------------------------------------------------------------------------
# Settings


class ModbusSettings(dev.DeviceSettings):
    """Keys of every Modbus device section."""

    transport: Literal["tcp", "rtu"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(default=502, ge=1, le=65535)
    serial_port: str = ""
    baudrate: int = Field(default=19200, gt=0)
    parity: Literal["N", "E", "O"] = "E"
    stopbits: Literal[1, 2] = 1
    #: Modbus unit (slave) id, 1..247 on RTU.
    unit_id: int = Field(default=1, ge=0, le=247)
    #: Per attempt: how long to wait for a reply.
    response_timeout_s: float = Field(default=0.1, gt=0, le=10)
    #: How many times to repeat a request that got no reply (0 = try once).
    retries: int = Field(default=1, ge=0, le=5)
    #: After a request got no reply, calls other than stop() fail fast for this long.
    offline_backoff_s: float = Field(default=0.5, ge=0, le=60)
    #: Unmapped registers one read may span between two mapped ones (0: read mapped
    #: addresses only; raise it only for a device that answers every address).
    read_gap_registers: int = Field(default=0, ge=0, le=MAX_READ_REGISTERS)
    #: RTU: how the line gets back in step after a request of this unit went unanswered or
    #: got another request's reply (see the module docstring): "echo" (a Return Query Data
    #: with a fresh token; only its own echo counts) or "guard" (silence for resync_guard_s).
    resync: Literal["echo", "guard"] = "echo"
    resync_guard_s: float = Field(default=0.5, ge=0, le=10)

    @model_validator(mode="after")
    def _modbus_check(self) -> ModbusSettings:
        if self.transport == "rtu" and not self.serial_port:
            raise ValueError("serial_port: required when transport = \"rtu\"")
        if (self.retries + 1) * self.response_timeout_s > self.timeout_s:
            raise ValueError(
                f"response_timeout_s: (retries + 1) × response_timeout_s = "
                f"{(self.retries + 1) * self.response_timeout_s:.3f} s exceeds timeout_s "
                f"{self.timeout_s} s")
        return self

    def tcp_address(self) -> tuple[str, int]:
        """(host, port); ``host`` may carry the port as ``"host:port"`` (how a
        ``[sim.emulators]`` TCP endpoint is put in place of ``"sim:NAME"``)."""
        host, sep, port = self.host.rpartition(":")
        if sep and port.isdigit() and host and ":" not in host:
            return host, int(port)
        return self.host, self.port

    def endpoint(self) -> tuple[str, ...]:
        """The key of the line/endpoint the device is on."""
        if self.transport == "tcp":
            host, port = self.tcp_address()
            return ("tcp", host, str(port))
        return ("rtu", self.serial_port)

    def line_params(self) -> dict[str, Any]:
        """Parameters every device of one line must agree on."""
        p: dict[str, Any] = {"response_timeout_s": self.response_timeout_s,
                             "retries": self.retries}
        if self.transport == "rtu":
            p.update(baudrate=self.baudrate, parity=self.parity, stopbits=self.stopbits)
        return p


class ModbusServoSettings(ModbusSettings):
    """A Modbus servo drive of the platform."""

    register_map: dict[str, Any] | None = None
    lower_m: float = -0.5
    upper_m: float = 0.5
    max_speed_m_s: float = Field(default=0.2, gt=0, le=10)
    accel_m_s2: float = Field(default=1.0, gt=0, le=100)
    #: A drive is in position when it says so and is within this of the commanded target
    #: (m): the station's tolerance, whatever window the drive itself is set to.
    in_position_m: float = Field(default=0.0002, gt=0)

    @field_validator("register_map")
    @classmethod
    def _map(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        parse_register_map(v, "drive")
        return v

    @model_validator(mode="after")
    def _limits(self) -> ModbusServoSettings:
        if self.lower_m >= self.upper_m:
            raise ValueError("lower_m must be below upper_m")
        return self


class ModbusSensorSettings(ModbusSettings):
    """The Modbus displacement sensor."""

    register_map: dict[str, Any] | None = None
    #: value_m = register value (already × the map's scale) × scale + offset_m.
    scale: float = 1.0
    offset_m: float = 0.0
    range_min_m: float = -0.01
    range_max_m: float = 0.2
    #: While the axis moves (note_motion(True)), a value that changes less than frozen_band_m
    #: for frozen_after_s seconds is a frozen sensor.
    frozen_after_s: float = Field(default=0.3, gt=0, le=60)
    frozen_band_m: float = Field(default=1e-6, ge=0)

    @field_validator("register_map")
    @classmethod
    def _map(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        parse_register_map(v, "sensor")
        return v

    @field_validator("scale")
    @classmethod
    def _scale(cls, v: float) -> float:
        if not math.isfinite(v) or v == 0.0:
            raise ValueError("scale must be finite and non-zero")
        return v

    @model_validator(mode="after")
    def _range(self) -> ModbusSensorSettings:
        if self.range_min_m >= self.range_max_m:
            raise ValueError("range_min_m must be below range_max_m")
        return self


# ---------------------------------------------------------------------------------------------
# Shared lines


class ReplyCount:
    """The client's ``trace_pdu`` hook: counts the replies pymodbus decodes off the line while
    a request of rigd waits (``asking``), before pymodbus decides whether that request takes
    the reply; a reply arriving when none waits is not counted."""

    def __init__(self) -> None:
        self.met = 0
        self._asking = False

    def __call__(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        """pymodbus's trace_pdu: called with each PDU sent or decoded; returns it unchanged."""
        if not sending and self._asking:
            self.met += 1
        return pdu

    @contextlib.contextmanager
    def asking(self) -> Iterator[None]:
        """Around one client call (the line's turn-taking makes it the only one)."""
        self._asking = True
        try:
            yield
        finally:
            self._asking = False


@dataclass
class SharedLine:
    """One pymodbus client for one RS-485 line or TCP endpoint, shared by its devices."""

    key: tuple[Any, ...]
    client: AsyncModbusTcpClient | AsyncModbusSerialClient
    params: dict[str, Any]
    #: The turn-taking of the line's devices (stops ahead of queued transactions).
    line: Line
    users: int = 0
    #: Client calls that returned a reply, and their total time (s), for the benchmark.
    transactions: int = 0
    #: Late replies a request took and rigd rejected (see ModbusDevice._attempt, _resync).
    resyncs: int = 0
    #: Replies decoded while a request waited (the client's trace_pdu).
    replies: ReplyCount = field(default_factory=ReplyCount)

    @property
    def dropped(self) -> int:
        """Replies that met a waiting request and that pymodbus did not give it: from pymodbus
        3.16, one of another function code than the request's (on RTU a late reply meeting a
        resync or a stop). Frames of another unit (or TCP transaction id) pymodbus's framer
        skips before decoding on every version: they are not counted."""
        return self.replies.met - self.transactions


#: Modbus function codes of the client calls rigd makes (Modbus Application Protocol v1.1b3
#: §6.3, 6.4, 6.6, 6.12).
_FUNCTION_CODES = {"read_holding_registers": 3, "read_input_registers": 4,
                   "write_register": 6, "write_registers": 16}

_LINES: dict[tuple[Any, ...], SharedLine] = {}
# A thread lock, not an asyncio one: the registry is touched without awaiting, and it may be
# used from several event loops (one per test, the daemon's, a benchmark's).
_LINES_LOCK = threading.Lock()


def _make_client(s: ModbusSettings, replies: ReplyCount
                 ) -> AsyncModbusTcpClient | AsyncModbusSerialClient:
    # retries 0: rigd repeats a request itself (ModbusDevice._exchange), so it knows which
    # attempt a reply answers and can resynchronise the line between attempts.
    # reconnect_delay 0 disables pymodbus's background reconnect: rigd reconnects on demand.
    if s.transport == "tcp":
        host, port = s.tcp_address()
        return AsyncModbusTcpClient(
            host, port=port, framer=FramerType.SOCKET, timeout=s.response_timeout_s,
            retries=0, reconnect_delay=0, name=f"tcp:{host}:{port}", trace_pdu=replies)
    return AsyncModbusSerialClient(
        s.serial_port, framer=FramerType.RTU, baudrate=s.baudrate, parity=s.parity,
        stopbits=s.stopbits, bytesize=8, timeout=s.response_timeout_s, retries=0,
        reconnect_delay=0, name=f"rtu:{s.serial_port}", trace_pdu=replies)


async def acquire_line(s: ModbusSettings, device: str) -> SharedLine:
    """Get (creating it if needed) the shared client of the device's line.

    Raises ConfigError if the device's line parameters disagree with the line's other devices.
    """
    with _LINES_LOCK:
        key = (id(asyncio.get_running_loop()), *s.endpoint())
        line = _LINES.get(key)
        if line is None:
            replies = ReplyCount()
            line = SharedLine(key, _make_client(s, replies), s.line_params(),
                              Line(":".join(s.endpoint())), replies=replies)
            _LINES[key] = line
        elif line.params != s.line_params():
            for k, v in s.line_params().items():
                if line.params.get(k) != v:
                    raise ConfigError(
                        f"{device}.{k}: {v!r} differs from {line.params.get(k)!r} used by "
                        f"another device on {':'.join(s.endpoint())}")
        line.users += 1
        return line


async def release_line(line: SharedLine) -> None:
    """Drop one user of a line; the last one closes the client."""
    with _LINES_LOCK:
        line.users -= 1
        if line.users <= 0:
            line.line.close("line closed")
            line.client.close()
            if _LINES.get(line.key) is line:
                del _LINES[line.key]


def register_runs(specs: Mapping[str, RegisterSpec], max_gap: int = 0
                  ) -> list[tuple[int, int, dict[str, RegisterSpec]]]:
    """Group registers of one table into reads: ``(start, count, {key: spec})``, in address
    order.

    Registers join a run while at most ``max_gap`` unmapped registers lie between them and the
    run stays within :data:`MAX_READ_REGISTERS`. With ``max_gap = 0`` a read covers mapped
    addresses only, so a drive that answers exception 02 for unimplemented addresses (as many
    do) is never asked for one."""
    runs: list[tuple[int, int, dict[str, RegisterSpec]]] = []
    for key, spec in sorted(specs.items(), key=lambda kv: kv[1].address):
        if runs:
            start, count, part = runs[-1]
            end = spec.address + spec.width
            if (spec.address <= start + count + max_gap
                    and max(end, start + count) - start <= MAX_READ_REGISTERS):
                runs[-1] = (start, max(end, start + count) - start, {**part, key: spec})
                continue
        runs.append((spec.address, spec.width, {key: spec}))
    return runs


# ---------------------------------------------------------------------------------------------
# The device base


class ModbusDevice(dev.Device):
    """Transactions on a shared line, bounded, with errors mapped to rigd's error tree."""

    Settings: ClassVar[type[dev.DeviceSettings]] = ModbusSettings

    def __init__(self, name: str, settings: dev.DeviceSettings, context: Any = None) -> None:
        super().__init__(name, settings, context)
        self._line: SharedLine | None = None
        self._silent_until = 0.0
        #: A request of this unit may still have its reply on the way (see _resync).
        self._unsynced = False
        self._fail_t = 0.0
        #: time.monotonic() when the answered attempt of the last transaction was sent, and
        #: the oldest such time of the last read_registers (what its values are as new as).
        self.sent_t = 0.0
        self.read_t = 0.0

    @property
    def ms(self) -> ModbusSettings:
        """Typed settings."""
        assert isinstance(self.settings, ModbusSettings)
        return self.settings

    async def _open_line(self) -> None:
        if self._line is None:
            self._line = await acquire_line(self.ms, self.name)

    async def close(self) -> None:
        """Release the shared line (the last device on it closes it). Safe to call twice."""
        line, self._line = self._line, None
        if line is not None:
            await release_line(line)

    async def _transact(self, what: str, fn: str, *args: Any, force: bool = False,
                        check: Callable[[Any], str | None] | None = None,
                        **kwargs: Any) -> Any:
        """Run one client call (up to ``retries + 1`` attempts, the whole bounded by
        ``timeout_s``); raises DeviceTimeout, Disconnected, ModbusExceptionReply or
        ProtocolError. ``self.sent_t`` is the time the answered attempt was sent."""
        line = self._line
        if line is None:
            raise Disconnected(self.name, f"{what}: device is not open")
        s = self.ms
        if not force and time.monotonic() < self._silent_until:
            raise DeviceTimeout(self.name, f"{what}: unit {s.unit_id} did not answer recently "
                                f"(retrying after {s.offline_backoff_s} s)")
        try:
            reply = await self._exchange(line, what, fn, args, kwargs, check, force)
        except DeviceTimeout:
            self._silent_until = time.monotonic() + s.offline_backoff_s
            self._out_of_step()
            raise
        except ConnectionException as exc:
            raise Disconnected(self.name, f"{what}: {exc}") from exc
        except ModbusIOException as exc:
            self._silent_until = time.monotonic() + s.offline_backoff_s
            raise DeviceTimeout(self.name, f"{what}: no reply from unit {s.unit_id} after "
                                f"{s.retries + 1} attempt(s) of {s.response_timeout_s} s") from exc
        except ModbusException as exc:
            raise Disconnected(self.name, f"{what}: {exc}") from exc
        self._silent_until = 0.0
        if reply.isError():
            raise ModbusExceptionReply(self.name, reply.function_code,
                                       int(getattr(reply, "exception_code", 0)), what)
        return reply

    async def _connect(self, line: SharedLine, what: str) -> None:
        client = line.client
        if client.connected:
            return
        # pymodbus bounds a connect by the response timeout: allow as many attempts as a
        # request gets.
        for _ in range(self.ms.retries + 1):
            if await client.connect():
                return
        raise Disconnected(self.name, f"{what}: cannot open {self.ms.endpoint()}")

    def _out_of_step(self) -> None:
        """A request of this unit went unanswered or got a wrong reply: its late reply may
        still be on the way (RTU only; a TCP reply carries its transaction id)."""
        if self.ms.transport == "rtu":
            self._unsynced = True
            self._fail_t = time.monotonic()

    async def _exchange(self, line: SharedLine, what: str, fn: str, args: tuple[Any, ...],
                        kwargs: dict[str, Any], check: Callable[[Any], str | None] | None,
                        urgent: bool = False) -> Any:
        """The attempts of one request, the line held (the whole bounded by ``timeout_s``);
        between two attempts the stops waiting by then (of any unit on the line) go first,
        then the repeat, ahead of every queued poll. Raises DeviceTimeout when the time is up,
        ModbusIOException when no attempt got its reply, ProtocolError when the last got
        another request's."""
        s = self.ms
        wrong: str | None = None
        async with line.line.hold(self.name, f"{what} (unit {s.unit_id})", s.timeout_s,
                                  urgent=urgent) as pass_urgent:
            for attempt in range(s.retries + 1):
                if attempt:
                    await pass_urgent()
                reply, wrong = await self._attempt(line, what, fn, args, kwargs, check)
                if reply is not None:
                    return reply
                if wrong is not None and s.transport == "tcp":
                    await asyncio.sleep(s.response_timeout_s)  # let a stray reply land unasked
        if wrong is not None:
            raise ProtocolError(self.name, f"{what}: {wrong} (every attempt)")
        raise ModbusIOException(f"no reply from unit {s.unit_id}")

    async def _attempt(self, line: SharedLine, what: str, fn: str, args: tuple[Any, ...],
                       kwargs: dict[str, Any], check: Callable[[Any], str | None] | None
                       ) -> tuple[Any, str | None]:
        """One attempt, the line held: (the reply, None), (None, why the reply was not this
        request's) or (None, None) when none came."""
        s = self.ms
        await self._connect(line, what)  # pymodbus drops a TCP link after 3 silences
        # A single-register write (a stop) does not wait for the resync: its reply echoes
        # address and value, so even a late echo of an identical earlier write proves the
        # register holds the value. The unit stays out of step for the next request.
        if self._unsynced and fn != "write_register" and not await self._resync(line):
            return None, None  # the unit stays silent: that was this attempt
        if fn == "write_register":
            self._not_held_by_cancelled(line)
        self.sent_t = time.monotonic()
        try:
            with line.replies.asking():
                reply = await getattr(line.client, fn)(*args, device_id=s.unit_id, **kwargs)
        except ModbusIOException:
            self._out_of_step()
            return None, None
        line.transactions += 1
        wrong = self._mismatch(fn, reply, check)
        if wrong is None:
            return reply, None
        line.resyncs += 1
        log.warning("%s: %s: %s; resynchronising the line", self.name, what, wrong)
        self._out_of_step()
        return None, wrong

    def _not_held_by_cancelled(self, line: SharedLine) -> None:
        """pymodbus ≥ 3.16 holds an RTU request of the unit and function code of a cancelled
        one (the cycle's write cancelled by an e-stop latch) until that one's reply, up to the
        response timeout. A single-register write (a stop) is not held: its reply must echo its
        address and value (write_register's check), so a late reply of another write is
        refused and the write repeated, as on pymodbus < 3.16, which has no such hold."""
        held = getattr(line.client.ctx, "cancelled_requests", None)
        if isinstance(held, dict):
            held.pop((self.ms.unit_id, _FUNCTION_CODES["write_register"]), None)

    async def _resync(self, line: SharedLine) -> bool:
        """Bring the unit back in step (``resync``); True when it is.

        "echo": Return Query Data (FC 8, sub-function 0) with a fresh random token. A serial
        unit answers in order, so once its echo of this token (or an exception reply to FC 8,
        from a unit without diagnostics) arrives, every earlier reply of the unit has arrived
        too; any other reply is a late one, left to land unasked for one response timeout.
        "guard": the line stays silent until ``resync_guard_s`` after the failure."""
        s = self.ms
        if s.resync == "guard":
            await asyncio.sleep(max(0.0, self._fail_t + s.resync_guard_s - time.monotonic()))
            self._unsynced = False
            return True
        while True:  # bounded by the caller's timeout_s
            token = secrets.token_bytes(2)
            try:
                with line.replies.asking():
                    r = await line.client.diag_query_data(token, device_id=s.unit_id)
            except ModbusIOException:
                return False
            line.transactions += 1
            if r.function_code & 0x7F == 8 and (r.isError()
                                                 or getattr(r, "message", None) == token):
                self._unsynced = False
                return True
            # a late reply: the unit is there; let any further one land unasked, ask again
            line.resyncs += 1
            log.warning("%s: a late reply (function %d) while resynchronising", self.name,
                        r.function_code)
            await asyncio.sleep(s.response_timeout_s)

    def _mismatch(self, fn: str, reply: Any, check: Callable[[Any], str | None] | None
                  ) -> str | None:
        """Why ``reply`` is not the answer to this request of ``fn``, or None."""
        if reply.isError():
            return None  # an exception reply: mapped by the caller
        unit = getattr(reply, "dev_id", self.ms.unit_id)
        if unit not in (self.ms.unit_id, 0):
            return f"reply from unit {unit}, not {self.ms.unit_id}"
        fc = _FUNCTION_CODES.get(fn)
        if fc is not None and reply.function_code != fc:
            return f"reply of function {reply.function_code} to a request of function {fc}"
        return check(reply) if check is not None else None

    async def read_registers(self, specs: Mapping[str, RegisterSpec], what: str,
                             force: bool = False) -> dict[str, float]:
        """Read several registers, one request per contiguous run of mapped addresses
        (:func:`register_runs`; ``read_gap_registers`` unmapped registers may sit inside one).

        Returns SI values by key; ``self.read_t`` is the time the oldest of the requests was
        sent (what the values are at least as new as). Raises DeviceTimeout, Disconnected,
        ModbusExceptionReply, ProtocolError.
        """
        out: dict[str, float] = {}
        first_t: float | None = None
        for table in ("holding", "input"):
            group = {k: v for k, v in specs.items() if v.table == table}
            fn = "read_holding_registers" if table == "holding" else "read_input_registers"
            for start, count, part in register_runs(group, self.ms.read_gap_registers):
                def same_count(r: Any, n: int = count) -> str | None:
                    got = len(r.registers)
                    return None if got == n else f"reply of {got} registers to a read of {n}"

                reply = await self._transact(what, fn, start, count=count, force=force,
                                             check=same_count)
                first_t = self.sent_t if first_t is None else first_t
                regs = list(reply.registers)
                for k, v in part.items():
                    o = v.address - start
                    out[k] = v.decode(regs[o:o + v.width])
        self.read_t = time.monotonic() if first_t is None else first_t
        return out

    async def write_register(self, spec: RegisterSpec, value_si: float, what: str,
                             force: bool = False) -> None:
        """Write one register (FC 6 for one word, FC 16 for two).

        Raises DeviceFault if the value does not fit, and the errors of a transaction."""
        try:
            words = spec.encode(value_si)
        except OverflowError as exc:
            raise DeviceFault(self.name, f"{what}: {exc}") from None
        def echoes(r: Any) -> str | None:
            if r.address != spec.address:
                return f"write reply for address {r.address}, not {spec.address}"
            if len(words) == 1 and list(r.registers) != words:
                return f"write reply echoes {list(r.registers)}, not {words}"
            if len(words) > 1 and r.count != len(words):
                return f"write reply for {r.count} registers, not {len(words)}"
            return None

        if len(words) == 1:
            await self._transact(what, "write_register", spec.address, words[0], force=force,
                                 check=echoes)
        else:
            await self._transact(what, "write_registers", spec.address, words, force=force,
                                 check=echoes)


def _bit(word: float, bit: int) -> bool:
    return bool(int(word) >> bit & 1)


# ---------------------------------------------------------------------------------------------
# Servo drive


class ModbusServoDrive(ModbusDevice, dev.ServoDrive):
    """A platform servo drive on Modbus RTU/TCP with a register map from config."""

    Settings = ModbusServoSettings

    def __init__(self, name: str, settings: dev.DeviceSettings, context: Any = None) -> None:
        super().__init__(name, settings, context)
        m = parse_register_map(self.s.register_map, "drive", f"{name}.register_map")
        assert isinstance(m, DriveRegisterMap)
        self.map = m
        self._enabled = False
        self._off_task: asyncio.Task[None] | None = None
        #: The target of the last move_to (m), for the in-position check.
        self._target: float | None = None

    @property
    def s(self) -> ModbusServoSettings:
        """Typed settings."""
        assert isinstance(self.settings, ModbusServoSettings)
        return self.settings

    def _cw(self, **bits: bool) -> int:
        cb = self.map.control_bits
        return sum(1 << getattr(cb, k) for k, on in bits.items() if on)

    async def open(self) -> None:
        """Open the shared line, check the drive answers and put it in position mode.

        Raises DeviceTimeout, Disconnected, ModbusExceptionReply, ConfigError (line params)."""
        await self._open_line()
        try:
            await self.read_registers({"status_word": self.map.status_word}, "open")
            await self.write_register(self.map.mode, self.map.position_mode, "open: set mode")
        except DeviceError:
            await self.close()
            raise

    async def move_to(self, position_m: float, speed_m_s: float) -> None:
        """Start a move to ``position_m`` (m) at ``speed_m_s`` (m/s, capped by max_speed_m_s).

        Raises DeviceFault outside lower_m..upper_m or for a non-positive speed, DeviceFault with
        the alarm code while the drive is in alarm, and the errors of a transaction."""
        s = self.s
        if not s.lower_m <= position_m <= s.upper_m:
            raise DeviceFault(self.name, f"target {position_m:.4f} m outside "
                              f"{s.lower_m}..{s.upper_m} m")
        if not speed_m_s > 0:
            raise DeviceFault(self.name, f"speed {speed_m_s} m/s must be > 0")
        m = self.map
        self._target = None  # until the drive has the new target
        await self.write_register(m.target_position, position_m, "move_to: target")
        self._target = position_m
        await self.write_register(m.speed, min(speed_m_s, s.max_speed_m_s), "move_to: speed")
        await self.write_register(m.accel, s.accel_m_s2, "move_to: accel")
        await self.write_register(m.control_word, self._cw(enable=True, start=True),
                                  "move_to: start")
        self._enabled = True
        st = await self.read_registers({"status_word": m.status_word,
                                        "alarm_code": m.alarm_code}, "move_to: check")
        if _bit(st["status_word"], m.status_bits.alarm) or st["alarm_code"]:
            raise DeviceFault(self.name, f"move_to: drive alarm {int(st['alarm_code']):#06x}")

    async def stop(self, category: dev.StopCategory) -> None:
        """Stop now: CONTROLLED_HOLD keeps the servo on, CONTROLLED_OFF then turns it off,
        UNCONTROLLED turns the servo off at once. Always tries the line (no back-off).

        Raises DeviceTimeout/Disconnected/ModbusExceptionReply if the drive cannot be told."""
        if self._line is None:
            return
        cw = self.map.control_word
        if category == dev.StopCategory.UNCONTROLLED:
            await self.write_register(cw, 0, "stop", force=True)
            self._enabled = False
            return
        await self.write_register(cw, self._cw(enable=True, stop=True), "stop", force=True)
        # category 1: power comes off once the drive has stopped, not while it brakes; the
        # stop is acknowledged now, the servo-off follows on its own task
        if category == dev.StopCategory.CONTROLLED_OFF and (
                self._off_task is None or self._off_task.done()):
            self._off_task = asyncio.create_task(self._servo_off_when_still(),
                                                 name=f"{self.name}-servo-off")

    async def close(self) -> None:
        """Let a pending servo-off reach the drive (bounded), then release the line."""
        if self._off_task is not None and not self._off_task.done():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(self._off_task),
                                       self.ms.timeout_s * 10 + 1)
        await super().close()

    async def _servo_off_when_still(self) -> None:
        """Servo off after the drive reports standstill (or after ``timeout_s`` × 10)."""
        try:
            async with asyncio.timeout(self.ms.timeout_s * 10):
                while (await self.status()).moving:  # noqa: ASYNC110 - polling the drive
                    await asyncio.sleep(0.01)
        except (TimeoutError, DeviceError) as exc:
            log.warning("%s: standstill not confirmed before servo off: %s", self.name, exc)
        try:
            await self.write_register(self.map.control_word, 0, "stop: servo off", force=True)
            self._enabled = False
        except DeviceError as exc:
            log.error("%s: servo off after the stop failed: %s", self.name, exc)

    async def clear_fault(self) -> None:
        """Alarm reset; never starts motion (the start bit is not set).

        Raises DeviceFault if the alarm persists, and the errors of a transaction."""
        m = self.map
        await self.write_register(m.control_word, self._cw(enable=self._enabled, reset=True),
                                  "clear_fault", force=True)
        await self.write_register(m.control_word, self._cw(enable=self._enabled),
                                  "clear_fault", force=True)
        st = await self.read_registers({"alarm_code": m.alarm_code}, "clear_fault", force=True)
        if st["alarm_code"]:
            raise DeviceFault(self.name, f"alarm {int(st['alarm_code']):#06x} persists after reset")

    async def status(self) -> dev.DriveStatus:
        """Position (m), speed (m/s), motion, in-position and alarm code.

        ``t`` is when the request was sent (the values are at least that new). In position:
        the drive's in-position bit, standing still, and within ``in_position_m`` of the
        target of the last :meth:`move_to` (before any, the bit alone).

        Raises DeviceTimeout, Disconnected, ModbusExceptionReply."""
        m = self.map
        specs = {"status_word": m.status_word, "actual_position": m.actual_position,
                 "alarm_code": m.alarm_code}
        if m.actual_speed is not None:
            specs["actual_speed"] = m.actual_speed
        r = await self.read_registers(specs, "status")
        sw, b = r["status_word"], m.status_bits
        alarm = int(r["alarm_code"]) or (0xFFFF if _bit(sw, b.alarm) else 0)
        moving = _bit(sw, b.moving)
        pos = r["actual_position"]
        # in position: the drive says so (its settling, which rigd cannot see) and the
        # position is within in_position_m of the target rigd last commanded
        near = self._target is None or abs(pos - self._target) <= self.s.in_position_m
        return dev.DriveStatus(
            t=self.read_t, position_m=pos, velocity_m_s=r.get("actual_speed", 0.0),
            moving=moving, in_position=_bit(sw, b.in_position) and near and not moving,
            enabled=_bit(sw, b.enabled),
            alarm=alarm or None,
            state="alarm" if alarm else ("moving" if moving else
                                         ("ready" if _bit(sw, b.ready) else "not ready")))

    async def health(self) -> dev.Health:
        """Not ok while the drive is in alarm or answers with an exception.

        Raises DeviceTimeout/Disconnected when the drive cannot be asked."""
        t = time.monotonic()
        try:
            st = await self.status()
        except ModbusExceptionReply as exc:
            return dev.Health(t=t, ok=False, reason=exc.reason,
                              detail={"exception_code": exc.exception_code})
        detail = {"state": st.state, "position_m": st.position_m, "unit_id": self.s.unit_id}
        if st.alarm:
            return dev.Health(t=t, ok=False, reason=f"drive alarm {st.alarm:#06x}",
                              detail={**detail, "alarm": st.alarm})
        return dev.Health(t=t, ok=True, detail=detail)


# ---------------------------------------------------------------------------------------------
# Displacement sensor


class ModbusDisplacementSensor(ModbusDevice, dev.DisplacementSensor):
    """The gap sensor on Modbus: scaled, offset, range-checked, frozen- and stale-checked.

    Stale: the sensor's ``sequence`` register counts its measurements; a reading is stamped with
    the time its sequence number was first seen, so when the sensor stops measuring (it still
    answers with the old value) the reading ages and :meth:`read` raises StaleReading once it is
    older than ``max_age_s``. Without a ``sequence`` register a reading is stamped when read.

    Frozen: a sensor can keep measuring yet report the same value (a stuck target, a saturated
    element). That shows only while the gap should change, and the sensor cannot know that, so
    the platform tells it: :meth:`note_motion` (True when a drive or the linear axis starts a
    move, False once they report stopped). While motion is noted, a value that stays within
    ``frozen_band_m`` for ``frozen_after_s`` raises DeviceFault ("frozen").
    """

    Settings = ModbusSensorSettings

    def __init__(self, name: str, settings: dev.DeviceSettings, context: Any = None) -> None:
        super().__init__(name, settings, context)
        m = parse_register_map(self.s.register_map, "sensor", f"{name}.register_map")
        assert isinstance(m, SensorRegisterMap)
        self.map = m
        self._moving = False
        self._seq: float | None = None
        self._seq_t = 0.0
        self._ref_value: float | None = None
        self._ref_t = 0.0

    @property
    def s(self) -> ModbusSensorSettings:
        """Typed settings."""
        assert isinstance(self.settings, ModbusSensorSettings)
        return self.settings

    def note_motion(self, moving: bool) -> None:
        """Tell the sensor whether the platform is moving (arms/disarms the frozen check)."""
        if moving and not self._moving:
            self._ref_value = None
        self._moving = moving

    async def open(self) -> None:
        """Open the shared line and check the sensor answers.

        Raises DeviceTimeout, Disconnected, ModbusExceptionReply, ConfigError (line params)."""
        await self._open_line()
        try:
            await self.read_registers({"value": self.map.value}, "open")
        except DeviceError:
            await self.close()
            raise

    async def stop(self, category: dev.StopCategory) -> None:
        """Nothing moves in a sensor."""

    async def read(self) -> dev.Displacement:
        """One reading in metres.

        Raises DeviceFault when out of the sensor's measuring range, outside
        range_min_m..range_max_m, in sensor error or frozen; StaleReading when the sensor has not
        measured for max_age_s; DeviceTimeout/Disconnected/ModbusExceptionReply."""
        m, s = self.map, self.s
        specs = {"value": m.value}
        if m.status is not None:
            specs["status"] = m.status
        if m.sequence is not None:
            specs["sequence"] = m.sequence
        r = await self.read_registers(specs, "read")
        now = self.read_t  # when the request went out: the value is at least that new
        if "status" in r:
            if _bit(r["status"], m.status_bits.error):
                raise DeviceFault(self.name, "sensor reports an error")
            if _bit(r["status"], m.status_bits.out_of_range):
                raise DeviceFault(self.name, "no target within the measuring range")
        value = r["value"] * s.scale + s.offset_m
        t = now
        if "sequence" in r:
            if r["sequence"] != self._seq:
                self._seq, self._seq_t = r["sequence"], now
            t = self._seq_t
        reading = dev.Displacement(t=t, value_m=value)
        reading.check_age(self.name, s.max_age_s)
        if not s.range_min_m <= value <= s.range_max_m:
            raise DeviceFault(self.name, f"reading {value * 1e3:.2f} mm outside the range "
                              f"{s.range_min_m * 1e3:.1f}..{s.range_max_m * 1e3:.1f} mm")
        self._check_frozen(value, now)
        return reading

    def _check_frozen(self, value: float, now: float) -> None:
        if not self._moving:
            self._ref_value = None
            return
        if self._ref_value is None or abs(value - self._ref_value) > self.s.frozen_band_m:
            self._ref_value, self._ref_t = value, now
            return
        if now - self._ref_t >= self.s.frozen_after_s:
            raise DeviceFault(self.name, f"reading frozen at {value * 1e3:.3f} mm for "
                              f"{now - self._ref_t:.2f} s while the platform moves")

    async def health(self) -> dev.Health:
        """Not ok when a reading is a fault (range, frozen, stale, exception reply).

        Raises DeviceTimeout/Disconnected when the sensor cannot be asked."""
        t = time.monotonic()
        try:
            r = await self.read()
        except (DeviceFault, dev.StaleReading) as exc:
            return dev.Health(t=t, ok=False, reason=exc.reason)
        return dev.Health(t=t, ok=True, detail={"value_m": r.value_m})


# ---------------------------------------------------------------------------------------------
# Probe: `rigd probe modbus ...`


def _parse_ids(text: str) -> list[int]:
    ids: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        lo, hi = int(a), int(b or a)
        if not 0 <= lo <= hi <= 247:
            raise ConfigError(f"--ids: {part!r} not within 0..247")
        ids.extend(range(lo, hi + 1))
    return ids


async def _probe_unit(base: dict[str, Any], unit: int) -> dict[str, Any] | None:
    """What unit ``unit`` is, or None when it does not answer at all.

    A unit that answers its identity read and then goes quiet (or answers out of step) is
    reported with ``quiet`` = the reason; the scan goes on. Raises Disconnected."""
    s = ModbusSettings(driver="modbus", unit_id=unit, offline_backoff_s=0, **base)
    probe = _Probe(f"unit{unit}", s)
    await probe._open_line()
    try:
        found: dict[str, Any] = {"unit_id": unit}
        try:
            ident = await probe.read_registers(_PROBE_IDENTITY, "identity")
        except (DeviceTimeout, ProtocolError):
            return None
        except ModbusExceptionReply as exc:
            ident = {}
            found["identity_error"] = exc.reason
        found.update({k: int(v) for k, v in ident.items()})
        try:
            found.update(await _probe_kind(probe))
        except (DeviceTimeout, ProtocolError) as exc:
            found.setdefault("kind", "unknown")
            found["quiet"] = exc.reason
        return found
    finally:
        await probe.close()


_PROBE_DRIVE = parse_register_map(None, "drive")
_PROBE_SENSOR = parse_register_map(None, "sensor")
_PROBE_IDENTITY = {k: v for k, v in _PROBE_DRIVE.registers().items()
                   if k in ("model", "firmware", "serial")}


async def _probe_kind(probe: _Probe) -> dict[str, Any]:
    """Drive or sensor, by which default map's status registers the unit answers.

    Raises DeviceTimeout/ProtocolError when the unit goes quiet, Disconnected."""
    drive, sensor = _PROBE_DRIVE, _PROBE_SENSOR
    assert isinstance(drive, DriveRegisterMap) and isinstance(sensor, SensorRegisterMap)
    try:
        r = await probe.read_registers(
            {k: getattr(drive, k) for k in ("status_word", "actual_position", "alarm_code")},
            "status")
        return {"kind": "servo_drive", "status_word": int(r["status_word"]),
                "position_m": r["actual_position"], "alarm_code": int(r["alarm_code"])}
    except ModbusExceptionReply:
        pass
    try:
        specs = {k: v for k, v in sensor.registers().items() if k not in _PROBE_IDENTITY}
        r = await probe.read_registers(specs, "status")
        return {"kind": "displacement", "value_m": r["value"], "status": int(r.get("status", 0)),
                "sequence": int(r.get("sequence", 0))}
    except ModbusExceptionReply as exc:
        return {"kind": "unknown", "status_error": exc.reason}


class _Probe(ModbusDevice):
    """A bare Modbus device used by the probe."""

    async def open(self) -> None:
        """Open the line."""
        await self._open_line()

    async def stop(self, category: dev.StopCategory) -> None:
        """Nothing to stop."""

    async def health(self) -> dev.Health:
        """Always ok."""
        return dev.Health(t=time.monotonic())


async def probe_modbus(base: dict[str, Any], ids: Sequence[int]) -> list[dict[str, Any]]:
    """Scan unit ids on one line/endpoint; one dict per unit that answers.

    ``base`` holds ModbusSettings keys (transport, host, port, serial_port, ...). A unit that
    goes quiet mid-scan is listed with ``quiet``; a connection lost after the first unit is
    listed as that unit's ``error``. Raises Disconnected if the line cannot be opened."""
    found: list[dict[str, Any]] = []
    for i, unit in enumerate(ids):
        try:
            r = await _probe_unit(base, unit)
        except Disconnected as exc:
            if i == 0:
                raise
            r = {"unit_id": unit, "kind": "unknown", "error": exc.reason}
        if r is not None:
            found.append(r)
    return found


def modbus_probe_main(argv: Sequence[str] | None = None) -> int:
    """``rigd probe modbus``: list the units that answer, with identity and status.

    Exit status 0 when at least one unit answered, 1 when none did, 2 on a bad line."""
    p = argparse.ArgumentParser(prog="rigd probe modbus",
                                description="Scan a Modbus line/endpoint for drives and sensors "
                                            "(default register maps).")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--tcp", metavar="HOST[:PORT]", help="Modbus TCP endpoint")
    g.add_argument("--port", metavar="PATH", help="serial port (RTU)")
    p.add_argument("--baud", type=int, default=19200)
    p.add_argument("--parity", choices=("N", "E", "O"), default="E")
    p.add_argument("--ids", default="1-16", help="unit ids, e.g. 1-10,20 (default 1-16)")
    p.add_argument("--timeout", type=float, default=0.05,
                   help="reply timeout per unit in s (default 0.05)")
    p.add_argument("--json", action="store_true", help="one JSON object per unit")
    a = p.parse_args(argv)
    base: dict[str, Any] = {"response_timeout_s": a.timeout, "retries": 0,
                            "timeout_s": max(0.5, a.timeout * 4)}
    if a.tcp:
        host, _, port = a.tcp.partition(":")
        base.update(transport="tcp", host=host, port=int(port or 502))
    else:
        base.update(transport="rtu", serial_port=a.port, baudrate=a.baud, parity=a.parity)
    try:
        ids = _parse_ids(a.ids)
        found = asyncio.run(probe_modbus(base, ids))
    except (ConfigError, Disconnected, ValidationError) as exc:
        print(f"rigd probe modbus: {exc}", file=sys.stderr)
        return 2
    for f in found:
        if a.json:
            print(json.dumps(f))
        else:
            print("  ".join(f"{k}={v:#x}" if isinstance(v, int) and k in ("status_word", "status")
                            else f"{k}={v}" for k, v in f.items()))
    if not found:
        print("no unit answered", file=sys.stderr)
    return 0 if found else 1
