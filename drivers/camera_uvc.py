"""``driver = "opencv"``: any camera OpenCV's VideoCapture opens (UVC webcams through V4L2,
GStreamer or FFmpeg URLs, video files), with intrinsics from a ROS ``camera_info`` YAML.

Colour only. A frame's time is the ``time.monotonic()`` second its ``grab()`` returned (UVC
gives no usable capture timestamp through OpenCV). A failed grab with the capture still open
counts as "no frame" (a stall after ``stall_s``, then a reopen); a capture that is no longer
open, or cannot be reopened, is a disconnect. A V4L2 read blocks inside OpenCV; where the
backend supports it, ``CAP_PROP_READ_TIMEOUT_MSEC`` bounds it by ``stall_s``.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import cv2
from pydantic import Field

from rigd import devices as dev
from rigd.drivers.camera_common import CameraSettings, RawFrame, StreamSource, ThreadedCamera
from rigd.errors import ConfigError, Disconnected

#: ``api`` key → OpenCV VideoCaptureAPIs.
APIS: dict[str, int] = {
    "any": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "gstreamer": cv2.CAP_GSTREAMER,
    "ffmpeg": cv2.CAP_FFMPEG,
}


class UvcSettings(CameraSettings):
    """``device``: index (0 = /dev/video0), device path, URL or file; ``camera_file``: ROS
    camera_info YAML (required: its size must match the stream); optional requested size,
    rate and FOURCC (e.g. ``"MJPG"``)."""

    device: int | str = 0
    camera_file: str
    api: Literal["any", "v4l2", "gstreamer", "ffmpeg"] = "any"
    width: int | None = Field(default=None, gt=0)
    height: int | None = Field(default=None, gt=0)
    fps: float | None = Field(default=None, gt=0, le=1000)
    fourcc: str | None = Field(default=None, min_length=4, max_length=4)


class UvcSource(StreamSource):
    """One ``cv2.VideoCapture``."""

    def __init__(self, name: str, s: UvcSettings) -> None:
        self.name = name
        self.s = s
        self._cap: Any = None

    def open(self) -> dev.CameraIntrinsics:
        """Open the capture and check its size against the camera_info. Raises Disconnected
        (cannot open), ConfigError (bad camera file, size mismatch)."""
        from rigd.calibration.camera import load_camera_info

        intr = load_camera_info(self.s.camera_file)
        cap = cv2.VideoCapture(self.s.device, APIS[self.s.api])
        if not cap.isOpened():
            cap.release()
            raise Disconnected(self.name, f"cannot open video device {self.s.device!r}")
        if self.s.fourcc is not None:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self.s.fourcc))
        if self.s.width is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.s.width)
        if self.s.height is not None:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.s.height)
        if self.s.fps is not None:
            cap.set(cv2.CAP_PROP_FPS, self.s.fps)
        read_timeout = getattr(cv2, "CAP_PROP_READ_TIMEOUT_MSEC", None)
        if read_timeout is not None:
            cap.set(read_timeout, self.s.stall_s * 1000)
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w and h and (w, h) != (intr.width, intr.height):
            cap.release()
            raise ConfigError(f"{self.s.camera_file}: calibrated for {intr.width}×{intr.height}"
                              f" but {self.s.device!r} streams {w}×{h}")
        self._cap = cap
        return intr

    def read(self, timeout_s: float) -> RawFrame | None:
        """Grab and decode one frame; None when the grab fails on an open capture (a short
        wait, so a dead stream does not spin). Raises Disconnected when the capture closed."""
        cap = self._cap
        if cap is None or not cap.isOpened():
            raise Disconnected(self.name, f"video device {self.s.device!r} closed")
        if not cap.grab():
            if not cap.isOpened():
                raise Disconnected(self.name, f"video device {self.s.device!r} went away")
            time.sleep(min(timeout_s, 0.02))
            return None
        t = time.monotonic()
        ok, img = cap.retrieve()
        if not ok or img is None:
            return None
        return RawFrame(color=img, t=t, meta={"device": self.s.device})

    def close(self) -> None:
        """Release the capture."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class UvcCamera(ThreadedCamera):
    """A camera through OpenCV's VideoCapture (see the module docstring)."""

    Settings = UvcSettings

    def make_source(self) -> StreamSource:
        """A source over the configured device."""
        assert isinstance(self.settings, UvcSettings)
        return UvcSource(self.name, self.settings)
