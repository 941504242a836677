"""Requests to the daemon from other threads (commands, signals, the command line).

Each request checks itself against the daemon twice, and applies itself once: ``check``
when it is submitted (any thread: it only reads) and again, followed by ``apply``, at the
next cycle boundary on the control thread. Adding a command is one class here: its fields,
``check`` (raise :class:`RequestError` saying why it cannot apply now) and ``apply``.
Every request carries a :class:`Completion` the control thread sets once it applied (or
dropped) it, so that a command's reply can tell the state after the request took effect.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import FaultEvent, FaultKind, FloatArray, JointRole
from wmmd.plan.base_path import wheel_rates
from wmmd.plan.moves import RuckigMove
from wmmd.states import DaemonState

if TYPE_CHECKING:
    from wmmd.daemon import Daemon

S = DaemonState


class RequestError(ValueError):
    """A request the daemon refuses in its current state or with its limits."""


class Completion:
    """Set once by the control thread after the request's cycle boundary: the daemon's
    state then, and why the request was dropped (empty: it applied)."""

    def __init__(self) -> None:
        self._done = threading.Event()
        self.state: DaemonState | None = None
        self.error = ""

    def set(self, state: DaemonState, error: str = "") -> None:
        """Note the outcome (control thread) and wake the waiter."""
        self.state, self.error = state, error
        self._done.set()

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the outcome; False if it has not come."""
        return self._done.wait(timeout)


WHEEL_ROLES = (JointRole.WHEEL_LEFT, JointRole.WHEEL_RIGHT)
"""Joint roles moved only through base_velocity or a task, never one by one."""


@dataclass(frozen=True, slots=True)
class Request:
    """What every request does; see the module docstring."""

    done: Completion = field(default_factory=Completion, kw_only=True, repr=False,
                             compare=False)

    def check(self, daemon: Daemon) -> None:
        """Raise RequestError unless the request can apply in the daemon's state now
        (the default: any state)."""

    def apply(self, daemon: Daemon) -> None:
        """Carry the request out (control thread, at a cycle boundary, after ``check``)."""
        raise NotImplementedError


@dataclass(frozen=True, slots=True)
class StartTask(Request):
    """Run the named task from the current position; ``laps``: this many runs of it
    in a row (autostart's repetitions; None: as many as the daemon has left);
    ``autostart``: a lap of autostart's, not a command (its event's kind says so)."""

    task: str
    laps: int | None = None
    autostart: bool = False

    def check(self, daemon: Daemon) -> None:
        if self.task not in daemon.tasks:
            raise RequestError(f"unknown task {self.task!r}; known: "
                               f"{', '.join(sorted(daemon.tasks)) or 'none'}")
        if daemon.state is not S.HOLD:
            raise RequestError(f"cannot start a task in state {daemon.state.name} (needs HOLD)")
        hot = daemon.driver.hold_reasons()
        if hot:
            raise RequestError(f"cannot start task {self.task!r} while a drive asks to hold: "
                               + "; ".join(hot))

    def apply(self, daemon: Daemon) -> None:
        snap = daemon.last_snapshot
        assert snap is not None
        if self.laps is not None:
            daemon.laps_left = self.laps - 1
        traj = daemon.tasks[self.task].build(daemon.here().q, snap.odometry)
        daemon.start_motion(traj, self.task, f"task {self.task}", lap=True,
                            kind="autostart" if self.autostart else "command")


@dataclass(frozen=True, slots=True)
class MoveJoints(Request):
    """A jerk-limited move to absolute joint positions (rad), by joint name."""

    goal: dict[str, float]

    def check(self, daemon: Daemon) -> None:
        if daemon.state is not S.HOLD:
            raise RequestError(f"cannot move in state {daemon.state.name} (needs HOLD)")
        self.target(daemon)

    def target(self, daemon: Daemon) -> FloatArray:
        """Absolute goal over all joints (others stay where they are); checks limits."""
        here = daemon.here().q.copy()
        names = daemon.layout.names
        for name, value in self.goal.items():
            if name not in names:
                raise RequestError(f"unknown joint {name!r}")
            spec = daemon.driver.joints[names.index(name)]
            if spec.role in WHEEL_ROLES:
                raise RequestError(f"{name} is a {spec.role.value} joint: the base moves only "
                                   "through base_velocity or a task")
            if not (math.isfinite(value) and spec.position_min <= value <= spec.position_max):
                raise RequestError(f"{name}: goal {value!r} outside [{spec.position_min}, "
                                   f"{spec.position_max}] rad")
            here[names.index(name)] = value
        return here

    def apply(self, daemon: Daemon) -> None:
        traj = RuckigMove(daemon.here(), daemon.limits, goal=self.target(daemon))
        daemon.start_motion(traj, "move_joints", "move_joints")


@dataclass(frozen=True, slots=True)
class Stop(Request):
    """A controlled stop: jerk-limited ramp to rest, then HOLD."""

    def check(self, daemon: Daemon) -> None:
        if daemon.state not in (S.RUNNING, S.STOPPING, S.HOLD):
            raise RequestError(f"nothing to stop in state {daemon.state.name}")

    def apply(self, daemon: Daemon) -> None:
        if daemon.state is S.RUNNING:
            daemon.set_trajectory(RuckigMove(daemon.reference, daemon.limits))
            daemon.enter(S.STOPPING, "stop requested", "command")


@dataclass(frozen=True, slots=True)
class EStop(Request):
    """An immediate quick stop of every drive, latched until Reset."""

    reason: str = "e-stop requested"

    def apply(self, daemon: Daemon) -> None:
        daemon.driver.fault(FaultEvent("", self.reason, kinds=frozenset((FaultKind.ESTOP,))))
        if daemon.state is not S.ESTOP:  # a repeated e-stop: already latched
            daemon.enter(S.ESTOP, self.reason, "command")


@dataclass(frozen=True, slots=True)
class Reset(Request):
    """Clear a FAULT or ESTOP and return to HOLD."""

    def check(self, daemon: Daemon) -> None:
        if daemon.state not in (S.FAULT, S.ESTOP):
            raise RequestError(f"nothing to reset in state {daemon.state.name}")

    def apply(self, daemon: Daemon) -> None:
        daemon.reset()


@dataclass(frozen=True, slots=True)
class BaseVelocity(Request):
    """Teleoperate the platform: forward speed ``v`` (m/s), turn rate ``omega`` (rad/s,
    counter-clockwise). Must be refreshed within the dead-man time-out or the base stops."""

    v: float
    omega: float

    def check(self, daemon: Daemon) -> None:
        state = daemon.state
        if state is not S.HOLD and not (state is S.RUNNING and daemon.teleoperating):
            raise RequestError(f"cannot teleoperate in state {state.name} "
                               "(needs HOLD or teleoperation)")
        self.rates(daemon)

    def rates(self, daemon: Daemon) -> FloatArray:
        """Reference rates of every joint for this base velocity (rad/s); checks limits."""
        if not (math.isfinite(self.v) and math.isfinite(self.omega)):
            raise RequestError("base_velocity: v and omega must be finite")
        rates = np.zeros(len(daemon.layout.names))
        wheels = daemon.wheels
        rates[list(wheels)] = wheel_rates(self.v, self.omega, daemon.driver.geometry)
        for i in wheels:
            vmax = daemon.driver.joints[i].velocity_max
            if abs(rates[i]) > vmax:
                raise RequestError(
                    f"base_velocity: v={self.v} m/s, omega={self.omega} rad/s needs "
                    f"{daemon.layout.names[i]} at {rates[i]:.3g} rad/s, limit {vmax} rad/s")
        return rates

    def apply(self, daemon: Daemon) -> None:
        running = daemon.state is S.RUNNING
        start = daemon.reference if running else daemon.here()
        traj = RuckigMove(start, daemon.limits, target_velocity=self.rates(daemon))
        if running:
            daemon.set_trajectory(traj, teleop_s=daemon.teleop_timeout)
        else:
            daemon.start_motion(traj, "base_velocity", "base_velocity",
                                teleop_s=daemon.teleop_timeout)
