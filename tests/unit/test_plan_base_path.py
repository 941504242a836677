"""The platform path: rotate and drive segments, wheel references, the nonholonomic check."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import BaseGeometry, DiffDriveOdometry
from wmmd.plan.base_path import BasePath, primitives, wheel_rates
from wmmd.plan.moves import PlanningError

GEOMETRY = BaseGeometry(wheel_radius=0.10, track=0.50)
SMOOTHSTEP_PEAK = 35 / 16  # peak of d/dτ (35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷), at τ = 1/2


def test_wheel_rates_by_hand():
    assert wheel_rates(0.5, 0.0, GEOMETRY) == pytest.approx((5.0, 5.0))
    assert wheel_rates(0.0, 1.0, GEOMETRY) == pytest.approx((-2.5, 2.5))
    # 0.2 m/s forward, 0.4 rad/s left: (0.2 ∓ 0.25·0.4) / 0.1
    assert wheel_rates(0.2, 0.4, GEOMETRY) == pytest.approx((1.0, 3.0))


def _turn_then_drive() -> BasePath:
    """Turn 90° left in place in 4 s, then drive 1 m straight ahead in 4 s."""
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2], [0.0, 1.0, math.pi / 2]])
    return BasePath.plan(poses, np.array([0.0, 4.0, 8.0]), GEOMETRY)


def test_known_path_gives_known_wheel_references():
    path = _turn_then_drive()
    # Mid-turn: ω = (π/2)/4 · 35/16; wheels ∓ ω·(b/2)/r = ∓ 2.5 ω.
    omega = math.pi / 2 / 4 * SMOOTHSTEP_PEAK
    _, rates, _ = path.wheels(2.0)
    np.testing.assert_allclose(rates, [-2.5 * omega, 2.5 * omega], rtol=1e-9)
    assert path.twist(2.0) == pytest.approx((0.0, omega))
    # End of the turn: wheels ∓ (π/2)·0.25/0.1 = ∓ 3.927 rad, at rest.
    angles, rates, acc = path.wheels(4.0)
    np.testing.assert_allclose(angles, [-1.25 * math.pi, 1.25 * math.pi], atol=1e-12)
    np.testing.assert_allclose(rates, 0.0, atol=1e-12)
    np.testing.assert_allclose(acc, 0.0, atol=1e-12)
    # Mid-drive: v = 1/4 · 35/16 = 0.546875 m/s, both wheels 5.46875 rad/s, no acceleration.
    _, rates, acc = path.wheels(6.0)
    np.testing.assert_allclose(rates, [5.46875, 5.46875], rtol=1e-9)
    np.testing.assert_allclose(acc, 0.0, atol=1e-9)
    # End: both wheels have rolled 1 m = 10 rad more; the platform is at (0, 1) facing +y.
    angles, _, _ = path.wheels(8.0)
    np.testing.assert_allclose(angles, [10 - 1.25 * math.pi, 10 + 1.25 * math.pi], atol=1e-12)
    np.testing.assert_allclose(path.pose(8.0), (0.0, 1.0, math.pi / 2), atol=1e-12)


def test_wheel_references_integrate_to_the_base_pose():
    path = _turn_then_drive()
    odo = DiffDriveOdometry(GEOMETRY)
    for t in np.arange(0.0, 8.0 + 1e-9, 1e-3):
        angles, _, _ = path.wheels(float(t))
        pose = odo.update(float(angles[0]), float(angles[1]))
        np.testing.assert_allclose((pose.x, pose.y, pose.theta), path.pose(float(t)),
                                   atol=1e-6)


def test_lateral_velocity_is_zero_along_a_path():
    path = _turn_then_drive()
    ts = np.linspace(0.0, 8.0, 4001)
    rates = path.table.evaluate(ts, 1)
    theta = path.table.evaluate(ts, 0)[:, 2]
    lateral = -rates[:, 0] * np.sin(theta) + rates[:, 1] * np.cos(theta)
    np.testing.assert_allclose(lateral, 0.0, atol=1e-12)
    assert np.max(np.hypot(rates[:, 0], rates[:, 1])) > 0.5  # it does move


def test_runs_group_same_kind_same_direction():
    q = -math.pi / 4
    poses = np.array([[0, 0, 0], [0, 0, q], [0.1, -0.1, q], [0.2, -0.2, q]])
    runs = primitives(poses)
    assert [(r.kind, r.first, r.last) for r in runs] == [("rotate", 0, 1), ("drive", 1, 3)]
    assert runs[1].progress == pytest.approx((0.0, math.sqrt(0.02), 2 * math.sqrt(0.02)))


def test_sideways_segment_is_refused_naming_the_points():
    # Table 1 read with θ_B counter-clockwise: facing +45°, then moving along (+x, −y).
    poses = np.array([[0, 0, 0], [0, 0, math.pi / 4], [0.1, -0.1, math.pi / 4]])
    with pytest.raises(PlanningError, match=r"points 2→3.*sideways"):
        primitives(poses)


def test_moving_while_turning_is_refused():
    poses = np.array([[0, 0, 0], [0.1, 0.0, 0.3]])
    with pytest.raises(PlanningError, match=r"points 1→2.*while turning"):
        primitives(poses)


def test_uneven_timing_that_would_reverse_is_refused():
    poses = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], dtype=float)
    with pytest.raises(PlanningError, match="reverse"):
        BasePath.plan(poses, np.array([0.0, 0.3, 10.0]), GEOMETRY)
