"""The simulated ship moves in six degrees of freedom (issue 15 item 1): the motion model, its
frames, and what it means for the gap, the released plug and the grip."""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from rigd import config as cfgmod
from rigd.errors import ConfigError
from rigd.kinematics import solve_ik
from rigd.mocks.sea import SEA_STATES, MotionSettings
from rigd.mocks.world import SimSettings, World


class Clock:
    """A clock the test moves by hand (s)."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def world(motion: dict[str, Any] | None = None, clock: Clock | None = None,
          **sim: Any) -> World:
    return World(SimSettings(motion=motion or {}, **sim), clock=clock or Clock())


def rotvec_between(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_matrix(B[:3, :3] @ A[:3, :3].T).as_rotvec())


# -- the motion model ----------------------------------------------------------------------
def test_components_of_a_degree_of_freedom_add_up() -> None:
    clk = Clock()
    w = world({"heave": [{"amplitude_m": 0.03, "period_s": 8.0},
                         {"amplitude_m": 0.01, "period_s": 5.0, "phase_rad": 0.7}]}, clk)
    for dt in (0.0, 1.3, 2.0, 6.1):
        clk.t = w.t_start + dt
        want = 0.03 * math.sin(2 * math.pi * dt / 8.0) + \
            0.01 * math.sin(2 * math.pi * dt / 5.0 + 0.7)
        dwant = 0.03 * 2 * math.pi / 8.0 * math.cos(2 * math.pi * dt / 8.0) + \
            0.01 * 2 * math.pi / 5.0 * math.cos(2 * math.pi * dt / 5.0 + 0.7)
        x, v = w.motion.dof("heave", clk.t)
        assert x == pytest.approx(want, abs=1e-12) and v == pytest.approx(dwant, abs=1e-12)
        # heave is the ship's up: camera −y for a camera ashore looking at the ship's side
        T = w.plate_pose()
        assert T[:3, 3] == pytest.approx([0.0, -want, 1.0], abs=1e-12)
        assert np.allclose(T[:3, :3], np.eye(3))
        assert w.motion_truth()["ship"]["heave"] == pytest.approx([want, dwant], abs=1e-12)


def test_a_drift_moves_the_ship_steadily() -> None:
    clk = Clock()
    w = world({"drift_m_s": [0.0, 0.001, -0.002]}, clk)
    clk.t = w.t_start + 10.0
    # sway is along camera +z (away from the quay), heave along camera −y
    assert w.plate_pose()[:3, 3] == pytest.approx([0.0, 0.020, 1.010], abs=1e-12)
    v, omega = w.plate_velocity()
    assert v == pytest.approx([0.0, 0.002, 0.001], abs=1e-12)
    assert omega == pytest.approx([0.0, 0.0, 0.0])


def test_random_phases_come_from_the_seed_and_given_phases_stay() -> None:
    motion = {"random_phases": True, "heave": [{"amplitude_m": 0.01, "period_s": 8.0}],
              "roll": [{"amplitude_rad": 0.01, "period_s": 9.0, "phase_rad": 0.25}]}
    a, b = world(motion, seed=5), world(motion, seed=5)
    c = world({**motion, "seed": 6}, seed=5)
    phase = a.motion.waves["heave"][0].phase
    assert phase == b.motion.waves["heave"][0].phase
    assert phase != c.motion.waves["heave"][0].phase
    assert 0.0 <= phase < 2 * math.pi and phase != 0.0
    assert a.motion.waves["roll"][0].phase == c.motion.waves["roll"][0].phase == 0.25
    still = world({"heave": [{"amplitude_m": 0.01, "period_s": 8.0}]}, seed=5)
    assert still.motion.waves["heave"][0].phase == 0.0  # no random_phases: phase 0


def test_a_roll_about_a_centre_below_the_plate_moves_the_plate_sideways() -> None:
    """Roll θ about the ship's x through a centre 2 m inboard and 1.5 m below the plate, by
    hand: the plate is at (y, z) = (−2, 1.5) from the centre (ship axes); after Rx(θ) it is at
    (−2 cos θ − 1.5 sin θ, −2 sin θ + 1.5 cos θ)."""
    clk = Clock()
    th = 0.02
    w = world({"roll": [{"amplitude_rad": th, "period_s": 10.0, "phase_rad": math.pi / 2}],
               "centre_from_plate_m": [0.0, 2.0, -1.5]}, clk)
    clk.t = w.t_start  # phase π/2: the roll is at its amplitude
    y = -2 * math.cos(th) - 1.5 * math.sin(th)
    z = -2 * math.sin(th) + 1.5 * math.cos(th)
    dy_ship, dz_ship = y + 2.0, z - 1.5  # the plate's displacement, ship axes
    T = w.plate_pose()
    # ship y is camera +z, ship z is camera −y
    assert T[:3, 3] == pytest.approx([0.0, -dz_ship, 1.0 + dy_ship], abs=1e-12)
    assert abs(dy_ship) > 0.02  # 2 cm sideways from 1.1° of roll: not a pure rotation
    c, s = math.cos(th), math.sin(th)
    assert np.allclose(T[:3, :3], [[1, 0, 0], [0, c, -s], [0, s, c]], atol=1e-12)


def test_velocities_are_the_derivatives_of_the_poses() -> None:
    clk = Clock()
    w = world({"sea": "rough", "drift_m_s": [0.001, 0.0, 0.002],
               "axes_rpy_rad": [1.4, 0.1, -0.2]}, clk, seed=3)
    h = 1e-5
    for dt in (0.7, 3.1, 8.4):
        t = w.t_start + dt
        Ta, Tb = w.plate_pose(t - h), w.plate_pose(t + h)
        v, omega = w.plate_velocity(t)
        assert v == pytest.approx((Tb[:3, 3] - Ta[:3, 3]) / (2 * h), abs=1e-7)
        assert omega == pytest.approx(rotvec_between(Ta, Tb) / (2 * h), abs=1e-7)
        for dof in ("surge", "pitch", "yaw"):
            xa, xb = w.motion.dof(dof, t - h)[0], w.motion.dof(dof, t + h)[0]
            assert w.motion.dof(dof, t)[1] == pytest.approx((xb - xa) / (2 * h), abs=1e-7)


def test_sea_states_fill_what_the_table_does_not_give() -> None:
    m = MotionSettings.model_validate({"sea": "moderate",
                                       "heave": {"amplitude_m": 0.01, "period_s": 5.0}})
    assert [h.amplitude_m for h in m.heave] == [0.01]  # given here: kept
    assert m.roll[0].amplitude_rad == pytest.approx(math.radians(1.0))  # from the sea state
    assert m.random_phases
    assert MotionSettings.model_validate({"sea": "still"}).still
    assert not MotionSettings.model_validate({"sea": "calm"}).still
    with pytest.raises(ValidationError, match=r"unknown sea state 'stormy'.*moderate"):
        MotionSettings.model_validate({"sea": "stormy"})
    with pytest.raises(ValidationError, match="amplitude_rad"):  # a translation takes metres
        MotionSettings.model_validate({"heave": {"amplitude_rad": 0.01, "period_s": 5.0}})
    assert set(SEA_STATES) >= {"still", "calm", "moderate", "rough"}


# -- the old keys --------------------------------------------------------------------------
def test_the_old_heave_and_roll_keys_are_read_as_motion_components() -> None:
    s = SimSettings(heave_amplitude_m=0.01, heave_period_s=6.0, roll_amplitude_rad=0.003)
    assert [(h.amplitude_m, h.period_s) for h in s.motion.heave] == [(0.01, 6.0)]
    assert [(r.amplitude_rad, r.period_s) for r in s.motion.roll] == [(0.003, 11.0)]
    assert SimSettings(heave_period_s=5.0).motion.heave[0].amplitude_m == 0.002
    with pytest.raises(ValidationError, match=r"heave_amplitude_m/heave_period_s and "
                       r"\[sim.motion\] heave both give"):
        SimSettings(heave_amplitude_m=0.01, motion={"heave": {"amplitude_m": 0.01,
                                                              "period_s": 8.0}})
    given = SimSettings(motion=MotionSettings(pitch={"amplitude_rad": 0.01, "period_s": 7.0}),
                        heave_amplitude_m=0.01)
    assert given.motion.pitch[0].amplitude_rad == 0.01 and given.motion.heave[0].period_s == 8.0
    with pytest.raises(ValidationError, match="roll_period_s: expected a number"):
        SimSettings(roll_period_s="11")


def test_a_config_with_old_and_new_keys_of_one_dof_names_both() -> None:
    data = tomllib.loads(cfgmod.embedded_path("sim.toml").read_text())
    data["sim"]["heave_amplitude_m"] = 0.02  # sim.toml gives [sim.motion] heave already
    with pytest.raises(ConfigError, match=r"\[sim\].*heave_amplitude_m.*\[sim.motion\] heave"):
        cfgmod.parse(data, "old-and-new.toml")
    del data["sim"]["motion"]["heave"]
    cfg = cfgmod.parse(data, "old-keys.toml")
    assert cfg.sim is not None and cfg.sim.motion.heave[0].amplitude_m == 0.02


# -- what is on the ship ------------------------------------------------------------------
def test_the_gap_is_ship_internal_heave_does_not_change_it() -> None:
    clk = Clock()
    w = world({"sea": "rough"}, clk)
    w.linear_axis.set_position(0.03)
    gaps = set()
    for dt in np.linspace(0.0, 12.0, 25):
        clk.t = w.t_start + float(dt)
        gaps.add(round(w.gap(), 12))
    assert gaps == {round(w.settings.socket_distance_m - 0.03, 12)}
    assert abs(w.motion.dof("heave", clk.t)[0]) > 0  # the ship did move meanwhile


# -- release and grip on a moving ship ------------------------------------------------------
def armed_world(clk: Clock, motion: dict[str, Any], **sim: Any) -> World:
    """The sim.toml world (true arm and hand–eye), its arm's joints created."""
    data = tomllib.loads(cfgmod.embedded_path("sim.toml").read_text())["sim"]
    data.pop("emulators", None)
    data["motion"] = motion
    data.update(sim)
    w = World(SimSettings.model_validate(data), clock=clk,
              config_path=str(cfgmod.embedded_path("sim.toml")))
    model = w.arm_model
    home = [-1.9507, 0.478, -2.4461, -1.1736, 0.3799, 0.0]
    w.add_joints([j.name for j in model.joints], home, [-6.3] * 6, [6.3] * 6)
    return w


def put_tool_at_seat(w: World, t: float, offset_m: tuple[float, float, float] = (0, 0, 0)
                     ) -> None:
    """Set the arm's joints so the plug tip is at the seat as it is at ``t`` (plus an
    offset in the camera frame)."""
    T = w.seat_pose(t).copy()
    T[:3, 3] += offset_m
    T_base = w.T_arm_base_camera @ T
    q_now = [w.joints[j.name].position() for j in w.arm_model.joints]
    res = solve_ik(w.arm_model, T_base, q_now)
    assert res.success, res
    for j, q in zip(w.arm_model.joints, res.q, strict=True):
        w.joints[j.name].set_position(float(q))


SLOW_HEAVE = {"heave": {"amplitude_m": 0.05, "period_s": 8.0}}


def test_a_released_plug_rides_with_the_ship() -> None:
    clk = Clock()
    w = armed_world(clk, SLOW_HEAVE)
    clk.t = w.t_start + 2.0  # the heave at its crest: the seat at rest for an instant
    put_tool_at_seat(w, clk.t)
    w.gripper_release()
    assert w.plug == World.PLUG_PLATFORM
    rel = w.last_release
    assert rel is not None and rel.seated and rel.t == clk.t and rel.reason == ""
    assert rel.error_m is not None and rel.error_m < 1e-6
    assert rel.speed_m_s is not None and rel.speed_m_s < 1e-3
    at_release = w.plug_pose()
    clk.t += 2.0  # a quarter period on: the ship went down 50 mm, the arm stayed
    later = w.plug_pose()
    assert at_release is not None and later is not None
    assert np.allclose(later, w.seat_pose())
    assert later[:3, 3] - at_release[:3, 3] == pytest.approx([0.0, 0.05, 0.0], abs=1e-9)
    err = w.placement_error()
    assert err is not None and err[0] == pytest.approx(0.05, abs=1e-6)  # the tool stayed ashore


def test_a_release_where_the_seat_was_drops_the_plug() -> None:
    clk = Clock()
    w = armed_world(clk, SLOW_HEAVE)
    clk.t = w.t_start + 2.0
    put_tool_at_seat(w, clk.t)
    clk.t += 1.0  # the arm waited a second: the seat moved on ~15 mm
    w.gripper_release()
    assert w.plug == World.PLUG_DROPPED
    rel = w.last_release
    assert rel is not None and not rel.seated and "from the seat" in rel.reason
    assert rel.error_m is not None and rel.error_m > w.settings.place_tolerance_m


def test_a_release_at_the_seat_moving_past_it_drops_the_plug() -> None:
    """At the mid-heave the tool is exactly at the seat, but the seat passes it at 39 mm/s."""
    clk = Clock()
    w = armed_world(clk, SLOW_HEAVE)
    clk.t = w.t_start + 4.0  # mid-heave, going down fastest: 0.05 · 2π/8 = 39 mm/s
    put_tool_at_seat(w, clk.t)
    w.gripper_release()
    rel = w.last_release
    assert rel is not None and rel.error_m is not None and rel.error_m < 1e-6
    assert rel.speed_m_s == pytest.approx(0.05 * 2 * math.pi / 8.0, rel=1e-3)
    assert w.plug == World.PLUG_DROPPED and not rel.seated
    assert "relative to the seat" in rel.reason
    # the same instant with a looser tolerance: it lands
    clk2 = Clock()
    w2 = armed_world(clk2, SLOW_HEAVE, release_speed_tolerance_m_s=0.05)
    clk2.t = w2.t_start + 4.0
    put_tool_at_seat(w2, clk2.t)
    w2.gripper_release()
    assert w2.plug == World.PLUG_PLATFORM


def test_the_grip_takes_the_plug_only_at_the_moving_seat() -> None:
    clk = Clock()
    w = armed_world(clk, SLOW_HEAVE)
    clk.t = w.t_start + 2.0
    put_tool_at_seat(w, clk.t)
    w.gripper_release()
    assert w.plug == World.PLUG_PLATFORM
    clk.t = w.t_start + 6.0  # the trough: the seat 100 mm below where the plug was left
    assert not w.gripper_grip()  # closing where the plug was left: nothing there
    assert w.plug == World.PLUG_PLATFORM
    put_tool_at_seat(w, clk.t)  # the arm followed the seat down
    assert w.gripper_grip()
    assert w.plug == World.PLUG_GRIPPER


# -- the mocks that read the moving world ---------------------------------------------------
async def test_a_frame_shows_the_plate_where_it_was_at_the_frames_time() -> None:
    """The mock camera's truth (and so the truth localiser's pose) is the plate at the frame's
    own time stamp: on a ship moving ~0.1 m/s, a pose taken at any other instant is off."""
    from rigd.mocks.devices import (
        MockCamera,
        MockCameraSettings,
        TruthLocaliser,
        TruthLocaliserSettings,
    )

    w = World(SimSettings(motion={"sea": "rough"}, localiser_noise_m=0.0,
                          localiser_noise_rad=0.0))
    cam = MockCamera("camera", MockCameraSettings(driver="mock", render=False, fps=60), w)
    loc = TruthLocaliser("localiser", TruthLocaliserSettings(driver="mock"), w)
    async with cam, loc:
        for _ in range(3):
            frame = await cam.capture()
            est = await loc.localise(frame, cam.intrinsics())
            assert est.t == frame.t
            assert np.allclose(frame.meta["T_camera_plate"], w.plate_pose(frame.t), atol=1e-12)
            assert np.allclose(est.T_camera_plate, w.plate_pose(frame.t), atol=1e-12)
            assert not np.allclose(w.plate_pose(frame.t + 0.01), w.plate_pose(frame.t),
                                   atol=1e-4)
