"""What every controller takes and returns. Knows nothing of buses or telemetry."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from drivers.base import (
    Command,
    DriveMode,
    FloatArray,
    JointCommand,
    JointRole,
    JointSpec,
    Snapshot,
)
from wmmd.plan.moves import Sample

if TYPE_CHECKING:
    from wmmd.control.options import TrackingOptions
    from wmmd.fnn import Fnn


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

    def command(self, joints: Sequence[JointSpec]) -> Command:
        """The driver command: for each joint the interfaces of its drive mode."""
        return {joint.name: JointCommand.for_mode(joint.mode, float(self.setpoint[i]),
                                                  float(self.effort_offset[i]))
                for i, joint in enumerate(joints)}


class Controller(Protocol):
    """A control law evaluated once per cycle. What else a controller can do is one of
    the optional protocols below, checked with ``isinstance``."""

    name: str

    def update(self, snap: Snapshot, ref: Sample, dt: float) -> ControlOutput:
        """Compute the command for this cycle; ``dt`` is the period in s."""
        ...


@runtime_checkable
class Learning(Protocol):
    """A controller that learns online: its network (the learned state the service
    persists, a :class:`wmmd.statestore.Persistable`) and its learning statistics."""

    fnn: Fnn

    def stats(self) -> dict[str, float | int]:
        """Learning statistics for telemetry and the exit summary."""
        ...

    def pause_learning(self) -> None:
        """This cycle's data cannot be trusted (a supervisor trip, a joint's sample not OK,
        HOLD after a violation): the next :meth:`update` learns nothing, and no training pair
        spans it."""
        ...


@runtime_checkable
class Retunable(Protocol):
    """A controller that takes new gains while it runs (a reload, at a cycle boundary)."""

    def retune(self, options: TrackingOptions) -> None:
        """Take ``options`` or raise ValueError, changing nothing, naming what it cannot."""
        ...


def learning_stats(controller: Controller) -> dict[str, float | int]:
    """The learning statistics of ``controller``; empty for one that does not learn."""
    return controller.stats() if isinstance(controller, Learning) else {}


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
