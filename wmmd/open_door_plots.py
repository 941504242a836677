"""Figures of the planned open-door task: the platform path and the arm joint references.

``python -m wmmd.open_door_plots [--task FILE] [--out DIR]`` writes
``open_door_platform.png``, ``open_door_arm.png`` and ``open_door_tool.png`` (matplotlib Agg).
An application module, not part of ``wmmd.plan``: it takes the limits and the start pose
from the configuration as the daemon builds them (``wmmd.build``), which the plan layer
must not import.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import FloatArray
from wmmd.build import kinematic_limits
from wmmd.options import DEFAULT_CONFIG, load_config
from wmmd.plan.open_door import DEFAULT_TASK, OpenDoorTrajectory, open_door_task

logger = logging.getLogger(__name__)

DPI = 90


def _samples(traj: OpenDoorTrajectory, step: float = 0.02) -> dict[str, FloatArray]:
    ts = np.arange(0.0, traj.duration + step / 2, step)
    out = [traj.sample(float(t)) for t in ts]
    return {"t": ts, "q": np.array([s.q for s in out]), "v": np.array([s.v for s in out]),
            "pose": np.array([traj.base_pose(float(t)) for t in ts]),
            "tool": np.array([traj.flange_reference(float(t))[:3, 3] for t in ts])}


def _mark_keys(ax: Any, traj: OpenDoorTrajectory) -> None:
    for k, t in enumerate(traj.key_times):
        ax.axvline(t, color="0.8", lw=0.8, zorder=0)
        ax.text(t, 1.0, str(k + 1), transform=ax.get_xaxis_transform(), ha="center",
                va="bottom", fontsize=7, color="0.4")


def plot_platform(traj: OpenDoorTrajectory, s: dict[str, FloatArray], out: Path) -> None:
    """Platform path in the plane with headings at the points, heading and wheel rates."""
    import matplotlib.pyplot as plt

    fig, (ax, ax_th, ax_w) = plt.subplots(1, 3, figsize=(12, 3.6), dpi=DPI)
    x, y, th = s["pose"].T
    ax.plot(x * 1e3, y * 1e3, lw=2)
    for k, t in enumerate(traj.key_times):
        px, py, pth = traj.base_pose(float(t))
        ax.arrow(px * 1e3, py * 1e3, 40 * math.cos(pth), 40 * math.sin(pth), width=2,
                 head_width=12, color="C3", length_includes_head=True)
        ax.annotate(str(k + 1), (px * 1e3, py * 1e3), xytext=(6 + 10 * (k % 3), -14),
                    textcoords="offset points", fontsize=8)
    ax.set(xlabel="x (mm)", ylabel="y (mm)", title="platform path (arrows: heading)",
           aspect="equal")
    ax.margins(0.15)
    ax_th.plot(s["t"], np.degrees(th))
    ax_th.set(xlabel="t (s)", ylabel="θ (deg, ccw)", title="heading")
    for j, name in enumerate(traj.plan.joints[:2]):
        ax_w.plot(s["t"], s["v"][:, j], label=name)
    ax_w.set(xlabel="t (s)", ylabel="rad/s", title="wheel rate references")
    ax_w.legend(fontsize=8)
    for a in (ax_th, ax_w):
        _mark_keys(a, traj)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def plot_arm(traj: OpenDoorTrajectory, s: dict[str, FloatArray], out: Path) -> None:
    """Arm joint position and velocity references, key joint positions marked."""
    import matplotlib.pyplot as plt

    fig, (ax_q, ax_v) = plt.subplots(1, 2, figsize=(12, 3.8), dpi=DPI)
    for j, name in enumerate(traj.plan.joints[2:]):
        ax_q.plot(s["t"], np.degrees(s["q"][:, 2 + j]), label=name, color=f"C{j}")
        ax_q.plot(traj.key_times, np.degrees(traj.plan.arm.key_q[:, j]), "o", ms=3,
                  color=f"C{j}")
        ax_v.plot(s["t"], np.degrees(s["v"][:, 2 + j]), color=f"C{j}")
    ax_q.set(xlabel="t (s)", ylabel="deg", title="arm joint references (dots: key IK)")
    ax_v.set(xlabel="t (s)", ylabel="deg/s", title="arm joint rate references")
    ax_q.legend(fontsize=7, ncol=3)
    for a in (ax_q, ax_v):
        _mark_keys(a, traj)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def plot_tool(traj: OpenDoorTrajectory, s: dict[str, FloatArray], out: Path) -> None:
    """Tool position (Hermite) and orientation (SQUAD, as ZYZ angles) over time."""
    import matplotlib.pyplot as plt
    from scipy.spatial.transform import Rotation

    ts = s["t"]
    zyz = Rotation.from_matrix([traj.flange_reference(float(t))[:3, :3] for t in ts])
    angles = np.unwrap(np.radians(zyz.as_euler("ZYZ", degrees=True)), axis=0, period=360.0)
    spec = traj.plan.spec
    keys_zyz = np.unwrap(spec.rotations.as_euler("ZYZ"), axis=0)
    fig, (ax_p, ax_o) = plt.subplots(1, 2, figsize=(12, 3.6), dpi=DPI)
    for i, axis in enumerate("xyz"):
        offset = s["tool"][0, i]
        ax_p.plot(ts, (s["tool"][:, i] - offset) * 1e3, label=f"p_{axis} − {offset * 1e3:.1f}")
        ax_p.plot(traj.key_times, (spec.positions[:, i] - offset) * 1e3, "o", ms=3,
                  color=f"C{i}")
    for i, name in enumerate(("p_o", "p_a", "p_t")):
        ax_o.plot(ts, np.degrees(angles[:, i]), label=name, color=f"C{i}")
        ax_o.plot(traj.key_times, np.degrees(keys_zyz[:, i]), "o", ms=3, color=f"C{i}")
    ax_p.set(xlabel="t (s)", ylabel="mm", title="tool position, arm-base frame (Hermite)")
    ax_o.set(xlabel="t (s)", ylabel="deg", title="tool orientation, ZYZ (SQUAD)")
    for a in (ax_p, ax_o):
        a.legend(fontsize=7)
        _mark_keys(a, traj)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Plan the task from the default configuration's start pose and write the figures."""
    import matplotlib

    matplotlib.use("Agg")
    from wmmd.model import RobotModel

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, default=DEFAULT_TASK)
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    args = parser.parse_args(argv)
    cfg = load_config(DEFAULT_CONFIG)
    model = RobotModel.from_mjcf(cfg.robot.model_path())
    start = np.zeros(len(model.joint_names))
    for name, value in cfg.mujoco.initial_positions.items():
        start[model.joint_names.index(name)] = value
    traj = open_door_task(args.task, model, kinematic_limits(cfg), start)
    s = _samples(traj)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, plot in (("platform", plot_platform), ("arm", plot_arm), ("tool", plot_tool)):
        path = args.out / f"open_door_{name}.png"
        plot(traj, s, path)
        print(f"{path}: {path.stat().st_size // 1024} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
