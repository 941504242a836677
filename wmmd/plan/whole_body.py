"""Whole-body compensation: the flange's planned pose held in the world by the arm against
the platform's error as odometry sees it, one correction of the arm's reference per cycle.

The plan puts the flange at ``P(ref)·M·F(q_plan)`` in the world (P a platform pose, M the
arm-base frame on the platform, F the arm's forward kinematics). The platform stands at
``P(odom)`` instead, so the arm is given ``q`` with ``F(q) = G·F(q_plan)``,
``G = M⁻¹·P(odom)⁻¹·P(ref)·M``: damped least squares on the flange's LOCAL Jacobian
(Pinocchio), two Gauss-Newton steps from ``q_plan`` (micrometres left). The velocity is the
target's twist mapped the same way: the plan's flange twist carried by G plus the twist of G
itself, from the planned platform twist and the odometry's (the measured wheel rates), so
that q̇_ref is the rate of q_ref and nothing jumps; only the difference from the plan goes
through the damped inverse, so a zero error gives the plan back. The correction's own
acceleration is not modelled: q̈_ref stays the plan's. Every joint stays inside its position
and velocity limits (clipped; a joint at a position limit gets no rate out of its range)
and the correction is scaled down to :attr:`WholeBody.max_correction` rad on its largest
joint, so that near a singularity it degrades instead of growing. A pure function of its
inputs (the replay re-runs nothing of it: the recording holds the corrected reference).
Units: m, rad, s.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from drivers.base import FloatArray, JointSpec, Pose2D
from wmmd.model import ACTUATED_DOF, WHEEL_DOF, RobotModel
from wmmd.plan.moves import Sample

logger = logging.getLogger(__name__)

DAMPING = 0.01
"""λ of the damped least squares (JJᵀ + λ²I)⁻¹ (m and rad: the Jacobian's mixed units)."""
MAX_CORRECTION = 0.3
"""rad: the largest correction of one joint; a larger one is scaled down, every joint alike
(the baselines' platform heading errors ask for up to 0.27 rad on the open-door task)."""


def planar(x: float, y: float, theta: float) -> pin.SE3:
    """A planar pose (m, m, rad ccw) on the floor as a rigid transform."""
    c, s = math.cos(theta), math.sin(theta)
    return pin.SE3(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                   np.array([x, y, 0.0]))


class WholeBody:
    """The correction of ``model``'s arm reference (joints ``joints`` in driver order:
    the two wheels, then the arm; their position and velocity limits are kept)."""

    def __init__(self, model: RobotModel, joints: Sequence[JointSpec], *,
                 damping: float = DAMPING, max_correction: float = MAX_CORRECTION) -> None:
        if len(joints) != ACTUATED_DOF:
            raise ValueError(f"{len(joints)} joints, expected {ACTUATED_DOF}")
        arm = joints[WHEEL_DOF:]
        self.lower = np.array([j.position_min for j in arm])
        self.upper = np.array([j.position_max for j in arm])
        self.rate = np.array([j.velocity_max for j in arm])
        self.damping = damping
        self.max_correction = max_correction
        self._radius, self._track = model.wheel_radius, model.track
        self._m = model.model
        self._d = self._m.createData()
        self._qi, self._vi = model.arm_q_index, model.arm_v_index
        self._flange = self._m.getFrameId(model.FLANGE_FRAME)
        self._q = model.configuration(Pose2D(), np.zeros(ACTUATED_DOF)).copy()
        pin.framesForwardKinematics(self._m, self._d, self._q)
        self._mount = self._d.oMf[self._m.getFrameId(model.ARM_BASE_FRAME)].copy()
        self._mount_inv = self._mount.inverse()
        self._eye = np.eye(6) * damping ** 2
        self._rhs = np.empty((6, 2))  # the second step's and the velocity's right-hand sides

    def _kinematics(self, q_arm: FloatArray) -> tuple[pin.SE3, FloatArray]:
        """The flange in the arm-base frame and its LOCAL Jacobian (6×6) at ``q_arm``."""
        m, d = self._m, self._d
        self._q[self._qi] = q_arm
        pin.computeJointJacobians(m, d, self._q)  # and the joints' placements
        flange = pin.updateFramePlacement(m, d, self._flange)
        jac = pin.getFrameJacobian(m, d, self._flange, pin.LOCAL)
        return self._mount_inv * flange, jac[:, self._vi]

    def _solve(self, jac: FloatArray, err: FloatArray) -> FloatArray:
        """The damped least-squares answer Jᵀ(JJᵀ + λ²I)⁻¹·err (err (6,) or (6, k)), by
        Cholesky (LAPACK's dposv: the matrix is symmetric positive definite for λ > 0)."""
        _, x, info = dposv(jac @ jac.T + self._eye, err)
        if info != 0:
            raise ValueError(f"whole-body correction: no solution (LAPACK dposv info {info}); "
                             f"the Jacobian holds {jac.tolist()}")
        return np.asarray(jac.T @ x)

    def correct(self, ref: Sample, odometry: Pose2D, velocity: FloatArray) -> Sample:
        """``ref`` with its arm part corrected for the platform at ``odometry`` instead of
        ``ref.base``; ``velocity``: the measured joint rates (rad/s, driver order), whose
        wheel rates give the odometry's twist. ``ref`` itself when it plans no platform.

        Two Gauss-Newton steps from the plan's joints; the second step and the velocity
        share one Jacobian and one 6×6 factorisation (right-hand sides side by side)."""
        base = ref.base
        if base is None:
            return ref
        arm = slice(WHEEL_DOF, None)
        q_plan, v_plan = ref.q[arm], ref.v[arm]
        c, s = math.cos(odometry.theta), math.sin(odometry.theta)
        dx, dy = base.x - odometry.x, base.y - odometry.y
        shift = planar(c * dx + s * dy, c * dy - s * dx, base.theta - odometry.theta)
        g = self._mount_inv * shift * self._mount
        f_plan, j_plan = self._kinematics(q_plan)
        target = g * f_plan
        ierr = f_plan.actInv(target)
        q = q_plan + self._solve(pin.Jlog6(ierr.inverse()) @ j_plan, pin.log6(ierr).vector)
        f, jac = self._kinematics(q)
        twist = self._target_twist(ref, velocity, shift, g, f_plan, j_plan @ v_plan, target)
        rhs = self._rhs
        rhs[:, 0] = pin.log6(f.actInv(target)).vector
        rhs[:, 1] = twist - jac @ v_plan
        steps = self._solve(jac, rhs)
        q = q + steps[:, 0]
        v = v_plan + steps[:, 1]
        d, rate = q - q_plan, v - v_plan
        k = int(np.argmax(np.abs(d)))
        if abs(d[k]) > self.max_correction:
            # scaled down to the cap on joint k: q = q_plan + s·d with s = cap/|d_k|, so
            # q̇ = q̇_plan + s·ḋ + ṡ·d, ṡ = −s·ḋ_k/d_k
            scale = self.max_correction / abs(d[k])
            q = q_plan + d * scale
            v = v_plan + (rate - d * (rate[k] / d[k])) * scale
        q = np.minimum(np.maximum(q, self.lower), self.upper)
        v = np.minimum(np.maximum(v, -self.rate * (q > self.lower)),
                       self.rate * (q < self.upper))
        q_out, v_out = ref.q.copy(), ref.v.copy()
        q_out[arm], v_out[arm] = q, v
        return Sample(q_out, v_out, ref.a, base)

    def _target_twist(self, ref: Sample, velocity: FloatArray, shift: pin.SE3, g: pin.SE3,
                      f_plan: pin.SE3, flange_rate: FloatArray, target: pin.SE3) -> FloatArray:
        """The target's twist in its own frame (m/s, rad/s): the plan's flange twist
        carried by ``g`` plus ``g``'s own, Ad(shift)·ξ_ref − ξ_odom in the platform frame."""
        assert ref.base is not None
        w_l, w_r = float(velocity[0]), float(velocity[1])
        r = self._radius
        odom = pin.Motion(np.array([0.5 * r * (w_l + w_r), 0.0, 0.0, 0.0, 0.0,
                                    r * (w_r - w_l) / self._track]))
        plan = pin.Motion(np.array([ref.base.v, 0.0, 0.0, 0.0, 0.0, ref.base.omega]))
        of_g = self._mount_inv.act(shift.act(plan) - odom)
        spatial = of_g + g.act(f_plan.act(pin.Motion(flange_rate)))
        return np.asarray(target.actInv(spatial).vector)
