"""Backend factories for the driver contract suite.

Each factory builds a fresh driver of the WMM's default joint setup and knows how to provoke
and remove a fault on that backend. A later backend (SocketCAN) adds its factory here and
passes the same suite.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

from drivers.base import BaseGeometry, DriveMode, Driver, JointSpec
from drivers.mujoco import MujocoDriver, MujocoOptions

WHEEL_RADIUS = 0.10  # m, as in sim/models/wmm.xml
TRACK = 0.50  # m
GEOMETRY = BaseGeometry(WHEEL_RADIUS, TRACK)
WHEEL_VELOCITY_MAX = 10.0  # rad/s: 1.0 m/s of base speed
ARM_POSITION_MAX = (2.967 - 0.02,) * 2 + (2.714 - 0.02,) + (2.967 - 0.02,) * 3  # rad
ARM_EFFORT_MAX = (370.0, 370.0, 176.0, 176.0, 41.6, 20.1)  # N·m
ARM_VELOCITY_MAX = 1.26  # rad/s


def wmm_joints() -> tuple[JointSpec, ...]:
    """The default joints: wheels on velocity drives, the arm on position drives."""
    wheels = tuple(JointSpec(name, DriveMode.VELOCITY, -math.inf, math.inf,
                             WHEEL_VELOCITY_MAX, 20.0) for name in ("wheel_l", "wheel_r"))
    arm = tuple(JointSpec(f"arm_{i + 1}", DriveMode.POSITION, -ARM_POSITION_MAX[i],
                          ARM_POSITION_MAX[i], ARM_VELOCITY_MAX, ARM_EFFORT_MAX[i])
                for i in range(6))
    return wheels + arm


class BackendFactory(Protocol):
    """What the contract suite needs from a backend."""

    def make(self) -> Driver:
        """A new, unconfigured driver of the default joint setup."""
        ...

    def inject_fault(self, driver: Driver, joint: str) -> None:
        """Provoke a fault on ``joint`` whose cause persists until ``clear_fault``."""
        ...

    def clear_fault(self, driver: Driver, joint: str) -> None:
        """Remove the cause of the fault provoked on ``joint``."""
        ...


class MujocoBackend:
    """The MuJoCo backend with its default options (no perturbation)."""

    def make(self) -> Driver:
        return MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions())

    def inject_fault(self, driver: Driver, joint: str) -> None:
        assert isinstance(driver, MujocoDriver)
        driver.inject_fault(joint, "contract test fault", 0x1234)

    def clear_fault(self, driver: Driver, joint: str) -> None:
        assert isinstance(driver, MujocoDriver)
        driver.clear_injected_fault()


BACKENDS: dict[str, Callable[[], BackendFactory]] = {"mujoco": MujocoBackend}
"""Backend factories by name: the contract suite runs once per entry."""
