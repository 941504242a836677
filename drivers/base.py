"""The driver interface every backend fulfils.

A driver owns the joints of one robot and exchanges one snapshot (``read``) and one
command (``write``) with them per control cycle. It knows nothing of the controller,
the trajectory or the telemetry. The lifecycle follows ros2_control's hardware
components, with the faults its users report designed out:

* ``UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE --deactivate--> INACTIVE``
* any state but FINALIZED ``--fault--> FAULT --reset_fault--> INACTIVE``
* any state ``--shutdown--> FINALIZED`` (idempotent)

Commands are accepted only while ACTIVE. Leaving ACTIVE (deactivate, fault, shutdown)
drops the last command: what a joint does then (hold on its brake, or zero torque) is
stated by each backend in its ``INACTIVE_BEHAVIOUR``. Units are SI throughout: rad,
rad/s, N·m, m, s.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from drivers.tap import FrameTap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


class LifecycleState(enum.Enum):
    """Lifecycle state of a driver."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    FINALIZED = "finalized"


class Interface(enum.StrEnum):
    """A command interface a drive offers."""

    EFFORT = "effort"
    POSITION = "position"
    VELOCITY = "velocity"
    EFFORT_OFFSET = "effort_offset"


class DriveMode(enum.StrEnum):
    """How a joint's drive is commanded; each mode is one interface set."""

    EFFORT = "effort"  # torque drive (CiA 402 cyclic synchronous torque)
    POSITION = "position"  # position loop in the drive + torque feed-forward (LWA4 mode 7)
    VELOCITY = "velocity"  # velocity loop in the drive + torque feed-forward (CiA 402 CSV)


INTERFACE_SETS: Mapping[DriveMode, frozenset[Interface]] = {
    DriveMode.EFFORT: frozenset({Interface.EFFORT}),
    DriveMode.POSITION: frozenset({Interface.POSITION, Interface.EFFORT_OFFSET}),
    DriveMode.VELOCITY: frozenset({Interface.VELOCITY, Interface.EFFORT_OFFSET}),
}
"""The command interfaces each drive mode declares."""

PRIMARY_INTERFACE: Mapping[DriveMode, Interface] = {
    DriveMode.EFFORT: Interface.EFFORT,
    DriveMode.POSITION: Interface.POSITION,
    DriveMode.VELOCITY: Interface.VELOCITY,
}
"""The interface a command for a joint of each mode must always carry."""


class JointRole(enum.StrEnum):
    """What a joint is to the robot: one of the base's two drive wheels, or an arm joint."""

    WHEEL_LEFT = "wheel_left"
    WHEEL_RIGHT = "wheel_right"
    ARM = "arm"


class JointStatus(enum.IntFlag):
    """Per-joint status bits of a snapshot; ``OK`` (0) means the sample is good."""

    OK = 0
    STALE = 1  # the drive's data did not arrive in this cycle; last value repeated
    MISSING = 2  # no data ever received from the drive
    FAULT = 4  # the drive reports a fault
    NOT_ENABLED = 8  # the drive is not in operation (brake on / power stage off)


@dataclass(frozen=True, slots=True)
class JointSpec:
    """One joint as a driver sees it: its name, drive mode, hard limits and role."""

    name: str
    mode: DriveMode
    position_min: float  # rad; -inf for a continuous joint (a wheel)
    position_max: float  # rad; +inf for a continuous joint
    velocity_max: float  # rad/s, > 0
    effort_max: float  # N·m, > 0
    role: JointRole

    @property
    def interfaces(self) -> frozenset[Interface]:
        """The command interfaces this joint declares."""
        return INTERFACE_SETS[self.mode]


def wheel_indices(joints: Sequence[JointSpec]) -> tuple[int, int]:
    """The indices of the left and the right drive wheel in ``joints`` (by role); raises
    ValueError unless there is exactly one of each."""
    found = []
    for role in (JointRole.WHEEL_LEFT, JointRole.WHEEL_RIGHT):
        at = [i for i, j in enumerate(joints) if j.role is role]
        if len(at) != 1:
            raise ValueError(f"expected one joint of role {role.value}, found {len(at)}")
        found.append(at[0])
    return found[0], found[1]


@dataclass(frozen=True, slots=True)
class BaseGeometry:
    """Differential-drive geometry used for odometry: wheel radius and track in m (the
    wheels are the joints of roles wheel_left and wheel_right)."""

    wheel_radius: float
    track: float


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose of the base: x, y in m, heading theta in rad (counter-clockwise)."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0


@dataclass(frozen=True, slots=True)
class Snapshot:
    """One timestamped reading of every joint, in the driver's joint order.

    ``t`` is the driver's clock in s (simulated time for a simulator, monotonic time for
    hardware). ``odometry`` is integrated from the wheel angles the same way in every
    backend; ``true_pose`` is the simulator's ground truth (None on hardware), for
    metrics only: no controller may use it.
    """

    t: float
    position: FloatArray  # rad
    velocity: FloatArray  # rad/s
    effort: FloatArray  # N·m, measured
    status: npt.NDArray[np.int32]  # JointStatus bits per joint
    odometry: Pose2D
    true_pose: Pose2D | None = None


@dataclass(frozen=True, slots=True)
class JointCommand:
    """A command for one joint: set exactly the interfaces of the joint's mode.

    ``position`` in rad, ``velocity`` in rad/s, ``effort`` and ``effort_offset`` in N·m.
    An interface left ``None`` is not commanded; ``effort_offset`` may be left out (0).
    """

    position: float | None = None
    velocity: float | None = None
    effort: float | None = None
    effort_offset: float | None = None

    @classmethod
    def for_mode(cls, mode: DriveMode, value: float,
                 effort_offset: float | None = None) -> JointCommand:
        """The command of a ``mode`` drive: ``value`` on its primary interface (rad, rad/s
        or N·m), ``effort_offset`` (N·m) beside it on a position or velocity drive. A torque
        drive has no offset: a non-zero one is a ValueError, zero or None is left out."""
        if mode is DriveMode.POSITION:
            return cls(position=value, effort_offset=effort_offset)
        if mode is DriveMode.VELOCITY:
            return cls(velocity=value, effort_offset=effort_offset)
        if effort_offset:
            raise ValueError(f"a torque drive takes no effort_offset ({effort_offset} N·m)")
        return cls(effort=value)

    def setpoint(self, mode: DriveMode) -> float | None:
        """The value on the primary interface of a ``mode`` drive (None if not set)."""
        value: float | None = getattr(self, _PRIMARY_FIELD[mode])
        return value

    def interfaces(self) -> frozenset[Interface]:
        """The interfaces this command sets."""
        return frozenset(i for name, i in _FIELDS if getattr(self, name) is not None)


_FIELDS = tuple((i.value, i) for i in Interface)
"""(JointCommand field, interface) pairs, resolved once (enum access is slow per cycle)."""

_PRIMARY_FIELD: Mapping[DriveMode, str] = {m: i.value for m, i in PRIMARY_INTERFACE.items()}
"""The JointCommand field of each mode's primary interface, resolved once."""

Command = Mapping[str, JointCommand]
"""A command for every joint of a driver, by joint name."""


class DriverError(Exception):
    """Base class of the errors a driver raises."""


class LifecycleError(DriverError):
    """A lifecycle transition or operation that the current state does not allow."""


class CommandError(DriverError):
    """A command that does not fit the joints' declared interfaces or is not finite."""


class FaultKind(enum.StrEnum):
    """What kind of fault an event is, for a policy (``recovery.transient``); the cause
    says the rest. Every kind a driver or the daemon reports: docs/can.md, "Recovery"."""

    HEARTBEAT = "heartbeat"
    """a node's heartbeat lost"""
    REBOOT = "reboot"
    """a node booted (its configuration lost)"""
    NMT = "nmt"
    """a node left NMT operational"""
    EMCY = "emcy"
    """an emergency message of a fault"""
    DRIVE = "drive"
    """a drive in FAULT, or out of Operation Enabled"""
    STALL = "stall"
    """the control loop did not read"""
    SEND = "send"
    """sends failing"""
    BUS = "bus"
    """the CAN controller: bus-off, bus errors or TX timeouts past their limits"""
    RECEIVE = "receive"
    """receiving failed"""
    INJECTED = "injected"
    """a fault injected into the simulation"""
    DIVERGED = "diverged"
    """the simulation's state not finite"""
    EXCEPTION = "exception"
    """an exception in a cycle, contained"""
    ESTOP = "estop"
    """an operator's e-stop"""


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """Why a driver entered FAULT: the joint (or "" for the bus, or for several joints:
    the cause then names each), cause and code, and its kinds (several when gathered from
    several nodes; none: unclassified)."""

    joint: str
    cause: str
    code: int = 0
    t: float = 0.0
    kinds: frozenset[FaultKind] = frozenset()


@dataclass(frozen=True, slots=True)
class Notice:
    """A condition a driver reports that is no fault (a drive's diagnostics past a
    threshold): a warning, or with ``hold`` one for which the daemon stops the motion and
    holds. ``t`` is the driver's clock (s), ``joint`` the joint concerned."""

    t: float
    joint: str
    message: str
    hold: bool = False


@dataclass(frozen=True, slots=True)
class RecoveryStep:
    """One step of a fault reset (:meth:`Driver.reset_fault`) for the operator: what was
    done or found, to which joint ("" for the bus or every joint), when (s, driver clock)."""

    t: float
    what: str
    joint: str = ""


@dataclass(frozen=True, slots=True)
class _Transition:
    allowed_from: frozenset[LifecycleState]
    target: LifecycleState


_TRANSITIONS: Mapping[str, _Transition] = {
    "configure": _Transition(frozenset({LifecycleState.UNCONFIGURED}), LifecycleState.INACTIVE),
    "activate": _Transition(frozenset({LifecycleState.INACTIVE}), LifecycleState.ACTIVE),
    "deactivate": _Transition(frozenset({LifecycleState.ACTIVE}), LifecycleState.INACTIVE),
    "reset_fault": _Transition(frozenset({LifecycleState.FAULT}), LifecycleState.INACTIVE),
}


def validate_command(joints: Sequence[JointSpec], command: Command) -> None:
    """Raise CommandError unless ``command`` sets, for every joint and no other, the
    primary interface of its mode, optionally its other declared ones, all finite."""
    names = {j.name for j in joints}
    unknown = set(command) - names
    if unknown:
        raise CommandError(f"command for unknown joint(s) {sorted(unknown)}")
    for joint in joints:
        jc = command.get(joint.name)
        if jc is None:
            raise CommandError(f"joint {joint.name!r}: no command")
        given = jc.interfaces()
        undeclared = given - joint.interfaces
        if undeclared:
            raise CommandError(
                f"joint {joint.name!r} ({joint.mode} drive): interface(s) "
                f"{sorted(undeclared)} not declared; it offers {sorted(joint.interfaces)}"
            )
        if PRIMARY_INTERFACE[joint.mode] not in given:
            raise CommandError(
                f"joint {joint.name!r}: command lacks {PRIMARY_INTERFACE[joint.mode]!s}"
            )
        for name, interface in _FIELDS:
            value = getattr(jc, name)
            if value is not None and not math.isfinite(value):
                raise CommandError(f"joint {joint.name!r}: {interface} = {value} is not finite")


class Driver(ABC):
    """Abstract driver: the lifecycle, command validation and fault latching.

    Backends implement the protected ``_configure`` … ``_shutdown``, ``_read`` and
    ``_write`` hooks; the public methods enforce the lifecycle around them. All public
    methods are meant for the control thread; ``fault`` and ``shutdown`` may also be
    called from other threads.
    """

    INACTIVE_BEHAVIOUR = ""
    """What the joints do when not ACTIVE (hold on brakes, or zero torque)."""
    command_latency_cycles = 0
    """Cycles between the command written in a cycle and the first snapshot whose effort
    it produced, beyond one: 0 where the next ``read`` measures it (MuJoCo steps the
    physics with it in between); 1 where the drives apply a command at the next SYNC and
    report the effort at the one after (CiA 402 synchronous PDOs)."""

    def __init__(self, joints: Sequence[JointSpec], geometry: BaseGeometry) -> None:
        if len({j.name for j in joints}) != len(joints):
            raise ValueError("joint names must be unique")
        self.joints: tuple[JointSpec, ...] = tuple(joints)
        self.geometry = geometry
        self.wheels = wheel_indices(self.joints)
        """The indices of the left and right drive wheel (odometry)."""
        self._state = LifecycleState.UNCONFIGURED
        self._lock = threading.RLock()
        self._fault: FaultEvent | None = None
        self.recovery: tuple[RecoveryStep, ...] = ()
        """The steps of the latest fault reset, in order (a failed one ends with its
        error); replaced whole when the next reset starts (any thread may read it)."""
        self._steps: list[RecoveryStep] = []

    # -- lifecycle -------------------------------------------------------------------
    @property
    def state(self) -> LifecycleState:
        """The current lifecycle state."""
        return self._state

    @property
    def last_fault(self) -> FaultEvent | None:
        """The fault that moved the driver to FAULT, until ``reset_fault`` succeeds."""
        return self._fault

    @property
    def fault_pending(self) -> bool:
        """A fault was detected and every drive already quick-stopped, but the driver is
        still gathering its cause (which nodes): FAULT follows within a few cycles. The
        snapshots meanwhile show the drives out of operation, a consequence of that
        fault, not a finding of its own. False unless a backend gathers."""
        return False

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in snapshot order."""
        return tuple(j.name for j in self.joints)

    def configure(self) -> None:
        """Open the backend (bus, model) and read the joints: UNCONFIGURED → INACTIVE."""
        self._transition("configure", self._configure)

    def activate(self) -> None:
        """Enable the drives, holding the measured position: INACTIVE → ACTIVE."""
        self._transition("activate", self._activate)

    def deactivate(self) -> None:
        """Stop applying commands, drives to their inactive behaviour: ACTIVE → INACTIVE."""
        self._transition("deactivate", self._deactivate)

    def reset_fault(self) -> None:
        """Clear a fault whose cause is gone: FAULT → INACTIVE; raises if it persists. Its
        steps end up in :attr:`recovery`."""
        self._steps = []
        try:
            self._transition("reset_fault", self._reset_fault)
        except DriverError as exc:
            self.step(f"reset failed: {exc}")
            raise
        finally:
            self.recovery = tuple(self._steps)
        self._fault = None

    @property
    def reset_timeout(self) -> float:
        """The longest :meth:`reset_fault` and the activation after it may take (s)."""
        return 1.0

    def step(self, what: str, joint: str = "") -> None:
        """Note one step of the fault reset in progress (the backend's ``_reset_fault``)."""
        logger.info("reset: %s%s", f"{joint}: " if joint else "", what)
        self._steps.append(RecoveryStep(self._clock(), what, joint))

    def shutdown(self) -> None:
        """Release everything: any state → FINALIZED. Calling it again does nothing."""
        with self._lock:
            if self._state is LifecycleState.FINALIZED:
                return
            try:
                self._shutdown()
            finally:
                self._state = LifecycleState.FINALIZED
                logger.info("driver finalized")

    def fault(self, event: FaultEvent) -> None:
        """Enter FAULT: stop the drives at once and latch ``event`` (first fault wins)."""
        with self._lock:
            if self._state in (LifecycleState.FINALIZED, LifecycleState.FAULT):
                return
            self._fault = event
            self._state = LifecycleState.FAULT
            logger.error("driver fault: joint=%r cause=%s code=0x%X", event.joint,
                         event.cause, event.code)
            self._on_fault(event)

    def _transition(self, name: str, hook: object) -> None:
        rule = _TRANSITIONS[name]
        with self._lock:
            if self._state not in rule.allowed_from:
                raise LifecycleError(f"cannot {name} in state {self._state.name}")
            assert callable(hook)
            hook()
            if self._state is LifecycleState.FAULT and name != "reset_fault":
                return  # the hook faulted
            self._state = rule.target
            logger.info("driver %s: now %s", name, self._state.name)

    # -- cyclic exchange -------------------------------------------------------------
    def read(self) -> Snapshot:
        """One snapshot of every joint. Allowed in INACTIVE, ACTIVE and FAULT."""
        if self._state not in (LifecycleState.INACTIVE, LifecycleState.ACTIVE,
                               LifecycleState.FAULT):
            raise LifecycleError(f"cannot read in state {self._state.name}")
        return self._read()

    def write(self, command: Command) -> None:
        """Apply one command to every joint. Refused (CommandError / LifecycleError)
        unless ACTIVE and valid; a refused command changes nothing."""
        if self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(f"cannot write in state {self._state.name}")
        validate_command(self.joints, command)
        self._write(command)

    def notices(self) -> list[Notice]:
        """The notices since the last call, oldest first (control thread); none where the
        backend has no diagnostics."""
        return []

    def hold_reasons(self) -> list[str]:
        """Why the drives ask that nothing move now (a module still at or above its HOLD
        temperature: what a ``hold`` notice announced and has not ended), each naming the
        joint and the reading; none where the backend has no diagnostics. Any thread (reads
        only)."""
        return []

    def open_frame_tap(self, maxlen: int) -> FrameTap | None:
        """A bounded tap (:class:`~drivers.tap.FrameTap`, at most ``maxlen`` frames queued)
        of every frame the backend receives and sends from now on, for a recorder; None
        where the backend has no bus (this default). Any thread."""
        return None

    def diagnostics(self) -> dict[str, object]:
        """The backend's counters and flags now (a bus's: docs/telemetry.md) as plain
        JSON-able data; empty where there are none. Safe to call from any thread: it only
        reads."""
        return {}

    # -- backend hooks ---------------------------------------------------------------
    @abstractmethod
    def _configure(self) -> None: ...

    @abstractmethod
    def _activate(self) -> None: ...

    @abstractmethod
    def _deactivate(self) -> None: ...

    @abstractmethod
    def _reset_fault(self) -> None:
        """Raise DriverError if the fault's cause is still present; :meth:`step` notes
        what it does."""

    @abstractmethod
    def _clock(self) -> float:
        """The driver's clock (s, as a snapshot's ``t``) for the recovery steps."""

    @abstractmethod
    def _shutdown(self) -> None: ...

    @abstractmethod
    def _on_fault(self, event: FaultEvent) -> None:
        """Quick-stop every drive at once; called with the lock held."""

    @abstractmethod
    def _read(self) -> Snapshot: ...

    @abstractmethod
    def _write(self, command: Command) -> None: ...

    # -- context manager -------------------------------------------------------------
    def __enter__(self) -> Driver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


@dataclass(slots=True)
class DiffDriveOdometry:
    """Dead-reckoning of a differential-drive base from its two wheel angles.

    Second-order (midpoint heading) integration per update, so a backend that updates it
    once per snapshot gets the same pose as any other at the same rate.
    """

    geometry: BaseGeometry
    pose: Pose2D = field(default_factory=Pose2D)
    _last: tuple[float, float] | None = None

    def reset(self, left: float, right: float, pose: Pose2D | None = None) -> None:
        """Start from wheel angles ``left``, ``right`` (rad) at ``pose``."""
        self._last = (left, right)
        self.pose = pose or Pose2D()

    def update(self, left: float, right: float) -> Pose2D:
        """Advance with the new wheel angles (rad) and return the pose."""
        if self._last is None:
            self.reset(left, right)
            return self.pose
        r, b = self.geometry.wheel_radius, self.geometry.track
        dl = (left - self._last[0]) * r
        dr = (right - self._last[1]) * r
        self._last = (left, right)
        ds = 0.5 * (dl + dr)
        dtheta = (dr - dl) / b
        mid = self.pose.theta + 0.5 * dtheta
        self.pose = Pose2D(
            self.pose.x + ds * math.cos(mid),
            self.pose.y + ds * math.sin(mid),
            self.pose.theta + dtheta,
        )
        return self.pose
