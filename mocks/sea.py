"""The ship's motion at its berth: six degrees of freedom, each a sum of sinusoids, plus a drift.

The ``[sim.motion]`` table (:class:`MotionSettings`) and the kinematics that turn it into the
plate's true pose and twist (:class:`ShipMotion`). Nothing here knows about devices.

Frames (docs/DESIGN.md "Frames"):

- ``ship``: fixed to the hull, origin at the **rotation centre** (where roll, pitch and yaw
  turn about), x forward along the quay (**surge**), y athwartships away from the quay
  (**sway**), z up (**heave**); **roll** about x, **pitch** about y, **yaw** about z, composed
  as URDF roll-pitch-yaw: ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``.
- ``ship0``: where ``ship`` is with every degree of freedom at zero (fixed ashore). Its axes
  in the camera frame are ``axes_rpy_rad`` (default ``(π/2, 0, 0)``: a camera ashore looking
  horizontally at the ship's side, so surge is camera +x, sway camera +z (the insertion
  direction) and heave camera −y); its origin is ``centre_from_plate_m`` (ship axes) from the
  plate's nominal origin (default 2 m inboard and 1.5 m below the plate).

At time ``t`` the hull is displaced by ``d(t)`` (surge, sway, heave; ship0 axes, plus
``drift_m_s · (t − t0)``) and turned by ``R(t)`` about the centre, so a point fixed to the hull
at ``p`` (camera, at rest) is at ``c + A·d + A·R·Aᵀ·(p − c)`` (``A`` the ship0 axes, ``c`` the
centre): a roll about a centre metres below the plate moves the plate sideways too.

Everything the alignment platform carries (servo drives, linear axis, displacement sensor,
socket, a released plug) moves with the hull; the camera and the arm are ashore.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field, field_validator, model_validator
from scipy.spatial.transform import Rotation

from rigd.settings import Settings

#: The six degrees of freedom, translations first (ship axes x, y, z), then rotations.
LINEAR_DOFS = ("surge", "sway", "heave")
ANGULAR_DOFS = ("roll", "pitch", "yaw")
DOFS = LINEAR_DOFS + ANGULAR_DOFS


class LinearWave(Settings):
    """One sinusoid of a translation: ``amplitude_m · sin(2π t / period_s + phase_rad)``."""

    amplitude_m: float = Field(ge=0, le=2.0)
    period_s: float = Field(gt=0, le=3600)
    #: Phase at the world's start (rad); unset: 0, or drawn when ``random_phases``.
    phase_rad: float | None = None


class AngularWave(Settings):
    """One sinusoid of a rotation: ``amplitude_rad · sin(2π t / period_s + phase_rad)``."""

    amplitude_rad: float = Field(ge=0, le=0.5)
    period_s: float = Field(gt=0, le=3600)
    phase_rad: float | None = None


_DEG = math.pi / 180

#: Named sea states (``[sim.motion] sea = "…"``). Each fills the degrees of freedom the table
#: does not give itself. ``moderate`` is the issue's target figure: heave ±50 mm at 8 s with
#: roll and pitch ±1°; ``rough`` is beyond what a station should follow.
SEA_STATES: dict[str, dict[str, Any]] = {
    "still": {},
    "calm": {
        "surge": [{"amplitude_m": 0.003, "period_s": 12.0}],
        "sway": [{"amplitude_m": 0.003, "period_s": 10.0}],
        "heave": [{"amplitude_m": 0.005, "period_s": 8.0}],
        "roll": [{"amplitude_rad": 0.1 * _DEG, "period_s": 9.0}],
        "pitch": [{"amplitude_rad": 0.05 * _DEG, "period_s": 7.0}],
        "random_phases": True,
    },
    "moderate": {
        "heave": [{"amplitude_m": 0.050, "period_s": 8.0}],
        "roll": [{"amplitude_rad": 1.0 * _DEG, "period_s": 10.0}],
        "pitch": [{"amplitude_rad": 1.0 * _DEG, "period_s": 6.0}],
        "random_phases": True,
    },
    "rough": {
        "surge": [{"amplitude_m": 0.050, "period_s": 14.0}],
        "sway": [{"amplitude_m": 0.050, "period_s": 11.0}],
        "heave": [{"amplitude_m": 0.070, "period_s": 7.0},
                  {"amplitude_m": 0.040, "period_s": 11.0}],
        "roll": [{"amplitude_rad": 2.0 * _DEG, "period_s": 9.0}],
        "pitch": [{"amplitude_rad": 2.0 * _DEG, "period_s": 6.0}],
        "yaw": [{"amplitude_rad": 0.5 * _DEG, "period_s": 15.0}],
        "random_phases": True,
    },
}


class MotionSettings(Settings):
    """The ``[sim.motion]`` table: how the ship moves at its berth (module docstring).

    Each degree of freedom takes one sinusoid table or a list of them
    (``heave = [{amplitude_m = 0.03, period_s = 8.0}, {amplitude_m = 0.01, period_s = 5.0}]``).
    """

    #: A named sea state (:data:`SEA_STATES`) for the degrees of freedom not given here.
    sea: str | None = None
    surge: tuple[LinearWave, ...] = ()
    sway: tuple[LinearWave, ...] = ()
    heave: tuple[LinearWave, ...] = ()
    roll: tuple[AngularWave, ...] = ()
    pitch: tuple[AngularWave, ...] = ()
    yaw: tuple[AngularWave, ...] = ()
    #: A slow drift of the hull (surge, sway, heave; m/s), e.g. settling as it is loaded.
    drift_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Draw the phase of every component that gives none (uniform in [0, 2π)), from ``seed``
    #: (default: the ``[sim]`` seed): an irregular sea that repeats run to run.
    random_phases: bool = False
    seed: int | None = None
    #: The rotation centre from the plate's nominal origin, in ship axes (m): inboard, below.
    centre_from_plate_m: tuple[float, float, float] = (0.0, 2.0, -1.5)
    #: The ship0 axes in the camera frame (URDF roll-pitch-yaw, rad).
    axes_rpy_rad: tuple[float, float, float] = (math.pi / 2, 0.0, 0.0)

    @model_validator(mode="before")
    @classmethod
    def _sea_state(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("sea") is None:
            return data
        name = data["sea"]
        if not isinstance(name, str) or name not in SEA_STATES:
            raise ValueError(f"sea: unknown sea state {name!r} (known: "
                             f"{', '.join(SEA_STATES)})")
        return {**SEA_STATES[name], **data}

    @field_validator(*DOFS, mode="before")
    @classmethod
    def _one_or_more(cls, value: Any) -> Any:
        return [value] if isinstance(value, dict) else value

    def components(self, dof: str) -> tuple[LinearWave | AngularWave, ...]:
        """The sinusoids of one degree of freedom."""
        out: tuple[LinearWave | AngularWave, ...] = getattr(self, dof)
        return out

    @property
    def still(self) -> bool:
        """Whether nothing moves (no component with an amplitude, no drift)."""
        return not any(_amplitude(w) > 0 for d in DOFS for w in self.components(d)) and \
            not any(self.drift_m_s)


def _amplitude(w: LinearWave | AngularWave) -> float:
    return w.amplitude_m if isinstance(w, LinearWave) else w.amplitude_rad


@dataclass(frozen=True)
class Wave:
    """One resolved sinusoid: amplitude (m or rad), angular frequency (rad/s), phase (rad)."""

    amplitude: float
    omega: float
    phase: float


class ShipMotion:
    """The hull's displacement and rotation as functions of time, and the pose and twist of
    any point fixed to it.

    ``T_camera_plate0`` is the plate at rest (4×4); ``t0`` the time every phase refers to
    (the world's start, CLOCK_MONOTONIC s); ``seed`` draws the random phases."""

    def __init__(self, settings: MotionSettings, T_camera_plate0: np.ndarray, t0: float,
                 seed: int = 0) -> None:
        self.settings = settings
        self.t0 = t0
        self.T_camera_plate0 = np.asarray(T_camera_plate0, dtype=float)
        rng = np.random.default_rng(settings.seed if settings.seed is not None else seed)
        self.waves: dict[str, list[Wave]] = {}
        for dof in DOFS:
            self.waves[dof] = []
            for w in settings.components(dof):
                phase = w.phase_rad
                if phase is None:
                    phase = float(rng.uniform(0.0, 2 * math.pi)) if settings.random_phases else 0.0
                self.waves[dof].append(Wave(_amplitude(w), 2 * math.pi / w.period_s, phase))
        #: ship0 axes in the camera frame, and the rotation centre (camera, m).
        self.A = Rotation.from_euler("xyz", settings.axes_rpy_rad).as_matrix()
        self.centre = self.T_camera_plate0[:3, 3] + self.A @ np.asarray(
            settings.centre_from_plate_m, dtype=float)
        self.drift = np.asarray(settings.drift_m_s, dtype=float)

    # -- per degree of freedom --------------------------------------------------------------
    def dof(self, name: str, t: float) -> tuple[float, float]:
        """Displacement (m or rad) and velocity (per s) of one degree of freedom at ``t``,
        the drift included."""
        tau = t - self.t0
        x = sum(w.amplitude * math.sin(w.omega * tau + w.phase) for w in self.waves[name])
        v = sum(w.amplitude * w.omega * math.cos(w.omega * tau + w.phase)
                for w in self.waves[name])
        if name in LINEAR_DOFS:
            k = LINEAR_DOFS.index(name)
            x += float(self.drift[k]) * tau
            v += float(self.drift[k])
        return float(x), float(v)

    def state(self, t: float) -> dict[str, tuple[float, float]]:
        """Every degree of freedom at ``t``: name → (displacement, velocity)."""
        return {d: self.dof(d, t) for d in DOFS}

    # -- the hull as a rigid body -----------------------------------------------------------
    def hull(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The hull's motion at ``t`` in the camera frame: rotation ``Rc`` (3×3) and
        translation ``pc`` (3,) with ``p(t) = Rc·p0 + pc`` for a hull point at ``p0`` at rest,
        the linear velocity of the centre (m/s) and the angular velocity (rad/s)."""
        s = self.state(t)
        (roll, droll), (pitch, dpitch), (yaw, dyaw) = s["roll"], s["pitch"], s["yaw"]
        d = np.array([s[k][0] for k in LINEAR_DOFS])
        dd = np.array([s[k][1] for k in LINEAR_DOFS])
        Rz = Rotation.from_euler("z", yaw).as_matrix()
        Ry = Rotation.from_euler("y", pitch).as_matrix()
        R = Rz @ Ry @ Rotation.from_euler("x", roll).as_matrix()
        # spatial angular velocity of Rz(ψ)·Ry(θ)·Rx(φ), in ship0 axes
        w0 = (dyaw * np.array([0.0, 0.0, 1.0]) + dpitch * (Rz @ np.array([0.0, 1.0, 0.0]))
              + droll * (Rz @ Ry @ np.array([1.0, 0.0, 0.0])))
        A = self.A
        Rc = A @ R @ A.T
        pc = self.centre + A @ d - Rc @ self.centre
        return Rc, pc, A @ dd, A @ w0

    def pose_of(self, T0: np.ndarray, t: float) -> np.ndarray:
        """Where a frame fixed to the hull, at ``T0`` (camera, 4×4) at rest, is at ``t``."""
        Rc, pc, _, _ = self.hull(t)
        T = np.eye(4)
        T[:3, :3] = Rc @ T0[:3, :3]
        T[:3, 3] = Rc @ T0[:3, 3] + pc
        return T

    def velocity_of(self, p0: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Linear (m/s) and angular (rad/s) velocity at ``t`` of a hull point at ``p0``
        (camera, at rest), both in the camera frame."""
        Rc, pc, v_centre, w = self.hull(t)
        p = Rc @ np.asarray(p0, dtype=float) + pc
        centre_now = Rc @ self.centre + pc
        return v_centre + np.cross(w, p - centre_now), w

    def plate_pose(self, t: float) -> np.ndarray:
        """True ``T_camera_plate`` (4×4) at ``t``."""
        return self.pose_of(self.T_camera_plate0, t)

    def plate_velocity(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The plate origin's linear (m/s) and the hull's angular (rad/s) velocity at ``t``,
        camera frame."""
        return self.velocity_of(self.T_camera_plate0[:3, 3], t)
