"""The controller's robot model, built by Pinocchio from the MJCF description.

The full model keeps the free-flyer root of the base and every joint of the file (wheels and
arm). The differential-drive constraint S maps the 8 actuated rates
v = [ϑ̇_l, ϑ̇_r, q̇_1 … q̇_6] to the full generalized velocity, which gives the reduced dynamics
of the paper's Eq. (2): M̃ = SᵀMS, C̃ = Sᵀ(MṠ + CS), G̃ = SᵀG. Pinocchio's free-flyer velocity
is the base twist in the base (LOCAL) frame, in which S is constant and Ṡ = 0; the paper's
world-frame form is available as :meth:`RobotModel.pose_rate_map` and its derivative.

The nominal model holds what the file states; an oracle (:meth:`RobotModel.from_mjcf` with
perturbations) adds the simulator's payload and armature to the rigid bodies and keeps its
damping and dry friction as a separate term. See docs/model.md. Units SI: rad, m, kg, s, N·m.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from drivers.base import FloatArray, Pose2D

logger = logging.getLogger(__name__)


WHEEL_DOF = 2
"""Drive wheels of the differential drive, one hinge each."""
ARM_DOF = 6
"""Joints of the arm (the LWA4)."""
ACTUATED_DOF = WHEEL_DOF + ARM_DOF
"""Actuated joints: the two drive wheels and the arm; the length of q8, v8, a8 and τ."""
_ROOT = 1
"""Pinocchio's index of the root joint (the base's free joint; 0 is the universe)."""

_BASE_VX, _BASE_WZ = 0, 5
"""Rows of the base's forward speed and yaw rate in the free-flyer's LOCAL twist."""


@dataclass(frozen=True, slots=True)
class ArmLimits:
    """Hard limits of the arm joints, in joint order: position in rad, effort in N·m."""

    position_min: FloatArray
    position_max: FloatArray
    effort_max: FloatArray


class ReducedDynamics(NamedTuple):
    """Eq. (2) in the 8 actuated coordinates: M̃ (8×8, kg·m²), C̃ (8×8, N·m·s/rad) with
    C̃·v the Coriolis and centrifugal torques, G̃ (8,, N·m)."""

    M: FloatArray
    C: FloatArray
    G: FloatArray


class RobotModel:
    """Kinematics and dynamics of the WMM from one MJCF file.

    ``digest`` is the sha256 of the file's bytes: the identity of the description the
    controller's numbers come from. One instance holds one ``pin.Data``: use an instance
    per thread.
    """

    ARM_BASE_FRAME = "arm_base"
    FLANGE_FRAME = "flange"
    PAYLOAD_FRAME = "payload"

    def __init__(self, model: pin.Model, path: Path, digest: str, wheel_radius: float,
                 damping: FloatArray | None = None,
                 friction_loss: FloatArray | None = None) -> None:
        self.model = model
        self.data = model.createData()
        self.path = path
        self.digest = digest
        missing = [f for f in (self.ARM_BASE_FRAME, self.FLANGE_FRAME)
                   if not model.existFrame(f)]
        if missing:
            raise ValueError(f"{path}: the model lacks {missing}")
        self.joint_names = actuated_joints(model, path)
        """The actuated joints' names in driver order (wheels left, right, then the arm
        base to flange): the order of q8, v8, a8 and τ."""
        self.arm_joints = self.joint_names[WHEEL_DOF:]
        """The arm joints' names, base to flange."""
        joint_ids = [model.getJointId(name) for name in self.arm_joints]
        self.arm_q_index = np.array([model.joints[j].idx_q for j in joint_ids])
        """Indices of the arm joints in the full configuration vector q."""
        self.arm_v_index = np.array([model.joints[j].idx_v for j in joint_ids])
        """Indices of the arm joints in the full velocity vector v."""
        actuated = [model.getJointId(name) for name in self.joint_names]
        self._q8_index = np.array([model.joints[j].idx_q for j in actuated])
        self._v8_index = np.array([model.joints[j].idx_v for j in actuated])
        self.wheel_radius = wheel_radius
        """Drive wheel radius in m (also the height of the base frame above the ground)."""
        self.track = _track(model, self.joint_names[:WHEEL_DOF])
        """Distance between the drive wheels' centres in m."""
        self.S = self._constraint_map()
        """Constant nonholonomic map (nv×8) from v8 to the full velocity (LOCAL base twist)."""
        self.damping = _vector8(damping)
        """Viscous damping per actuated joint, N·m·s/rad (an oracle's known term)."""
        self.friction_loss = _vector8(friction_loss)
        """Dry friction per actuated joint, N·m (an oracle's known term)."""
        self._arm_base = model.getFrameId(self.ARM_BASE_FRAME)
        self._flange = model.getFrameId(self.FLANGE_FRAME)
        self._q: FloatArray = np.array(pin.neutral(model), dtype=np.float64)
        self._q_full: FloatArray = np.array(pin.neutral(model), dtype=np.float64)

    @classmethod
    def from_mjcf(cls, path: str | Path, *, payload_mass: float = 0.0,
                  armature: Mapping[str, float] | None = None,
                  damping: Mapping[str, float] | None = None,
                  friction_loss: Mapping[str, float] | None = None) -> RobotModel:
        """Build the model of the MJCF at ``path`` (free-flyer base root).

        Without keywords it is the nominal model. The keywords are the simulator's
        perturbations (``drivers.mujoco.Perturbations``, same names and meaning, each added
        to the file's value) and make an oracle: ``payload_mass`` (kg) a point mass at the
        ``payload`` body's origin on the last link, ``armature`` (kg·m²) per joint added to
        the inertia; ``damping`` (N·m·s/rad) and ``friction_loss`` (N·m) per joint are kept
        for :meth:`friction_torque`.
        """
        path = Path(path)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        model = pin.buildModelFromMJCF(str(path))
        names = actuated_joints(model, path)
        _add_payload(model, payload_mass)
        for name, value in _checked(armature, "armature", names).items():
            model.armature[model.joints[model.getJointId(name)].idx_v] += value
        radius = _wheel_radius(model, path, names[:WHEEL_DOF])
        logger.info("model %s (sha256 %s): nq=%d nv=%d, wheel radius %.4f m, payload %.3f kg",
                    path, digest[:12], model.nq, model.nv, radius, payload_mass)
        return cls(model, path, digest, radius,
                   damping=_as_vector8(_checked(damping, "damping", names), names),
                   friction_loss=_as_vector8(_checked(friction_loss, "friction_loss", names),
                                             names))

    # -- description ------------------------------------------------------------------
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
        """Masses of the six arm links in kg, in joint order (an oracle's last link includes
        its payload)."""
        return np.array([self.model.inertias[self.model.getJointId(n)].mass
                         for n in self.arm_joints])

    # -- arm alone, base level at the origin (kept for the arm's planners) ------------
    def _configuration(self, q_arm: FloatArray) -> FloatArray:
        """Full configuration: base at the origin, level, wheels at zero, arm at ``q_arm``."""
        self._q[self.arm_q_index] = _shaped(q_arm, ARM_DOF, "q_arm")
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

    # -- whole robot on flat ground ---------------------------------------------------
    def configuration(self, pose: Pose2D, q8: FloatArray) -> FloatArray:
        """Full Pinocchio configuration (nq,) of the base at ``pose`` (x, y in m, heading
        in rad, counter-clockwise), level, its frame ``wheel_radius`` above the ground, and
        the actuated joints at ``q8`` (rad, driver order). The returned array is reused."""
        q = self._q_full
        q[0] = pose.x
        q[1] = pose.y
        q[2] = self.wheel_radius
        q[5] = math.sin(0.5 * pose.theta)  # quaternion (x, y, z, w) about +z
        q[6] = math.cos(0.5 * pose.theta)
        q[self._q8_index] = _shaped(q8, ACTUATED_DOF, "q8")
        return q

    def full_velocity(self, v8: FloatArray) -> FloatArray:
        """Full generalized velocity S·v8 (nv,): LOCAL base twist, wheel and arm rates."""
        return np.asarray(self.S @ _shaped(v8, ACTUATED_DOF, "v8"), dtype=np.float64)

    def pose_rate_map(self, theta: float) -> FloatArray:
        """World-frame differential-drive kinematics (3×2): [ẋ, ẏ, θ̇] (m/s, rad/s) from the
        wheel rates [ϑ̇_l, ϑ̇_r] (rad/s) at heading ``theta`` (rad)."""
        half_r, c, s = 0.5 * self.wheel_radius, math.cos(theta), math.sin(theta)
        w = self.wheel_radius / self.track
        return np.array([[half_r * c, half_r * c], [half_r * s, half_r * s], [-w, w]])

    def pose_rate_map_dot(self, theta: float, theta_dot: float) -> FloatArray:
        """Time derivative (3×2, 1/s) of :meth:`pose_rate_map` at heading rate
        ``theta_dot`` (rad/s): the Ṡ of the world-frame form."""
        half_r = 0.5 * self.wheel_radius * theta_dot
        c, s = math.cos(theta), math.sin(theta)
        return np.array([[-half_r * s, -half_r * s], [half_r * c, half_r * c], [0.0, 0.0]])

    def reduced_dynamics(self, pose: Pose2D, q8: FloatArray, v8: FloatArray
                         ) -> ReducedDynamics:
        """M̃, C̃ and G̃ of Eq. (2) at the base ``pose``, joints ``q8`` (rad) and rates ``v8``
        (rad/s). With the LOCAL base twist Ṡ = 0, so C̃ = SᵀCS (C from Pinocchio's
        Coriolis matrix, Ṁ − 2C skew-symmetric)."""
        m, d, S = self.model, self.data, self.S
        q = self.configuration(pose, q8)
        pin.crba(m, d, q)  # fills the upper triangle only
        full_m = np.triu(d.M) + np.triu(d.M, 1).T
        full_c = pin.computeCoriolisMatrix(m, d, q, self.full_velocity(v8))
        full_g = pin.computeGeneralizedGravity(m, d, q)
        return ReducedDynamics(S.T @ full_m @ S, S.T @ full_c @ S, S.T @ full_g)

    def inverse_dynamics(self, pose: Pose2D, q8: FloatArray, v8: FloatArray,
                         a8: FloatArray) -> FloatArray:
        """Actuated torques τ = M̃a8 + C̃v8 + G̃ (8,, N·m) at the base ``pose``, joints ``q8``
        (rad), rates ``v8`` (rad/s) and accelerations ``a8`` (rad/s²): one RNEA on the
        full model with S·v8, S·a8 (Ṡ = 0), then Sᵀ. Excludes :meth:`friction_torque`."""
        S = self.S
        q = self.configuration(pose, q8)
        tau = pin.rnea(self.model, self.data, q, S @ _shaped(v8, ACTUATED_DOF, "v8"),
                       S @ _shaped(a8, ACTUATED_DOF, "a8"))
        return np.asarray(S.T @ tau, dtype=np.float64)

    def friction_torque(self, v8: FloatArray, smooth: float = 0.0) -> FloatArray:
        """Torque (8,, N·m) the actuators spend on the known damping and dry friction at
        rates ``v8`` (rad/s): damping·v + friction_loss·sign(v), the sign smoothed to
        tanh(v/smooth) when ``smooth`` (rad/s) > 0 (a feed-forward must not flip ± the
        friction at rest); zero for the nominal model."""
        v = _shaped(v8, ACTUATED_DOF, "v8")
        sign = np.tanh(v / smooth) if smooth > 0.0 else np.sign(v)
        return np.asarray(self.damping * v + self.friction_loss * sign, dtype=np.float64)

    def flange_world_pose(self, pose: Pose2D, q_arm: FloatArray) -> FloatArray:
        """Homogeneous transform (4×4, m) of the ``flange`` frame in the world frame (the
        ground, z up) for the base at ``pose`` and the arm at ``q_arm`` (rad)."""
        q = self.configuration(pose, np.zeros(ACTUATED_DOF))
        q[self.arm_q_index] = _shaped(q_arm, ARM_DOF, "q_arm")
        pin.forwardKinematics(self.model, self.data, q)
        placement = pin.updateFramePlacement(self.model, self.data, self._flange)
        return np.asarray(placement.homogeneous, dtype=np.float64)

    def _constraint_map(self) -> FloatArray:
        """S (nv×8): rolling without slipping on flat ground. The base frame (origin at the
        axle's middle) moves forward at r(ϑ̇_l + ϑ̇_r)/2 and yaws at r(ϑ̇_r − ϑ̇_l)/track,
        with no lateral, vertical, roll or pitch rate; the joints' rates pass through."""
        S = np.zeros((self.model.nv, ACTUATED_DOF))
        S[self._v8_index, np.arange(ACTUATED_DOF)] = 1.0
        r, b = self.wheel_radius, self.track
        S[_BASE_VX, :2] = 0.5 * r
        S[_BASE_WZ, :2] = (-r / b, r / b)
        return S


def _shaped(x: FloatArray, n: int, name: str) -> FloatArray:
    """``x`` as a float array of shape (n,), or ValueError."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), not {a.shape}")
    return a


def _vector8(x: FloatArray | None) -> FloatArray:
    """A copy of ``x`` (8,), zeros if None."""
    if x is None:
        return np.zeros(ACTUATED_DOF)
    return _shaped(x, ACTUATED_DOF, "per-joint vector").copy()


def actuated_joints(model: pin.Model, path: Path) -> tuple[str, ...]:
    """The actuated joints of the file in driver order, read from its tree, never from
    names: every joint below the base's free joint; the drive wheels are the two hinges
    about the base's y axis mounted on the base itself (left at +y, then right), the arm
    the six others in the file's order, base to flange. ValueError if the tree is not so."""
    if model.joints[_ROOT].shortname() != "JointModelFreeFlyer":
        raise ValueError(f"{path}: the root joint is not the base's free joint")
    below = range(_ROOT + 1, model.njoints)
    wheels = sorted((j for j in below if model.parents[j] == _ROOT
                     and model.joints[j].shortname() == "JointModelRY"),
                    key=lambda j: -model.jointPlacements[j].translation[1])
    arm = [j for j in below if j not in wheels]
    if len(wheels) != WHEEL_DOF or len(arm) != ARM_DOF:
        raise ValueError(f"{path}: expected two wheel hinges about the base's y axis and "
                         f"{ARM_DOF} arm joints, found {len(wheels)} and {len(arm)}")
    return tuple(model.names[j] for j in (*wheels, *arm))


def _checked(values: Mapping[str, float] | None, what: str,
             names: tuple[str, ...]) -> dict[str, float]:
    """Per-joint ``values`` keyed by actuated joint ``names``, each ≥ 0, or ValueError."""
    values = dict(values or {})
    unknown = set(values) - set(names)
    if unknown:
        raise ValueError(f"{what}: unknown joint(s) {sorted(unknown)}")
    negative = sorted(n for n, v in values.items() if not v >= 0.0)
    if negative:
        raise ValueError(f"{what}: negative or not a number for {negative}")
    return values


def _as_vector8(values: dict[str, float], names: tuple[str, ...]) -> FloatArray:
    """Per-joint ``values`` as an (8,) array in the order of ``names``, zero where not
    given."""
    return np.array([values.get(n, 0.0) for n in names])


def _add_payload(model: pin.Model, mass: float) -> None:
    """Add a point mass ``mass`` (kg) at the ``payload`` frame to its parent joint's body,
    as the simulator sets the mass of the ``payload`` body (zero inertia at its origin)."""
    if not mass >= 0.0:
        raise ValueError(f"payload_mass must be ≥ 0, not {mass}")
    if mass == 0.0:
        return
    if not model.existFrame(RobotModel.PAYLOAD_FRAME):
        raise ValueError(f"no {RobotModel.PAYLOAD_FRAME!r} body for the payload")
    frame = model.frames[model.getFrameId(RobotModel.PAYLOAD_FRAME)]
    lever = frame.placement.translation
    joint = frame.parentJoint
    model.inertias[joint] = model.inertias[joint] + pin.Inertia(mass, lever, np.zeros((3, 3)))


def _track(model: pin.Model, wheels: tuple[str, ...]) -> float:
    """Wheel track in m from the placements of the ``wheels`` joints (left, right);
    ValueError unless they sit symmetrically on the base frame's y axis (the axle's middle
    is the frame origin)."""
    left, right = (model.jointPlacements[model.getJointId(n)].translation for n in wheels)
    if not (np.allclose(left + right, 0.0) and np.allclose(left[[0, 2]], 0.0)
            and left[1] > 0.0):
        raise ValueError(f"wheels at {left} and {right}: not on the base's y axis, "
                         "left at +y, right at -y")
    return float(left[1] - right[1])


def _wheel_radius(model: pin.Model, path: Path, wheels: tuple[str, ...]) -> float:
    """Radius in m of the cylinder geoms of the ``wheels`` joints (one value for both), or
    ValueError."""
    geoms = pin.buildGeomFromMJCF(model, str(path), pin.GeometryType.COLLISION)
    ids = {model.getJointId(n) for n in wheels}
    radii = {float(g.geometry.radius) for g in geoms.geometryObjects
             if g.parentJoint in ids and hasattr(g.geometry, "radius")}
    if len(radii) != 1:
        raise ValueError(f"{path}: wheel radii {sorted(radii)}, expected one")
    return radii.pop()
