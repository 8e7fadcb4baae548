"""Dynamixel X-series arm, gripper and mobile base over Protocol 2.0, through dynamixel-sdk.

The bus
    One :class:`DynamixelBus` per serial port, shared by every device on that port (an arm and
    its gripper on one U2D2). The port's :class:`~rigd.drivers.line.Line` (the one shared-line
    implementation of every bus) owns the thread that drives the SDK's ``PortHandler`` and
    ``PacketHandler(2.0)``; async callers hand it jobs and await them, so nothing blocks the
    event loop. Stop and e-stop jobs are urgent: they go ahead of every queued normal job and
    the control tick, whichever device queued them (a job already on the wire finishes first —
    a packet cannot be interrupted).

    Per control tick (``tick_hz``) the thread sends one GroupSyncRead of an 18-byte block that
    Indirect Address/Data map onto torque enable, hardware error status, bus watchdog, moving,
    moving status, present current (load on the XL430), velocity, position, input voltage and
    temperature, and one GroupSyncWrite of the goal block (Goal Velocity, Profile Acceleration,
    Profile Velocity, Goal Position: addresses 104..119) for the servos whose goal changed —
    never register-by-register polling. Where every servo of the read answers it (the model's
    firmware table in ``dynamixel_tables``, Firmware Version(6) read at open) the read is a
    *Fast* Sync Read (0x8A; Fast Bulk Read, 0x9A, on a chain that mixes Indirect Data
    addresses): one status packet for the whole chain instead of one per servo, and one
    Return Delay Time instead of N. A Fast Sync Read that fails where a plain Sync
    Read then answers, three ticks in a row, turns the fast read off for the port (logged,
    shown in ``health()``);
    ``fast_sync_read = false`` turns it off from config. ``isAvailable`` is checked for every
    id. A failed
    transfer is retried ``retries`` times (counted in :attr:`DynamixelBus.stats`); when the
    sync read still fails, each id is pinged to find the one that stopped answering, and that
    id is taken out of the sync read and reported as a fault with its id and cause.

    Every ``await`` on the bus is bounded by the device's ``timeout_s``.

USB latency timer
    FTDI adapters (the U2D2 is an FT232H, USB id 0403:6014) hold received bytes for up to the
    *latency timer* (16 ms by default) before they send a USB packet, so every status packet
    may arrive up to 16 ms late and a control loop cannot run faster than ~30 Hz. Set it to
    1 ms: ``echo 1 > /sys/bus/usb-serial/devices/ttyUSB0/latency_timer``, or install
    ``systemd/99-rigd-u2d2.rules``, which does it when the adapter is plugged in and names it
    ``/dev/u2d2``. The SDK's own constant ``LATENCY_TIMER`` (16, in port_handler.py) only sizes
    its receive timeouts (``tx time + 2 × latency + 2 ms``); rigd sets it per port from
    ``latency_timer_ms`` (keep it at 16 when the adapter's timer is 16, use 1–4 with the rule
    installed; the emulator on a pty needs no more than the default).

Faults
    A non-zero Hardware Error Status (overload, overheating, input voltage, encoder, electrical
    shock) → :class:`~rigd.errors.DeviceFault`; an id that stops answering →
    :class:`~rigd.errors.DeviceTimeout`; corrupt status packets (CRC) →
    :class:`~rigd.errors.ProtocolError`; a port that disappears →
    :class:`~rigd.errors.Disconnected`. Each message names the id and the cause. When one servo
    of a device faults, the device's other servos are stopped in the same tick.
    ``clear_fault()`` reboots the faulted servos, restores their RAM settings, sets each goal
    to the measured position (zero velocity for wheels) and only then switches torque on, so
    it never starts motion.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import json
import logging
import math
import select
import struct
import termios
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, TypeVar

import dynamixel_sdk as sdk
import serial
from pydantic import Field, model_validator

from rigd import devices as dev
from rigd.drivers import dynamixel_tables as T
from rigd.drivers.dynamixel_tables import ControlTable, OperatingMode
from rigd.drivers.line import Line
from rigd.errors import (
    ConfigError,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    Disconnected,
    ProtocolError,
)

LOG = logging.getLogger(__name__)
R = TypeVar("R")

#: What the per-tick sync read carries, in order, mapped through Indirect Address/Data.
#: (name, address, size, signed). Address 126 is Present Current, or Present Load on XL430.
READ_BLOCK: tuple[tuple[str, int, int, bool], ...] = (
    ("torque_enable", 64, 1, False),
    ("hardware_error_status", 70, 1, False),
    ("bus_watchdog", 98, 1, False),
    ("moving", 122, 1, False),
    ("moving_status", 123, 1, False),
    ("present_effort", 126, 2, True),
    ("present_velocity", 128, 4, True),
    ("present_position", 132, 4, True),
    ("present_input_voltage", 144, 2, False),
    ("present_temperature", 146, 1, False),
)
READ_BLOCK_SIZE = sum(size for _, _, size, _ in READ_BLOCK)

#: Ticks in a row whose Fast Sync Read failed (retries included) while a plain Sync Read then
#: answered, before the port stops using the fast read (one such tick may be a loaded host).
FAST_MISSES_TO_REFUSE = 3

#: The goal block written per tick: Goal Velocity(104), Profile Acceleration(108),
#: Profile Velocity(112), Goal Position(116) — contiguous on every supported model.
GOAL_BLOCK_ADDRESS = 104
GOAL_BLOCK_SIZE = 16

_COMM_TEXT = {
    sdk.COMM_PORT_BUSY: "port busy",
    sdk.COMM_TX_FAIL: "failed to send the instruction packet",
    sdk.COMM_RX_FAIL: "failed to receive a status packet",
    sdk.COMM_TX_ERROR: "incorrect instruction packet",
    sdk.COMM_RX_TIMEOUT: "no status packet (timeout)",
    sdk.COMM_RX_CORRUPT: "corrupt status packet (CRC or length)",
    sdk.COMM_NOT_AVAILABLE: "not available",
}
_PORT_ERRORS = (serial.SerialException, OSError, termios.error)


def _all_different(values: Iterable[int]) -> bool:
    v = list(values)
    return len(v) == len(set(v))


# -- settings ----------------------------------------------------------------------------------
class DynamixelSettings(dev.DeviceSettings):
    """Keys every Dynamixel device section has (the bus and the servos' common settings)."""

    #: Serial port of the U2D2 (``/dev/u2d2`` with the udev rule) or the emulator's pty.
    port: str
    baud: int = Field(default=1_000_000, gt=0)
    #: The SDK's receive-timeout latency term (ms); see the module docstring.
    latency_timer_ms: float = Field(default=16.0, ge=0, le=255)
    #: Control ticks per second: one sync read + one sync write each.
    tick_hz: float = Field(default=50.0, gt=0, le=1000)
    #: Extra attempts for a failed transfer before it counts as a fault.
    retries: int = Field(default=2, ge=0, le=10)
    #: Bus Watchdog(98): the servos stop by themselves when rigd is silent this long (0: off).
    watchdog_s: float = Field(default=0.2, ge=0, le=2.54)
    #: Every stop ends with torque off (whatever the category).
    torque_off_on_stop: bool = False
    #: Profile Acceleration (rad/s², 0: unlimited).
    profile_acceleration_rad_s2: float = Field(default=0.0, ge=0)
    #: Seconds a rebooted servo may take to answer again.
    boot_timeout_s: float = Field(default=1.0, gt=0, le=10)
    #: Read the chain with Fast Sync Read (0x8A) where every servo's firmware answers it.
    fast_sync_read: bool = True

    @model_validator(mode="after")
    def _check_baud(self) -> DynamixelSettings:
        if self.baud not in (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000):
            raise ValueError(f"baud {self.baud} is not a Dynamixel X baud rate")
        return self


_POSITION_MODES = {"position": OperatingMode.POSITION,
                   "extended_position": OperatingMode.EXTENDED_POSITION,
                   "current_based_position": OperatingMode.CURRENT_BASED_POSITION}


class DynamixelArmSettings(DynamixelSettings, dev.ArmSettings):
    """An arm of position-controlled servos, one per joint (joints and limits: the family's)."""

    ids: tuple[int, ...]
    #: One model for every joint, or ``models`` per joint.
    model: str = "XM430-W350"
    models: tuple[str, ...] = ()
    #: joint angle = direction × servo angle + offset (servo angle 0 at tick 2048).
    offsets_rad: tuple[float, ...] = ()
    directions: tuple[int, ...] = ()
    operating_mode: Literal["position", "extended_position", "current_based_position"] = (
        "position")
    #: Write the joint limits into Min/Max Position Limit (EEPROM, only when they differ).
    write_position_limits: bool = True

    @model_validator(mode="after")
    def _lengths(self) -> DynamixelArmSettings:
        n = len(self.joints)
        for key in ("ids", "lower_rad", "upper_rad", "max_velocity_rad_s"):
            if len(getattr(self, key)) != n:
                raise ValueError(f"{key} needs {n} values, one per joint")
        for key in ("models", "offsets_rad", "directions"):
            if len(getattr(self, key)) not in (0, n):
                raise ValueError(f"{key} needs {n} values, one per joint (or none)")
        if not _all_different(self.ids) or not all(0 <= i <= T.MAX_ID for i in self.ids):
            raise ValueError("ids must be distinct, 0..252")
        if any(d not in (1, -1) for d in self.directions):
            raise ValueError("directions must be +1 or -1")
        if any(lo >= hi for lo, hi in zip(self.lower_rad, self.upper_rad, strict=True)):
            raise ValueError("lower_rad must be below upper_rad")
        if any(v <= 0 for v in self.max_velocity_rad_s):
            raise ValueError("max_velocity_rad_s must be > 0")
        for m in self.models or (self.model,):
            T.model(m)
        return self

    def joint_models(self) -> tuple[str, ...]:
        """Model of each joint."""
        return self.models or (self.model,) * len(self.joints)

    def joint_offsets(self) -> tuple[float, ...]:
        """Offset of each joint (rad)."""
        return self.offsets_rad or (0.0,) * len(self.joints)

    def joint_directions(self) -> tuple[int, ...]:
        """Direction of each joint (+1/-1)."""
        return self.directions or (1,) * len(self.joints)


class DynamixelGripperSettings(DynamixelSettings):
    """A gripper on one servo in current-based position mode.

    ``closed_rad``/``open_rad`` are servo angles (0 at tick 2048) at which the fingers are
    ``closed_m``/``open_m`` apart (linear in between); ``closed_rad`` lies past the object so
    that the fingers stall on it at ``grip_current_a``."""

    id: int = Field(ge=0, le=252)
    model: str = "XL330-M288"
    closed_rad: float
    open_rad: float
    closed_m: float = Field(default=0.0, ge=0, le=0.5)
    open_m: float = Field(default=0.06, gt=0, le=0.5)
    speed_rad_s: float = Field(default=3.0, gt=0)
    grip_current_a: float = Field(default=0.3, gt=0, le=10)
    #: A stalled closing servo drawing this share of grip_current_a holds an object.
    grasp_current_fraction: float = Field(default=0.6, gt=0, le=1)

    @model_validator(mode="after")
    def _check(self) -> DynamixelGripperSettings:
        table = T.model(self.model)
        if OperatingMode.CURRENT_BASED_POSITION not in table.modes:
            raise ValueError(f"{self.model} has no current-based position mode")
        if self.closed_rad == self.open_rad:
            raise ValueError("closed_rad and open_rad must differ")
        return self


class DynamixelBaseSettings(DynamixelSettings):
    """A differential-drive base: two wheel servos in velocity mode."""

    left_id: int = Field(ge=0, le=252)
    right_id: int = Field(ge=0, le=252)
    model: str = "XL430-W250"
    #: Servo direction of forward wheel rotation (TurtleBot: the right wheel is mirrored).
    left_direction: int = 1
    right_direction: int = -1
    wheel_radius_m: float = Field(default=0.033, gt=0, le=1)
    track_m: float = Field(default=0.160, gt=0, le=5)
    max_v_m_s: float = Field(default=0.22, gt=0, le=5)
    max_omega_rad_s: float = Field(default=2.84, gt=0, le=20)

    @model_validator(mode="after")
    def _check(self) -> DynamixelBaseSettings:
        if self.left_id == self.right_id:
            raise ValueError("left_id and right_id must differ")
        if self.left_direction not in (1, -1) or self.right_direction not in (1, -1):
            raise ValueError("wheel directions must be +1 or -1")
        T.model(self.model)
        return self


# -- readings and faults ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ServoReading:
    """One servo's part of a control tick (raw register values, ``t`` monotonic seconds)."""

    t: float
    torque: bool
    hardware_error: int
    watchdog: int
    moving: bool
    moving_status: int
    effort: int
    velocity: int
    position: int
    voltage_v: float
    temperature_c: int


FaultKind = Literal["hardware", "watchdog", "no_answer", "crc", "disconnected", "refused"]
_FAULT_ERRORS: dict[str, type[DeviceError]] = {
    "hardware": DeviceFault, "watchdog": DeviceFault, "refused": DeviceFault,
    "no_answer": DeviceTimeout, "crc": ProtocolError, "disconnected": Disconnected,
}


@dataclass(frozen=True, slots=True)
class ServoFault:
    """A latched fault of one servo: its kind, id and cause."""

    kind: FaultKind
    dxl_id: int
    cause: str
    t: float = field(default_factory=time.monotonic)

    def error(self, device: str) -> DeviceError:
        """The typed error of this fault, naming the device, the id and the cause."""
        return _FAULT_ERRORS[self.kind](device, f"id {self.dxl_id}: {self.cause}")


def _stop_lead(velocity: int, acceleration: int, latency_s: float) -> int:
    """Ticks ahead of a Present Position read at ``velocity`` (register units) where a hold
    goal stops the servo without reversing: the travel during the read-to-write latency
    (``latency_s``, the read's round trip included) plus, with a Profile Acceleration set,
    the distance the servo needs to decelerate (v²/2a)."""
    v = T.velocity_to_rad_s(velocity)
    lead = v * latency_s
    if acceleration > 0:
        a = acceleration * T.RAD_S2_PER_ACCEL_UNIT
        lead += math.copysign(v * v / (2 * a), v)
    return round(lead / T.RAD_PER_TICK)


_GOAL = struct.Struct("<4i")
_GOAL_U = struct.Struct("<4I")


def _crc_table() -> tuple[int, ...]:
    """CRC-16 of Protocol 2.0 (polynomial 0x8005, MSB first, initial 0), per byte value."""
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005 if crc & 0x8000 else crc << 1) & 0xFFFF
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """Protocol 2.0 packet CRC of ``data`` (header to the last parameter)."""
    crc = 0
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


#: How a Fast Sync Read's status packet starts: header, reserved, broadcast id.
_FAST_STATUS_HEAD = bytes((0xFF, 0xFF, 0xFD, 0x00, 0xFE))


def _instruction(instruction: int, params: bytes) -> bytes:
    """A broadcast instruction packet: header, id 0xFE, length, the byte-stuffed instruction
    and parameters (FF FF FD → FF FF FD FD), CRC (Protocol 2.0)."""
    body = (bytes((instruction,)) + params).replace(b"\xff\xff\xfd", b"\xff\xff\xfd\xfd")
    n = len(body) + 2  # the length field counts the instruction, parameters and CRC
    packet = bytes((0xFF, 0xFF, 0xFD, 0x00, T.BROADCAST_ID, n & 0xFF, n >> 8)) + body
    crc = crc16(packet)
    return packet + bytes((crc & 0xFF, crc >> 8))


def sync_write_packet(address: int, size: int, data: dict[int, bytes]) -> bytes:
    """The Sync Write (0x83) instruction packet of ``size`` bytes at ``address`` to each id
    of ``data`` (its ``size`` bytes), byte-stuffed (FF FF FD → FF FF FD FD) and checksummed,
    as Protocol 2.0 specifies (and dynamixel-sdk builds it)."""
    params = bytearray((address & 0xFF, address >> 8, size & 0xFF, size >> 8))
    for i, raw in data.items():
        params.append(i)
        params += raw
    return _instruction(T.Instruction.SYNC_WRITE, bytes(params))


@dataclass(slots=True)
class GoalBlock:
    """Raw values of the goal block (104..119)."""

    velocity: int = 0
    acceleration: int = 0
    profile_velocity: int = 0
    position: int = 0

    def raw(self) -> bytes:
        """The block's 16 bytes as the servo stores them (little-endian, two's complement)."""
        values = (self.velocity, self.acceleration, self.profile_velocity, self.position)
        try:
            return _GOAL.pack(*values)
        except struct.error:  # beyond int32: the register's unsigned reading
            return _GOAL_U.pack(*(T.to_unsigned(v, 4) for v in values))

    def encode(self) -> list[int]:
        """Little-endian bytes for GroupSyncWrite."""
        out: list[int] = []
        for v in (self.velocity, self.acceleration, self.profile_velocity, self.position):
            out.extend(T.to_unsigned(v, 4).to_bytes(4, "little"))
        return out


@dataclass(slots=True)
class _Slot:
    dxl_id: int
    table: ControlTable
    device: str
    mode: OperatingMode
    goal: GoalBlock = field(default_factory=GoalBlock)
    dirty: bool = False
    last: ServoReading | None = None
    fault: ServoFault | None = None
    excluded: bool = False
    #: Answers Fast Sync Read (model and firmware, and the device's config allows it).
    fast: bool = False


@dataclass
class BusStats:
    """Counters of one bus (read them for health and the benchmark)."""

    ticks: int = 0
    retries: int = 0
    timeouts: int = 0
    crc_errors: int = 0
    tick_times_s: list[float] = field(default_factory=list)


class _PortHandler(sdk.PortHandler):
    """The SDK's PortHandler with its LATENCY_TIMER constant taken from config per port."""

    def __init__(self, port_name: str, latency_timer_ms: float) -> None:
        super().__init__(port_name)
        self.latency_timer_ms = latency_timer_ms

    def setPacketTimeout(self, packet_length: int) -> None:
        """Receive timeout: transmit time + 2 × latency timer + 2 ms, as the SDK computes it."""
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = (self.tx_time_per_byte * packet_length
                               + self.latency_timer_ms * 2.0 + 2.0)

    def readPort(self, length: int) -> bytes:
        """What has arrived, up to ``length`` bytes, waiting (in select, without the GIL) until
        something arrives or the packet timeout is up.

        The SDK calls this in a loop until its packet timeout; on a port opened with timeout 0
        that loop spins a core and hands the GIL back and forth with the event loop for every
        empty read, which on a loaded host delays the bus thread (and stops queued behind it)."""
        left_s = (self.packet_timeout - self.getTimeSinceStart()) / 1000.0
        if left_s > 0:
            select.select([self.ser.fd], [], [], min(left_s, 0.1))
        return bytes(self.ser.read(length))


def _fast_read(read: Callable[[], int]) -> int:
    """A Fast Sync/Bulk Read through the SDK, its result code.

    dynamixel-sdk 4.1.0 takes the first valid status packet as the fast reply; when that is a
    late status packet of an earlier instruction (an id's own, not 0xFE), its parser indexes
    past the end (IndexError). That is a corrupt reply, counted and retried like one."""
    try:
        return int(read())
    except (IndexError, KeyError):
        return int(sdk.COMM_RX_CORRUPT)


class _BlockReader:
    """The per-tick read of the indirect block: one GroupSyncRead when every servo has its
    Indirect Data at the same address, else one GroupBulkRead (XL330 keeps it at 208, the
    XM/XL430 at 224), so mixed chains still cost one instruction packet per tick; with ``fast``
    the Fast Sync/Bulk Read, one status packet for the chain."""

    def __init__(self, port: Any, ph: Any, starts: dict[int, int], fast: bool = False) -> None:
        self.port = port
        self.starts = starts
        self.sync = len(set(starts.values())) == 1
        self.fast = fast
        self._fast_inst: bytes | None = None
        #: The blocks of the last Fast Sync Read (None: none, or the SDK read the last one).
        self._fast_data: dict[int, bytes] | None = None
        if self.sync:
            self.start = next(iter(starts.values()))
            self.group = sdk.GroupSyncRead(port, ph, self.start, READ_BLOCK_SIZE)
            for i in starts:
                self.group.addParam(i)
        else:
            self.group = sdk.GroupBulkRead(port, ph)
            for i, a in starts.items():
                self.group.addParam(i, a, READ_BLOCK_SIZE)

    @property
    def kind(self) -> str:
        """What goes on the wire: "[fast ]sync read" or "[fast ]bulk read"."""
        return ("fast " if self.fast else "") + ("sync read" if self.sync else "bulk read")

    def txrx(self) -> int:
        """One transfer; the SDK's communication result."""
        self._fast_data = None
        if self.fast and self.sync:
            return self._fast_sync_txrx()
        if self.fast:
            return _fast_read(self.group.fastBulkRead)
        return int(self.group.txRxPacket())

    def _fast_sync_txrx(self) -> int:
        """The Fast Sync Read as the SDK sends and checks it (one instruction packet; one
        status packet from 0xFE, its last CRC over the whole packet), read whole and checked
        in one pass: the tick's turnaround is wire time lost. An SDK result code."""
        port, ids = self.port, list(self.starts)
        if self._fast_inst is None:
            self._fast_inst = _instruction(T.Instruction.FAST_SYNC_READ, bytes(
                (self.start & 0xFF, self.start >> 8, READ_BLOCK_SIZE & 0xFF, READ_BLOCK_SIZE >> 8,
                 *ids)))
        port.clearPort()
        if port.writePort(self._fast_inst) != len(self._fast_inst):
            return int(sdk.COMM_TX_FAIL)
        port.setPacketTimeout((11 + READ_BLOCK_SIZE) * len(ids))  # as the SDK's syncReadTx
        step = READ_BLOCK_SIZE + 4  # error, id, data, CRC
        want = 8 + step * len(ids)
        buf = bytearray()
        while True:
            buf += port.readPort(want - len(buf))
            at = buf.find(_FAST_STATUS_HEAD)
            if at != 0:  # bytes of no status of ours before it (a late reply): dropped
                del buf[:at if at > 0 else max(0, len(buf) - len(_FAST_STATUS_HEAD) + 1)]
            if len(buf) >= want:
                break
            if port.isPacketTimeout():
                return int(sdk.COMM_RX_TIMEOUT if not buf else sdk.COMM_RX_CORRUPT)
        if (buf[5] | buf[6] << 8) != want - 7 or buf[7] != T.Instruction.STATUS or \
                crc16(bytes(buf[:want - 2])) != (buf[want - 2] | buf[want - 1] << 8):
            return int(sdk.COMM_RX_CORRUPT)
        data = {}
        for at in range(8, want, step):
            if buf[at + 1] not in self.starts:
                return int(sdk.COMM_RX_CORRUPT)
            data[buf[at + 1]] = bytes(buf[at + 2:at + 2 + READ_BLOCK_SIZE])
        self._fast_data = data
        return int(sdk.COMM_SUCCESS)

    def block(self, dxl_id: int) -> bytes | None:
        """The id's block from the last transfer, or None when it is not available."""
        if self._fast_data is not None:
            return self._fast_data.get(dxl_id)
        a = self.starts[dxl_id]
        if not self.group.isAvailable(dxl_id, a, READ_BLOCK_SIZE):
            return None
        d = self.group.data_dict[dxl_id]
        data = d if self.sync else d[0]
        return bytes(data[:READ_BLOCK_SIZE])


@dataclass(eq=False)
class _StopRequest:
    """One device's stop, waiting for the bus thread (see :meth:`DynamixelBus.stop`)."""

    device: str
    #: The device's ids and each one's Profile Acceleration (raw units).
    accel: dict[int, int]
    #: The hold goal of one id at a position (ticks).
    hold: Callable[[int, int], GoalBlock]
    uncontrolled: bool
    torque_off: bool
    done: concurrent.futures.Future[None] = field(default_factory=concurrent.futures.Future)


def _quiet(fut: asyncio.Future[Any]) -> None:
    """Retrieve a finished background turn's outcome (nobody waits on it)."""
    if not fut.cancelled() and (exc := fut.exception()) is not None:
        LOG.debug("a stop turn that found its stop done ended with %r", exc)


def _for_device(exc: BaseException, device: str, port: str) -> BaseException:
    """``exc`` as an error of ``device`` (a shared stop failed for every device in it)."""
    if isinstance(exc, DeviceError):
        return type(exc)(device, exc.reason)
    if isinstance(exc, _PORT_ERRORS):
        return Disconnected(device, f"{port}: stop: {exc}")
    return exc


# -- the bus ------------------------------------------------------------------------------------
class DynamixelBus:
    """One serial port, one SDK port/packet handler, one thread; shared by its devices.

    Use :meth:`acquire` / :meth:`release` (reference counted per port)."""

    _buses: ClassVar[dict[str, DynamixelBus]] = {}
    _buses_lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, port: str, baud: int, latency_timer_ms: float, tick_hz: float,
                 retries: int) -> None:
        self.port_name = port
        self.baud = baud
        self.latency_timer_ms = latency_timer_ms
        self.period_s = 1.0 / tick_hz
        self.retries = retries
        self.stats = BusStats()
        self.users = 0
        self.disconnected: str | None = None
        self._lock = threading.RLock()
        self._slots: dict[int, _Slot] = {}
        #: The one line of this port (rigd.drivers.line): jobs and the control tick take turns
        #: on its thread, stops ahead of queued work.
        self.line = Line(port)
        self._tick_waiters: list[concurrent.futures.Future[float]] = []
        self._stops: list[_StopRequest] = []
        #: The queued urgent turn that will take the waiting stops (None: none queued).
        self._stop_turn: object | None = None
        self.port = _PortHandler(port, latency_timer_ms)
        self.ph = sdk.PacketHandler(2.0)
        self._gsr: _BlockReader | None = None
        self._gsr_key: tuple[tuple[int, ...], bool] = ((), False)
        #: Why Fast Sync Read was turned off on this port at run time (None: it was not).
        self.fast_refused: str | None = None
        self._fast_misses = 0
        self._fault_listeners: dict[str, Callable[[ServoFault], None]] = {}

    # -- lifecycle ------------------------------------------------------------------------------
    @classmethod
    def acquire(cls, s: DynamixelSettings, device: str) -> DynamixelBus:
        """The bus of ``s.port`` (opened and started on first use).

        Raises Disconnected when the port cannot be opened, ConfigError when another device
        opened the same port with a different baud rate."""
        with cls._buses_lock:
            bus = cls._buses.get(s.port)
            if bus is not None and bus.disconnected is not None and bus.users == 0:
                bus = None
            if bus is None:
                bus = cls(s.port, s.baud, s.latency_timer_ms, s.tick_hz, s.retries)
                bus._open(device)
                cls._buses[s.port] = bus
            elif bus.baud != s.baud:
                raise ConfigError(f"{device}: port {s.port} is already open at {bus.baud} baud, "
                                  f"not {s.baud}")
            bus.users += 1
            return bus

    def release(self) -> None:
        """Drop one user; the last one stops the thread and closes the port."""
        with self._buses_lock:
            self.users -= 1
            if self.users > 0:
                return
            if self._buses.get(self.port_name) is self:
                del self._buses[self.port_name]
        self.line.close("bus closed")
        self._fail_waiters("bus closed")
        if self.port.is_open:
            try:
                self.port.closePort()
            except _PORT_ERRORS as exc:  # the port is already gone; nothing left to close
                LOG.debug("closing %s: %s", self.port_name, exc)

    def _open(self, device: str) -> None:
        try:
            ok = self.port.openPort() and self.port.setBaudRate(self.baud)
        except _PORT_ERRORS as exc:
            raise Disconnected(device, f"cannot open {self.port_name}: {exc}") from exc
        if not ok:
            raise Disconnected(device, f"cannot open {self.port_name} at {self.baud} baud")
        self.line.set_periodic(self.period_s, self._tick_guarded)

    # -- servos -----------------------------------------------------------------------------------
    def attach(self, slots: Iterable[_Slot], on_fault: Callable[[ServoFault], None]) -> None:
        """Register a device's servos (their ids must be free on this bus)."""
        with self._lock:
            slots = list(slots)
            for sl in slots:
                other = self._slots.get(sl.dxl_id)
                if other is not None and other.device != sl.device:
                    raise ConfigError(f"{sl.device}: id {sl.dxl_id} on {self.port_name} is "
                                      f"already used by {other.device}")
            for sl in slots:
                self._slots[sl.dxl_id] = sl
                self._fault_listeners[sl.device] = on_fault

    def detach(self, device: str) -> None:
        """Forget a device's servos."""
        with self._lock:
            for i in [i for i, sl in self._slots.items() if sl.device == device]:
                del self._slots[i]
            self._fault_listeners.pop(device, None)

    def slot(self, dxl_id: int) -> _Slot:
        """The registered servo ``dxl_id``."""
        return self._slots[dxl_id]

    @property
    def read_kind(self) -> str:
        """What the control tick sends: "[fast ]sync read" or "[fast ]bulk read"."""
        gsr = self._gsr
        return gsr.kind if gsr is not None else "none yet"

    # -- the async face ---------------------------------------------------------------------------
    async def call(self, fn: Callable[[], R], device: str, timeout_s: float,
                   urgent: bool = False, what: str = "call") -> R:
        """Run ``fn`` on the bus thread; ``urgent`` goes ahead of every queued normal job, this
        device's or another's on the port (:class:`~rigd.drivers.line.Line`).

        Raises DeviceTimeout after ``timeout_s`` s, Disconnected when the port is gone, and
        whatever typed error ``fn`` raises."""
        if self.disconnected is not None:
            raise Disconnected(device, f"{self.port_name}: {self.disconnected}")

        def guarded() -> R:
            try:
                return fn()
            except DeviceError:
                raise  # the job's own typed error (a DeviceTimeout is an OSError too)
            except _PORT_ERRORS as exc:
                self._lost(f"port lost: {exc}")
                raise Disconnected(device, f"{self.port_name}: {self.disconnected}") from exc

        return await self.line.run(guarded, device, what, timeout_s, urgent=urgent)

    async def stop(self, req: _StopRequest, timeout_s: float) -> None:
        """Stop ``req``'s servos in the next urgent turn of the line. Stops of other devices on
        this port waiting by then go in the same packets (one read of every id, one goal write,
        one torque write): an e-stop of an arm and its gripper costs one turn, not two in a row.

        Raises DeviceTimeout (``timeout_s``), Disconnected, and the typed errors of the stop."""
        if self.disconnected is not None:
            raise Disconnected(req.device, f"{self.port_name}: {self.disconnected}")
        turn: object | None = None
        with self._lock:
            self._stops.append(req)
            if self._stop_turn is None:  # else the queued turn takes this one too
                turn = self._stop_turn = object()
        if turn is not None:
            # The tick may take the stop between its read and its write (before this turn
            # comes): the stop is done when req.done is, whichever ran it.
            job = asyncio.ensure_future(
                self.call(self._run_stops, req.device, timeout_s, urgent=True, what="stop"))
            try:
                await asyncio.wait((job, asyncio.wrap_future(req.done)),
                                   return_when=asyncio.FIRST_COMPLETED)
            except BaseException as exc:  # cancelled: the turn is given up, as its stops
                job.cancel()
                self._fail_stops(turn, exc)
                raise
            if not job.done():
                job.add_done_callback(_quiet)  # an empty turn now; its failure serves nobody
            elif (err := job.exception()) is not None:
                self._fail_stops(turn, err)  # if it never ran, nobody waiting on it is served
                if not req.done.done():
                    raise err
        cm = asyncio.timeout(timeout_s)
        try:
            async with cm:
                await asyncio.wrap_future(req.done)
        except TimeoutError:
            if not cm.expired():
                raise
            raise DeviceTimeout(req.device, f"stop: no answer from {self.port_name} within "
                                            f"{timeout_s} s") from None

    @property
    def stops_waiting(self) -> int:
        """Stop requests not yet taken by the bus thread."""
        with self._lock:
            return len(self._stops)

    def _fail_stops(self, turn: object, exc: BaseException) -> None:
        with self._lock:
            if self._stop_turn is not turn:
                return  # the turn ran (and took its batch) before it failed
            self._stop_turn = None
            pending, self._stops = self._stops, []
        for r in pending:
            if not r.done.done():
                r.done.set_exception(_for_device(exc, r.device, self.port_name))

    def _run_stops(self, fresh_t: float | None = None) -> None:
        with self._lock:
            batch, self._stops = self._stops, []
            self._stop_turn = None  # a queued turn that finds no batch does nothing
        if not batch:
            return
        try:
            self._stop_batch(batch, fresh_t)
        except BaseException as exc:
            for r in batch:
                if not r.done.done():
                    r.done.set_exception(_for_device(exc, r.device, self.port_name))
            raise
        for r in batch:
            if not r.done.done():
                r.done.set_result(None)

    def _stops_in_tick(self, t_sent: float) -> None:
        """Bus thread, between the tick's read and its write: the stops waiting by now, on
        the positions and velocities that read (sent at ``t_sent``) just brought."""
        try:
            self._run_stops(t_sent)
        except DeviceError as exc:  # handed to the stops' callers; the tick goes on
            LOG.error("%s: stop in the tick: %s", self.port_name, exc)

    def _present(self, ids: list[int], fresh_t: float | None) -> tuple[
            dict[int, tuple[int, int]], float]:
        """(velocity, position) of ``ids`` and when they were read: from the tick's read sent
        at ``fresh_t`` where it has them, else by a read now."""
        present: dict[int, tuple[int, int]] = {}
        if fresh_t is not None:
            with self._lock:
                for i in ids:
                    last = self._slots[i].last
                    if last is not None and last.t >= fresh_t:
                        present[i] = (last.velocity, last.position)
        missing = [i for i in ids if i not in present]
        t_read = fresh_t if fresh_t is not None and not missing else time.monotonic()
        if missing:
            present.update(self.read_present_motion(missing))
        return present, t_read

    def _stop_batch(self, batch: list[_StopRequest], fresh_t: float | None = None) -> None:
        """Bus thread: torque off at once (category 0), every id's motion (from the tick's
        read sent at ``fresh_t``, else one read now), one hold-goal write, torque off
        (categories 0, 1 or ``torque_off_on_stop``)."""
        with self._lock:
            ids = [[i for i in r.accel if (sl := self._slots.get(i)) is not None
                    and not sl.excluded] for r in batch]
        every = [i for part in ids for i in part]
        if not every:
            return
        off_now = {i: 0 for r, part in zip(batch, ids, strict=True) if r.uncontrolled
                   for i in part}
        if off_now:
            self.sync_write(64, 1, off_now)
        present, t_read = self._present(every, fresh_t)
        goals: dict[int, GoalBlock] = {}
        for r, part in zip(batch, ids, strict=True):
            for i in part:
                if i in present:
                    vel, pos = present[i]
                    pos += _stop_lead(vel, r.accel[i], time.monotonic() - t_read)
                elif (last := self._slots[i].last) is not None:
                    pos = last.position
                else:
                    continue
                goals[i] = r.hold(i, pos)
        if goals:
            self.sync_write_goals(goals)
            with self._lock:
                for i, g in goals.items():
                    self._slots[i].goal = g
                    self._slots[i].dirty = False
        off = {i: 0 for r, part in zip(batch, ids, strict=True) if r.torque_off for i in part}
        if off:
            self.sync_write(64, 1, off)

    async def next_tick(self, device: str, timeout_s: float) -> float:
        """Wait for the next control tick to complete; returns its time.

        Raises DeviceTimeout, Disconnected."""
        if self.disconnected is not None:
            raise Disconnected(device, f"{self.port_name}: {self.disconnected}")
        fut: concurrent.futures.Future[float] = concurrent.futures.Future()
        with self._lock:
            self._tick_waiters.append(fut)
        try:
            async with asyncio.timeout(timeout_s):
                return await asyncio.wrap_future(fut)
        except TimeoutError:
            fut.cancel()
            raise DeviceTimeout(device, f"no control tick on {self.port_name} within "
                                        f"{timeout_s} s") from None
        except Disconnected as exc:
            raise Disconnected(device, exc.reason) from exc

    async def readings(self, ids: Sequence[int], device: str, timeout_s: float
                       ) -> list[ServoReading]:
        """The servos' part of the next control tick.

        Raises the typed error of the first faulted id, DeviceTimeout, Disconnected."""
        await self.next_tick(device, timeout_s)
        out = []
        with self._lock:
            for i in ids:
                sl = self._slots[i]
                if sl.fault is not None:
                    raise sl.fault.error(device)
                if sl.last is None:
                    raise DeviceTimeout(device, f"id {i}: no reading yet")
                out.append(sl.last)
        return out

    async def set_goals(self, goals: dict[int, GoalBlock], device: str, timeout_s: float
                        ) -> None:
        """Stage goals for the next tick's GroupSyncWrite and wait until it was sent.

        Raises the typed error of a faulted id, DeviceTimeout, Disconnected."""
        with self._lock:
            for i in goals:
                sl = self._slots[i]
                if sl.fault is not None:
                    raise sl.fault.error(device)
            for i, g in goals.items():
                self._slots[i].goal = g
                self._slots[i].dirty = True
        await self.next_tick(device, timeout_s)

    # -- the thread -------------------------------------------------------------------------------
    def _tick_guarded(self) -> None:
        """The control tick as the line's periodic job: a lost port or a bug ends the bus."""
        if self.disconnected is not None:
            return
        try:
            self._tick()
        except DeviceError as exc:  # typed errors are latched per servo; one here is a bug
            LOG.exception("%s: control tick failed", self.port_name)
            self._lost(f"control tick failed: {exc}")
        except _PORT_ERRORS as exc:
            self._lost(f"port lost: {exc}")
        except Exception as exc:  # a bug in a tick: logged, handed to every waiter, bus closed
            LOG.exception("%s: control tick failed", self.port_name)
            self._lost(f"control tick failed: {exc!r}")

    def _lost(self, cause: str) -> None:
        """The port is gone: fail every waiter and queued job, latch Disconnected on every
        servo, close the line."""
        self.disconnected = cause
        LOG.error("%s: %s", self.port_name, cause)
        with self._lock:
            for sl in self._slots.values():
                if sl.fault is None or sl.fault.kind != "disconnected":
                    sl.fault = ServoFault("disconnected", sl.dxl_id, cause)
            listeners = list(self._fault_listeners.items())
            slots = list(self._slots.values())
        for dev_name, cb in listeners:
            for sl in slots:
                if sl.device == dev_name and sl.fault is not None:
                    cb(sl.fault)
                    break
        self._fail_waiters(cause)
        self.line.close(cause)  # queued jobs fail with Disconnected naming the cause

    def _fail_waiters(self, cause: str) -> None:
        with self._lock:
            waiters, self._tick_waiters = self._tick_waiters, []
        for w in waiters:
            if not w.done():
                w.set_exception(Disconnected("bus", f"{self.port_name}: {cause}"))

    def _tick(self) -> None:
        """One sync read and one goal write. The wire is idle from the read's status packet
        until the write is sent, so a clean read (every id answered, no error bit) sends the
        staged goals first and decodes after; a read with something to handle (a new fault
        stops its servo's siblings in this write) or a stop waiting (it goes between the read
        and the write, on this read) decodes first."""
        t0 = time.perf_counter()
        with self._lock:
            ids = tuple(i for i, sl in self._slots.items() if not sl.excluded)
        if ids:
            t_sent = time.monotonic()
            gsr, result = self._transfer(ids)
            blocks = self._blocks(gsr, ids) if result == sdk.COMM_SUCCESS else None
            if blocks is not None and not self._stops and _clean(blocks):
                self._sync_write_goals()
                self._take(ids, result, blocks)
            else:
                self._take(ids, result, blocks)
                if self._stops:
                    self._stops_in_tick(t_sent)
                self._sync_write_goals()
        self.stats.ticks += 1
        self.stats.tick_times_s.append(time.perf_counter() - t0)
        if len(self.stats.tick_times_s) > 10000:
            del self.stats.tick_times_s[:5000]
        now = time.monotonic()
        with self._lock:
            waiters, self._tick_waiters = self._tick_waiters, []
        for w in waiters:
            if not w.done():
                w.set_result(now)

    def fast_ok(self, ids: Iterable[int]) -> bool:
        """True when a Fast Sync Read of ``ids`` may be sent (every one answers it)."""
        return self.fast_refused is None and all(self._slots[i].fast for i in ids)

    def _group_read(self, ids: tuple[int, ...]) -> _BlockReader:
        key = (ids, self.fast_ok(ids))
        if self._gsr is None or self._gsr_key != key:
            self._gsr = _BlockReader(self.port, self.ph,
                                     {i: self._slots[i].table.indirect_data_start for i in ids},
                                     fast=key[1])
            self._gsr_key = key
        return self._gsr

    def _refuse_fast(self, result: int) -> None:
        self.fast_refused = (f"Fast Sync/Bulk Read failed ({_COMM_TEXT.get(result, str(result))})"
                             " where the plain read answers; using the plain read")
        LOG.warning("%s: %s", self.port_name, self.fast_refused)

    def _sync_read(self, ids: tuple[int, ...]) -> None:
        """One sync read of ``ids``, decoded into their slots (faults latched)."""
        gsr, result = self._transfer(ids)
        blocks = self._blocks(gsr, ids) if result == sdk.COMM_SUCCESS else None
        self._take(ids, result, blocks)

    def _transfer(self, ids: tuple[int, ...]) -> tuple[_BlockReader, int]:
        """The read of the tick with its retries (a failed fast read repeated as a plain
        one): the reader and the SDK's result."""
        gsr = self._group_read(ids)
        result = sdk.COMM_TX_FAIL
        for attempt in range(self.retries + 1):
            result = gsr.txrx()
            if result == sdk.COMM_SUCCESS:
                break
            self._count(result)
            if attempt < self.retries:
                self.stats.retries += 1
        if result not in (sdk.COMM_SUCCESS, sdk.COMM_TX_FAIL, sdk.COMM_TX_ERROR) and gsr.fast:
            plain = _BlockReader(self.port, self.ph, gsr.starts)
            r2 = plain.txrx()
            if r2 == sdk.COMM_SUCCESS:  # the chain answers, just not (this time) the fast read
                self._fast_misses += 1
                if self._fast_misses >= FAST_MISSES_TO_REFUSE:
                    self._refuse_fast(result)
                    self._gsr, self._gsr_key = plain, (ids, False)
                gsr, result = plain, r2
            else:
                self._count(r2)
        elif result == sdk.COMM_SUCCESS and gsr.fast:
            self._fast_misses = 0
        return gsr, result

    @staticmethod
    def _blocks(gsr: _BlockReader, ids: tuple[int, ...]) -> dict[int, bytes | None]:
        """Each id's block of the last transfer (None: missing)."""
        return {i: gsr.block(i) for i in ids}

    def _take(self, ids: tuple[int, ...], result: int, blocks: dict[int, bytes | None] | None
              ) -> None:
        """Decode a transfer into the slots; latch new faults (and stop their siblings); a
        failed transfer is diagnosed."""
        t = time.monotonic()
        if result != sdk.COMM_SUCCESS or blocks is None:
            if result in (sdk.COMM_TX_FAIL, sdk.COMM_TX_ERROR):
                raise serial.SerialException(f"sync read: {_COMM_TEXT.get(result, result)}")
            self._diagnose(ids, result)
            return
        new_faults: list[ServoFault] = []
        with self._lock:
            for i in ids:
                sl = self._slots.get(i)
                if sl is None:  # detached during the transfer
                    continue
                raw = blocks[i]
                if raw is None:
                    f = ServoFault("no_answer", i, "missing from the sync read")
                    sl.fault, sl.excluded = f, True
                    new_faults.append(f)
                    continue
                r = _decode(raw, t)
                sl.last = r
                if sl.fault is None:
                    if r.hardware_error:
                        sl.fault = ServoFault("hardware", i, "hardware error: "
                                              + T.describe_hardware_error(r.hardware_error))
                        new_faults.append(sl.fault)
                    elif r.watchdog == T.WATCHDOG_ERROR:
                        sl.fault = ServoFault("watchdog", i, "bus watchdog expired (the servo "
                                              "stopped; goal writes refused)")
                        new_faults.append(sl.fault)
        for f in new_faults:
            self._on_new_fault(f)

    def _count(self, result: int) -> None:
        if result == sdk.COMM_RX_CORRUPT:
            self.stats.crc_errors += 1
        elif result == sdk.COMM_RX_TIMEOUT:
            self.stats.timeouts += 1

    def _diagnose(self, ids: tuple[int, ...], result: int) -> None:
        """The sync read failed: ping each id to find the one(s) at fault."""
        faults = []
        for i in ids:
            r = sdk.COMM_TX_FAIL
            for _ in range(self.retries + 1):
                _, r, _ = self.ph.ping(self.port, i)
                if r == sdk.COMM_SUCCESS:
                    break
                self._count(r)
            if r != sdk.COMM_SUCCESS:
                kind: FaultKind = "crc" if r == sdk.COMM_RX_CORRUPT else "no_answer"
                cause = ("CRC errors: " if kind == "crc" else "stopped answering: ") + \
                    _COMM_TEXT.get(r, str(r))
                faults.append(ServoFault(kind, i, cause))
        if not faults:
            # Everyone answers a ping, yet the sync read fails: blame the read itself.
            kind2: FaultKind = "crc" if result == sdk.COMM_RX_CORRUPT else "no_answer"
            faults = [ServoFault(kind2, ids[0], f"sync read failed: "
                                                f"{_COMM_TEXT.get(result, str(result))}")]
            with self._lock:
                sl2 = self._slots.get(ids[0])
                if sl2 is not None and sl2.fault is None:
                    sl = sl2
                    sl.fault = faults[0]
                    self._on_new_fault(faults[0])
            return
        with self._lock:
            faults = [f for f in faults if f.dxl_id in self._slots]
            for f in faults:
                sl = self._slots[f.dxl_id]
                sl.excluded = True
                if sl.fault is None or sl.fault.kind not in ("no_answer", "crc"):
                    sl.fault = f
        for f in faults:
            self._on_new_fault(f)

    def _on_new_fault(self, f: ServoFault) -> None:
        """Stop the faulted servo's siblings in this tick; tell its device."""
        LOG.error("%s: id %d: %s", self.port_name, f.dxl_id, f.cause)
        with self._lock:
            if f.dxl_id not in self._slots:
                return
            device = self._slots[f.dxl_id].device
            for sl in self._slots.values():
                if sl.device != device or sl.fault is not None or sl.last is None:
                    continue
                if sl.mode == OperatingMode.VELOCITY:
                    sl.goal = GoalBlock(0, sl.goal.acceleration, sl.goal.profile_velocity,
                                        sl.last.position)
                else:
                    sl.goal = GoalBlock(0, sl.goal.acceleration, sl.goal.profile_velocity,
                                        sl.last.position)
                sl.dirty = True
            cb = self._fault_listeners.get(device)
        if cb is not None:
            cb(f)

    def _sync_write_goals(self) -> None:
        with self._lock:
            dirty = [(i, sl.goal) for i, sl in self._slots.items()
                     if sl.dirty and not sl.excluded and sl.fault is None]
            for i, _ in dirty:
                self._slots[i].dirty = False
        if dirty:
            self.sync_write_goals(dict(dirty))

    # -- blocking primitives (bus thread only) ----------------------------------------------------
    def sync_write_goals(self, goals: dict[int, GoalBlock]) -> None:
        """One Sync Write of the goal block (no status packets). Bus thread only.

        The packet the SDK's GroupSyncWrite would send, built here: it is the one packet of
        the tick sent after a status packet, so its building is wire time lost (the SDK
        stuffs and checksums it byte by byte in lists)."""
        packet = sync_write_packet(GOAL_BLOCK_ADDRESS, GOAL_BLOCK_SIZE,
                                   {i: g.raw() for i, g in goals.items()})
        if self.port.is_using:
            raise serial.SerialException(f"sync write: {_COMM_TEXT[sdk.COMM_PORT_BUSY]}")
        if self.port.writePort(packet) != len(packet):
            raise serial.SerialException(f"sync write: {_COMM_TEXT[sdk.COMM_TX_FAIL]}")

    def sync_write(self, address: int, size: int, values: dict[int, int]) -> None:
        """One GroupSyncWrite of one item. Bus thread only."""
        gsw = sdk.GroupSyncWrite(self.port, self.ph, address, size)
        for i, v in values.items():
            gsw.addParam(i, list(T.to_unsigned(v, size).to_bytes(size, "little")))
        r = gsw.txPacket()
        if r != sdk.COMM_SUCCESS:
            raise serial.SerialException(f"sync write: {_COMM_TEXT.get(r, r)}")

    def _check(self, device: str, dxl_id: int, what: str, result: int, error: int,
               attempt_ok: bool = True) -> None:
        if result != sdk.COMM_SUCCESS:
            if result in (sdk.COMM_TX_FAIL, sdk.COMM_TX_ERROR):
                raise serial.SerialException(f"{what}: {_COMM_TEXT.get(result, result)}")
            cls: type[DeviceError] = (ProtocolError if result == sdk.COMM_RX_CORRUPT
                                      else DeviceTimeout)
            raise cls(device, f"id {dxl_id}: {what}: {_COMM_TEXT.get(result, str(result))}")
        code = error & ~T.ALERT_BIT
        if code:
            name = T.StatusError(code).name if code in tuple(T.StatusError) else str(code)
            raise DeviceFault(device, f"id {dxl_id}: {what} refused: {name} error")

    def _retry(self, fn: Callable[[], tuple[Any, int, int]]) -> tuple[Any, int, int]:
        out = fn()
        for _ in range(self.retries):
            if out[1] not in (sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
                break
            self._count(out[1])
            self.stats.retries += 1
            out = fn()
        return out

    def write(self, device: str, dxl_id: int, item: T.Item, value: int) -> None:
        """Write one item with status (retried). Bus thread only.

        Raises DeviceTimeout, ProtocolError, DeviceFault (refused), serial errors."""
        self.write_bytes(device, dxl_id, item.address,
                         T.to_unsigned(value, item.size).to_bytes(item.size, "little"),
                         f"write {item.name}={value}")

    def write_bytes(self, device: str, dxl_id: int, address: int, data: bytes,
                    what: str) -> None:
        """Write ``data`` from ``address`` with status (retried: the write is idempotent).
        Bus thread only. Raises as :meth:`write`, naming ``what``."""
        payload = list(data)

        def once() -> tuple[Any, int, int]:
            r, e = self.ph.writeTxRx(self.port, dxl_id, address, len(payload), payload)
            return None, r, e

        _, r, e = self._retry(once)
        self._check(device, dxl_id, what, r, e)

    def read(self, device: str, dxl_id: int, item: T.Item) -> int:
        """Read one item (retried). Bus thread only. Raises as :meth:`write`."""
        data, r, e = self._retry(
            lambda: self.ph.readTxRx(self.port, dxl_id, item.address, item.size))
        self._check(device, dxl_id, f"read {item.name}", r, e)
        raw = int.from_bytes(bytes(data[:item.size]), "little")
        return T.to_signed(raw, item.size) if item.signed else raw

    def ping(self, device: str, dxl_id: int) -> tuple[int, int]:
        """(model number, alert-flag error byte) of ``dxl_id``. Bus thread only."""
        model_no, r, e = self._retry(lambda: self.ph.ping(self.port, dxl_id))
        self._check(device, dxl_id, "ping", r, e)
        return int(model_no), e

    def reboot(self, device: str, dxl_id: int, boot_timeout_s: float) -> None:
        """REBOOT and wait until the servo answers a ping again. Bus thread only."""
        r, e = self.ph.reboot(self.port, dxl_id)
        self._check(device, dxl_id, "reboot", r, e & T.ALERT_BIT)
        deadline = time.monotonic() + boot_timeout_s
        while True:
            time.sleep(0.02)
            _, r, _ = self.ph.ping(self.port, dxl_id)
            if r == sdk.COMM_SUCCESS:
                return
            if time.monotonic() > deadline:
                raise DeviceTimeout(device, f"id {dxl_id}: no answer {boot_timeout_s} s after "
                                            "reboot")

    def read_present_motion(self, ids: Sequence[int]) -> dict[int, tuple[int, int]]:
        """Fresh (Present Velocity, Present Position) of ``ids`` by one (Fast) Sync Read of
        128..135 (ids that fail are left out; a failed fast read is repeated as a plain one)."""
        gsr = sdk.GroupSyncRead(self.port, self.ph, 128, 8)
        for i in ids:
            gsr.addParam(i)
        r = _fast_read(gsr.fastSyncRead) if self.fast_ok(ids) else sdk.COMM_NOT_AVAILABLE
        if r != sdk.COMM_SUCCESS:
            r = gsr.txRxPacket()
        if r in (sdk.COMM_TX_FAIL, sdk.COMM_TX_ERROR):
            raise serial.SerialException(f"sync read: {_COMM_TEXT.get(r, r)}")
        out = {}
        for i in ids:
            if r == sdk.COMM_SUCCESS and gsr.isAvailable(i, 128, 8):
                out[i] = (T.to_signed(gsr.getData(i, 128, 4), 4),
                          T.to_signed(gsr.getData(i, 132, 4), 4))
        return out

    def clear_slot(self, dxl_id: int, goal: GoalBlock, reading: ServoReading | None) -> None:
        """After recovery: the servo is back in the sync read with ``goal`` as its goal."""
        with self._lock:
            sl = self._slots[dxl_id]
            sl.fault = None
            sl.excluded = False
            sl.goal = goal
            sl.dirty = False
            if reading is not None:
                sl.last = reading
            self._gsr = None


#: struct format of READ_BLOCK (little-endian; sizes 1/2/4 and signedness from the table).
_BLOCK_FORMAT = "<" + "".join({(1, False): "B", (2, False): "H", (4, False): "I",
                               (1, True): "b", (2, True): "h", (4, True): "i"}[(size, signed)]
                              for _, _, size, signed in READ_BLOCK)
_BLOCK = struct.Struct(_BLOCK_FORMAT)
_BLOCK_NAMES = tuple(name for name, _, _, _ in READ_BLOCK)


def _offset(name: str) -> int:
    """Where ``name`` sits in READ_BLOCK (bytes)."""
    at = 0
    for item, _, size, _ in READ_BLOCK:
        if item == name:
            return at
        at += size
    raise KeyError(name)


_AT_ERROR = _offset("hardware_error_status")
_AT_WATCHDOG = _offset("bus_watchdog")


def _clean(blocks: dict[int, bytes | None]) -> bool:
    """True when decoding these blocks can latch no fault: every id answered, no hardware
    error, no expired bus watchdog (what :meth:`DynamixelBus._take` latches)."""
    return all(raw is not None and not raw[_AT_ERROR] and raw[_AT_WATCHDOG] != T.WATCHDOG_ERROR
               for raw in blocks.values())


def _decode(raw: bytes, t: float) -> ServoReading:
    v = dict(zip(_BLOCK_NAMES, _BLOCK.unpack_from(raw), strict=True))
    return ServoReading(t=t, torque=v["torque_enable"] == 1,
                        hardware_error=v["hardware_error_status"], watchdog=v["bus_watchdog"],
                        moving=v["moving"] == 1, moving_status=v["moving_status"],
                        effort=v["present_effort"], velocity=v["present_velocity"],
                        position=v["present_position"],
                        voltage_v=v["present_input_voltage"] * T.VOLTS_PER_UNIT,
                        temperature_c=v["present_temperature"])


# -- the device base ----------------------------------------------------------------------------
@dataclass
class _ServoSpec:
    dxl_id: int
    table: ControlTable
    mode: OperatingMode
    #: RAM settings restored at open and after a reboot: item name → raw value.
    ram: dict[str, int]
    #: EEPROM settings written (torque off) only where they differ: item name → raw value.
    eeprom: dict[str, int]


class _DynamixelDevice:
    """What the three backends share: bus, configuration at open, stop, health, recovery."""

    name: str
    settings: dev.DeviceSettings
    _bus: DynamixelBus | None
    _servos: list[_ServoSpec]
    _fault: ServoFault | None

    @property
    def ds(self) -> DynamixelSettings:
        """Typed common settings."""
        assert isinstance(self.settings, DynamixelSettings)
        return self.settings

    @property
    def bus(self) -> DynamixelBus:
        """The open bus. Raises Disconnected when the device is not open."""
        if self._bus is None:
            raise Disconnected(self.name, "device is not open")
        return self._bus

    @property
    def ids(self) -> list[int]:
        """Servo ids of this device."""
        return [s.dxl_id for s in self._servos]

    def _init_common(self) -> None:
        self._bus = None
        self._servos = []
        self._fault = None
        #: Torque as rigd last commanded it (the tick's readings show what the servos say).
        self.torque_on = False

    def _on_fault(self, f: ServoFault) -> None:
        if self._fault is None:
            self._fault = f

    def _hold_goal(self, spec: _ServoSpec, present: int) -> GoalBlock:
        ram = spec.ram
        return GoalBlock(0, ram.get("profile_acceleration", 0), ram.get("profile_velocity", 0),
                         present)

    def _configure(self, spec: _ServoSpec, torque_on: bool) -> None:
        """Bus thread: EEPROM (torque off, only changes), RAM, goal := present, torque, watchdog.

        Never starts motion: the goal equals the measured position before torque comes on."""
        bus, name, i, tab = self.bus, self.name, spec.dxl_id, spec.table
        model_no, _ = bus.ping(name, i)
        if model_no != tab.model_number:
            found = T.MODELS_BY_NUMBER.get(model_no)
            raise DeviceFault(name, f"id {i}: model number {model_no} "
                              f"({found.model_name if found else 'unknown'}), config says "
                              f"{tab.model_name} ({tab.model_number})")
        bus.write(name, i, tab["bus_watchdog"], 0)  # clears a watchdog error left by a dead rigd
        firmware = bus.read(name, i, tab["firmware_version"])
        with bus._lock:
            bus.slot(i).fast = self.ds.fast_sync_read and tab.fast_sync_read(firmware)
        changes = {k: v for k, v in spec.eeprom.items() if bus.read(name, i, tab[k]) != v}
        if changes:
            bus.write(name, i, tab["torque_enable"], 0)
            for k, v in changes.items():
                bus.write(name, i, tab[k], v)
        # Indirect Address k → the bytes of the read block.
        addrs = [a + b for _, a, size, _ in READ_BLOCK for b in range(size)]
        data = b"".join(a.to_bytes(2, "little") for a in addrs)
        bus.write_bytes(name, i, tab.indirect_address_start, data, "write indirect addresses")
        for k, v in spec.ram.items():
            bus.write(name, i, tab[k], v)
        present = bus.read(name, i, tab["present_position"])
        bus.write(name, i, tab["goal_position"], present)
        if spec.mode == OperatingMode.VELOCITY:
            bus.write(name, i, tab["goal_velocity"], 0)
        if torque_on:
            bus.write(name, i, tab["torque_enable"], 1)
            wd = T.watchdog_units(self.ds.watchdog_s)
            if wd:
                bus.write(name, i, tab["bus_watchdog"], wd)
        bus.slot(i).goal = self._hold_goal(spec, present)

    async def _open_servos(self, specs: list[_ServoSpec]) -> None:
        s = self.ds
        self._servos = specs
        self._fault = None
        self._bus = DynamixelBus.acquire(s, self.name)
        try:
            self._bus.attach([_Slot(sp.dxl_id, sp.table, self.name, sp.mode) for sp in specs],
                             self._on_fault)

            def configure_all() -> None:
                for sp in specs:
                    self._configure(sp, torque_on=True)

            budget = s.timeout_s + 0.1 * len(specs) * (4 + len(specs[0].ram))
            await self._bus.call(configure_all, self.name, budget, what="open")
            self.torque_on = True
            await self._bus.readings(self.ids, self.name, s.timeout_s)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Leave the bus (the servos keep their state; the armed watchdog stops them)."""
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.detach(self.name)
            bus.release()

    def _raise_fault(self) -> None:
        if self._fault is not None:
            raise self._fault.error(self.name)

    async def _readings(self) -> list[ServoReading]:
        return await self.bus.readings(self.ids, self.name, self.ds.timeout_s)

    async def stop(self, category: dev.StopCategory) -> None:
        """Stop now (jumps the bus queue; shares one turn with the other devices' stops on the
        port): hold position / zero velocity; torque off for category 0 (at once) and 1 (after
        the hold), or always with ``torque_off_on_stop``.

        Raises DeviceTimeout, Disconnected."""
        bus = self.bus
        by_id = {sp.dxl_id: sp for sp in self._servos}
        torque_off = (category != dev.StopCategory.CONTROLLED_HOLD or self.ds.torque_off_on_stop)
        req = _StopRequest(self.name,
                           {i: sp.ram.get("profile_acceleration", 0) for i, sp in by_id.items()},
                           lambda i, pos: self._hold_goal(by_id[i], pos),
                           category == dev.StopCategory.UNCONTROLLED, torque_off)
        await bus.stop(req, self.ds.timeout_s)
        if torque_off:
            self.torque_on = False

    async def health(self) -> dev.Health:
        """Health of every servo: not ok on a hardware error, watchdog error or torque lost.

        Raises DeviceTimeout (an id stopped answering), ProtocolError (CRC errors),
        Disconnected (port gone)."""
        bus = self.bus
        await bus.next_tick(self.name, self.ds.timeout_s)
        detail: dict[str, Any] = {"port": bus.port_name, "ticks": bus.stats.ticks,
                                  "read": bus.read_kind, "fast_refused": bus.fast_refused,
                                  "retries": bus.stats.retries,
                                  "crc_errors": bus.stats.crc_errors,
                                  "timeouts": bus.stats.timeouts, "servos": {}}
        reason = None
        with bus._lock:
            for sp in self._servos:
                sl = bus.slot(sp.dxl_id)
                if sl.fault is not None and sl.fault.kind in ("no_answer", "crc",
                                                               "disconnected"):
                    raise sl.fault.error(self.name)
                r = sl.last
                if r is not None:
                    detail["servos"][sp.dxl_id] = {
                        "torque": r.torque, "hardware_error": r.hardware_error,
                        "temperature_c": r.temperature_c, "voltage_v": round(r.voltage_v, 1)}
                if sl.fault is not None and reason is None:
                    reason = f"id {sp.dxl_id}: {sl.fault.cause}"
        t = time.monotonic()
        return dev.Health(t=t, ok=reason is None, reason=reason, detail=detail)

    async def clear_fault(self) -> None:
        """Reset: reboot faulted servos, restore RAM settings, goal := measured position,
        then torque on and the watchdog armed. Never starts motion.

        Raises DeviceTimeout/ProtocolError/Disconnected when a servo still cannot be reached,
        DeviceFault when its hardware error persists after the reboot."""
        bus = self.bus
        specs = list(self._servos)
        s = self.ds

        def recover() -> None:
            for sp in specs:
                sl = bus.slot(sp.dxl_id)
                f = sl.fault
                if f is None and (sl.last is None or sl.last.torque):
                    continue
                if f is not None and f.kind == "disconnected":
                    raise f.error(self.name)
                needs_reboot = f is None or f.kind in ("hardware", "watchdog") or (
                    sl.last is not None and sl.last.hardware_error != 0)
                bus.ping(self.name, sp.dxl_id)  # must answer again (missing id, CRC)
                if needs_reboot:
                    bus.reboot(self.name, sp.dxl_id, s.boot_timeout_s)
                hw = bus.read(self.name, sp.dxl_id, sp.table["hardware_error_status"])
                if hw:
                    raise DeviceFault(self.name, f"id {sp.dxl_id}: hardware error persists "
                                                 f"after reboot: "
                                                 f"{T.describe_hardware_error(hw)}")
                self._configure(sp, torque_on=True)
                present = bus.read(self.name, sp.dxl_id, sp.table["present_position"])
                bus.clear_slot(sp.dxl_id, self._hold_goal(sp, present), None)

        budget = s.timeout_s + len(specs) * (s.boot_timeout_s + 0.5)
        await bus.call(recover, self.name, budget, what="clear_fault")
        self._fault = None
        self.torque_on = True
        await bus.readings(self.ids, self.name, s.timeout_s)

    async def _torque(self, enabled: bool) -> None:
        bus = self.bus
        specs = list(self._servos)

        def do() -> None:
            for sp in specs:
                tab = sp.table
                if enabled:
                    present = bus.read(self.name, sp.dxl_id, tab["present_position"])
                    bus.write(self.name, sp.dxl_id, tab["goal_position"], present)
                    with bus._lock:
                        bus.slot(sp.dxl_id).goal = self._hold_goal(sp, present)
                        bus.slot(sp.dxl_id).dirty = False
                bus.write(self.name, sp.dxl_id, tab["torque_enable"], 1 if enabled else 0)

        await bus.call(do, self.name, self.ds.timeout_s + 0.05 * len(specs), what="set_torque")
        self.torque_on = enabled


def _common_ram(s: DynamixelSettings, table: ControlTable, profile_velocity: int
                ) -> dict[str, int]:
    return {"status_return_level": 2,
            "profile_acceleration": T.accel_to_units(s.profile_acceleration_rad_s2),
            "profile_velocity": profile_velocity}


# -- the arm ------------------------------------------------------------------------------------
class DynamixelArm(_DynamixelDevice, dev.Arm):
    """A serial arm of Dynamixel servos in (extended / current-based) position mode."""

    Settings = DynamixelArmSettings

    def __init__(self, name: str, settings: dev.DeviceSettings, context: Any = None) -> None:
        super().__init__(name, settings, context)
        self._init_common()

    @property
    def s(self) -> DynamixelArmSettings:
        """Typed settings."""
        assert isinstance(self.settings, DynamixelArmSettings)
        return self.settings

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names from config."""
        return self.s.joints

    def _to_ticks(self, j: int, rad: float) -> int:
        s = self.s
        return T.rad_to_ticks((rad - s.joint_offsets()[j]) / s.joint_directions()[j])

    def _tick_window(self, j: int) -> tuple[int, int]:
        """The joint's limits in ticks, rounded inward: no goal tick lies beyond a limit."""
        s = self.s
        exact = [((r - s.joint_offsets()[j]) / s.joint_directions()[j]) / T.RAD_PER_TICK
                 + T.CENTER_TICK for r in (s.lower_rad[j], s.upper_rad[j])]
        return math.ceil(min(exact) - 1e-9), math.floor(max(exact) + 1e-9)

    def _to_rad(self, j: int, ticks: int) -> float:
        s = self.s
        return s.joint_directions()[j] * T.ticks_to_rad(ticks) + s.joint_offsets()[j]

    async def open(self) -> None:
        """Check every id answers with its model, write mode/limits (torque off, only when
        they differ), profile and indirect map, goal := present, torque on, watchdog armed.

        Raises Disconnected, DeviceTimeout, ProtocolError, DeviceFault (wrong model,
        refused write), ConfigError."""
        s = self.s
        mode = _POSITION_MODES[s.operating_mode]
        specs = []
        for j, (i, m) in enumerate(zip(s.ids, s.joint_models(), strict=True)):
            table = T.model(m)
            if mode not in table.modes:
                raise ConfigError(f"{self.name}: {m} has no {s.operating_mode} mode")
            eeprom: dict[str, int] = {"operating_mode": int(mode)}
            if s.write_position_limits and mode == OperatingMode.POSITION:
                a, b = self._tick_window(j)
                eeprom["min_position_limit"] = max(0, a)
                eeprom["max_position_limit"] = min(T.TICKS_PER_REV - 1, b)
            eeprom["velocity_limit"] = max(table.initial("velocity_limit"),
                                           T.profile_velocity_units(s.max_velocity_rad_s[j]))
            ram = _common_ram(s, table, T.profile_velocity_units(s.max_velocity_rad_s[j]))
            specs.append(_ServoSpec(i, table, mode, ram, eeprom))
        await self._open_servos(specs)

    async def read_joints(self) -> dev.JointState:
        """Joint positions (rad), velocities (rad/s), efforts (A; % load on XL430).

        Raises DeviceFault (hardware/watchdog error), DeviceTimeout (id not answering),
        ProtocolError (CRC), Disconnected, StaleReading."""
        rs = await self._readings()
        s = self.s
        pos = tuple(self._to_rad(j, r.position) for j, r in enumerate(rs))
        vel = tuple(s.joint_directions()[j] * T.velocity_to_rad_s(r.velocity)
                    for j, r in enumerate(rs))
        eff = tuple(T.current_to_amps(sp.table, r.effort)
                    for sp, r in zip(self._servos, rs, strict=True))
        st = dev.JointState(t=min(r.t for r in rs), positions=pos, velocities=vel, efforts=eff,
                            moving=any(r.moving for r in rs))
        return st.check_age(self.name, s.max_age_s)

    async def move_joints(self, positions: Sequence[float],
                          velocities: Sequence[float] | None = None) -> None:
        """Set joint goals (rad), clamped to the limits; speed capped by config and
        ``velocities`` (rad/s). Sent in the next tick's GroupSyncWrite.

        Raises ValueError (wrong length), DeviceFault (torque off, fault), DeviceTimeout,
        Disconnected."""
        s = self.s
        n = len(s.joints)
        if len(positions) != n or (velocities is not None and len(velocities) != n):
            raise ValueError(f"{self.name}: {len(positions)} positions for {n} joints")
        self._raise_fault()
        if not self.torque_on:
            raise DeviceFault(self.name, "torque is off (set_torque(True) or reset first)")
        bus = self.bus
        with bus._lock:
            for i in s.ids:
                last = bus.slot(i).last
                if last is not None and not last.torque and bus.slot(i).fault is None:
                    raise DeviceFault(self.name, f"id {i}: torque is off")
        caps = velocities if velocities is not None else s.max_velocity_rad_s
        goals = {}
        for j, (sp, p, v) in enumerate(zip(self._servos, positions, caps, strict=True)):
            if not math.isfinite(p):
                raise ValueError(f"{self.name}: joint {s.joints[j]} goal {p} is not finite")
            p = min(max(float(p), s.lower_rad[j]), s.upper_rad[j])
            speed = min(abs(v), s.max_velocity_rad_s[j]) if v else s.max_velocity_rad_s[j]
            lo, hi = self._tick_window(j)
            goals[sp.dxl_id] = GoalBlock(0, sp.ram["profile_acceleration"],
                                         T.profile_velocity_units(speed),
                                         min(max(self._to_ticks(j, p), lo), hi))
        await bus.set_goals(goals, self.name, s.timeout_s)

    async def set_torque(self, enabled: bool) -> None:
        """Torque on (holding the measured position: goal := present first) or off.

        Raises DeviceTimeout, DeviceFault, Disconnected."""
        self._raise_fault()
        await self._torque(enabled)


# -- the gripper --------------------------------------------------------------------------------
class DynamixelGripper(_DynamixelDevice, dev.Gripper):
    """A one-servo gripper in current-based position mode; a stall at grip current is a grasp."""

    Settings = DynamixelGripperSettings

    def __init__(self, name: str, settings: dev.DeviceSettings, context: Any = None) -> None:
        super().__init__(name, settings, context)
        self._init_common()
        self._closing = False

    @property
    def s(self) -> DynamixelGripperSettings:
        """Typed settings."""
        assert isinstance(self.settings, DynamixelGripperSettings)
        return self.settings

    @property
    def _table(self) -> ControlTable:
        return T.model(self.s.model)

    def _opening(self, ticks: int) -> float:
        s = self.s
        a = (T.ticks_to_rad(ticks) - s.closed_rad) / (s.open_rad - s.closed_rad)
        return s.closed_m + a * (s.open_m - s.closed_m)

    async def open(self) -> None:
        """Current-based position mode (torque off, if it differs), grip current, profile,
        goal := present, torque on, watchdog armed. Raises as :meth:`DynamixelArm.open`."""
        s = self.s
        table = self._table
        ram = _common_ram(s, table, T.profile_velocity_units(s.speed_rad_s))
        ram["goal_current"] = T.amps_to_current(table, s.grip_current_a)
        spec = _ServoSpec(s.id, table, OperatingMode.CURRENT_BASED_POSITION, ram,
                          {"operating_mode": int(OperatingMode.CURRENT_BASED_POSITION)})
        await self._open_servos([spec])

    async def _goal(self, rad: float) -> None:
        self._raise_fault()
        sp = self._servos[0]
        g = GoalBlock(0, sp.ram["profile_acceleration"], sp.ram["profile_velocity"],
                      T.rad_to_ticks(rad))
        await self.bus.set_goals({sp.dxl_id: g}, self.name, self.s.timeout_s)

    async def grip(self) -> None:
        """Close toward ``closed_rad``; the fingers stall on the object at grip current.

        Raises DeviceFault, DeviceTimeout, Disconnected."""
        self._closing = True
        await self._goal(self.s.closed_rad)

    async def release(self) -> None:
        """Open to ``open_rad``. Raises DeviceFault, DeviceTimeout, Disconnected."""
        self._closing = False
        await self._goal(self.s.open_rad)

    async def read(self) -> dev.GripperState:
        """Opening (m) and grasp: closing, stopped, drawing ≥ fraction × grip current.

        Raises DeviceFault, DeviceTimeout, ProtocolError, Disconnected, StaleReading."""
        (r,) = await self._readings()
        s = self.s
        amps = abs(T.current_to_amps(self._table, r.effort))
        opening = self._opening(r.position)
        grasped = (self._closing and not r.moving and r.torque
                   and amps >= s.grasp_current_fraction * s.grip_current_a
                   and opening > s.closed_m + 1e-4)
        st = dev.GripperState(t=r.t, opening_m=opening, grasped=grasped, moving=r.moving)
        return st.check_age(self.name, s.max_age_s)

    async def stop(self, category: dev.StopCategory) -> None:
        """Hold the fingers where they are (category 0/1: then torque off — the plug may drop).

        Raises DeviceTimeout, Disconnected."""
        await super().stop(category)


# -- the base -----------------------------------------------------------------------------------
class DynamixelBase(_DynamixelDevice, dev.MobileBase):
    """A differential-drive base: two wheel servos in velocity mode, odometry from wheel
    positions (multi-turn Present Position), integrated exactly along arcs."""

    Settings = DynamixelBaseSettings

    def __init__(self, name: str, settings: dev.DeviceSettings, context: Any = None) -> None:
        super().__init__(name, settings, context)
        self._init_common()
        self._pose = (0.0, 0.0, 0.0)
        self._last_ticks: tuple[int, int] | None = None

    @property
    def s(self) -> DynamixelBaseSettings:
        """Typed settings."""
        assert isinstance(self.settings, DynamixelBaseSettings)
        return self.settings

    async def open(self) -> None:
        """Velocity mode on both wheels (torque off, if it differs), zero velocity, torque on,
        watchdog armed; odometry starts at (0, 0, 0). Raises as :meth:`DynamixelArm.open`."""
        s = self.s
        table = T.model(s.model)
        vmax_wheel = (s.max_v_m_s + s.max_omega_rad_s * s.track_m / 2) / s.wheel_radius_m
        specs = []
        for i in (s.left_id, s.right_id):
            eeprom = {"operating_mode": int(OperatingMode.VELOCITY),
                      "velocity_limit": max(table.initial("velocity_limit"),
                                            T.profile_velocity_units(vmax_wheel) + 1)}
            specs.append(_ServoSpec(i, table, OperatingMode.VELOCITY,
                                    _common_ram(s, table, 0), eeprom))
        await self._open_servos(specs)
        self._pose = (0.0, 0.0, 0.0)
        self._last_ticks = None
        await self.odometry()

    async def command(self, v_m_s: float, omega_rad_s: float) -> None:
        """Set (v m/s, ω rad/s), each clipped to its limit; sent in the next tick.

        Raises DeviceFault, DeviceTimeout, Disconnected."""
        s = self.s
        self._raise_fault()
        v = min(max(v_m_s, -s.max_v_m_s), s.max_v_m_s)
        w = min(max(omega_rad_s, -s.max_omega_rad_s), s.max_omega_rad_s)
        left = (v - w * s.track_m / 2) / s.wheel_radius_m
        right = (v + w * s.track_m / 2) / s.wheel_radius_m
        goals = {}
        for sp, wheel, d in zip(self._servos, (left, right),
                                (s.left_direction, s.right_direction), strict=True):
            goals[sp.dxl_id] = GoalBlock(round(d * wheel / T.RAD_S_PER_VELOCITY_UNIT),
                                         sp.ram["profile_acceleration"], 0, 0)
        await self.bus.set_goals(goals, self.name, s.timeout_s)

    def _hold_goal(self, spec: _ServoSpec, present: int) -> GoalBlock:
        return GoalBlock(0, spec.ram.get("profile_acceleration", 0), 0, present)

    async def odometry(self) -> dev.Odometry:
        """Pose integrated from wheel positions since open; twist from wheel velocities.

        Raises DeviceFault, DeviceTimeout, ProtocolError, Disconnected, StaleReading."""
        s = self.s
        rl, rr = await self._readings()
        ticks = (rl.position, rr.position)
        x, y, th = self._pose
        if self._last_ticks is not None:
            dl = s.left_direction * (ticks[0] - self._last_ticks[0]) * T.RAD_PER_TICK
            dr = s.right_direction * (ticks[1] - self._last_ticks[1]) * T.RAD_PER_TICK
            d = s.wheel_radius_m * (dl + dr) / 2
            dth = s.wheel_radius_m * (dr - dl) / s.track_m
            chord = d if abs(dth) < 1e-9 else d * math.sin(dth / 2) / (dth / 2)
            x += chord * math.cos(th + dth / 2)
            y += chord * math.sin(th + dth / 2)
            th = math.atan2(math.sin(th + dth), math.cos(th + dth))
        self._pose = (x, y, th)
        self._last_ticks = ticks
        wl = s.left_direction * T.velocity_to_rad_s(rl.velocity)
        wr = s.right_direction * T.velocity_to_rad_s(rr.velocity)
        od = dev.Odometry(t=min(rl.t, rr.t), x_m=x, y_m=y, theta_rad=th,
                          v_m_s=s.wheel_radius_m * (wl + wr) / 2,
                          omega_rad_s=s.wheel_radius_m * (wr - wl) / s.track_m)
        return od.check_age(self.name, s.max_age_s)

    async def stop(self, category: dev.StopCategory) -> None:
        """Zero wheel velocity now (category 0/1 or torque_off_on_stop: then torque off).

        Raises DeviceTimeout, Disconnected."""
        await super().stop(category)


# -- probe --------------------------------------------------------------------------------------
_PROBE_ITEMS = ("firmware_version", "operating_mode", "torque_enable", "hardware_error_status",
                "bus_watchdog", "present_position", "present_input_voltage",
                "present_temperature", "baud_rate", "return_delay_time")
_MODE_NAMES = {int(m): m.name.lower() for m in OperatingMode}


def _probe_blocking(port: str, baud: int, ids: list[int], deadline: float,
                    latency_timer_ms: float) -> list[dict[str, Any]]:
    ph = sdk.PacketHandler(2.0)
    ph_port = _PortHandler(port, latency_timer_ms)
    try:
        ok = ph_port.openPort() and ph_port.setBaudRate(baud)
    except _PORT_ERRORS as exc:
        raise Disconnected("probe", f"cannot open {port}: {exc}") from exc
    if not ok:
        raise Disconnected("probe", f"cannot open {port} at {baud} baud")
    try:
        found: dict[int, tuple[int, int]] = {}
        if len(ids) > 8:
            data, r = ph.broadcastPing(ph_port)
            if r not in (sdk.COMM_SUCCESS, sdk.COMM_RX_TIMEOUT):
                raise ProtocolError("probe", f"broadcast ping: {_COMM_TEXT.get(r, r)}")
            found = {i: (v[0], v[1]) for i, v in data.items() if i in ids}
        else:
            for i in ids:
                if time.monotonic() > deadline:
                    raise DeviceTimeout("probe", f"scan of {port} did not finish in time")
                model_no, r, _ = ph.ping(ph_port, i)
                if r == sdk.COMM_SUCCESS:
                    fw, r2, _ = ph.read1ByteTxRx(ph_port, i, 6)
                    found[i] = (model_no, fw if r2 == sdk.COMM_SUCCESS else -1)
        out = []
        for i in sorted(found):
            if time.monotonic() > deadline:
                raise DeviceTimeout("probe", f"scan of {port} did not finish in time")
            model_no, fw = found[i]
            table = T.MODELS_BY_NUMBER.get(model_no)
            entry: dict[str, Any] = {"id": i, "model_number": model_no,
                                     "model_name": table.model_name if table else None,
                                     "firmware_version": fw}
            tab = table or T.XM430_W350  # the X-series layout for unknown models
            for name in _PROBE_ITEMS:
                it = tab[name]
                data2, r, _ = ph.readTxRx(ph_port, i, it.address, it.size)
                if r != sdk.COMM_SUCCESS:
                    entry[name] = None
                    continue
                v = int.from_bytes(bytes(data2[:it.size]), "little")
                entry[name] = T.to_signed(v, it.size) if it.signed else v
            mode = entry.get("operating_mode")
            entry["operating_mode_name"] = _MODE_NAMES.get(mode) if mode is not None else None
            entry["torque"] = bool(entry.pop("torque_enable")) if entry.get(
                "torque_enable") is not None else None
            hw = entry.pop("hardware_error_status")
            entry["hardware_error"] = hw
            entry["hardware_error_text"] = T.describe_hardware_error(hw) if hw else None
            if entry.get("present_input_voltage") is not None:
                entry["present_input_voltage_v"] = entry.pop("present_input_voltage") * 0.1
            out.append(entry)
        return out
    finally:
        try:
            ph_port.closePort()
        except _PORT_ERRORS as exc:  # the port went away during the scan
            LOG.debug("closing %s: %s", port, exc)


async def probe(port: str, baud: int, ids: Iterable[int], timeout_s: float,
                latency_timer_ms: float = 16.0) -> list[dict[str, Any]]:
    """Scan ``ids`` on ``port`` and describe every servo that answers.

    Returns one dict per servo: ``id``, ``model_number``, ``model_name`` (None if unknown),
    ``firmware_version``, ``operating_mode`` (+ ``operating_mode_name``), ``torque``,
    ``hardware_error`` (+ text), ``bus_watchdog``, ``present_position``,
    ``present_input_voltage_v``, ``present_temperature``, ``baud_rate``,
    ``return_delay_time``. The whole scan is bounded by ``timeout_s`` seconds.

    Raises Disconnected (port cannot be opened), DeviceTimeout (scan too slow),
    ProtocolError (garbage on the bus)."""
    id_list = sorted({int(i) for i in ids if 0 <= int(i) <= T.MAX_ID})
    deadline = time.monotonic() + timeout_s
    try:
        async with asyncio.timeout(timeout_s + 0.5):
            return await asyncio.to_thread(_probe_blocking, port, baud, id_list, deadline,
                                           latency_timer_ms)
    except TimeoutError:
        raise DeviceTimeout("probe", f"scan of {port} did not finish in {timeout_s} s") from None


def _parse_ids(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    if any(not 0 <= i <= T.MAX_ID for i in out):
        raise argparse.ArgumentTypeError("ids must lie in 0..252")
    return out


def probe_main(argv: list[str]) -> int:
    """``rigd probe dynamixel --port P [--baud B] [--ids 0-252] [--json] [--timeout S]``.

    Prints one line (or JSON object) per servo found; returns 0 when at least one answered,
    1 when none did, 2 when the port cannot be used."""
    ap = argparse.ArgumentParser(prog="rigd probe dynamixel",
                                 description="List the Dynamixel servos that answer on a port.")
    ap.add_argument("--port", required=True, help="serial port, e.g. /dev/u2d2")
    ap.add_argument("--baud", type=int, default=1_000_000)
    ap.add_argument("--ids", type=_parse_ids, default=list(range(T.MAX_ID + 1)),
                    help="ids to scan, e.g. 0-252 or 1,2,5-7 (default 0-252)")
    ap.add_argument("--json", action="store_true", help="one JSON object per servo")
    ap.add_argument("--timeout", type=float, default=10.0, help="bound on the scan (s)")
    ap.add_argument("--latency-ms", type=float, default=16.0,
                    help="USB latency timer of the adapter (ms)")
    a = ap.parse_args(argv)
    try:
        found = asyncio.run(probe(a.port, a.baud, a.ids, a.timeout, a.latency_ms))
    except DeviceError as exc:
        print(f"probe: {exc}")
        return 2
    for e in found:
        if a.json:
            print(json.dumps(e, sort_keys=True))
        else:
            print(f"id {e['id']:3d}  {e['model_name'] or '?'} ({e['model_number']})  "
                  f"fw {e['firmware_version']}  mode {e['operating_mode_name']}  "
                  f"torque {'on' if e['torque'] else 'off'}  "
                  f"error {e['hardware_error_text'] or 'none'}")
    if not found and not a.json:
        print(f"no servo answered on {a.port} at {a.baud} baud")
    return 0 if found else 1
