"""Whole-body compensation: the flange's planned world pose held by the arm against the
odometry's error, inside the joints' limits, off where disabled, in HOLD and for moves
without a world target (the model's own FK is the judge, never the code under test)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable

import numpy as np
import pinocchio as pin
import pytest

from drivers.base import JointSpec, Pose2D
from wmmd.app import Application
from wmmd.build import build_app, kinematic_limits, task_plan
from wmmd.model import RobotModel
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, load_config, replace_config
from wmmd.plan.moves import Hold, Sample
from wmmd.plan.open_door import DEFAULT_TASK, OpenDoorTask, OpenDoorTrajectory
from wmmd.plan.whole_body import MAX_CORRECTION, WholeBody
from wmmd.records import CycleRecord
from wmmd.requests import StartTask, Stop
from wmmd.states import DaemonState

ARM = slice(2, 8)
MID_TASK = 7.0  # s into the task proper: the arm and the platform both move there
OFFSET = (0.005, -0.003, 0.02)  # odometry off the plan: x, y (m), heading (rad)


@pytest.fixture(scope="module")
def cfg() -> WmmdConfig:
    return load_config(DEFAULT_CONFIG)


@pytest.fixture(scope="module")
def model(cfg: WmmdConfig) -> RobotModel:
    return RobotModel.from_mjcf(cfg.robot.model_path())


@pytest.fixture(scope="module")
def joints(cfg: WmmdConfig) -> list[JointSpec]:
    return [j.spec() for j in cfg.robot.joints]


@pytest.fixture(scope="module")
def traj(cfg: WmmdConfig, model: RobotModel) -> OpenDoorTrajectory:
    return OpenDoorTask(DEFAULT_TASK, model, kinematic_limits(cfg))(np.zeros(8))


def planned(traj: OpenDoorTrajectory, dt: float = 0.0) -> Sample:
    return traj.sample(traj.task_start + MID_TASK + dt)


def moved(pose: Pose2D, v: float, w: float, dt: float) -> Pose2D:
    """``pose`` after ``dt`` s at forward speed ``v`` (m/s) and yaw rate ``w`` (rad/s)."""
    mid = pose.theta + 0.5 * w * dt
    return Pose2D(pose.x + v * dt * math.cos(mid), pose.y + v * dt * math.sin(mid),
                  pose.theta + w * dt)


def off_plan(ref: Sample) -> Pose2D:
    assert ref.base is not None
    return Pose2D(ref.base.x + OFFSET[0], ref.base.y + OFFSET[1], ref.base.theta + OFFSET[2])


def world_flange(model: RobotModel, pose: Pose2D, q_arm: np.ndarray) -> pin.SE3:
    return pin.SE3(model.flange_world_pose(pose, q_arm))


def test_the_flange_is_held_at_its_planned_world_pose_against_an_odometry_offset(
        model: RobotModel, joints: list[JointSpec], traj: OpenDoorTrajectory) -> None:
    ref = planned(traj)
    assert ref.base is not None
    odom = off_plan(ref)
    out = WholeBody(model, joints).correct(ref, odom, np.zeros(8))
    goal = world_flange(model, Pose2D(ref.base.x, ref.base.y, ref.base.theta), ref.q[ARM])
    before = goal.actInv(world_flange(model, odom, ref.q[ARM]))
    after = goal.actInv(world_flange(model, odom, out.q[ARM]))
    assert np.linalg.norm(before.translation) > 0.01  # the offset moves the flange ≥ 10 mm
    assert np.linalg.norm(after.translation) < 1e-5  # held to 10 µm
    assert np.linalg.norm(pin.log3(after.rotation)) < 1e-5
    np.testing.assert_array_equal(out.q[:2], ref.q[:2])  # the wheels keep the plan
    np.testing.assert_array_equal(out.v[:2], ref.v[:2])
    assert out.a is ref.a and out.base is ref.base


def test_the_corrected_velocity_is_the_rate_of_the_corrected_position(
        model: RobotModel, joints: list[JointSpec], traj: OpenDoorTrajectory) -> None:
    """Along the plan, with odometry driving at the twist its wheel rates say, the
    corrected q̇_ref is the central difference of the corrected q_ref."""
    whole_body = WholeBody(model, joints)
    w_l, w_r = 3.0, 3.4  # rad/s: off the plan's rates, so the offset itself changes
    v = model.wheel_radius * (w_l + w_r) / 2
    w = model.wheel_radius * (w_r - w_l) / model.track
    rates = np.zeros(8)
    rates[:2] = w_l, w_r
    odom = off_plan(planned(traj))
    h = 1e-5

    def at(dt: float) -> Sample:
        return whole_body.correct(planned(traj, dt), moved(odom, v, w, dt), rates)

    rate = (at(h).q - at(-h).q) / (2 * h)
    now = at(0.0)
    assert np.max(np.abs(now.v[ARM] - planned(traj).v[ARM])) > 0.05  # a real correction rate
    np.testing.assert_allclose(now.v[ARM], rate[ARM], atol=2e-3)


def test_no_error_gives_the_plan_back(model: RobotModel, joints: list[JointSpec],
                                      traj: OpenDoorTrajectory) -> None:
    ref = planned(traj)
    assert ref.base is not None
    r, b = model.wheel_radius, model.track
    rates = np.zeros(8)  # the wheel rates of the planned twist
    rates[:2] = (ref.base.v - 0.5 * b * ref.base.omega) / r, (ref.base.v + 0.5 * b *
                                                              ref.base.omega) / r
    out = WholeBody(model, joints).correct(
        ref, Pose2D(ref.base.x, ref.base.y, ref.base.theta), rates)
    np.testing.assert_allclose(out.q, ref.q, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(out.v, ref.v, rtol=0.0, atol=1e-9)


def test_a_correction_beyond_a_position_limit_stops_at_the_limit(
        model: RobotModel, joints: list[JointSpec], traj: OpenDoorTrajectory) -> None:
    ref = planned(traj)
    odom = off_plan(ref)
    free = WholeBody(model, joints).correct(ref, odom, np.zeros(8))
    dq = free.q[ARM] - ref.q[ARM]
    k = int(np.argmax(np.abs(dq)))  # the joint the correction moves most
    edge = ref.q[ARM][k] + 0.25 * dq[k]  # a limit a quarter of the way there
    tight = list(joints)
    j = tight[2 + k]
    tight[2 + k] = (dataclasses.replace(j, position_max=edge) if dq[k] > 0
                    else dataclasses.replace(j, position_min=edge))
    rates = np.zeros(8)
    rates[:2] = 2.0, -2.0  # the platform turning: the correction's rate pushes on
    out = WholeBody(model, tight).correct(ref, odom, rates)
    assert out.q[2 + k] == edge
    lower = np.array([j.position_min for j in tight[2:]])
    upper = np.array([j.position_max for j in tight[2:]])
    assert np.all(out.q[ARM] >= lower) and np.all(out.q[ARM] <= upper)
    assert out.v[2 + k] * dq[k] <= 0.0  # no rate further out of the range


def test_the_velocity_limit_is_never_exceeded(model: RobotModel, joints: list[JointSpec],
                                              traj: OpenDoorTrajectory) -> None:
    slow = [dataclasses.replace(j, velocity_max=0.01) if j.role.value == "arm" else j
            for j in joints]
    rates = np.zeros(8)
    rates[:2] = 6.0, -6.0  # turning on the spot, far off the plan
    out = WholeBody(model, slow).correct(planned(traj), off_plan(planned(traj)), rates)
    assert np.max(np.abs(out.v[ARM])) == pytest.approx(0.01)


def test_a_correction_out_of_all_proportion_is_scaled_down(
        model: RobotModel, joints: list[JointSpec], traj: OpenDoorTrajectory) -> None:
    ref = planned(traj)
    assert ref.base is not None
    far = Pose2D(ref.base.x + 0.4, ref.base.y, ref.base.theta + 0.5)
    out = WholeBody(model, joints).correct(ref, far, np.zeros(8))
    assert np.max(np.abs(out.q[ARM] - ref.q[ARM])) == pytest.approx(MAX_CORRECTION)
    assert np.all(np.isfinite(out.v))


def test_a_correction_scaled_down_to_its_cap_keeps_its_rate_the_rate_of_its_position(
        model: RobotModel, joints: list[JointSpec], traj: OpenDoorTrajectory) -> None:
    """At the cap the correction is scaled down by a factor that changes as the error
    does: q̇_ref is still the central difference of q_ref (re-solving the rate for the full
    target, as once, made them 0.58 rad/s apart here)."""
    whole_body = WholeBody(model, joints, max_correction=0.1)
    w_l, w_r = 3.0, 3.4
    v = model.wheel_radius * (w_l + w_r) / 2
    w = model.wheel_radius * (w_r - w_l) / model.track
    rates = np.zeros(8)
    rates[:2] = w_l, w_r
    ref = planned(traj)
    assert ref.base is not None
    odom = Pose2D(ref.base.x + 0.05, ref.base.y, ref.base.theta + 0.2)  # wants 0.27 rad
    h = 1e-5

    def at(dt: float) -> Sample:
        return whole_body.correct(planned(traj, dt), moved(odom, v, w, dt), rates)

    now = at(0.0)
    assert np.max(np.abs(now.q[ARM] - ref.q[ARM])) == pytest.approx(0.1)
    rate = (at(h).q - at(-h).q) / (2 * h)
    np.testing.assert_allclose(now.v[ARM], rate[ARM], atol=0.01)


def test_the_task_carries_the_correction_on_mujoco_and_not_on_socketcan_unless_asked(
        cfg: WmmdConfig, model: RobotModel, joints: list[JointSpec]) -> None:
    task = cfg.tasks["open_door"]
    assert task.whole_body is None  # the default: by backend
    limits = kinematic_limits(cfg)

    def built(backend: str, whole_body: bool | None) -> WholeBody | None:
        plan = task_plan("open_door", dataclasses.replace(task, whole_body=whole_body),
                         joints, model, limits, "test", backend)
        traj = plan.build(np.zeros(8), Pose2D())
        assert isinstance(traj, OpenDoorTrajectory)
        return traj.whole_body

    assert built("mujoco", None) is not None
    assert built("socketcan", None) is None
    assert built("socketcan", True) is not None
    assert built("mujoco", False) is None


def test_a_reference_without_a_platform_pose_is_left_alone(
        model: RobotModel, joints: list[JointSpec]) -> None:
    ref = Hold(np.full(8, 0.3)).sample(0.0)
    assert WholeBody(model, joints).correct(ref, Pose2D(1.0, 2.0, 3.0), np.ones(8)) is ref


# -- in the daemon ------------------------------------------------------------------------

def app_with(cfg: WmmdConfig, whole_body: bool) -> Application:
    tasks = {name: dataclasses.replace(t, whole_body=whole_body) if t.kind == "open_door"
             else t for name, t in cfg.tasks.items()}
    return build_app(replace_config(cfg, tasks=tasks), lockstep=True)


def run_recorded(app: Application, task: str, cycles: int,
                 check: Callable[[CycleRecord, Sample], None]) -> int:
    """Start ``task`` from HOLD and run up to ``cycles`` cycles, handing ``check`` each
    record with the plan's sample at that cycle; the number of records checked."""
    daemon = app.daemon
    seen = []

    def sink(rec: CycleRecord) -> None:
        check(rec, daemon.trajectory.sample(daemon.trajectory_time))
        seen.append(rec.state)

    app.record_sinks.append(sink)
    daemon.start()
    try:
        daemon.submit(StartTask(task))
        app.loop.run(max_cycles=cycles)
    finally:
        daemon.close()
    return seen.count(DaemonState.RUNNING.value)


def test_the_daemon_holds_the_flange_while_running_the_task(cfg: WmmdConfig,
                                                            model: RobotModel) -> None:
    """In the running task the predicted flange (odometry pose, commanded arm) is the
    planned one; the arm's commanded reference differs from the plan."""
    worst, moved_by = [0.0], [0.0]

    def check(rec: CycleRecord, plan: Sample) -> None:
        if rec.state != DaemonState.RUNNING.value or plan.base is None:
            return
        base = Pose2D(plan.base.x, plan.base.y, plan.base.theta)
        goal = model.flange_world_pose(base, plan.q[ARM])[:3, 3]
        held = model.flange_world_pose(rec.odometry, rec.q_ref[ARM])[:3, 3]
        worst[0] = max(worst[0], float(np.linalg.norm(held - goal)))
        moved_by[0] = max(moved_by[0], float(np.max(np.abs(rec.q_ref - plan.q))))

    assert run_recorded(app_with(cfg, True), "open_door_quick", 400, check) > 300
    assert moved_by[0] > 1e-3  # the odometry left the plan: a correction of over 1 mrad
    assert worst[0] < 1e-5


@pytest.mark.parametrize("task", ["open_door_quick", "demo"])
def test_the_reference_is_the_plan_bit_for_bit_when_off_or_without_a_world_target(
        cfg: WmmdConfig, task: str) -> None:
    def check(rec: CycleRecord, plan: Sample) -> None:
        if rec.state == DaemonState.RUNNING.value:
            np.testing.assert_array_equal(rec.q_ref, plan.q)
            np.testing.assert_array_equal(rec.v_ref, plan.v)

    whole_body = task == "demo"  # the waypoints task has none to hold, on or off
    assert run_recorded(app_with(cfg, whole_body), task, 300, check) > 250


def test_hold_after_the_task_keeps_where_the_corrected_reference_ended(
        cfg: WmmdConfig) -> None:
    """The task ends in HOLD at the corrected reference's end (no step back to the plan),
    and the held reference is not corrected any more while the odometry stays off."""
    last_running: list[np.ndarray] = []
    held: list[np.ndarray] = []

    def check(rec: CycleRecord, plan: Sample) -> None:
        if rec.state == DaemonState.RUNNING.value:
            last_running[:] = [rec.q_ref.copy(), plan.q.copy()]
        elif last_running:
            held.append(rec.q_ref.copy())

    app = app_with(cfg, True)
    lap_cycles = round((app.daemon.tasks["open_door_quick"].build(
        np.zeros(8), Pose2D()).duration + 1.0) / cfg.loop.period_s)
    run_recorded(app, "open_door_quick", lap_cycles + 20, check)
    assert app.daemon.state is DaemonState.HOLD
    corrected, plan = last_running
    assert np.max(np.abs(corrected - plan)) > 1e-3
    assert len(held) >= 10
    for q in held:
        np.testing.assert_allclose(q, corrected, rtol=0.0, atol=1e-3)
        np.testing.assert_array_equal(q, held[0])


def test_a_stop_ramps_down_from_the_corrected_reference_without_a_step(
        cfg: WmmdConfig) -> None:
    """Stopped mid-task, the ramp starts where the corrected reference was (position and
    velocity; it starts one cycle later, as every stop does), not at the plan: before and
    after, every cycle's reference moves by what its rates say."""
    app = app_with(cfg, True)
    daemon = app.daemon
    refs: list[tuple[str, np.ndarray, np.ndarray]] = []
    app.record_sinks.append(lambda rec: refs.append((rec.state, rec.q_ref.copy(),
                                                     rec.v_ref.copy())))
    daemon.start()
    try:
        daemon.submit(StartTask("open_door_quick"))
        app.loop.run(max_cycles=300)
        daemon.submit(Stop())
        app.loop.run(max_cycles=app.loop.stats.cycles + 150)
    finally:
        daemon.close()
    states = [s for s, _, _ in refs]
    k = states.index(DaemonState.STOPPING.value)
    assert states[k - 1] == DaemonState.RUNNING.value
    assert states[-1] == DaemonState.HOLD.value
    _, q_last, v_last = refs[k - 1]
    _, q_ramp, v_ramp = refs[k]
    np.testing.assert_array_equal(q_ramp, q_last)  # the corrected reference, not the plan
    np.testing.assert_allclose(v_ramp, v_last, rtol=0.0, atol=1e-9)
    period = cfg.loop.period_s
    for window in (refs[k - 20:k], refs[k:k + 20]):
        for (_, q0, v0), (_, q1, v1) in itertools.pairwise(window):
            step = q1[ARM] - q0[ARM]
            assert np.all(np.abs(step - 0.5 * period * (v0[ARM] + v1[ARM])) < 2e-3 * period)
