"""The paper's open-door task (Sect. 5.2, Table 1) planned into joint references.

Pipeline, run once when the daemon is built (docs/open_door.md):

1. load and validate ``config/tasks/open_door.yaml`` (paper units mm and deg, converted here
   once to m and rad);
2. the tool poses of the moving runs of the arm (between the points where it rests) by
   Hermite cubic positions and SQUAD orientations over a path parameter, timed by a
   rest-to-rest law through the points' times;
3. key joint positions by damped-least-squares IK on that path, sampled every
   ``timing.ik_sample_s``, then rest-to-rest B-spline joint trajectories through them;
4. the platform's rotate and drive segments turned into wheel references;
5. every joint's velocity, acceleration and jerk limit checked along the whole trajectory.

:func:`open_door_task` puts a Ruckig move of the arm from wherever it is to the task's first
key pose in front (the platform stays) and returns an :class:`OpenDoorTrajectory`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pinocchio as pin
from scipy.interpolate import BSpline, CubicHermiteSpline
from scipy.spatial.transform import Rotation

from drivers.base import BaseGeometry, FloatArray, Pose2D
from wmmd.config import ConfigError, build, load_yaml
from wmmd.model import ACTUATED_DOF, ARM_DOF, WHEEL_DOF, RobotModel
from wmmd.plan.base_path import BASE_COLUMNS, POSE_COLUMNS, base_pieces
from wmmd.plan.ik import ArmIk, IkOptions
from wmmd.plan.moves import BaseRef, KinematicLimits, PlanningError, RuckigMove, Sample
from wmmd.plan.splines import (
    MIN_KEYS,
    Piece,
    PiecewisePolynomial,
    Squad,
    constant_piece,
    hermite_path,
    rest_to_rest,
    spline_piece,
    tabulate,
)
from wmmd.plan.whole_body import WholeBody

logger = logging.getLogger(__name__)

DEFAULT_TASK = Path(__file__).resolve().parents[2] / "config" / "tasks" / "open_door.yaml"
CHECK_STEP = 1e-3
"""s between the samples at which the limits are checked (plus every break point)."""
SAME_POSE = 1e-7
"""m and rad: consecutive tool poses closer than this are a rest of the arm."""
MIN_SAMPLES = 16
"""IK samples per segment at least, however short the segment."""
EULER_AXES = 3
"""Letters of an Euler sequence (``euler``): one per rotation."""
BACKWARD_RATE_TOL = 1e-9
"""1/s: how far below zero the arm's timing law (path segments per second) may dip by
rounding before the tool is said to go back along its path."""
AT_START_TOL = 1e-9
"""rad: an arm this close to the task's first key pose starts without an approach move."""


# --- the task file (paper units) ------------------------------------------------------------

@dataclass(frozen=True)
class PointOptions:
    """One column of Table 1: the tool pose in the arm-base frame and the platform pose."""

    p_x: float = field(metadata={"doc": "tool x in the arm-base frame", "unit": "mm"})
    p_y: float = field(metadata={"doc": "tool y in the arm-base frame", "unit": "mm"})
    p_z: float = field(metadata={"doc": "tool z in the arm-base frame", "unit": "mm"})
    p_o: float = field(metadata={"doc": "first Euler angle (orientation)", "unit": "deg"})
    p_a: float = field(metadata={"doc": "second Euler angle (approach)", "unit": "deg"})
    p_t: float = field(metadata={"doc": "third Euler angle (tool)", "unit": "deg"})
    x_b: float = field(metadata={"doc": "platform x in the odometry frame", "unit": "mm"})
    y_b: float = field(metadata={"doc": "platform y in the odometry frame", "unit": "mm"})
    theta_b: float = field(metadata={"doc": "platform heading", "unit": "deg"})


@dataclass(frozen=True)
class ConventionOptions:
    """How Table 1 is read: units, frame, Euler sequence and the sign of θ_B."""

    length_unit: Literal["mm"] = field(metadata={"doc": "unit of p_x, p_y, p_z, x_b, y_b"})
    angle_unit: Literal["deg"] = field(metadata={"doc": "unit of p_o, p_a, p_t, θ_B"})
    frame: Literal["arm_base"] = field(metadata={
        "doc": "frame of the tool poses: the arm's mounting flange on the platform"})
    euler: str = field(metadata={
        "doc": "scipy Euler sequence of (p_o, p_a, p_t): upper case intrinsic, lower extrinsic"})
    theta_b_positive: Literal["clockwise", "counter_clockwise"] = field(metadata={
        "doc": "sense of a positive θ_B seen from above"})

    def __post_init__(self) -> None:
        seq = self.euler
        valid = (len(seq) == EULER_AXES and (seq.isupper() or seq.islower())
                 and set(seq.lower()) <= set("xyz") and seq[0] != seq[1] != seq[2])
        if not valid:
            raise ValueError(f"euler {seq!r}: expected three axes like 'ZYZ' or 'xyz' with no "
                             "axis twice in a row")


@dataclass(frozen=True)
class ToolOptions:
    """The tool frame whose poses Table 1 gives, relative to the flange."""

    offset_mm: tuple[float, float, float] = field(metadata={
        "doc": "tool origin in the flange frame", "unit": "mm"})
    euler_deg: tuple[float, float, float] = field(metadata={
        "doc": "tool orientation in the flange frame, in the conventions' sequence",
        "unit": "deg"})


@dataclass(frozen=True)
class TimingOptions:
    """When each point is reached and how densely the path is solved."""

    segments_s: tuple[float, ...] = field(metadata={
        "doc": "duration from each point to the next", "unit": "s", "min": 0.1})
    ik_sample_s: float = field(metadata={
        "doc": "largest time step between IK samples of the arm's path (at least 16 "
               "per segment)", "unit": "s",
        "min": 0.01, "max": 1.0})
    degree: Literal[5, 7, 9] = field(metadata={
        "doc": "degree of the rest-to-rest B-splines (7: jerk continuous into rest)"})


@dataclass(frozen=True)
class IkFileOptions:
    """Inverse kinematics settings."""

    seed_deg: tuple[float, float, float, float, float, float] = field(metadata={
        "doc": "initial guess for point 1 (picks the arm's configuration branch)",
        "unit": "deg"})
    joint_margin_deg: float = field(metadata={
        "doc": "margin kept off every joint limit", "unit": "deg", "min": 0.0, "max": 10.0})
    position_tolerance_mm: float = field(metadata={
        "doc": "position accuracy of each solution", "unit": "mm", "min": 1e-6, "max": 0.1})
    orientation_tolerance_deg: float = field(metadata={
        "doc": "orientation accuracy of each solution", "unit": "deg", "min": 1e-6,
        "max": 0.1})
    max_joint_step_deg: float = field(metadata={
        "doc": "largest joint change between consecutive IK samples (a larger one is a "
               "branch switch or a singularity)", "unit": "deg", "min": 0.1})
    max_iterations: int = field(default=300, metadata={"doc": "iterations per solution",
                                                       "min": 1})
    damping: float = field(default=1e-3, metadata={
        "doc": "damping λ of the least squares", "min": 1e-9, "max": 1.0})


@dataclass(frozen=True)
class OpenDoorFile:
    """The task file as written."""

    task: str = field(metadata={"doc": "task name"})
    source: str = field(metadata={"doc": "where the numbers come from"})
    conventions: ConventionOptions = field(metadata={"doc": "reading of Table 1"})
    tool: ToolOptions = field(metadata={"doc": "tool offset"})
    points: dict[int, PointOptions] = field(metadata={"doc": "Table 1 by point number"})
    timing: TimingOptions = field(metadata={"doc": "segment timing"})
    ik: IkFileOptions = field(metadata={"doc": "inverse kinematics"})


@dataclass(frozen=True)
class OpenDoorSpec:
    """The task in SI units: tool poses in the arm-base frame (m, rotations), the tool in
    the flange frame (4×4), platform poses (m, m, rad counter-clockwise) and point times (s)."""

    path: Path
    positions: FloatArray
    rotations: Rotation
    tool: FloatArray
    base_poses: FloatArray
    times: FloatArray
    ik_sample: float
    degree: int
    seed: FloatArray
    ik: IkOptions
    max_joint_step: float

    @property
    def points(self) -> int:
        """Number of control points."""
        return int(self.times.size)


def _finite(file: str, where: str, values: tuple[float, ...]) -> None:
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise ConfigError(file, where, f"value {i + 1} is {v}, expected a finite number")


def _homogeneous(rotation: Rotation, position: FloatArray) -> FloatArray:
    out = np.eye(4)
    out[:3, :3] = rotation.as_matrix()
    out[:3, 3] = position
    return out


def _spec(raw: OpenDoorFile, path: Path) -> OpenDoorSpec:
    file = str(path)
    numbers = sorted(raw.points)
    if numbers != list(range(1, len(numbers) + 1)) or len(numbers) < MIN_KEYS:
        raise ConfigError(file, "points", f"numbered {numbers}: expected 1 … n, n ≥ 2")
    rows = [raw.points[k] for k in numbers]
    for k, row in zip(numbers, rows, strict=True):
        _finite(file, f"points.{k}", tuple(vars(row).values()))
    if any((rows[0].x_b, rows[0].y_b, rows[0].theta_b)):
        raise ConfigError(file, "points.1", "x_b, y_b, theta_b must be 0: the platform "
                          "starts the task at the origin of the task's odometry frame")
    if len(raw.timing.segments_s) != len(rows) - 1:
        raise ConfigError(file, "timing.segments_s", f"{len(raw.timing.segments_s)} "
                          f"durations for {len(rows)} points, expected {len(rows) - 1}")
    seq = raw.conventions.euler
    tool = _homogeneous(Rotation.from_euler(seq, raw.tool.euler_deg, degrees=True),
                        np.array(raw.tool.offset_mm) * 1e-3)
    sense = -1.0 if raw.conventions.theta_b_positive == "clockwise" else 1.0
    ik = raw.ik
    return OpenDoorSpec(
        path=path,
        positions=np.array([[r.p_x, r.p_y, r.p_z] for r in rows]) * 1e-3,
        rotations=Rotation.from_euler(seq, [[r.p_o, r.p_a, r.p_t] for r in rows],
                                      degrees=True),
        tool=tool,
        base_poses=np.array([[r.x_b * 1e-3, r.y_b * 1e-3, sense * math.radians(r.theta_b)]
                             for r in rows]),
        times=np.concatenate([[0.0], np.cumsum(raw.timing.segments_s)]),
        ik_sample=raw.timing.ik_sample_s,
        degree=raw.timing.degree,
        seed=np.radians(ik.seed_deg),
        ik=IkOptions(max_iterations=ik.max_iterations, damping=ik.damping,
                     position_tolerance=ik.position_tolerance_mm * 1e-3,
                     orientation_tolerance=math.radians(ik.orientation_tolerance_deg),
                     joint_margin=math.radians(ik.joint_margin_deg)),
        max_joint_step=math.radians(ik.max_joint_step_deg),
    )


def load_task(path: str | Path = DEFAULT_TASK) -> OpenDoorSpec:
    """Read and validate a task file; :class:`ConfigError` names the file, key and point."""
    path = Path(path)
    raw = build(OpenDoorFile, load_yaml(path), str(path))
    return _spec(raw, path)


# --- planning ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class ArmRun:
    """The tool path of a run of moving segments from point ``first`` to ``last`` (indices):
    Hermite positions and SQUAD orientations over ``u``, timed by ``timing`` (u of t)."""

    first: int
    last: int
    position: CubicHermiteSpline
    orientation: Squad
    timing: BSpline

    def u(self, t: float | FloatArray) -> FloatArray:
        """Path parameter at ``t`` s (0 at point ``first``)."""
        return np.asarray(self.timing(t), dtype=np.float64)

    def tool_pose(self, t: float) -> FloatArray:
        """Tool pose (4×4, m) in the arm-base frame at ``t`` s."""
        u = float(self.timing(t))
        out = np.eye(4)
        out[:3, :3] = self.orientation.matrix(u)
        out[:3, 3] = self.position(u)
        return out


def _segment_name(times: FloatArray, t: float) -> str:
    k = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, times.size - 2))
    return f"points {k + 1}→{k + 2}"


def _arm_runs(spec: OpenDoorSpec) -> list[tuple[int, int]]:
    """Index ranges (first, last) of the maximal runs in which the tool moves."""
    moving = []
    for k in range(spec.points - 1):
        dp = float(np.linalg.norm(spec.positions[k + 1] - spec.positions[k]))
        dr = float((spec.rotations[k].inv() * spec.rotations[k + 1]).magnitude())
        moving.append(dp > SAME_POSE or dr > SAME_POSE)
    runs: list[tuple[int, int]] = []
    for k, move in enumerate(moving):
        if move and runs and runs[-1][1] == k:
            runs[-1] = (runs[-1][0], k + 1)
        elif move:
            runs.append((k, k + 1))
    return runs


def _make_run(spec: OpenDoorSpec, first: int, last: int) -> ArmRun:
    t = spec.times[first:last + 1]
    timing = rest_to_rest(t, np.arange(last - first + 1, dtype=np.float64), spec.degree)
    rate = timing(np.linspace(t[0], t[-1], 64 * t.size), 1)
    if np.min(rate) < -BACKWARD_RATE_TOL:
        raise PlanningError(f"{spec.path}: arm, points {first + 1}→{last + 1}: the segment "
                            f"times {np.diff(t).tolist()} s make the tool go back along its "
                            "path; make the durations more even")
    return ArmRun(first, last, hermite_path(spec.positions[first:last + 1]),
                  Squad(spec.rotations[first:last + 1]), timing)


def _sample_times(spec: OpenDoorSpec, first: int, last: int) -> tuple[FloatArray, list[int]]:
    """IK sample times of a run and the sample index of each of its points."""
    ts: list[float] = []
    keys: list[int] = []
    for k in range(first, last):
        n = max(MIN_SAMPLES,
                math.ceil((spec.times[k + 1] - spec.times[k]) / spec.ik_sample - 1e-9))
        keys.append(len(ts))
        ts.extend(np.linspace(spec.times[k], spec.times[k + 1], n + 1)[:-1].tolist())
    keys.append(len(ts))
    ts.append(float(spec.times[last]))
    return np.array(ts), keys


def _solve_run(spec: OpenDoorSpec, ik: ArmIk, run: ArmRun, start: FloatArray,
               names: tuple[str, ...]) -> tuple[FloatArray, FloatArray, list[int]]:
    """IK along a run that starts at rest at ``start`` (rad): sample times, joint positions,
    and the sample index of each of the run's points; ``names``: the arm joints'."""
    ts, keys = _sample_times(spec, run.first, run.last)
    tool_inv = np.linalg.inv(spec.tool)
    qs = np.empty((ts.size, ARM_DOF))
    q = qs[0] = start
    for i, t in enumerate(ts[1:], start=1):
        result = ik.solve(run.tool_pose(float(t)) @ tool_inv, q)
        key = run.first + keys.index(i) if i in keys else None
        where = (f"point {key + 1}" if key is not None
                 else f"{_segment_name(spec.times, float(t))} at t = {t:.2f} s")
        if not result.converged:
            raise PlanningError(f"{spec.path}: {where}: IK: {result.reason}")
        jump = np.abs(result.q - q)
        if np.max(jump) > spec.max_joint_step:
            j = int(np.argmax(jump))
            raise PlanningError(
                f"{spec.path}: {where}: {names[j]} jumps {math.degrees(jump[j]):.1f}° "
                f"between IK samples (limit {math.degrees(spec.max_joint_step):.1f}°): a "
                "configuration change or a singularity on the path")
        q = qs[i] = result.q
    return ts, qs, keys


@dataclass
class ArmPlan:
    """The arm's part: pieces over the six joints, key joint positions, the tool path."""

    pieces: list[Piece]
    key_q: FloatArray
    runs: list[ArmRun]
    samples: list[tuple[FloatArray, FloatArray]]


def plan_arm(spec: OpenDoorSpec, model: RobotModel) -> ArmPlan:
    """Key joint positions by IK along the tool path and rest-to-rest joint B-splines."""
    ik = ArmIk(model, spec.ik)
    tool_inv = np.linalg.inv(spec.tool)
    targets = [_homogeneous(spec.rotations[k], spec.positions[k]) @ tool_inv
               for k in range(spec.points)]
    for k, target in enumerate(targets):
        problem = ik.reach_problem(target)
        if problem is not None:
            raise PlanningError(f"{spec.path}: point {k + 1}: IK: {problem}")
    start = ik.solve(targets[0], spec.seed)
    if not start.converged:
        raise PlanningError(f"{spec.path}: point 1: IK: {start.reason}")
    key_q = np.tile(start.q, (spec.points, 1))
    pieces: list[Piece] = []
    runs: list[ArmRun] = []
    samples: list[tuple[FloatArray, FloatArray]] = []
    t_here, q_here = 0.0, start.q
    for a, b in _arm_runs(spec):
        if spec.times[a] > t_here:
            pieces.append(constant_piece(t_here, float(spec.times[a]), q_here))
        run = _make_run(spec, a, b)
        ts, qs, keys = _solve_run(spec, ik, run, q_here, model.arm_joints)
        key_q[a:b + 1] = qs[keys]
        pieces.append(spline_piece(rest_to_rest(ts, qs, spec.degree)))
        runs.append(run)
        samples.append((ts, qs))
        t_here, q_here = float(spec.times[b]), qs[-1]
        key_q[b:] = q_here
    if spec.times[-1] > t_here:
        pieces.append(constant_piece(t_here, float(spec.times[-1]), q_here))
    return ArmPlan(pieces, key_q, runs, samples)


@dataclass(frozen=True)
class Peaks:
    """Largest |velocity|, |acceleration| and |jerk| of every coordinate (rad/s, rad/s²,
    rad/s³, in driver order) and the task times (s) at which each occurs."""

    velocity: FloatArray
    acceleration: FloatArray
    jerk: FloatArray
    velocity_at: FloatArray
    acceleration_at: FloatArray
    jerk_at: FloatArray


def _peaks(table: PiecewisePolynomial) -> Peaks:
    ts = np.union1d(np.arange(table.t0, table.t1, CHECK_STEP), table.breaks)
    cols = slice(POSE_COLUMNS, None)  # wheel angles, then the arm
    v, a, j = (np.abs(table.evaluate(ts, nu)[:, cols]) for nu in (1, 2, 3))
    return Peaks(v.max(0), a.max(0), j.max(0), ts[np.argmax(v, axis=0)],
                 ts[np.argmax(a, axis=0)], ts[np.argmax(j, axis=0)])


def check_limits(peaks: Peaks, limits: KinematicLimits, times: FloatArray,
                 path: Path, names: tuple[str, ...]) -> None:
    """Refuse a plan whose velocity, acceleration or jerk exceeds a joint's limit, naming
    the joint (``names`` in driver order), the segment and the slow-down the timing
    needs."""
    checks = (("velocity", peaks.velocity, peaks.velocity_at, limits.velocity, "rad/s", 1.0),
              ("acceleration", peaks.acceleration, peaks.acceleration_at, limits.acceleration,
               "rad/s²", 2.0),
              ("jerk", peaks.jerk, peaks.jerk_at, limits.jerk, "rad/s³", 3.0))
    for what, peak, at, limit, unit, order in checks:
        over = peak / limit
        j = int(np.argmax(over))
        if over[j] > 1.0 + 1e-9:
            raise PlanningError(
                f"{path}: {_segment_name(times, float(at[j]))} at t = {at[j]:.2f} s: "
                f"{names[j]} {what} peaks at {peak[j]:.3f} {unit}, above its limit "
                f"{limit[j]:.3f} {unit}; stretch the timing by at least "
                f"{over[j] ** (1.0 / order):.2f}×")


@dataclass
class OpenDoorPlan:
    """The planned task on its own clock (0 at point 1): one table over the base pose
    (x, y, θ) and the eight coordinates, the tool path, key joint positions and peaks."""

    spec: OpenDoorSpec
    table: PiecewisePolynomial
    arm: ArmPlan
    peaks: Peaks
    geometry: BaseGeometry
    joints: tuple[str, ...]
    """The names of the eight coordinates, in driver order (the model's)."""

    @property
    def duration(self) -> float:
        """s from point 1 to point 7."""
        return float(self.spec.times[-1])


def model_geometry(model: RobotModel) -> BaseGeometry:
    """The wheel radius and track of the robot description."""
    return BaseGeometry(wheel_radius=model.wheel_radius, track=model.track)


def plan_open_door(spec: OpenDoorSpec, model: RobotModel, limits: KinematicLimits, *,
                   geometry: BaseGeometry | None = None) -> OpenDoorPlan:
    """Plan the task in its own frame: the platform's point 1 at the origin, wheels at zero;
    ``geometry`` defaults to the model's. :func:`place` puts it where the robot stands.

    Raises :class:`PlanningError` naming the point or segment when a pose is unreachable,
    the platform path breaks the nonholonomic constraint or a limit cannot be met."""
    started = time.perf_counter()
    geometry = geometry or model_geometry(model)
    arm = plan_arm(spec, model)
    try:
        base = base_pieces(spec.base_poses, spec.times, geometry, degree=spec.degree)
    except PlanningError as exc:
        raise PlanningError(f"{spec.path}: {exc}") from exc
    table = tabulate([base, arm.pieces], spec.degree)
    peaks = _peaks(table)
    check_limits(peaks, limits, spec.times, spec.path, model.joint_names)
    _check_positions(table, model, spec)
    logger.info("open-door task planned in %.0f ms: %.1f s, %d IK samples, peak rates %s rad/s",
                (time.perf_counter() - started) * 1e3, spec.times[-1],
                sum(ts.size for ts, _ in arm.samples), np.round(peaks.velocity, 3).tolist())
    return OpenDoorPlan(spec, table, arm, peaks, geometry, model.joint_names)


def place(table: PiecewisePolynomial, origin: Pose2D,
          wheels: tuple[float, float]) -> PiecewisePolynomial:
    """The task's table with its platform path starting at ``origin`` in the odometry frame
    and the wheels at ``wheels`` (rad): a rigid motion of (x, y, θ), an offset of the wheels.
    Rates, accelerations and the nonholonomic constraint are unchanged."""
    c, s = math.cos(origin.theta), math.sin(origin.theta)
    matrix = np.eye(table.columns)
    matrix[:2, :2] = [[c, -s], [s, c]]
    offset = np.zeros(table.columns)
    offset[:len(BASE_COLUMNS)] = [origin.x, origin.y, origin.theta, *wheels]
    return table.transformed(matrix, offset)


def _check_positions(table: PiecewisePolynomial, model: RobotModel, spec: OpenDoorSpec) -> None:
    ts = np.union1d(np.arange(table.t0, table.t1, CHECK_STEP), table.breaks)
    q = table.evaluate(ts, 0)[:, len(BASE_COLUMNS):]
    lim = model.arm_limits
    for j, name in enumerate(model.arm_joints):
        low, high = np.argmin(q[:, j]), np.argmax(q[:, j])
        for i, bad in ((low, q[low, j] < lim.position_min[j]),
                       (high, q[high, j] > lim.position_max[j])):
            if bad:
                raise PlanningError(
                    f"{spec.path}: {_segment_name(spec.times, float(ts[i]))}: {name} reaches "
                    f"{q[i, j]:+.3f} rad, outside [{lim.position_min[j]:+.3f}, "
                    f"{lim.position_max[j]:+.3f}]")


# --- the trajectory ----------------------------------------------------------------------------

class OpenDoorTrajectory:
    """The task as a :class:`~wmmd.plan.moves.Trajectory` over the eight coordinates in driver
    order (wheel angles and arm joints, rad), with an arm approach move in front.

    Time 0 is the start of the approach; the task proper (point 1) starts at ``task_start`` s.
    ``base_pose`` and ``flange_reference`` give the metrics' references on the same clock."""

    def __init__(self, plan: OpenDoorPlan, table: PiecewisePolynomial,
                 approach: RuckigMove | None, base_to_arm: FloatArray,
                 whole_body: WholeBody | None = None) -> None:
        self.plan = plan
        self.whole_body = whole_body
        """The correction that holds the flange's world target against the odometry's error,
        applied by whoever samples the trajectory with the odometry at hand (None: none)."""
        self.table = table
        """The placed task's table: (x, y, θ) then the eight coordinates, on the task clock."""
        self._approach = approach
        self.task_start = approach.duration if approach is not None else 0.0
        self._duration = self.task_start + plan.duration
        self._cut = POSE_COLUMNS
        self._base_to_arm = base_to_arm
        self._tool_inv = np.linalg.inv(plan.spec.tool)
        first = table.evaluate(np.array([0.0]), 0)[0]
        self._wheels = first[self._cut:len(BASE_COLUMNS)].copy()
        self._origin = BaseRef(float(first[0]), float(first[1]), float(first[2]), 0.0, 0.0)

    @property
    def duration(self) -> float:
        """s: approach plus task."""
        return self._duration

    @property
    def key_times(self) -> FloatArray:
        """s on this trajectory's clock at which each control point is reached."""
        return np.asarray(self.task_start + self.plan.spec.times, dtype=np.float64)

    def sample(self, t: float) -> Sample:
        """Reference of the eight coordinates at ``t`` s (holds the end beyond it)."""
        if t < self.task_start and self._approach is not None:
            arm = self._approach.sample(t)
            z = np.zeros(2)
            return Sample(np.concatenate([self._wheels, arm.q]), np.concatenate([z, arm.v]),
                          np.concatenate([z, arm.a]), self._origin)
        q, v, a = self.table(t - self.task_start)
        c, s = math.cos(q[2]), math.sin(q[2])
        base = BaseRef(float(q[0]), float(q[1]), float(q[2]), float(v[0] * c + v[1] * s),
                       float(v[2]))
        cut = self._cut
        return Sample(q[cut:], v[cut:], a[cut:], base)

    def base_pose(self, t: float) -> tuple[float, float, float]:
        """Platform reference ``(x, y, θ)`` (m, m, rad ccw) in the odometry frame at ``t`` s
        (also in ``sample(t).base`` with the twist)."""
        if t < self.task_start:
            return self._origin.x, self._origin.y, self._origin.theta
        q, _, _ = self.table(t - self.task_start)
        return float(q[0]), float(q[1]), float(q[2])

    def flange_reference(self, t: float) -> FloatArray:
        """Flange pose (4×4, m) in the arm-base frame on the interpolated tool path at ``t``
        s (the Cartesian reference the joint references were solved from). During the
        approach it is point 1's pose."""
        tau = min(max(t - self.task_start, 0.0), self.plan.duration)
        spec = self.plan.spec
        for run in self.plan.arm.runs:
            if spec.times[run.first] <= tau <= spec.times[run.last]:
                return run.tool_pose(tau) @ self._tool_inv
        k = int(np.clip(np.searchsorted(spec.times, tau, side="right") - 1, 0, spec.points - 1))
        return _homogeneous(spec.rotations[k], spec.positions[k]) @ self._tool_inv

    def flange_world_reference(self, t: float) -> FloatArray:
        """Flange pose (4×4, m) in the odometry frame (z up from the floor) at ``t`` s: the
        platform reference composed with the arm mount and :meth:`flange_reference`."""
        x, y, th = self.base_pose(t)
        c, s = math.cos(th), math.sin(th)
        planar = np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])
        pose: FloatArray = planar @ self._base_to_arm @ self.flange_reference(t)
        return pose


def _base_to_arm(model: RobotModel) -> FloatArray:
    """The arm-base frame in the floor frame under the axle's middle (the base frame
    ``wheel_radius`` above it), from the model with the base at the origin."""
    m = model.model
    data = m.createData()
    pin.framesForwardKinematics(m, data, model.configuration(Pose2D(), np.zeros(ACTUATED_DOF)))
    return np.array(data.oMf[m.getFrameId(model.ARM_BASE_FRAME)].homogeneous)


class OpenDoorTask:
    """The task (a file, or a loaded spec, e.g. with its ``times`` changed) planned once at
    construction (up to ~0.1 s); each call builds its trajectory from a start in well under a
    millisecond plus the approach move, fit for a task start at a cycle boundary."""

    def __init__(self, task: str | Path | OpenDoorSpec, model: RobotModel,
                 limits: KinematicLimits, *, geometry: BaseGeometry | None = None,
                 whole_body: WholeBody | None = None) -> None:
        spec = task if isinstance(task, OpenDoorSpec) else load_task(task)
        self.plan = plan_open_door(spec, model, limits, geometry=geometry)
        self.whole_body = whole_body
        """Given to every trajectory built (:attr:`OpenDoorTrajectory.whole_body`)."""
        self._limits = limits
        self._base_to_arm = _base_to_arm(model)

    def __call__(self, start_q: FloatArray, origin: Pose2D | None = None) -> OpenDoorTrajectory:
        """The trajectory from the driver-order position ``start_q`` (rad), the platform's
        point 1 being ``origin``, its odometry pose at the start (default the origin)."""
        start_q = np.asarray(start_q, dtype=np.float64)
        if start_q.shape != (ACTUATED_DOF,):
            raise PlanningError(f"start_q must hold {ACTUATED_DOF} positions, not "
                                f"{start_q.shape}")
        table = place(self.plan.table, origin or Pose2D(),
                      (float(start_q[0]), float(start_q[1])))
        arm = slice(WHEEL_DOF, None)
        goal = self.plan.arm.key_q[0]
        approach = None
        if np.max(np.abs(start_q[arm] - goal)) > AT_START_TOL:
            lim = self._limits
            z = np.zeros(ARM_DOF)
            approach = RuckigMove(Sample(start_q[arm].copy(), z, z.copy()),
                                  KinematicLimits(lim.velocity[arm], lim.acceleration[arm],
                                                  lim.jerk[arm]), goal=goal)
        return OpenDoorTrajectory(self.plan, table, approach, self._base_to_arm,
                                  self.whole_body)


def open_door_task(path: str | Path, model: RobotModel, limits: KinematicLimits,
                   start_q: FloatArray, *, geometry: BaseGeometry | None = None,
                   origin: Pose2D | None = None) -> OpenDoorTrajectory:
    """The open-door task from the driver-order position ``start_q`` (rad): a jerk-limited
    Ruckig move of the arm to the first key pose with the platform standing, then the task.

    The platform's point 1 is where it stands at the start: ``origin``, its odometry pose
    then (default the odometry origin). ``geometry`` defaults to the model's wheels. Plans
    every time: a daemon keeps an :class:`OpenDoorTask` instead."""
    return OpenDoorTask(path, model, limits, geometry=geometry)(start_q, origin)
