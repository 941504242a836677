"""The sinks of the cycle: small consumers the application feeds after every cycle.

The daemon's ``write`` returns one :class:`Cycle` (what the cycle measured, followed and
commanded); :class:`RecordAssembler` turns it into a :class:`~wmmd.records.CycleRecord`
for the record consumers (telemetry, benchmarks, tests), :class:`TrackingStats` sums the
tracking error. Both run on the control thread and only add numbers or hand records on;
:class:`EventSinks` hands each daemon event to its consumers.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.base import FloatArray, Snapshot
from wmmd.control.base import ControlOutput
from wmmd.plan.moves import Sample
from wmmd.records import CycleRecord, Event
from wmmd.states import DaemonState

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Cycle:
    """What one cycle did (driver joint order, SI units)."""

    snap: Snapshot
    state: DaemonState  # after the cycle
    ref: Sample  # the reference at the cycle's end
    out: ControlOutput | None  # None: nothing commanded
    task: str  # the task (or move) being run or last run
    tracked: FloatArray | None  # reference − measured position (rad) while RUNNING, else None
    in_lap: bool  # the tracked error counts for the lap (the task proper, not its approach)
    lap_started: bool  # a run of a task started in this cycle
    lap_ended: bool  # the running task (or move) reached its end in this cycle
    control: ControlCall | None = None  # the controller's call this cycle (None: not called)


@dataclass(frozen=True, slots=True)
class ControlCall:
    """One call of the controller: whether learning was paused before it (``pause_learning``)
    and what it answered, whatever the supervisor then did with the answer."""

    paused: bool
    out: ControlOutput


@dataclass
class TrackingStats:
    """Sum of squared reference − measured position per joint while RUNNING, over the
    whole run and per lap (one run of a task to its end, without its approach move)."""

    n_joints: int
    sq: FloatArray = field(init=False)
    peak: FloatArray = field(init=False)
    samples: int = 0
    lap_sq: FloatArray = field(init=False)
    lap_samples: int = 0
    laps: list[tuple[str, FloatArray]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.sq = np.zeros(self.n_joints)
        self.peak = np.zeros(self.n_joints)
        self.lap_sq = np.zeros(self.n_joints)

    def __call__(self, cycle: Cycle) -> None:
        """Take one cycle: a lap's start, its error, a lap's end, in that order."""
        if cycle.lap_started:
            self.start_lap()
        if cycle.tracked is not None:
            self.add(cycle.tracked, lap=cycle.in_lap)
        if cycle.lap_ended:
            self.end_lap(cycle.task)

    def add(self, err: FloatArray, lap: bool = True) -> None:
        """Add one cycle's position error (rad); ``lap``: it counts for the lap too (the
        task proper, not the arm's approach move to the task's start)."""
        sq = err * err
        self.sq += sq
        np.maximum(self.peak, np.abs(err), out=self.peak)
        self.samples += 1
        if lap:
            self.lap_sq += sq
            self.lap_samples += 1

    def rms(self) -> FloatArray:
        """RMS error per joint (rad); zeros when nothing was tracked."""
        return np.sqrt(self.sq / self.samples) if self.samples else np.zeros(self.n_joints)

    def start_lap(self) -> None:
        """Forget the running lap's sums (a task starts)."""
        self.lap_sq = np.zeros(self.n_joints)
        self.lap_samples = 0

    def end_lap(self, task: str) -> None:
        """Keep the finished lap's RMS per joint (rad)."""
        if self.lap_samples:
            self.laps.append((task, np.sqrt(self.lap_sq / self.lap_samples)))


class RecordAssembler:
    """Builds each cycle's :class:`CycleRecord` for ``consumers`` (none: nothing is built,
    and ``seq`` counts only the cycles that had one)."""

    def __init__(self, n_joints: int) -> None:
        self.consumers: list[Callable[[CycleRecord], None]] = []
        self._n = n_joints
        self._seq = 0

    def __call__(self, cycle: Cycle) -> None:
        if not self.consumers:
            return
        self._seq += 1
        snap, ref, out = cycle.snap, cycle.ref, cycle.out
        zeros = np.zeros(self._n)
        rec = CycleRecord(
            t=snap.t, seq=self._seq, state=cycle.state.value,
            q=snap.position, v=snap.velocity, effort=snap.effort,
            q_ref=ref.q, v_ref=ref.v,
            setpoint=out.setpoint if out else zeros,
            effort_offset=out.effort_offset if out else zeros,
            terms=out.terms if out else {},
            odometry=snap.odometry, true_pose=snap.true_pose, base_ref=ref.base)
        for consumer in self.consumers:
            consumer(rec)


class EventSinks(list[Callable[[Event], None]]):
    """The consumers of the daemon's events, in the order they attached; calling the list
    hands an event to each (control thread). One that raises is logged (its traceback once)
    and skipped: the others, and the daemon's state change, go on."""

    def __call__(self, event: Event) -> None:
        for sink in self:
            try:
                sink(event)
            except Exception:  # a bug in a consumer must not end the loop
                self.failures += 1
                if self.failures == 1:
                    logger.exception("event sink %r failed (further failures counted)", sink)

    failures = 0
    """Events a sink failed to take."""
