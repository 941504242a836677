"""``wmmd bench tracking``: the task tracked by every controller in one run.

Each controller runs the configured task for N laps on the MuJoCo backend in lockstep,
against the same perturbed simulated truth (the configuration's ``mujoco.perturbations``),
the learning controllers learning across laps. Per lap it reports the arm joints' RMS and
peak error (rad), the platform's position error (m, the simulator's true pose against
the reference path) and the flange's position error in the world (m), each split into what
odometry sees and what it does not (wmmd/bench/world.py). The true pose is counted from the
lap's start, where the lap was planned from odometry and its door placed: the drift of the
laps before is not this lap's error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import FloatArray, JointRole, JointSpec, Pose2D
from wmmd.app import Application
from wmmd.bench.door import DoorRecorder, door_summary
from wmmd.bench.progress import progress
from wmmd.bench.world import WORLD_KEYS, position_rms, world_metrics
from wmmd.build import build_app
from wmmd.control.base import learning_stats
from wmmd.daemon import Daemon
from wmmd.model import RobotModel
from wmmd.options import WmmdConfig, replace_config
from wmmd.records import CycleRecord
from wmmd.requests import StartTask
from wmmd.states import DaemonState

logger = logging.getLogger(__name__)

CONTROLLERS = ("pd", "pd_gravity", "fnn_ekf", "fnn_ekf_paper", "fnn_ekf_ff", "computed_torque")


@dataclasses.dataclass
class Lap:
    """What one lap recorded: the reference (as commanded, and as planned before any
    whole-body correction) and measured joints, the platform's planned, odometry and true
    poses (x, y, θ) and the flange's world position from each (m)."""

    t: list[float] = dataclasses.field(default_factory=list)
    q_ref: list[FloatArray] = dataclasses.field(default_factory=list)
    q_plan: list[FloatArray] = dataclasses.field(default_factory=list)
    q: list[FloatArray] = dataclasses.field(default_factory=list)
    base_ref: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    base: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    pose_plan: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)
    pose_odom: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)
    pose_true: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)
    flange_plan: list[FloatArray] = dataclasses.field(default_factory=list)
    flange_odom: list[FloatArray] = dataclasses.field(default_factory=list)
    flange_true: list[FloatArray] = dataclasses.field(default_factory=list)
    start: tuple[Pose2D, Pose2D] | None = None
    """Odometry and true pose at the lap's first RUNNING cycle (its approach move's)."""


class LapRecorder:
    """A record sink keeping the RUNNING cycles of the current lap's task proper, after
    the arm's approach move to point 1 (bench only: it samples the plan again and does the
    flange kinematics on the control thread, which a daemon's sink must never do).

    The planned flange is the plan's arm joints on the planned platform pose; the flange
    from odometry and the true flange put the measured arm joints on the odometry and the
    simulator's true pose (the odometry again on a backend without a true pose). The true
    pose is counted from where the lap started: odometry's drift of the laps before is
    not this lap's error (each lap is planned from the odometry at its start, and its door
    placed at the true pose then: :func:`since_start`)."""

    def __init__(self, daemon: Daemon, model: RobotModel, arm: slice) -> None:
        self.daemon = daemon
        self.model = model
        self.arm = arm
        self.lap = Lap()

    def __call__(self, rec: CycleRecord) -> None:
        if rec.state != DaemonState.RUNNING.value or rec.base_ref is None:
            return
        daemon = self.daemon
        odom = rec.odometry
        lap = self.lap
        if lap.start is None:
            lap.start = (odom, rec.true_pose or odom)
        start = getattr(daemon.trajectory, "task_start", 0.0)
        if daemon.trajectory_time < start:
            return
        plan = daemon.trajectory.sample(daemon.trajectory_time)
        true = since_start(rec.true_pose or odom, *lap.start)
        ref = Pose2D(rec.base_ref.x, rec.base_ref.y, rec.base_ref.theta)
        arm, fk = self.arm, self.model.flange_world_pose
        lap.t.append(rec.t)
        lap.q_ref.append(rec.q_ref.copy())
        lap.q_plan.append(plan.q.copy())
        lap.q.append(rec.q.copy())
        lap.base_ref.append((ref.x, ref.y))
        lap.base.append((true.x, true.y))
        lap.pose_plan.append((ref.x, ref.y, ref.theta))
        lap.pose_odom.append((odom.x, odom.y, odom.theta))
        lap.pose_true.append((true.x, true.y, true.theta))
        lap.flange_plan.append(fk(ref, plan.q[arm])[:3, 3])
        lap.flange_odom.append(fk(odom, rec.q[arm])[:3, 3])
        lap.flange_true.append(fk(true, rec.q[arm])[:3, 3])


def since_start(true: Pose2D, odom0: Pose2D, true0: Pose2D) -> Pose2D:
    """The true pose ``true`` in the odometry frame, as if odometry had been exact at the
    lap's start (odometry ``odom0`` when the truth was ``true0``): the motion since then
    carried onto ``odom0``."""
    turn = odom0.theta - true0.theta
    c, s = math.cos(turn), math.sin(turn)
    dx, dy = true.x - true0.x, true.y - true0.y
    return Pose2D(odom0.x + c * dx - s * dy, odom0.y + s * dx + c * dy, true.theta + turn)


def lap_metrics(lap: Lap, arm: slice) -> dict[str, Any]:
    """Per-lap errors (rad, m): the arm joints' RMS and peak against the reference the
    drives were given (``arm_joint_*``) and the RMS against the plan before any whole-body
    correction (``arm_joint_plan_rms_rad``); the platform's and the flange's true error
    against the plan (``base_pos_rms_m``, ``flange_pos_rms_m``) and its two parts
    (:func:`wmmd.bench.world.world_metrics`)."""
    if not lap.t:
        raise RuntimeError("the lap recorded no running cycle with a platform reference")
    q = np.array(lap.q)[:, arm]
    err = np.array(lap.q_ref)[:, arm] - q
    plan_err = np.array(lap.q_plan)[:, arm] - q
    return {
        "arm_joint_rms_rad": float(np.sqrt(np.mean(err ** 2))),
        "arm_joint_max_rad": float(np.abs(err).max()),
        "arm_joint_plan_rms_rad": float(np.sqrt(np.mean(plan_err ** 2))),
        "base_pos_rms_m": position_rms(np.array(lap.base_ref), np.array(lap.base)),
        "flange_pos_rms_m": position_rms(np.array(lap.flange_plan), np.array(lap.flange_true)),
        **world_metrics(np.array(lap.pose_plan), np.array(lap.pose_odom),
                        np.array(lap.pose_true), np.array(lap.flange_plan),
                        np.array(lap.flange_odom), np.array(lap.flange_true)),
        "duration_s": lap.t[-1] - lap.t[0],
    }


def run_laps(app: Application, task: str, laps: int, recorder: LapRecorder, arm: slice,
             max_lap_s: float, on_lap: Any = None) -> list[dict[str, Any]]:
    """Run ``task`` ``laps`` times from HOLD; return the metrics of each lap."""
    out = []
    daemon = app.daemon
    period = daemon.period
    for _ in range(laps):
        recorder.lap = Lap()
        daemon.submit(StartTask(task))
        app.loop.run(max_cycles=app.loop.stats.cycles + 1)
        limit = app.loop.stats.cycles + round(max_lap_s / period)
        app.loop.run(max_cycles=limit,
                        until=lambda: daemon.state is not DaemonState.RUNNING)
        if daemon.state is not DaemonState.HOLD:
            raise RuntimeError(f"lap did not end in HOLD: {daemon.state.name} "
                               f"({daemon.sm.reason})")
        out.append({**lap_metrics(recorder.lap, arm), "last": recorder.lap})
        if on_lap is not None:
            on_lap()
    return out


def arm_columns(joints: Sequence[JointSpec]) -> slice:
    """The arm joints' columns in driver order, found by role, as a slice (the metrics
    reduce a view of the records); ValueError unless they are contiguous."""
    at = [i for i, j in enumerate(joints) if j.role is JointRole.ARM]
    if not at or at != list(range(at[0], at[-1] + 1)):
        raise ValueError(f"the arm joints are not contiguous in driver order: {at}")
    return slice(at[0], at[-1] + 1)


def lockstep_app(cfg: WmmdConfig, kind: str) -> tuple[Application, LapRecorder, slice]:
    """A lockstep daemon of controller ``kind`` with a lap recorder on its records, and
    the arm's columns; not yet started."""
    controller = dataclasses.replace(cfg.controller, kind=kind)  # type: ignore[arg-type]
    cfg = replace_config(cfg, controller=controller)
    app = build_app(cfg, lockstep=True)
    model = RobotModel.from_mjcf(cfg.robot.model_path())
    arm = arm_columns(app.daemon.driver.joints)
    recorder = LapRecorder(app.daemon, model, arm)
    app.record_sinks.append(recorder)
    return app, recorder, arm


def bench_controller(cfg: WmmdConfig, kind: str, laps: int, task: str,
                     on_lap: Any = None) -> dict[str, Any]:
    """All laps of one controller: per-lap metrics (with the door's, when the scene has
    one), final rule count, update timing."""
    app, recorder, arm = lockstep_app(cfg, kind)
    door = DoorRecorder.attach(app)
    daemon = app.daemon

    def lap_done() -> None:
        if door is not None:
            door.end_lap()
        if on_lap is not None:
            on_lap()

    try:
        daemon.start()
        per_lap = run_laps(app, task, laps, recorder, arm, max_lap_s=600.0, on_lap=lap_done)
    finally:
        daemon.close()
    stats = learning_stats(daemon.controller)
    result: dict[str, Any] = {k: [lap[k] for lap in per_lap] for k in (
        "arm_joint_rms_rad", "arm_joint_max_rad", "base_pos_rms_m", "flange_pos_rms_m",
        "arm_joint_plan_rms_rad", *WORLD_KEYS)}
    result["rules"] = int(stats.get("rules", 0))
    result["fallbacks"] = int(stats.get("fallbacks", 0))
    result["update_us"] = app.loop.stats.update.percentiles_us()
    result["lap_s"] = per_lap[-1]["duration_s"]
    result["_last_lap"] = per_lap[-1]["last"]
    if door is not None:
        result["door"] = door_summary(door.laps)
    return result


def plot_last_lap(lap: Lap, kind: str, out: Path, arm: list[tuple[int, str]]) -> list[Path]:
    """Fig. 15-16 of the paper: the platform in the plane and each arm joint, reference
    against real, with the error; one PNG each. ``arm``: (index, name) of each arm joint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    t = np.array(lap.t) - lap.t[0]
    ref, real = np.array(lap.base_ref), np.array(lap.base)
    fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(10, 4))
    ax.plot(ref[:, 0], ref[:, 1], "--", label="reference")
    ax.plot(real[:, 0], real[:, 1], label="real (simulator)")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"platform, {kind}", aspect="equal")
    ax.legend()
    ax_err.plot(t, 1e3 * np.linalg.norm(ref - real, axis=1))
    ax_err.set(xlabel="t (s)", ylabel="position error (mm)", title="platform error")
    fig.tight_layout()
    path = out / f"{kind}_platform.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    written.append(path)
    q_ref, q = np.array(lap.q_ref), np.array(lap.q)
    for i, name in arm:
        fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        ax.plot(t, np.degrees(q_ref[:, i]), "--", label="reference")
        ax.plot(t, np.degrees(q[:, i]), label="real")
        ax.set(ylabel="angle (°)", title=f"{name}, {kind}")
        ax.legend()
        ax_err.plot(t, np.degrees(q_ref[:, i] - q[:, i]))
        ax_err.set(xlabel="t (s)", ylabel="error (°)")
        fig.tight_layout()
        path = out / f"{kind}_{name}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        written.append(path)
    return written


def run(args: argparse.Namespace) -> int:
    """Entry point of ``wmmd bench tracking``."""
    from wmmd.cli import config_or_exit

    cfg, _ = config_or_exit(args.config)
    if args.no_door:
        cfg = replace_config(cfg, mujoco=dataclasses.replace(
            cfg.mujoco, door=dataclasses.replace(cfg.mujoco.door, enabled=False)))
    task = "open_door_quick" if args.quick else args.task or cfg.task
    if task not in cfg.tasks:
        print(f"wmmd bench tracking: no task {task!r} in the configuration", file=sys.stderr)
        return 2
    laps = 1 if args.quick else args.laps
    kinds = args.controllers.split(",") if args.controllers else list(CONTROLLERS)
    unknown = [k for k in kinds if k not in CONTROLLERS]
    if unknown:
        print(f"wmmd bench tracking: unknown controller(s) {unknown}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    done = 0
    total = laps * len(kinds)
    results: dict[str, Any] = {}
    for kind in kinds:
        def tick(kind: str = kind) -> None:
            nonlocal done
            done += 1
            progress(done, total, kind, t0)

        results[kind] = bench_controller(cfg, kind, laps, task, on_lap=tick)
    arm = [(i, j.name) for i, j in enumerate(cfg.robot.joints) if j.role is JointRole.ARM]
    if args.plots:
        for kind, r in results.items():
            plot_last_lap(r["_last_lap"], kind, Path(args.plots), arm)
    for r in results.values():
        del r["_last_lap"]
    report = {"task": task, "laps": laps, "period_s": cfg.loop.period_s,
              "wall_s": round(time.monotonic() - t0, 1), "controllers": results}
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    return 0


def _print_table(report: dict[str, Any]) -> None:
    print(f"task {report['task']}, {report['laps']} lap(s); last lap:")
    print(f"  {'controller':<16} {'arm rms (°)':>11} {'arm max (°)':>11} "
          f"{'base rms (mm)':>13} {'flange rms (mm)':>15} {'rules':>5}")
    for kind, r in report["controllers"].items():
        print(f"  {kind:<16} {np.degrees(r['arm_joint_rms_rad'][-1]):11.3f} "
              f"{np.degrees(r['arm_joint_max_rad'][-1]):11.3f} "
              f"{1e3 * r['base_pos_rms_m'][-1]:13.2f} {1e3 * r['flange_pos_rms_m'][-1]:15.2f} "
              f"{r['rules']:5d}")
    doors = {kind: r["door"] for kind, r in report["controllers"].items() if "door" in r}
    if not doors:
        return
    final = next(iter(doors.values()))["final_angle_deg"]
    print(f"door, per lap (the task opens it to {final:.1f}°):")
    print(f"  {'controller':<16} {'angle (°)':>24} {'peak force (N)':>24} "
          f"{'max residual (mm)':>24}")
    for kind, d in doors.items():
        angle = " / ".join(f"{v:.1f}" for v in d["angle_deg"])
        force = " / ".join(f"{v:.1f}" for v in d["peak_force_n"])
        residual = " / ".join(f"{1e3 * v:.3f}" for v in d["max_residual_m"])
        print(f"  {kind:<16} {angle:>24} {force:>24} {residual:>24}")


def add_parser(bench: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``tracking`` on the ``bench`` sub-parsers."""
    p = bench.add_parser("tracking", help="every controller on the task, in one run")
    p.add_argument("--config", help="configuration (default config/wmmd.yaml)")
    p.add_argument("--laps", type=int, default=3, help="laps per controller (default 3)")
    p.add_argument("--task", help="task to run (default: the configuration's task)")
    p.add_argument("--controllers", help="comma-separated subset (default: all six)")
    p.add_argument("--quick", action="store_true", help="the short task, one lap (tests)")
    p.add_argument("--plots", metavar="DIR", help="write Fig. 15-16 style PNGs of the last lap")
    p.add_argument("--no-door", action="store_true",
                   help="without the door (mujoco.door.enabled off: the scene before it)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
