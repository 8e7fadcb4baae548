"""Tracking: the windowed fine stage (``Pipeline.track``/``follow``, ``Localiser.track``)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from rigd import devices as dev
from rigd.calibration.camera import SIM_CAMERA_FILE, load_camera_info
from rigd.calibration.plate import SIM_PLATE_FILE, load_plate
from rigd.errors import LocaliseError
from rigd.mocks.devices import TruthLocaliser, TruthLocaliserSettings
from rigd.mocks.render import SceneSpec, plate_pose, render_scene
from rigd.mocks.world import World
from rigd.vision.localiser import MonoLocaliser, MonoLocaliserSettings, Pipeline
from rigd.vision.subpixel import (
    fit_photometric,
    fit_photometric_many,
    undistort_pixels,
    undistort_px,
)

INTR = load_camera_info(SIM_CAMERA_FILE)
PLATE = load_plate(SIM_PLATE_FILE)
K = np.asarray(INTR.K, np.float64)
D = np.asarray(INTR.D, np.float64)


def moving(k: int) -> np.ndarray:
    """Frame ``k`` (30 frames/s) of a plate heaving ±30 mm over 6 s and rolling ±1°."""
    t = k / 30
    return plate_pose(0.8 + 0.01 * math.sin(t), math.radians(30) + math.radians(1) * math.sin(t),
                      0.2, 0.6, (60.0, -20.0 + 30.0 * math.sin(2 * math.pi * t / 6)))


FRAMES = [render_scene(INTR, PLATE, SceneSpec(T_camera_plate=moving(k), seed=k)).image
          for k in (0, 4, 8)]


def pose_gap(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    dR = A[:3, :3].T @ B[:3, :3]
    return (float(np.linalg.norm(A[:3, 3] - B[:3, 3])),
            math.acos(float(np.clip((np.trace(dR) - 1) / 2, -1, 1))))


def test_windowed_equals_full_pipeline_on_rendered_frames() -> None:
    pipe = Pipeline(PLATE)
    prior = pipe.run(FRAMES[0], INTR).T_camera_plate
    for image in FRAMES[1:]:
        full = pipe.run(image, INTR)
        win = pipe.track(image, INTR, prior, 12.0)
        assert win.path == "windowed" and full.path == "full"
        dt, dr = pose_gap(win.T_camera_plate, full.T_camera_plate)
        assert dt < 5e-5 and dr < math.radians(0.02)
        np.testing.assert_allclose(win.centres_px, full.centres_px, atol=0.05)
        prior = win.T_camera_plate


def test_lost_target_falls_back_to_full_pipeline() -> None:
    pipe = Pipeline(PLATE)
    full = pipe.run(FRAMES[1], INTR)
    far = full.T_camera_plate.copy()
    far[:3, 3] += [0.05, 0.0, 0.0]  # 50 mm off: every window misses its target
    with pytest.raises(LocaliseError, match="target 0"):
        pipe.track(FRAMES[1], INTR, far, 12.0)
    res = pipe.follow(FRAMES[1], INTR, far, 12.0)
    assert res.path == "fallback" and "target 0" in res.fallback_reason
    np.testing.assert_allclose(res.T_camera_plate, full.T_camera_plate, atol=1e-9)
    assert pipe.follow(FRAMES[1], INTR, None, 12.0).path == "full"


def test_plate_gone_names_both_failures() -> None:
    pipe = Pipeline(PLATE)
    prior = pipe.run(FRAMES[1], INTR).T_camera_plate
    blank = np.full((INTR.height, INTR.width, 3), 160, np.uint8)
    with pytest.raises(LocaliseError, match=r"saw 0 of 4 targets \(and the windowed pass: "
                                            "target 0: no blob"):
        pipe.follow(blank, INTR, prior, 12.0)


def test_window_that_leaves_the_image_falls_back() -> None:
    pipe = Pipeline(PLATE)
    prior = pipe.run(FRAMES[1], INTR).T_camera_plate.copy()
    prior[:3, 3] = [0.9, 0.0, 1.0]  # far off to the right: outside the image
    res = pipe.follow(FRAMES[1], INTR, prior, 12.0)
    assert res.path == "fallback" and "leaves the image" in res.fallback_reason


def test_photometric_many_equals_one_by_one() -> None:
    pipe = Pipeline(PLATE)
    res = pipe.run(FRAMES[0], INTR)
    grey = FRAMES[0][:, :, 1].copy()
    conics = [f.ellipse.C for f in res.fits]
    many = fit_photometric_many(grey, conics, K, D)
    for m, C in zip(many, conics, strict=True):
        one = fit_photometric(grey, C, K, D)
        assert m.centre_px == pytest.approx(one.centre_px, abs=1e-9)
        assert m.blur_px == pytest.approx(one.blur_px, abs=1e-9)
    with pytest.raises(LocaliseError, match="target 1: target is at the image border"):
        bad = np.array([[1.0, 0, -5000], [0, 1.0, -5000], [-5000, -5000, 5e7 - 100]])
        fit_photometric_many(grey, [conics[0], bad], K, D)


def test_undistortion_map_equals_iterated_undistortion() -> None:
    rng = np.random.default_rng(3)
    pix = np.stack([rng.integers(0, INTR.width, 500), rng.integers(0, INTR.height, 500)], 1)
    got = undistort_pixels(pix, K, D, (INTR.height, INTR.width))
    np.testing.assert_allclose(got, undistort_px(pix.astype(np.float64), K, D), atol=1e-9)


async def test_mono_backend_tracks_and_says_which_path_ran() -> None:
    s = MonoLocaliserSettings(driver="mono", plate_file=str(SIM_PLATE_FILE), timeout_s=10)
    async with MonoLocaliser("localiser", s) as loc:
        f0 = dev.Frame(t=time.monotonic(), seq=1, color=FRAMES[0])
        first = await loc.track(f0, INTR, None)
        assert first.path == "full" and first.frame_seq == 1
        f1 = dev.Frame(t=time.monotonic(), seq=2, color=FRAMES[1])
        nxt = await loc.track(f1, INTR, first)
        assert nxt.path == "windowed" and nxt.frame_seq == 2 and nxt.t == f1.t
        full = await loc.localise(f1, INTR)
        assert pose_gap(nxt.T_camera_plate, full.T_camera_plate)[0] < 5e-5
        # a prior so uncertain that its windows leave the image: the full pipeline runs
        vague = dev.PoseEstimate(t=f0.t, T_camera_plate=first.T_camera_plate, sigma_t_m=0.2)
        assert (await loc.track(f1, INTR, vague)).path == "fallback"


class _OnlyLocalise(dev.Localiser):
    async def open(self) -> None: ...
    async def close(self) -> None: ...
    async def detect(self, frame: dev.Frame, intrinsics: dev.CameraIntrinsics) -> int:
        return 4
    async def localise(self, frame: dev.Frame, intrinsics: dev.CameraIntrinsics
                       ) -> dev.PoseEstimate:
        return dev.PoseEstimate(t=frame.t, frame_seq=frame.seq)


async def test_abc_default_track_localises() -> None:
    loc = _OnlyLocalise("loc", dev.DeviceSettings(driver="x"))
    est = await loc.track(dev.Frame(t=1.0, seq=3), INTR, dev.PoseEstimate(t=0.5))
    assert est.frame_seq == 3 and est.path == "full"


async def test_truth_localiser_tracks() -> None:
    world = World()
    loc = TruthLocaliser("localiser", TruthLocaliserSettings(driver="mock"), world)
    await loc.open()
    T = plate_pose(0.9, 0.2)
    frame = dev.Frame(t=time.monotonic(), seq=4, meta={"T_camera_plate": T})
    assert (await loc.track(frame, INTR, None)).path == "full"
    near = dev.PoseEstimate(t=0.0, T_camera_plate=T)
    assert (await loc.track(frame, INTR, near)).path == "windowed"
    off = T.copy()
    off[:3, 3] += [0.05, 0.0, 0.0]
    est = await loc.track(frame, INTR, dev.PoseEstimate(t=0.0, T_camera_plate=off))
    assert est.path == "fallback" and "moved" in est.fallback_reason
    assert loc.calls.count("localise") == 3
