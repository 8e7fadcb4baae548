"""Harbour light (issue 18): the renderer's glare, low sun and motion blur, and what the
localiser makes of them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.errors import ConfigError
from rigd.mocks.render import (
    HARD_CONDITIONS,
    SceneSpec,
    hard_scene,
    motion_kernel,
    plate_pose,
    project_points,
    render_scene,
)

INTR = load_camera_info(SIM_CAMERA_FILE)
PLATE = load_plate(SIM_PLATE_FILE)
T = plate_pose(1.0, math.radians(20), 0.1, 0.4, (30.0, 20.0))
PLAIN = SceneSpec(T_camera_plate=T, seed=5, noise_grey=0.0, clutter=False, distractors=0)


def test_glare_saturates_part_of_a_target_edge() -> None:
    c = PLATE.targets_m[0]
    edge = project_points(INTR, T, np.array([[c[0] + PLATE.radius_m, c[1], 0.0]]))[0]
    spec = replace(PLAIN, glare_grey=500.0, glare_centre_px=(float(edge[0]), float(edge[1])),
                   glare_radius_px=5.0)
    img = render_scene(INTR, PLATE, spec).image[:, :, 1]
    plain = render_scene(INTR, PLATE, PLAIN).image[:, :, 1]
    u, v = round(edge[0]), round(edge[1])
    assert img[v, u] == 255 and plain[v, u] < 200  # the edge is wiped out, and only there
    far_u = round(project_points(INTR, T, np.array([[-c[0], c[1], 0.0]]))[0, 0])
    assert abs(int(img[v, far_u]) - int(plain[v, far_u])) <= 1


def test_sun_gradient_brightens_one_side() -> None:
    spec = replace(PLAIN, sun_gradient=2.0, sun_direction_rad=0.0)
    img = render_scene(INTR, PLATE, spec).image[:, :, 1].astype(float)
    plain = render_scene(INTR, PLATE, PLAIN).image[:, :, 1].astype(float)
    left, right = img[:, 5:40].mean() / plain[:, 5:40].mean(), \
        img[:, -40:-5].mean() / plain[:, -40:-5].mean()
    assert left == pytest.approx(2 ** -0.5, rel=0.08) and right == pytest.approx(2 ** 0.5, rel=0.08)


def test_motion_kernel_is_a_normalised_line() -> None:
    k = motion_kernel(6.0, 0.0)
    assert k.sum() == pytest.approx(1.0, abs=1e-5)
    row = k.sum(axis=0)
    assert np.count_nonzero(row > 0.05) in (6, 7)  # 6 px long along u
    assert np.count_nonzero(k.sum(axis=1) > 0.05) <= 2  # and thin across
    kv = motion_kernel(6.0, math.pi / 2)
    np.testing.assert_allclose(kv, k.T, atol=1e-6)


def test_motion_blur_smears_along_its_direction() -> None:
    img = render_scene(INTR, PLATE, replace(PLAIN, blur_px=0.0, motion_blur_px=8.0)).image
    sharp = render_scene(INTR, PLATE, replace(PLAIN, blur_px=0.0)).image
    def energy(a: np.ndarray, axis: int) -> float:  # gradient energy: blur lowers it
        return float((np.diff(a[:, :, 1].astype(float), axis=axis) ** 2).sum())

    along = energy(img, 1) / energy(sharp, 1)
    across = energy(img, 0) / energy(sharp, 0)
    assert along < 0.6 * across  # the gradients along u, the motion, are the ones lost


def test_hard_scenes() -> None:
    rng = np.random.default_rng(1)
    for c in HARD_CONDITIONS:
        s = hard_scene(rng, INTR, PLATE, c)
        d = float(np.linalg.norm(s.T_camera_plate[:3, 3]))
        assert (2.0 <= d <= 3.0) if c == "far" else (1.2 <= d <= 2.6)
        assert (s.glare_grey > 0) == (c == "glare")
        assert (s.motion_blur_px > 0) == (c == "blur")
        assert (s.sun_gradient != 1.0) == (c == "sun")
    with pytest.raises(ConfigError, match="unknown condition"):
        hard_scene(rng, INTR, PLATE, "hail")
    with pytest.raises(ConfigError, match="sun_gradient"):
        render_scene(INTR, PLATE, replace(PLAIN, sun_gradient=0.0))


# --- the localiser in harbour light -------------------------------------------------------

from rigd.devices import Frame  # noqa: E402
from rigd.errors import LocaliseError  # noqa: E402
from rigd.vision import subpixel  # noqa: E402
from rigd.vision.localiser import MonoLocaliser, MonoLocaliserSettings, Pipeline  # noqa: E402
from rigd.vision.pose import (  # noqa: E402
    PoseLimits,
    PoseUncertainty,
    check_certain,
    pose_uncertainty,
    project_ideal,
)
from rigd.vision.subpixel import fit_photometric, imaged_circle  # noqa: E402

K = np.asarray(INTR.K, np.float64)
D = np.asarray(INTR.D, np.float64)


def test_pose_carries_its_uncertainty_and_too_uncertain_is_not_found() -> None:
    img = render_scene(INTR, PLATE, replace(PLAIN, noise_grey=2.0)).image
    res = Pipeline(PLATE).run(img, INTR)
    assert res.uncertainty is not None
    assert 1e-6 < res.uncertainty.sigma_t_m < 1e-3 and 0 < res.uncertainty.sigma_r_rad < 0.01
    strict = Pipeline(PLATE, limits=PoseLimits(max_sigma_t_m=1e-6))
    with pytest.raises(LocaliseError, match=r"pose uncertainty σ [0-9.]+ mm exceeds 0.00 mm"):
        strict.run(img, INTR)


async def test_backend_reports_sigma() -> None:
    img = render_scene(INTR, PLATE, replace(PLAIN, noise_grey=2.0)).image
    s = MonoLocaliserSettings(driver="mono", timeout_s=10)
    async with MonoLocaliser("localiser", s) as loc:
        est = await loc.localise(Frame(t=1.0, seq=1, color=img), INTR)
    assert est.sigma_t_m is not None and 0 < est.sigma_t_m < 1e-3
    assert est.sigma_r_rad is not None and 0 < est.sigma_r_rad < 0.01


def test_a_corrupted_centre_fails_the_chi2_check() -> None:
    obj = PLATE.points_m
    img = project_ideal(K, T, obj)
    covs = [np.eye(2) * 0.03**2] * 4
    good = pose_uncertainty(obj, T, K, img, covs)
    assert good.chi2 < 1e-6 and good.dof == 2
    check_certain(good, PoseLimits())
    bad = img.copy()
    bad[2] += [1.5, -1.0]  # one target's centre pulled 1.8 px (a wiped edge)
    u = pose_uncertainty(obj, T, K, bad, covs)
    assert u.chi2 > 30
    with pytest.raises(LocaliseError, match="do not fit one plate"):
        check_certain(u, PoseLimits())
    with pytest.raises(LocaliseError, match=r"exceeds 0\.010°"):
        check_certain(PoseUncertainty(1e-5, 1e-3, 0.0, 2),
                      PoseLimits(max_sigma_r_rad=math.radians(0.01)))


def _glared(radius_px: float, peak: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A target whose edge a highlight hits: (grey image, true conic, true centre) in ideal px."""
    c = PLATE.targets_m[1]
    C, _ = imaged_circle(K, T, c, PLATE.radius_m)
    edge = project_points(INTR, T, np.array([[c[0], c[1] + PLATE.radius_m, 0.0]]))[0]
    spec = replace(PLAIN, noise_grey=1.0, glare_grey=peak,
                   glare_centre_px=(float(edge[0]), float(edge[1])), glare_radius_px=radius_px)
    grey = render_scene(INTR, PLATE, spec).image[:, :, 1].copy()
    return grey, C, np.asarray(subpixel.Ellipse(C).centre)


def test_saturated_edge_points_are_left_out(monkeypatch: pytest.MonkeyPatch) -> None:
    grey, C, truth = _glared(4.0, 400.0)
    fit = fit_photometric(grey, C, K, D)
    err = float(np.hypot(*(np.asarray(fit.centre_px) - truth)))
    assert 0 < fit.saturated_frac < subpixel.MAX_SATURATED_FRAC
    monkeypatch.setattr(subpixel, "SATURATED_GREY", 256)  # nothing counts as saturated
    blind = fit_photometric(grey, C, K, D)
    err_blind = float(np.hypot(*(np.asarray(blind.centre_px) - truth)))
    assert err < 0.1 and err_blind > 2 * err


def test_a_mostly_saturated_edge_refuses_the_target() -> None:
    grey, C, _ = _glared(14.0, 600.0)
    with pytest.raises(LocaliseError, match="edge is saturated"):
        fit_photometric(grey, C, K, D)


def test_a_plate_clipped_all_round_still_fits() -> None:
    """A low sun saturating the plate around a target leaves the edge's dark half."""
    spec = replace(PLAIN, noise_grey=1.0, brightness_grey=90.0)  # plate ~295 → clipped
    grey = render_scene(INTR, PLATE, spec).image[:, :, 1].copy()
    C, _ = imaged_circle(K, T, PLATE.targets_m[0], PLATE.radius_m)
    truth = np.asarray(subpixel.Ellipse(C).centre)
    fit = fit_photometric(grey, C, K, D)
    assert float(np.hypot(*(np.asarray(fit.centre_px) - truth))) < 0.1
