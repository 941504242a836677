"""The open-door task: it plans from the default file, follows Table 1, keeps the platform on a
path a differential drive can follow, stays inside every limit, and refuses bad files."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from drivers.base import DiffDriveOdometry, Pose2D
from wmmd.build import kinematic_limits
from wmmd.config import ConfigError
from wmmd.model import RobotModel
from wmmd.options import DEFAULT_CONFIG, load_config
from wmmd.plan.moves import KinematicLimits, PlanningError
from wmmd.plan.open_door import (
    DEFAULT_TASK,
    OpenDoorTask,
    OpenDoorTrajectory,
    load_task,
    open_door_task,
)

MODEL_PATH = Path(__file__).resolve().parents[2] / "sim" / "models" / "wmm.xml"
START = np.array([0.5, -0.2, 0.0, 0.3, 0.6, 0.0, 0.5, 0.0])  # wheels, arm (rad)
STEP = 1e-3  # s between samples of the checks
# Table 1's platform poses read with θ_B clockwise: (x m, y m, θ rad counter-clockwise)
BASE_KEYS = [(0.0, 0.0, 0.0), (0.0, 0.0, -45.0), (0.1, -0.1, -45.0), (0.2, -0.2, -45.0),
             (0.3, -0.3, -45.0), (0.3, -0.3, 0.0), (0.3, -0.3, 45.0)]


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_mjcf(MODEL_PATH)


@pytest.fixture(scope="module")
def limits() -> KinematicLimits:
    return kinematic_limits(load_config(DEFAULT_CONFIG))


@pytest.fixture(scope="module")
def traj(model, limits) -> OpenDoorTrajectory:
    return open_door_task(DEFAULT_TASK, model, limits, START)


@pytest.fixture(scope="module")
def samples(traj) -> dict[str, np.ndarray]:
    ts = np.arange(0.0, traj.duration + STEP / 2, STEP)
    out = [traj.sample(float(t)) for t in ts]
    return {"t": ts, "q": np.array([s.q for s in out]), "v": np.array([s.v for s in out]),
            "a": np.array([s.a for s in out]),
            "base": np.array([[s.base.x, s.base.y, s.base.theta, s.base.v, s.base.omega]
                              for s in out if s.base is not None])}


def _raw() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load(DEFAULT_TASK.read_text(encoding="utf-8"))
    return data


def _write(tmp_path: Path, data: dict[str, Any]) -> Path:
    path = tmp_path / "open_door.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def test_default_task_plans_with_its_approach(traj, model):
    assert traj.plan.duration == pytest.approx(17.0)
    assert 0.0 < traj.task_start < 10.0
    assert traj.duration == pytest.approx(traj.task_start + 17.0)
    np.testing.assert_allclose(traj.sample(0.0).q, START, atol=1e-12)
    at_task = traj.sample(traj.task_start).q
    np.testing.assert_allclose(at_task[2:], traj.plan.arm.key_q[0], atol=1e-9)
    np.testing.assert_allclose(at_task[:2], START[:2], atol=1e-12)  # platform stood still
    end = traj.sample(traj.duration + 5.0)
    np.testing.assert_allclose(end.q, traj.sample(traj.duration).q, atol=1e-12)
    np.testing.assert_allclose(end.v, 0.0, atol=1e-9)


def test_key_poses_of_table_1_are_met_at_their_times(traj, model):
    spec = traj.plan.spec
    for k, t in enumerate(traj.key_times):
        sample = traj.sample(float(t))
        pose = model.flange_pose(sample.q[2:])
        assert np.linalg.norm(pose[:3, 3] - spec.positions[k]) < 1e-4, f"point {k + 1}"
        rot = Rotation.from_matrix(pose[:3, :3]).inv() * spec.rotations[k]
        assert math.degrees(rot.magnitude()) < 0.1, f"point {k + 1}"
        x, y, th = BASE_KEYS[k]
        np.testing.assert_allclose(traj.base_pose(float(t)), (x, y, math.radians(th)),
                                   atol=1e-4, err_msg=f"point {k + 1}")


def test_arm_stands_still_while_the_platform_drives(traj, samples):
    t3, t5 = traj.key_times[2], traj.key_times[4]
    during = (samples["t"] >= t3) & (samples["t"] <= t5)
    assert np.max(np.ptp(samples["q"][during, 2:], axis=0)) < 1e-12
    np.testing.assert_allclose(samples["v"][during, 2:], 0.0, atol=1e-12)
    assert np.ptp(samples["base"][during, 0]) > 0.19  # while the platform drives 0.2 m in x


def test_platform_is_nonholonomic_at_every_sample(samples, model):
    base, dt = samples["base"], STEP
    assert base.shape[0] == samples["t"].size  # every sample carries the platform reference
    x, y, th = base[:, 0], base[:, 1], base[:, 2]
    xd, yd = np.gradient(x, dt), np.gradient(y, dt)
    lateral = -xd * np.sin(th) + yd * np.cos(th)
    assert np.max(np.abs(lateral)) < 1e-6  # m/s, finite differences of the pose
    assert np.max(np.hypot(xd, yd)) > 0.05  # it does drive
    # the wheel rates are the twist of the reference: v = r(ωl + ωr)/2, ω = r(ωr − ωl)/b
    wl, wr = samples["v"][:, 0], samples["v"][:, 1]
    r, b = model.wheel_radius, model.track
    np.testing.assert_allclose(r * (wl + wr) / 2, base[:, 3], atol=1e-9)
    np.testing.assert_allclose(r * (wr - wl) / b, base[:, 4], atol=1e-9)


def test_wheel_angles_integrate_to_the_platform_reference(samples, model):
    from drivers.base import BaseGeometry

    odo = DiffDriveOdometry(BaseGeometry(model.wheel_radius, model.track))
    for q, ref in zip(samples["q"], samples["base"], strict=True):
        pose = odo.update(float(q[0]), float(q[1]))
        assert abs(pose.x - ref[0]) < 1e-5 and abs(pose.y - ref[1]) < 1e-5
        assert abs(pose.theta - ref[2]) < 1e-6


def test_limits_are_never_exceeded(samples, limits, model):
    tol = 1 + 1e-6
    assert np.all(np.abs(samples["v"]) <= limits.velocity * tol)
    assert np.all(np.abs(samples["a"]) <= limits.acceleration * tol)
    jerk = np.diff(samples["a"], axis=0) / STEP
    assert np.all(np.abs(jerk) <= limits.jerk * 1.01)
    # positions are continuous: no step larger than the velocity limit allows
    assert np.all(np.abs(np.diff(samples["q"], axis=0)) <= limits.velocity * STEP * tol)
    # velocities are the derivative of the positions (the references agree with each other)
    fd = np.gradient(samples["q"], STEP, axis=0)
    np.testing.assert_allclose(fd[1:-1], samples["v"][1:-1], atol=2e-3)
    lim = model.arm_limits
    arm = samples["q"][:, 2:]
    assert np.all(arm >= lim.position_min) and np.all(arm <= lim.position_max)


def test_reported_peaks_match_the_samples(traj, samples):
    task = samples["t"] >= traj.task_start
    np.testing.assert_allclose(np.abs(samples["v"][task]).max(0), traj.plan.peaks.velocity,
                               rtol=1e-3, atol=1e-6)


def test_joint_references_follow_the_cartesian_reference(traj, model):
    for t in np.linspace(traj.task_start, traj.duration, 301):
        q = traj.sample(float(t)).q
        pose, ref = model.flange_pose(q[2:]), traj.flange_reference(float(t))
        assert np.linalg.norm(pose[:3, 3] - ref[:3, 3]) < 1e-5  # 0.01 mm
        world = model.flange_world_pose(Pose2D(*traj.base_pose(float(t))), q[2:])
        np.testing.assert_allclose(traj.flange_world_reference(float(t)), world, atol=1e-5)


def test_origin_places_the_path_in_the_odometry_frame(model, limits):
    origin = Pose2D(1.0, 2.0, math.pi / 2)
    traj = open_door_task(DEFAULT_TASK, model, limits, START, origin=origin)
    assert traj.base_pose(0.0) == pytest.approx((1.0, 2.0, math.pi / 2))
    # point 5 is 0.3 m ahead and 0.3 m right of point 1: rotated by 90°, (+0.3, +0.3)
    x, y, th = traj.base_pose(float(traj.key_times[4]))
    assert (x, y, th) == pytest.approx((1.3, 2.3, math.pi / 4))


def test_task_planned_once_builds_from_any_start(model, limits, traj, monkeypatch):
    task = OpenDoorTask(DEFAULT_TASK, model, limits)

    def no_planning(*args: object, **kwargs: object) -> None:
        raise AssertionError("planned again at the start of the task")

    monkeypatch.setattr("wmmd.plan.open_door.plan_open_door", no_planning)
    again = task(START)
    for t in np.linspace(0.0, traj.duration, 97):
        a, b = again.sample(float(t)), traj.sample(float(t))
        np.testing.assert_allclose(a.q, b.q, atol=1e-12)
        np.testing.assert_allclose(a.v, b.v, atol=1e-12)
    other = task(np.concatenate([[3.0, -4.0], task.plan.arm.key_q[0]]), Pose2D(0.5, 0.0, 1.0))
    assert other.task_start == 0.0  # already at point 1: no approach
    end = other.sample(other.duration)
    np.testing.assert_allclose(end.q[:2] - [3.0, -4.0], traj.sample(traj.duration).q[:2]
                               - START[:2], atol=1e-12)  # same wheel travel
    assert end.base is not None and end.base.theta == pytest.approx(1.0 + math.pi / 4)


def test_a_faster_spec_plans_and_keeps_its_limits(model, limits):
    spec = load_task(DEFAULT_TASK)
    fast = OpenDoorTask(dataclasses.replace(spec, times=spec.times / 1.5), model, limits)
    assert fast.plan.duration == pytest.approx(17.0 / 1.5)
    assert np.all(fast.plan.peaks.velocity <= limits.velocity)
    assert np.all(fast.plan.peaks.acceleration <= limits.acceleration)


def test_theta_b_read_counter_clockwise_is_refused(tmp_path, model, limits):
    data = _raw()
    data["conventions"]["theta_b_positive"] = "counter_clockwise"
    with pytest.raises(PlanningError, match=r"points 2→3: point 3 lies .* sideways"):
        open_door_task(_write(tmp_path, data), model, limits, START)


def test_unreachable_point_is_named(tmp_path, model, limits):
    data = _raw()
    data["points"][6]["p_y"] = -900.0
    with pytest.raises(PlanningError, match=r"(point 6|points 5→6).*IK: out of reach"):
        open_door_task(_write(tmp_path, data), model, limits, START)


def test_limit_that_cannot_be_met_is_refused(tmp_path, model, limits):
    data = _raw()
    data["timing"]["segments_s"] = [0.5] * 6
    with pytest.raises(PlanningError, match=r"points \d→\d at t = .*: (wheel_[lr]|arm_\d) "
                                            r"(velocity|acceleration|jerk) peaks at .* above "
                                            r"its limit .* stretch the timing by at least"):
        open_door_task(_write(tmp_path, data), model, limits, START)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["points"][3].pop("p_z"), r"points\.3\.p_z: missing required key"),
    (lambda d: d["points"][4].update(p_x="abc"), r"points\.4\.p_x: got 'abc', expected a number"),
    (lambda d: d["points"][2].update(p_q=1.0), r"points\.2\.p_q: unknown key"),
    (lambda d: d["points"][5].update(theta_b=math.inf), r"points\.5: value 9 is inf"),
    (lambda d: d["points"].pop(4), r"points: numbered \[1, 2, 3, 5, 6, 7\]"),
    (lambda d: d["points"][1].update(x_b=5.0), r"points\.1: x_b, y_b, theta_b must be 0"),
    (lambda d: d["timing"].update(segments_s=[3.0] * 5), r"timing\.segments_s: 5 durations"),
    (lambda d: d["timing"].update(segments_s=[3.0] * 5 + [0.0]),
     r"timing\.segments_s\[5\]: got 0\.0, expected >= 0\.1"),
    (lambda d: d["conventions"].update(euler="ZZY"), r"conventions: euler 'ZZY'"),
    (lambda d: d["conventions"].update(length_unit="m"), r"conventions\.length_unit: got 'm'"),
    (lambda d: d["ik"].update(seed_deg=[0.0] * 5), r"ik\.seed_deg: got 5 items, expected 6"),
])
def test_bad_task_file_is_refused_naming_the_key(tmp_path, edit, message):
    data = _raw()
    edit(data)
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError, match=message) as info:
        load_task(path)
    assert str(path) in str(info.value)


def test_missing_task_file_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_task(tmp_path / "nowhere.yaml")


def test_figures_are_written_and_small(tmp_path):
    from wmmd.open_door_plots import main

    assert main(["--out", str(tmp_path)]) == 0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["open_door_arm.png", "open_door_platform.png", "open_door_tool.png"]
    for png in tmp_path.glob("*.png"):
        assert 10_000 < png.stat().st_size < 200_000
