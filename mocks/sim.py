"""Start the protocol emulators a ``[sim]`` config asks for, in-process, before any device opens.

The daemon calls :func:`start_emulators` right after it builds the :class:`World`; it gets
back the running emulators and the endpoint of each (``{"sim:arm_bus": "/dev/pts/7"}``), which
:func:`resolve_endpoints` puts into the device settings that name them.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel

from rigd.errors import ConfigError
from rigd.mocks.emulators import (
    CanopenEmulatorConfig,
    DynamixelEmulatorSpec,
    ModbusEmulatorConfig,
)
from rigd.mocks.world import World


@dataclass
class Emulators:
    """The running emulators and their endpoints by ``sim:`` name."""

    endpoints: dict[str, Any] = field(default_factory=dict)
    handles: list[Any] = field(default_factory=list)

    async def stop(self) -> None:
        """Stop every emulator, last started first."""
        for h in reversed(self.handles):
            result = h.stop()
            if asyncio.iscoroutine(result):
                await result
        self.handles.clear()


async def start_emulators(world: World, sim: Any) -> Emulators:
    """Start every emulator of ``sim.emulators`` (a SimSettings); returns them."""
    emus = Emulators()
    try:
        for name, spec in sim.emulators.items():
            if isinstance(spec, DynamixelEmulatorSpec):
                from rigd.mocks.dynamixel_emu import DynamixelEmulator

                chain = [(s.id, s.model, s.binding()) for s in spec.servos]
                emu = DynamixelEmulator.from_world(world, chain, wire_baud=spec.wire_baud)
                emu.start()
                emus.handles.append(emu)
                emus.endpoints[f"sim:{name}"] = emu.port_path
            elif isinstance(spec, ModbusEmulatorConfig):
                from rigd.mocks.modbus_emu import start_modbus_emulator

                mb = await start_modbus_emulator(world, spec.spec())
                emus.handles.append(mb)
                ep = mb.endpoint
                emus.endpoints[f"sim:{name}"] = (ep["serial_port"] if ep["transport"] == "rtu"
                                                 else f"{ep['host']}:{ep['port']}")
            elif isinstance(spec, CanopenEmulatorConfig):
                from rigd.mocks.canopen_emu import start_canopen_emulator

                co = await start_canopen_emulator(world, spec.spec())
                emus.handles.append(co)
                emus.endpoints[f"sim:{name}"] = co.endpoint["channel"]
    except BaseException:
        await emus.stop()
        raise
    return emus


def resolve_endpoints(section: str, settings: BaseModel, endpoints: dict[str, Any]
                      ) -> BaseModel:
    """``settings`` with every ``"sim:NAME"`` value replaced by that emulator's endpoint.

    Raises ConfigError naming the key when a ``sim:`` name has no emulator."""
    update = {}
    for key, value in settings:
        if isinstance(value, str) and value.startswith("sim:"):
            if value not in endpoints:
                raise ConfigError(f"[{section}] {key}: no emulator {value!r} in [sim.emulators] "
                                  f"(have: {', '.join(sorted(endpoints)) or 'none'})")
            update[key] = endpoints[value]
    return settings.model_copy(update=update) if update else settings


def with_mock_devices(data: dict[str, Any]) -> dict[str, Any]:
    """A copy of a sim config (either profile) whose devices are all in-process mocks (no
    emulators).

    The arm keeps its joints, limits and speeds and starts at the profile's home joints
    (``[plan]`` or ``[ugv] home_joints_rad``); the base keeps its limits; the platform keeps
    its travel. For tests and benches of the cycle itself, where the drivers are not under
    test."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    arm = data["arm"]
    home = (data.get("plan") or data.get("ugv") or {})["home_joints_rad"]
    out["arm"] = {"driver": "mock", "timeout_s": arm.get("timeout_s", 0.5), "estop_category": 2,
                  "joints": arm["joints"], "home_rad": home,
                  "lower_rad": arm["lower_rad"], "upper_rad": arm["upper_rad"],
                  "max_velocity_rad_s": arm["max_velocity_rad_s"]}
    out["sim"] = {**data["sim"], "emulators": {}}
    if "gripper" in data:
        out["gripper"] = {"driver": "mock", "estop_category": 2, "open_m": 0.06,
                          "closed_m": 0.02, "speed_m_s": 0.5}
    if "base" in data:
        base = data["base"]
        out["base"] = {"driver": "mock", "estop_category": base.get("estop_category", 1),
                       "timeout_s": base.get("timeout_s", 0.5),
                       "max_v_m_s": base.get("max_v_m_s", 0.2),
                       "max_omega_rad_s": base.get("max_omega_rad_s", 1.0)}
    if "servo_drives" in data:
        feed = {"driver": "mock", "estop_category": 1}
        out["servo_drives"] = {name: {**feed, "lower_m": t.get("lower_m", 0.0),
                                      "upper_m": t.get("upper_m", 0.2),
                                      "max_speed_m_s": t.get("max_speed_m_s", 0.3)}
                               for name, t in data["servo_drives"].items()}
    if "linear_axis" in data:
        lin = data["linear_axis"]
        out["linear_axis"] = {"driver": "mock", "estop_category": 1,
                              "lower_m": lin.get("lower_m", 0.0),
                              "upper_m": lin.get("upper_m", 0.05),
                              "max_speed_m_s": lin.get("max_speed_m_s", 0.05)}
    if "displacement" in data:
        disp = data["displacement"]
        out["displacement"] = {"driver": "mock",
                               "range_min_m": disp.get("range_min_m", -0.005),
                               "range_max_m": disp.get("range_max_m", 0.2)}
    return out
