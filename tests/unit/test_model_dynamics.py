"""The 8-DOF reduced model: the nonholonomic map S, Eq. (2) against MuJoCo's own dynamics of
the same file, the model driving the simulated robot on its wheels, the oracle, world FK."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from drivers.base import Pose2D
from drivers.mujoco import MujocoDriver
from drivers.mujoco_options import MujocoOptions, Perturbations
from tests.contract.backends import GAINS, GEOMETRY, MODEL, wmm_joints
from wmmd.model import RobotModel

MODEL_PATH = Path(__file__).resolve().parents[2] / "sim" / "models" / "wmm.xml"
R, TRACK = 0.10, 0.50  # m, stated in wmm.xml
PERTURBATIONS = Perturbations(payload_mass=1.5, armature={"arm_2": 0.1, "wheel_l": 0.01},
                              damping={"arm_1": 2.0, "arm_3": 1.0})


@pytest.fixture(scope="module")
def nominal() -> RobotModel:
    return RobotModel.from_mjcf(MODEL_PATH)


@pytest.fixture(scope="module")
def oracle() -> RobotModel:
    p = PERTURBATIONS  # what the bench's computed-torque baseline would pass
    return RobotModel.from_mjcf(MODEL_PATH, payload_mass=p.payload_mass, armature=p.armature,
                                damping=p.damping, friction_loss=p.friction_loss)


def _mujoco(perturbations: Perturbations | None = None) -> mujoco.MjModel:
    """The simulator's model, perturbed exactly as the MuJoCo driver does it."""
    driver = MujocoDriver(wmm_joints(), GEOMETRY,
                          MujocoOptions(model=MODEL, gains=GAINS,
                                        perturbations=perturbations or Perturbations()))
    driver.configure()
    model = driver.model
    driver.shutdown()
    return model


def _addresses(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    joints = [model.joint(j.name) for j in wmm_joints()]
    return (np.array([j.qposadr[0] for j in joints]), np.array([j.dofadr[0] for j in joints]))


def _random_state(model: RobotModel, rng: np.random.Generator
                  ) -> tuple[Pose2D, np.ndarray, np.ndarray]:
    lim = model.arm_limits
    x, y = rng.uniform(-3.0, 3.0, 2)
    pose = Pose2D(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
    q8 = np.r_[rng.uniform(-10.0, 10.0, 2), rng.uniform(lim.position_min, lim.position_max)]
    v8 = np.r_[rng.uniform(-10.0, 10.0, 2), rng.uniform(-1.5, 1.5, 6)]
    return pose, q8, v8


def _set_level(model: mujoco.MjModel, data: mujoco.MjData, pose: Pose2D, q8: np.ndarray,
               z: float = R) -> None:
    """MuJoCo state: base level at ``pose``, its frame ``z`` above the floor, joints q8,
    at rest."""
    qadr, _ = _addresses(model)
    data.qvel[:] = 0.0
    data.qpos[:3] = (pose.x, pose.y, z)
    data.qpos[3:7] = (math.cos(pose.theta / 2), 0.0, 0.0, math.sin(pose.theta / 2))
    data.qpos[qadr] = q8


def _mujoco_s(nominal: RobotModel, model: mujoco.MjModel, theta: float) -> np.ndarray:
    """S in MuJoCo's free-joint convention: base linear velocity in the WORLD frame (the
    paper's form, heading-dependent), angular velocity in the body frame."""
    _, dadr = _addresses(model)
    S = np.zeros((model.nv, 8))
    W = nominal.pose_rate_map(theta)
    S[0:2, :2] = W[:2]
    S[5, :2] = W[2]
    S[dadr, np.arange(8)] = 1.0
    return S


def _mujoco_s_dot(nominal: RobotModel, model: mujoco.MjModel, theta: float,
                  theta_dot: float) -> np.ndarray:
    S_dot = np.zeros((model.nv, 8))
    S_dot[0:2, :2] = nominal.pose_rate_map_dot(theta, theta_dot)[:2]
    return S_dot


# -- kinematics of the constraint --------------------------------------------------------
def test_geometry_is_read_from_the_file(nominal):
    assert nominal.wheel_radius == pytest.approx(R)
    assert nominal.track == pytest.approx(TRACK)


def test_known_wheel_rates_give_the_hand_computed_base_twist(nominal):
    wl, wr = 2.0, 4.0  # rad/s
    v_full = nominal.full_velocity(np.r_[wl, wr, np.zeros(6)])
    forward, yaw = R * (wl + wr) / 2, R * (wr - wl) / TRACK  # 0.3 m/s, 0.4 rad/s
    np.testing.assert_allclose(v_full[:6], [forward, 0, 0, 0, 0, yaw], atol=1e-15)
    np.testing.assert_allclose(v_full[6:8], [wl, wr])
    theta = 0.7
    np.testing.assert_allclose(nominal.pose_rate_map(theta) @ [wl, wr],
                               [forward * math.cos(theta), forward * math.sin(theta), yaw])


def test_wheel_contact_points_do_not_slip_and_base_has_no_lateral_velocity(nominal):
    m, d = nominal.model, nominal.data
    rng = np.random.default_rng(11)
    for _ in range(10):
        pose, q8, v8 = _random_state(nominal, rng)
        q = nominal.configuration(pose, q8)
        pin.forwardKinematics(m, d, q, nominal.full_velocity(v8))
        for name in ("wheel_l", "wheel_r"):
            twist = pin.getVelocity(m, d, m.getJointId(name), pin.LOCAL_WORLD_ALIGNED)
            contact = twist.linear + np.cross(twist.angular, [0.0, 0.0, -R])
            np.testing.assert_allclose(contact, 0.0, atol=1e-12)
        base = pin.getVelocity(m, d, 1, pin.LOCAL_WORLD_ALIGNED)
        heading = np.array([math.cos(pose.theta), math.sin(pose.theta), 0.0])
        lateral = np.cross([0.0, 0.0, 1.0], heading)
        assert abs(base.linear @ lateral) < 1e-12 and abs(base.linear[2]) < 1e-12
        np.testing.assert_allclose(base.angular[:2], 0.0, atol=1e-12)
        rate = nominal.pose_rate_map(pose.theta) @ v8[:2]  # the world-frame form agrees
        np.testing.assert_allclose(np.r_[base.linear[:2], base.angular[2]], rate, atol=1e-12)


def test_s_dot_of_the_world_form_is_the_derivative_along_the_heading(nominal):
    theta, theta_dot, h = 0.4, -1.3, 1e-6
    fd = (nominal.pose_rate_map(theta + h * theta_dot)
          - nominal.pose_rate_map(theta - h * theta_dot)) / (2 * h)
    np.testing.assert_allclose(nominal.pose_rate_map_dot(theta, theta_dot), fd, atol=1e-9)
    assert np.abs(fd).max() > 0.05


# -- Eq. (2) ------------------------------------------------------------------------------
def test_reduced_inertia_is_symmetric_positive_definite(nominal):
    rng = np.random.default_rng(12)
    for _ in range(10):
        pose, q8, v8 = _random_state(nominal, rng)
        M = nominal.reduced_dynamics(pose, q8, v8).M
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 1e-3


def test_reduced_gravity_is_the_arms_gravity_and_none_on_the_wheels(nominal):
    rng = np.random.default_rng(18)
    for _ in range(5):
        pose, q8, v8 = _random_state(nominal, rng)
        G = nominal.reduced_dynamics(pose, q8, v8).G
        np.testing.assert_allclose(G[:2], 0.0, atol=1e-12)  # flat ground
        np.testing.assert_allclose(G[2:], nominal.gravity(q8[2:]), atol=1e-12)


def test_reduced_coriolis_makes_m_dot_minus_2c_skew(nominal):
    rng = np.random.default_rng(13)
    pose, q8, v8 = _random_state(nominal, rng)
    h = 1e-6
    dyn = nominal.reduced_dynamics(pose, q8, v8)
    plus = nominal.reduced_dynamics(pose, q8 + h * v8, v8).M  # M̃ depends on the arm only
    minus = nominal.reduced_dynamics(pose, q8 - h * v8, v8).M
    N = (plus - minus) / (2 * h) - 2 * dyn.C
    np.testing.assert_allclose(N, -N.T, atol=1e-6)


def test_reduction_equals_mujocos_dynamics_in_the_papers_world_frame_form(nominal):
    """MuJoCo's free joint takes the base's linear velocity in the world frame: there S
    depends on the heading, Ṡ ≠ 0 and C̃v = Sᵀ(MṠv + Cv) must hold with its Ṡ."""
    model = _mujoco()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(14)
    full_m = np.zeros((model.nv, model.nv))
    for _ in range(8):
        pose, q8, v8 = _random_state(nominal, rng)
        S = _mujoco_s(nominal, model, pose.theta)
        S_dot = _mujoco_s_dot(nominal, model, pose.theta, nominal.pose_rate_map(0.0)[2] @ v8[:2])
        _set_level(model, data, pose, q8)
        mujoco.mj_forward(model, data)  # at rest: the bias is gravity
        gravity = S.T @ data.qfrc_bias
        data.qvel[:] = S @ v8
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, full_m)
        coriolis = S.T @ (full_m @ S_dot @ v8 + data.qfrc_bias) - gravity
        dyn = nominal.reduced_dynamics(pose, q8, v8)
        np.testing.assert_allclose(dyn.M, S.T @ full_m @ S, atol=1e-9)
        np.testing.assert_allclose(dyn.C @ v8, coriolis, atol=1e-9)
        np.testing.assert_allclose(dyn.G, gravity, atol=1e-9)
        assert np.abs(S.T @ full_m @ S_dot @ v8).max() > 0.1  # the Ṡ term is not negligible


def test_inverse_dynamics_is_m_a_plus_c_v_plus_g(nominal, oracle):
    rng = np.random.default_rng(15)
    for model in (nominal, oracle):
        pose, q8, v8 = _random_state(model, rng)
        a8 = rng.normal(0.0, 3.0, 8)
        dyn = model.reduced_dynamics(pose, q8, v8)
        np.testing.assert_allclose(model.inverse_dynamics(pose, q8, v8, a8),
                                   dyn.M @ a8 + dyn.C @ v8 + dyn.G, atol=1e-10)


# -- on the wheels, in the simulator ------------------------------------------------------
def _drive(model: mujoco.MjModel, seed: int, models: tuple[RobotModel, ...],
           steps: int = 400, transient: int = 100) -> tuple[np.ndarray, float]:
    """Drive the simulated robot ``model``, resting on its wheels and casters, with known torques
    (PD about a random pose + nominal gravity + sinusoids on every joint, wheels included)
    and return, per model, the torque it predicts from the measured state and accelerations
    minus the torque applied, |·| max over the steps after ``transient``, and the base's
    largest yaw rate (rad/s)."""
    nominal = models[0]
    data = mujoco.MjData(model)
    qadr, dadr = _addresses(model)
    rng = np.random.default_rng(seed)
    lim = nominal.arm_limits
    q_hold = np.r_[0.0, 0.0, 0.5 * rng.uniform(lim.position_min, lim.position_max)]
    _set_level(model, data, Pose2D(theta=rng.uniform(-math.pi, math.pi)), q_hold)
    for _ in range(200):  # settle on the contacts, the arm held
        data.qvel[dadr] = 0.0
        data.qpos[qadr[2:]] = q_hold[2:]
        mujoco.mj_step(model, data)
    kp = np.r_[0.0, 0.0, 200.0, 200.0, 100.0, 50.0, 10.0, 5.0]
    amplitude = rng.uniform(-1, 1, 8) * np.r_[3.0, 3.0, 20.0, 20.0, 10.0, 5.0, 1.0, 0.5]
    omega = rng.uniform(5.0, 15.0, 8)
    errors, yaw = np.zeros((len(models), 8)), 0.0
    for k in range(steps):
        q8, v8 = data.qpos[qadr].copy(), data.qvel[dadr].copy()
        w, z = data.qpos[3], data.qpos[6]
        pose = Pose2D(data.qpos[0], data.qpos[1], 2.0 * math.atan2(z, w))
        tau = (np.r_[0.0, 0.0, nominal.gravity(q8[2:])] + kp * (q_hold - q8) - 0.1 * kp * v8
               + amplitude * np.sin(omega * k * model.opt.timestep))
        data.ctrl[:] = tau
        mujoco.mj_step(model, data)  # qacc: the acceleration at the state before the step
        if k >= transient:
            for i, m in enumerate(models):
                predicted = m.inverse_dynamics(pose, q8, v8, data.qacc[dadr]) + \
                    m.friction_torque(v8)
                errors[i] = np.maximum(errors[i], np.abs(predicted - tau))
            yaw = max(yaw, abs(float(data.qvel[5])))
    return errors, yaw


WHEEL_TOL = 2.0  # N·m: turning scrub of the wheels' two rim-edge contacts, soft-contact slip
ARM_TOL = 0.1  # N·m: the base's pitch and heave on its soft contacts


@pytest.mark.parametrize("seed", [3, 4])
def test_nominal_model_predicts_the_torques_driving_the_simulated_robot(nominal, seed):
    (errors,), yaw = _drive(_mujoco(), seed, (nominal,))
    assert yaw > 0.05  # the base really turned
    assert errors[:2].max() < WHEEL_TOL, errors
    assert errors[2:].max() < ARM_TOL, errors


def test_the_wheels_gap_is_the_turning_scrub_of_their_cylinder_contacts(nominal):
    """With one contact point per wheel (a sphere of the same radius) the wheels' error
    drops by more than tenfold: WHEEL_TOL is the scrub of the cylinders' rim edges, which
    slide sideways in a turn, not an error of S or of the reduction."""
    spec = mujoco.MjSpec.from_file(str(MODEL_PATH))
    for name in ("wheel_l_geom", "wheel_r_geom"):
        spec.geom(name).type = mujoco.mjtGeom.mjGEOM_SPHERE
        spec.geom(name).size = [R, 0.0, 0.0]
    (cylinder,), _ = _drive(_mujoco(), 4, (nominal,))
    (sphere,), _ = _drive(spec.compile(), 4, (nominal,))
    assert sphere[:2].max() < 0.1 * WHEEL_TOL < cylinder[:2].max(), (sphere, cylinder)


def test_oracle_predicts_the_perturbed_robot_and_the_nominal_model_does_not(nominal, oracle):
    errors, _ = _drive(_mujoco(PERTURBATIONS), 5, (nominal, oracle))
    nominal_err, oracle_err = errors
    assert oracle_err[:2].max() < WHEEL_TOL, oracle_err
    assert oracle_err[2:].max() < ARM_TOL, oracle_err
    assert nominal_err[2:].max() > 20 * oracle_err[2:].max(), (nominal_err, oracle_err)


def test_oracle_equals_the_perturbed_simulators_dynamics(oracle):
    model = _mujoco(PERTURBATIONS)
    data = mujoco.MjData(model)
    pose, q8, v8 = _random_state(oracle, np.random.default_rng(16))
    S = _mujoco_s(oracle, model, pose.theta)
    _set_level(model, data, pose, q8)
    mujoco.mj_forward(model, data)
    full_m = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full_m)
    dyn = oracle.reduced_dynamics(pose, q8, v8)
    np.testing.assert_allclose(dyn.M, S.T @ full_m @ S, atol=1e-9)
    np.testing.assert_allclose(dyn.G, S.T @ data.qfrc_bias, atol=1e-9)
    data.qvel[:] = S @ v8
    mujoco.mj_forward(model, data)
    _, dadr = _addresses(model)
    np.testing.assert_allclose(oracle.friction_torque(v8), -data.qfrc_passive[dadr], atol=1e-12)


def test_friction_torque_is_damping_plus_dry_friction():
    model = RobotModel.from_mjcf(MODEL_PATH, damping={"arm_2": 2.0},
                                 friction_loss={"wheel_r": 0.5, "arm_2": 1.0})
    v8 = np.array([1.0, -2.0, 0.0, -0.5, 0.3, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(model.friction_torque(v8), [0, -0.5, 0, -2.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(RobotModel.from_mjcf(MODEL_PATH).friction_torque(v8), 0.0)


def test_oracle_rejects_unknown_joints_and_negative_values():
    with pytest.raises(ValueError, match="unknown"):
        RobotModel.from_mjcf(MODEL_PATH, armature={"elbow": 0.1})
    with pytest.raises(ValueError, match="negative"):
        RobotModel.from_mjcf(MODEL_PATH, damping={"arm_1": -1.0})
    with pytest.raises(ValueError, match="payload"):
        RobotModel.from_mjcf(MODEL_PATH, payload_mass=-1.0)


def test_reduced_calls_reject_wrong_shapes(nominal):
    with pytest.raises(ValueError, match="q8"):
        nominal.inverse_dynamics(Pose2D(), np.zeros(6), np.zeros(8), np.zeros(8))
    with pytest.raises(ValueError, match="a8"):
        nominal.inverse_dynamics(Pose2D(), np.zeros(8), np.zeros(8), np.zeros(7))


# -- forward kinematics in the world --------------------------------------------------------
def test_flange_world_pose_matches_mujocos_site(nominal):
    model = _mujoco()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(17)
    for _ in range(10):
        pose, q8, _ = _random_state(nominal, rng)
        _set_level(model, data, pose, q8)
        mujoco.mj_kinematics(model, data)
        site = data.site("flange")
        T = nominal.flange_world_pose(pose, q8[2:])
        np.testing.assert_allclose(T[:3, 3], site.xpos, atol=1e-9)
        np.testing.assert_allclose(T[:3, :3], site.xmat.reshape(3, 3), atol=1e-9)


def test_flange_world_pose_at_zero_is_straight_up_from_the_mount(nominal):
    T = nominal.flange_world_pose(Pose2D(1.0, 2.0, math.pi / 2), np.zeros(6))
    reach = 0.205 + 0.350 + 0.305 + 0.100  # above the mount at (-0.05, 0, 0.20), heading +y
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0 - 0.05, R + 0.20 + reach], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
