"""The charge cycle: a state machine given as a table, and the work done in each state.

Forward path (ship profile, paper 000)::

    IDLE → ACQUIRE → LOCALISE → PLAN → APPROACH → PLACE → RELEASE → RETRACT → INSERT
         → CHARGING → WITHDRAW → RETRIEVE → STOW → IDLE

``abort`` runs the undo path from where the rig is (:data:`UNDO`): nothing to undo before
APPROACH; with the plug still in the gripper the arm stows it; with the plug on the platform
the arm takes it back; with the platform forward it withdraws first. A state that fails for a
reason of its own (target lost, pose rejected) runs the same undo path. A device error, or a
state that overruns its timeout, latches FAULT: every device is stopped, and ``reset`` then
``abort`` (from the held state) undoes the cycle. ``estop`` latches ESTOPPED the same way.

Every transition is journalled before the new state's work starts, and published as an event.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from rigd import devices as dev
from rigd import tracking
from rigd.config import Config
from rigd.errors import (
    CommandError,
    ConfigError,
    CycleError,
    CycleTimeout,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    JournalError,
    Latched,
    LocaliseError,
    MotionHeld,
    RigError,
)
from rigd.journal import Journal
from rigd.planner import Planner, load_arm_for, pose, pose_error, resolve_file
from rigd.safety import Latch, Safety

log = logging.getLogger("rigd.cycle")
T = TypeVar("T")

IDLE, ACQUIRE, LOCALISE, PLAN, APPROACH, PLACE, RELEASE, RETRACT = (
    "IDLE", "ACQUIRE", "LOCALISE", "PLAN", "APPROACH", "PLACE", "RELEASE", "RETRACT")
INSERT, CHARGING, WITHDRAW, RETRIEVE, STOW = ("INSERT", "CHARGING", "WITHDRAW", "RETRIEVE",
                                               "STOW")
ESTOPPED, FAULT = "ESTOPPED", "FAULT"
#: What ``status`` and events show for a rig held where a cycle stopped (its latch cleared,
#: or a restarted daemon), with ``held`` naming that state: nothing moves until ``abort``.
HELD = "HELD"

#: Forward transitions: state → next state when its work is done.
NEXT: dict[str, str] = {
    ACQUIRE: LOCALISE, LOCALISE: PLAN, PLAN: APPROACH, APPROACH: PLACE, PLACE: RELEASE,
    RELEASE: RETRACT, RETRACT: INSERT, INSERT: CHARGING, CHARGING: WITHDRAW,
    WITHDRAW: RETRIEVE, RETRIEVE: STOW, STOW: IDLE,
}

#: On abort (or a state's own failure) in a state: the first state of the undo path, by where
#: the rig is. Nothing moved before APPROACH; the plug is in the gripper until RELEASE; on the
#: platform after it; the platform is forward from INSERT to WITHDRAW. The undo path then
#: follows NEXT (WITHDRAW → RETRIEVE → STOW → IDLE).
UNDO: dict[str, str] = {
    ACQUIRE: IDLE, LOCALISE: IDLE, PLAN: IDLE,
    APPROACH: STOW, PLACE: STOW,
    RELEASE: RETRIEVE, RETRACT: RETRIEVE,
    INSERT: WITHDRAW, CHARGING: WITHDRAW, WITHDRAW: WITHDRAW,
    RETRIEVE: RETRIEVE, STOW: STOW,
}

#: States of the undo path: abort there changes nothing (the rig is already going home).
UNDO_PATH = frozenset({WITHDRAW, RETRIEVE, STOW})

STATES = (IDLE, *NEXT.keys(), ESTOPPED, FAULT, HELD)


Handler = Callable[["Cycle"], Awaitable[None]]


@dataclass(frozen=True)
class Profile:
    """A cycle profile as tables: its first state, forward and undo transitions, handlers.

    ``undo[s]`` is the first state of the undo path from ``s`` (``IDLE``: nothing to undo);
    the undo path then follows ``next``. States in ``undo_path`` are the undo path itself:
    abort there changes nothing."""

    name: str
    first: str
    next: dict[str, str]
    undo: dict[str, str]
    handlers: dict[str, Handler]
    undo_path: frozenset[str]
    #: Device sections the profile needs.
    devices: tuple[str, ...]

    @property
    def states(self) -> tuple[str, ...]:
        """Every state of the profile, IDLE first."""
        return (IDLE, *self.next)


#: Where each profile lives (imported when a config asks for it).
PROFILES: dict[str, str] = {"ship": "rigd.cycle:SHIP", "ugv": "rigd.ugv:UGV"}


def load_profile(name: str) -> Profile:
    """The profile called ``name``. Raises ConfigError for an unknown one."""
    import importlib

    try:
        module, _, attr = PROFILES[name].partition(":")
    except KeyError:
        raise ConfigError(f"unknown cycle profile {name!r} (profiles: "
                          f"{', '.join(PROFILES)})") from None
    prof = getattr(importlib.import_module(module), attr)
    assert isinstance(prof, Profile)
    return prof


@dataclass(frozen=True)
class Transition:
    """One row of the transition table."""

    source: str
    event: str
    target: str


def transition_table(profile: Profile | None = None) -> list[Transition]:
    """The whole state machine of a profile (default ship) as rows (docs and tests read it)."""
    p = profile or SHIP
    rows = [Transition(IDLE, "start", p.first)]
    rows += [Transition(s, "done", n) for s, n in p.next.items()]
    rows += [Transition(s, "abort", u) for s, u in p.undo.items()]
    rows += [Transition(s, "fail", u) for s, u in p.undo.items()]
    for s in (IDLE, *p.next):
        rows.append(Transition(s, "estop", ESTOPPED))
        rows.append(Transition(s, "fault", FAULT))
    rows.append(Transition(FAULT, "estop", ESTOPPED))
    rows.append(Transition(ESTOPPED, "reset", "IDLE or the held state"))
    rows.append(Transition(FAULT, "reset", "IDLE or the held state"))
    return rows


@dataclass
class CycleRecord:
    """Bookkeeping of the cycle in progress."""

    cycle: int
    profile: str
    t_start: float
    recovery: bool = False
    state_t: float = 0.0
    durations: dict[str, float] = field(default_factory=dict)
    faults: list[str] = field(default_factory=list)
    plan: dict[str, Any] = field(default_factory=dict)


class EventBus:
    """Fan-out of events to subscribers (bounded queues; a subscriber that lags is dropped)."""

    def __init__(self, maxsize: int = 1000) -> None:
        self._subs: set[asyncio.Queue[dict[str, Any] | None]] = set()
        self.maxsize = maxsize
        #: Counts published events (caches of derived state compare it).
        self.version = 0

    def subscribe(self) -> asyncio.Queue[dict[str, Any] | None]:
        """A new queue receiving every later event; ``None`` means it was dropped."""
        q: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue(self.maxsize)
        self._subs.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue[dict[str, Any] | None]) -> None:
        """Stop sending to ``q``."""
        self._subs.discard(q)

    def publish(self, event: dict[str, Any]) -> None:
        """Send ``event`` to every subscriber now."""
        self.version += 1
        for q in list(self._subs):
            try:
                q.put_nowait(event)
            except asyncio.QueueFull:
                self._subs.discard(q)
                q.get_nowait()
                q.put_nowait(None)


class Rig:
    """The devices of the rig as the cycle uses them: every call bounded, motion gated.

    Every call is bounded by the device's ``timeout_s`` (a second bound around the driver's
    own); a reading older than the device's ``max_age_s`` is a StaleReading fault; a motion
    command while a latch holds raises Latched.
    """

    def __init__(self, devices: dict[str, dev.Device], safety: Safety) -> None:
        self.devices = devices
        self.safety = safety

    def get(self, name: str, kind: type[T]) -> T:
        """The device ``name``, checked to be of ``kind``."""
        d = self.devices.get(name)
        if not isinstance(d, kind):
            raise CycleError("CONFIG", f"device {name} missing or not a {kind.__name__}")
        return d

    def drives(self) -> dict[str, dev.ServoDrive]:
        """Servo drives by their short name (``feed`` for ``[servo_drives.feed]``)."""
        return {n.split(".", 1)[1]: d for n, d in self.devices.items()
                if n.startswith("servo_drives.") and isinstance(d, dev.ServoDrive)}

    async def call(self, d: dev.Device, fn: Callable[[], Awaitable[T]], motion: bool = False,
                   timeout_s: float | None = None) -> T:
        """Run one device call with its bound; ``motion`` calls are refused while latched."""
        if motion:
            self.safety.check_motion()
        limit = timeout_s if timeout_s is not None else d.settings.timeout_s
        try:
            async with asyncio.timeout(limit):
                result = await fn()
        except TimeoutError:
            raise DeviceTimeout(d.name, f"no answer within {limit:.3f} s") from None
        if isinstance(result, dev.Stamped):
            result.check_age(d.name, d.settings.max_age_s)
        if motion:
            self.safety.check_motion()
        return result


class Cycle:
    """Runs charge cycles on a :class:`Rig`; reports through the journal and the event bus."""

    def __init__(self, config: Config, devices: dict[str, dev.Device], safety: Safety,
                 journal: Journal, events: EventBus) -> None:
        self.config = config
        self.cfg = config.cycle
        self.rig = Rig(devices, safety)
        self.safety = safety
        self.journal = journal
        self.events = events
        self.state = IDLE
        #: The state a latched or restarted rig stopped in, waiting for ``abort``.
        self.held: str | None = None
        self.record: CycleRecord | None = None
        self.last_cycle: int | None = None
        self.task: asyncio.Task[None] | None = None
        self.undoing = False
        self.progress: dict[str, Any] = {}
        safety.on_latch.append(self._on_latch)
        journal.on_write_error = self._journal_failed
        self._journal_faults: set[asyncio.Task[bool]] = set()
        #: Joint targets of the present plan (preplace, near, place), rad.
        self.joint_plan: dict[str, np.ndarray] = {}
        self.profile = load_profile(config.cycle.profile)
        self.planner = make_planner(config) if self.profile.name == "ship" else None
        #: Simulation only: the world's true placement error (m, rad) of the plug tip now.
        self.truth_placement: Callable[[], Awaitable[tuple[float, float] | None]] | None = None
        self.pose: dev.PoseEstimate | None = None
        #: Awaited at the entry of every state, after it is journalled (a seam for tests and
        #: tools that need the rig to pause at a known state).
        self.enter_hook: Callable[[str], Awaitable[None]] | None = None
        #: The plate-motion estimate, its vision watch and the tracker (rigd/tracking.py).
        self.motion = tracking.MotionContext(self)

    # -- commands -------------------------------------------------------------------------
    @property
    def shown_state(self) -> str:
        """The state as the socket reports it: ESTOPPED/FAULT while latched, HELD while the
        rig waits where a cycle stopped (``held`` says where), else the cycle's state."""
        if self.safety.latch is not None:
            return ESTOPPED if self.safety.latch.kind == "estop" else FAULT
        if self.held is not None:
            return HELD
        return self.state

    @property
    def running(self) -> bool:
        """Whether a cycle task is running."""
        return self.task is not None and not self.task.done()

    async def start(self, profile: str) -> int:
        """Start a cycle. Raises CommandError (busy, latched, not home, bad profile)."""
        if self.safety.latch is not None:
            raise Latched(f"{self.safety.latch.kind} latched ({self.safety.latch.reason}): "
                          "reset first")
        if self.held is not None:
            raise CommandError("not_home", f"the rig stopped in {self.held}: abort first to "
                               "bring it home")
        if self.running and self.state == IDLE and self.task is not None:
            # the last cycle is home and only writing its record: let it finish
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.wait_for(asyncio.shield(self.task), 5.0)
        if self.running or self.state != IDLE:
            raise CommandError("busy", f"a cycle is running (state {self.state})")
        if profile != self.cfg.profile:
            raise CommandError("bad_args", f"profile {profile!r} is not configured "
                               f"(this station runs {self.cfg.profile!r})")
        if self.planner is not None:
            self.motion.check_start()
        cycle = await self.journal.begin_cycle(profile)
        if self.safety.latch is not None or self.running or self.held is not None:
            # an estop (or another start) came in while the journal was writing
            reason = (self.safety.latch.reason if self.safety.latch is not None
                      else "another command moved the rig first")
            await self.journal.end_cycle(cycle, "estopped" if self.safety.latch is not None
                                         else "aborted", reason, {}, [])
            raise Latched(f"not started: {reason}")
        self.record = CycleRecord(cycle, profile, time.monotonic())
        self.undoing = False
        # the first transition is made (journalled and published) before the reply, so a
        # client that polls ``status`` after an accepted start sees the cycle, never IDLE
        first = self.profile.first
        await self._enter(first, "start command", hook=False)
        if self.safety.latch is not None:
            raise Latched(f"started, then {self.safety.latch.kind} latched: "
                          f"{self.safety.latch.reason}")
        self.task = asyncio.create_task(self._run(first, "start command", entered=True),
                                        name=f"cycle-{cycle}")
        return cycle

    async def abort(self, reason: str = "abort command") -> dict[str, Any]:
        """Run the undo path from where the rig is. Raises CommandError if latched."""
        if self.safety.latch is not None:
            raise Latched(f"{self.safety.latch.kind} latched: reset first, then abort")
        if self.held is not None:
            held = self.held
            # journalled first: a refused write must leave the rig held, not home
            cycle = await self.journal.begin_cycle(f"{self.cfg.profile}:recovery")
            self.held = None
            self.record = CycleRecord(cycle, f"{self.cfg.profile}:recovery", time.monotonic(),
                                      recovery=True)
            self.undoing = True
            self.state = held
            self.task = asyncio.create_task(self._run(self.profile.undo[held],
                                                      f"{reason} (from held {held})"),
                                            name=f"recovery-{cycle}")
            return {"undo_from": held, "cycle": cycle}
        if not self.running:
            return {"undo_from": None, "note": "no cycle is running"}
        if self.undoing:
            return {"undo_from": self.state, "note": "already returning home"}
        await self._switch_to_undo(reason)
        return {"undo_from": self.state}

    async def _switch_to_undo(self, reason: str) -> None:
        state = self.state
        assert self.task is not None
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        if self.safety.latch is not None:
            return
        self.undoing = True
        if self.record is not None:
            self.record.faults.append(f"abort in {state}: {reason}")
        self.task = asyncio.create_task(self._run(self.profile.undo[state],
                                                  f"{reason} in {state}"),
                                        name=f"undo-{self.record.cycle if self.record else 0}")

    def _on_latch(self, latch: Latch) -> None:
        """A latch set: cancel the work at once (devices are being stopped by Safety)."""
        if (self.task is not None and not self.task.done()
                and self.task is not asyncio.current_task()):
            self.task.cancel()  # the cycle's own failure ends its task by returning
        if self.state != IDLE:
            self.held = self.state
        kind = ESTOPPED if latch.kind == "estop" else FAULT
        self._emit(kind, latch.reason, prev=self.state)
        rec = self.record
        if rec is not None:
            self.record = None
            self.last_cycle = rec.cycle  # before the state row below is written
            self._finish_nowait(rec, "estopped" if latch.kind == "estop" else "fault",
                                latch.reason)
        self._journal_state_nowait()

    def after_reset(self, cleared: Latch) -> None:
        """Latch ``cleared``: back to IDLE, or HELD where the cycle stopped."""
        self.state = self.held if self.held is not None else IDLE
        self._emit(self.shown_state, "reset", prev=ESTOPPED if cleared.kind == "estop"
                   else FAULT, held=self.held)
        self._journal_state_nowait()

    # -- the runner -----------------------------------------------------------------------
    async def _run(self, first: str, reason: str, entered: bool = False) -> None:
        """Run the states from ``first`` until IDLE; ``entered``: ``first`` was already
        entered (journalled and published) by :meth:`start`, only its hook is left."""
        state = first
        why = reason
        try:
            while state != IDLE:
                if entered:
                    entered = False
                    if self.enter_hook is not None:
                        await self.enter_hook(state)
                else:
                    await self._enter(state, why)
                handler = self.profile.handlers[state]
                limit = self.cfg.timeout(state)
                bound = asyncio.timeout(limit)
                try:
                    async with bound:
                        await handler(self)
                except TimeoutError:
                    if not bound.expired():
                        raise  # a device's own timeout (DeviceTimeout), not the state's
                    raise CycleTimeout(state, f"did not finish within {limit:.1f} s") from None
                why = "done"
                state = self.profile.next[state]
            await self._enter(IDLE, why)
            rec = self.record
            self.record = None
            if rec is not None:
                outcome = "aborted" if (self.undoing or rec.recovery) else "completed"
                await self._finish(rec, outcome, reason if outcome == "aborted" else "")
            self.undoing = False
        except asyncio.CancelledError:
            raise
        except Latched:
            return  # the latch did the stopping and the bookkeeping
        except (DeviceError, CycleError, LocaliseError) as exc:
            await self._failed(state, exc)
        except JournalError as exc:
            # where the rig is can no longer be recorded: stop it, with the journal's words
            await self.safety.fault("journal", str(exc), state)
        except Exception as exc:  # a bug must still end in a stopped rig
            log.exception("internal error in %s", state)
            await self.safety.fault(None, f"internal error in {state}: {exc!r}", state)

    async def _failed(self, state: str, exc: RigError) -> None:
        if isinstance(exc, MotionHeld):
            await self._hold(state, exc)
            return
        is_device = isinstance(exc, DeviceError)
        timed_out = isinstance(exc, CycleTimeout)
        if is_device or timed_out or self.undoing or self.profile.undo[state] == state:
            device = exc.device if isinstance(exc, DeviceError) else None
            await self.safety.fault(device, str(exc), state)
            return
        # the state failed for a reason of its own: undo from where the rig is
        log.warning("%s failed: %s; returning home", state, exc)
        if self.record is not None:
            self.record.faults.append(str(exc))
        self.undoing = True
        self.task = asyncio.create_task(self._run(self.profile.undo[state],
                                                  f"{state} failed: {exc}"))

    async def _hold(self, state: str, exc: MotionHeld) -> None:
        """End the cycle held in ``state`` (its handler put the arm safe): nothing moves until
        ``abort`` runs the state's undo path again."""
        log.warning("%s: held: %s", state, exc)
        rec = self.record
        self.record = None
        self.held = state
        self.undoing = False
        if rec is not None:
            rec.faults.append(str(exc))
            self.last_cycle = rec.cycle
        await self.journal.set_state(state, self.last_cycle, None, self.held)
        self._emit(HELD, str(exc), prev=state, held=state)
        if rec is not None:
            await self._finish(rec, "aborted", str(exc))

    async def _enter(self, state: str, reason: str, hook: bool = True) -> None:
        prev = self.state
        now = time.monotonic()
        rec = self.record
        if rec is not None and prev != IDLE and rec.state_t:
            rec.durations[prev] = rec.durations.get(prev, 0.0) + now - rec.state_t
        if rec is not None:
            rec.state_t = now
        self.state = state
        self.progress = {}
        cycle = rec.cycle if rec else None
        await self.journal.transition(cycle, prev, state, reason)
        await self.journal.set_state(state, cycle, None, self.held)
        self._emit(state, reason, prev=prev)
        if hook and self.enter_hook is not None:
            await self.enter_hook(state)

    def _emit(self, state: str, reason: str, prev: str | None = None, **extra: Any) -> None:
        rec = self.record
        ev: dict[str, Any] = {"event": "state", "state": state, "prev": prev,
                              "cycle": rec.cycle if rec else self.last_cycle,
                              "t": round(time.monotonic(), 4), "reason": reason}
        if rec is not None:
            ev["elapsed_s"] = round(time.monotonic() - rec.t_start, 3)
        ev.update(extra)
        self.events.publish(ev)

    def emit_progress(self, **detail: Any) -> None:
        """Publish a progress event of the present state (and keep it for ``status``)."""
        self.progress = detail
        rec = self.record
        self.events.publish({"event": "progress", "state": self.state,
                             "cycle": rec.cycle if rec else None,
                             "t": round(time.monotonic(), 4), **detail})

    async def _finish(self, rec: CycleRecord, outcome: str, reason: str) -> None:
        self.last_cycle = rec.cycle
        await self.journal.end_cycle(rec.cycle, outcome, reason, rec.durations, rec.faults,
                                     rec.plan)
        self.events.publish({"event": "cycle", "cycle": rec.cycle, "outcome": outcome,
                             "reason": reason, "t": round(time.monotonic(), 4),
                             "duration_s": round(time.monotonic() - rec.t_start, 3)})

    def _finish_nowait(self, rec: CycleRecord, outcome: str, reason: str) -> None:
        task = asyncio.ensure_future(self._finish(rec, outcome, reason))
        self.journal.track(task)

    def _journal_failed(self, exc: JournalError) -> None:
        """A fire-and-forget journal write failed (logged by the journal): latch FAULT on
        device ``journal`` unless a latch holds already."""
        if self.safety.latch is not None:
            return
        task = asyncio.ensure_future(self.safety.fault("journal", str(exc),
                                                       self.state if self.state != IDLE
                                                       else None))
        self._journal_faults.add(task)
        task.add_done_callback(self._journal_faults.discard)

    def _journal_state_nowait(self) -> None:
        latched = self.safety.latch.as_dict() if self.safety.latch else None
        task = asyncio.ensure_future(self.journal.set_state(self.state, self.last_cycle,
                                                            latched, self.held))
        self.journal.track(task)

    # -- helpers used by the state handlers ------------------------------------------------
    async def sleep(self) -> None:
        """One poll period."""
        await asyncio.sleep(self.cfg.poll_period_s)

    async def fresh_frame(self) -> tuple[dev.Frame, dev.CameraIntrinsics]:
        """A frame from the camera, refused if older than ``max_frame_age_s``."""
        cam = self.rig.get("camera", dev.Camera)
        frame = await self.rig.call(cam, cam.capture, timeout_s=cam.settings.timeout_s + 1.0)
        age = frame.age()
        if age > self.cfg.max_frame_age_s:
            raise CycleError(self.state, f"camera frame is {age:.3f} s old "
                             f"(limit {self.cfg.max_frame_age_s} s)")
        return frame, cam.intrinsics()

    async def read_q(self) -> np.ndarray:
        """Present arm joints (rad)."""
        arm = self.rig.get("arm", dev.Arm)
        js = await self.rig.call(arm, arm.read_joints)
        return np.asarray(js.positions, dtype=np.float64)

    async def move_arm(self, joints: tuple[float, ...] | np.ndarray,
                       planner: Planner | None = None,
                       tolerance_rad: float | None = None) -> None:
        """Move the arm to ``joints`` along a synchronised trapezoidal joint trajectory.

        Setpoints are streamed every poll period slightly ahead of time, each with the
        trajectory's speed as the joints' speed cap; no setpoint lies outside the joint limits
        (both ends are inside and the box of limits is convex). Returns when the arm is within
        ``tolerance_rad`` (default ``[plan] joint_tolerance_rad``) of the goal and still.
        ``planner`` defaults to the ship profile's. Raises CycleError (move refused) and
        DeviceError."""
        arm = self.rig.get("arm", dev.Arm)
        planner = planner or self.planner
        if tolerance_rad is None:
            assert self.config.plan is not None
            tolerance_rad = self.config.plan.joint_tolerance_rad
        assert planner is not None
        goal = np.asarray(joints, dtype=np.float64)
        q0 = await self.read_q()
        try:
            traj = planner.trajectory(q0, goal)
        except ValueError as exc:
            raise CycleError(self.state, f"arm move refused: {exc}") from None
        vmax = planner.model.max_velocity
        t0 = time.monotonic()
        lead = 2 * self.cfg.poll_period_s
        while True:
            t = time.monotonic() - t0
            q, qd = traj.sample(min(t + lead, traj.duration_s))
            caps = np.clip(np.abs(qd) * 1.3 + 0.05, 0.05, vmax)
            await self.rig.call(arm, functools.partial(arm.move_joints, tuple(map(float, q)),
                                                       tuple(map(float, caps))), motion=True)
            if t + lead >= traj.duration_s:
                break
            self.emit_progress(move_s=round(t, 2), of_s=round(traj.duration_s, 2))
            await self.sleep()
        while True:
            js = await self.rig.call(arm, arm.read_joints)
            err = float(np.max(np.abs(np.asarray(js.positions) - goal)))
            if err <= tolerance_rad and not js.moving:
                return
            await self.sleep()

    async def wait_drive(self, d: dev.ServoDrive | dev.LinearAxis, target: float) -> float:
        """Wait until a drive is in position at ``target``; returns its position.

        The displacement sensor is told the platform moves meanwhile (its frozen check)."""
        sensor = self.rig.devices.get("displacement")
        if isinstance(sensor, dev.DisplacementSensor):
            sensor.note_motion(True)
        try:
            while True:
                st = await self.rig.call(d, d.status)
                if st.alarm is not None:
                    raise DeviceFault(d.name, f"alarm {st.alarm} ({st.state})")
                if st.in_position and not st.moving and abs(st.position_m - target) < 1e-3:
                    return st.position_m
                await self.sleep()
        finally:
            if isinstance(sensor, dev.DisplacementSensor):
                sensor.note_motion(False)

    async def read_gap(self) -> float:
        """One displacement reading (m)."""
        s = self.rig.get("displacement", dev.DisplacementSensor)
        return (await self.rig.call(s, s.read)).value_m


# -- the work of each state ------------------------------------------------------------------
async def _acquire(c: Cycle) -> None:
    loc = c.rig.get("localiser", dev.Localiser)
    attempts = 0
    while True:
        frame, intr = await c.fresh_frame()
        attempts += 1
        try:
            n = await c.rig.call(loc, functools.partial(loc.detect, frame, intr))
        except LocaliseError as exc:
            c.emit_progress(attempts=attempts, last=str(exc))
            continue
        if n >= 4:
            c.emit_progress(attempts=attempts, targets=n)
            return
        c.emit_progress(attempts=attempts, targets=n)


_pose_delta = pose_error


async def _localise(c: Cycle) -> None:
    await tracking.localise(c)


async def _targets_from(c: Cycle, T_camera_plate: np.ndarray, state: str,
                        with_place: bool = True) -> dict[str, np.ndarray]:
    """Solve pre-place, near and place joints for a plate pose (each must be STABLE)."""
    assert c.planner is not None
    tg = c.planner.targets(T_camera_plate)
    q_now = await c.read_q()
    q_pre = await c.planner.solve_async(tg.preplace, q_now, "pre-place", state)
    q_near = await c.planner.solve_async(tg.near, q_pre, "near-place", state)
    out = {"preplace": q_pre, "near": q_near, "T_place": tg.place}
    if with_place:
        out["place"] = await c.planner.solve_async(tg.place, q_near, "place", state)
    return out


async def _plan(c: Cycle) -> None:
    est = c.pose
    if est is None:
        raise CycleError(PLAN, "no localised pose")
    c.joint_plan = await _targets_from(c, est.T_camera_plate, PLAN)
    tracking.check_reach(c, PLAN)
    if c.record is not None:
        T = c.joint_plan["T_place"]
        c.record.plan["place_xyz_m"] = np.round(T[:3, 3], 5).tolist()
        c.record.plan["place_joints_rad"] = np.round(c.joint_plan["place"], 5).tolist()


async def _approach(c: Cycle) -> None:
    await c.move_arm(c.joint_plan["preplace"])


async def _place(c: Cycle) -> None:
    await tracking.place(c)


async def _release(c: Cycle) -> None:
    await tracking.release(c)


async def _retract(c: Cycle) -> None:
    await tracking.retract(c)


async def _insert(c: Cycle) -> None:
    p = c.config.platform
    drives = c.rig.drives()
    for name, d in drives.items():
        await c.rig.call(d, functools.partial(d.move_to, p.connect_positions_m[name],
                                              p.drive_speed_m_s), motion=True)
    for name, d in drives.items():
        await c.wait_drive(d, p.connect_positions_m[name])
    axis = c.rig.get("linear_axis", dev.LinearAxis)
    await c.rig.call(axis, axis.enable, motion=True)
    c.motion.check_envelope(INSERT)
    # closed loop on the displacement sensor: step the axis by the measured gap
    for _ in range(c.config.platform.insert_steps):
        c.motion.check_envelope(INSERT)
        gap = await c.read_gap()
        error = gap - p.seated_m
        c.emit_progress(gap_mm=round(gap * 1e3, 3))
        if abs(error) <= p.seated_tolerance_m:
            return
        st = await c.rig.call(axis, axis.status)
        target = st.position_m + error
        if not p.axis_home_m <= target <= p.axis_limit_m:
            raise CycleError(INSERT, f"socket out of reach: the axis would need "
                             f"{target * 1e3:.2f} mm (limit {p.axis_limit_m * 1e3:.2f} mm)")
        await c.rig.call(axis, functools.partial(axis.move_to, target, p.axis_speed_m_s),
                         motion=True)
        moved_from = gap
        await c.wait_drive(axis, target)
        after = await c.read_gap()
        if abs(target - st.position_m) > 0.002 and abs(after - moved_from) < 0.0005:
            raise DeviceFault("displacement", f"reading frozen at {after * 1e3:.2f} mm while the "
                              f"axis moved {abs(target - st.position_m) * 1e3:.1f} mm")
    gap = await c.read_gap()
    if abs(gap - p.seated_m) > p.seated_tolerance_m:
        raise CycleError(INSERT, f"plug not seated after {p.insert_steps} steps: gap "
                         f"{gap * 1e3:.2f} mm")


async def _charging(c: Cycle) -> None:
    p = c.config.platform
    ch = c.rig.get("charger", dev.Charger)
    await c.rig.call(ch, ch.start_charge, motion=True)
    while True:
        c.motion.check_envelope(CHARGING)
        gap = await c.read_gap()
        if abs(gap - p.seated_m) > p.drift_limit_m:
            raise DeviceFault("displacement", f"plug drifted {abs(gap - p.seated_m) * 1e3:.2f} mm "
                              f"from seated (limit {p.drift_limit_m * 1e3:.2f} mm): the ship moved")
        st = await c.rig.call(ch, ch.status)
        if st.fault:
            raise DeviceFault(ch.name, st.fault)
        c.emit_progress(energy_kwh=round(st.energy_j / 3.6e6, 4), gap_mm=round(gap * 1e3, 3))
        if st.complete:
            await c.rig.call(ch, ch.stop_charge)
            if c.record is not None:
                c.record.plan["energy_kwh"] = round(st.energy_j / 3.6e6, 4)
            return
        await c.sleep()


async def _withdraw(c: Cycle) -> None:
    p = c.config.platform
    ch = c.rig.get("charger", dev.Charger)
    await c.rig.call(ch, ch.stop_charge)
    axis = c.rig.get("linear_axis", dev.LinearAxis)
    st = await c.rig.call(axis, axis.status)
    if not st.enabled:
        await c.rig.call(axis, axis.enable, motion=True)
    await c.rig.call(axis, functools.partial(axis.move_to, p.axis_home_m, p.axis_speed_m_s),
                     motion=True)
    await c.wait_drive(axis, p.axis_home_m)
    await c.rig.call(axis, axis.disable)
    drives = c.rig.drives()
    for name, d in drives.items():
        await c.rig.call(d, functools.partial(d.move_to, p.home_positions_m[name],
                                              p.drive_speed_m_s), motion=True)
    for name, d in drives.items():
        await c.wait_drive(d, p.home_positions_m[name])


async def _retrieve(c: Cycle) -> None:
    await tracking.retrieve(c)


async def _stow(c: Cycle) -> None:
    await tracking.stow_arm(c)


def make_planner(config: Config) -> Planner | None:
    """The IK planner of ``[plan]``, with the arm model's limits cut to the arm device's."""
    plan = config.plan
    if plan is None:
        return None
    from rigd.calibration.hand_eye import load_hand_eye
    from rigd.kinematics import ReachabilityMargins

    model = load_arm_for(config, plan.arm_file, "[plan] arm_file")
    T_hand_eye = load_hand_eye(resolve_file(plan.hand_eye_file, config.path, "rigd.calibration",
                                            "[plan] hand_eye_file"))
    return Planner(model, T_hand_eye, pose(plan.place_xyz_m, plan.place_rpy_rad),
                   plan.preplace_distance_m, plan.correction_distance_m,
                   ReachabilityMargins(limit_rad=plan.limit_margin_rad,
                                       min_manipulability_ratio=plan.min_manipulability_ratio,
                                       limit_weight_rad=plan.branch_limit_weight_rad,
                                       manipulability_weight_rad=(
                                           plan.branch_manipulability_weight_rad)),
                   plan.velocity_scale, plan.acceleration_scale,
                   max_joint_jump_rad=plan.max_joint_jump_rad)


HANDLERS: dict[str, Callable[[Cycle], Awaitable[None]]] = {
    ACQUIRE: _acquire, LOCALISE: _localise, PLAN: _plan, APPROACH: _approach, PLACE: _place,
    RELEASE: _release, RETRACT: _retract, INSERT: _insert, CHARGING: _charging,
    WITHDRAW: _withdraw, RETRIEVE: _retrieve, STOW: _stow,
}

SHIP = Profile("ship", ACQUIRE, NEXT, UNDO, HANDLERS, UNDO_PATH,
               ("arm", "gripper", "camera", "localiser", "linear_axis", "displacement",
                "charger"))

