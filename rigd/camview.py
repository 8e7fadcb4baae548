"""The camera as the cycle last saw it: the latest frame and the vision stage's last pose.

The cycle records every frame it captures and every pose it localises here (two plain
assignments: nothing is copied or encoded on the event loop). Readers — the operator's page
(``rigd.web``) — take a snapshot and do their drawing and encoding off the loop. Frames are
only as fresh as the cycle's own captures: while the rig is idle the last one stays.
"""

from __future__ import annotations

from dataclasses import dataclass

from rigd.devices import CameraIntrinsics, Frame, PoseEstimate


@dataclass(frozen=True, slots=True)
class Snapshot:
    """One consistent look: the frame, its camera, the last pose (None before any), and the
    view's counters then."""

    frame: Frame
    intrinsics: CameraIntrinsics
    estimate: PoseEstimate | None
    frames: int = 0
    localisations: int = 0
    reprojection_sum_px: float = 0.0


class CameraView:
    """The latest frame and pose, and how many of each (counters for ``/metrics``)."""

    def __init__(self) -> None:
        self._frame: tuple[Frame, CameraIntrinsics] | None = None
        self._estimate: PoseEstimate | None = None
        #: Frames captured by the cycle, poses localised, and the sum of their
        #: reprojection RMS (px): a mean over any window is the ratio of two differences.
        self.frames = 0
        self.localisations = 0
        self.reprojection_sum_px = 0.0

    def saw(self, frame: Frame, intrinsics: CameraIntrinsics) -> None:
        """The cycle captured ``frame``."""
        self._frame = (frame, intrinsics)
        self.frames += 1

    def localised(self, estimate: PoseEstimate) -> None:
        """The fine stage gave ``estimate``."""
        self._estimate = estimate
        self.localisations += 1
        self.reprojection_sum_px += float(estimate.reprojection_rms_px)

    def snapshot(self) -> Snapshot | None:
        """The latest frame with the last pose, or None before the first frame."""
        got = self._frame
        if got is None:
            return None
        return Snapshot(got[0], got[1], self._estimate, self.frames, self.localisations,
                        self.reprojection_sum_px)
