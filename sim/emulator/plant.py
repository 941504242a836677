"""The physics behind the emulated drives: the MuJoCo model, or an ideal plant for tests.

Each SYNC the emulator hands the plant one command per joint (``None`` for a drive that is
not enabled: the joint is held where it stopped, as its brake would) and advances it by one
period. ``MujocoPlant`` reuses ``MujocoDriver``, whose drive models (position servo PD +
effort offset, velocity servo PI + effort offset, torque) mirror the CANopen profiles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from drivers.base import BaseGeometry, DriveMode, FloatArray, JointCommand, JointSpec
from drivers.mujoco_options import MujocoOptions


class Plant(Protocol):
    """What the emulator needs from a simulated robot."""

    position: FloatArray  # rad
    velocity: FloatArray  # rad/s
    effort: FloatArray  # N·m

    def step(self, commands: Sequence[JointCommand | None]) -> None:
        """Advance one period with ``commands`` (joint order)."""

    def close(self) -> None:
        """Release the plant (idempotent)."""


def _hold_commands(joints: Sequence[JointSpec], commands: Sequence[JointCommand | None],
                   held: FloatArray) -> dict[str, JointCommand]:
    out = {}
    for i, (j, given) in enumerate(zip(joints, commands, strict=True)):
        c = given
        if c is None:
            if j.mode is DriveMode.POSITION:
                c = JointCommand(position=float(held[i]))
            elif j.mode is DriveMode.VELOCITY:
                c = JointCommand(velocity=0.0)
            else:
                c = JointCommand(effort=0.0)
        out[j.name] = c
    return out


class MujocoPlant:
    """The WMM in MuJoCo (``drivers.mujoco.MujocoDriver``), one period per step."""

    def __init__(self, joints: Sequence[JointSpec], geometry: BaseGeometry,
                 options: MujocoOptions) -> None:
        from drivers.mujoco import MujocoDriver

        self.joints = tuple(joints)
        self.driver = MujocoDriver(joints, geometry, options)
        self.driver.configure()
        self.driver.activate()
        snap = self.driver.read()
        self.position = snap.position.copy()
        self.velocity = snap.velocity.copy()
        self.effort = snap.effort.copy()
        self._held = self.position.copy()
        self._enabled = np.zeros(len(self.joints), dtype=bool)

    def step(self, commands: Sequence[JointCommand | None]) -> None:
        """One period; a joint whose drive is off is held at the position it stopped at."""
        enabled = np.array([c is not None for c in commands])
        newly_off = self._enabled & ~enabled
        self._held[newly_off] = self.position[newly_off]
        self._enabled = enabled
        self.driver.write(_hold_commands(self.joints, commands, self._held))
        snap = self.driver.read()
        self.position, self.velocity, self.effort = snap.position, snap.velocity, snap.effort

    def close(self) -> None:
        """Shut the simulation down."""
        self.driver.shutdown()


class IdealPlant:
    """Joints that follow their commands with a first-order lag (``tau`` s). With an
    ``offset_shift`` the drive loop is compliant: a torque offset at the joint's peak torque
    shifts a position joint's rest point by that many rad, a velocity joint's rate by that
    fraction of its top speed (the driver contract's torque-offset cases); with 0 the
    offsets cancel loads this plant does not have (the controller's gravity feed-forward).
    For tests of the protocol, where MuJoCo's dynamics do not matter (and where MuJoCo is
    too slow: under User-Mode-Linux)."""

    def __init__(self, joints: Sequence[JointSpec], period: float, tau: float = 0.04,
                 initial: Sequence[float] | None = None, offset_shift: float = 0.0) -> None:
        self.offset_shift = offset_shift
        self.joints = tuple(joints)
        self.period = period
        self.alpha = 1.0 - math.exp(-period / tau)
        n = len(self.joints)
        self.position = np.array(initial, dtype=float) if initial is not None else np.zeros(n)
        self.velocity = np.zeros(n)
        self.effort = np.zeros(n)

    def step(self, commands: Sequence[JointCommand | None]) -> None:
        """One period of the first-order response."""
        dt = self.period
        for i, (j, c) in enumerate(zip(self.joints, commands, strict=True)):
            if c is None:
                self.velocity[i] = 0.0
                self.effort[i] = 0.0
                continue
            shift = self.offset_shift * (c.effort_offset or 0.0) / j.effort_max
            if j.mode is DriveMode.POSITION:
                assert c.position is not None
                target = c.position + shift
                q = self.position[i] + self.alpha * (target - self.position[i])
                self.velocity[i] = (q - self.position[i]) / dt
                self.position[i] = q
                self.effort[i] = c.effort_offset or 0.0
            elif j.mode is DriveMode.VELOCITY:
                assert c.velocity is not None
                target = c.velocity + shift * j.velocity_max
                self.velocity[i] += self.alpha * (target - self.velocity[i])
                self.position[i] += self.velocity[i] * dt
                self.effort[i] = c.effort_offset or 0.0
            else:
                assert c.effort is not None
                self.velocity[i] += c.effort * dt
                self.position[i] += self.velocity[i] * dt
                self.effort[i] = c.effort

    def close(self) -> None:
        """Nothing to release."""
