"""What every real camera backend shares: a capture thread, stall detection, reopen with
backoff, disconnects as faults, bounded calls.

A backend implements :class:`StreamSource` — blocking ``open`` / ``read`` / ``close`` of one
SDK stream, called only from the camera's own capture thread — and :class:`ThreadedCamera`
turns it into a :class:`rigd.devices.Camera`:

* the thread reads frames continuously; each carries its capture time (``time.monotonic()``
  seconds, from the SDK's timestamp where it has one) and a sequence number;
* a **stall** — no frame within ``stall_s`` — is reported (log warning, ``events``, the
  ``on_event`` callback, ``health()`` not ok) and the stream is closed and reopened, waiting
  ``reopen_backoff_s`` × 2ⁿ (capped at ``reopen_backoff_max_s``) between tries;
* a **disconnect** (the SDK says the device is gone, or it cannot be reopened) makes
  :meth:`ThreadedCamera.capture` raise :class:`~rigd.errors.Disconnected` — a FAULT when it
  happens mid-cycle — until the thread has reopened the stream and frames flow again;
* every call is bounded: ``open`` by ``open_timeout_s`` (waits for the first frame),
  ``capture`` by ``timeout_s`` (:class:`~rigd.errors.DeviceTimeout`), ``close`` by
  ``open_timeout_s``.

Optional SDKs are imported inside the backends' functions; :func:`require` turns a missing
one into a :class:`~rigd.errors.BackendUnavailable` naming the pip extra.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import importlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from rigd import devices as dev
from rigd.errors import BackendUnavailable, DeviceError, DeviceTimeout, Disconnected, RigError

log = logging.getLogger("rigd.camera")


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import an optional SDK ``module`` or raise BackendUnavailable naming the pip extra
    (``pip install rigd[extra]``)."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise BackendUnavailable(
            f"the {what} camera backend needs {module!r}, which cannot be imported ({exc}); "
            f"install it with: pip install rigd[{extra}]") from exc


class CameraSettings(dev.DeviceSettings):
    """Keys every threaded camera has (seconds)."""

    #: No frame for this long is a stall: reported, then the stream is reopened.
    stall_s: float = Field(default=1.0, gt=0, le=60)
    #: First wait before a reopen; doubles per failed try up to the cap.
    reopen_backoff_s: float = Field(default=0.2, gt=0, le=60)
    reopen_backoff_max_s: float = Field(default=5.0, gt=0, le=600)
    #: Bound on open (until the first frame) and close.
    open_timeout_s: float = Field(default=10.0, gt=0, le=120)
    #: Longest single blocking read of the SDK (keeps the thread responsive to close).
    poll_s: float = Field(default=0.1, gt=0, le=5)


@dataclass
class RawFrame:
    """A frame from a source: BGR colour, optional depth (m, aligned), capture time
    (``time.monotonic()`` s), backend extras."""

    color: np.ndarray
    t: float
    depth_m: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)


class StreamEnded(RigError, EOFError):
    """A finite source (a recording without loop) has no more frames."""

    code = "stream_ended"


class StreamSource(abc.ABC):
    """One SDK stream. Called only from the capture thread; may block."""

    @abc.abstractmethod
    def open(self) -> dev.CameraIntrinsics:
        """Start the stream; return the colour intrinsics. Raises Disconnected (no device),
        ConfigError (bad settings or files), BackendUnavailable (no SDK)."""

    @abc.abstractmethod
    def read(self, timeout_s: float) -> RawFrame | None:
        """The next frame, or None if none came within ``timeout_s``. Raises Disconnected
        when the device is gone and StreamEnded at the end of a finite source."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the stream and release the device; safe to call twice."""


class TimestampMapper:
    """Maps an SDK's frame timestamps (seconds in its own clock) to ``time.monotonic()``.

    The offset between the two clocks is the smallest (arrival − timestamp) seen, i.e. that of
    the least-delayed frame; a mapped time is never later than the frame's arrival. A jump of
    the SDK clock by more than ``reset_s`` (device reset) restarts the estimate.
    """

    def __init__(self, reset_s: float = 1.0) -> None:
        self.reset_s = reset_s
        self._offset: float | None = None

    def map(self, device_s: float, arrival_mono: float) -> float:
        """``time.monotonic()`` seconds at which the frame stamped ``device_s`` was taken."""
        off = arrival_mono - device_s
        if self._offset is None or off < self._offset or off > self._offset + self.reset_s:
            self._offset = off
        return min(device_s + self._offset, arrival_mono)


def wall_to_monotonic(wall_s: float, arrival_mono: float, wall_now: float | None = None,
                      mono_now: float | None = None) -> float:
    """A host wall-clock time (``time.time()`` s) → ``time.monotonic()`` s, never later than
    ``arrival_mono``."""
    wn = time.time() if wall_now is None else wall_now
    mn = time.monotonic() if mono_now is None else mono_now
    return min(mn - (wn - wall_s), arrival_mono)


class ThreadedCamera(dev.Camera):
    """A :class:`rigd.devices.Camera` over a :class:`StreamSource` read on its own thread.

    ``events`` keeps the last 100 reports ``(t, kind, message)`` with kind ``"stall"``,
    ``"disconnect"``, ``"reopen"``, ``"recovered"``, ``"ended"``; ``on_event(kind, message)``
    (if set) is called from the capture thread for each.
    """

    Settings: ClassVar[type[dev.DeviceSettings]] = CameraSettings
    #: Deliver every frame: the thread reads the next one only after ``capture`` took the
    #: last (recordings); live cameras keep only the newest frame.
    lossless: bool = False

    def __init__(self, name: str, settings: dev.DeviceSettings, context: Any = None) -> None:
        super().__init__(name, settings, context)
        self.events: collections.deque[tuple[float, str, str]] = collections.deque(maxlen=100)
        self.on_event: Callable[[str, str], None] | None = None
        self.stalls = 0
        self.reopens = 0
        self._intr: dev.CameraIntrinsics | None = None
        self._lock = threading.Lock()
        self._latest: dev.Frame | None = None
        self._returned_seq = 0
        self._seq = 0
        self._error: BaseException | None = None
        self._stop_flag = threading.Event()
        self._taken = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._source: StreamSource | None = None
        self._last_frame_mono = 0.0
        #: monotonic second the present stall began (None while frames flow)
        self._stalled_since: float | None = None
        self._stopped: list[dev.StopCategory] = []

    @property
    def cs(self) -> CameraSettings:
        """Typed settings."""
        assert isinstance(self.settings, CameraSettings)
        return self.settings

    @abc.abstractmethod
    def make_source(self) -> StreamSource:
        """A new (unopened) stream source of this backend. Raises ConfigError,
        BackendUnavailable."""

    # -- the capture thread ----------------------------------------------------------------
    def _report(self, kind: str, message: str) -> None:
        self.events.append((time.monotonic(), kind, message))
        (log.warning if kind in ("stall", "disconnect", "ended") else log.info)(
            "%s: %s: %s", self.name, kind, message)
        if self.on_event is not None:
            self.on_event(kind, message)

    def _notify(self) -> None:
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:  # the loop closed between the check and the call
                log.debug("%s: event loop closed, frame not signalled", self.name)

    def _set_error(self, exc: BaseException | None) -> None:
        with self._lock:
            self._error = exc
        self._notify()

    def _open_source(self) -> StreamSource:
        src = self.make_source()
        intr = src.open()
        with self._lock:
            self._intr = intr
        return src

    def _close_source(self, src: StreamSource | None) -> None:
        if src is None:
            return
        try:
            src.close()
        except Exception as exc:  # closing a broken SDK stream may fail: report and go on
            self._report("close_error", f"{type(exc).__name__}: {exc}")

    def _run(self) -> None:
        """The capture loop (thread body)."""
        s = self.cs
        backoff = s.reopen_backoff_s
        src = self._source
        while not self._stop_flag.is_set():
            if src is None:
                if self._stop_flag.wait(backoff):
                    break
                backoff = min(backoff * 2, s.reopen_backoff_max_s)
                try:
                    src = self._open_source()
                except Disconnected as exc:
                    self._set_error(exc)
                    self._report("disconnect", f"reopen failed: {exc.reason}")
                    continue
                except Exception as exc:  # any other failure to reopen is a disconnect too
                    self._report("disconnect", f"reopen failed: {type(exc).__name__}: {exc}")
                    self._set_error(Disconnected(self.name, f"reopen failed: {exc}"))
                    continue
                self.reopens += 1
                self._last_frame_mono = time.monotonic()
                self._report("reopen", f"stream reopened (try #{self.reopens})")
            if self.lossless and self._latest is not None \
                    and self._latest.seq > self._returned_seq:
                # waiting for the consumer is not a stall
                self._taken.wait(s.poll_s)
                self._taken.clear()
                self._last_frame_mono = time.monotonic()
                continue
            try:
                raw = src.read(s.poll_s)
            except StreamEnded as exc:
                # the event is recorded before the error is visible: a caller that sees the
                # error finds its event in ``events``
                self._report("ended", str(exc))
                self._set_error(Disconnected(self.name, f"end of stream: {exc}"))
                self._close_source(src)
                src = None
                break
            except Disconnected as exc:
                self._report("disconnect", exc.reason)
                self._set_error(exc)
                self._close_source(src)
                src = None
                continue
            except Exception as exc:  # an SDK error we cannot classify: treat as a disconnect
                self._report("disconnect", f"{type(exc).__name__}: {exc}")
                self._set_error(Disconnected(self.name, f"{type(exc).__name__}: {exc}"))
                self._close_source(src)
                src = None
                continue
            now = time.monotonic()
            if raw is None:
                if now - self._last_frame_mono > s.stall_s:
                    self.stalls += 1
                    if self._stalled_since is None:
                        self._stalled_since = self._last_frame_mono
                    self._report("stall", f"no frame for {now - self._last_frame_mono:.2f} s "
                                          f"(stall_s {s.stall_s}); reopening")
                    self._close_source(src)
                    src = None
                continue
            self._last_frame_mono = now
            self._stalled_since = None
            backoff = s.reopen_backoff_s
            self._seq += 1
            frame = dev.Frame(t=raw.t, seq=self._seq, color=raw.color, depth_m=raw.depth_m,
                              meta=raw.meta)
            recovered = False
            with self._lock:
                self._latest = frame
                if self._error is not None:
                    self._error = None
                    recovered = True
            if recovered:
                self._report("recovered", "frames flow again")
            self._notify()
        self._close_source(src)
        self._source = None

    # -- the device interface --------------------------------------------------------------
    async def open(self) -> None:
        """Open the stream on the capture thread and wait for its first frame.

        Raises DeviceTimeout (no first frame within ``open_timeout_s``), Disconnected (no
        device), ConfigError, BackendUnavailable."""
        if self._thread is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._stop_flag.clear()
        with self._lock:
            self._error = None
            self._latest = None
        s = self.cs
        try:
            async with asyncio.timeout(s.open_timeout_s):
                self._source = await asyncio.to_thread(self._open_source)
        except TimeoutError:
            raise DeviceTimeout(self.name, f"open: no answer within {s.open_timeout_s} s"
                                ) from None
        self._last_frame_mono = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}",
                                        daemon=True)
        self._thread.start()
        try:
            await self._next_frame(s.open_timeout_s, "open", consume=False)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Stop the capture thread and release the device (bounded by ``open_timeout_s``).
        Safe to call twice. Raises DeviceTimeout if the thread does not end in time."""
        th = self._thread
        self._stop_flag.set()
        if th is not None:
            await asyncio.to_thread(th.join, self.cs.open_timeout_s)
            if th.is_alive():
                raise DeviceTimeout(self.name, "close: the capture thread did not stop")
            self._thread = None
        elif self._source is not None:
            await asyncio.to_thread(self._close_source, self._source)
            self._source = None

    async def stop(self, category: dev.StopCategory) -> None:
        """Nothing moves in a camera; the stop is recorded."""
        self._stopped.append(category)

    async def health(self) -> dev.Health:
        """Not ok while the stream is stalled or disconnected; counts in ``detail``."""
        now = time.monotonic()
        with self._lock:
            err = self._error
            seq = self._latest.seq if self._latest else 0
        age = now - self._last_frame_mono
        detail = {"seq": seq, "stalls": self.stalls, "reopens": self.reopens,
                  "frame_age_s": age}
        if self._thread is None:
            return dev.Health(t=now, ok=False, reason="not open", detail=detail)
        if err is not None:
            return dev.Health(t=now, ok=False, reason=str(err), detail=detail)
        since = self._stalled_since
        if since is not None or age > self.cs.stall_s:
            gap = now - (since if since is not None else self._last_frame_mono)
            return dev.Health(t=now, ok=False, reason=f"stalled: no frame for {gap:.2f} s",
                              detail=detail)
        return dev.Health(t=now, ok=True, detail=detail)

    def intrinsics(self) -> dev.CameraIntrinsics:
        """Colour intrinsics from the last open. Raises Disconnected before the first open."""
        with self._lock:
            intr = self._intr
        if intr is None:
            raise Disconnected(self.name, "intrinsics: the camera has not been opened")
        return intr

    async def capture(self) -> dev.Frame:
        """The newest frame not returned before, waiting up to ``timeout_s`` for one.

        Raises Disconnected (device gone, stream ended, or not open) and DeviceTimeout."""
        if self._thread is None:
            raise Disconnected(self.name, "capture: the camera is not open")
        return await self._next_frame(self.cs.timeout_s, "capture")

    async def _next_frame(self, timeout_s: float, op: str, consume: bool = True) -> dev.Frame:
        wake = self._wake
        assert wake is not None
        try:
            async with asyncio.timeout(timeout_s):
                while True:
                    wake.clear()
                    with self._lock:
                        err, latest = self._error, self._latest
                    pending = latest is not None and latest.seq > self._returned_seq
                    # a live camera's error outranks its last frame; a recording's frames
                    # before its end are still delivered
                    if err is not None and not (self.lossless and pending):
                        reason = err.reason if isinstance(err, DeviceError) else str(err)
                        raise Disconnected(self.name, f"{op}: {reason}") from err
                    if pending:
                        assert latest is not None
                        if consume:
                            self._returned_seq = latest.seq
                            self._taken.set()
                        return latest
                    if self._thread is not None and not self._thread.is_alive():
                        raise Disconnected(self.name, f"{op}: the capture thread has ended")
                    await wake.wait()
        except TimeoutError:
            raise DeviceTimeout(self.name, f"{op}: no frame within {timeout_s} s") from None
