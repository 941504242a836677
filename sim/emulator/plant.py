"""The physics behind the emulated drives: the MuJoCo model, or an ideal plant for tests.

Each SYNC the emulator hands the plant one command per joint (``None`` for a drive that is
not enabled: the joint is held where it stopped, as its brake would) and advances it by one
period. ``MujocoPlant`` reuses ``MujocoDriver``, whose drive models (position servo PD +
effort offset, velocity servo PI + effort offset, torque) mirror the CANopen profiles; its
servo gains are the drives' (0x60FB / 0x60F9 in their dictionaries: what the master wrote,
else the factory defaults), never MuJoCo's own defaults.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

from drivers.base import BaseGeometry, DriveMode, FloatArray, JointCommand, JointSpec
from drivers.mujoco_options import DriveGains, MujocoOptions

if TYPE_CHECKING:
    from drivers.mujoco import MujocoDriver

logger = logging.getLogger(__name__)


class Plant(Protocol):
    """What the emulator needs from a simulated robot."""

    position: FloatArray  # rad
    velocity: FloatArray  # rad/s
    effort: FloatArray  # N·m

    def step(self, commands: Sequence[JointCommand | None]) -> None:
        """Advance one period with ``commands`` (joint order)."""

    def set_gains(self, gains: Sequence[DriveGains | None]) -> None:
        """The drives' servo gains (joint order; None: a drive without gains)."""

    def close(self) -> None:
        """Release the plant (idempotent)."""


def gains_by_joint(joints: Sequence[JointSpec], gains: Sequence[DriveGains | None]
                   ) -> dict[str, DriveGains]:
    """MujocoOptions.gains from the drives' gains (a drive without: all zero)."""
    return {j.name: g or DriveGains() for j, g in zip(joints, gains, strict=True)}


def _hold_commands(joints: Sequence[JointSpec], commands: Sequence[JointCommand | None],
                   held: FloatArray) -> dict[str, JointCommand]:
    out = {}
    for i, (j, given) in enumerate(zip(joints, commands, strict=True)):
        held_value = float(held[i]) if j.mode is DriveMode.POSITION else 0.0
        out[j.name] = given or JointCommand.for_mode(j.mode, held_value)
    return out


class MujocoPlant:
    """The WMM in MuJoCo (``drivers.mujoco.MujocoDriver``), one period per step, with the
    servo gains in ``options`` (the emulator passes the drives')."""

    def __init__(self, joints: Sequence[JointSpec], geometry: BaseGeometry,
                 options: MujocoOptions) -> None:
        self.joints = tuple(joints)
        self.geometry = geometry
        self.options = options
        self.driver = self._start(options)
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

    def _start(self, options: MujocoOptions) -> MujocoDriver:
        from drivers.mujoco import MujocoDriver

        driver = MujocoDriver(self.joints, self.geometry, options)
        driver.configure()
        driver.activate()
        return driver

    def set_gains(self, gains: Sequence[DriveGains | None]) -> None:
        """New servo gains: the simulation restarts from its present state with them
        (drives write their gains at start-up, before they are enabled)."""
        wanted = gains_by_joint(self.joints, gains)
        if wanted == self.options.gains:
            return
        options = dataclasses.replace(self.options, gains=wanted)
        try:
            driver = self._start(options)
        except ValueError as exc:
            logger.warning("servo gains not taken (%s); keeping the previous ones", exc)
            return
        import mujoco

        old, new = self.driver.data, driver.data
        new.qpos[:], new.qvel[:], new.time = old.qpos, old.qvel, old.time
        mujoco.mj_forward(driver.model, new)
        self.driver.shutdown()
        self.driver, self.options = driver, options
        logger.info("servo gains from the drives: %s", wanted)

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
        self.gains: tuple[DriveGains | None, ...] = ()
        """The drives' gains, kept for inspection only."""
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

    def set_gains(self, gains: Sequence[DriveGains | None]) -> None:
        """The drives' gains do not apply: this plant follows its commands with a lag."""
        self.gains = tuple(gains)

    def close(self) -> None:
        """Nothing to release."""
