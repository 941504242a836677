"""Assembles a daemon from a validated configuration: driver, model, controller, tasks."""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np

from drivers.base import Driver, FloatArray, JointRole, JointSpec, Pose2D
from drivers.canopen.options import SocketCanOptions
from drivers.mujoco import MujocoDriver
from wmmd.app import Application
from wmmd.autoreset import AutoReset
from wmmd.config import ConfigError
from wmmd.control.options import drive_gains
from wmmd.control.tracking import LawController, ModelTerms, make_controller
from wmmd.daemon import Daemon, TaskPlan, waypoint_task
from wmmd.door import DoorScene
from wmmd.loop import LockstepClock
from wmmd.model import RobotModel
from wmmd.options import TaskOptions, WmmdConfig
from wmmd.plan.moves import KinematicLimits, PlanningError
from wmmd.plan.open_door import OpenDoorTask, load_task
from wmmd.plan.whole_body import WholeBody
from wmmd.safety import Supervisor
from wmmd.sinks import EventSinks

logger = logging.getLogger(__name__)


def configured_driver(cfg: WmmdConfig) -> Driver:
    """The configured backend's driver (not yet configured); the simulated drives' own loops
    set to realise the controller's K_P ξ."""
    joints = [j.spec() for j in cfg.robot.joints]
    if cfg.backend == "socketcan":
        from drivers.canopen import make_driver as make_socketcan

        bus = socketcan_options(cfg, joints)
        try:
            return make_socketcan(bus, joints, cfg.robot.geometry())
        except ValueError as exc:
            raise ConfigError(cfg.source, "socketcan", str(exc)) from exc
    return MujocoDriver(joints, cfg.robot.geometry(), cfg.mujoco_options())


GAIN_TOLERANCE = 0.01
"""Relative difference between a drive's stated fixed gains and the controller's own
beyond which check-config refuses the pair."""


def socketcan_options(cfg: WmmdConfig, joints: Sequence[JointSpec]) -> SocketCanOptions:
    """The bus options with every drive's loop gains from ``controller.gains`` (one source,
    as on MuJoCo): derived where the drive's gains are written, checked against the stated
    ones where they are fixed (ConfigError naming the joint otherwise)."""
    derived = drive_gains(joints, cfg.controller.gains)
    out = []
    for k, bus in enumerate(cfg.socketcan.joints):
        want = derived.get(bus.name)
        key = f"socketcan.joints[{k}].gains"
        if want is None:  # a torque drive: the law commands its torque, no loop assumed
            out.append(bus)
        elif bus.write_gains:
            if bus.gains:
                raise ConfigError(cfg.source, key, f"{bus.name}: the gains written to the "
                                  "drive are derived from controller.gains; state them here "
                                  "only for a drive whose gains cannot be written "
                                  "(write_gains: false)")
            out.append(dataclasses.replace(bus, gains=want))
        elif len(bus.gains) != len(want) or any(
                abs(a - b) > GAIN_TOLERANCE * max(abs(b), 1e-9)
                for a, b in zip(bus.gains, want, strict=False)):
            raise ConfigError(cfg.source, key, f"{bus.name}: the drive's fixed gains "
                              f"{list(bus.gains)} are not what controller.gains assume "
                              f"([{want[0]:.6g}, {want[1]:.6g}]: K_P·Λ, K_P for a position "
                              "loop; K_P, k_i for a velocity loop); change "
                              f"controller.gains.{bus.name} to match the drive")
        else:
            out.append(bus)
    return dataclasses.replace(cfg.socketcan, sync_period=cfg.loop.period_s,
                               joints=tuple(out))


def kinematic_limits(cfg: WmmdConfig) -> KinematicLimits:
    """Planning limits of every joint, in driver order."""
    js = cfg.robot.joints
    return KinematicLimits(np.array([j.velocity_max for j in js]),
                           np.array([j.acceleration_max for j in js]),
                           np.array([j.jerk_max for j in js]))


ORACLE_FRICTION_SMOOTH = 0.01
"""rad/s: below this rate the oracle's dry-friction feed-forward fades (tanh) to zero."""


def joint_inertia(cfg: WmmdConfig, model: RobotModel) -> FloatArray:
    """Each joint's own inertia (kg·m²): M̃'s diagonal at the configured start pose."""
    names = [j.name for j in cfg.robot.joints]
    q0 = np.array([cfg.mujoco.initial_positions.get(n, 0.0) for n in names])
    return np.diag(model.reduced_dynamics(Pose2D(), q0, np.zeros(len(names))).M).copy()


def controller_model(cfg: WmmdConfig, nominal: RobotModel) -> ModelTerms:
    """The model terms the controller may use: the nominal model, or for the
    computed-torque baseline an oracle with the simulator's true payload, armature,
    damping and friction (never its disturbance torque)."""
    if cfg.controller.kind != "computed_torque":
        return ModelTerms(nominal.gravity, nominal.inverse_dynamics)
    p = cfg.mujoco.perturbations
    oracle = RobotModel.from_mjcf(cfg.robot.model_path(), payload_mass=p.payload_mass,
                                  armature=p.armature, damping=p.damping,
                                  friction_loss=p.friction_loss)
    return ModelTerms(oracle.gravity, oracle.inverse_dynamics,
                      lambda v: oracle.friction_torque(v, smooth=ORACLE_FRICTION_SMOOTH))


def task_plan(name: str, task: TaskOptions, joints: Sequence[JointSpec], model: RobotModel,
              limits: KinematicLimits, source: str, backend: str) -> TaskPlan:
    """A task ready to start at a cycle boundary: the open-door task is planned here, once
    (about 0.1 s), so that a start only places it and adds the approach move; with
    ``whole_body`` (unset: on the ``mujoco`` backend only) its trajectories carry the
    correction of :mod:`wmmd.plan.whole_body`."""
    if task.kind == "open_door":
        spec = load_task(task.file_path())
        spec = dataclasses.replace(spec, times=spec.times / task.speed)
        on = task.whole_body if task.whole_body is not None else backend == "mujoco"
        whole_body = WholeBody(model, joints) if on else None
        try:
            door = OpenDoorTask(spec, model, limits, whole_body=whole_body)
        except PlanningError as exc:
            raise ConfigError(source, f"tasks.{name}", str(exc)) from exc
        return TaskPlan(name, door)
    names = tuple(j.name for j in joints)
    wheels = frozenset(j.name for j in joints if j.role is not JointRole.ARM)
    return waypoint_task(name, list(task.waypoints), names, limits, task.dwell_s, wheels)


MODEL_TOLERANCE = 1e-9
"""m and rad: how far the configured wheel radius and track (m) and arm position limits (rad)
may differ from the robot description's."""
PERIOD_TOLERANCE = 1e-6
"""physics steps: how far loop.period_s may be from a whole number of the model's steps."""


def check_against_model(cfg: WmmdConfig, model: RobotModel) -> None:
    """One source of truth: the configuration's geometry, arm limits and period must agree
    with the robot description (ConfigError naming the key otherwise)."""
    for key, mine, theirs in (("robot.wheel_radius", cfg.robot.wheel_radius, model.wheel_radius),
                              ("robot.track", cfg.robot.track, model.track)):
        if abs(mine - theirs) > MODEL_TOLERANCE:
            raise ConfigError(cfg.source, key, f"got {mine} m, but {model.path.name} has "
                              f"{theirs:.6g} m")
    names = tuple(j.name for j in cfg.robot.joints)
    if names != model.joint_names:
        raise ConfigError(cfg.source, "robot.joints", f"joints {list(names)}, but "
                          f"{model.path.name}'s actuated joints are {list(model.joint_names)} "
                          "(wheels left then right, then the arm from base to flange)")
    lim = model.arm_limits
    arm = [(k, j) for k, j in enumerate(cfg.robot.joints) if j.role is JointRole.ARM]
    for i, (k, j) in enumerate(arm):
        lo, hi = float(lim.position_min[i]), float(lim.position_max[i])
        if j.position_min < lo - MODEL_TOLERANCE or j.position_max > hi + MODEL_TOLERANCE:
            raise ConfigError(cfg.source, f"robot.joints[{k}]",
                              f"{j.name}: limits [{j.position_min}, {j.position_max}] rad "
                              f"exceed the model's [{lo:.4g}, {hi:.4g}]")
    step = mujoco_timestep(model.path)
    if abs(cfg.loop.period_s / step - round(cfg.loop.period_s / step)) > PERIOD_TOLERANCE:
        raise ConfigError(cfg.source, "loop.period_s", f"got {cfg.loop.period_s} s, expected a "
                          f"multiple of the model's physics step {step} s")


def mujoco_timestep(path: Path) -> float:
    """The physics step of an MJCF file (s; MuJoCo's default 0.002 without <option>)."""
    option = ElementTree.parse(path).getroot().find("option")
    return float(option.get("timestep", 0.002)) if option is not None else 0.002


def build_controller(cfg: WmmdConfig, joints: Sequence[JointSpec], model: RobotModel,
                     command_latency: int) -> LawController:
    """The configured controller over ``joints`` with ``model``'s terms, its training
    pairs aligned to the driver's ``command_latency`` (cycles, ``Driver.
    command_latency_cycles``); ConfigError naming what does not fit. The daemon's and the
    replay's (wmmd/recording/replay.py)."""
    geometry = cfg.robot.geometry()
    try:
        return make_controller(
            joints, cfg.controller, controller_model(cfg, model),
            (geometry.wheel_radius, geometry.track), model.digest,
            inertia=joint_inertia(cfg, model), period_s=cfg.loop.period_s,
            command_latency=command_latency)
    except ValueError as exc:
        raise ConfigError(cfg.source, "", str(exc)) from exc


def build_app(cfg: WmmdConfig, *, lockstep: bool = False) -> Application:
    """A daemon ready to ``start()``, its parts wired, in its application (loop and
    sinks; the process-wide interpreter settings: :func:`wmmd.app.apply_interpreter_settings`).
    On MuJoCo with ``mujoco.door`` on, the door's scene hook (wmmd/door.py) is attached."""
    driver = configured_driver(cfg)
    joints = driver.joints
    model = RobotModel.from_mjcf(cfg.robot.model_path())
    check_against_model(cfg, model)
    controller = build_controller(cfg, joints, model, driver.command_latency_cycles)
    limits = kinematic_limits(cfg)
    tasks = {name: task_plan(name, t, joints, model, limits, cfg.source, cfg.backend)
             for name, t in cfg.tasks.items()}
    events = EventSinks()
    daemon = Daemon(driver, controller, Supervisor(joints, cfg.safety), limits, tasks,
                    period_s=cfg.loop.period_s, events=events,
                    on_violation=cfg.safety.on_violation,
                    teleop_timeout_s=cfg.telemetry.commands.teleop_timeout_s,
                    auto_reset=AutoReset(cfg.recovery) if cfg.recovery.auto else None)
    app = Application(daemon, events, cfg.loop, clock=LockstepClock() if lockstep else None)
    if isinstance(driver, MujocoDriver) and driver.options.door.enabled:
        app.cycle_hooks.append(DoorScene(daemon, driver))
    return app


def open_viewer(app: Application) -> Any:
    """MuJoCo's passive viewer on the simulated robot, synced after every cycle."""
    driver = app.daemon.driver
    if not isinstance(driver, MujocoDriver):
        raise RuntimeError("--view needs the MuJoCo backend")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError("no display (DISPLAY is not set)")  # GLFW would end the process
    viewer = driver.open_viewer()
    app.cycle_hooks.append(viewer.sync)
    return viewer
