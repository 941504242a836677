"""The first controller: servo setpoints with gravity feed-forward, PD + gravity on
torque drives.

Position drives get the reference position as setpoint and the nominal gravity torque
as offset; velocity drives (the wheels) get the reference rate plus a position
correction ``k_w (q_ref − q)``; torque drives get ``K_P (q_ref − q) + K_D (v_ref − v)``
plus gravity. Every torque is clipped to the joint's effort limit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.base import FloatArray, JointSpec, Snapshot
from wmmd.control.base import ControlOutput, JointLayout
from wmmd.plan.moves import Sample


@dataclass(frozen=True)
class PdOptions:
    """Gains of the PD + gravity controller."""

    gravity_compensation: bool = field(default=True, metadata={
        "doc": "add the nominal model's gravity torque as feed-forward"})
    wheel_position_gain: float = field(default=2.0, metadata={
        "doc": "velocity drives: rate correction per rad of position error", "unit": "1/s",
        "min": 0.0})
    torque_kp: float = field(default=100.0, metadata={
        "doc": "torque drives: position gain", "unit": "N·m/rad", "min": 0.0})
    torque_kd: float = field(default=10.0, metadata={
        "doc": "torque drives: velocity gain", "unit": "N·m·s/rad", "min": 0.0})


class PdGravity:
    """PD + gravity on the loop side of whatever drives the joints have."""

    name = "pd_gravity"

    def __init__(self, joints: Sequence[JointSpec], options: PdOptions,
                 gravity: Callable[[FloatArray], FloatArray]) -> None:
        self.layout = JointLayout(joints)
        self.options = options
        self.gravity = gravity

    def update(self, snap: Snapshot, ref: Sample, dt: float) -> ControlOutput:
        lay, o = self.layout, self.options
        grav = np.zeros_like(snap.position)
        if o.gravity_compensation:
            grav[lay.arm] = self.gravity(snap.position[lay.arm])
        pd = np.where(lay.effort, o.torque_kp * (ref.q - snap.position)
                      + o.torque_kd * (ref.v - snap.velocity), 0.0)
        torque = np.clip(grav + pd, -lay.effort_max, lay.effort_max)
        setpoint = np.where(lay.position, ref.q, 0.0)
        setpoint = np.where(lay.velocity, ref.v + o.wheel_position_gain * (ref.q - snap.position),
                            setpoint)
        setpoint = np.where(lay.effort, torque, setpoint)
        offset = np.where(lay.effort, 0.0, torque)
        return ControlOutput(setpoint, offset, {"gravity": grav, "feedback": pd})
