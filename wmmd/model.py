"""The controller's nominal robot model, built by Pinocchio from the MJCF description.

The full model keeps the free-flyer root of the base and every joint of the file (wheels and
arm), so that the 8-DOF reduced dynamics (M̃, C̃, G̃ with the differential-drive constraint
S(q)) can be added on the same model; the arm's quantities are selected by joint name. The
model holds no perturbation: it is what the file states. Units SI: rad, m, kg, N·m.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pinocchio as pin

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

ARM_JOINTS: tuple[str, ...] = ("arm_1", "arm_2", "arm_3", "arm_4", "arm_5", "arm_6")
"""Names of the arm joints, base to flange."""

ARM_LINKS: tuple[str, ...] = tuple(f"arm_link_{i}" for i in range(1, 7))
"""Names of the arm's link bodies, in joint order."""


@dataclass(frozen=True, slots=True)
class ArmLimits:
    """Hard limits of the arm joints, in joint order: position in rad, effort in N·m."""

    position_min: FloatArray
    position_max: FloatArray
    effort_max: FloatArray


class RobotModel:
    """Nominal kinematics and dynamics of the WMM from one MJCF file.

    ``digest`` is the sha256 of the file's bytes: the identity of the description the
    controller's numbers come from.
    """

    ARM_BASE_FRAME = "arm_base"
    FLANGE_FRAME = "flange"

    def __init__(self, model: pin.Model, path: Path, digest: str) -> None:
        self.model = model
        self.data = model.createData()
        self.path = path
        self.digest = digest
        missing = [n for n in ARM_JOINTS if not model.existJointName(n)]
        missing += [f for f in (self.ARM_BASE_FRAME, self.FLANGE_FRAME)
                    if not model.existFrame(f)]
        if missing:
            raise ValueError(f"{path}: the model lacks {missing}")
        joint_ids = [model.getJointId(name) for name in ARM_JOINTS]
        self.arm_q_index = np.array([model.joints[j].idx_q for j in joint_ids])
        """Indices of the arm joints in the full configuration vector q."""
        self.arm_v_index = np.array([model.joints[j].idx_v for j in joint_ids])
        """Indices of the arm joints in the full velocity vector v."""
        self._arm_base = model.getFrameId(self.ARM_BASE_FRAME)
        self._flange = model.getFrameId(self.FLANGE_FRAME)
        self._q: FloatArray = np.array(pin.neutral(model), dtype=np.float64)

    @classmethod
    def from_mjcf(cls, path: str | Path) -> RobotModel:
        """Build the nominal model of the MJCF at ``path`` (free-flyer base root)."""
        path = Path(path)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        model = pin.buildModelFromMJCF(str(path))
        logger.info("nominal model %s (sha256 %s): nq=%d nv=%d", path, digest[:12], model.nq,
                    model.nv)
        return cls(model, path, digest)

    @property
    def arm_limits(self) -> ArmLimits:
        """Position and effort limits of the arm joints from the file."""
        m = self.model
        return ArmLimits(
            position_min=m.lowerPositionLimit[self.arm_q_index].copy(),
            position_max=m.upperPositionLimit[self.arm_q_index].copy(),
            effort_max=m.effortLimit[self.arm_v_index].copy(),
        )

    @property
    def arm_masses(self) -> FloatArray:
        """Masses of the six arm links in kg, in joint order."""
        return np.array([self.model.inertias[self.model.getJointId(n)].mass
                         for n in ARM_JOINTS])

    def _configuration(self, q_arm: FloatArray) -> FloatArray:
        """Full configuration: base at the origin, level, wheels at zero, arm at ``q_arm``."""
        q_arm = np.asarray(q_arm, dtype=np.float64)
        if q_arm.shape != (len(ARM_JOINTS),):
            raise ValueError(f"q_arm must have shape (6,), not {q_arm.shape}")
        self._q[self.arm_q_index] = q_arm
        return self._q

    def gravity(self, q_arm: FloatArray) -> FloatArray:
        """Generalized gravity torques of the arm joints in N·m at ``q_arm`` (rad), the base
        level on flat ground at rest (they do not depend on the base's planar pose)."""
        g = pin.computeGeneralizedGravity(self.model, self.data, self._configuration(q_arm))
        return np.asarray(g[self.arm_v_index], dtype=np.float64)

    def flange_pose(self, q_arm: FloatArray) -> FloatArray:
        """Homogeneous transform (4×4, m) of the ``flange`` frame in the arm-base frame (the
        arm's mounting flange, body ``arm_base``) at ``q_arm`` (rad)."""
        pin.framesForwardKinematics(self.model, self.data, self._configuration(q_arm))
        base = self.data.oMf[self._arm_base]
        flange = self.data.oMf[self._flange]
        return np.asarray((base.actInv(flange)).homogeneous, dtype=np.float64)
