"""Damped-least-squares IK: the key poses of the open-door task, random poses, and the reasons
it gives when it cannot reach a pose."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wmmd.model import RobotModel
from wmmd.plan.ik import ArmIk, IkOptions
from wmmd.plan.open_door import DEFAULT_TASK, load_task

MODEL_PATH = Path(__file__).resolve().parents[2] / "sim" / "models" / "wmm.xml"
MARGIN = math.radians(1.0)


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_mjcf(MODEL_PATH)


@pytest.fixture(scope="module")
def ik(model) -> ArmIk:
    return ArmIk(model, IkOptions(joint_margin=MARGIN))


def _errors(model: RobotModel, q: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Position (m) and orientation (rad) error of the flange at ``q``, by the model's FK."""
    pose = model.flange_pose(q)
    rot = Rotation.from_matrix(pose[:3, :3].T @ target[:3, :3]).magnitude()
    return float(np.linalg.norm(pose[:3, 3] - target[:3, 3])), float(rot)


def test_every_key_pose_of_the_task_is_reached(model, ik):
    spec = load_task(DEFAULT_TASK)
    q = spec.seed
    for k in range(spec.points):
        target = np.eye(4)
        target[:3, :3] = spec.rotations[k].as_matrix()
        target[:3, 3] = spec.positions[k]
        result = ik.solve(target @ np.linalg.inv(spec.tool), q)
        assert result.converged, f"point {k + 1}: {result.reason}"
        e_pos, e_rot = _errors(model, result.q, target)
        assert e_pos < 1e-4 and math.degrees(e_rot) < 0.1, f"point {k + 1}"
        assert np.all(result.q >= ik.lower) and np.all(result.q <= ik.upper)
        q = result.q


def test_random_reachable_poses_from_a_nearby_seed(model, ik):
    rng = np.random.default_rng(3)
    lim = model.arm_limits
    for _ in range(40):
        q_true = rng.uniform(0.9 * lim.position_min, 0.9 * lim.position_max)
        target = model.flange_pose(q_true)
        result = ik.solve(target, q_true + rng.normal(0.0, 0.2, 6))
        assert result.converged, result.reason
        e_pos, e_rot = _errors(model, result.q, target)
        assert e_pos < 1e-4 and math.degrees(e_rot) < 0.1


def test_out_of_reach_is_reported(ik):
    target = np.eye(4)
    target[:3, 3] = [1.2, 0.0, 0.4]
    result = ik.solve(target, np.zeros(6))
    assert not result.converged
    assert result.reason.startswith("out of reach")
    assert "mm from the shoulder" in result.reason


def test_a_pose_beyond_a_joint_limit_is_reported(model, ik):
    # arm_3 at 2.69 rad is inside the file's limit (2.694) but not inside the 1° margin.
    q = np.array([0.3, 0.5, 2.69, 0.4, 0.8, 0.1])
    result = ik.solve(model.flange_pose(q), q)
    assert not result.converged
    assert result.reason.startswith("joint limit: arm_3")
    assert result.q[2] == pytest.approx(ik.upper[2])
    assert result.position_error > 1e-3


def test_seed_outside_the_limits_is_clamped(model, ik):
    q = np.array([0.2, 0.4, 1.0, 0.3, 0.6, 0.2])
    seed = q + np.array([0, 0, 0, 0, 0, 9.0])  # far beyond arm_6's limit
    result = ik.solve(model.flange_pose(q), seed)
    assert result.converged and np.all(result.q <= ik.upper)
