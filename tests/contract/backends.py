"""Backend factories for the driver contract suite.

Each factory builds a fresh driver of the WMM's default joint setup and knows how to provoke
and remove a fault on that backend. The SocketCAN factory needs a vcan and the emulator
process: its cases are marked ``vcan`` and run with the vcan tests (``python -m tests.vcan``,
inside User-Mode-Linux where the kernel has no CAN).
"""

from __future__ import annotations

import atexit
import dataclasses
import os
import time
from collections.abc import Callable
from typing import ClassVar, Protocol

import pytest

from drivers.base import DriveMode, Driver, JointSpec, JointStatus, LifecycleState
from drivers.canopen.options import SocketCanOptions
from drivers.canopen.profiles import PROFILES
from drivers.mujoco import MujocoDriver
from drivers.mujoco_options import MujocoOptions
from tests.vcan.procs import RECORD_DIR, EmulatorProcess, bus_options
from wmmd.options import DEFAULT_CONFIG, load_config

DEFAULT = load_config(DEFAULT_CONFIG)
DEFAULT_ROBOT = DEFAULT.robot
"""The default robot (config/wmmd.yaml): wheels on velocity drives, the arm on position
drives."""
VELOCITY_INTEGRAL = 30.0
"""N·m/rad: the suite's velocity drives integrate the rate error, as a real drive's PI does
(the daemon's derivation leaves it 0 unless controller.gains sets ki)."""
GAINS = {name: dataclasses.replace(g, ki=VELOCITY_INTEGRAL) if g.kv > 0 else g
         for name, g in DEFAULT.mujoco_options().gains.items()}
"""The default robot's simulated drive gains: derived from its controller.gains as the
daemon derives them, the velocity drives with an integral term."""
GEOMETRY = DEFAULT_ROBOT.geometry()
MODEL = str(DEFAULT_ROBOT.model_path())
"""The default robot's description file (MJCF)."""


def wmm_joints() -> tuple[JointSpec, ...]:
    """The default robot's joints, in driver order."""
    return tuple(j.spec() for j in DEFAULT_ROBOT.joints)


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
        return MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions(model=MODEL, gains=GAINS))

    def inject_fault(self, driver: Driver, joint: str) -> None:
        assert isinstance(driver, MujocoDriver)
        driver.inject_fault(joint, "contract test fault", 0x1234)

    def clear_fault(self, driver: Driver, joint: str) -> None:
        assert isinstance(driver, MujocoDriver)
        driver.clear_injected_fault()


OFFSET_SHIFT = 0.25
"""rad: the ideal plant's drive loops are compliant, so that a torque offset moves a joint
(as it does on MuJoCo's servos and a real drive)."""


def with_velocity_integral(options: SocketCanOptions) -> SocketCanOptions:
    """``options`` with the velocity drives' loop integrating the rate error
    (:data:`VELOCITY_INTEGRAL`, written by the master as on the MuJoCo backend's drives)."""
    joints = tuple(
        dataclasses.replace(j, gains=(j.gains[0], VELOCITY_INTEGRAL))
        if PROFILES[j.profile].drive_mode is DriveMode.VELOCITY else j for j in options.joints)
    return dataclasses.replace(options, joints=joints)


class SocketCanBackend:
    """The SocketCAN backend against one emulator process on the vcan, shared by the suite;
    the fault is a persistent drive FAULT (EMCY + statusword) of the joint's node."""

    emulator: ClassVar[EmulatorProcess | None] = None
    FAULT_TIMEOUT = 10.0
    """s: from the injection to the driver's FAULT and the joint's FAULT flag (read() cycles
    run meanwhile; ~0.1 s normally, seconds in a guest of a loaded host)."""

    def __init__(self) -> None:
        self.options = with_velocity_integral(bus_options(os.environ.get("WMMD_VCAN", "vcan0")))
        for joint in self.options.joints:  # a fresh bench: no fault left from a test
            self._emulator().inject(f"clear {joint.node_id}")

    def _emulator(self) -> EmulatorProcess:
        if SocketCanBackend.emulator is None:
            emu = EmulatorProcess(self.options.channel, RECORD_DIR / "contract.emulator.log",
                                  "--offset-shift", str(OFFSET_SHIFT), plant="ideal")
            atexit.register(emu.stop)
            SocketCanBackend.emulator = emu
        return SocketCanBackend.emulator

    def make(self) -> Driver:
        from drivers.canopen import make_driver

        return make_driver(self.options, wmm_joints(), GEOMETRY)

    def _node(self, joint: str) -> int:
        return self.options.joint(joint).node_id

    def inject_fault(self, driver: Driver, joint: str) -> None:
        self._emulator().inject(f"fault {self._node(joint)}")
        index = [j.name for j in driver.joints].index(joint)
        deadline = time.monotonic() + self.FAULT_TIMEOUT
        while time.monotonic() < deadline:  # the EMCY faults the driver, the drive's
            # statusword (the joint's FAULT flag) comes with a TPDO after it: wait for both
            if (driver.read().status[index] & JointStatus.FAULT
                    and driver.state is LifecycleState.FAULT):
                return

    def clear_fault(self, driver: Driver, joint: str) -> None:
        self._emulator().inject(f"clear {self._node(joint)}")


BACKENDS: dict[str, Callable[[], BackendFactory]] = {"mujoco": MujocoBackend,
                                                     "socketcan": SocketCanBackend}
"""Backend factories by name: the contract suite runs once per entry."""
MARKS: dict[str, pytest.MarkDecorator] = {"socketcan": pytest.mark.vcan}
"""Marks of a backend's cases (``vcan``: needs a vcan interface and the emulator)."""
