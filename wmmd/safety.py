"""The safety supervisor: every cycle, before the command is written.

It checks the measured state (no drive fault, every drive enabled, fresh data, finite
numbers, position and velocity limits: every flag of the snapshot's joint status), the
following error against the reference, and the command's torques (finite, within the
effort limits). The first violation found is returned with the check, the joint, the
value and the limit; the daemon turns it into a stop (HOLD or
FAULT, as configured).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from drivers.base import FloatArray, JointRole, JointSpec, JointStatus, Snapshot

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SafetyOptions:
    """Limits the supervisor enforces beyond the joints' own hard limits."""

    position_margin: float = field(default=0.01, metadata={
        "doc": "tolerance beyond a joint's position limits before it trips", "unit": "rad",
        "min": 0.0})
    velocity_factor: float = field(default=1.25, metadata={
        "doc": "trip when |velocity| exceeds this times the joint's velocity limit",
        "min": 1.0})
    following_error_arm: float = field(default=0.2, metadata={
        "doc": "largest allowed |reference − measured| of an arm joint", "unit": "rad",
        "min": 0.0})
    following_error_wheel: float = field(default=10.0, metadata={
        "doc": "largest allowed |reference − measured| of a wheel angle", "unit": "rad",
        "min": 0.0})
    stale_cycles: int = field(default=3, metadata={
        "doc": "consecutive stale or missing samples of a joint tolerated before it trips",
        "min": 0})
    on_violation: Literal["hold", "fault"] = field(default="hold", metadata={
        "doc": "hold: stop and hold position (a new command may resume); "
               "fault: stop and latch FAULT until reset"})


@dataclass(frozen=True, slots=True)
class Violation:
    """What tripped: the check, the joint, the value seen and the limit."""

    check: str
    joint: str
    value: float
    limit: float

    def __str__(self) -> str:
        return f"{self.check} on {self.joint}: {self.value:.6g} (limit {self.limit:.6g})"


class Supervisor:
    """Vectorised limit checks over the joints of one driver."""

    def __init__(self, joints: Sequence[JointSpec], options: SafetyOptions) -> None:
        self.options = options
        self.names = tuple(j.name for j in joints)
        self.pos_min = np.array([j.position_min for j in joints]) - options.position_margin
        self.pos_max = np.array([j.position_max for j in joints]) + options.position_margin
        self.vel_max = np.array([j.velocity_max for j in joints]) * options.velocity_factor
        self.effort_max = np.array([j.effort_max for j in joints])
        self.follow_max = np.array([
            options.following_error_arm if j.role is JointRole.ARM
            else options.following_error_wheel for j in joints])
        self._stale = np.zeros(len(joints), dtype=np.int64)

    def check_state(self, snap: Snapshot) -> Violation | None:
        """Check one snapshot: data present and fresh, finite, within limits."""
        bad_data = (snap.status & (JointStatus.STALE | JointStatus.MISSING)) != 0
        self._stale = np.where(bad_data, self._stale + 1, 0)
        if (v := self._first("drive fault", (snap.status & JointStatus.FAULT) != 0,
                             snap.status.astype(np.float64), 0.0)) is not None:
            return v
        if (v := self._first("drive not enabled", (snap.status & JointStatus.NOT_ENABLED) != 0,
                             snap.status.astype(np.float64), 0.0)) is not None:
            return v
        if (v := self._first("stale data", self._stale > self.options.stale_cycles,
                             self._stale.astype(np.float64),
                             float(self.options.stale_cycles))) is not None:
            return v
        for name, values in (("position", snap.position), ("velocity", snap.velocity),
                             ("effort", snap.effort)):
            if (v := self._first(f"non-finite {name}", ~np.isfinite(values), values,
                                 0.0)) is not None:
                return v
        if (v := self._first("position below limit", snap.position < self.pos_min,
                             snap.position, self.pos_min)) is not None:
            return v
        if (v := self._first("position above limit", snap.position > self.pos_max,
                             snap.position, self.pos_max)) is not None:
            return v
        speed = np.abs(snap.velocity)
        return self._first("velocity limit", speed > self.vel_max, speed, self.vel_max)

    def check_following(self, measured: FloatArray, reference: FloatArray) -> Violation | None:
        """Check |reference − measured| against the following-error limits (rad)."""
        err = np.abs(reference - measured)
        return self._first("following error", ~(err <= self.follow_max), err, self.follow_max)

    def check_command(self, effort: FloatArray, setpoint: FloatArray) -> Violation | None:
        """Check a command: setpoints finite, torques (N·m) finite and within limits."""
        if (v := self._first("non-finite setpoint", ~np.isfinite(setpoint), setpoint,
                             0.0)) is not None:
            return v
        mag = np.abs(effort)
        return self._first("effort limit", ~(mag <= self.effort_max * (1 + 1e-9)), mag,
                           self.effort_max)

    def check_bounds(self, terms: Mapping[str, FloatArray],
                     bounds: Mapping[str, FloatArray]) -> Violation | None:
        """Check each named torque term (N·m) against the bound its controller declares."""
        for name, bound in bounds.items():
            mag = np.abs(terms[name])
            if (v := self._first(f"{name} bound", ~(mag <= bound * (1 + 1e-9)), mag,
                                 bound)) is not None:
                return v
        return None

    def reset(self) -> None:
        """Forget stale-data counts (after a reset of the drives)."""
        self._stale[:] = 0

    def _first(self, check: str, mask: np.ndarray, values: np.ndarray,
               limit: float | np.ndarray) -> Violation | None:
        if not mask.any():
            return None
        i = int(np.argmax(mask))
        lim = float(limit[i]) if isinstance(limit, np.ndarray) else limit
        return Violation(check, self.names[i], float(values[i]), lim)
