"""Arm kinematics: a serial-chain model, FK, the geometric Jacobian, IK, reachability, trajectories.

The model is URDF-style. Joint *i* sits at ``origin_i`` (a fixed transform from the previous
link's frame, at zero joint position) and moves its child link about (revolute) or along
(prismatic) ``axis_i``, a unit vector in the joint frame::

    T_arm_base_link_i = T_arm_base_link_{i-1} @ origin_i @ motion(axis_i, q_i)
    T_arm_base_tool   = T_arm_base_link_n @ T_flange_tool

where ``T_flange_tool`` is the fixed tool offset (the plug tip). SI units throughout: joint
positions in rad (revolute) or m (prismatic), velocities per second, lengths in metres.

Inverse kinematics: a chain whose geometry is of a family :mod:`rigd.ik_closed` knows (UR type,
OMX type; or as the chain file's ``solver`` names it) is solved in closed form, every branch at
once, each checked by FK. Every other chain (and any task the closed form does not cover) gets
a projected Levenberg–Marquardt solver with error-scaled damping (Sugihara's adaptive damping,
which becomes a Gauss–Newton "polish" as the error vanishes), run from several seeds (the
current joints first). An arm with fewer than six joints is given a task it can control —
position plus approach direction (tool z axis) for four or five joints, position only below
that — and the result names what it leaves uncontrolled. :func:`solve_ik` returns the branch
nearest the current joints; :func:`classify_reachability` judges a pose on its best branch
(STABLE first), so a pose is refused only when no branch is usable.

Arm definitions come from a TOML-friendly table (:meth:`ArmModel.from_config`,
:func:`load_arm_file`) or from a URDF chain (:meth:`ArmModel.from_urdf`).
"""

from __future__ import annotations

import math
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigd import ik_closed
from rigd.errors import ConfigError
from rigd.geometry import (
    FloatArray,
    T_from_xyz_rpy,
    invert,
    rotation_angle,
    rotvec_between,
    skew,
    xyz_rpy_from_T,
)

__all__ = [
    "UNCONTROLLED",
    "ArmModel",
    "IKOptions",
    "IKResult",
    "Joint",
    "JointType",
    "Reachability",
    "ReachabilityMargins",
    "ReachabilityResult",
    "Task",
    "Trajectory",
    "UnreachableReason",
    "classify_reachability",
    "default_task",
    "ik_branches",
    "joint_distance",
    "load_arm_file",
    "manipulability",
    "plan_joint_move",
    "plan_trapezoid",
    "solve_ik",
    "tool_error",
    "typical_manipulability",
]

TWO_PI = 2.0 * math.pi
#: Values of ``[arm] solver`` in a chain file.
SOLVER_NAMES = ("auto", "numeric", *ik_closed.SOLVERS)


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


class JointType(StrEnum):
    """How a joint moves its child link."""

    REVOLUTE = "revolute"
    PRISMATIC = "prismatic"


@dataclass(frozen=True, eq=False)
class Joint:
    """One actuated joint of a serial chain.

    Attributes:
        name: joint name (unique in the chain).
        type: revolute (position in rad) or prismatic (position in m).
        origin: 4×4 ``T_parent_joint`` at zero position (parent = previous link's frame).
        axis: unit 3-vector, the rotation/translation axis in the joint frame.
        lower, upper: position limits (rad or m), ``lower < upper``.
        max_velocity: velocity limit (rad/s or m/s), > 0.
        max_acceleration: acceleration limit (rad/s² or m/s²), > 0, or None if not given.
    """

    name: str
    type: JointType
    origin: FloatArray
    axis: FloatArray
    lower: float
    upper: float
    max_velocity: float
    max_acceleration: float | None = None

    @property
    def unit(self) -> str:
        """Unit of the joint's position: ``"rad"`` or ``"m"``."""
        return "rad" if self.type is JointType.REVOLUTE else "m"


@dataclass(frozen=True, eq=False)
class ArmModel:
    """A serial arm: joints from base to flange, then a fixed tool offset.

    Build one with :meth:`from_config`, :meth:`from_urdf` or :func:`load_arm_file`; the
    constructor validates too.

    Attributes:
        name: the arm's name (for messages).
        joints: the actuated joints, base first.
        T_flange_tool: 4×4 fixed offset from the last link's frame to the tool (plug tip).
        solver: IK solver: ``"auto"`` (a closed form if the geometry is of a family
            :mod:`rigd.ik_closed` knows, else numeric), ``"ur"`` or ``"omx"`` (that closed
            form; the geometry must fit) or ``"numeric"`` (damped least squares only).

    Raises:
        ConfigError: (constructor) for an empty chain, duplicate names, bad limits or axes,
            an unknown solver, or a named closed form the geometry does not fit.
    """

    name: str
    joints: tuple[Joint, ...]
    T_flange_tool: FloatArray = field(default_factory=lambda: np.eye(4))
    solver: str = "auto"
    # Derived constants and lazily computed figures; rebuilt for every new model (also one made
    # by dataclasses.replace), never passed in.
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.joints:
            raise ConfigError(f"{self.name}: the arm needs at least one joint")
        seen: set[str] = set()
        for j in self.joints:
            if j.name in seen:
                raise ConfigError(f"{self.name}: duplicate joint name {j.name!r}")
            seen.add(j.name)
            if not (math.isfinite(j.lower) and math.isfinite(j.upper) and j.lower < j.upper):
                raise ConfigError(f"{self.name}: joint {j.name!r}: need finite lower < upper")
            if not (math.isfinite(j.max_velocity) and j.max_velocity > 0):
                raise ConfigError(f"{self.name}: joint {j.name!r}: max velocity must be > 0")
            if j.max_acceleration is not None and not (
                math.isfinite(j.max_acceleration) and j.max_acceleration > 0
            ):
                raise ConfigError(f"{self.name}: joint {j.name!r}: max acceleration must be > 0")
            if abs(float(np.linalg.norm(j.axis)) - 1.0) > 1e-9:
                raise ConfigError(f"{self.name}: joint {j.name!r}: axis must be a unit vector")
        # Stacked constants for the vectorised chain. A joint's local transform is
        # origin @ motion(q); for a revolute joint its rotation block is
        # R_o @ (I + sin q K + (1 - cos q) K²) = A + sin q B + (1 - cos q) C (Rodrigues), and
        # for a prismatic one its translation is p_o + q (R_o axis).
        c = self._cache
        origins = np.stack([np.asarray(j.origin, dtype=np.float64) for j in self.joints])
        axes = np.stack([np.asarray(j.axis, dtype=np.float64) for j in self.joints])
        rev = np.array([j.type is JointType.REVOLUTE for j in self.joints])
        K = skew(axes)
        Ro = origins[:, :3, :3]
        c["origins"] = origins
        c["axes"] = axes
        c["A"] = Ro
        c["B"] = np.where(rev[:, None, None], Ro @ K, 0.0)
        c["C"] = np.where(rev[:, None, None], Ro @ K @ K, 0.0)
        c["P"] = origins[:, :3, 3]
        c["D"] = np.where(rev[:, None], 0.0, np.einsum("nij,nj->ni", Ro, axes))
        c["revolute"] = rev
        c["lower"] = np.array([j.lower for j in self.joints])
        c["upper"] = np.array([j.upper for j in self.joints])
        c["vmax"] = np.array([j.max_velocity for j in self.joints])
        # The limits as floats, plain and widened by _equivalent's 1e-9 (for _shift_row).
        c["lists"] = (c["lower"].tolist(), c["upper"].tolist(), rev.tolist(),
                      (c["lower"] - 1e-9).tolist(), (c["upper"] + 1e-9).tolist())
        if self.solver not in SOLVER_NAMES:
            raise ConfigError(
                f"{self.name}: solver {self.solver!r} is not one of {list(SOLVER_NAMES)}"
            )
        frames, tool = self._chain(np.zeros((1, self.dof)))
        screws = ik_closed.Screws(
            w=np.einsum("nij,nj->ni", frames[0][:, :3, :3], axes),
            c=frames[0][:, :3, 3].copy(),
            revolute=rev,
            M=tool[0],
        )
        c["closed"], c["closed_why"] = ik_closed.match(screws, self.solver)
        if c["closed"] is None and self.solver in ik_closed.SOLVERS:
            raise ConfigError(
                f"{self.name}: solver {self.solver!r}: the chain's geometry does not fit "
                f"({c['closed_why']})"
            )

    @property
    def closed_form(self) -> ik_closed.ClosedForm | None:
        """The closed-form IK of this chain, or None (numeric only; see ``solver``)."""
        cf: ik_closed.ClosedForm | None = self._cache["closed"]
        return cf

    def with_tool(self, T_flange_tool: ArrayLike) -> ArmModel:
        """The same arm with another fixed tool offset (4×4 ``T_flange_tool``, m).

        Raises:
            ValueError: if the offset is not 4×4.
        """
        T = np.asarray(T_flange_tool, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_flange_tool must be 4×4, got shape {T.shape}")
        return ArmModel(name=self.name, joints=self.joints, T_flange_tool=T, solver=self.solver)

    # ---- basic properties ------------------------------------------------------------------

    @property
    def dof(self) -> int:
        """Number of actuated joints."""
        return len(self.joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names, base first."""
        return tuple(j.name for j in self.joints)

    @property
    def lower(self) -> FloatArray:
        """Lower position limits ``(n,)`` (rad or m)."""
        return np.array(self._cache["lower"])

    @property
    def upper(self) -> FloatArray:
        """Upper position limits ``(n,)`` (rad or m)."""
        return np.array(self._cache["upper"])

    @property
    def max_velocity(self) -> FloatArray:
        """Velocity limits ``(n,)`` (rad/s or m/s)."""
        return np.array(self._cache["vmax"])

    @property
    def max_acceleration(self) -> FloatArray | None:
        """Acceleration limits ``(n,)`` (rad/s² or m/s²), or None if any joint lacks one."""
        if any(j.max_acceleration is None for j in self.joints):
            return None
        return np.array([float(j.max_acceleration) for j in self.joints])  # type: ignore[arg-type]

    @property
    def revolute_mask(self) -> NDArray[np.bool_]:
        """Boolean ``(n,)``: True where the joint is revolute."""
        return np.array(self._cache["revolute"])

    @property
    def reach_m(self) -> float:
        """Upper bound of the tool's distance from the first joint (m), from the link lengths."""
        if "reach" not in self._cache:
            lengths = [float(np.linalg.norm(j.origin[:3, 3])) for j in self.joints[1:]]
            lengths += [float(np.linalg.norm(self.T_flange_tool[:3, 3]))]
            lengths += [j.upper for j in self.joints if j.type is JointType.PRISMATIC]
            self._cache["reach"] = float(sum(abs(x) for x in lengths))
        return float(self._cache["reach"])

    def within_limits(self, q: ArrayLike, tol: float = 0.0) -> bool:
        """True if every joint position is within its limits (widened by ``tol``)."""
        qa = np.asarray(q, dtype=np.float64)
        return bool(
            np.all(qa >= self._cache["lower"] - tol) and np.all(qa <= self._cache["upper"] + tol)
        )

    def clip(self, q: ArrayLike) -> FloatArray:
        """Clamp joint positions into the limits."""
        return np.clip(np.asarray(q, dtype=np.float64), self._cache["lower"], self._cache["upper"])

    def random_q(self, rng: np.random.Generator, count: int | None = None) -> FloatArray:
        """Uniformly random joint positions within the limits: ``(n,)`` or ``(count, n)``."""
        lo, hi = self._cache["lower"], self._cache["upper"]
        shape = (self.dof,) if count is None else (count, self.dof)
        return np.asarray(lo + (hi - lo) * rng.random(shape))

    def _check_q(self, q: ArrayLike) -> FloatArray:
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape[-1:] != (self.dof,):
            raise ValueError(
                f"{self.name}: expected {self.dof} joint positions, got shape {qa.shape}"
            )
        return qa

    # ---- forward kinematics ----------------------------------------------------------------

    def _chain(self, Q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Link frames ``(N, n, 4, 4)`` and tool frames ``(N, 4, 4)`` for ``Q`` of shape (N, n)."""
        c = self._cache
        N, n = Q.shape
        sq = np.sin(Q)[:, :, None, None]
        cq = (1.0 - np.cos(Q))[:, :, None, None]
        local = np.zeros((N, n, 4, 4))
        local[:, :, :3, :3] = c["A"] + sq * c["B"] + cq * c["C"]
        local[:, :, :3, 3] = c["P"] + Q[:, :, None] * c["D"]
        local[:, :, 3, 3] = 1.0
        frames = np.empty((N, n, 4, 4))
        T = local[:, 0]
        frames[:, 0] = T
        for i in range(1, n):
            T = T @ local[:, i]
            frames[:, i] = T
        return frames, T @ self.T_flange_tool

    def fk(self, q: ArrayLike) -> FloatArray:
        """Tool pose ``T_arm_base_tool`` (4×4) at joint positions ``q`` (n,).

        Raises:
            ValueError: if ``q`` does not have one entry per joint.
        """
        qa = self._check_q(q)
        return self._chain(qa.reshape(1, -1))[1][0]

    def fk_batch(self, Q: ArrayLike) -> FloatArray:
        """Tool poses ``(N, 4, 4)`` for joint positions ``Q`` of shape ``(N, n)``.

        Raises:
            ValueError: if ``Q`` does not have one column per joint.
        """
        Qa = self._check_q(Q).reshape(-1, self.dof)
        return self._chain(Qa)[1]

    def link_frames(self, q: ArrayLike) -> FloatArray:
        """All frames ``(n + 1, 4, 4)`` in the base frame: each joint's child link, then the tool.

        Raises:
            ValueError: if ``q`` does not have one entry per joint.
        """
        qa = self._check_q(q)
        frames, tool = self._chain(qa.reshape(1, -1))
        return np.concatenate([frames[0], tool], axis=0)

    def _fk_jac(self, Q: FloatArray) -> tuple[FloatArray, FloatArray]:
        frames, tool = self._chain(Q)
        c = self._cache
        z = (frames[:, :, :3, :3] @ c["axes"][None, :, :, None])[..., 0]  # (N, n, 3) axes in base
        r = tool[:, None, :3, 3] - frames[:, :, :3, 3]
        rev = c["revolute"]
        J = np.empty((Q.shape[0], 6, self.dof))
        # z × r by components (np.cross costs more than the rest of the Jacobian here).
        J[:, 0] = z[..., 1] * r[..., 2] - z[..., 2] * r[..., 1]
        J[:, 1] = z[..., 2] * r[..., 0] - z[..., 0] * r[..., 2]
        J[:, 2] = z[..., 0] * r[..., 1] - z[..., 1] * r[..., 0]
        J[:, 3:] = np.swapaxes(z, 1, 2)
        if not rev.all():
            J[:, :3, ~rev] = np.swapaxes(z[:, ~rev], 1, 2)
            J[:, 3:, ~rev] = 0.0
        return tool, J

    def jacobian(self, q: ArrayLike) -> FloatArray:
        """Geometric Jacobian (6×n) of the tool in the base frame.

        Rows 0–2 map joint velocities to the tool origin's linear velocity (m/s), rows 3–5 to
        the tool's angular velocity (rad/s), both expressed in ``arm_base``.

        Raises:
            ValueError: if ``q`` does not have one entry per joint.
        """
        qa = self._check_q(q)
        return self._fk_jac(qa.reshape(1, -1))[1][0]

    def fk_and_jacobian(self, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(fk(q), jacobian(q))`` from one pass over the chain.

        Raises:
            ValueError: if ``q`` does not have one entry per joint.
        """
        qa = self._check_q(q)
        T, J = self._fk_jac(qa.reshape(1, -1))
        return T[0], J[0]

    # ---- construction ----------------------------------------------------------------------

    @classmethod
    def from_config(cls, table: Mapping[str, Any], *, where: str = "arm") -> ArmModel:
        """Build a model from its config table (the ``[arm]`` table of an arm file).

        The form (TOML)::

            name = "omx"
            solver = "auto"                  # or "ur", "omx", "numeric" (see ArmModel.solver)
            [[joints]]                       # one table per joint, base first
            name = "joint1"
            type = "revolute"                # or "prismatic"
            origin_xyz_m = [0.012, 0.0, 0.017]
            origin_rpy_rad = [0.0, 0.0, 0.0] # URDF roll-pitch-yaw, optional
            axis = [0.0, 0.0, 1.0]
            lower_rad = -3.14                # prismatic: lower_m, upper_m,
            upper_rad = 3.14                 #   max_velocity_m_s, max_acceleration_m_s2
            max_velocity_rad_s = 4.8
            max_acceleration_rad_s2 = 10.0   # optional
            [tool]                           # the plug tip relative to the last link, optional
            xyz_m = [0.126, 0.0, 0.0]
            rpy_rad = [0.0, 1.5708, 0.0]

        Args:
            table: the parsed table.
            where: key prefix used in error messages (e.g. ``"arm_omx.toml: arm"``).

        Raises:
            ConfigError: naming the key, for a missing, unknown, mistyped or out-of-range value.
        """
        _check_keys(table, {"name", "joints", "tool", "solver"}, where)
        name = table.get("name", "arm")
        solver = table.get("solver", "auto")
        if solver not in SOLVER_NAMES:
            raise ConfigError(
                f"{where}.solver: expected one of {list(SOLVER_NAMES)}, got {solver!r}"
            )
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{where}.name: expected a non-empty string, got {name!r}")
        raw_joints = table.get("joints")
        if not isinstance(raw_joints, list) or not raw_joints:
            raise ConfigError(f"{where}.joints: expected a non-empty list of joint tables")
        joints = []
        names: set[str] = set()
        for i, jt in enumerate(raw_joints):
            joint = _joint_from_config(jt, f"{where}.joints[{i}]")
            if joint.name in names:
                raise ConfigError(f"{where}.joints[{i}].name: duplicate joint name {joint.name!r}")
            names.add(joint.name)
            joints.append(joint)
        tool = np.eye(4)
        if "tool" in table:
            tt = table["tool"]
            tw = f"{where}.tool"
            if not isinstance(tt, Mapping):
                raise ConfigError(f"{tw}: expected a table with xyz_m and rpy_rad")
            _check_keys(tt, {"xyz_m", "rpy_rad"}, tw)
            tool = T_from_xyz_rpy(
                _vec3(tt.get("xyz_m", [0.0, 0.0, 0.0]), f"{tw}.xyz_m"),
                _vec3(tt.get("rpy_rad", [0.0, 0.0, 0.0]), f"{tw}.rpy_rad"),
            )
        if solver in ik_closed.SOLVERS:
            try:
                return cls(name=name, joints=tuple(joints), T_flange_tool=tool, solver=solver)
            except ConfigError as exc:
                raise ConfigError(f"{where}.solver: {exc}") from None
        return cls(name=name, joints=tuple(joints), T_flange_tool=tool, solver=solver)

    def to_config(self) -> dict[str, Any]:
        """The config table of this model (inverse of :meth:`from_config`)."""
        joints = []
        for j in self.joints:
            xyz, rpy = xyz_rpy_from_T(j.origin)
            u = "rad" if j.type is JointType.REVOLUTE else "m"
            d: dict[str, Any] = {
                "name": j.name,
                "type": j.type.value,
                "origin_xyz_m": xyz.tolist(),
                "origin_rpy_rad": rpy.tolist(),
                "axis": np.asarray(j.axis).tolist(),
                f"lower_{u}": j.lower,
                f"upper_{u}": j.upper,
                f"max_velocity_{u}_s": j.max_velocity,
            }
            if j.max_acceleration is not None:
                d[f"max_acceleration_{u}_s2"] = j.max_acceleration
            joints.append(d)
        xyz, rpy = xyz_rpy_from_T(self.T_flange_tool)
        out: dict[str, Any] = {
            "name": self.name,
            "joints": joints,
            "tool": {"xyz_m": xyz.tolist(), "rpy_rad": rpy.tolist()},
        }
        if self.solver != "auto":
            out["solver"] = self.solver
        return out

    @classmethod
    def from_urdf(
        cls,
        source: str | Path,
        base_link: str,
        tip_link: str,
        *,
        tool: ArrayLike | None = None,
        name: str | None = None,
        max_acceleration: float | None = None,
        max_velocity: float | None = None,
        solver: str = "auto",
    ) -> ArmModel:
        """Import the chain from ``base_link`` to ``tip_link`` of a URDF file or string.

        Fixed joints are folded into the next joint's origin; fixed joints after the last
        actuated one (and ``tool``, if given) become the tool offset. ``continuous`` joints
        become revolute joints limited to [−π, π] (IK wraps angles, so no pose is lost); URDF
        lets them go without ``<limit>``, and then their velocity limit is ``max_velocity``.
        A ``<mimic>`` joint in the chain is refused: it moves with another joint, and rigd's
        chain has no coupled joints (loading it as an independent one would solve IK with a
        joint the arm does not have).

        Args:
            source: a path to a ``.urdf`` file, or the XML text itself (starts with ``<``).
            base_link: the link whose frame is ``arm_base``.
            tip_link: the last link of the chain (e.g. the end-effector link).
            tool: an extra 4×4 offset ``T_tip_tool`` after ``tip_link`` (e.g. to put the
                approach direction on the tool z axis).
            name: model name (default: the robot's name).
            max_acceleration: acceleration limit given to every joint (URDF has none).
            max_velocity: velocity limit (rad/s or m/s) of a joint whose URDF gives none (a
                continuous joint without ``<limit>``; the config supplies it).
            solver: as :attr:`ArmModel.solver`.

        Raises:
            ConfigError: if the XML cannot be read or parsed, a link is missing, the links are
                not connected by a serial chain, a joint lacks limits (a continuous one only
                its velocity, with no ``max_velocity``), mimics another joint, or has a type
                rigd cannot model (floating, planar).
        """
        text, origin_name = _read_urdf_source(source)
        try:
            root = ET.fromstring(text)
        except ET.ParseError as exc:
            raise ConfigError(f"{origin_name}: not valid URDF XML: {exc}") from exc
        if root.tag != "robot":
            raise ConfigError(f"{origin_name}: the root element is <{root.tag}>, not <robot>")
        by_child: dict[str, ET.Element] = {}
        for je in root.findall("joint"):
            child = je.find("child")
            if child is not None and child.get("link"):
                by_child[str(child.get("link"))] = je
        links = {str(le.get("name")) for le in root.findall("link")}
        for ln in (base_link, tip_link):
            if ln not in links:
                raise ConfigError(f"{origin_name}: no link named {ln!r}")
        chain: list[ET.Element] = []
        link = tip_link
        while link != base_link:
            found = by_child.get(link)
            if found is None:
                raise ConfigError(
                    f"{origin_name}: link {tip_link!r} does not descend from {base_link!r}"
                )
            chain.append(found)
            parent = found.find("parent")
            link = "" if parent is None else str(parent.get("link", ""))
            if len(chain) > len(by_child):
                raise ConfigError(f"{origin_name}: the joints form a loop")
        chain.reverse()
        joints: list[Joint] = []
        pending = np.eye(4)
        for je in chain:
            jname = str(je.get("name"))
            jtype = je.get("type")
            where = f"{origin_name}: joint {jname!r}"
            oe = je.find("origin")
            origin = T_from_xyz_rpy(_urdf_floats(oe, "xyz", where), _urdf_floats(oe, "rpy", where))
            if jtype == "fixed":
                pending = pending @ origin
                continue
            if jtype not in ("revolute", "continuous", "prismatic"):
                raise ConfigError(f"{where}: type {jtype!r} is not a serial-chain joint")
            ae = je.find("axis")
            axis = np.array(_urdf_floats(ae, "xyz", where, default=(1.0, 0.0, 0.0)))
            norm = float(np.linalg.norm(axis))
            if norm < 1e-12:
                raise ConfigError(f"{where}: axis is zero")
            me = je.find("mimic")
            if me is not None:
                raise ConfigError(
                    f"{where}: mimics joint {me.get('joint')!r} (multiplier "
                    f"{me.get('multiplier', '1')}, offset {me.get('offset', '0')}); rigd's "
                    f"chain has no coupled joints: end the chain before it or drop the mimic"
                )
            le = je.find("limit")
            if jtype == "continuous":
                lower, upper = -math.pi, math.pi
            else:
                if le is None or le.get("lower") is None or le.get("upper") is None:
                    raise ConfigError(f"{where}: needs <limit lower=… upper=…>")
                lower, upper = _urdf_float(le, "lower", where), _urdf_float(le, "upper", where)
            if le is not None and le.get("velocity") is not None:
                velocity = _urdf_float(le, "velocity", where)
            elif jtype == "continuous" and max_velocity is not None:
                velocity = max_velocity
            elif jtype == "continuous":
                raise ConfigError(
                    f"{where}: a continuous joint without <limit velocity=…> needs its "
                    f"velocity limit from the config (max_velocity)"
                )
            else:
                raise ConfigError(f"{where}: needs <limit velocity=…>")
            joints.append(
                Joint(
                    name=jname,
                    type=JointType.PRISMATIC if jtype == "prismatic" else JointType.REVOLUTE,
                    origin=pending @ origin,
                    axis=axis / norm,
                    lower=lower,
                    upper=upper,
                    max_velocity=velocity,
                    max_acceleration=max_acceleration,
                )
            )
            pending = np.eye(4)
        if not joints:
            raise ConfigError(
                f"{origin_name}: no actuated joint between {base_link!r} and {tip_link!r}"
            )
        T_tool = pending if tool is None else pending @ np.asarray(tool, dtype=np.float64)
        return cls(
            name=name or str(root.get("name", "arm")),
            joints=tuple(joints),
            T_flange_tool=T_tool,
            solver=solver,
        )

    def to_urdf(self, base_link: str = "arm_base", tip_link: str = "tool") -> str:
        """A minimal URDF (kinematics only) of this chain, the tool as a fixed joint."""

        def fmt(v: ArrayLike) -> str:
            return " ".join(repr(float(x)) for x in np.asarray(v).ravel())

        parts = [f'<robot name="{self.name}">', f'  <link name="{base_link}"/>']
        parent = base_link
        for i, j in enumerate(self.joints):
            xyz, rpy = xyz_rpy_from_T(j.origin)
            child = f"link_{i + 1}"
            parts += [
                f'  <link name="{child}"/>',
                f'  <joint name="{j.name}" type="{j.type.value}">',
                f'    <parent link="{parent}"/>',
                f'    <child link="{child}"/>',
                f'    <origin xyz="{fmt(xyz)}" rpy="{fmt(rpy)}"/>',
                f'    <axis xyz="{fmt(j.axis)}"/>',
                f'    <limit lower="{j.lower!r}" upper="{j.upper!r}" effort="0" '
                f'velocity="{j.max_velocity!r}"/>',
                "  </joint>",
            ]
            parent = child
        xyz, rpy = xyz_rpy_from_T(self.T_flange_tool)
        parts += [
            f'  <link name="{tip_link}"/>',
            '  <joint name="tool_fixed" type="fixed">',
            f'    <parent link="{parent}"/>',
            f'    <child link="{tip_link}"/>',
            f'    <origin xyz="{fmt(xyz)}" rpy="{fmt(rpy)}"/>',
            "  </joint>",
            "</robot>",
        ]
        return "\n".join(parts) + "\n"


def load_arm_file(path: str | Path) -> ArmModel:
    """Load an arm definition from a TOML file holding an ``[arm]`` table (see ``from_config``).

    Raises:
        ConfigError: if the file cannot be read, is not TOML, has no ``[arm]`` table, or the
            table is invalid (the message names the file and the key).
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the arm file: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    _check_keys(data, {"arm"}, str(p))
    arm = data.get("arm")
    if not isinstance(arm, Mapping):
        raise ConfigError(f"{p}: expected an [arm] table")
    return ArmModel.from_config(arm, where=f"{p}: arm")


# ---- config validation helpers -------------------------------------------------------------

_JOINT_COMMON = {"name", "type", "origin_xyz_m", "origin_rpy_rad", "axis"}
_JOINT_UNITS = {
    JointType.REVOLUTE: ("lower_rad", "upper_rad", "max_velocity_rad_s", "max_acceleration_rad_s2"),
    JointType.PRISMATIC: ("lower_m", "upper_m", "max_velocity_m_s", "max_acceleration_m_s2"),
}


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{where}.{key}: unknown key (expected one of {sorted(allowed)})")


def _number(value: Any, where: str) -> float:
    # bool is an int subclass; a TOML `true` is never a length.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    return x


def _vec3(value: Any, where: str) -> FloatArray:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ConfigError(f"{where}: expected a list of 3 numbers, got {value!r}")
    return np.array([_number(v, f"{where}[{k}]") for k, v in enumerate(value)])


def _joint_from_config(jt: Any, where: str) -> Joint:
    if not isinstance(jt, Mapping):
        raise ConfigError(f"{where}: expected a joint table, got {jt!r}")
    jname = jt.get("name")
    if not isinstance(jname, str) or not jname:
        raise ConfigError(f"{where}.name: expected a non-empty string, got {jname!r}")
    raw_type = jt.get("type")
    try:
        jtype = JointType(str(raw_type))
    except ValueError:
        raise ConfigError(
            f"{where}.type: expected 'revolute' or 'prismatic', got {raw_type!r}"
        ) from None
    k_lo, k_hi, k_v, k_a = _JOINT_UNITS[jtype]
    _check_keys(jt, _JOINT_COMMON | {k_lo, k_hi, k_v, k_a}, where)
    for key in ("axis", k_lo, k_hi, k_v):
        if key not in jt:
            raise ConfigError(f"{where}.{key}: missing (required for a {jtype.value} joint)")
    xyz = _vec3(jt.get("origin_xyz_m", [0.0, 0.0, 0.0]), f"{where}.origin_xyz_m")
    rpy = _vec3(jt.get("origin_rpy_rad", [0.0, 0.0, 0.0]), f"{where}.origin_rpy_rad")
    axis = _vec3(jt["axis"], f"{where}.axis")
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:
        raise ConfigError(f"{where}.axis: must not be the zero vector")
    lower = _number(jt[k_lo], f"{where}.{k_lo}")
    upper = _number(jt[k_hi], f"{where}.{k_hi}")
    if not lower < upper:
        raise ConfigError(f"{where}.{k_hi}: must be greater than {k_lo} ({upper} <= {lower})")
    vmax = _number(jt[k_v], f"{where}.{k_v}")
    if vmax <= 0:
        raise ConfigError(f"{where}.{k_v}: must be > 0, got {vmax}")
    amax: float | None = None
    if k_a in jt:
        amax = _number(jt[k_a], f"{where}.{k_a}")
        if amax <= 0:
            raise ConfigError(f"{where}.{k_a}: must be > 0, got {amax}")
    return Joint(
        name=jname,
        type=jtype,
        origin=T_from_xyz_rpy(xyz, rpy),
        axis=axis / norm,
        lower=lower,
        upper=upper,
        max_velocity=vmax,
        max_acceleration=amax,
    )


def _read_urdf_source(source: str | Path) -> tuple[str, str]:
    if isinstance(source, str) and source.lstrip().startswith("<"):
        return source, "<urdf string>"
    p = Path(source)
    try:
        return p.read_text(encoding="utf-8"), str(p)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the URDF file: {exc}") from exc


def _urdf_float(el: ET.Element, attr: str, where: str) -> float:
    raw = el.get(attr, "")
    try:
        return float(raw)
    except ValueError:
        raise ConfigError(f"{where}: <{el.tag} {attr}={raw!r}> is not a number") from None


def _urdf_floats(
    el: ET.Element | None,
    attr: str,
    where: str,
    default: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[float, float, float]:
    if el is None or el.get(attr) is None:
        return default
    raw = str(el.get(attr))
    try:
        vals = [float(x) for x in raw.split()]
    except ValueError:
        raise ConfigError(f"{where}: <{el.tag} {attr}={raw!r}> is not three numbers") from None
    if len(vals) != 3:
        raise ConfigError(f"{where}: <{el.tag} {attr}={raw!r}> is not three numbers")
    return vals[0], vals[1], vals[2]


# --------------------------------------------------------------------------------------------
# Inverse kinematics
# --------------------------------------------------------------------------------------------


class Task(StrEnum):
    """Which components of the target pose the IK drives to zero."""

    POSE = "pose"  # position and full orientation (6-D)
    POSITION_APPROACH = "position_approach"  # position and the tool z axis (5-D)
    POSITION = "position"  # position only (3-D)


#: What each task leaves to chance: the components of the target pose the result ignores.
UNCONTROLLED: dict[Task, tuple[str, ...]] = {
    Task.POSE: (),
    Task.POSITION_APPROACH: ("roll_about_approach",),
    Task.POSITION: ("orientation",),
}


def default_task(model: ArmModel) -> Task:
    """The richest task the arm can control in general: full pose from six joints, position
    plus approach direction from four or five, position alone below four."""
    if model.dof >= 6:
        return Task.POSE
    if model.dof >= 4:
        return Task.POSITION_APPROACH
    return Task.POSITION


@dataclass(frozen=True)
class IKOptions:
    """Settings of :func:`solve_ik`.

    Attributes:
        position_tol_m: a solution's position error must be at most this (m).
        orientation_tol_rad: a solution's orientation error (of the controlled components)
            must be at most this (rad).
        max_iterations: iterations per seed.
        max_seeds: seeds tried at most (the current joints count as one).
        seed_candidates: random configurations drawn per random seed; the ones whose tool is
            nearest the target become the seeds.
        solutions_wanted: stop after this many solutions, then return the one nearest the
            current joints; more costs time but makes "nearest" more certain.
        branch_solutions: distinct solutions the numeric solver looks for when every branch
            is wanted (:func:`ik_branches`, :func:`classify_reachability`); closed forms give
            every branch whatever this says.
        rotation_weight_m: length (m) that weighs 1 rad of orientation error against 1 m of
            position error in the solver's cost; None means a quarter of the arm's reach.
        random_seed: seed of the generator of random IK seeds (results are reproducible).
    """

    position_tol_m: float = 1e-6
    orientation_tol_rad: float = 1e-5
    max_iterations: int = 60
    max_seeds: int = 16
    seed_candidates: int = 16
    solutions_wanted: int = 1
    branch_solutions: int = 8
    rotation_weight_m: float | None = None
    random_seed: int = 0


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of :func:`solve_ik`.

    Attributes:
        q: joint positions (n,), always within the limits — the best found even on failure.
        success: True if ``q`` meets the tolerances on every *controlled* component.
        position_error_m: distance between the reached and target tool origins (m).
        orientation_error_rad: error of the controlled orientation (rad): the full rotation
            angle for ``Task.POSE``, the angle between the tool z axes for
            ``Task.POSITION_APPROACH``, 0 for ``Task.POSITION``.
        full_rotation_error_rad: angle between the reached and target tool rotations (rad),
            whatever the task — nonzero is expected for components listed in ``uncontrolled``.
        manipulability: Yoshikawa manipulability of the task Jacobian at ``q`` (product of
            its singular values; 0 at a singularity).
        iterations: solver iterations over all seeds tried.
        seed_index: which seed produced ``q`` (0 is the first; see ``seed_kind``), or for a
            closed form which of its branches.
        seed_kind: ``"current"`` (the current joints), ``"centre"`` (mid-limits) or
            ``"random"`` for the numeric solver; ``"closed_form"`` (or
            ``"closed_form+polish"`` where a few damped steps finished it) for a closed form.
        task: the task solved.
        uncontrolled: components of the target the task does not control (and ``success``
            says nothing about), e.g. ``("roll_about_approach",)``.
        T_reached: the tool pose FK gives at ``q`` (4×4).
        reason: empty on success, else why the target was not met.
    """

    q: FloatArray
    success: bool
    position_error_m: float
    orientation_error_rad: float
    full_rotation_error_rad: float
    manipulability: float
    iterations: int
    seed_index: int
    seed_kind: str
    task: Task
    uncontrolled: tuple[str, ...]
    T_reached: FloatArray
    reason: str = ""


def manipulability(J: ArrayLike) -> float:
    """Yoshikawa manipulability of a Jacobian: the product of its singular values.

    Equals ``sqrt(det(J Jᵀ))`` for a wide Jacobian (and ``sqrt(det(Jᵀ J))`` for a tall one);
    0 at a singularity. Units follow the rows (m/rad for position rows, 1 for rotation rows).
    """
    return float(np.prod(np.linalg.svd(np.asarray(J, dtype=np.float64), compute_uv=False)))


def _log_rotation(R: FloatArray) -> FloatArray:
    """Rotation vector of a rotation matrix (rad); closed form except near π."""
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos_t = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    if cos_t < -0.9:  # sin θ is small and noisy there: take scipy's quaternion route
        return rotvec_between(np.eye(3), R)
    sin_t = float(np.linalg.norm(v))
    theta = math.atan2(sin_t, cos_t)
    scale = 1.0 + theta * theta / 6.0 if sin_t < 1e-8 else theta / sin_t
    return v * scale


def _task_error(
    T: FloatArray, J: FloatArray, T_target: FloatArray, task: Task
) -> tuple[FloatArray, FloatArray, float, float]:
    """Task residual, task Jacobian, position error (m) and controlled orientation error (rad)."""
    ep = T_target[:3, 3] - T[:3, 3]
    perr = float(np.linalg.norm(ep))
    if task is Task.POSE:
        er = _log_rotation(T_target[:3, :3] @ T[:3, :3].T)
        return np.concatenate([ep, er]), J, perr, float(np.linalg.norm(er))
    if task is Task.POSITION:
        return ep, J[:3], perr, 0.0
    # Position + approach: the rotation that turns the tool z axis onto the target's, expressed
    # on the tool's x and y axes (it is perpendicular to z, so two numbers say it all).
    z = T[:3, 2]
    zt = T_target[:3, 2]
    cr = np.array(
        [z[1] * zt[2] - z[2] * zt[1], z[2] * zt[0] - z[0] * zt[2], z[0] * zt[1] - z[1] * zt[0]]
    )
    s = float(np.linalg.norm(cr))
    ang = math.atan2(s, float(z @ zt))
    if s > 1e-12:
        a = cr * (ang / s)
    elif ang > 1.0:  # antiparallel: any perpendicular axis turns z onto -z
        a = T[:3, 0] * ang
    else:
        a = np.zeros(3)
    xy = T[:3, :2].T  # rows: tool x and y in the base frame
    e = np.concatenate([ep, xy @ a])
    Jt = np.vstack([J[:3], xy @ J[3:]])
    return e, Jt, perr, ang


def _wrap_into_limits(
    q: FloatArray, lower: FloatArray, upper: FloatArray, rev: NDArray[np.bool_]
) -> FloatArray:
    """Shift revolute angles by whole turns into their limits where that is possible, then clip."""
    out = np.array(q)
    over = rev & (out > upper)
    out[over] -= TWO_PI * np.ceil((out[over] - upper[over]) / TWO_PI)
    under = rev & (out < lower)
    out[under] += TWO_PI * np.ceil((lower[under] - out[under]) / TWO_PI)
    return np.clip(out, lower, upper)


def _nearest_equivalent(
    q: FloatArray, q_ref: FloatArray, lower: FloatArray, upper: FloatArray, rev: NDArray[np.bool_]
) -> FloatArray:
    """The configuration equal to ``q`` up to whole turns of revolute joints, within limits,
    nearest ``q_ref``."""
    out = np.array(q)
    for i in np.flatnonzero(rev):
        k = round((q_ref[i] - q[i]) / TWO_PI)
        for kk in (k, k - 1, k + 1):
            cand = q[i] + TWO_PI * kk
            if lower[i] <= cand <= upper[i] and abs(cand - q_ref[i]) < abs(out[i] - q_ref[i]):
                out[i] = cand
    return out


@dataclass
class _SeedOutcome:
    q: FloatArray
    T: FloatArray
    J: FloatArray
    perr: float
    oerr: float
    iterations: int


def _solve_from(
    model: ArmModel,
    T_target: FloatArray,
    q0: FloatArray,
    task: Task,
    opts: IKOptions,
    w_rot: float,
) -> _SeedOutcome:
    """Projected Levenberg–Marquardt from one seed."""
    lower, upper, rev = model._cache["lower"], model._cache["upper"], model._cache["revolute"]
    n = model.dof
    q = _wrap_into_limits(q0, lower, upper, rev)
    T, J = model.fk_and_jacobian(q)
    e, Jt, perr, oerr = _task_error(T, J, T_target, task)
    m = e.shape[0]
    wvec = np.ones(m)
    wvec[3:] = w_rot  # weighting rows: residual r = diag(w) e
    r = wvec * e
    E = float(r @ r)
    # Damping floor in the cost's units (m²): keeps the step finite at a singularity.
    lam_floor = 1e-9 * (model.reach_m**2 + 1e-6)
    mu = 1.0
    tol_p = 1e-2 * opts.position_tol_m
    tol_o = 1e-2 * opts.orientation_tol_rad
    it = 0
    rejects = 0
    eye = np.eye(n)
    while it < opts.max_iterations:
        if perr <= tol_p and oerr <= tol_o:
            break
        it += 1
        Jw = wvec[:, None] * Jt
        g = Jw.T @ r
        H = Jw.T @ Jw
        lam = mu * E + lam_floor
        dq = np.linalg.solve(H + lam * eye, g)
        q_new = _wrap_into_limits(q + dq, lower, upper, rev)
        # Active set: joints the limits stopped are held where they stopped, and the others
        # re-solved for the residual that leaves (plain clipping stalls against a limit).
        for _ in range(n - 1):
            d = q_new - (q + dq)
            d = np.where(rev, d - TWO_PI * np.round(d / TWO_PI), d)
            held = np.abs(d) > 1e-12
            if not held.any() or held.all():
                break
            free = ~held
            step_held = q_new[held] - q[held]
            step_held = np.where(
                rev[held], step_held - TWO_PI * np.round(step_held / TWO_PI), step_held
            )
            r_left = r - Jw[:, held] @ step_held
            Jf = Jw[:, free]
            dq = np.zeros(n)
            dq[held] = step_held
            dq[free] = np.linalg.solve(Jf.T @ Jf + lam * np.eye(int(free.sum())), Jf.T @ r_left)
            q_new = _wrap_into_limits(q + dq, lower, upper, rev)
        T_new, J_new = model.fk_and_jacobian(q_new)
        e_new, Jt_new, perr_new, oerr_new = _task_error(T_new, J_new, T_target, task)
        r_new = wvec * e_new
        E_new = float(r_new @ r_new)
        if E_new < E:
            q, T, J, e, Jt, perr, oerr, r, E = (
                q_new,
                T_new,
                J_new,
                e_new,
                Jt_new,
                perr_new,
                oerr_new,
                r_new,
                E_new,
            )
            mu = max(mu * 0.3, 1e-6)
            rejects = 0
        else:
            mu *= 4.0
            rejects += 1
            # A minimum (or a limit that blocks every descent): this seed is done.
            if rejects >= 6 or float(np.max(np.abs(q_new - q))) < 1e-14:
                break
    return _SeedOutcome(q=q, T=T, J=J, perr=perr, oerr=oerr, iterations=it)


def _screen_cost(tools: FloatArray, T_target: FloatArray, task: Task, w_rot: float) -> FloatArray:
    """Weighted task error (m²) of many tool poses ``(N, 4, 4)``, vectorised (for seeding)."""
    perr2 = np.sum((tools[:, :3, 3] - T_target[:3, 3]) ** 2, axis=1)
    if task is Task.POSITION:
        return np.asarray(perr2)
    if task is Task.POSE:
        cos_t = 0.5 * (np.einsum("nij,ij->n", tools[:, :3, :3], T_target[:3, :3]) - 1.0)
    else:
        cos_t = tools[:, :3, 2] @ T_target[:3, 2]
    ang = np.arccos(np.clip(cos_t, -1.0, 1.0))
    return np.asarray(perr2 + (w_rot * ang) ** 2)


def _seeds(
    model: ArmModel,
    q_current: FloatArray | None,
    T_target: FloatArray,
    task: Task,
    w_rot: float,
    opts: IKOptions,
) -> list[tuple[str, FloatArray]]:
    seeds: list[tuple[str, FloatArray]] = []
    if q_current is not None:
        seeds.append(("current", model.clip(q_current)))
    lo, hi = model._cache["lower"], model._cache["upper"]
    seeds.append(("centre", 0.5 * (lo + hi)))
    n_random = opts.max_seeds - len(seeds)
    if n_random <= 0:
        return seeds[: opts.max_seeds]
    rng = np.random.default_rng(opts.random_seed)
    # Revolute joints with more than a turn of travel: a random angle within one turn of the
    # centre covers every configuration (the solver wraps), and keeps seeds near home.
    rev = model._cache["revolute"]
    span_lo = np.where(rev, np.maximum(lo, 0.5 * (lo + hi) - math.pi), lo)
    span_hi = np.where(rev, np.minimum(hi, 0.5 * (lo + hi) + math.pi), hi)
    # Draw many candidates and start from those already nearest the target: a local solver's
    # basin is small near the limits, and one batched FK costs less than one wasted descent.
    C = span_lo + (span_hi - span_lo) * rng.random((opts.seed_candidates * n_random, model.dof))
    order = np.argsort(_screen_cost(model.fk_batch(C), T_target, task, w_rot), kind="stable")
    seeds.extend(("random", C[k]) for k in order[:n_random])
    return seeds


@dataclass
class _Branch:
    """One verified IK solution: joints within the limits and their FK."""

    q: FloatArray
    T: FloatArray
    J: FloatArray | None  # None: not computed yet
    perr: float
    oerr: float
    index: int  # the seed's index (numeric) or the branch's (closed form)
    kind: str
    iterations: int = 0


_TURNS = TWO_PI * np.array([0.0, -1.0, 1.0, -2.0, 2.0])
_TURN_LIST: list[float] = _TURNS.tolist()


def _equivalent(
    model: ArmModel, Q: FloatArray, ref: FloatArray, need: FloatArray | None
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Rows of ``Q`` (N, n) with revolute joints shifted by whole turns into the limits: per
    joint the shift at least ``need`` from both limits if there is one (and ``need`` is
    given), of those the nearest ``ref``. Also which rows have a shift within the limits for
    every joint (the others are beyond the limits)."""
    c = model._cache
    lo, hi, rev = c["lower"][:, None], c["upper"][:, None], c["revolute"][:, None]
    Qa = np.atleast_2d(Q)
    near = np.where(c["revolute"], Qa - TWO_PI * np.round((Qa - ref) / TWO_PI), Qa)[:, :, None]
    cand = np.where(rev, near + _TURNS, near)  # (N, n, 5): the nearest shift and two each side
    inside = (cand >= lo - 1e-9) & (cand <= hi + 1e-9)
    score = np.abs(cand - ref[:, None]) + np.where(inside, 0.0, np.inf)
    if need is not None:
        margin = np.minimum(cand - lo, hi - cand)
        score = score + np.where(margin >= need[:, None], 0.0, 1e6)
    rows, cols = np.indices(score.shape[:2])
    pick = np.argmin(score, axis=2)
    out = cand[rows, cols, pick]
    ok = np.all(inside[rows, cols, pick], axis=1)
    return np.clip(out, c["lower"], c["upper"]), ok


def _batch_errors(
    tools: FloatArray, T_target: FloatArray, task: Task
) -> tuple[FloatArray, FloatArray]:
    """Position (m) and controlled orientation (rad) errors of tool poses ``(N, 4, 4)``."""
    perr = np.linalg.norm(tools[:, :3, 3] - T_target[:3, 3], axis=1)
    if task is Task.POSITION:
        return perr, np.zeros(len(tools))
    if task is Task.POSE:
        R = np.einsum("ij,nkj->nik", T_target[:3, :3], tools[:, :3, :3])  # R_target R_reachedᵀ
        v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]])
        cos_t = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
        return perr, np.arctan2(0.5 * np.linalg.norm(v, axis=0), cos_t)
    z, zt = tools[:, :3, 2], T_target[:3, 2]
    cr = np.stack(  # z × zt by components (np.cross costs more than the rest here)
        [
            z[:, 1] * zt[2] - z[:, 2] * zt[1],
            z[:, 2] * zt[0] - z[:, 0] * zt[2],
            z[:, 0] * zt[1] - z[:, 1] * zt[0],
        ]
    )
    return perr, np.arctan2(np.sqrt(np.sum(cr * cr, axis=0)), z @ zt)


def _closed_branches(
    model: ArmModel,
    cf: ik_closed.ClosedForm,
    Tt: FloatArray,
    task: Task,
    ref: FloatArray,
    opts: IKOptions,
    need: FloatArray | None,
) -> tuple[list[_Branch], int]:
    """Every closed-form branch that FK confirms and the limits admit, and how many FK
    confirmed in all (the rest are beyond the limits)."""
    raw = cf.solve(Tt, ref)
    if not raw:
        return [], 0
    Q = np.array(raw)
    tools, J_all = model._fk_jac(Q)
    perr, oerr = _batch_errors(tools, Tt, task)
    good = (perr <= opts.position_tol_m) & (oerr <= opts.orientation_tol_rad)
    Js: list[FloatArray] = list(J_all)
    polished = np.zeros(len(Q), dtype=bool)
    w_rot = opts.rotation_weight_m if opts.rotation_weight_m is not None else 0.25 * model.reach_m
    for i in np.flatnonzero(~good & (perr <= 1e-3) & (oerr <= 1e-2)):
        # Rounding near a singularity, or a chain that fits the form only to within
        # ik_closed's tolerance: a few damped steps finish the job, FK judges again.
        p = _solve_from(_unlimited(model), Tt, Q[i], task, opts, w_rot)
        if p.perr <= opts.position_tol_m and p.oerr <= opts.orientation_tol_rad:
            Q[i], tools[i], Js[i], perr[i], oerr[i] = p.q, p.T, p.J, p.perr, p.oerr
            good[i] = polished[i] = True
    idx = np.flatnonzero(good)
    Qe, inside = _equivalent(model, Q[idx], ref, need)
    # A singular pose lets two branches fall together: keep the first of each group.
    same = np.max(np.abs(Qe[:, None, :] - Qe[None, :, :]), axis=2) < 1e-9
    first = ~np.any(np.tril(same, -1), axis=1)
    out: list[_Branch] = []
    for k, i in enumerate(idx):
        if not (inside[k] and first[k]):
            continue
        q = Qe[k]
        kind = "closed_form+polish" if polished[i] else "closed_form"
        out.append(_Branch(q, tools[i], Js[i], float(perr[i]), float(oerr[i]), int(i), kind))
    return out, len(idx)


def _shift_row(q: list[float], ref: list[float], lims: tuple[list[Any], ...]
               ) -> tuple[list[float], bool]:
    """:func:`_equivalent` of one row without margins, on floats, with the same picks (a row
    of eight numbers costs numpy more in calls than in arithmetic): the shift nearest ``ref``
    is at most π from it, so when it is within the limits no other shift beats it."""
    lo, hi, rev, lo_t, hi_t = lims
    out = []
    inside_all = True
    for x, r, a, b, is_rev, a_t, b_t in zip(q, ref, lo, hi, rev, lo_t, hi_t, strict=True):
        best = x - TWO_PI * round((x - r) / TWO_PI) if is_rev else x
        if not a_t <= best <= b_t:
            near, score = best, math.inf
            for turn in _TURN_LIST[1:] if is_rev else ():
                cand = near + turn
                if a_t <= cand <= b_t and abs(cand - r) < score:
                    best, score = cand, abs(cand - r)
            inside_all = inside_all and score < math.inf
        out.append(b if best > b else a if best < a else best)
    return out, inside_all


def _closed_nearest(
    model: ArmModel,
    cf: ik_closed.ClosedForm,
    Tt: FloatArray,
    task: Task,
    ref: FloatArray,
    opts: IKOptions,
) -> _Branch | None:
    """:func:`solve_ik`'s closed-form answer: the branch :func:`_closed_branches` would list
    nearest ``ref``, without building the others. None when that needs the general path (no
    branch confirmed within the limits, or a near miss to polish)."""
    raw = cf.solve(Tt, ref)
    if not raw:
        return None
    Q = np.array(raw)
    tools, J_all = model._fk_jac(Q)
    perr, oerr = _batch_errors(tools, Tt, task)
    ptol, otol = opts.position_tol_m, opts.orientation_tol_rad
    pl, ol = perr.tolist(), oerr.tolist()
    c = model._cache
    lims = c["lists"]
    refl = ref.tolist()
    seen: list[list[float]] = []  # the shifted rows FK confirmed so far
    best: tuple[float, int, list[float]] | None = None
    for i, (row, p, o) in enumerate(zip(Q.tolist(), pl, ol, strict=True)):
        if p > ptol or o > otol:
            if p <= 1e-3 and o <= 1e-2:
                return None  # a near miss: _closed_branches polishes it
            continue
        qe, inside = _shift_row(row, refl, lims)
        seen.append(qe)
        if not inside:
            continue
        d = 0.0
        for x, r in zip(qe, refl, strict=True):
            d += (x - r) ** 2
        # A singular pose lets two branches fall together: the first of each group counts
        # (a later one only matters if it would be the nearest).
        if (best is None or d < best[0]) and not any(
            max(abs(x - y) for x, y in zip(qe, s_, strict=True)) < 1e-9 for s_ in seen[:-1]
        ):
            best = (d, i, qe)
    if best is None:
        return None
    _, i, qe = best
    return _Branch(np.array(qe), tools[i], J_all[i], pl[i], ol[i], i, "closed_form")


def _numeric_branches(
    model: ArmModel,
    Tt: FloatArray,
    qc: FloatArray | None,
    task: Task,
    opts: IKOptions,
    need: FloatArray | None,
    wanted: int,
) -> tuple[list[_Branch], tuple[int, str, _SeedOutcome], int]:
    """Distinct solutions from the seeds (up to ``wanted``), the best attempt, iterations."""
    w_rot = opts.rotation_weight_m if opts.rotation_weight_m is not None else 0.25 * model.reach_m
    ref = qc if qc is not None else 0.5 * (model._cache["lower"] + model._cache["upper"])
    best: tuple[float, int, str, _SeedOutcome] | None = None
    out: list[_Branch] = []
    total_it = 0
    for idx, (kind, seed) in enumerate(_seeds(model, qc, Tt, task, w_rot, opts)):
        res = _solve_from(model, Tt, seed, task, opts, w_rot)
        total_it += res.iterations
        score = res.perr / opts.position_tol_m + res.oerr / opts.orientation_tol_rad
        if best is None or score < best[0]:
            best = (score, idx, kind, res)
        if res.perr <= opts.position_tol_m and res.oerr <= opts.orientation_tol_rad:
            shifted, inside = _equivalent(model, res.q, ref, need)
            qe = shifted[0] if inside[0] else res.q
            if any(float(np.max(np.abs(qe - b.q))) < 1e-4 for b in out):
                continue
            out.append(_Branch(qe, res.T, res.J, res.perr, res.oerr, idx, kind, total_it))
            if len(out) >= wanted:
                break
    assert best is not None  # max_seeds >= 1 always yields one seed
    return out, best[1:], total_it


def _result(
    model: ArmModel, Tt: FloatArray, task: Task, b: _Branch, success: bool = True,
    reason: str = "",
) -> IKResult:
    # Whole-turn shifts leave the pose unchanged, so b.T and b.J still hold.
    J = b.J if b.J is not None else model.fk_and_jacobian(b.q)[1]
    return IKResult(
        q=b.q,
        success=success,
        position_error_m=b.perr,
        orientation_error_rad=b.oerr,
        full_rotation_error_rad=_angle_between(b.T[:3, :3], Tt[:3, :3]),
        manipulability=manipulability(_task_jacobian(b.T, J, task)),
        iterations=b.iterations,
        seed_index=b.index,
        seed_kind=b.kind,
        task=task,
        uncontrolled=UNCONTROLLED[task],
        T_reached=b.T,
        reason=reason,
    )


def _task_jacobian(T: FloatArray, J: FloatArray, task: Task) -> FloatArray:
    """The task Jacobian of :func:`_task_error` alone (no residual)."""
    if task is Task.POSE:
        return J
    if task is Task.POSITION:
        return J[:3]
    return np.vstack([J[:3], T[:3, :2].T @ J[3:]])


def _angle_between(Ra: FloatArray, Rb: FloatArray) -> float:
    """Angle of the rotation between two rotation matrices (rad), accurate near 0 and π."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (Rb @ Ra.T).tolist()
    s = 0.5 * math.sqrt((r21 - r12) ** 2 + (r02 - r20) ** 2 + (r10 - r01) ** 2)
    return math.atan2(s, 0.5 * (r00 + r11 + r22 - 1.0))


def _closed_for(model: ArmModel, task: Task) -> ik_closed.ClosedForm | None:
    cf = model.closed_form
    return cf if cf is not None and cf.task == task.value else None


def _prepare(
    model: ArmModel, T_target: ArrayLike, q_current: ArrayLike | None, task: Task | None
) -> tuple[FloatArray, FloatArray | None, Task, FloatArray]:
    Tt = np.asarray(T_target, dtype=np.float64)
    if Tt.shape != (4, 4):
        raise ValueError(f"T_target must be 4×4, got shape {Tt.shape}")
    qc = None if q_current is None else model._check_q(q_current).astype(np.float64).ravel()
    ref = qc if qc is not None else 0.5 * (model._cache["lower"] + model._cache["upper"])
    return Tt, qc, task or default_task(model), ref


def _all_branches(
    model: ArmModel,
    Tt: FloatArray,
    qc: FloatArray | None,
    tk: Task,
    ref: FloatArray,
    opts: IKOptions,
    need: FloatArray | None,
    wanted: int,
) -> tuple[list[_Branch], IKResult | None, int]:
    """The branches, a failure result when there is none, and how many closed-form branches
    FK confirmed (beyond the limits included; -1 for the numeric solver)."""
    cf = _closed_for(model, tk)
    confirmed = -1
    if cf is not None:
        branches, confirmed = _closed_branches(model, cf, Tt, tk, ref, opts, need)
        if branches:
            return branches, None, confirmed
    # Numeric: every other chain or task, and the closed form's failures (which the numeric
    # solver explains, and which it may still solve right at a degenerate pose).
    branches, (idx, kind, out), it = _numeric_branches(model, Tt, qc, tk, opts, need, wanted)
    if branches:
        return branches, None, confirmed
    fail = _Branch(out.q, out.T, out.J, out.perr, out.oerr, idx, kind, it)
    return [], _result(model, Tt, tk, fail, False, _failure_reason(out, tk, opts)), confirmed


def ik_branches(
    model: ArmModel,
    T_target: ArrayLike,
    q_current: ArrayLike | None = None,
    *,
    task: Task | None = None,
    options: IKOptions | None = None,
    margins: ReachabilityMargins | None = None,
) -> list[IKResult]:
    """Every IK solution of a tool pose the solver finds, nearest ``q_current`` first.

    A closed-form chain (:attr:`ArmModel.closed_form`) gives every branch (8 for a UR-type
    arm, 4 for an OMX-type one, fewer where the pose is out of a branch's reach or limits);
    any other chain gives up to ``options.branch_solutions`` distinct solutions of the numeric
    solver. Each is checked by FK against the tolerances and lies within the joint limits,
    revolute joints shifted by whole turns: with ``margins``, to a shift clear of the limits
    by the margin where one exists, else nearest ``q_current``.

    Returns:
        The solutions (empty if none), each an :class:`IKResult` with ``success`` True.

    Raises:
        ValueError: if ``T_target`` is not 4×4 or ``q_current`` has the wrong length.
    """
    opts = options or IKOptions()
    Tt, qc, tk, ref = _prepare(model, T_target, q_current, task)
    need = None if margins is None else _need(model, margins)
    wanted = max(opts.solutions_wanted, opts.branch_solutions)
    branches, _, _ = _all_branches(model, Tt, qc, tk, ref, opts, need, wanted)
    branches.sort(key=lambda b: float(np.linalg.norm(b.q - ref)))
    return [_result(model, Tt, tk, b) for b in branches]


def solve_ik(
    model: ArmModel,
    T_target: ArrayLike,
    q_current: ArrayLike | None = None,
    *,
    task: Task | None = None,
    options: IKOptions | None = None,
) -> IKResult:
    """Solve inverse kinematics for a tool pose ``T_arm_base_tool``.

    A chain with a closed form (:attr:`ArmModel.closed_form`, for its task) gets every branch
    at once and returns the one nearest ``q_current``. Otherwise the numeric solver tries the
    current joints first, then the middle of the limits, then random seeds, until
    ``options.solutions_wanted`` solutions are found or ``options.max_seeds`` are spent, and
    returns the solution nearest ``q_current``. Revolute joints are shifted by whole turns
    where the limits allow, so the arm never unwinds a turn it need not; the returned ``q`` is
    always within the joint limits. Which branch is *safe to move to* is
    :func:`classify_reachability`'s question, not this one's.

    Args:
        model: the arm.
        T_target: target tool pose in the arm base frame (4×4, m).
        q_current: the arm's current joints (n,), or None.
        task: what to control; default :func:`default_task` (full pose from six joints,
            position and approach direction from four or five). The result lists what the
            task leaves uncontrolled; a 4-joint arm asked for an approach direction outside
            its reach fails with ``reason`` saying so, it never reports a pose it did not reach.
        options: solver settings.

    Returns:
        An :class:`IKResult`; on failure, the best configuration found with its errors.

    Raises:
        ValueError: if ``T_target`` is not 4×4 or ``q_current`` has the wrong length.
    """
    opts = options or IKOptions()
    Tt, qc, tk, ref = _prepare(model, T_target, q_current, task)
    cf = _closed_for(model, tk)
    if cf is not None and (b := _closed_nearest(model, cf, Tt, tk, ref, opts)) is not None:
        return _result(model, Tt, tk, b)
    branches, failure, _ = _all_branches(model, Tt, qc, tk, ref, opts, None, opts.solutions_wanted)
    if failure is not None:
        return failure
    d = np.sum((np.array([b.q for b in branches]) - ref) ** 2, axis=1)
    return _result(model, Tt, tk, branches[int(np.argmin(d))])


def _failure_reason(out: _SeedOutcome, task: Task, opts: IKOptions) -> str:
    parts = []
    if out.perr > opts.position_tol_m:
        parts.append(f"position error {out.perr * 1e3:.3f} mm > {opts.position_tol_m * 1e3:.3g} mm")
    if out.oerr > opts.orientation_tol_rad:
        what = "approach direction" if task is Task.POSITION_APPROACH else "orientation"
        limit_deg = math.degrees(opts.orientation_tol_rad)
        parts.append(f"{what} error {math.degrees(out.oerr):.3f}° > {limit_deg:.3g}°")
    return "no seed met the tolerances: " + ", ".join(parts)


# --------------------------------------------------------------------------------------------
# Reachability
# --------------------------------------------------------------------------------------------


class Reachability(StrEnum):
    """Workspace zones of paper 001 (Fig. 5b)."""

    STABLE = "stable"  # solved, with margin from the joint limits and from singularities
    UNSTABLE = "unstable"  # solved, but near a joint limit or a singularity
    UNREACHABLE = "unreachable"  # no solution within the limits


class UnreachableReason(StrEnum):
    """Why a pose is unreachable."""

    OUT_OF_REACH = "out_of_reach"  # the position is beyond the arm, whatever the joints' range
    ORIENTATION = "orientation_not_achievable"  # position reachable, the orientation not
    JOINT_LIMITS = "joint_limits"  # reachable by the geometry, but only outside the limits


@dataclass(frozen=True)
class ReachabilityMargins:
    """What counts as "near" for :func:`classify_reachability`, and how branches are weighed.

    Attributes:
        limit_rad: a revolute joint closer than this to a limit (rad) makes the pose unstable.
        limit_m: a prismatic joint closer than this to a limit (m) makes the pose unstable.
        min_manipulability_ratio: the pose is unstable if its manipulability is below this
            fraction of the arm's well-conditioned manipulability (the 90th percentile over its
            joint space, :func:`typical_manipulability`).
        limit_weight_rad: among branches of the same zone, the cost (in rad of joint travel)
            of a branch whose nearest joint is right at the margin; it falls linearly to 0 at
            twice the margin.
        manipulability_weight_rad: likewise, the cost of a branch at a singularity, falling
            linearly to 0 at the typical manipulability.
    """

    limit_rad: float = math.radians(5.0)
    limit_m: float = 0.005
    min_manipulability_ratio: float = 0.1
    limit_weight_rad: float = 0.2
    manipulability_weight_rad: float = 0.2


def _need(model: ArmModel, mg: ReachabilityMargins) -> FloatArray:
    """Per-joint limit margin (rad or m)."""
    return np.where(model._cache["revolute"], mg.limit_rad, mg.limit_m)


@dataclass(frozen=True, eq=False)
class ReachabilityResult:
    """Outcome of :func:`classify_reachability`.

    Attributes:
        zone: STABLE, UNSTABLE or UNREACHABLE.
        ik: the IK result behind the verdict, the best branch (``ik.q`` is the configuration
            to use).
        reason: for UNSTABLE/UNREACHABLE, what is wrong, in words; empty for STABLE.
        unreachable_reason: the cause class for UNREACHABLE, else None.
        limit_margin: smallest distance of a joint from its limit, in the joint's unit.
        limit_joint: name of that joint.
        manipulability_ratio: ``ik.manipulability`` over the arm's typical manipulability.
        branches: how many IK branches were found (within the limits).
        stable_branches: how many of them are STABLE.
        jump: largest joint distance of ``ik.q`` from ``q_current`` (rad or m; 0 without it).
        jump_joint: the joint of that distance ("" without ``q_current``).
    """

    zone: Reachability
    ik: IKResult
    reason: str
    unreachable_reason: UnreachableReason | None
    limit_margin: float
    limit_joint: str
    manipulability_ratio: float
    branches: int = 0
    stable_branches: int = 0
    jump: float = 0.0
    jump_joint: str = ""

    @property
    def ok(self) -> bool:
        """True for STABLE: the only zone the charge cycle should move to."""
        return self.zone is Reachability.STABLE


def _task_jacobians(tools: FloatArray, Js: FloatArray, task: Task) -> FloatArray:
    """Task Jacobians ``(N, m, n)`` of tool poses and geometric Jacobians (batched)."""
    if task is Task.POSE:
        return Js
    if task is Task.POSITION:
        return Js[:, :3]
    xy = np.swapaxes(tools[:, :3, :2], 1, 2)  # rows: tool x and y
    return np.concatenate([Js[:, :3], xy @ Js[:, 3:]], axis=1)


def _batch_manipulability(Jt: FloatArray) -> FloatArray:
    """Yoshikawa manipulability of Jacobians ``(N, m, n)``: √det of the smaller Gram matrix."""
    m, n = Jt.shape[1:]
    if m == n:
        return np.asarray(np.abs(np.linalg.det(Jt)))
    JtT = np.swapaxes(Jt, 1, 2)
    G = Jt @ JtT if m < n else JtT @ Jt
    return np.asarray(np.sqrt(np.abs(np.linalg.det(G))))


def typical_manipulability(
    model: ArmModel, task: Task | None = None, samples: int = 8192, seed: int = 12345
) -> float:
    """A well-conditioned manipulability of the arm: the 90th percentile of the task
    Jacobian's manipulability over the joint space within the limits.

    The reference :func:`classify_reachability` measures "near singular" against; computed
    once per model, task, sample count and seed, then cached. The joints are a scrambled Sobol
    sequence (``samples`` rounded up to a power of two), whose percentile converges far faster
    than independent draws': two seeds agree within 1 % on the shipped arms.
    """
    tk = task or default_task(model)
    key = f"w_typ:{tk.value}:{samples}:{seed}"
    if key not in model._cache:
        from scipy.stats import qmc  # only here: importing scipy.stats costs a tenth of a second

        U = qmc.Sobol(model.dof, scramble=True, seed=seed).random_base2(
            max(1, math.ceil(math.log2(samples)))
        )
        lo, hi = model._cache["lower"], model._cache["upper"]
        ws = []
        for start in range(0, len(U), 4096):
            tools, Js = model._fk_jac(lo + (hi - lo) * U[start : start + 4096])
            ws.append(_batch_manipulability(_task_jacobians(tools, Js, tk)))
        model._cache[key] = float(np.percentile(np.concatenate(ws), 90.0))
    return float(model._cache[key])


def _unlimited(model: ArmModel) -> ArmModel:
    """The same geometry with every limit opened wide (for diagnosing limit failures)."""
    key = "unlimited"
    if key not in model._cache:
        joints = []
        for j in model.joints:
            if j.type is JointType.REVOLUTE:
                lo, hi = -math.pi, math.pi  # with wrapping, every angle
            else:
                span = j.upper - j.lower
                lo, hi = j.lower - 10.0 * span, j.upper + 10.0 * span
            joints.append(
                Joint(j.name, j.type, j.origin, j.axis, lo, hi, j.max_velocity, j.max_acceleration)
            )
        model._cache[key] = ArmModel(
            name=f"{model.name} (unlimited)",
            joints=tuple(joints),
            T_flange_tool=model.T_flange_tool,
            solver=model.solver,
        )
    result: ArmModel = model._cache[key]
    return result


def classify_reachability(
    model: ArmModel,
    T_target: ArrayLike,
    q_current: ArrayLike | None = None,
    *,
    task: Task | None = None,
    margins: ReachabilityMargins | None = None,
    options: IKOptions | None = None,
    max_jump: float | None = None,
) -> ReachabilityResult:
    """Classify a target tool pose as STABLE, UNSTABLE or UNREACHABLE (paper 001's zones),
    judged on the best of all its IK branches (:func:`ik_branches`).

    A branch is STABLE when every joint is at least ``margins.limit_rad``/``limit_m`` from its
    limits and the manipulability is at least ``margins.min_manipulability_ratio`` of the arm's
    typical value; UNSTABLE when one of those is missed. The pose takes the zone of the best
    branch: STABLE ones first; then those within ``max_jump`` of ``q_current`` (largest joint
    distance); then the least cost: distance from ``q_current`` plus the margin and
    manipulability weights of ``margins``. So a pose is UNSTABLE only when no branch is
    STABLE. UNREACHABLE: no branch at all; the reason says whether the position is out of
    reach, the orientation (or approach direction) is not achievable there, or only joint
    positions outside the limits would do.

    Args:
        model: the arm.
        T_target: target tool pose in the arm base frame (4×4, m).
        q_current: current joints (n,), the first IK seed and the "nearest" reference.
        task: as for :func:`solve_ik`.
        margins: thresholds and weights; defaults to :class:`ReachabilityMargins`.
        options: IK settings.
        max_jump: branches further than this from ``q_current`` (rad or m, any one joint)
            come after those within it of the same zone; the result's ``jump`` says how far
            the chosen one is (refusing it is the caller's business).

    Raises:
        ValueError: if ``T_target`` is not 4×4 or ``q_current`` has the wrong length.
    """
    mg = margins or ReachabilityMargins()
    opts = options or IKOptions()
    Tt, qc, tk, ref = _prepare(model, T_target, q_current, task)
    need = _need(model, mg)
    wanted = max(opts.solutions_wanted, opts.branch_solutions)
    branches, failure, confirmed = _all_branches(model, Tt, qc, tk, ref, opts, need, wanted)
    w_typ = max(typical_manipulability(model, tk), 1e-300)
    lower, upper = model._cache["lower"], model._cache["upper"]

    if branches:
        scored = []
        for b in branches:
            r = _result(model, Tt, tk, b)
            dist = np.minimum(b.q - lower, upper - b.q)
            ratio = r.manipulability / w_typ
            comfort = float(np.min(dist / need)) if np.all(need > 0) else math.inf
            stable = comfort >= 1.0 and ratio >= mg.min_manipulability_ratio
            step = np.abs(b.q - ref)
            far = qc is not None and max_jump is not None and float(np.max(step)) > max_jump
            cost = (
                float(np.linalg.norm(step))
                + mg.limit_weight_rad * max(0.0, 1.0 - 0.5 * comfort)
                + mg.manipulability_weight_rad * max(0.0, 1.0 - ratio)
            )
            scored.append(((not stable, far, cost), r, dist, ratio, step))
        (unstable, _, _), ik, dist, ratio, step = min(scored, key=lambda s: s[0])
        n_stable = sum(1 for s in scored if not s[0][0])
        worst = int(np.argmin(dist / need))
        jj = int(np.argmax(step))
        problems = []
        for i in np.flatnonzero(dist < need):
            j = model.joints[i]
            side = "lower" if ik.q[i] - j.lower < j.upper - ik.q[i] else "upper"
            problems.append(f"joint {j.name!r} is {dist[i]:.4g} {j.unit} from its {side} limit")
        if ratio < mg.min_manipulability_ratio:
            problems.append(
                f"near a singularity: manipulability {ratio:.3g} of typical "
                f"(< {mg.min_manipulability_ratio:g})"
            )
        if unstable:
            problems.append(f"no STABLE branch among {len(branches)}")
        return ReachabilityResult(
            Reachability.UNSTABLE if unstable else Reachability.STABLE,
            ik,
            "; ".join(problems) if unstable else "",
            None,
            float(dist[worst]),
            model.joints[worst].name,
            ratio,
            branches=len(branches),
            stable_branches=n_stable,
            jump=float(step[jj]) if qc is not None else 0.0,
            jump_joint=model.joints[jj].name if qc is not None else "",
        )

    assert failure is not None
    ik = failure
    dist = np.minimum(ik.q - lower, upper - ik.q)
    worst = int(np.argmin(dist / need))
    why, text = _unreachable_why(model, Tt, qc, tk, opts, ik, confirmed)
    return ReachabilityResult(
        Reachability.UNREACHABLE,
        ik,
        f"{text}; {ik.reason}",
        why,
        float(dist[worst]),
        model.joints[worst].name,
        ik.manipulability / w_typ,
    )


def _unreachable_why(
    model: ArmModel,
    Tt: FloatArray,
    qc: FloatArray | None,
    tk: Task,
    opts: IKOptions,
    ik: IKResult,
    confirmed: int,
) -> tuple[UnreachableReason, str]:
    """Why no branch was found, cheapest explanation first."""
    beyond = "reachable only beyond the joint limits"
    if confirmed > 0:  # the closed form reached it, the limits admit none of its branches
        return UnreachableReason.JOINT_LIMITS, f"{beyond} ({confirmed} branches)"
    free = _unlimited(model)
    if confirmed < 0:  # numeric chain: try it with the limits opened
        ik_free = solve_ik(free, Tt, None if qc is None else free.clip(qc), task=tk, options=opts)
        if ik_free.success:
            return UnreachableReason.JOINT_LIMITS, beyond
    ik_pos = solve_ik(free, Tt, None, task=Task.POSITION, options=opts)
    if ik_pos.success:
        what = "approach direction" if tk is Task.POSITION_APPROACH else "orientation"
        return UnreachableReason.ORIENTATION, (
            f"the position is reachable but not with this {what} "
            f"(best {math.degrees(ik.orientation_error_rad):.2f}° off)"
        )
    return (
        UnreachableReason.OUT_OF_REACH,
        f"out of reach (best {ik_pos.position_error_m * 1e3:.1f} mm short)",
    )


# --------------------------------------------------------------------------------------------
# Joint-space trajectories
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A synchronised trapezoidal move from ``q0`` to ``q1`` along a straight joint-space line.

    All joints share one time scaling ``s(t)`` (0 → 1: accelerate, cruise, decelerate), so
    they start and arrive together and the path stays on the segment ``q0``–``q1`` — inside
    the joint limits whenever both ends are.

    Attributes:
        q0, q1: start and end joints (n,).
        duration_s: total time (s).
        t_accel_s: time of each of the acceleration and deceleration phases (s).
        s_velocity: peak ``ds/dt`` (1/s).
        s_acceleration: ``d²s/dt²`` during the ramps (1/s²).
    """

    q0: FloatArray
    q1: FloatArray
    duration_s: float
    t_accel_s: float
    s_velocity: float
    s_acceleration: float

    @property
    def peak_velocity(self) -> FloatArray:
        """Peak speed of each joint (rad/s or m/s)."""
        return np.abs(self.q1 - self.q0) * self.s_velocity

    @property
    def peak_acceleration(self) -> FloatArray:
        """Peak acceleration magnitude of each joint (rad/s² or m/s²)."""
        return np.abs(self.q1 - self.q0) * self.s_acceleration

    def _s(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        T, ta, v, a = self.duration_s, self.t_accel_s, self.s_velocity, self.s_acceleration
        t = np.clip(t, 0.0, T)
        td = T - t
        s = np.where(
            t < ta,
            0.5 * a * t**2,
            np.where(td < ta, 1.0 - 0.5 * a * td**2, 0.5 * a * ta**2 + v * (t - ta)),
        )
        sd = np.where(t < ta, a * t, np.where(td < ta, a * td, v))
        sdd = np.where(t < ta, a, np.where(td < ta, -a, 0.0))
        if T == 0.0:
            s = np.ones_like(t)
            sd = np.zeros_like(t)
            sdd = np.zeros_like(t)
        return np.clip(s, 0.0, 1.0), sd, sdd

    def sample(self, t: float | ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Joint positions and velocities at time(s) ``t`` (s from the start).

        Times outside [0, duration] give the end points at rest. Returns ``(q, qd)``, each
        ``(n,)`` for a scalar ``t`` or ``(len(t), n)`` for an array.
        """
        ta = np.asarray(t, dtype=np.float64)
        s, sd, _ = self._s(np.atleast_1d(ta))
        dq = self.q1 - self.q0
        q = self.q0 + s[:, None] * dq
        # Keep rounding from stepping past the end points (and so past a limit at an end).
        q = np.clip(q, np.minimum(self.q0, self.q1), np.maximum(self.q0, self.q1))
        qd = sd[:, None] * dq
        if ta.ndim == 0:
            return q[0], qd[0]
        return q, qd

    def acceleration(self, t: float | ArrayLike) -> FloatArray:
        """Joint accelerations at time(s) ``t``, shaped as in :meth:`sample`."""
        ta = np.asarray(t, dtype=np.float64)
        _, _, sdd = self._s(np.atleast_1d(ta))
        qdd = sdd[:, None] * (self.q1 - self.q0)
        return qdd[0] if ta.ndim == 0 else qdd


def plan_trapezoid(
    q0: ArrayLike,
    q1: ArrayLike,
    v_max: ArrayLike,
    a_max: ArrayLike,
    *,
    lower: ArrayLike | None = None,
    upper: ArrayLike | None = None,
) -> Trajectory:
    """Plan the fastest synchronised trapezoidal move from ``q0`` to ``q1``.

    The joint that needs longest sets the pace; every joint's speed stays within ``v_max`` and
    its acceleration within ``a_max`` (a triangle profile where the move is too short to reach
    cruise speed).

    Args:
        q0, q1: start and end joints (n,) in rad or m.
        v_max: per-joint speed limits (n,) or a scalar, > 0.
        a_max: per-joint acceleration limits (n,) or a scalar, > 0.
        lower, upper: joint limits; if given, both ends must lie within them.

    Raises:
        ValueError: for mismatched shapes, non-positive limits, non-finite values, or an end
            point outside the given joint limits.
    """
    a0 = np.asarray(q0, dtype=np.float64).ravel()
    a1 = np.asarray(q1, dtype=np.float64).ravel()
    if a0.shape != a1.shape:
        raise ValueError(f"q0 and q1 differ in length: {a0.shape} vs {a1.shape}")
    v = np.broadcast_to(np.asarray(v_max, dtype=np.float64), a0.shape)
    a = np.broadcast_to(np.asarray(a_max, dtype=np.float64), a0.shape)
    if not (np.all(np.isfinite(a0)) and np.all(np.isfinite(a1))):
        raise ValueError("joint positions must be finite")
    if np.any(~(v > 0)) or np.any(~(a > 0)):
        raise ValueError("velocity and acceleration limits must be > 0")
    if lower is not None or upper is not None:
        lo = np.broadcast_to(
            np.asarray(-np.inf if lower is None else lower, dtype=np.float64), a0.shape
        )
        hi = np.broadcast_to(
            np.asarray(np.inf if upper is None else upper, dtype=np.float64), a0.shape
        )
        for name, qq in (("q0", a0), ("q1", a1)):
            bad = np.flatnonzero((qq < lo) | (qq > hi))
            if bad.size:
                i = int(bad[0])
                raise ValueError(f"{name}[{i}] = {qq[i]:.6g} is outside [{lo[i]:.6g}, {hi[i]:.6g}]")
    dq = np.abs(a1 - a0)
    moving = dq > 0
    if not np.any(moving):
        return Trajectory(a0, a1, 0.0, 0.0, 0.0, 0.0)
    # Limits of the common scaling s ∈ [0, 1]: the tightest joint binds.
    sv = float(np.min(v[moving] / dq[moving]))
    sa = float(np.min(a[moving] / dq[moving]))
    if sv * sv / sa >= 1.0:  # cannot reach cruise: triangle
        ta = math.sqrt(1.0 / sa)
        return Trajectory(a0, a1, 2.0 * ta, ta, sa * ta, sa)
    ta = sv / sa
    return Trajectory(a0, a1, 1.0 / sv + ta, ta, sv, sa)


def plan_joint_move(
    model: ArmModel,
    q0: ArrayLike,
    q1: ArrayLike,
    *,
    velocity_scale: float = 1.0,
    acceleration_scale: float = 1.0,
    default_acceleration: float | None = None,
) -> Trajectory:
    """Plan a trapezoidal joint move within the arm's velocity and acceleration limits.

    Args:
        model: the arm (its limits bound the move).
        q0, q1: start and end joints (n,); both must be within the position limits.
        velocity_scale: fraction (0, 1] of each joint's velocity limit to use.
        acceleration_scale: fraction (0, 1] of each joint's acceleration limit to use.
        default_acceleration: acceleration limit (rad/s² or m/s²) for joints the model gives
            none.

    Raises:
        ValueError: if a scale is outside (0, 1], an end point is outside the limits, or a
            joint has no acceleration limit and no default is given.
    """
    if not (0.0 < velocity_scale <= 1.0 and 0.0 < acceleration_scale <= 1.0):
        raise ValueError("velocity_scale and acceleration_scale must be in (0, 1]")
    acc = []
    for j in model.joints:
        if j.max_acceleration is not None:
            acc.append(j.max_acceleration)
        elif default_acceleration is not None:
            acc.append(default_acceleration)
        else:
            raise ValueError(f"{model.name}: joint {j.name!r} has no acceleration limit")
    return plan_trapezoid(
        model._check_q(q0),
        model._check_q(q1),
        model.max_velocity * velocity_scale,
        np.asarray(acc) * acceleration_scale,
        lower=model.lower,
        upper=model.upper,
    )


def joint_distance(model: ArmModel, q_a: ArrayLike, q_b: ArrayLike) -> float:
    """Largest per-joint distance between two configurations (rad or m, the joint's unit).

    Raises:
        ValueError: if either has the wrong length.
    """
    return float(np.max(np.abs(model._check_q(q_a) - model._check_q(q_b))))


def tool_error(model: ArmModel, q: ArrayLike, T_target: ArrayLike) -> tuple[float, float]:
    """Position (m) and rotation (rad) error of the tool at joints ``q`` against a target pose
    (e.g. the arm's final pose error from its joint readings).

    Raises:
        ValueError: if ``q`` has the wrong length or ``T_target`` is not 4×4.
    """
    Tt = np.asarray(T_target, dtype=np.float64)
    if Tt.shape != (4, 4):
        raise ValueError(f"T_target must be 4×4, got shape {Tt.shape}")
    T = model.fk(q)
    dT = invert(Tt) @ T
    return float(np.linalg.norm(dT[:3, 3])), float(rotation_angle(np.eye(3), dT[:3, :3]))
