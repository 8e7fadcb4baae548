"""Daemon configuration: TOML → validated settings.

One table per device, each naming its backend with ``driver = "..."``; the backend's own
pydantic model validates the rest of the table, so a wrong type, a missing key, an unknown key
or an out-of-range value is a :class:`~rigd.errors.ConfigError` naming the file, the key and
what was expected — before any device is touched. Units sit in the key names (``speed_m_s``,
``timeout_s``).

Device tables: ``[arm]``, ``[gripper]``, ``[base]``, ``[camera]``, ``[localiser]``,
``[linear_axis]``, ``[displacement]``, ``[charger]`` and any number of
``[servo_drives.NAME]``. Other tables: ``[daemon]``, ``[server]``, ``[cycle]``, ``[plan]``,
``[platform]`` and ``[sim]`` (the simulated world; present only in simulation configs).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError, field_validator

from rigd import devices as dev
from rigd.errors import BackendUnavailable, ConfigError
from rigd.mocks.world import SimSettings
from rigd.settings import Settings, read_text

#: States whose duration the cycle bounds; the keys of ``[cycle.timeouts_s]`` (ship profile,
#: then the ugv profile's own).
CYCLE_STATES = (
    "ACQUIRE", "LOCALISE", "PLAN", "APPROACH", "PLACE", "RELEASE", "RETRACT", "INSERT",
    "CHARGING", "WITHDRAW", "RETRIEVE", "STOW",
    "ALIGN_BASE", "DETECT", "POSE", "DOCK", "UNDOCK",
)

#: Top-level tables that hold exactly one device, and their device family.
SINGLE_DEVICES = {
    "arm": "arm",
    "gripper": "gripper",
    "base": "base",
    "camera": "camera",
    "localiser": "localiser",
    "linear_axis": "linear_axis",
    "displacement": "displacement",
    "charger": "charger",
}
#: Tables of named devices (``[servo_drives.feed]``) and their family.
MULTI_DEVICES = {"servo_drives": "servo_drive"}


class _Model(Settings):
    """A config table (no unknown keys, no lax coercion)."""


class DaemonSettings(_Model):
    """``[daemon]``: where the daemon keeps its socket and journal, how often it checks."""

    socket_path: str = "/run/rigd/rigd.sock"
    #: Folder of the journal (``journal.sqlite3``).
    state_dir: str = "/var/lib/rigd"
    #: Octal mode of the socket file, as a string ("0660").
    socket_mode: str = "0660"
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    #: Period of the control loop that polls device health and pings the watchdog.
    control_period_s: float = Field(default=0.05, gt=0, le=1.0)
    #: Python's thread switch interval (sys.setswitchinterval): how long the event loop may
    #: hold the GIL while a driver thread's reply waits.
    gil_switch_interval_s: float = Field(default=0.0005, ge=0.0001, le=0.05)
    #: Bound on a whole shutdown (stop every device, close).
    shutdown_timeout_s: float = Field(default=5.0, gt=0, le=60)

    @field_validator("socket_mode")
    @classmethod
    def _octal(cls, v: str) -> str:
        try:
            mode = int(v, 8)
        except ValueError:
            raise ValueError("expected an octal mode such as \"0660\"") from None
        if not 0 <= mode <= 0o777:
            raise ValueError("expected a mode between 0000 and 0777")
        return v


class ServerSettings(_Model):
    """``[server]``: who may start cycles and reset latches (SO_PEERCRED), and client limits."""

    allow_uids: tuple[int, ...] = ()
    allow_gids: tuple[int, ...] = ()
    #: Also allow the uid the daemon runs as (simulation and private test daemons).
    allow_daemon_user: bool = False
    max_clients: int = Field(default=64, ge=1, le=4096)
    #: A connection beyond max_clients has this long to send its first line; only an
    #: ``estop`` is served then (so no number of idle connections can refuse an e-stop).
    overflow_line_timeout_s: float = Field(default=1.0, gt=0, le=30)
    #: A client whose unread replies exceed this is dropped.
    max_send_buffer_bytes: int = Field(default=1 << 20, ge=65536)


class CycleSettings(_Model):
    """``[cycle]``: the charge cycle's pace and bounds."""

    profile: Literal["ship", "ugv"] = "ship"
    #: Period at which states poll their devices.
    poll_period_s: float = Field(default=0.02, gt=0, le=1.0)
    #: LOCALISE: the pose must stay within these bounds over the window to count as steady.
    steady_window_s: float = Field(default=0.5, ge=0, le=30)
    steady_translation_m: float = Field(default=0.002, gt=0, le=0.1)
    steady_rotation_rad: float = Field(default=0.01, gt=0, le=0.5)
    #: LOCALISE: a jump larger than this between consecutive poses is a failure.
    max_jump_m: float = Field(default=0.02, gt=0, le=1)
    #: A frame older than this is a failure of the vision states.
    max_frame_age_s: float = Field(default=0.5, gt=0, le=10)
    #: Longest time per state; a state that overruns fails.
    timeouts_s: dict[str, float] = Field(default_factory=dict)

    @field_validator("timeouts_s")
    @classmethod
    def _states(cls, v: dict[str, float]) -> dict[str, float]:
        for key, value in v.items():
            if key not in CYCLE_STATES:
                raise ValueError(f"unknown state {key!r} "
                                 f"(expected one of {', '.join(CYCLE_STATES)})")
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"timeout of {key} must be a positive number of seconds")
        return v

    def timeout(self, state: str) -> float:
        """The bound on ``state`` in seconds (60 s unless configured)."""
        return self.timeouts_s.get(state, 60.0)


class PlanSettings(_Model):
    """``[plan]``: the arm model, the hand–eye, where the plug goes, and how the arm moves.

    PLAN turns the localised ``T_camera_plate`` into tool poses in the arm base frame
    (``T_arm_base_camera @ T_camera_plate @ T_plate_place``) and solves them by IK.
    """

    #: Arm chain (rigd.kinematics TOML), relative to the config file or shipped in rigd.configs.
    arm_file: str
    #: Hand–eye calibration (``T_arm_base_camera``), relative to the config file or shipped in
    #: rigd.calibration.
    hand_eye_file: str
    #: Where the arm is stowed with the plug (rad, one per joint).
    home_joints_rad: tuple[float, ...]
    #: The tool (plug tip) pose at the place point, in the plate frame (m, rad).
    place_xyz_m: tuple[float, float, float]
    place_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Pre-place: this far back along the approach axis from the place pose.
    preplace_distance_m: float = Field(default=0.08, gt=0, le=1.0)
    #: PLACE stops this far short, re-localises and corrects the last stretch.
    correction_distance_m: float = Field(default=0.015, ge=0, le=0.5)
    #: A correction larger than this is a failure (the plate jumped).
    max_correction_m: float = Field(default=0.02, gt=0, le=0.5)
    #: Fractions of the joints' velocity and acceleration limits used on moves.
    velocity_scale: float = Field(default=0.5, gt=0, le=1.0)
    acceleration_scale: float = Field(default=0.5, gt=0, le=1.0)
    #: Reachability: a joint nearer a limit than this, or manipulability below this fraction
    #: of the arm's typical one, makes a pose unstable (rejected).
    limit_margin_rad: float = Field(default=0.0873, ge=0, le=1.0)
    min_manipulability_ratio: float = Field(default=0.1, ge=0, le=1.0)
    #: A joint is "there" within this distance of its goal.
    joint_tolerance_rad: float = Field(default=0.005, gt=0, le=0.5)
    #: An IK answer further than this from where the arm is (any one joint, rad) is never moved
    #: to: PLAN and the move refuse it, naming the joint and the distance.
    max_joint_jump_rad: float = Field(default=2.0, gt=0, le=6.3)
    #: Among IK branches of one zone, the cost in rad of joint travel of a branch right at the
    #: limit margin (falling to 0 at twice the margin) and of one at a singularity (falling
    #: to 0 at the arm's typical manipulability).
    branch_limit_weight_rad: float = Field(default=0.2, ge=0, le=10.0)
    branch_manipulability_weight_rad: float = Field(default=0.2, ge=0, le=10.0)


class PlatformSettings(_Model):
    """``[platform]``: the alignment platform's INSERT/WITHDRAW parameters."""

    #: Servo drive positions (by drive name) for the connection position and for home.
    connect_positions_m: dict[str, float] = Field(default_factory=dict)
    home_positions_m: dict[str, float] = Field(default_factory=dict)
    drive_speed_m_s: float = Field(default=0.1, gt=0, le=5)
    axis_speed_m_s: float = Field(default=0.02, gt=0, le=5)
    axis_home_m: float = 0.0
    #: The linear axis never goes beyond this in INSERT.
    axis_limit_m: float = Field(default=0.05, gt=0, le=2)
    #: Displacement reading with the plug seated, and its tolerance.
    seated_m: float = 0.0
    seated_tolerance_m: float = Field(default=0.0005, gt=0, le=0.02)
    #: During CHARGING a reading further than this from the seated value is a fault.
    drift_limit_m: float = Field(default=0.004, gt=0, le=0.1)
    #: A reading that changes less than this while the axis moves this far is frozen.
    insert_steps: int = Field(default=5, ge=1, le=50)


@dataclass(frozen=True)
class DeviceSpec:
    """One configured device: its section name, family and validated backend settings."""

    name: str
    family: str
    settings: dev.DeviceSettings


@dataclass(frozen=True)
class Config:
    """The whole validated configuration."""

    path: str
    daemon: DaemonSettings
    server: ServerSettings
    cycle: CycleSettings
    plan: PlanSettings | None
    platform: PlatformSettings
    sim: SimSettings | None
    devices: dict[str, DeviceSpec]
    raw: dict[str, Any]
    #: ``[ugv]`` (rigd.ugv.UgvSettings) for the ugv profile, else None.
    ugv: Any = None
    #: ``[motion]`` (rigd.tracking.MotionSettings): the plate-motion estimator, tracking and
    #: operating envelope (defaults when the table is absent).
    motion: Any = None

    def with_overrides(self, socket_path: str | None = None,
                       state_dir: str | None = None) -> Config:
        """A copy with the command line's ``--socket`` and ``--state-dir`` applied."""
        update: dict[str, Any] = {}
        if socket_path:
            update["socket_path"] = socket_path
        if state_dir:
            update["state_dir"] = state_dir
        if not update:
            return self
        return dataclasses.replace(self, daemon=self.daemon.model_copy(update=update))


def _describe(err: dict[str, Any], model: type[BaseModel] | None = None) -> str:
    typ = err.get("type", "")
    msg = str(err.get("msg", "invalid"))
    if typ == "extra_forbidden":
        loc = err.get("loc", ())
        if model is not None and len(loc) == 1:
            return f"unknown key (keys: {', '.join(sorted(model.model_fields))})"
        return "unknown key"
    if typ == "missing":
        return "missing key"
    inp = err.get("input")
    shown = "" if isinstance(inp, dict) else f" (got {inp!r})"
    return f"{msg}{shown}"


def _validate(model: type[BaseModel], data: Any, path: str, section: str) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()))
            key = f"{section}.{loc}" if loc else section
            lines.append(f"{path}: [{section}] {key.removeprefix(section + '.')}: "
                         f"{_describe(dict(err), model)}")
        raise ConfigError("\n".join(lines)) from None


def _device(path: str, section: str, family: str, table: Any) -> DeviceSpec:
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [{section}] must be a table")
    driver = table.get("driver")
    if not isinstance(driver, str):
        raise ConfigError(f"{path}: [{section}] driver: missing key (expected a backend name "
                          "such as \"mock\")")
    try:
        cls = dev.backend_class(family, driver)
    except BackendUnavailable as exc:
        raise ConfigError(f"{path}: [{section}] driver: {exc}") from None
    settings = _validate(cls.Settings, table, path, section)
    return DeviceSpec(section, family, settings)


def parse(data: dict[str, Any], path: str = "<config>") -> Config:
    """Validate a decoded TOML document. Raises ConfigError naming the key."""
    known = {"daemon", "server", "cycle", "plan", "platform", "sim", "ugv", "motion",
             *SINGLE_DEVICES,
             *MULTI_DEVICES}
    for key in data:
        if key not in known:
            raise ConfigError(f"{path}: [{key}]: unknown table (expected one of "
                              f"{', '.join(sorted(known))})")
    devices: dict[str, DeviceSpec] = {}
    for section, family in SINGLE_DEVICES.items():
        if section in data:
            devices[section] = _device(path, section, family, data[section])
    for section, family in MULTI_DEVICES.items():
        group = data.get(section, {})
        if not isinstance(group, dict):
            raise ConfigError(f"{path}: [{section}] must be a table of named devices")
        for name, table in group.items():
            devices[f"{section}.{name}"] = _device(path, f"{section}.{name}", family, table)
    cfg = Config(
        path=path,
        daemon=_validate(DaemonSettings, data.get("daemon", {}), path, "daemon"),
        server=_validate(ServerSettings, data.get("server", {}), path, "server"),
        cycle=_validate(CycleSettings, data.get("cycle", {}), path, "cycle"),
        plan=_validate(PlanSettings, data["plan"], path, "plan") if "plan" in data else None,
        platform=_validate(PlatformSettings, data.get("platform", {}), path, "platform"),
        sim=_validate(SimSettings, data["sim"], path, "sim") if "sim" in data else None,
        devices=devices,
        raw=data,
        ugv=_ugv(data, path),
        motion=_motion(data, path),
    )
    _cross_check(cfg)
    return cfg


def _ugv(data: dict[str, Any], path: str) -> Any:
    """The ``[ugv]`` table, validated by the ugv profile's own settings model."""
    if "ugv" not in data:
        return None
    from rigd.ugv import UgvSettings

    return _validate(UgvSettings, data["ugv"], path, "ugv")


def _motion(data: dict[str, Any], path: str) -> Any:
    """The ``[motion]`` table, validated by the tracking module's own settings model."""
    from rigd.tracking import MotionSettings

    return _validate(MotionSettings, data.get("motion", {}), path, "motion")


def _cross_check(cfg: Config) -> None:
    path = cfg.path
    from rigd.cycle import load_profile

    try:
        profile = load_profile(cfg.cycle.profile)
    except ImportError as exc:
        raise ConfigError(f"{path}: [cycle] profile: {cfg.cycle.profile!r} is not "
                          f"available ({exc})") from None
    for name in profile.devices:
        if name not in cfg.devices:
            raise ConfigError(f"{path}: [{name}]: missing table (the {profile.name} profile "
                              "needs it)")
    if cfg.plan is None and profile.name == "ship":
        raise ConfigError(f"{path}: [plan]: missing table (the ship profile needs it)")
    if cfg.ugv is None and profile.name == "ugv":
        raise ConfigError(f"{path}: [ugv]: missing table (the ugv profile needs it)")
    drives = {n.split(".", 1)[1] for n in cfg.devices if n.startswith("servo_drives.")}
    for key in ("connect_positions_m", "home_positions_m"):
        names = set(getattr(cfg.platform, key))
        if names != drives:
            raise ConfigError(f"{path}: [platform] {key}: expected one value per servo drive "
                              f"({', '.join(sorted(drives)) or 'none configured'}), "
                              f"got {', '.join(sorted(names)) or 'none'}")
    if cfg.plan is not None and "arm" in cfg.devices:
        arm = cfg.devices["arm"].settings
        joints = tuple(getattr(arm, "joints", ()) or ())
        if joints and len(cfg.plan.home_joints_rad) != len(joints):
            raise ConfigError(f"{path}: [plan] home_joints_rad: expected {len(joints)} values, "
                              "one per arm joint")
    uses_mock = any(getattr(s.settings, "driver", "") == "mock" for s in cfg.devices.values())
    if uses_mock and cfg.sim is None:
        raise ConfigError(f"{path}: [sim]: missing table (driver = \"mock\" devices act on the "
                          "simulated world, which [sim] describes)")


def load(path: str | Path) -> Config:
    """Read and validate a config file. Raises ConfigError naming the file and key."""
    p = Path(path)
    text = read_text(p, "config")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse(data, str(p))


def embedded_path(name: str = "sim.toml") -> Path:
    """Path of a config file shipped inside the package (``rigd.configs``)."""
    res = importlib.resources.files("rigd.configs").joinpath(name)
    return Path(str(res))


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are valid TOML basic-string escapes
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ConfigError(f"cannot write {type(v).__name__} as TOML")


def dump_toml(data: dict[str, Any]) -> str:
    """Write a config document as TOML (tables as ``[a.b]`` headers, scalars and arrays
    inline); ``tomllib.loads(dump_toml(d)) == d``. Used by tools and tests that derive a config
    from another. Raises ConfigError for a value TOML cannot hold."""
    out: list[str] = []

    def table(prefix: list[str], tbl: dict[str, Any]) -> None:
        scalars = {k: v for k, v in tbl.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in tbl.items() if isinstance(v, dict)}
        if prefix and (scalars or not subs):
            out.append("[" + ".".join(_toml_key(p) for p in prefix) + "]")
        for k, v in scalars.items():
            out.append(f"{_toml_key(k)} = {_toml_value(v)}")
        if scalars:
            out.append("")
        for k, v in subs.items():
            table([*prefix, k], v)

    table([], data)
    return "\n".join(out) + "\n"
