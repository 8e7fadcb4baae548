"""The synthetic camera: deterministic, ground truth consistent, every weather."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.errors import ConfigError
from rigd.mocks.render import (
    WEATHERS,
    SceneSpec,
    plate_pose,
    project_points,
    random_scene,
    render_plate_view,
    render_scene,
)

INTR = load_camera_info(SIM_CAMERA_FILE)
PLATE = load_plate(SIM_PLATE_FILE)


def test_deterministic_from_seed() -> None:
    T = plate_pose(0.8, math.radians(20), 0.1)
    a = render_plate_view(INTR, PLATE, T, seed=3, weather="snow", jpeg_quality=85)
    b = render_plate_view(INTR, PLATE, T, seed=3, weather="snow", jpeg_quality=85)
    c = render_plate_view(INTR, PLATE, T, seed=4, weather="snow", jpeg_quality=85)
    assert a.shape == (720, 1280, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("weather", WEATHERS)
def test_targets_dark_at_their_true_centres(weather: str) -> None:
    T = plate_pose(0.7, math.radians(25), math.radians(-15), 1.0, (60, -40))
    img = render_plate_view(INTR, PLATE, T, seed=11, weather=weather, distractors=0)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
    uv = project_points(INTR, T, PLATE.points_m)
    plate_centre = project_points(INTR, T, np.zeros((1, 3)))[0]
    centre_vals = [grey[round(v), round(u)] for u, v in uv]
    between = grey[round(plate_centre[1]), round(plate_centre[0])]
    assert max(centre_vals) + 30 < between


def test_ground_truth_returned() -> None:
    rng = np.random.default_rng(0)
    spec = random_scene(rng, INTR, PLATE)
    view = render_scene(INTR, PLATE, spec)
    np.testing.assert_array_equal(view.T_camera_plate, spec.T_camera_plate)
    uv = project_points(INTR, view.T_camera_plate, PLATE.points_m)
    assert np.all((uv > 0) & (uv < [1280, 720]))


def test_bad_parameters() -> None:
    T = plate_pose(0.8)
    with pytest.raises(ConfigError, match="unknown weather 'hail'"):
        render_plate_view(INTR, PLATE, T, seed=0, weather="hail")
    behind = T.copy()
    behind[2, 3] = -0.5
    with pytest.raises(ConfigError, match="in front of the camera"):
        render_scene(INTR, PLATE, SceneSpec(behind, 0))
