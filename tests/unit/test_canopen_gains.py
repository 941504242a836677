"""One source for the drives' loops on the bus: their gains come from controller.gains."""

from __future__ import annotations

import dataclasses

import pytest

from drivers.canopen.options import JointBusOptions
from wmmd.build import socketcan_options
from wmmd.config import ConfigError
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, load_config

VCAN = DEFAULT_CONFIG.parent / "wmmd-vcan.yaml"


def vcan_config(**changes: object) -> WmmdConfig:
    """The bench's configuration with ``changes`` to joint arm_1's bus options."""
    cfg = load_config(VCAN)
    joints = tuple(dataclasses.replace(j, **changes) if j.name == "arm_1" else j  # type: ignore[arg-type]
                   for j in cfg.socketcan.joints)
    return dataclasses.replace(cfg, socketcan=dataclasses.replace(cfg.socketcan, joints=joints))


def bus_joint(cfg: WmmdConfig, name: str) -> JointBusOptions:
    return socketcan_options(cfg, [j.spec() for j in cfg.robot.joints]).joint(name)


def test_written_gains_realise_the_controllers_feedback() -> None:
    """Position drives get (K_P·Λ, K_P), velocity drives (K_P, k_i): the torque offset's
    K_P·q̇_ref term is right only with the drive's damping K_P."""
    cfg = load_config(VCAN)
    g = cfg.controller.gains
    assert bus_joint(cfg, "arm_1").gains == (g["arm_1"].kp * g["arm_1"].lam, g["arm_1"].kp)
    assert bus_joint(cfg, "wheel_l").gains == (g["wheel_l"].kp, g["wheel_l"].ki)


def test_gains_stated_for_a_drive_that_takes_written_ones_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"socketcan\.joints\[2\]\.gains: arm_1: .*derived"):
        bus_joint(vcan_config(gains=(1000.0, 30.0)), "arm_1")


def test_fixed_gains_must_be_the_ones_the_controller_assumes() -> None:
    cfg = load_config(VCAN)
    g = cfg.controller.gains["arm_1"]
    assumed = (g.kp * g.lam, g.kp)
    fixed = bus_joint(vcan_config(write_gains=False, gains=assumed), "arm_1")
    assert fixed.gains == assumed and not fixed.write_gains
    with pytest.raises(ConfigError, match=r"arm_1: the drive's fixed gains \[1500.0, 40.0\] "
                                          r"are not what controller.gains assume"):
        bus_joint(vcan_config(write_gains=False, gains=(1500.0, 40.0)), "arm_1")
    with pytest.raises(ConfigError, match="fixed gains"):
        bus_joint(vcan_config(write_gains=False), "arm_1")  # a fixed loop, gains unstated
