"""Pose stage and the whole pipeline on rendered scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.errors import LocaliseError
from rigd.mocks.render import SceneSpec, plate_pose, render_scene
from rigd.vision.localiser import Pipeline
from rigd.vision.pose import (
    PoseLimits,
    canonical_symmetry,
    check_plausible,
    match_targets,
    project_ideal,
    solve_ippe,
)

INTR = load_camera_info(SIM_CAMERA_FILE)
PLATE = load_plate(SIM_PLATE_FILE)
K = INTR.K
PIPE = Pipeline(PLATE)


def _errors(T: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    dt = float(np.linalg.norm(T[:3, 3] - G[:3, 3]))
    dR = T[:3, :3].T @ G[:3, :3]
    return dt, math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))


@pytest.mark.parametrize(("dist", "tilt", "roll", "axis"), [
    (0.5, 0, 0, 0.0), (0.5, 40, 30, 1.0), (0.8, 20, -30, 2.5), (1.0, 30, 10, 4.0),
    (1.2, 10, -15, 0.5), (1.5, 0, 25, 0.0), (1.5, 40, -30, 3.0),
])
def test_pose_within_tolerance(dist: float, tilt: float, roll: float, axis: float) -> None:
    T = plate_pose(dist, math.radians(tilt), math.radians(roll), axis, (80, -50))
    view = render_scene(INTR, PLATE, SceneSpec(T, 7, blur_px=0.9, noise_grey=2.0,
                                               fresh_noise=True))
    res = PIPE.run(view.image, INTR)
    dt, dr = _errors(res.T_camera_plate, T)
    assert dt < 1.0e-3 * dist  # 1 mm at 1 m
    assert dr < 0.3
    assert res.reprojection_rms_px < 0.2
    # centres_px are in plate order and match the truth
    from rigd.mocks.render import project_points
    truth = project_points(INTR, T, PLATE.points_m)
    assert np.abs(res.centres_px - truth).max() < 0.1


def test_symmetric_layout_reports_x_along_u() -> None:
    # rolled by 170°, the rectangle is indistinguishable from a roll of −10°
    T = plate_pose(0.8, math.radians(15), math.radians(170), 0.4)
    view = render_scene(INTR, PLATE, SceneSpec(T, 1, fresh_noise=True))
    res = PIPE.run(view.image, INTR)
    G = T @ np.diag([-1.0, -1.0, 1.0, 1.0])
    dt, dr = _errors(res.T_camera_plate, G)
    assert dt < 1e-3 and dr < 0.3
    assert res.T_camera_plate[0, 0] > 0  # x axis toward +u


def test_ippe_gives_both_solutions_and_lm_improves() -> None:
    T = plate_pose(0.9, math.radians(25), 0.3, 1.2)
    img = project_ideal(K, T, PLATE.points_m) + np.random.default_rng(0).normal(0, 0.05, (4, 2))
    raw = solve_ippe(PLATE.points_m, img, K, refine=False)
    refined = solve_ippe(PLATE.points_m, img, K)
    assert len(raw) == 2 and len(refined) == 2
    assert refined[0].rms_px <= raw[0].rms_px + 1e-12
    dt, dr = _errors(refined[0].T, T)
    assert dt < 2e-3 and dr < 1.0


def test_matching_ignores_distractors() -> None:
    T = plate_pose(1.0, math.radians(20), 0.2, 0.0, (50, 0))
    truth = project_ideal(K, T, PLATE.points_m)
    fake = np.array([[100.0, 100.0], [1100.0, 600.0], [700.0, 650.0]])
    pts = np.vstack([fake[:2], truth[[2, 0]], fake[2:], truth[[3, 1]]])
    dia = [27.0] * len(pts)
    m = match_targets(pts, dia, PLATE, K)
    _, perm = canonical_symmetry(m.T, PLATE, K)
    got = pts[np.asarray(m.detections)][perm]
    np.testing.assert_allclose(got, truth, atol=1e-6)


def test_too_few_targets_and_implausible_poses() -> None:
    with pytest.raises(LocaliseError, match="saw 3 of 4"):
        match_targets(np.zeros((3, 2)), [10.0] * 3, PLATE, K)
    T = plate_pose(0.8)
    with pytest.raises(LocaliseError, match="RMS"):
        check_plausible(T, 2.0, PLATE, PoseLimits(max_rms_px=0.5))
    with pytest.raises(LocaliseError, match="distance"):
        check_plausible(plate_pose(9.0), 0.1, PLATE, PoseLimits())
    back = T @ np.diag([1.0, -1.0, -1.0, 1.0])
    with pytest.raises(LocaliseError, match="back of the plate"):
        check_plausible(back, 0.1, PLATE, PoseLimits())


def test_pipeline_bad_images() -> None:
    with pytest.raises(LocaliseError, match="empty image"):
        PIPE.run(np.zeros((0, 0, 3), np.uint8), INTR)
    with pytest.raises(LocaliseError, match="640×480 px but the camera calibration is 1280×720"):
        PIPE.run(np.zeros((480, 640, 3), np.uint8), INTR)
    with pytest.raises(LocaliseError, match="uint8"):
        PIPE.run(np.zeros((720, 1280, 3), np.float32), INTR)
    with pytest.raises(LocaliseError, match="saw 0 of 4"):
        PIPE.run(np.full((720, 1280, 3), 128, np.uint8), INTR)
