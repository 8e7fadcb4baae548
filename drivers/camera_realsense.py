"""``driver = "realsense"``: Intel RealSense (D400 series) through pyrealsense2.

Colour (BGR8) and depth (Z16) from one device; depth is aligned to colour with
``rs.align(rs.stream.color)`` and scaled to metres with the device's depth scale
(``first_depth_sensor().get_depth_scale()``); intrinsics are those the device reports for the
colour stream. A frame's time is the colour frame's timestamp mapped to ``time.monotonic()``:
host-clock domains (``system_time``, ``global_time``, ms since the epoch) through the wall
clock, the ``hardware_clock`` domain through :class:`TimestampMapper`.

The SDK is reached through a small session (:class:`RsSession`): :class:`PipelineSession`
drives ``rs.pipeline`` on a real device; tests give a session over
``pyrealsense2.software_device`` so the whole frame path (align, scale, intrinsics, times)
runs in the real library without a camera. A device removal (the context's
devices-changed callback) is a disconnect; ``No device connected`` on (re)open too.

Needs ``pip install rigd[realsense]`` (and libusb-1.0 on Linux).
"""

from __future__ import annotations

import abc
import time
from typing import Any

import numpy as np
from pydantic import Field

from rigd import devices as dev
from rigd.drivers.camera_common import (
    CameraSettings,
    RawFrame,
    StreamSource,
    ThreadedCamera,
    TimestampMapper,
    require,
    wall_to_monotonic,
)
from rigd.errors import ConfigError, Disconnected

#: librealsense distortion models (rs2_distortion) whose 5 coefficients are OpenCV's
#: plumb_bob k1 k2 p1 p2 k3 (inverse Brown–Conrady differs in direction only; D400 colour
#: streams report it with coefficients near zero).
PLUMB_BOB_MODELS = ("none", "brown_conrady", "modified_brown_conrady", "inverse_brown_conrady")


def rs_module() -> Any:
    """pyrealsense2, or BackendUnavailable naming ``pip install rigd[realsense]``."""
    return require("pyrealsense2", "realsense", "RealSense")


def intrinsics_from_rs(intr: Any) -> dev.CameraIntrinsics:
    """An ``rs.intrinsics`` (width, height, fx, fy, ppx, ppy, model, coeffs) → rigd's.
    Raises ConfigError for a distortion model that is not plumb_bob-compatible."""
    model = str(intr.model).rsplit(".", 1)[-1]
    if model not in PLUMB_BOB_MODELS:
        raise ConfigError(f"realsense: colour distortion model {model!r} is not supported "
                          f"(supported: {', '.join(PLUMB_BOB_MODELS)})")
    K = np.array([[float(intr.fx), 0.0, float(intr.ppx)], [0.0, float(intr.fy), float(intr.ppy)],
                  [0.0, 0.0, 1.0]])
    D = np.zeros(5) if model == "none" else np.asarray(list(intr.coeffs)[:5], np.float64)
    return dev.CameraIntrinsics(width=int(intr.width), height=int(intr.height), K=K, D=D)


def frame_time(ts_ms: float, domain: str, arrival_mono: float, mapper: TimestampMapper) -> float:
    """A RealSense frame timestamp (ms) in ``domain`` → ``time.monotonic()`` s."""
    if domain in ("system_time", "global_time"):
        return wall_to_monotonic(ts_ms / 1000.0, arrival_mono)
    return mapper.map(ts_ms / 1000.0, arrival_mono)


def convert_frameset(frames: Any, align: Any, depth_scale_m: float, mapper: TimestampMapper,
                     arrival_mono: float) -> RawFrame | None:
    """A (composite) frameset → RawFrame: depth aligned to colour, in metres (0 = none).
    None when the set lacks colour, or lacks depth while depth is streamed (``align`` given):
    the syncer delivers unmatched frames alone at startup."""
    color = frames.get_color_frame()
    if not color or (align is not None and not frames.get_depth_frame()):
        return None
    aligned = align.process(frames) if align is not None else frames
    color = aligned.get_color_frame()
    depth = aligned.get_depth_frame()
    img = np.array(np.asanyarray(color.get_data()), copy=True)
    depth_m = None
    if depth:
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(depth_scale_m)
    domain = str(color.get_frame_timestamp_domain()).rsplit(".", 1)[-1]
    t = frame_time(float(color.get_timestamp()), domain, arrival_mono, mapper)
    return RawFrame(color=img, t=t, depth_m=depth_m,
                    meta={"frame_number": int(color.get_frame_number()),
                          "timestamp_domain": domain})


class RsSession(abc.ABC):
    """One started RealSense stream."""

    @abc.abstractmethod
    def start(self) -> tuple[Any, float]:
        """Start streaming → (colour ``rs.intrinsics``, depth scale m/unit). Raises
        Disconnected when no device answers, ConfigError for unsupported settings."""

    @abc.abstractmethod
    def wait(self, timeout_ms: int) -> Any | None:
        """The next frameset, or None within ``timeout_ms``."""

    @abc.abstractmethod
    def connected(self) -> bool:
        """False once the device has been removed."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop streaming (idempotent)."""


class RealSenseSettings(CameraSettings):
    """A RealSense device: ``serial`` (None = the first found), stream size and rate,
    whether to stream and align depth."""

    serial: str | None = None
    width: int = Field(default=640, gt=0)
    height: int = Field(default=480, gt=0)
    fps: int = Field(default=30, gt=0, le=300)
    depth: bool = True


class PipelineSession(RsSession):
    """``rs.pipeline`` on a real device."""

    def __init__(self, name: str, s: RealSenseSettings) -> None:
        self.name = name
        self.s = s
        self.rs = rs_module()
        self._ctx: Any = None
        self._pipe: Any = None
        self._serial: str | None = None
        self._removed = False

    def _on_devices_changed(self, info: Any) -> None:
        dev_ = self._pipe.get_active_profile().get_device() if self._pipe is not None else None
        if dev_ is not None and info.was_removed(dev_):
            self._removed = True

    def start(self) -> tuple[Any, float]:
        """See :meth:`RsSession.start`."""
        rs = self.rs
        self._ctx = rs.context()
        cfg = rs.config()
        if self.s.serial is not None:
            cfg.enable_device(self.s.serial)
        s = self.s
        cfg.enable_stream(rs.stream.color, s.width, s.height, rs.format.bgr8, s.fps)
        if s.depth:
            cfg.enable_stream(rs.stream.depth, s.width, s.height, rs.format.z16, s.fps)
        self._pipe = rs.pipeline(self._ctx)
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as exc:
            self._pipe = None
            msg = str(exc)
            if "No device connected" in msg or "no device" in msg.lower():
                raise Disconnected(self.name, f"no RealSense device ({msg})") from exc
            raise ConfigError(f"{self.name}: RealSense refuses the stream configuration "
                              f"{s.width}×{s.height}@{s.fps} ({msg})") from exc
        self._ctx.set_devices_changed_callback(self._on_devices_changed)
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        scale = profile.get_device().first_depth_sensor().get_depth_scale() if s.depth else 0.0
        return intr, float(scale)

    def wait(self, timeout_ms: int) -> Any | None:
        """See :meth:`RsSession.wait`."""
        ok, frames = self._pipe.try_wait_for_frames(timeout_ms)
        return frames if ok else None

    def connected(self) -> bool:
        """See :meth:`RsSession.connected`."""
        return not self._removed

    def stop(self) -> None:
        """See :meth:`RsSession.stop`."""
        if self._pipe is not None:
            pipe, self._pipe = self._pipe, None
            pipe.stop()


class RealSenseSource(StreamSource):
    """Frames of one :class:`RsSession`, converted."""

    def __init__(self, name: str, session: RsSession, depth: bool) -> None:
        self.name = name
        self.session = session
        self.depth = depth
        self._align: Any = None
        self._scale = 0.0
        self._mapper = TimestampMapper()

    def open(self) -> dev.CameraIntrinsics:
        """Start the session; intrinsics from the device. Raises Disconnected, ConfigError,
        BackendUnavailable."""
        rs = rs_module()
        intr, self._scale = self.session.start()
        self._align = rs.align(rs.stream.color) if self.depth else None
        return intrinsics_from_rs(intr)

    def read(self, timeout_s: float) -> RawFrame | None:
        """The next converted frame or None. Raises Disconnected when the device is gone."""
        if not self.session.connected():
            raise Disconnected(self.name, "RealSense device removed")
        frames = self.session.wait(max(int(timeout_s * 1000), 1))
        if frames is None:
            return None
        return convert_frameset(frames, self._align, self._scale, self._mapper,
                                time.monotonic())

    def close(self) -> None:
        """Stop the session."""
        self.session.stop()


class RealSenseCamera(ThreadedCamera):
    """A RealSense RGB-D camera (see the module docstring)."""

    Settings = RealSenseSettings

    @property
    def rss(self) -> RealSenseSettings:
        """Typed settings."""
        assert isinstance(self.settings, RealSenseSettings)
        return self.settings

    def make_session(self) -> RsSession:
        """The SDK session (tests override this with a software-device session)."""
        return PipelineSession(self.name, self.rss)

    def make_source(self) -> StreamSource:
        """A source over a new session."""
        return RealSenseSource(self.name, self.make_session(), self.rss.depth)
