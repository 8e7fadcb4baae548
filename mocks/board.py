"""The synthetic camera for calibration: a printed chessboard seen through a plumb_bob camera.

A :class:`~rigd.calibration.calibrate.ChessBoard` (black and white squares on white paper with
a margin) at ``T_camera_board`` is rendered as a real camera would see it: every pixel centre is
traced back through the distortion (the exact inverse map of :mod:`rigd.mocks.render`) onto the
board's plane, and pixels that a square's edge or the paper's edge crosses are integrated over
their area by supersampling, so the corners' true positions are sub-pixel exact. Then the image
gets gentle lighting, Gaussian blur and Gaussian noise. Deterministic from ``seed``.

:class:`HandEyeRig` is a simulated eye-to-hand station for the hand–eye calibration: a fixed
camera, an arm, and the board on the arm's tool, with the truth of both unknowns.

Board frame as in :mod:`rigd.calibration.calibrate`: origin at the first inner corner, x along
a row, y along a column, z into the board; the square between corners 0, 1, cols, cols+1 is
black. Units: metres, radians; ``_px`` pixels; ``_grey`` grey levels (0–255).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from rigd.calibration.calibrate import ChessBoard
from rigd.devices import CameraIntrinsics
from rigd.errors import ConfigError
from rigd.geometry import T_from_xyz_rpy, invert
from rigd.kinematics import ArmModel, solve_ik
from rigd.mocks.render import (
    edge_subsamples,
    normalised_map,
    project_points,
    rect_outline,
)

#: Grey levels of the printed black squares and of the paper.
BLACK_GREY = 25.0
WHITE_GREY = 225.0


def board_corners_px(intrinsics: CameraIntrinsics, board: ChessBoard,
                     T_camera_board: np.ndarray) -> np.ndarray:
    """The true inner corners in the image (N×2 distorted px, the board's canonical order)."""
    return project_points(intrinsics, np.asarray(T_camera_board, np.float64),
                          board.object_points())


def board_outline_m(board: ChessBoard, margin_squares: float = 1.0
                    ) -> tuple[float, float, float, float]:
    """The paper's rectangle (x_min, y_min, x_max, y_max) in the board frame (m): the squares
    plus ``margin_squares`` squares of white all round."""
    s = board.square_m
    m = margin_squares * s
    return (-s - m, -s - m, board.cols * s + m, board.rows * s + m)


def board_in_view(intrinsics: CameraIntrinsics, board: ChessBoard, T_camera_board: np.ndarray,
                  border_px: float = 8.0, margin_squares: float = 1.0) -> bool:
    """True if the whole paper is in front of the camera and inside the image, at least
    ``border_px`` from its edges, with its printed face toward the camera."""
    T = np.asarray(T_camera_board, np.float64)
    x0, y0, x1, y1 = board_outline_m(board, margin_squares)
    pts = rect_outline(x0, y0, x1, y1, 12)
    pc = pts @ T[:3, :3].T + T[:3, 3]
    if np.any(pc[:, 2] <= 0.05):
        return False
    # the printed face is seen when the board's z axis points away from the camera
    if float(T[:3, 2] @ T[:3, 3]) <= 0:
        return False
    # stay inside the field where the distortion model is monotonic
    xy = pc[:, :2] / pc[:, 2:3]
    if float(np.max(np.hypot(xy[:, 0], xy[:, 1]))) > 1.2:
        return False
    uv = project_points(intrinsics, T, pts)
    w, h = intrinsics.width, intrinsics.height
    return bool(uv[:, 0].min() >= border_px and uv[:, 1].min() >= border_px
                and uv[:, 0].max() <= w - 1 - border_px and uv[:, 1].max() <= h - 1 - border_px)


def render_board_view(intrinsics: CameraIntrinsics, board: ChessBoard,
                      T_camera_board: np.ndarray, *, seed: int = 0, blur_px: float = 0.7,
                      noise_grey: float = 1.5, supersample: int = 8,
                      margin_squares: float = 1.0, lighting: float = 0.15,
                      background_grey: tuple[float, float] = (60.0, 160.0)) -> np.ndarray:
    """Render the board at ``T_camera_board`` (4×4, m): an H×W×3 BGR uint8 image.

    ``blur_px`` is the Gaussian σ (px), ``noise_grey`` the noise σ (grey levels),
    ``supersample`` the samples per pixel side on edges, ``lighting`` the largest relative
    brightness change across the board, ``background_grey`` the range of the smooth
    background's shading. Parts of the board outside the image are simply cut off.

    Raises:
        ConfigError: for a transform that is not 4×4, bad parameters, or a board not wholly
            in front of the camera.
    """
    T = np.asarray(T_camera_board, np.float64)
    if T.shape != (4, 4):
        raise ConfigError(f"render: T_camera_board must be 4×4, got {T.shape}")
    if supersample < 1 or blur_px < 0 or noise_grey < 0 or margin_squares < 0:
        raise ConfigError("render: supersample >= 1, blur_px >= 0, noise_grey >= 0 and "
                          "margin_squares >= 0 are required")
    rng = np.random.default_rng(seed)
    w, h = intrinsics.width, intrinsics.height
    coarse = rng.uniform(*background_grey, size=(4, 6)).astype(np.float32)
    img = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float64)

    x0, y0, x1, y1 = board_outline_m(board, margin_squares)
    outline = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], np.float64)
    if np.any(outline @ T[:3, :3].T[:, 2] + T[2, 3] <= 1e-3):
        raise ConfigError("render: the board must lie entirely in front of the camera")
    nmap = normalised_map(intrinsics)
    R, t = T[:3, :3], T[:3, 3]
    Hi = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
    normal = R[:, 2]
    nd = float(normal @ t)
    s = board.square_m
    gx, gy = (float(v) for v in rng.uniform(-1.0, 1.0, size=2))
    span = max(x1 - x0, y1 - y0)

    def to_board(xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = Hi[2, 0] * xn + Hi[2, 1] * yn + Hi[2, 2]
        xb = (Hi[0, 0] * xn + Hi[0, 1] * yn + Hi[0, 2]) / q
        yb = (Hi[1, 0] * xn + Hi[1, 1] * yn + Hi[1, 2]) / q
        # rays that meet the plane behind the camera see no board
        front = (normal[0] * xn + normal[1] * yn + normal[2]) * nd > 0
        return xb, yb, front

    def shade(xb: np.ndarray, yb: np.ndarray, front: np.ndarray, bg: np.ndarray) -> np.ndarray:
        on_paper = front & (xb >= x0) & (xb < x1) & (yb >= y0) & (yb < y1)
        on_squares = (xb >= -s) & (xb < board.cols * s) & (yb >= -s) & (yb < board.rows * s)
        i = np.floor(xb / s).astype(np.int64)
        j = np.floor(yb / s).astype(np.int64)
        black = on_squares & ((i + j) % 2 == 0)
        light = 1.0 + lighting * (gx * (xb - x0) + gy * (yb - y0)) / span
        val = np.where(black, BLACK_GREY, WHITE_GREY) * light
        return np.where(on_paper, val, bg)

    # the paper's bounding box in the image (edges sampled densely: distortion bends them)
    uv = project_points(intrinsics, T, rect_outline(x0, y0, x1, y1, 60))
    u0 = max(math.floor(uv[:, 0].min()) - 3, 1)
    u1 = min(math.ceil(uv[:, 0].max()) + 4, w - 1)
    v0 = max(math.floor(uv[:, 1].min()) - 3, 1)
    v1 = min(math.ceil(uv[:, 1].max()) + 4, h - 1)
    if u1 > u0 and v1 > v0:
        sub = nmap[v0:v1, u0:u1]
        xn, yn = sub[..., 0], sub[..., 1]
        xb, yb, front = to_board(xn, yn)
        bg = img[v0:v1, u0:u1]
        out = shade(xb, yb, front, bg)
        # a pixel's footprint on the board (m): the larger of its steps along u and v
        fu = np.hypot(np.gradient(xb, axis=1), np.gradient(yb, axis=1))
        fv = np.hypot(np.gradient(xb, axis=0), np.gradient(yb, axis=0))
        fp = np.maximum(fu, fv) * 1.05
        in_grid = (xb >= -s - fp) & (xb <= board.cols * s + fp) & (yb >= -s - fp) \
            & (yb <= board.rows * s + fp)
        dline = np.minimum(np.abs(xb / s - np.round(xb / s)), np.abs(yb / s - np.round(yb / s))) * s
        drect = np.maximum(np.maximum(x0 - xb, xb - x1), np.maximum(y0 - yb, yb - y1))
        edge = front & ((in_grid & (dline < fp)) | (np.abs(drect) < fp))
        ev, eu = np.nonzero(edge)
        if len(ev):
            sx, sy = edge_subsamples(nmap, xn, yn, ev, eu, v0, u0, supersample)
            sxb, syb, sfront = to_board(sx, sy)
            vals = shade(sxb, syb, sfront, np.broadcast_to(bg[ev, eu][:, None], sxb.shape))
            out[ev, eu] = vals.mean(axis=1)
        img[v0:v1, u0:u1] = out
    if blur_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_px), np.float64)
    if noise_grey > 0:
        img = img + rng.standard_normal(img.shape) * noise_grey
    grey = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def random_board_pose(rng: np.random.Generator, intrinsics: CameraIntrinsics, board: ChessBoard,
                      *, distance_m: tuple[float, float] = (0.35, 0.7),
                      max_tilt_rad: float = math.radians(40.0), border_px: float = 8.0,
                      tries: int = 500) -> np.ndarray:
    """A random ``T_camera_board`` for a calibration view: the board's centre at
    ``distance_m``, tilted up to ``max_tilt_rad`` about a random in-plane axis, turned by
    ±20° in its plane, anywhere in the image as long as all of the paper stays in view.

    Raises:
        ConfigError: if no such pose is found in ``tries`` draws (board too big for the view).
    """
    w, h = intrinsics.width, intrinsics.height
    K = np.asarray(intrinsics.K, np.float64)
    centre = np.array([(board.cols - 1) * board.square_m / 2,
                       (board.rows - 1) * board.square_m / 2, 0.0])
    for _ in range(tries):
        tilt = float(rng.uniform(0.0, max_tilt_rad))
        axis_angle = float(rng.uniform(0.0, 2 * math.pi))
        axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
        R_tilt = cv2.Rodrigues(axis * tilt)[0]
        R_roll = cv2.Rodrigues(np.array([0.0, 0.0, float(rng.uniform(-0.35, 0.35))]))[0]
        R = R_tilt @ R_roll
        d = float(rng.uniform(*distance_m))
        u = float(rng.uniform(0.05, 0.95) * w)
        v = float(rng.uniform(0.05, 0.95) * h)
        ray = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        c = d * ray / np.linalg.norm(ray)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ centre
        if board_in_view(intrinsics, board, T, border_px):
            return T
    raise ConfigError(f"render: no view of the {board} board found in {tries} tries "
                      f"(distance {distance_m} m)")


def look_at(eye_m: Sequence[float], target_m: Sequence[float],
            up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_camera`` (4×4) of an OpenCV camera at ``eye_m`` looking at ``target_m``
    (world frame, m), image "up" toward ``up``.

    Raises ConfigError if the camera looks along ``up``."""
    eye = np.asarray(eye_m, np.float64)
    z = np.asarray(target_m, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ConfigError("look_at: the camera looks along the up direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


@dataclass(frozen=True, eq=False)
class HandEyeRig:
    """A simulated eye-to-hand rig: a fixed camera, an arm, and a board on its tool.

    Attributes:
        arm: the arm model (FK gives ``T_base_tool``).
        intrinsics: the camera.
        board: the board on the tool.
        T_arm_base_camera: the camera in the arm base frame (4×4, m) — the truth.
        T_tool_board: the board on the tool (4×4, m) — the truth.
        q_nominal: joints (rad) that hold the board squarely in front of the camera.
    """

    arm: ArmModel
    intrinsics: CameraIntrinsics
    board: ChessBoard
    T_arm_base_camera: np.ndarray
    T_tool_board: np.ndarray
    q_nominal: np.ndarray

    def T_camera_board(self, q: np.ndarray) -> np.ndarray:
        """The board's true pose in the camera (4×4, m) at joints ``q`` (rad)."""
        return np.asarray(invert(self.T_arm_base_camera) @ self.arm.fk(q) @ self.T_tool_board)

    def random_joints(self, rng: np.random.Generator, count: int, *,
                      spread_rad: float = 0.35, border_px: float = 8.0,
                      tries: int = 5000) -> list[np.ndarray]:
        """``count`` random joint configurations (rad): the nominal one with every joint moved
        by up to ±``spread_rad``, kept where the whole board is in view and within limits.

        Raises ConfigError if ``tries`` draws give too few."""
        out: list[np.ndarray] = []
        for _ in range(tries):
            q = self.q_nominal + rng.uniform(-spread_rad, spread_rad, size=self.arm.dof)
            if self.arm.within_limits(q) and board_in_view(
                    self.intrinsics, self.board, self.T_camera_board(q), border_px):
                out.append(q)
                if len(out) == count:
                    return out
        raise ConfigError(f"hand-eye rig: only {len(out)} of {count} joint configurations "
                          f"with the board in view after {tries} tries")


def make_hand_eye_rig(arm: ArmModel, intrinsics: CameraIntrinsics, board: ChessBoard, *,
                      eye_m: Sequence[float] = (1.0, 0.35, 0.65),
                      target_m: Sequence[float] = (0.45, 0.05, 0.3),
                      distance_m: float = 0.6) -> HandEyeRig:
    """A rig with the camera at ``eye_m`` (arm base frame, m) looking at ``target_m``, slightly
    turned (so no axis is exactly aligned), and the board held 2 cm out from the tool, facing
    away from it, off-centre and slightly tilted; the nominal joints put the board's centre
    ``distance_m`` in front of the camera, facing it at a small angle.

    Raises ConfigError if the arm cannot reach that nominal pose."""
    X = look_at(eye_m, target_m) @ T_from_xyz_rpy([0.0, 0.0, 0.0], [0.02, -0.01, 0.03])
    centre = np.array([(board.cols - 1) * board.square_m / 2,
                       (board.rows - 1) * board.square_m / 2, 0.0])
    Y = np.eye(4)
    Y[:3, :3] = np.diag([1.0, -1.0, -1.0])  # board z against the tool's z: it faces outward
    Y[:3, 3] = -Y[:3, :3] @ centre + np.array([0.0, 0.0, 0.02])
    Y = T_from_xyz_rpy([0.01, -0.005, 0.0], [0.03, 0.02, -0.05]) @ Y
    T_cb = np.eye(4)
    T_cb[:3, :3] = cv2.Rodrigues(np.array([0.2, -0.1, 0.0]))[0]
    T_cb[:3, 3] = np.array([0.0, 0.0, distance_m]) - T_cb[:3, :3] @ centre
    ik = solve_ik(arm, X @ T_cb @ invert(Y))
    if not ik.success:
        raise ConfigError(f"hand-eye rig: the arm cannot hold the board in front of the "
                          f"camera ({ik.reason})")
    return HandEyeRig(arm=arm, intrinsics=intrinsics, board=board, T_arm_base_camera=X,
                      T_tool_board=Y, q_nominal=np.asarray(ik.q, np.float64))
