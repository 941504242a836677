"""The driver interface's own pieces: a joint's command built for its drive mode."""

from __future__ import annotations

import pytest

from drivers.base import (
    INTERFACE_SETS,
    PRIMARY_INTERFACE,
    DriveMode,
    Interface,
    JointCommand,
)


@pytest.mark.parametrize("mode", list(DriveMode))
def test_a_command_for_a_mode_sets_its_primary_interface(mode: DriveMode) -> None:
    offset = None if mode is DriveMode.EFFORT else 2.5
    jc = JointCommand.for_mode(mode, 1.25, offset)
    assert jc.setpoint(mode) == 1.25
    assert PRIMARY_INTERFACE[mode] in jc.interfaces() <= INTERFACE_SETS[mode]
    assert jc.effort_offset == offset


def test_the_offset_rides_on_a_position_or_velocity_drive() -> None:
    assert JointCommand.for_mode(DriveMode.POSITION, 0.5, 3.0) == JointCommand(
        position=0.5, effort_offset=3.0)
    assert JointCommand.for_mode(DriveMode.VELOCITY, -1.0) == JointCommand(velocity=-1.0)
    assert JointCommand(velocity=-1.0).setpoint(DriveMode.POSITION) is None


def test_a_torque_drive_takes_no_offset() -> None:
    assert JointCommand.for_mode(DriveMode.EFFORT, 4.0, 0.0).interfaces() == {Interface.EFFORT}
    with pytest.raises(ValueError, match="no effort_offset"):
        JointCommand.for_mode(DriveMode.EFFORT, 4.0, 1.0)
