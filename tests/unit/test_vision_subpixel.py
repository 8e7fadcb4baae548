"""Fine stage: Zernike edges, ellipse refit, perspective bias of circle centres."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.errors import LocaliseError
from rigd.mocks.render import SceneSpec, plate_pose, project_points, render_scene
from rigd.vision.subpixel import (
    centre_bias_px,
    conic_centre,
    conic_distance,
    fit_ellipse_lsq,
    fit_photometric,
    imaged_circle,
    refine_target,
    zernike_edges,
)

INTR = load_camera_info(SIM_CAMERA_FILE)
PLATE = load_plate(SIM_PLATE_FILE)
K, D = INTR.K, INTR.D


def _box(T: np.ndarray, c: tuple[float, float]) -> tuple[float, float, float, float]:
    a = np.linspace(0, 2 * math.pi, 48)
    r = PLATE.radius_m
    pts = np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a), np.zeros_like(a)], 1)
    uv = project_points(INTR, T, pts)
    return (uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())


def test_zernike_straight_edge() -> None:
    # vertical steps at u = 20 + offset, area-sampled, blurred like a lens
    ss = 32
    u = (np.arange(40 * ss) + 0.5) / ss - 0.5
    offsets = np.array([-0.45, -0.3, -0.15, 0.0, 0.1, 0.25, 0.4])
    found = []
    for offset in offsets:
        row = (u > 20 + offset).astype(float).reshape(40, ss).mean(axis=1) * 150 + 50
        img = cv2.GaussianBlur(np.tile(row, (40, 1)).astype(np.float32), (0, 0), 0.8)
        pts, step, nrm = zernike_edges(img, np.array([[20, 20], [20, 10]]))
        assert nrm[:, 0] == pytest.approx(1.0, abs=1e-6)  # bright side along +u
        assert pts[:, 1] == pytest.approx([20, 10])
        assert step == pytest.approx(150, rel=0.3)
        found.append(pts[0, 0] - 20)
    # blur shrinks the step model's offsets by a common factor (refine_target undoes it)
    alpha = float(np.sum(np.asarray(found) * offsets) / np.sum(offsets**2))
    assert 0.6 < alpha < 1.0
    np.testing.assert_allclose(np.asarray(found) / alpha, offsets, atol=0.02)


def test_ellipse_fit_exact_points() -> None:
    t = np.linspace(0, 2 * math.pi, 50, endpoint=False)
    pts = np.stack([100 + 20 * np.cos(t) * 0.8 - 6 * np.sin(t) * 0.6,
                    50 + 20 * np.cos(t) * 0.6 + 6 * np.sin(t) * 0.8], 1)
    C = fit_ellipse_lsq(pts)
    assert conic_centre(C) == pytest.approx((100, 50), abs=1e-9)
    assert np.abs(conic_distance(C, pts)).max() < 1e-9
    with pytest.raises(LocaliseError, match="too few"):
        fit_ellipse_lsq(pts[:4])


@pytest.mark.parametrize(("dist", "tilt_deg", "blur", "noise"),
                         [(0.5, 0, 0.8, 0.0), (1.0, 30, 0.8, 2.0), (1.5, 40, 1.2, 4.0)])
def test_subpixel_edges_on_rendered_discs(dist: float, tilt_deg: float, blur: float,
                                          noise: float) -> None:
    T = plate_pose(dist, math.radians(tilt_deg), 0.2, 0.7, (30, -20))
    img = render_scene(INTR, PLATE, SceneSpec(T, 5, blur_px=blur, noise_grey=noise,
                                              distractors=0, fresh_noise=True)).image
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    for c in PLATE.targets_m:
        C_true, _ = imaged_circle(K, T, c, PLATE.radius_m)
        fit = refine_target(grey, _box(T, c), K, D)
        d = conic_distance(C_true, fit.edges_px)
        # edges follow the true (undistorted) outline to a small fraction of a pixel; blur on
        # a curved edge moves them outward uniformly (≈ σ²/2r), which the centre ignores and
        # the pose stage's free radius offset absorbs
        assert float(np.std(d)) < 0.04 + 0.02 * noise
        assert abs(float(np.mean(d))) < 0.25
        err = np.hypot(*(np.asarray(fit.centre_px) - conic_centre(C_true)))
        assert err < 0.02 + 0.012 * noise


@pytest.mark.parametrize(("dist", "tilt_deg", "blur", "weather"),
                         [(0.6, 10, 0.7, "clear"), (1.4, 35, 1.1, "clear"),
                          (1.3, 20, 1.0, "fog"), (1.2, 25, 0.9, "overcast")])
def test_photometric_centres_on_rendered_discs(dist: float, tilt_deg: float, blur: float,
                                               weather: str) -> None:
    # the grey-value fit recovers the ellipse centre, and over several noisy renders it is
    # no less precise than the Zernike-edge fit it starts from
    T = plate_pose(dist, math.radians(tilt_deg), 0.3, 1.1, (-40, 25))
    err_z, err_p = [], []
    for seed in range(4):
        img = render_scene(INTR, PLATE, SceneSpec(T, 10 + seed, weather=weather, blur_px=blur,
                                                  noise_grey=3.0, distractors=0,
                                                  fresh_noise=True)).image
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        for c in PLATE.targets_m:
            C_true, _ = imaged_circle(K, T, c, PLATE.radius_m)
            exact = np.asarray(conic_centre(C_true))
            fit = refine_target(grey, _box(T, c), K, D)
            pf = fit_photometric(grey, fit.ellipse.C, K, D)
            assert 0.5 * blur < pf.blur_px < 2.0 * blur + 0.5
            assert pf.light_grey > pf.dark_grey
            assert np.all(np.linalg.eigvalsh(pf.cov_px2) > 0)
            err_z.append(np.hypot(*(np.asarray(fit.centre_px) - exact)))
            err_p.append(np.hypot(*(np.asarray(pf.centre_px) - exact)))
    rms_z = float(np.sqrt(np.mean(np.square(err_z))))
    rms_p = float(np.sqrt(np.mean(np.square(err_p))))
    assert max(err_p) < 0.06
    assert rms_p < 1.1 * rms_z + 0.003


def test_photometric_rejects_non_ellipse() -> None:
    grey = np.full((100, 100), 128, np.uint8)
    hyperbola = np.array([[1.0, 0, -50], [0, -1.0, 50], [-50, 50, -100.0]])
    with pytest.raises(LocaliseError):
        fit_photometric(grey, hyperbola, K, D)


def test_centre_bias_removed() -> None:
    # 30 mm circles at 0.6 m, tilted 35°: the ellipse centre misses the centre's image
    T = plate_pose(0.6, math.radians(35), 0.0, 0.3, (150, 80))
    img = render_scene(INTR, PLATE, SceneSpec(T, 2, blur_px=0.8, noise_grey=1.0,
                                              distractors=0, fresh_noise=True)).image
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    bias = centre_bias_px(K, T, PLATE.points_m[:, :2], PLATE.radius_m)
    assert np.hypot(bias[:, 0], bias[:, 1]).max() > 0.15
    for i, c in enumerate(PLATE.targets_m):
        _, exact = imaged_circle(K, T, c, PLATE.radius_m)
        fit = refine_target(grey, _box(T, c), K, D)
        raw = np.hypot(*(np.asarray(fit.centre_px) - exact))
        corrected = np.hypot(*(np.asarray(fit.centre_px) - bias[i] - exact))
        assert corrected < 0.03
        assert corrected < raw


def test_refine_rejects_empty_box() -> None:
    grey = np.full((100, 100), 128, np.uint8)
    with pytest.raises(LocaliseError):
        refine_target(grey, (40, 40, 60, 60), K, D)
    with pytest.raises(LocaliseError, match="empty"):
        refine_target(grey, (40, 40, 40, 40), K, D)
