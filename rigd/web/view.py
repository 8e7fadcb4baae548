"""The camera view for the page: the cycle's last frame with what the vision made of it.

Drawn on the frame (or, for a simulated camera that renders no image, on a grey canvas of
the camera's size): the coarse stage's detection boxes (yellow, where that stage ran: not on
the windowed tracking path), the fine stage's target centres (green circles) and the plate's
axes projected from the last pose (x red, y green, z blue, ``AXIS_M`` long), with the
frame's number, its age and the pose's reprojection RMS.

Drawing and JPEG encoding run on one thread of this module's own (:class:`FrameEncoder`),
never on the event loop; a frame is encoded once however many browsers ask for it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import time

import cv2
import numpy as np

from rigd.camview import Snapshot

AXIS_M = 0.05
#: The coarse stage's boxes: yellow.
BOX_BGR = (0, 220, 255)
MAX_WIDTH_PX = 800


def frame_key(snap: Snapshot) -> str:
    """What names one view: the frame's number and that of the frame its pose came from."""
    est = snap.estimate
    return f"{snap.frame.seq}.{est.frame_seq if est is not None else -1}"


def draw(snap: Snapshot, now: float) -> np.ndarray:
    """The frame of ``snap`` (BGR) with the overlay, at most ``MAX_WIDTH_PX`` wide."""
    intr = snap.intrinsics
    color = snap.frame.color
    img: np.ndarray
    if color is None:
        img = np.full((intr.height, intr.width, 3), 60, np.uint8)
    else:
        img = np.ascontiguousarray(color if color.ndim == 3 else
                                   cv2.cvtColor(color, cv2.COLOR_GRAY2BGR))
        img = img.copy()
    est = snap.estimate
    scale = max(1, img.shape[1] // 640)
    text = f"frame {snap.frame.seq}  age {now - snap.frame.t:.2f} s"
    if est is not None:
        for u0, v0, u1, v1 in est.boxes_px:
            cv2.rectangle(img, (round(u0), round(v0)), (round(u1), round(v1)), BOX_BGR, scale)
        for u, v in est.centres_px:
            cv2.circle(img, (round(u), round(v)), 6 * scale, (0, 255, 0), scale)
        _axes(img, est.T_camera_plate, intr.K, intr.D, scale)
        text += f"  pose of frame {est.frame_seq}  rms {est.reprojection_rms_px:.2f} px"
    cv2.putText(img, text, (8, 22 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                (255, 255, 255), scale, cv2.LINE_AA)
    if img.shape[1] > MAX_WIDTH_PX:
        h = round(img.shape[0] * MAX_WIDTH_PX / img.shape[1])
        img = cv2.resize(img, (MAX_WIDTH_PX, h), interpolation=cv2.INTER_AREA)
    return img


def _axes(img: np.ndarray, T: np.ndarray, K: np.ndarray, D: np.ndarray, scale: int) -> None:
    pts = np.array([[0, 0, 0], [AXIS_M, 0, 0], [0, AXIS_M, 0], [0, 0, AXIS_M]], np.float64)
    T = np.asarray(T, np.float64)
    if T[2, 3] <= 0:
        return  # behind the camera: nothing to project
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(pts, rvec, T[:3, 3], np.asarray(K, np.float64),
                              np.asarray(D, np.float64))
    p = [(round(float(a)), round(float(b))) for a, b in uv.reshape(-1, 2)]
    for end, col in ((1, (0, 0, 255)), (2, (0, 255, 0)), (3, (255, 0, 0))):
        cv2.line(img, p[0], p[end], col, 2 * scale, cv2.LINE_AA)


def encode(snap: Snapshot, quality: int) -> bytes:
    """The drawn view as a JPEG."""
    ok, buf = cv2.imencode(".jpg", draw(snap, time.monotonic()),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"JPEG encoding of frame {snap.frame.seq} failed")
    return buf.tobytes()


class FrameEncoder:
    """JPEGs of the latest snapshot, encoded on one thread of its own and cached."""

    def __init__(self, quality: int) -> None:
        self.quality = quality
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="rigd-web-jpeg")
        self._key: tuple[int, int, int] | None = None
        self._job: asyncio.Future[bytes] | None = None
        #: Frames encoded (once each, however many browsers asked).
        self.encoded = 0

    async def jpeg(self, snap: Snapshot) -> bytes:
        """The JPEG of ``snap`` (shared with every concurrent request for the same frame)."""
        est = snap.estimate
        key = (id(snap.frame), snap.frame.seq, est.frame_seq if est is not None else -1)
        if self._key != key or self._job is None:
            self._key = key
            loop = asyncio.get_running_loop()
            self._job = asyncio.ensure_future(loop.run_in_executor(
                self._pool, encode, snap, self.quality))
            self.encoded += 1
        return await asyncio.shield(self._job)

    def close(self) -> None:
        """Stop the thread (a job running finishes on its own)."""
        self._pool.shutdown(wait=False, cancel_futures=True)
