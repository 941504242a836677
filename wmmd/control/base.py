"""What every controller takes and returns. Knows nothing of buses or telemetry."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from drivers.base import DriveMode, FloatArray, JointRole, JointSpec, Snapshot
from wmmd.plan.moves import Sample


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One cycle's command, per joint in driver order.

    ``setpoint`` is rad for a position drive, rad/s for a velocity drive and N·m for a
    torque drive; ``effort_offset`` (N·m) is the feed-forward a position or velocity
    drive adds (0 for torque drives). ``terms`` names the loop-side torque terms (N·m)
    that make up the offset or torque, for telemetry.
    """

    setpoint: FloatArray
    effort_offset: FloatArray
    terms: Mapping[str, FloatArray]
    bounds: Mapping[str, FloatArray] = field(default_factory=dict)
    """The bound (N·m, per joint) a term must stay within, by term name; the supervisor
    checks every term that has one."""


class Controller(Protocol):
    """A control law evaluated once per cycle."""

    name: str

    def update(self, snap: Snapshot, ref: Sample, dt: float) -> ControlOutput:
        """Compute the command for this cycle; ``dt`` is the period in s."""
        ...


class JointLayout:
    """Index sets of a joint list by drive mode and role, and the effort limits."""

    def __init__(self, joints: Sequence[JointSpec]) -> None:
        self.names = tuple(j.name for j in joints)
        modes = [j.mode for j in joints]
        self.position: npt.NDArray[np.bool_] = np.array([m is DriveMode.POSITION for m in modes])
        self.velocity: npt.NDArray[np.bool_] = np.array([m is DriveMode.VELOCITY for m in modes])
        self.effort: npt.NDArray[np.bool_] = np.array([m is DriveMode.EFFORT for m in modes])
        self.arm: npt.NDArray[np.int64] = np.array(
            [i for i, j in enumerate(joints) if j.role is JointRole.ARM], dtype=np.int64)
        self.effort_max = np.array([j.effort_max for j in joints])

    def commanded_effort(self, out: ControlOutput) -> FloatArray:
        """The torque a command asks of each joint's drive beyond its own loop (N·m)."""
        return np.where(self.effort, out.setpoint, out.effort_offset)
