"""The daemon's timeline: the trajectory it follows and the reference time it is sampled at.

Reference time is driver time less the periods that late cycles skipped: the bus's own clock
repeated the last setpoint meanwhile, so the drives stood, and sampling the reference at
driver time would send two or more periods' step in one (a velocity spike and a following
error a drive would take as a jolt). A late loop makes a task take longer, never faster than
planned. A teleoperation move carries a dead-man deadline on driver time. Control thread
only; :attr:`Timeline.time` and :attr:`Timeline.trajectory` may be read from any thread.
"""

from __future__ import annotations

import numpy as np

from wmmd.plan.moves import Hold, Trajectory

JITTER_PERIODS = 1.5
"""A gap between two cycles up to this many periods is jitter and counts in full."""


class Timeline:
    """The trajectory being followed by a daemon of ``n_joints`` joints at ``period_s``."""

    def __init__(self, n_joints: int, period_s: float) -> None:
        self.period = period_s
        self.trajectory: Trajectory = Hold(np.zeros(n_joints))
        self.teleop_until: float | None = None
        """Driver time (s) by which a teleoperation move must be refreshed; None: none."""
        self._t: float | None = None  # driver time of the latest cycle (s)
        self._t0 = 0.0  # reference time at which the trajectory started (s)
        self._paused = 0.0  # driver time lost to skipped periods (s)

    def tick(self, t: float, *, count_gap: bool = True) -> None:
        """A cycle at driver time ``t`` (s); ``count_gap``: pause the reference over the
        periods skipped since the last one (not after an activation's own read)."""
        if count_gap and self._t is not None:
            gap = t - self._t
            if gap > JITTER_PERIODS * self.period:
                self._paused += gap - self.period
        self._t = t

    @property
    def now(self) -> float:
        """Reference time (s): driver time less the paused periods."""
        return (self._t or 0.0) - self._paused

    @property
    def time(self) -> float:
        """Reference time since the trajectory started (s)."""
        return self.now - self._t0

    def follow(self, trajectory: Trajectory, teleop_s: float | None = None) -> None:
        """Follow ``trajectory`` from now on; ``teleop_s``: a teleoperation move, ended by
        the dead-man unless refreshed within that many s."""
        self.trajectory = trajectory
        self._t0 = self.now
        self.teleop_until = None if teleop_s is None else (self._t or 0.0) + teleop_s

    def dead_man_expired(self) -> bool:
        """True (once: the deadline is cleared) when this cycle is past the teleoperation
        move's deadline."""
        if self.teleop_until is not None and (self._t or 0.0) > self.teleop_until:
            self.teleop_until = None
            return True
        return False
