"""Jerk-limited joint-space references built with Ruckig (state-to-state, offline).

A :class:`Trajectory` is sampled by time since its start and returns position,
velocity and acceleration of every coordinate (rad, rad/s, rad/s²). Moves are computed
once when they start (a few µs), never inside a cycle's hot path.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Synchronization
from ruckig import Trajectory as RuckigTrajectory

from drivers.base import FloatArray

logger = logging.getLogger(__name__)


class PlanningError(ValueError):
    """A move that cannot be planned (limits, non-finite goal)."""


@dataclass(frozen=True, slots=True)
class BaseRef:
    """The platform's reference pose (x, y in m, θ in rad) and twist (v in m/s, ω in rad/s)."""

    x: float
    y: float
    theta: float
    v: float
    omega: float


@dataclass(frozen=True, slots=True)
class Sample:
    """A reference point: position, velocity, acceleration per coordinate, and the
    platform's reference pose where the trajectory plans one (None: wheel angles only)."""

    q: FloatArray
    v: FloatArray
    a: FloatArray
    base: BaseRef | None = None


class Trajectory(Protocol):
    """A reference over ``[0, duration]`` s; sampled beyond it, it holds its end."""

    @property
    def duration(self) -> float: ...

    def sample(self, t: float) -> Sample: ...


@dataclass(frozen=True, slots=True)
class KinematicLimits:
    """Per-coordinate velocity (rad/s), acceleration (rad/s²) and jerk (rad/s³) limits."""

    velocity: FloatArray
    acceleration: FloatArray
    jerk: FloatArray


class Hold:
    """Stand still at ``q``."""

    def __init__(self, q: FloatArray) -> None:
        z = np.zeros_like(q)
        self._sample = Sample(q.copy(), z, z.copy())

    @property
    def duration(self) -> float:
        return 0.0

    def sample(self, t: float) -> Sample:
        return self._sample


class RuckigMove:
    """A time-optimal jerk-limited move from ``start``.

    With a ``goal`` it ends at rest there; without one it brings every coordinate to the
    velocity ``target_velocity`` (default rest) wherever that happens, and beyond its end
    it keeps that velocity.
    """

    def __init__(self, start: Sample, limits: KinematicLimits, *,
                 goal: FloatArray | None = None,
                 target_velocity: FloatArray | None = None) -> None:
        n = start.q.size
        inp = InputParameter(n)
        inp.current_position = start.q.tolist()
        inp.current_velocity = start.v.tolist()
        inp.current_acceleration = start.a.tolist()
        inp.max_velocity = limits.velocity.tolist()
        inp.max_acceleration = limits.acceleration.tolist()
        inp.max_jerk = limits.jerk.tolist()
        inp.target_velocity = [0.0] * n if target_velocity is None else target_velocity.tolist()
        inp.target_acceleration = [0.0] * n
        if goal is None:
            inp.control_interface = ControlInterface.Velocity
            # phase-synchronised: every coordinate's profile is the same curve scaled, so
            # wheel rates keep their ratio and the platform stops on its own path
            inp.synchronization = Synchronization.Phase
        else:
            if not np.all(np.isfinite(goal)):
                raise PlanningError(f"goal is not finite: {goal.tolist()}")
            inp.target_position = goal.tolist()
        self._traj = RuckigTrajectory(n)
        result = Ruckig(n).calculate(inp, self._traj)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"ruckig could not plan the move: {result}")
        self._end = self._sample_raw(self._traj.duration)

    @property
    def duration(self) -> float:
        return float(self._traj.duration)

    def _sample_raw(self, t: float) -> Sample:
        q, v, a = self._traj.at_time(t)
        return Sample(np.asarray(q), np.asarray(v), np.asarray(a))

    def sample(self, t: float) -> Sample:
        past = t - self._traj.duration
        if past >= 0.0:
            end = self._end
            if not end.v.any():
                return end
            return Sample(end.q + end.v * past, end.v, np.zeros_like(end.a))
        return self._sample_raw(max(t, 0.0))


class Chain:
    """Jerk-limited moves through ``goals`` (absolute targets), all planned at once: each
    leg starts from where the previous ended, at rest, and is followed by ``dwell`` s of
    standing still."""

    def __init__(self, start: FloatArray, goals: Sequence[FloatArray],
                 limits: KinematicLimits, dwell: float = 0.0) -> None:
        self._legs: list[tuple[float, Trajectory]] = []
        t = 0.0
        here = Sample(start.copy(), np.zeros_like(start), np.zeros_like(start))
        for goal in goals:
            move = RuckigMove(here, limits, goal=goal)
            self._legs.append((t, move))
            t += move.duration + dwell
            here = move.sample(move.duration)
        self._duration = t
        self._end = here

    @property
    def duration(self) -> float:
        return self._duration

    def sample(self, t: float) -> Sample:
        for start, leg in reversed(self._legs):
            if t >= start:
                return leg.sample(t - start)
        return self._legs[0][1].sample(0.0) if self._legs else self._end
