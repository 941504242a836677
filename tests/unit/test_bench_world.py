"""wmmd bench tracking's split of the error in the world: constructed laps, known values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import Pose2D
from wmmd.bench.tracking import Lap, lap_metrics, since_start
from wmmd.bench.world import WORLD_KEYS, heading_rms, position_rms, world_metrics

ARM = slice(2, 8)


def constructed_lap(n: int = 50) -> Lap:
    """A lap along x whose odometry is 3 mm behind the plan and 0.01 rad off its heading,
    whose true pose is 4 mm to the left of the odometry and 0.02 rad further turned; the
    flange from odometry 6 mm above the plan's, the true one 8 mm beside that."""
    lap = Lap()
    for k in range(n):
        x = 0.01 * k
        q_plan = np.full(8, 0.1 * k)
        lap.t.append(0.02 * k)
        lap.q_plan.append(q_plan)
        lap.q_ref.append(q_plan + np.r_[0.0, 0.0, np.full(6, 0.002)])
        lap.q.append(q_plan + np.r_[0.0, 0.0, np.full(6, 0.001)])
        lap.pose_plan.append((x, 0.0, 0.5))
        lap.pose_odom.append((x - 0.003, 0.0, 0.51))
        lap.pose_true.append((x - 0.003, 0.004, 0.53))
        lap.base_ref.append((x, 0.0))
        lap.base.append((x - 0.003, 0.004))
        f = np.array([x + 0.5, 0.2, 0.8])
        lap.flange_plan.append(f)
        lap.flange_odom.append(f + np.array([0.0, 0.0, 0.006]))
        lap.flange_true.append(f + np.array([0.008, 0.0, 0.006]))
    return lap


def test_a_lap_s_error_splits_into_what_odometry_sees_and_what_it_does_not() -> None:
    m = lap_metrics(constructed_lap(), ARM)
    assert m["odom_vs_plan_pos_rms_m"] == pytest.approx(0.003)
    assert m["odom_vs_plan_heading_rms_rad"] == pytest.approx(0.01)
    assert m["true_vs_odom_pos_rms_m"] == pytest.approx(0.004)
    assert m["true_vs_odom_heading_rms_rad"] == pytest.approx(0.02)
    assert m["base_pos_rms_m"] == pytest.approx(0.005)  # 3-4-5: the two parts at right angles
    assert m["flange_odom_vs_plan_rms_m"] == pytest.approx(0.006)
    assert m["flange_true_vs_odom_rms_m"] == pytest.approx(0.008)
    assert m["flange_pos_rms_m"] == pytest.approx(0.010)
    assert m["duration_s"] == pytest.approx(0.98)


def test_the_arm_error_is_kept_against_the_commanded_and_the_planned_reference() -> None:
    m = lap_metrics(constructed_lap(), ARM)
    assert m["arm_joint_rms_rad"] == pytest.approx(0.001)  # q_ref − q
    assert m["arm_joint_max_rad"] == pytest.approx(0.001)
    assert m["arm_joint_plan_rms_rad"] == pytest.approx(0.001)  # q_plan − q, other sign


def test_a_heading_error_is_wrapped_across_pi() -> None:
    assert heading_rms(np.array([math.pi - 0.01]), np.array([-math.pi + 0.02])) == \
        pytest.approx(0.03)
    two = position_rms(np.zeros((2, 2)), np.array([[0.003, 0.004], [0.0, 0.0]]))
    assert two == pytest.approx(0.005 / math.sqrt(2))


def test_the_metrics_name_every_key_they_return() -> None:
    z = np.zeros((3, 3))
    assert tuple(world_metrics(z, z, z, z, z, z)) == WORLD_KEYS


def test_an_empty_lap_is_refused() -> None:
    with pytest.raises(RuntimeError, match="no running cycle"):
        lap_metrics(Lap(), ARM)


def test_the_true_pose_is_counted_from_the_lap_s_start() -> None:
    # odometry at (1, 2, 0.5) while the truth was at (1.1, 1.9, 0.3): the drift of the laps
    # before. The truth then moved 0.2 m along its own heading and turned 0.1 rad: counted
    # from the start, that is 0.2 m along odometry's heading from (1, 2), heading 0.6.
    odom0, true0 = Pose2D(1.0, 2.0, 0.5), Pose2D(1.1, 1.9, 0.3)
    moved = Pose2D(1.1 + 0.2 * math.cos(0.3), 1.9 + 0.2 * math.sin(0.3), 0.4)
    got = since_start(moved, odom0, true0)
    assert (got.x, got.y, got.theta) == pytest.approx(
        (1.0 + 0.2 * math.cos(0.5), 2.0 + 0.2 * math.sin(0.5), 0.6), abs=1e-12)
    assert since_start(true0, odom0, true0) == pytest.approx(odom0)
