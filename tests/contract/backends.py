"""Backends the contract suites run against, one factory per (family, backend).

A factory is an async context manager yielding a :class:`Subject`: the opened device, the
simulated world it acts on, and ``silence()``, which makes the device stop answering (the
mock injects a timeout; an emulator backend stops replying on the wire). Driver backends add
their factories here as their emulators land.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

from rigd import devices as dev
from rigd.mocks import devices as mocks
from rigd.mocks.world import SimSettings, World

Factory = Callable[[], contextlib.AbstractAsyncContextManager["Subject"]]


@dataclass
class Subject:
    """A device under contract test."""

    device: Any
    world: World
    silence: Callable[[], None]


def _world() -> World:
    return World(SimSettings(heave_amplitude_m=0.0,
                             roll_amplitude_rad=0.0))


def _mock(family: str, settings: dict[str, Any], world: World | None = None) -> Factory:
    @contextlib.asynccontextmanager
    async def factory() -> AsyncIterator[Subject]:
        w = world or _world()
        cls = dev.backend_class(family, "mock")
        d = cls(family, cls.Settings.model_validate({"driver": "mock", **settings}), w)
        assert isinstance(d, mocks.MockDevice)
        async with d:
            try:
                yield Subject(d, w, lambda: d.inject("timeout"))
            finally:
                d.clear_injection()

    return factory


ARM_SETTINGS = {"joints": ["a", "b", "c"], "home_rad": [0.0, 0.0, 0.0],
                "lower_rad": [-1.0, -1.0, -1.0], "upper_rad": [1.0, 1.0, 1.0],
                "max_velocity_rad_s": [4.0, 4.0, 4.0], "timeout_s": 0.2}

BACKENDS: dict[str, dict[str, Factory]] = {
    "arm": {"mock": _mock("arm", ARM_SETTINGS)},
    "gripper": {"mock": _mock("gripper", {"timeout_s": 0.2})},
    "base": {"mock": _mock("base", {"timeout_s": 0.2})},
    "servo_drive": {"mock": _mock("servo_drive", {"lower_m": 0.0, "upper_m": 0.2,
                                                  "max_speed_m_s": 1.0, "timeout_s": 0.2})},
    "linear_axis": {"mock": _mock("linear_axis", {"lower_m": 0.0, "upper_m": 0.05,
                                                  "max_speed_m_s": 0.5, "timeout_s": 0.2})},
    "displacement": {"mock": _mock("displacement", {"timeout_s": 0.2, "noise_m": 0.0})},
    "charger": {"mock": _mock("charger", {"timeout_s": 0.2})},
    "camera": {"mock": _mock("camera", {"timeout_s": 0.2, "fps": 60.0})},
}
