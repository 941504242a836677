"""The nominal Pinocchio model against MuJoCo on the same file and the public figures."""

from __future__ import annotations

import hashlib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from drivers.base import JointRole, wheel_indices
from tests.contract.backends import wmm_joints
from wmmd.model import RobotModel

MODEL_PATH = Path(__file__).resolve().parents[2] / "sim" / "models" / "wmm.xml"
PUBLIC_MASSES = (0.294, 1.683, 2.1, 1.683, 0.807, 0.819)  # kg, lwa4-canopen.md
PUBLIC_EFFORTS = (370.0, 370.0, 176.0, 176.0, 41.6, 20.1)  # N·m


@pytest.fixture(scope="module")
def nominal() -> RobotModel:
    return RobotModel.from_mjcf(MODEL_PATH)


@pytest.fixture(scope="module")
def mj() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    return model, mujoco.MjData(model)


def _arm_dofs(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    joints = [model.joint(j.name) for j in wmm_joints() if j.role is JointRole.ARM]
    return (np.array([j.qposadr[0] for j in joints]), np.array([j.dofadr[0] for j in joints]))


def _random_arm_poses(nominal: RobotModel, n: int) -> np.ndarray:
    lim = nominal.arm_limits
    return np.random.default_rng(7).uniform(lim.position_min, lim.position_max, (n, 6))


def test_the_joints_read_from_the_file_are_the_default_robots(nominal):
    joints = wmm_joints()
    assert nominal.joint_names == tuple(j.name for j in joints)
    assert nominal.arm_joints == tuple(j.name for j in joints if j.role is JointRole.ARM)
    assert [nominal.joint_names[i] for i in wheel_indices(joints)] == list(
        nominal.joint_names[:2])


def test_gravity_matches_mujoco_bias_at_rest(nominal, mj):
    model, data = mj
    qadr, dadr = _arm_dofs(model)
    for q_arm in _random_arm_poses(nominal, 8):
        mujoco.mj_resetData(model, data)
        data.qpos[qadr] = q_arm
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(nominal.gravity(q_arm), data.qfrc_bias[dadr], atol=1e-6)
    assert np.max(np.abs(nominal.gravity(q_arm))) > 1.0  # gravity is really there


def test_flange_pose_matches_mujoco_site(nominal, mj):
    model, data = mj
    qadr, _ = _arm_dofs(model)
    for q_arm in _random_arm_poses(nominal, 5):
        mujoco.mj_resetData(model, data)
        data.qpos[qadr] = q_arm
        mujoco.mj_kinematics(model, data)
        base = data.body("arm_base")
        rot = base.xmat.reshape(3, 3)
        expected = rot.T @ (data.site("flange").xpos - base.xpos)
        np.testing.assert_allclose(nominal.flange_pose(q_arm)[:3, 3], expected, atol=1e-9)


def test_zero_pose_reach_is_the_stated_layout(nominal):
    # shoulder 0.205 above the mount, upper arm 0.350, forearm 0.305, flange 0.100
    pose = nominal.flange_pose(np.zeros(6))
    np.testing.assert_allclose(pose[:3, 3], [0.0, 0.0, 0.205 + 0.350 + 0.305 + 0.100])


def test_masses_and_limits_are_the_public_figures(nominal, mj):
    model, _ = mj
    np.testing.assert_allclose(nominal.arm_masses, PUBLIC_MASSES)
    np.testing.assert_allclose([model.body(f"arm_link_{i}").mass[0] for i in range(1, 7)],
                               PUBLIC_MASSES)
    lim = nominal.arm_limits
    np.testing.assert_allclose(lim.effort_max, PUBLIC_EFFORTS)
    np.testing.assert_allclose(lim.position_max, [2.947, 2.947, 2.694, 2.947, 2.947, 2.947])
    np.testing.assert_allclose(lim.position_min, -lim.position_max)
    np.testing.assert_allclose(model.actuator_ctrlrange[2:, 1], PUBLIC_EFFORTS)
    assert model.body("payload").mass[0] == 0.0


def test_digest_is_the_sha256_of_the_file(nominal):
    assert nominal.digest == hashlib.sha256(MODEL_PATH.read_bytes()).hexdigest()


def test_gravity_rejects_a_wrong_shape(nominal):
    with pytest.raises(ValueError, match="shape"):
        nominal.gravity(np.zeros(5))


def test_a_tree_without_two_wheel_hinges_is_refused(tmp_path):
    lone_arm = """<mujoco><worldbody><body name="base"><freejoint name="base"/>
      <geom type="box" size="0.1 0.1 0.1"/>
      <body name="link" pos="0 0.2 0"><joint name="j" type="hinge" axis="0 0 1"/>
        <geom type="sphere" size="0.05"/></body></body></worldbody></mujoco>"""
    path = tmp_path / "lone.xml"
    path.write_text(lone_arm)
    with pytest.raises(ValueError, match="two wheel hinges"):
        RobotModel.from_mjcf(path)
