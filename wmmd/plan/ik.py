"""Damped-least-squares inverse kinematics of the arm's flange, in the arm-base frame, with
the joint limits of the robot description respected (Pinocchio on :class:`RobotModel`).

Targets are 4×4 homogeneous transforms in m; joint positions in rad. A pose the solver cannot
reach comes back with ``converged = False`` and the reason (out of reach, a joint held at its
limit, no convergence near a singularity), never silently.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from drivers.base import FloatArray
from wmmd.model import ARM_DOF, RobotModel

logger = logging.getLogger(__name__)

STALL_ITERATIONS = 30
"""Iterations without a 0.1 % smaller error after which the solver gives up."""
NEAR_SINGULAR = 1e-2
"""The Jacobian's smallest singular value below which a failure is said to be near a
singularity."""


@dataclass(frozen=True, slots=True)
class IkOptions:
    """Solver settings: damping λ of (JJᵀ + λ²I)⁻¹, tolerances in m and rad, the margin kept
    off each joint limit (rad), the largest joint step per iteration (rad)."""

    max_iterations: int = 300
    damping: float = 1e-3
    position_tolerance: float = 1e-6
    orientation_tolerance: float = 1e-5
    joint_margin: float = 0.0
    max_step: float = 0.3


SHOULDER_ELBOW_WRIST = (1, 2, 4)
"""The arm's joints (0-based, base to flange) whose axes meet at the shoulder, the elbow and
the wrist centre of the LWA4's 6-DOF chain: its 2nd, 3rd and 5th."""


@dataclass(frozen=True, slots=True)
class IkResult:
    """Joint positions (rad) reached, residual errors (m, rad), and why when not converged."""

    q: FloatArray
    converged: bool
    position_error: float
    orientation_error: float
    iterations: int
    reason: str


class ArmIk:
    """IK of the flange frame of ``model`` relative to its ``arm_base`` frame."""

    def __init__(self, model: RobotModel, options: IkOptions | None = None) -> None:
        self.options = options or IkOptions()
        self._m = model.model
        self._d = self._m.createData()
        self._qi = model.arm_q_index
        self._vi = model.arm_v_index
        self._flange = self._m.getFrameId(model.FLANGE_FRAME)
        self._names = model.arm_joints
        limits = model.arm_limits
        margin = self.options.joint_margin
        self.lower = limits.position_min + margin
        self.upper = limits.position_max - margin
        if np.any(self.lower >= self.upper):
            raise ValueError(f"joint margin {margin} rad leaves no range")
        self._q = np.array(pin.neutral(self._m), dtype=np.float64)
        zero = np.zeros(ARM_DOF)
        self._base_inv = self._placement(model.ARM_BASE_FRAME, zero).inverse()
        self._shoulder, self._reach, self._wrist_to_flange = self._geometry(zero)

    def _placement(self, frame: str, q_arm: FloatArray) -> pin.SE3:
        self._q[self._qi] = q_arm
        pin.framesForwardKinematics(self._m, self._d, self._q)
        return self._d.oMf[self._m.getFrameId(frame)].copy()

    def _geometry(self, zero: FloatArray) -> tuple[FloatArray, tuple[float, float], pin.SE3]:
        """Shoulder centre (arm-base frame, m), inner and outer reach of the wrist centre from
        it (m), and the flange in the wrist frame, from the zero pose."""
        pin.framesForwardKinematics(self._m, self._d, self._q)
        joints = [self._m.getJointId(self._names[i]) for i in SHOULDER_ELBOW_WRIST]
        centre = [(self._base_inv * self._d.oMi[j]).translation for j in joints]
        upper = float(np.linalg.norm(centre[1] - centre[0]))
        fore = float(np.linalg.norm(centre[2] - centre[1]))
        wrist = self._d.oMi[joints[2]]
        to_flange = wrist.actInv(self._d.oMf[self._flange])
        return np.asarray(centre[0]), (abs(upper - fore), upper + fore), to_flange

    def forward(self, q_arm: FloatArray) -> pin.SE3:
        """Flange placement in the arm-base frame at ``q_arm`` (rad)."""
        self._q[self._qi] = q_arm
        pin.forwardKinematics(self._m, self._d, self._q)
        return self._base_inv * pin.updateFramePlacement(self._m, self._d, self._flange)

    def reach_problem(self, target: FloatArray) -> str | None:
        """Why ``target`` (4×4, m) is out of the arm's reach, or None when it is within."""
        wrist = pin.SE3(np.asarray(target, dtype=np.float64)) * self._wrist_to_flange.inverse()
        dist = float(np.linalg.norm(wrist.translation - self._shoulder))
        inner, outer = self._reach
        if dist > outer + 1e-9 or dist < inner - 1e-9:
            return (f"out of reach: the wrist centre would be {dist * 1e3:.1f} mm from the "
                    f"shoulder, the arm reaches {inner * 1e3:.1f}–{outer * 1e3:.1f} mm")
        return None

    def _step(self, q: FloatArray, err: FloatArray, ierr: pin.SE3) -> FloatArray:
        """Damped-least-squares step; joints pushed against a limit are taken out."""
        self._q[self._qi] = q
        jac = pin.computeFrameJacobian(self._m, self._d, self._q, self._flange, pin.LOCAL)
        jac = pin.Jlog6(ierr.inverse()) @ jac[:, self._vi]
        lam2 = self.options.damping ** 2
        free = np.ones(q.size, dtype=bool)
        for _ in range(2):
            j = jac * free
            dq = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(6), err)
            blocked = ((q <= self.lower) & (dq < 0.0)) | ((q >= self.upper) & (dq > 0.0))
            if not np.any(blocked & free):
                break
            free &= ~blocked
        peak = float(np.max(np.abs(dq)))
        return np.asarray(dq * min(1.0, self.options.max_step / peak) if peak > 0 else dq)

    def solve(self, target: FloatArray, seed: FloatArray) -> IkResult:
        """Joint positions that put the flange at ``target`` (4×4 in the arm-base frame, m),
        iterating from ``seed`` (rad)."""
        opt = self.options
        q = np.clip(np.asarray(seed, dtype=np.float64), self.lower, self.upper)
        goal = pin.SE3(np.asarray(target, dtype=np.float64))
        problem = self.reach_problem(target)
        best, stalled = np.inf, 0
        for it in range(opt.max_iterations + 1):
            ierr = self.forward(q).actInv(goal)
            err = pin.log6(ierr).vector
            e_pos, e_rot = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if e_pos <= opt.position_tolerance and e_rot <= opt.orientation_tolerance:
                return IkResult(q, True, e_pos, e_rot, it, "converged")
            if problem is not None or it == opt.max_iterations or stalled > STALL_ITERATIONS:
                break
            size = e_pos + e_rot
            best, stalled = (size, 0) if size < 0.999 * best else (best, stalled + 1)
            q = np.clip(q + self._step(q, err, ierr), self.lower, self.upper)
        reason = problem or self._why(q, e_pos, e_rot, it)
        logger.debug("IK failed: %s", reason)
        return IkResult(q, False, e_pos, e_rot, it, reason)

    def _why(self, q: FloatArray, e_pos: float, e_rot: float, iterations: int) -> str:
        left = f"{e_pos * 1e3:.3f} mm / {np.degrees(e_rot):.3f}° left"
        held = [f"{self._names[i]} at {q[i]:+.3f} rad" for i in range(q.size)
                if q[i] <= self.lower[i] + 1e-9 or q[i] >= self.upper[i] - 1e-9]
        if held:
            return f"joint limit: {', '.join(held)} (margin included); {left}"
        self._q[self._qi] = q
        jac = pin.computeFrameJacobian(self._m, self._d, self._q, self._flange, pin.LOCAL)
        sigma = float(np.linalg.svd(jac[:, self._vi], compute_uv=False)[-1])
        return (f"no convergence after {iterations} iterations: {left} "
                f"(smallest singular value of the Jacobian {sigma:.2e}"
                f"{': near a singularity' if sigma < NEAR_SINGULAR else ''})")
