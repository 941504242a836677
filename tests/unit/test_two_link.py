"""The 2-link plant of Eq. (74) and its inner PD loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.two_link import (
    InnerLoop,
    TwoLinkArm,
    TwoLinkParams,
    desired_velocity,
    mass,
    model_uncertainty,
)

P = (2.9, 0.76, 0.87, 3.04, 0.87)


def _still(t: float):
    return (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)


def _energy(arm: TwoLinkArm) -> float:
    m11, m12, m22 = mass(arm.q, arm.params)
    (v1, v2), (q1, q2), g = arm.qd, arm.q, arm.params.g
    kinetic = 0.5 * (m11 * v1 * v1 + 2 * m12 * v1 * v2 + m22 * v2 * v2)
    return kinetic + P[3] * g * math.sin(q1) + P[4] * g * math.sin(q1 + q2)


def test_mass_matrix_is_the_printed_one_and_positive_definite() -> None:
    for q2 in np.linspace(-math.pi, math.pi, 13):
        m11, m12, m22 = mass((0.4, float(q2)), TwoLinkParams())
        assert m11 == pytest.approx(2.9 + 0.76 + 2 * 0.87 * math.cos(q2))
        assert m12 == pytest.approx(0.76 + 0.87 * math.cos(q2))
        assert m22 == 0.76
        assert np.linalg.eigvalsh([[m11, m12], [m12, m22]]).min() > 0


def test_free_motion_conserves_energy() -> None:
    """No gains, friction, disturbance or torque: kinetic + potential energy is constant."""
    params = TwoLinkParams(coulomb=0.0, disturbance=0.0)
    arm = TwoLinkArm(params, InnerLoop(kp=(0.0, 0.0), kd=(0.0, 0.0), lam=(0.0, 0.0)),
                     q0=(0.3, 0.2), qd0=(0.5, -0.4))
    e0 = _energy(arm)
    for _ in range(100):
        arm.cycle(0.02, (0.0, 0.0), _still)
    assert arm.t == pytest.approx(2.0)
    assert abs(_energy(arm) - e0) < 1e-6 * abs(e0)
    assert arm.qd != (0.5, -0.4)


def test_gravity_torque_holds_the_arm_still() -> None:
    params = TwoLinkParams(disturbance=0.0)
    arm = TwoLinkArm(params, InnerLoop(kp=(0.0, 0.0), kd=(0.0, 0.0), lam=(0.0, 0.0)),
                     q0=(0.3, -0.2))
    q1, q2 = arm.q
    hold = (P[3] * 9.8 * math.cos(q1) + P[4] * 9.8 * math.cos(q1 + q2),
            P[4] * 9.8 * math.cos(q1 + q2))
    for _ in range(50):
        res = arm.cycle(0.02, hold, _still)
    np.testing.assert_allclose(arm.q, (0.3, -0.2), atol=1e-12)
    np.testing.assert_allclose(res.tau_mean, hold, rtol=1e-12)


def test_mean_torque_of_implicit_kd_is_kd_times_xi_increment() -> None:
    """With K_P = 0: mean τ = τ_ff + K_D·(ξ(T) − ξ(0))/T, since ∫K_D ξ̇ dt is exact."""
    inner = InnerLoop(kp=(0.0, 0.0), kd=(25.45, 20.15), lam=(2.0, 2.0))
    arm = TwoLinkArm(TwoLinkParams(), inner, q0=(0.1, -0.3), qd0=(0.2, 0.1), t0=1.0)

    def ref(t: float):
        return (0.1 * math.sin(t),) * 2, (0.1 * math.cos(t),) * 2, (-0.1 * math.sin(t),) * 2

    def xi() -> np.ndarray:
        vd, _ = desired_velocity(arm.q, arm.qd, ref(arm.t), inner.lam)
        return np.subtract(vd, arm.qd)

    xi0, tau_ff = xi(), (3.0, -1.0)
    res = arm.cycle(0.02, tau_ff, ref)
    expected = np.add(tau_ff, np.multiply(inner.kd, xi() - xi0) / 0.02)
    np.testing.assert_allclose(res.tau_mean, expected, rtol=1e-6, atol=1e-6)


def test_exact_model_feedforward_tracks_far_better_than_pd_alone() -> None:
    def ref(t: float):
        return (0.1 * math.sin(t),) * 2, (0.1 * math.cos(t),) * 2, (-0.1 * math.sin(t),) * 2

    def rms(feedforward: bool) -> float:
        arm = TwoLinkArm(TwoLinkParams(), InnerLoop())
        err = []
        for _ in range(500):
            r = ref(arm.t)
            vd, vdd = desired_velocity(arm.q, arm.qd, r, arm.inner.lam)
            ff = model_uncertainty(arm.q, arm.qd, vd, vdd, arm.t, arm.params)
            arm.cycle(0.02, ff if feedforward else (0.0, 0.0), ref)
            err.append(np.subtract(ref(arm.t)[0], arm.q))
        return float(np.sqrt(np.mean(np.square(err[250:]))))

    assert rms(True) < 0.05 * rms(False)


def test_odd_substeps_refused() -> None:
    arm = TwoLinkArm(TwoLinkParams(), InnerLoop())
    with pytest.raises(ValueError, match="even"):
        arm.cycle(0.02, (0.0, 0.0), _still, substeps=3)
    assert arm.t == 0.0 and arm.q == (0.0, 0.0)
