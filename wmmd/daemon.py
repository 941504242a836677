"""The daemon: its states and one cycle at a time (the application runs the cycles and
owns their sinks: wmmd/app.py).

One cycle, in this order and no other::

    driver.read → safety supervisor → reference (trajectory) → controller
                → supervisor (command) → driver.write → the cycle to the sinks

The control thread does nothing else: requests from other threads (commands, signals;
wmmd/requests.py) arrive through a queue drained at the start of a cycle; records leave
through sinks that only enqueue.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import (
    Driver,
    DriverError,
    FaultEvent,
    FaultKind,
    FloatArray,
    LifecycleState,
    Notice,
    Pose2D,
    Snapshot,
)
from wmmd.autoreset import AutoReset
from wmmd.control.base import Controller, ControlOutput, JointLayout, Learning, Retunable
from wmmd.plan.moves import (
    Chain,
    Hold,
    KinematicLimits,
    PlanningError,
    RuckigMove,
    Sample,
    Trajectory,
)
from wmmd.records import Event
from wmmd.reload import ConfigDiff
from wmmd.requests import Request, RequestError, StartTask, Stop
from wmmd.safety import Supervisor, Violation
from wmmd.signals import Flag
from wmmd.sinks import ControlCall, Cycle
from wmmd.states import DaemonState, StateMachine, TransitionError
from wmmd.timeline import Timeline

if TYPE_CHECKING:
    from wmmd.options import WmmdConfig

logger = logging.getLogger(__name__)

S = DaemonState


@dataclass(frozen=True)
class TaskPlan:
    """A task the daemon can run: a builder of its trajectory from the start position
    (rad, driver order) and the platform's odometry pose there."""

    name: str
    build: Callable[[FloatArray, Pose2D], Trajectory]


class Daemon:
    """Owns the driver, supervisor, controller and the daemon state; one cycle per call
    of ``read`` / ``update`` / ``write`` (the application's loop runs them: wmmd/app.py).
    ``events`` takes every event (state changes, faults, refused requests).

    About 360 lines, over the ~300 of the rest: the state machine's actions (hold, stop,
    fault, reset, contain) and the requests' motions all change the cycle's own state
    (snapshot, reference, output), so they stay with the cycle; what has a job of its own
    is apart (the timeline: wmmd/timeline.py; the requests: wmmd/requests.py; the status:
    wmmd/app.py); half the lines are docstrings."""

    def __init__(self, driver: Driver, controller: Controller, supervisor: Supervisor,
                 limits: KinematicLimits, tasks: dict[str, TaskPlan], *, period_s: float,
                 events: Callable[[Event], None], on_violation: str = "hold",
                 teleop_timeout_s: float = 0.5, auto_reset: AutoReset | None = None) -> None:
        self.driver = driver
        self.controller = controller
        self.supervisor = supervisor
        self.limits = limits
        self.tasks = tasks
        self.period = period_s
        self.on_violation = on_violation
        self.layout = JointLayout(driver.joints)
        self.teleop_timeout = teleop_timeout_s
        self.wheels = driver.wheels
        self.sm = StateMachine()
        self.laps_left = 0
        """Further runs of the task after the current one (autostart's repetitions)."""
        self._events = events
        self.last_violation: Violation | None = None
        self._violation_hold = False
        """In HOLD since a safety violation (until a motion or a reset): nothing is learned."""
        self.task_name = ""
        self._requests: queue.SimpleQueue[Request] = queue.SimpleQueue()
        self._shutdown = Flag()  # set by request_shutdown (any thread, signal handlers)
        self._n = len(driver.joints)
        self.timeline = Timeline(self._n, period_s)
        self._snap: Snapshot | None = None
        self._ref = Sample(np.zeros(self._n), np.zeros(self._n), np.zeros(self._n))
        self._out: ControlOutput | None = None
        self._call: ControlCall | None = None  # the controller's call of this cycle
        self._t_start: float | None = None
        self._tracked: FloatArray | None = None  # this cycle's error (rad), when tracked
        self._in_lap = False
        self._lap_started = self._lap_ended = False
        self.exceptions = 0
        """Exceptions contained so far (see :meth:`contain`)."""
        self._contained: set[tuple[str, str]] = set()
        self.auto_reset = auto_reset
        """The automatic-reset policy (``recovery.auto``; None: off)."""
        self.blocking_hooks: list[Callable[[float | None], None]] = []
        """Told, in the control thread, the longest (s) a driver call is about to keep the
        cycle waiting (a reset), then None once it returns (the systemd watchdog's)."""

    # -- life ------------------------------------------------------------------------
    @property
    def state(self) -> DaemonState:
        """The daemon's state."""
        return self.sm.state

    @property
    def trajectory(self) -> Trajectory:
        """The reference being followed (a Hold when holding)."""
        return self.timeline.trajectory

    @property
    def trajectory_time(self) -> float:
        """Reference time since the current reference started (s; wmmd/timeline.py)."""
        return self.timeline.time

    @property
    def last_snapshot(self) -> Snapshot | None:
        """The snapshot of the latest cycle (None before the first)."""
        return self._snap

    @property
    def elapsed(self) -> float:
        """Driver time since the first cycle (s)."""
        if self._snap is None or self._t_start is None:
            return 0.0
        return self._snap.t - self._t_start

    def start(self) -> None:
        """Configure and activate the drives, then HOLD at the measured position."""
        if self.driver.state is LifecycleState.UNCONFIGURED:
            self.driver.configure()
        self._activate_into_hold("start-up")

    def request_shutdown(self) -> None:
        """Ask for a controlled stop and exit; any thread, safe in a signal handler: it
        only sets a flag, which each cycle's :meth:`read` turns into a Stop while a task
        runs (so that a task started after the request is stopped too)."""
        self._shutdown.set()

    def close(self) -> None:
        """Leave the drives disabled and release the driver; idempotent. From ACTIVE the
        drives are deactivated first (operation disabled, shut down: brakes on), then the
        driver's shutdown disables them and closes the bus, also when the deactivation
        failed (its error is raised after). A fault met on the way shows as FAULT."""
        try:
            self._deactivate()
            self._follow_driver_fault()
        finally:
            self.driver.shutdown()

    @property
    def shutdown_requested(self) -> bool:
        """True once a controlled stop and exit was asked for."""
        return self._shutdown.is_set()

    def reconfigure(self, cfg: WmmdConfig, diff: ConfigDiff) -> None:
        """Apply a reloaded configuration's live changes; control thread, at a cycle
        boundary. All or nothing: raises ValueError, changing nothing, when a change
        cannot apply to the running parts."""
        supervisor = self.supervisor
        if diff.touches("safety"):
            supervisor = Supervisor(self.driver.joints, cfg.safety)
        if diff.touches("controller"):
            if not isinstance(self.controller, Retunable):
                raise ValueError(f"controller {self.controller.name} takes no new gains")
            self.controller.retune(cfg.controller)  # checks before it changes anything
        self.supervisor = supervisor
        self.on_violation = cfg.safety.on_violation
        self.teleop_timeout = cfg.telemetry.commands.teleop_timeout_s

    def submit(self, request: Request) -> None:
        """Queue a request for the next cycle boundary after checking it can apply now.

        Raises RequestError naming why it cannot (unknown task, state, limits)."""
        request.check(self)
        self._requests.put(request)

    # -- the cycle -------------------------------------------------------------------
    def read(self) -> None:
        """Phase 1: take the snapshot, apply pending requests."""
        snap = self.driver.read()
        self.timeline.tick(snap.t)
        self._snap = snap
        self._tracked, self._lap_started, self._lap_ended = None, False, False
        if self._t_start is None:
            self._t_start = snap.t
        self._follow_driver_fault()
        for notice in self.driver.notices():
            self._noticed(notice)
        while True:
            try:
                request = self._requests.get_nowait()
            except queue.Empty:
                break
            self._apply(request)
        if self.auto_reset is not None and self.state is S.FAULT:
            self._auto_reset(self.auto_reset)
        if self._shutdown.is_set() and self.state is S.RUNNING:
            self._apply(Stop())

    def update(self) -> None:
        """Phase 2: supervise, sample the reference, run the controller. An exception
        raised there is contained (:meth:`contain`): the cycle commands nothing."""
        self._out = self._call = None
        if self.state not in (S.HOLD, S.RUNNING, S.STOPPING):
            return
        try:
            self._update()
        except Exception as exc:  # any bug in a controller or a reference
            self._out = None
            self.contain("the controller or its reference", exc)

    def _update(self) -> None:
        snap = self._snap
        assert snap is not None
        if self.driver.fault_pending:
            return  # every drive quick-stopped: the driver's FAULT, naming its cause, follows
        if (v := self.supervisor.check_state(snap)) is not None:
            self._violated(v, snap)
            if self.state not in (S.HOLD, S.RUNNING, S.STOPPING):
                return
        self._ref = self._reference()
        if self.state is S.RUNNING:
            self._in_lap = self.timeline.time >= getattr(self.trajectory, "task_start", 0.0)
            self._tracked = self._ref.q - snap.position
        if (v := self.supervisor.check_following(snap.position, self._ref.q)) is not None:
            self._violated(v, snap)
            if self.state not in (S.HOLD, S.RUNNING, S.STOPPING):
                return
            self._ref = self._reference()
        paused = self._violation_hold or bool(snap.status.any())
        if paused and isinstance(self.controller, Learning):
            self.controller.pause_learning()  # a violation, or a joint's sample not OK
        out = self.controller.update(snap, self._ref, self.period)
        self._call = ControlCall(paused, out)
        v = self.supervisor.check_command(self.layout.commanded_effort(out), out.setpoint)
        if v is None:
            v = self.supervisor.check_bounds(out.terms, out.bounds)
        if v is not None:
            self._violated(v, snap)
            return
        self._out = out

    def write(self) -> Cycle:
        """Phase 3: write the command; return what the cycle did, for the sinks."""
        out, snap = self._out, self._snap
        assert snap is not None
        if out is not None and self.driver.state is LifecycleState.ACTIVE:
            try:
                self.driver.write(out.command(self.driver.joints))
            except DriverError as exc:
                self._follow_driver_fault()  # the bus's thread faulted it since the check:
                if self.state is not S.FAULT:  # its cause names the FAULT, not the refusal
                    self.enter(S.FAULT, f"write refused: {exc}", "fault")
            except Exception as exc:  # a bug in building the command
                out = self._out = None
                self.contain("the command's assembly", exc)
        return Cycle(snap, self.state, self._ref, out, self.task_name, self._tracked,
                     self._in_lap, self._lap_started, self._lap_ended, self._call)

    # -- internals -------------------------------------------------------------------
    def _reference(self) -> Sample:
        """The reference at this cycle (the teleoperation dead-man checked first). A
        trajectory with a ``whole_body`` correction (the open-door task's; a Hold or a
        stop's ramp has none) has its arm part corrected for the snapshot's odometry
        (wmmd/plan/whole_body.py): a task that ends holds where the corrected reference
        ended, a stop ramps down from it."""
        line = self.timeline
        if line.dead_man_expired() and self.state is S.RUNNING:
            self.set_trajectory(RuckigMove(self._ref, self.limits))
            self.enter(S.STOPPING, "base_velocity not refreshed (dead-man time-out)")
        t_traj = line.time
        sample = line.trajectory.sample(t_traj)
        whole_body = getattr(line.trajectory, "whole_body", None)
        if whole_body is not None and self._snap is not None:
            sample = whole_body.correct(sample, self._snap.odometry, self._snap.velocity)
        ended = t_traj >= line.trajectory.duration
        if self.state in (S.RUNNING, S.STOPPING) and line.teleop_until is None and ended:
            if self.state is S.STOPPING:
                self.laps_left = 0
                self._hold(sample.q, "stopped")
            else:
                self._task_done(sample)
        return sample

    def _task_done(self, end: Sample) -> None:
        self._lap_ended = True
        self._hold(end.q, f"task {self.task_name} done")
        if self.laps_left > 0 and self.task_name in self.tasks:
            self.laps_left -= 1
            self._requests.put(StartTask(self.task_name, autostart=True))

    def _violated(self, v: Violation, snap: Snapshot) -> None:
        self.laps_left = 0
        first = self.last_violation is None or (v.check, v.joint) != (
            self.last_violation.check, self.last_violation.joint)
        self.last_violation = v
        self._violation_hold = self.on_violation == "hold"
        if self.on_violation == "fault":
            self.enter(S.FAULT, f"safety: {v}", "violation", joint=v.joint)
            self._deactivate()
        elif self.state is not S.HOLD:
            self._hold(snap.position, f"safety: {v}", kind="violation", joint=v.joint)
        elif first:
            self._events(Event(snap.t, "violation", self.state.value, f"safety: {v}", v.joint))
            logger.warning("safety (holding): %s", v)

    def _noticed(self, n: Notice) -> None:
        """A driver's notice (a drive's diagnostics past a threshold): an event of kind
        ``warning``; one asking to hold ends a motion in HOLD at the measured position, as
        a safety violation does."""
        if n.hold and self.state in (S.RUNNING, S.STOPPING) and self._snap is not None:
            self.laps_left = 0
            self._hold(self._snap.position, n.message, kind="warning", joint=n.joint)
        else:
            self._events(Event(n.t, "warning", self.state.value, n.message, n.joint))

    def _hold(self, q: FloatArray, reason: str, kind: str = "state", joint: str = "") -> None:
        self.set_trajectory(Hold(q))
        if self.state is not S.HOLD:
            self.enter(S.HOLD, reason, kind, joint=joint)

    def set_trajectory(self, traj: Trajectory, teleop_s: float | None = None) -> None:
        """Follow ``traj`` from now on (control thread); ``teleop_s``: a teleoperation
        move, which the dead-man time-out ends unless refreshed within that many s."""
        self.timeline.follow(traj, teleop_s)

    def start_motion(self, traj: Trajectory, task: str, reason: str,
                     teleop_s: float | None = None, *, lap: bool = False,
                     kind: str = "command") -> None:
        """RUNNING along ``traj``, reported as ``task`` (control thread, a request);
        ``lap``: a run of a task starts (the tracking statistics start a lap); ``kind``:
        the event's."""
        if lap:
            self._lap_started = True
        self._violation_hold = False
        self.task_name = task
        self.set_trajectory(traj, teleop_s)
        self.enter(S.RUNNING, reason, kind)

    @property
    def reference(self) -> Sample:
        """The latest reference sample (control thread)."""
        return self._ref

    @property
    def teleoperating(self) -> bool:
        """True while a base_velocity move follows its dead-man time-out."""
        return self.timeline.teleop_until is not None

    def enter(self, target: DaemonState, reason: str, kind: str = "state", *,
              joint: str = "", code: int = 0) -> None:
        """Move to ``target`` for ``reason`` and hand out the event (control thread)."""
        previous = self.sm.to(target, reason)
        if target in (S.STOPPING, S.FAULT, S.ESTOP):
            self.laps_left = 0  # a stop is never followed by a resumption of its own
        log = logger.error if target in (S.FAULT, S.ESTOP) else logger.info
        log("state %s -> %s: %s", previous.name, target.name, reason)
        t = self._snap.t if self._snap else 0.0
        self._events(Event(t, kind, target.value, reason, joint, code))

    def here(self) -> Sample:
        """Where the reference is now, or the measured state before any reference."""
        if self.state in (S.RUNNING, S.STOPPING):
            return self._ref
        snap = self._snap or self.driver.read()
        z = np.zeros(self._n)
        return Sample(snap.position.copy(), z, z.copy())

    def _activate_into_hold(self, reason: str) -> None:
        if self.driver.state is LifecycleState.INACTIVE:
            self.driver.activate()
        snap = self.driver.read()
        self._snap = snap
        self.timeline.tick(snap.t, count_gap=False)
        self.supervisor.reset()
        self._violation_hold = False
        self.set_trajectory(Hold(snap.position))
        self._ref = self.trajectory.sample(0.0)
        self.enter(S.HOLD, reason)

    def _deactivate(self) -> None:
        if self.driver.state is LifecycleState.ACTIVE:
            self.driver.deactivate()

    def _follow_driver_fault(self) -> None:
        """FAULT when the driver has faulted (and the daemon is not stopped already)."""
        if self.driver.state is LifecycleState.FAULT and self.state not in (S.FAULT, S.ESTOP):
            f = self.driver.last_fault
            self.enter(S.FAULT, f"driver fault: {f.cause if f else 'unknown'}", "fault",
                        joint=f.joint if f else "", code=f.code if f else 0)

    def _auto_reset(self, policy: AutoReset) -> None:
        """A driver fault of the kinds configured as transient reset without the operator
        (:mod:`wmmd.autoreset`), each try and the budget's end an event of kind
        ``recovery``."""
        fault = self.driver.last_fault
        if fault is None or self.driver.state is not LifecycleState.FAULT or \
                self._shutdown.is_set():
            return
        t = self._snap.t if self._snap else 0.0
        reason = policy.due(fault, t)
        if reason is None:
            if (why := policy.refusal(fault, t)) is not None:
                logger.warning("%s", why)
                self._events(Event(t, "recovery", self.state.value, why))
            return
        logger.warning("%s", reason)
        self._events(Event(t, "recovery", self.state.value, reason))
        try:
            self.reset()
        except RequestError:
            policy.tried(False, t)
        else:
            policy.tried(True, t)

    def _apply(self, request: Request) -> None:
        error = ""
        try:
            request.check(self)
            request.apply(self)
        except (RequestError, PlanningError, TransitionError) as exc:
            error = str(exc)
            logger.warning("request %s dropped: %s", type(request).__name__, exc)
            t = self._snap.t if self._snap else 0.0
            self._events(Event(t, "command", self.state.value,
                             f"{type(request).__name__} refused: {exc}"))
        except Exception as exc:  # a bug in planning the request's motion
            error = f"internal error: {exc}"
            self.contain(f"request {type(request).__name__}", exc)
        finally:
            request.done.set(self.state, error)  # the submitter's reply: the state after

    def contain(self, where: str, exc: Exception) -> None:
        """An exception raised in ``where`` (the controller, the reference, a request, a
        sink or a hook): its traceback logged once per place and kind, then FAULT through
        the driver's own fault stop, as any fault (on the bus: quick stop, the drives'
        ramp, then disabled); commands and status stay served, ``reset`` recovers."""
        self.exceptions += 1
        key = (where, type(exc).__name__)
        if key not in self._contained:
            self._contained.add(key)
            logger.error("exception in %s (contained: FAULT)", where, exc_info=exc)
        if self.state in (S.FAULT, S.ESTOP):
            return
        t = self._snap.t if self._snap else 0.0
        cause = f"exception in {where}: {type(exc).__name__}: {exc}"
        if self.driver.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
            self.driver.fault(FaultEvent("", cause, 0, t, frozenset((FaultKind.EXCEPTION,))))
        self.enter(S.FAULT, cause, "fault")

    def reset(self) -> None:
        """Clear the driver's fault and re-activate into HOLD (a Reset request); a reset
        that fails leaves FAULT and raises RequestError saying why (the command's reply).
        The :attr:`blocking_hooks` are told for how long the cycle may wait on it."""
        for hook in self.blocking_hooks:
            hook(self.driver.reset_timeout)
        try:
            if self.driver.state is LifecycleState.FAULT:
                self._reset_driver()
            self.enter(S.IDLE, "reset", "command")
            self._activate_into_hold("reset")
        except DriverError as exc:
            logger.error("reset failed: %s", exc)
            if self.state is S.IDLE:
                self.enter(S.FAULT, f"reset failed: {exc}", "fault")
            raise RequestError(f"reset failed: {exc}") from exc
        finally:
            for hook in self.blocking_hooks:
                hook(None)

    def _reset_driver(self) -> None:
        """The driver's fault reset, each of its steps an event of kind ``recovery`` (the
        failed one's last)."""
        try:
            self.driver.reset_fault()
        finally:
            for step in self.driver.recovery:
                self._events(Event(step.t, "recovery", self.state.value, step.what,
                                   step.joint))


def waypoint_task(name: str, goals: list[dict[str, float]], names: tuple[str, ...],
                  limits: KinematicLimits, dwell: float,
                  relative: frozenset[str]) -> TaskPlan:
    """A task of joint waypoints reached by jerk-limited moves with ``dwell`` s pauses.

    Joints in ``relative`` (the wheels) take their values as displacements from where
    the previous waypoint left them; the others are absolute positions (rad)."""

    def build(start: FloatArray, pose: Pose2D) -> Trajectory:
        targets: list[FloatArray] = []
        here = start.copy()
        for goal in goals:
            nxt = here.copy()
            for joint, value in goal.items():
                i = names.index(joint)
                nxt[i] = here[i] + value if joint in relative else value
            targets.append(nxt)
            here = nxt
        return Chain(start, targets, limits, dwell)

    return TaskPlan(name, build)
