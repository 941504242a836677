"""MuJoCo backend specifics: stepping, perturbations of the truth, faults, rendering."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from drivers.base import (
    DriveMode,
    DriverError,
    JointCommand,
    JointRole,
    JointSpec,
    LifecycleState,
)
from drivers.mujoco import MujocoDriver
from drivers.mujoco_options import (
    Disturbance,
    DoorOptions,
    MujocoOptions,
    Perturbations,
)
from tests.contract.backends import GAINS, GEOMETRY, MODEL, wmm_joints
from wmmd.model import RobotModel

G = 9.81
FLANGE_LEVER = 0.350 + 0.305 + 0.100  # m from the J2 axis with the arm horizontal


def torque_joints() -> tuple[JointSpec, ...]:
    """The default joints with the arm on torque drives (open-loop dynamics tests)."""
    return tuple(dataclasses.replace(j, mode=DriveMode.EFFORT) if j.role is JointRole.ARM else j
                 for j in wmm_joints())


def make(joints: tuple[JointSpec, ...] | None = None, **options: object) -> MujocoDriver:
    options = {"gains": GAINS, **options}
    d = MujocoDriver(joints or wmm_joints(), GEOMETRY, MujocoOptions(model=MODEL, **options))  # type: ignore[arg-type]
    d.configure()
    return d


def effort_command(d: MujocoDriver, **efforts: float) -> dict[str, JointCommand]:
    cmd = {j.name: JointCommand(velocity=0.0) if j.mode is DriveMode.VELOCITY
           else JointCommand(effort=efforts.get(j.name, 0.0)) for j in d.joints}
    return cmd


def apply_efforts(d: MujocoDriver, cycles: int, **efforts: float) -> np.ndarray:
    """Activate, apply constant efforts for ``cycles`` reads; return the arm positions."""
    d.activate()
    cmd = effort_command(d, **efforts)
    for _ in range(cycles):
        d.write(cmd)
        snap = d.read()
    return snap.position[2:]


def bias_at(d: MujocoDriver, q_arm: np.ndarray) -> np.ndarray:
    """MuJoCo's bias forces on the arm joints at rest at ``q_arm`` on the driver's model."""
    data = mujoco.MjData(d.model)
    data.qpos[d._qadr[2:]] = q_arm
    mujoco.mj_forward(d.model, data)
    return np.asarray(data.qfrc_bias[d._dadr[2:]])


# -- stepping ------------------------------------------------------------------------

@pytest.mark.parametrize(("period", "substeps"), [(0.02, 20), (0.005, 5), (0.001, 1)])
def test_each_read_advances_exactly_one_period(period, substeps):
    d = make(period=period)
    assert d.substeps == substeps
    times = [d.read().t for _ in range(5)]
    np.testing.assert_allclose(np.diff(times), period, rtol=1e-9)
    assert times[0] == pytest.approx(period)


def test_period_not_a_multiple_of_the_step_is_refused():
    d = MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions(model=MODEL, gains=GAINS, period=0.0125))
    with pytest.raises(DriverError, match="multiple"):
        d.configure()
    assert d.state is LifecycleState.UNCONFIGURED


def test_unknown_joint_in_options_is_refused():
    with pytest.raises(ValueError, match="friction_loss"):
        MujocoDriver(wmm_joints(), GEOMETRY,
                     MujocoOptions(model=MODEL, gains=GAINS, perturbations=Perturbations(
                         friction_loss={"arm_9": 1.0})))


def test_position_drive_without_gain_is_refused():
    wheels_only = {j.name: GAINS[j.name] for j in wmm_joints() if j.role is not JointRole.ARM}
    with pytest.raises(ValueError, match=r"arm_1.*kp"):
        MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions(model=MODEL, gains=wheels_only))
    with pytest.raises(ValueError, match=r"wheel_l.*kv"):
        MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions(model=MODEL, gains={}))


def test_unperturbed_truth_has_the_nominal_gravity():
    d = make()
    nominal = RobotModel.from_mjcf(MODEL)
    rng = np.random.default_rng(3)
    for q_arm in rng.uniform(-2.5, 2.5, (5, 6)):
        np.testing.assert_allclose(bias_at(d, q_arm), nominal.gravity(q_arm), atol=1e-6)


# -- perturbations -------------------------------------------------------------------

def test_payload_shifts_gravity_by_m_g_lever():
    mass = 2.0
    q_arm = np.array([0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0])  # arm horizontal along +x
    nominal = bias_at(make(), q_arm)
    loaded = bias_at(make(perturbations=Perturbations(payload_mass=mass)), q_arm)
    shift = loaded - nominal  # bias = the torque that holds the arm: -m·g·lever about +y
    assert shift[1] == pytest.approx(-mass * G * FLANGE_LEVER, rel=1e-9)
    assert shift[2] == pytest.approx(-mass * G * (0.305 + 0.100), rel=1e-9)
    np.testing.assert_allclose(shift[[0, 3, 5]], 0.0, atol=1e-9)


def test_friction_loss_holds_a_joint_against_a_smaller_torque():
    free = apply_efforts(make(torque_joints()), 10, arm_1=3.0)
    stuck = apply_efforts(make(torque_joints(), perturbations=Perturbations(
        friction_loss={"arm_1": 5.0})), 10, arm_1=3.0)
    assert abs(free[0]) > 0.05
    assert abs(stuck[0]) < 0.05 * abs(free[0])  # MuJoCo's friction constraint is soft: creep


def test_damping_sets_the_terminal_velocity():
    d = make(torque_joints(), perturbations=Perturbations(damping={"arm_1": 20.0}))
    apply_efforts(d, 100, arm_1=10.0)
    assert d.read().velocity[2] == pytest.approx(10.0 / 20.0, rel=0.02)


def test_armature_slows_the_acceleration():
    base = make(torque_joints())
    extra = float(base.model.dof_armature[base._dadr[7]])
    heavy = make(torque_joints(), perturbations=Perturbations(armature={"arm_6": extra}))
    assert heavy.model.dof_armature[heavy._dadr[7]] == pytest.approx(2 * extra)
    light_q = apply_efforts(base, 5, arm_6=0.5)[5]
    heavy_q = apply_efforts(heavy, 5, arm_6=0.5)[5]
    assert light_q / heavy_q == pytest.approx(2.0, rel=0.05)


def test_disturbance_torque_is_amplitude_sin_omega_t():
    amplitude, omega = 4.0, 3.0
    d = make(torque_joints(), perturbations=Perturbations(
        disturbance={"arm_1": Disturbance(amplitude, omega)}))
    q = apply_efforts(d, 25)
    last_step_t = d.data.time - d.model.opt.timestep
    applied = d.data.qfrc_applied[d._dadr[2]]
    assert applied == pytest.approx(amplitude * math.sin(omega * last_step_t), rel=1e-9)
    quiet = apply_efforts(make(torque_joints()), 25)
    assert abs(q[0]) > 1e-2
    assert abs(quiet[0]) < 1e-6


# -- faults and loading --------------------------------------------------------------

@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_diverged_simulation_faults_and_recovers():
    d = make()
    d.activate()
    before = d.read()
    d.data.qvel[d._dadr[2]] = math.inf
    after = d.read()
    assert d.state is LifecycleState.FAULT
    assert d.last_fault is not None and d.last_fault.joint == ""
    assert after.t == pytest.approx(before.t + 0.02)  # time goes on through MuJoCo's reset
    assert np.all(np.isfinite(d.read().position))
    d.reset_fault()
    assert d.state.name == "INACTIVE"


def test_model_loads_in_mujoco_and_pinocchio():
    d = make()
    assert d.model.nu == 8 and d.model.opt.timestep == 0.001
    assert d.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    nominal = RobotModel.from_mjcf(MODEL)
    robot_only = make(door=DoorOptions(enabled=False))
    assert nominal.model.nv == robot_only.model.nv == 14
    assert d.model.nv == 14 + 2  # the door's hinge and its handle's slide


def test_no_model_is_refused():
    with pytest.raises(ValueError, match="no robot description"):
        MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions())


def test_missing_model_file_is_a_driver_error(tmp_path):
    d = MujocoDriver(wmm_joints(), GEOMETRY,
                     MujocoOptions(model=str(tmp_path / "no.xml"), gains=GAINS))
    with pytest.raises(DriverError, match="cannot load"):
        d.configure()
    assert d.state is LifecycleState.UNCONFIGURED


# -- rendering -----------------------------------------------------------------------

RENDER_SCRIPT = """
import sys
import numpy as np
from drivers.mujoco import MujocoDriver
from drivers.mujoco_options import MujocoOptions
from tests.contract.backends import GAINS, GEOMETRY, MODEL, wmm_joints
d = MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions(model=MODEL, gains=GAINS))
d.configure()
d.read()
try:
    image = d.render(320, 240)
except Exception as exc:
    print("unavailable", exc)
    sys.exit(3)
print(image.shape, image.dtype, float(image.std()))
"""


def test_render_produces_an_image():
    # MuJoCo picks its OpenGL platform when imported: render in a fresh process with EGL
    env = {**os.environ, "MUJOCO_GL": "egl"}
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", RENDER_SCRIPT], env=env, cwd=root,
                         capture_output=True, text=True, timeout=60, check=False)
    if out.returncode == 3:
        pytest.skip(f"offscreen rendering (EGL) unavailable: {out.stdout.strip()}")
    assert out.returncode == 0, out.stderr
    shape, dtype, std = out.stdout.strip().rsplit(" ", 2)
    assert shape == "(240, 320, 3)" and dtype == "uint8"
    assert float(std) > 5.0  # not a blank frame


def test_the_engine_timers_are_off_once_a_driver_is_configured() -> None:
    """MuJoCo's default profiling timer reads the clock ~80 times a physics step (a system
    call each under User-Mode-Linux): configuring a driver clears it, so a period leaves
    the step timer at zero while the step counter still counts."""
    driver = MujocoDriver(wmm_joints(), GEOMETRY, MujocoOptions(model=str(MODEL), gains=GAINS))
    driver.configure()
    try:
        driver.activate()
        driver.read()
        timer = driver.data.timer[mujoco.mjtTimer.mjTIMER_STEP]
        assert timer.number == driver.substeps
        assert timer.duration == 0.0
    finally:
        driver.shutdown()
