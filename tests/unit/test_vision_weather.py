"""The plate is found and localised in every weather of the synthetic camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.mocks.render import WEATHERS, SceneSpec, plate_pose, render_scene
from rigd.vision.localiser import Pipeline

INTR = load_camera_info(SIM_CAMERA_FILE)
PLATE = load_plate(SIM_PLATE_FILE)
PIPE = Pipeline(PLATE)


@pytest.mark.parametrize("weather", WEATHERS)
@pytest.mark.parametrize("dist", [0.6, 1.4])
def test_each_weather_detected(weather: str, dist: float) -> None:
    T = plate_pose(dist, math.radians(30), math.radians(-20), 2.0, (-120, 60))
    view = render_scene(INTR, PLATE, SceneSpec(T, 21, weather=weather, blur_px=1.0,
                                               noise_grey=3.0, jpeg_quality=85, distractors=8))
    assert PIPE.count_targets(view.image, INTR) == 4
    res = PIPE.run(view.image, INTR)
    assert np.linalg.norm(res.T_camera_plate[:3, 3] - T[:3, 3]) < 2e-3
