"""The exit summary of a run: loop timing, tracking error, where the robot ended."""

from __future__ import annotations

import math
import os
import textwrap
from typing import Any

import numpy as np

from drivers.base import JointRole
from drivers.mujoco import MujocoDriver
from wmmd.app import Application
from wmmd.control.base import learning_stats

SOAK_LAPS = 8
"""More laps than this are a soak: the summary shows only its first and last ones."""
SOAK_SHOWN = 3
"""How many of a soak's first and of its last laps the summary shows."""


def rss_mb() -> float:
    """Resident memory of this process in MB (from /proc/self/statm)."""
    with open("/proc/self/statm", encoding="ascii") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


class MemoryProbe:
    """A cycle hook that notes resident memory once, after the first minute of driver
    time (start-up allocations done), so a soak can tell growth from warm-up."""

    def __init__(self, app: Application, after_s: float = 60.0) -> None:
        self.daemon = app.daemon
        self.after_s = after_s
        self.rss_mb: float | None = None
        app.cycle_hooks.append(self)

    def __call__(self) -> None:
        if self.rss_mb is None and self.daemon.elapsed >= self.after_s:
            self.rss_mb = rss_mb()


def time_note(*, simulated: bool, lockstep: bool, skipped: int, period_s: float,
              elapsed_s: float, wall_s: float, duration_s: float | None = None) -> str:
    """Why the run's driver time (``elapsed_s``) and wall time (``wall_s``) differ, and
    why the driver time passed ``--duration`` (``duration_s``) by a period or more (s)."""
    if lockstep:
        note = ("lockstep: the simulation advanced one period per cycle as fast as the "
                "machine allowed, unpaced by the wall clock")
    elif simulated and skipped:
        note = (f"the loop skipped {skipped} periods it woke too late for "
                f"({skipped * period_s:.2f} s); the simulation advances one period per "
                f"cycle, so it fell {wall_s - elapsed_s:.2f} s behind the wall clock")
    elif simulated:
        note = "one period per cycle, every period kept: the simulation kept to the wall clock"
    else:
        note = "driver time is the drives' clock: it runs with the wall clock"
    if duration_s is not None and elapsed_s - duration_s >= period_s:
        note += (f"; --duration {duration_s:g} s ended the run while it moved: the "
                 f"controlled stop to rest took {elapsed_s - duration_s:.2f} s more")
    return note


def summarize(app: Application, memory: MemoryProbe | None = None, *,
              wall_s: float | None = None, lockstep: bool = False,
              duration_s: float | None = None) -> dict[str, Any]:
    """Plain data describing a finished run (SI units; timing in µs); ``wall_s``: how
    long the run took by the wall clock (s), ``lockstep``: whether it ran in lockstep,
    ``duration_s``: its ``--duration`` (s; None: none given)."""
    daemon, tracking = app.daemon, app.tracking
    loop = app.loop.stats.summary()
    rms = tracking.rms()
    peak = tracking.peak
    snap = daemon.last_snapshot
    arm = daemon.layout.arm
    names = daemon.layout.names
    out: dict[str, Any] = {
        "elapsed_s": daemon.elapsed,
        "wall_s": wall_s,
        "state": daemon.state.value,
        "state_reason": daemon.sm.reason,
        **loop,
        "tracking_rms_rad": dict(zip(names, rms.tolist(), strict=True)),
        "tracking_max_rad": dict(zip(names, peak.tolist(), strict=True)),
        "tracked_cycles": tracking.samples,
        "roles": {j.name: j.role.value for j in daemon.driver.joints},
        "laps": [{"task": task, "arm_rms_rad": float(np.sqrt(np.mean(rms[arm] ** 2))),
                  "rms_rad": dict(zip(names, rms.tolist(), strict=True))}
                 for task, rms in tracking.laps],
        "last_violation": str(daemon.last_violation) if daemon.last_violation else None,
        "rss_mb": {"after_first_minute": memory.rss_mb if memory else None, "end": rss_mb()},
        "learning": learning_stats(daemon.controller),
    }
    if wall_s is not None:
        out["time_note"] = time_note(
            simulated=isinstance(daemon.driver, MujocoDriver), lockstep=lockstep,
            skipped=app.loop.stats.missed_cycles, period_s=daemon.period,
            elapsed_s=daemon.elapsed, wall_s=wall_s, duration_s=duration_s)
    if snap is not None:
        out["final_position_rad"] = dict(zip(names, snap.position.tolist(), strict=True))
        out["odometry"] = {"x": snap.odometry.x, "y": snap.odometry.y,
                           "theta": snap.odometry.theta}
    return out


def format_summary(s: dict[str, Any]) -> str:
    """The summary as the human-readable block printed at exit."""
    lat, comp = s["lateness_us"], s["compute_us"]
    lines = [
        "wmmd run summary",
        f"  ended       {s['state']} ({s['state_reason']}) after {s['elapsed_s']:.2f} s "
        "of driver time" + ("" if s["wall_s"] is None else f", {s['wall_s']:.2f} s of wall time"),
        *(textwrap.wrap(s["time_note"], 92, initial_indent="  time        ",
                        subsequent_indent=" " * 14) if "time_note" in s else []),
        f"  cycles      {s['cycles']}  overruns {s['overruns']}  "
        f"skipped periods {s['missed_cycles']}",
        f"  lateness    p50 {lat['p50']:.0f} µs  p99 {lat['p99']:.0f} µs  "
        f"max {lat['max']:.0f} µs",
        f"  compute     p50 {comp['p50']:.0f} µs  p99 {comp['p99']:.0f} µs  "
        f"max {comp['max']:.0f} µs",
        f"  tracking    RMS of reference − measured over {s['tracked_cycles']} running cycles:",
    ]
    for name, rms in s["tracking_rms_rad"].items():
        peak = s["tracking_max_rad"][name]
        lines.append(f"    {name:<8} rms {rms:.5f} rad ({math.degrees(rms):.3f}°)  "
                     f"max {peak:.5f} rad")
    laps = list(enumerate(s["laps"], 1))
    if len(laps) > SOAK_LAPS:  # a soak: the first and the last laps tell the story
        lines.append(f"  laps        {len(laps)}; the first three and the last three:")
        laps = laps[:SOAK_SHOWN] + laps[-SOAK_SHOWN:]
    roles = s["roles"]
    for i, lap in laps:
        arm = {n: v for n, v in lap["rms_rad"].items() if roles[n] == JointRole.ARM}
        worst = max(arm, key=arm.__getitem__)
        wheels = " / ".join(f"{v:.4f}" for n, v in lap["rms_rad"].items()
                            if roles[n] != JointRole.ARM)
        lines.append(f"  lap {i:<3}    {lap['task']}: arm RMS "
                     f"{math.degrees(lap['arm_rms_rad']):.3f}° (worst {worst} "
                     f"{math.degrees(arm[worst]):.3f}°), wheels {wheels} rad")
    mem, learn = s["rss_mb"], s["learning"]
    first = mem["after_first_minute"]
    lines.append(f"  memory      {mem['end']:.1f} MB resident at exit" + (
        f", {mem['end'] - first:+.1f} MB since the first minute" if first else ""))
    if learn:
        lines.append(f"  learning    {learn['rules']} rules, {learn['samples']} samples, "
                     f"{learn['rejected']} rejected updates, {learn['fallbacks']} fallbacks, "
                     f"{learn['paused']} cycles paused")
    if s["last_violation"]:
        lines.append(f"  safety      last violation: {s['last_violation']}")
    return "\n".join(lines)
