"""The 2-link arm of the paper's Eq. (74) with friction, disturbance and the inner PD loop.

    M(q)q̈ + V(q, q̇)q̇ + G(q) + F(q̇) + τ_d = τ

with M, V, G as printed in Sect. 5.1, F = f_c·sgn(q̇), τ_d = [a·sin t, a·sin t].
Units: rad, rad/s, N·m, s.

Two rates (see docs/fnn.md): the 20 ms control cycle holds a feedforward torque τ_ff (FNN and
robust terms) constant, while the feedback K_P·ξ + K_D·ξ̇ acts continuously inside the
integration, with K_D·ξ̇ in the implicit form of Eq. (67): with ξ = v_d − q̇,
v_d = q̇_r + Λ(q_r − q) and τ = τ_ff + K_P ξ + K_D (v̇_d − q̈),

    (M + K_D) q̈ = τ_ff + K_P ξ + K_D v̇_d − V q̇ − G − F − τ_d .

This is the paper's analysis form of the PD term (K_D acts as added inertia); a sampled
K_D·ξ̇ by backward difference diverges at any sample time with these gains.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

logger = logging.getLogger(__name__)

Vec2 = tuple[float, float]
Reference = Callable[[float], tuple[Vec2, Vec2, Vec2]]
"""t (s) → (q_r, q̇_r, q̈_r), each a pair (rad, rad/s, rad/s²)."""
JOINTS = 2
"""Joints of the arm: the length of every Vec2."""
MIN_SUBSTEPS = 2
"""RK4 steps per control period at least (an even number: the cycle's middle falls on a
step boundary)."""


@dataclass(frozen=True)
class TwoLinkParams:
    """Plant parameters of Sect. 5.1: p = [p1..p5] (kg·m² and kg·m), g (m/s²)."""

    p: tuple[float, float, float, float, float] = (2.9, 0.76, 0.87, 3.04, 0.87)
    g: float = 9.8
    coulomb: float = 0.02
    """Friction F = coulomb·sgn(q̇), N·m."""
    disturbance: float = 20.0
    """τ_d = disturbance·[sin t, sin t], N·m."""


@dataclass(frozen=True)
class InnerLoop:
    """The continuous feedback: K_P, K_D (N·m·s/rad, N·m·s²/rad) and Λ (1/s) per joint."""

    kp: Vec2 = (35.26, 38.45)
    kd: Vec2 = (25.45, 20.15)
    lam: Vec2 = (2.0, 2.0)


def mass(q: Vec2, p: TwoLinkParams) -> tuple[float, float, float]:
    """Entries (m11, m12, m22) of the symmetric inertia matrix M(q)."""
    p1, p2, p3, _, _ = p.p
    c2 = math.cos(q[1])
    return p1 + p2 + 2.0 * p3 * c2, p2 + p3 * c2, p2


def bias(q: Vec2, qd: Vec2, t: float, p: TwoLinkParams) -> Vec2:
    """V(q, q̇)q̇ + G(q) + F(q̇) + τ_d(t), N·m."""
    _, _, p3, p4, p5 = p.p
    s2 = math.sin(q[1])
    g2 = p5 * p.g * math.cos(q[0] + q[1])
    dist = p.disturbance * math.sin(t)
    v1 = -p3 * qd[1] * s2 * qd[0] - p3 * (qd[0] + qd[1]) * s2 * qd[1]
    v2 = p3 * qd[0] * s2 * qd[0]
    return (
        v1 + p4 * p.g * math.cos(q[0]) + g2 + p.coulomb * _sgn(qd[0]) + dist,
        v2 + g2 + p.coulomb * _sgn(qd[1]) + dist,
    )


def _sgn(x: float) -> float:
    return float(x > 0.0) - float(x < 0.0)


def desired_velocity(q: Vec2, qd: Vec2, ref: tuple[Vec2, Vec2, Vec2], lam: Vec2
                     ) -> tuple[Vec2, Vec2]:
    """Kinematic layer: v_d = q̇_r + Λ(q_r − q) and v̇_d = q̈_r + Λ(q̇_r − q̇)."""
    (qr, qdr, qddr) = ref
    vd = (qdr[0] + lam[0] * (qr[0] - q[0]), qdr[1] + lam[1] * (qr[1] - q[1]))
    vdd = (qddr[0] + lam[0] * (qdr[0] - qd[0]), qddr[1] + lam[1] * (qdr[1] - qd[1]))
    return vd, vdd


@dataclass
class CycleResult:
    """What one control cycle produced: mean applied torque and the mid-cycle signals."""

    tau_mean: Vec2
    """Applied torque τ_ff + K_P ξ + K_D ξ̇ averaged over the cycle, N·m."""
    mid_vd: Vec2
    mid_vdd: Vec2
    mid_v: Vec2
    """v_d, v̇_d, v = q̇ at the middle of the cycle (rad/s, rad/s², rad/s)."""


class TwoLinkArm:
    """The plant and its inner loop, integrated by fixed-step RK4 (state q, q̇, ∫τ dt)."""

    def __init__(self, params: TwoLinkParams, inner: InnerLoop, q0: Vec2 = (0.0, 0.0),
                 qd0: Vec2 = (0.0, 0.0), t0: float = 0.0) -> None:
        self.params = params
        self.inner = inner
        self.q = q0
        self.qd = qd0
        self.t = t0

    def _deriv(self, t: float, y: list[float], tau_ff: Vec2, reference: Reference
               ) -> tuple[list[float], Vec2, Vec2]:
        """(ẏ, v_d, v̇_d) for y = [q1, q2, q̇1, q̇2, ∫τ1, ∫τ2]."""
        q, qd = (y[0], y[1]), (y[2], y[3])
        vd, vdd = desired_velocity(q, qd, reference(t), self.inner.lam)
        kp, kd = self.inner.kp, self.inner.kd
        m11, m12, m22 = mass(q, self.params)
        b = bias(q, qd, t, self.params)
        rhs = [tau_ff[i] + kp[i] * (vd[i] - qd[i]) + kd[i] * vdd[i] - b[i] for i in (0, 1)]
        a11, a22 = m11 + kd[0], m22 + kd[1]
        det = a11 * a22 - m12 * m12
        qdd = ((a22 * rhs[0] - m12 * rhs[1]) / det, (a11 * rhs[1] - m12 * rhs[0]) / det)
        tau = [tau_ff[i] + kp[i] * (vd[i] - qd[i]) + kd[i] * (vdd[i] - qdd[i]) for i in (0, 1)]
        return [qd[0], qd[1], qdd[0], qdd[1], tau[0], tau[1]], vd, vdd

    def cycle(self, period: float, tau_ff: Vec2, reference: Reference,
              substeps: int = 10) -> CycleResult:
        """Advance one control period (s) holding τ_ff (N·m); ``substeps`` must be even."""
        if substeps < MIN_SUBSTEPS or substeps % 2:
            raise ValueError(f"substeps must be even and ≥ {MIN_SUBSTEPS}, got {substeps}")
        h = period / substeps
        y = [self.q[0], self.q[1], self.qd[0], self.qd[1], 0.0, 0.0]
        t = self.t
        mid: tuple[Vec2, Vec2, Vec2] = ((0.0, 0.0),) * 3
        for k in range(substeps):
            if 2 * k == substeps:
                _, vd, vdd = self._deriv(t, y, tau_ff, reference)
                mid = (vd, vdd, (y[2], y[3]))
            k1 = self._deriv(t, y, tau_ff, reference)[0]
            k2 = self._deriv(t + h / 2, _axpy(y, h / 2, k1), tau_ff, reference)[0]
            k3 = self._deriv(t + h / 2, _axpy(y, h / 2, k2), tau_ff, reference)[0]
            k4 = self._deriv(t + h, _axpy(y, h, k3), tau_ff, reference)[0]
            y = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                 for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)]
            t += h
        self.q, self.qd, self.t = (y[0], y[1]), (y[2], y[3]), self.t + period
        return CycleResult((y[4] / period, y[5] / period), *mid)


def _axpy(y: list[float], h: float, k: list[float]) -> list[float]:
    return [a + h * b for a, b in zip(y, k, strict=True)]


def model_uncertainty(q: Vec2, qd: Vec2, vd: Vec2, vdd: Vec2, t: float,
                      p: TwoLinkParams) -> Vec2:
    """g(θ) of Eq. (59) on the true plant: M v̇_d + V v_d + G + F + τ_d, N·m."""
    m11, m12, m22 = mass(q, p)
    _, _, p3, _, _ = p.p
    s2 = math.sin(q[1])
    b = bias(q, qd, t, p)
    # bias() holds V(q, q̇)q̇; replace it by V(q, q̇)v_d
    vq = (-p3 * qd[1] * s2 * qd[0] - p3 * (qd[0] + qd[1]) * s2 * qd[1], p3 * qd[0] * s2 * qd[0])
    vv = (-p3 * qd[1] * s2 * vd[0] - p3 * (qd[0] + qd[1]) * s2 * vd[1], p3 * qd[0] * s2 * vd[0])
    return (m11 * vdd[0] + m12 * vdd[1] + b[0] - vq[0] + vv[0],
            m12 * vdd[0] + m22 * vdd[1] + b[1] - vq[1] + vv[1])
