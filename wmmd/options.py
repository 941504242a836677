"""The daemon's configuration tree: one frozen dataclass per section of ``wmmd.yaml``.

Each field documents itself (``metadata``); ``wmmd/config.py`` maps the YAML file onto
this tree and refuses anything that does not fit. Cross-field rules (joint names used by
tasks, the autostart task existing, the backend's own section) are checked here, with
the key path of the offending value.

A leaf of the import graph: each part's options live beside the part in a module that
imports nothing heavy (``wmmd/control/options.py``, ``drivers/mujoco_options.py``,
``drivers/canopen/options.py``, ``wmmd/telemetry/options.py``, …), so loading a file
loads neither the planner, the simulator, the bus, Zenoh nor the network
(tests/unit/test_config.py checks it).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from drivers.base import BaseGeometry, DriveMode, JointRole, JointSpec
from drivers.canopen.options import SocketCanOptions
from drivers.mujoco_options import DriveGains, MujocoOptions
from wmmd.autoreset import RecoveryOptions
from wmmd.config import ConfigError, build, digest, load_layered
from wmmd.control.options import TrackingOptions, drive_gains
from wmmd.realtime import RealtimeOptions
from wmmd.recording.options import RecordingOptions
from wmmd.safety import SafetyOptions
from wmmd.statestore import StateOptions
from wmmd.telemetry.options import TelemetryOptions

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "config" / "wmmd.yaml"


@dataclass(frozen=True)
class LoopOptions:
    """The control loop's period and the interpreter settings that keep it on time."""

    period_s: float = field(default=0.02, metadata={
        "doc": "control period", "unit": "s", "min": 0.0005, "max": 1.0})
    switch_interval_s: float = field(default=2e-4, metadata={
        "doc": "sys.setswitchinterval: how long another Python thread may hold the "
               "interpreter lock before the loop's thread can take it", "unit": "s",
        "min": 1e-6, "max": 0.1})
    stats_window: int = field(default=8192, metadata={
        "doc": "cycles kept for the p50/p99 timing statistics", "min": 16})
    gc_collect_every: int = field(default=1, metadata={
        "doc": "collect the young generation after every N-th cycle's write, in the "
               "slack (automatic collection is off in the loop); 0 never", "min": 0})


@dataclass(frozen=True)
class JointOptions:
    """One joint: name, role, how its drive is commanded, and its limits."""

    name: str = field(metadata={"doc": "joint name, as in the robot description (robot.model); "
                                       "listed in its order: the left wheel, the right wheel, "
                                       "then the arm from base to flange"})
    role: JointRole = field(metadata={
        "doc": "what the joint is to the robot: wheel_left, wheel_right (the base's drive "
               "wheels: odometry, base paths) or arm; never inferred from the name"})
    mode: DriveMode = field(metadata={
        "doc": "drive mode: effort (torque drive), position (+ effort_offset), "
               "velocity (+ effort_offset)"})
    velocity_max: float = field(metadata={"doc": "velocity limit", "unit": "rad/s",
                                          "min": 1e-6})
    effort_max: float = field(metadata={"doc": "torque limit", "unit": "N·m", "min": 1e-6})
    acceleration_max: float = field(metadata={
        "doc": "acceleration limit for planned motion", "unit": "rad/s²", "min": 1e-6})
    jerk_max: float = field(metadata={
        "doc": "jerk limit for planned motion", "unit": "rad/s³", "min": 1e-6})
    position_min: float = field(default=-math.inf, metadata={
        "doc": "lower position limit (-.inf for a wheel)", "unit": "rad"})
    position_max: float = field(default=math.inf, metadata={
        "doc": "upper position limit (.inf for a wheel)", "unit": "rad"})

    def __post_init__(self) -> None:
        if not self.position_min < self.position_max:
            raise ValueError(f"joint {self.name}: position_min {self.position_min} must be "
                             f"below position_max {self.position_max}")

    def spec(self) -> JointSpec:
        """The driver's view of this joint."""
        return JointSpec(self.name, self.mode, self.position_min, self.position_max,
                         self.velocity_max, self.effort_max, self.role)


@dataclass(frozen=True)
class RobotOptions:
    """The robot: its description file, base geometry and joints."""

    joints: tuple[JointOptions, ...] = field(metadata={
        "doc": "the joints in driver order: wheels first, then the arm"})
    model: str = field(default="sim/models/wmm.xml", metadata={
        "doc": "MJCF robot description (relative to the repository root); the simulator "
               "and the nominal Pinocchio model both load it"})
    wheel_radius: float = field(default=0.10, metadata={
        "doc": "drive wheel radius (odometry)", "unit": "m", "min": 0.01})
    track: float = field(default=0.50, metadata={
        "doc": "distance between the drive wheels (odometry)", "unit": "m", "min": 0.05})

    def model_path(self) -> Path:
        """The description file, resolved against the repository root."""
        p = Path(self.model)
        return p if p.is_absolute() else ROOT / p

    def geometry(self) -> BaseGeometry:
        """The base geometry drivers use for odometry."""
        return BaseGeometry(self.wheel_radius, self.track)


@dataclass(frozen=True)
class TaskOptions:
    """A task: joint-space waypoints reached by jerk-limited moves, or the paper's
    open-door task planned from its file (docs/open_door.md)."""

    kind: Literal["waypoints", "open_door"] = field(default="waypoints", metadata={
        "doc": "waypoints: the list below; open_door: Table 1 of the paper from `file`"})
    waypoints: tuple[dict[str, float], ...] = field(default=(), metadata={
        "doc": "waypoints: goals by joint name: arm joints absolute (rad), wheels relative "
               "to where the previous waypoint left them (rad); unnamed joints stay"})
    dwell_s: float = field(default=0.5, metadata={
        "doc": "waypoints: standstill after each waypoint", "unit": "s", "min": 0.0})
    file: str = field(default="config/tasks/open_door.yaml", metadata={
        "doc": "open_door: the task file (relative to the repository root)"})
    speed: float = field(default=1.0, metadata={
        "doc": "open_door: time scale of the task's segments (1.5 = 1.5 times faster)",
        "min": 0.1, "max": 2.0})
    whole_body: bool | None = field(default=None, metadata={
        "doc": "open_door: each cycle, correct the arm's reference so that the flange's "
               "planned world pose is held against the platform's odometry error "
               "(docs/tracking.md, \"Accuracy in the world\"); null (the default): on "
               "with the MuJoCo backend, off with SocketCAN, where true opts in (the "
               "correction is bounded by the joints' limits and 0.3 rad, not slew-limited, "
               "and follows odometry whatever it says); waypoints tasks plan no world "
               "target and refuse it"})

    def __post_init__(self) -> None:
        if self.kind == "waypoints" and not self.waypoints:
            raise ValueError("a waypoints task needs at least one waypoint")
        if self.kind == "open_door" and self.waypoints:
            raise ValueError("an open_door task takes no waypoints")
        if self.kind == "waypoints" and self.whole_body is not None:
            raise ValueError("whole_body applies to open_door tasks only (a waypoints task "
                             "plans no world target)")

    def file_path(self) -> Path:
        """The task file, resolved against the repository root."""
        p = Path(self.file)
        return p if p.is_absolute() else ROOT / p


@dataclass(frozen=True)
class WmmdConfig:
    """The whole configuration of one daemon."""

    robot: RobotOptions = field(metadata={"doc": "the robot"})
    controller: TrackingOptions = field(metadata={"doc": "the controller and its gains"})
    backend: Literal["mujoco", "socketcan"] = field(default="mujoco", metadata={
        "doc": "driver backend: mujoco (simulation) or socketcan (CANopen CiA 402 drives, "
               "docs/can.md)"})
    autostart: bool = field(default=False, metadata={
        "doc": "start `task` right after start-up; off: stay in HOLD until commanded"})
    task: str = field(default="demo", metadata={"doc": "the task autostart runs"})
    laps: int = field(default=1, metadata={
        "doc": "how many times autostart runs the task back to back", "min": 1})
    loop: LoopOptions = field(default_factory=LoopOptions, metadata={"doc": "control loop"})
    safety: SafetyOptions = field(default_factory=SafetyOptions, metadata={
        "doc": "safety supervisor"})
    recovery: RecoveryOptions = field(default_factory=RecoveryOptions, metadata={
        "doc": "automatic reset of faults configured as transient (off by default)"})
    tasks: dict[str, TaskOptions] = field(default_factory=dict, metadata={
        "doc": "tasks by name"})
    mujoco: MujocoOptions = field(default_factory=MujocoOptions, metadata={
        "doc": "MuJoCo backend: drive models and perturbations of the simulated truth"})
    socketcan: SocketCanOptions = field(default_factory=SocketCanOptions, metadata={
        "doc": "SocketCAN backend: bus, timing, start-up, the drive of every joint"})
    telemetry: TelemetryOptions = field(default_factory=TelemetryOptions, metadata={
        "doc": "Zenoh telemetry and commands"})
    realtime: RealtimeOptions = field(default_factory=RealtimeOptions, metadata={
        "doc": "real-time settings of the control thread (docs/service.md)"})
    state: StateOptions = field(default_factory=StateOptions, metadata={
        "doc": "learned state: periodic and at-stop saving, loading at start"})
    recording: RecordingOptions = field(default_factory=RecordingOptions, metadata={
        "doc": "the daemon's own recording of every cycle (docs/recording.md; off by "
               "default)"})
    source: str = field(default="", init=False)
    digest: str = field(default="", init=False)

    def mujoco_options(self) -> MujocoOptions:
        """The MuJoCo backend's options as the daemon runs them: ``mujoco`` with the model
        of robot.model, the period of loop.period_s and each simulated drive's loop set to
        realise the controller's K_P ξ (:func:`wmmd.control.options.drive_gains`)."""
        joints = [j.spec() for j in self.robot.joints]
        loops = drive_gains(joints, self.controller.gains)
        gains = {}
        for joint in joints:
            a, b = loops.get(joint.name, (0.0, 0.0))
            if joint.mode is DriveMode.POSITION:
                gains[joint.name] = DriveGains(kp=a, kd=b)
            elif joint.mode is DriveMode.VELOCITY:
                gains[joint.name] = DriveGains(kv=a, ki=b)
            else:
                gains[joint.name] = DriveGains()
        return dataclasses.replace(self.mujoco, model=str(self.robot.model_path()),
                                   period=self.loop.period_s, gains=gains)


def replace_config(cfg: WmmdConfig, **changes: object) -> WmmdConfig:
    """``cfg`` with some sections replaced, keeping where it came from (source, digest)."""
    new = dataclasses.replace(cfg, **changes)  # type: ignore[arg-type]
    object.__setattr__(new, "source", cfg.source)
    object.__setattr__(new, "digest", cfg.digest)
    return new


OWNED_ELSEWHERE = {
    "mujoco.model": "robot.model",
    "mujoco.period": "loop.period_s",
    "mujoco.gains": "controller.gains (the drives' loops realise K_P ξ)",
    "socketcan.sync_period": "loop.period_s (the SYNC period is the loop's)",
}
"""Driver options the configuration sets elsewhere, with the key that sets them."""
NOT_IN_FILE = frozenset(OWNED_ELSEWHERE)
"""Refused in the file, left out of the reference."""


def load_config(path: Path) -> WmmdConfig:
    """Load, validate and cross-check one configuration file (raises ConfigError); a
    ``base: FILE`` key names a configuration the file overrides."""
    data = load_layered(path)
    for where, owner in OWNED_ELSEWHERE.items():
        section, key = where.split(".")
        part = data.get(section) if isinstance(data, dict) else None
        if isinstance(part, dict) and key in part:
            raise ConfigError(str(path), where, f"set by {owner}; remove it here")
    cfg = build(WmmdConfig, data, str(path))
    _cross_check(cfg, str(path))
    object.__setattr__(cfg, "source", str(path))
    object.__setattr__(cfg, "digest", digest(data))
    return cfg


def _check_roles(joints: tuple[JointOptions, ...], file: str) -> None:
    """Exactly one joint of each wheel role (ConfigError naming the key otherwise)."""
    for role in (JointRole.WHEEL_LEFT, JointRole.WHEEL_RIGHT):
        at = [i for i, j in enumerate(joints) if j.role is role]
        if not at:
            raise ConfigError(file, "robot.joints", f"no joint of role {role.value} (the "
                              "base's drive wheels are wheel_left and wheel_right)")
        if len(at) > 1:
            raise ConfigError(file, f"robot.joints[{at[1]}].role", f"a second {role.value} "
                              f"(joint {joints[at[0]].name} is the first)")


def _cross_check(cfg: WmmdConfig, file: str) -> None:
    names = [j.name for j in cfg.robot.joints]
    for i, name in enumerate(names):
        if names.index(name) != i:
            raise ConfigError(file, f"robot.joints[{i}].name", f"duplicate joint {name!r}")
    _check_roles(cfg.robot.joints, file)
    if not cfg.robot.model_path().is_file():
        raise ConfigError(file, "robot.model", f"no such file: {cfg.robot.model_path()}")
    for task_name, task in cfg.tasks.items():
        if task.kind == "open_door" and not task.file_path().is_file():
            raise ConfigError(file, f"tasks.{task_name}.file",
                              f"no such file: {task.file_path()}")
        for i, waypoint in enumerate(task.waypoints):
            for joint in waypoint:
                if joint not in names:
                    raise ConfigError(file, f"tasks.{task_name}.waypoints[{i}].{joint}",
                                      f"unknown joint (joints: {', '.join(names)})")
    missing = [n for n in names if n not in cfg.controller.gains]
    if missing:
        raise ConfigError(file, "controller.gains", f"no gains for joint(s) {', '.join(missing)}")
    joint_keyed: dict[str, Mapping[str, object]] = {
        "controller.gains": cfg.controller.gains,
        "mujoco.initial_positions": cfg.mujoco.initial_positions,
        "mujoco.perturbations.friction_loss": cfg.mujoco.perturbations.friction_loss,
        "mujoco.perturbations.damping": cfg.mujoco.perturbations.damping,
        "mujoco.perturbations.armature": cfg.mujoco.perturbations.armature,
        "mujoco.perturbations.disturbance": cfg.mujoco.perturbations.disturbance,
    }
    for where, mapping in joint_keyed.items():
        for key in mapping:
            if key not in names:
                raise ConfigError(file, f"{where}.{key}",
                                  f"unknown joint (joints: {', '.join(names)})")
    for spec in cfg.robot.joints:
        q0 = cfg.mujoco.initial_positions.get(spec.name)
        if q0 is not None and not spec.position_min <= q0 <= spec.position_max:
            raise ConfigError(file, f"mujoco.initial_positions.{spec.name}",
                              f"got {q0}, expected within the joint's limits "
                              f"[{spec.position_min}, {spec.position_max}] rad")
    if cfg.task not in cfg.tasks:
        raise ConfigError(file, "task", f"got {cfg.task!r}, expected one of the tasks: "
                          f"{', '.join(sorted(cfg.tasks)) or '(none defined)'}")

