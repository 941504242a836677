"""MujocoDriver.change_truth: the simulated truth changed at run time, between reads."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.mujoco import MujocoDriver
from drivers.mujoco_options import Disturbance, Perturbations
from tests.unit.test_mujoco_backend import (
    FLANGE_LEVER,
    G,
    apply_efforts,
    effort_command,
    make,
    torque_joints,
)

HORIZONTAL = {"arm_2": math.pi / 2}
"""The arm stretched out horizontally along +x: arm_2's lever to the flange is FLANGE_LEVER."""


def held_effort(d: MujocoDriver, cycles: int = 100) -> np.ndarray:
    """The arm drives' efforts (N·m) after holding the present pose for ``cycles`` reads."""
    for _ in range(cycles):
        snap = d.read()
    return snap.effort[2:].copy()


def payload_torque(d: MujocoDriver, joint: str, mass: float) -> float:
    """The torque (N·m) of the weight of ``mass`` at the payload's point about ``joint``'s
    axis, in the present pose."""
    model, data = d.model, d.data
    jid = model.joint(joint).id
    arm = data.xpos[model.body("payload").id] - data.xanchor[jid]
    return float(data.xaxis[jid] @ np.cross(arm, [0.0, 0.0, -mass * G]))


def test_a_payload_picked_up_grows_the_held_gravity_by_m_g_lever():
    mass = 2.0
    d = make(initial_positions=HORIZONTAL)
    d.activate()
    before = held_effort(d)
    d.change_truth(payload_mass=mass)
    after = held_effort(d)
    shift = after - before  # the drives hold against the weight's torque
    # the drives' stiffness lets the arm sag (≈ 20 mrad on arm_2 and arm_3): the lever
    # of the held pose, ≈ 0.1 % short of the straight arm's
    assert -shift[1] == pytest.approx(payload_torque(d, "arm_2", mass), rel=2e-3)
    assert -shift[2] == pytest.approx(payload_torque(d, "arm_3", mass), rel=2e-3)
    assert -shift[1] == pytest.approx(mass * G * FLANGE_LEVER, rel=5e-3)
    np.testing.assert_allclose(shift[[0, 3, 5]], 0.0, atol=1e-6)


def test_a_payload_changed_at_run_time_is_the_payload_compiled_in():
    compiled = make(perturbations=Perturbations(payload_mass=3.5))
    changed = make(perturbations=Perturbations(payload_mass=1.5))
    changed.change_truth(payload_mass=3.5)
    for field in ("body_mass", "body_subtreemass", "body_invweight0", "dof_invweight0",
                  "dof_M0", "actuator_acc0"):
        np.testing.assert_allclose(getattr(changed.model, field),
                                   getattr(compiled.model, field), rtol=1e-12, err_msg=field)


def test_friction_scale_multiplies_the_configured_dry_friction():
    friction = {"arm_1": 2.0, "arm_2": 1.0}
    free = make(torque_joints(), perturbations=Perturbations(friction_loss=friction))
    stuck = make(torque_joints(), perturbations=Perturbations(friction_loss=friction))
    stuck.change_truth(friction_scale=2.0)
    stuck.change_truth(friction_scale=2.0)  # a multiple of the configured, not compounded
    assert stuck.model.dof_frictionloss[stuck._dadr[2]] == pytest.approx(4.0)
    moved = apply_efforts(free, 10, arm_1=3.0)[0]
    held = apply_efforts(stuck, 10, arm_1=3.0)[0]
    assert abs(moved) > 0.05
    assert abs(held) < 0.05 * abs(moved)


def test_a_disturbance_switched_on_and_off():
    amplitude, omega = 4.0, 3.0
    d = make(torque_joints())
    d.change_truth(disturbance={"arm_1": Disturbance(amplitude, omega)})
    q = apply_efforts(d, 25)
    last_step_t = d.data.time - d.model.opt.timestep
    applied = d.data.qfrc_applied[d._dadr[2]]
    assert applied == pytest.approx(amplitude * math.sin(omega * last_step_t), rel=1e-9)
    assert abs(q[0]) > 1e-2
    d.change_truth(disturbance={})
    assert d.data.qfrc_applied[d._dadr[2]] == 0.0
    cmd = effort_command(d)
    d.write(cmd)
    v = d.read().velocity[2]
    d.write(cmd)
    assert abs(d.read().velocity[2]) <= abs(v)  # no torque left to drive it on


def test_a_change_the_driver_cannot_make_is_refused():
    d = make()
    with pytest.raises(ValueError, match="unknown joint"):
        d.change_truth(disturbance={"arm_9": Disturbance(1.0, 1.0)})
    with pytest.raises(ValueError, match="payload_mass"):
        d.change_truth(payload_mass=-1.0)
    with pytest.raises(ValueError, match="friction_scale"):
        d.change_truth(friction_scale=-0.5)
