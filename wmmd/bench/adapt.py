"""``wmmd bench adapt``: the simulated truth changes between laps; who adapts.

Each controller runs the configured task lap after lap in lockstep on the MuJoCo backend
(as ``wmmd bench tracking`` does), and at the start of given laps, in HOLD before the task
starts, the simulated truth changes (:meth:`MujocoDriver.change_truth`): a payload picked up
at the flange, the joints' dry friction scaled, a disturbance torque switched on. No
controller is told: ``computed_torque`` keeps the oracle built from the configured truth.
Per lap the arm joints' RMS error over the task proper; after the payload, how many laps a
controller takes to come back to ``RECOVERY_RATIO`` × its RMS of the lap before.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import FloatArray
from drivers.mujoco import MujocoDriver
from drivers.mujoco_options import Disturbance
from wmmd.app import Application
from wmmd.argtypes import positive_int
from wmmd.bench.progress import progress
from wmmd.bench.tracking import CONTROLLERS as KINDS
from wmmd.bench.tracking import Lap, LapRecorder, lockstep_app, run_laps
from wmmd.control.base import learning_stats
from wmmd.options import WmmdConfig
from wmmd.records import CycleRecord

logger = logging.getLogger(__name__)

CONTROLLERS = ("fnn_ekf", "fnn_ekf_ff", "pd_gravity", "computed_torque")
"""The default controllers of the bench."""
RECOVERY_RATIO = 1.2
"""After the payload, a lap within this multiple of the lap before's arm RMS has recovered."""
RECOVERY_LAPS = 2
"""The target: ``fnn_ekf`` recovered within this many laps with the payload."""
MAX_LAP_S = 600.0
"""Simulated seconds a lap may take before the bench gives up."""
UNITS = {"payload": "kg picked up at the flange",
         "friction": "× the configured dry friction of every joint",
         "disturbance": "N·m amplitude of a sine torque"}


@dataclasses.dataclass(frozen=True, slots=True)
class Event:
    """A change of the simulated truth at the start of lap ``lap`` (1-based), in HOLD
    before the task starts; ``value`` in the unit of its kind (``UNITS``)."""

    lap: int
    kind: str
    value: float
    joint: str = ""
    """disturbance: the joint it acts on"""
    omega: float = 0.0
    """disturbance: its angular frequency (rad/s)"""

    def label(self) -> str:
        """A short legend for the plots."""
        if self.kind == "payload":
            return f"+{self.value:g} kg payload"
        if self.kind == "friction":
            return f"friction ×{self.value:g}"
        return f"{self.value:g} N·m disturbance on {self.joint}"

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"lap": self.lap, "kind": self.kind, "value": self.value,
                               "unit": UNITS[self.kind]}
        if self.kind == "disturbance":
            out.update(joint=self.joint, omega_rad_s=self.omega)
        return out


FIELDS = {"payload": 3, "friction": 3, "disturbance": 5}
"""Fields of each kind of event on the command line, the lap and the kind included."""
DEFAULT_EVENTS = (Event(3, "payload", 2.0), Event(5, "friction", 2.0))
DEFAULT_LAPS = 7
QUICK_EVENTS = (Event(2, "payload", 2.0),)
QUICK_LAPS = 3


def parse_events(text: str) -> tuple[Event, ...]:
    """``LAP:payload:KG``, ``LAP:friction:SCALE``, ``LAP:disturbance:JOINT:AMP:OMEGA``,
    comma-separated; argparse.ArgumentTypeError on anything else."""
    events = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        parts = item.split(":")
        try:
            lap, kind = int(parts[0]), parts[1]
            if len(parts) != FIELDS.get(kind):
                raise ValueError(kind)
            if kind == "disturbance":
                event = Event(lap, kind, float(parts[3]), parts[2], float(parts[4]))
            else:
                event = Event(lap, kind, float(parts[2]))
        except (ValueError, IndexError) as exc:
            raise argparse.ArgumentTypeError(
                f"event {item!r}: expected LAP:payload:KG, LAP:friction:SCALE or "
                "LAP:disturbance:JOINT:AMP:OMEGA") from exc
        if lap < 1 or not 0.0 <= event.value < math.inf or not math.isfinite(event.omega):
            raise argparse.ArgumentTypeError(f"event {item!r}: lap ≥ 1, finite values ≥ 0")
        events.append(event)
    return tuple(sorted(events, key=lambda e: e.lap))


class Truth:
    """The simulated truth as the events so far have left it, kept on the driver."""

    def __init__(self, driver: MujocoDriver) -> None:
        p = driver.options.perturbations
        self.driver = driver
        self.payload_mass = p.payload_mass
        self.disturbance = dict(p.disturbance)

    def apply(self, event: Event) -> None:
        """Change the driver's truth by ``event`` (from the next read on)."""
        if event.kind == "payload":
            self.payload_mass += event.value
            self.driver.change_truth(payload_mass=self.payload_mass)
        elif event.kind == "friction":
            self.driver.change_truth(friction_scale=event.value)
        else:
            self.disturbance[event.joint] = Disturbance(event.value, event.omega)
            self.driver.change_truth(disturbance=self.disturbance)
        logger.info("lap %d: %s", event.lap, event.label())


@dataclasses.dataclass
class ErrorTrace:
    """A record sink keeping every cycle's arm tracking error (rad) and time (s)."""

    arm: slice
    t: list[float] = dataclasses.field(default_factory=list)
    err: list[FloatArray] = dataclasses.field(default_factory=list)

    def __call__(self, rec: CycleRecord) -> None:
        self.t.append(rec.t)
        self.err.append(rec.q_ref[self.arm] - rec.q[self.arm])


def run_schedule(app: Application, recorder: LapRecorder, arm: slice, task: str, laps: int,
                 events: Sequence[Event],
                 on_lap: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Run ``task`` ``laps`` times from HOLD (the daemon started), each lap's events applied
    before it starts, between two cycles on this (the lockstep control) thread. Per lap:
    the metrics of :func:`wmmd.bench.tracking.lap_metrics`, its ``Lap`` (``last``) and the
    simulated time (s) of its changes (``changed_at``, None without). ``on_lap(lap)``
    after each."""
    driver = app.daemon.driver
    if not isinstance(driver, MujocoDriver):
        raise RuntimeError("wmmd bench adapt needs the MuJoCo backend")
    truth = Truth(driver)
    out = []
    for lap in range(1, laps + 1):
        changes = [e for e in events if e.lap == lap]
        for event in changes:
            truth.apply(event)
        changed_at = float(driver.data.time) if changes else None
        [metrics] = run_laps(app, task, 1, recorder, arm, MAX_LAP_S)
        out.append({**metrics, "changed_at": changed_at})
        if on_lap is not None:
            on_lap(lap)
    return out


def adapt_controller(cfg: WmmdConfig, kind: str, laps: int, task: str,
                     events: Sequence[Event],
                     on_lap: Callable[[int], None] | None = None) -> dict[str, Any]:
    """All laps of one controller under the schedule: per-lap arm RMS and peak (°), rules,
    fallbacks; the error trace and the change times under ``_trace``, ``_changed_at``."""
    app, recorder, arm = lockstep_app(cfg, kind)
    trace = ErrorTrace(arm)
    app.record_sinks.append(trace)
    daemon = app.daemon
    try:
        daemon.start()
        per_lap = run_schedule(app, recorder, arm, task, laps, events, on_lap)
    finally:
        daemon.close()
    stats = learning_stats(daemon.controller)
    return {
        "arm_joint_rms_deg": [float(np.degrees(m["arm_joint_rms_rad"])) for m in per_lap],
        "arm_joint_max_deg": [float(np.degrees(m["arm_joint_max_rad"])) for m in per_lap],
        "rules": int(stats.get("rules", 0)),
        "fallbacks": int(stats.get("fallbacks", 0)),
        "_trace": trace,
        "_laps": [m["last"] for m in per_lap],
        "_changed_at": {i + 1: m["changed_at"] for i, m in enumerate(per_lap)
                        if m["changed_at"] is not None},
    }


def payload_event(events: Sequence[Event]) -> Event | None:
    """The first payload event after the first lap (one with a lap before to compare)."""
    return next((e for e in events if e.kind == "payload" and e.lap > 1), None)


def recovery(rms: Sequence[float], events: Sequence[Event], laps: int) -> dict[str, Any] | None:
    """After the payload event: each lap's arm RMS against the lap before the event's, up
    to the next event; ``laps_to_recover``: the count of laps with the payload up to the
    first within ``RECOVERY_RATIO`` (1: the first lap with it already is), None if none."""
    event = payload_event(events)
    if event is None:
        return None
    end = min([e.lap for e in events if e.lap > event.lap] + [laps + 1])
    pre = rms[event.lap - 2]
    ratios = [r / pre for r in rms[event.lap - 1:end - 1]]
    within = next((i + 1 for i, r in enumerate(ratios) if r <= RECOVERY_RATIO), None)
    return {"pre_rms_deg": pre, "ratios": ratios, "laps_to_recover": within}


def recovery_report(results: dict[str, Any], events: Sequence[Event],
                    laps: int) -> dict[str, Any] | None:
    """The recovery figure of every controller, and whether the target holds: ``fnn_ekf``
    back within ``RECOVERY_LAPS`` laps while ``pd_gravity`` never is (None unless both ran
    and a payload event has a lap before it)."""
    event = payload_event(events)
    if event is None:
        return None
    per = {k: recovery(r["arm_joint_rms_deg"], events, laps) for k, r in results.items()}
    fnn, pd = per.get("fnn_ekf"), per.get("pd_gravity")
    met = None
    if fnn is not None and pd is not None:
        n = fnn["laps_to_recover"]
        met = n is not None and n <= RECOVERY_LAPS and pd["laps_to_recover"] is None
    return {"event": event.as_json(), "ratio": RECOVERY_RATIO, "within_laps": RECOVERY_LAPS,
            "controllers": per, "target_met": met}


# -- plots ---------------------------------------------------------------------------

def plot_laps(results: dict[str, Any], events: Sequence[Event], out: Path) -> Path:
    """Arm RMS per lap per controller, the changes marked between the laps."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    for kind, r in results.items():
        rms = r["arm_joint_rms_deg"]
        ax.plot(range(1, len(rms) + 1), rms, "o-", label=kind)
    for e in events:
        ax.axvline(e.lap - 0.5, color="crimson", ls="--", lw=1)
        ax.annotate(e.label(), (e.lap - 0.5, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -3), textcoords="offset points", ha="left", va="top",
                    color="crimson", fontsize=9)
    ax.set(xlabel="lap", ylabel="arm joint RMS error (°)", ylim=(0, None),
           title="arm tracking per lap, the simulated truth changed at the dashed lines")
    ax.set_xticks(range(1, max(len(r["arm_joint_rms_deg"]) for r in results.values()) + 1))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path = out / "adapt_laps.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_change(results: dict[str, Any], event: Event, out: Path) -> Path:
    """Fig. 15-16 style: the arm's tracking error over time around the payload change,
    from the start of the lap before to the end of the lap after, one row per
    controller; the instantaneous RMS over the arm joints."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 1, figsize=(9, 1.9 * len(results) + 0.8),
                             sharex=True, sharey=True, squeeze=False)
    for ax, (kind, r) in zip(axes[:, 0], results.items(), strict=True):
        t_change = r["_changed_at"][event.lap]
        laps: list[Lap] = r["_laps"]
        lo = laps[event.lap - 2].t[0] - 1.0
        hi = laps[min(event.lap, len(laps) - 1)].t[-1] + 1.0
        t, err = np.array(r["_trace"].t), np.array(r["_trace"].err)
        keep = (t >= lo) & (t <= hi)
        inst = np.degrees(np.sqrt(np.mean(err[keep] ** 2, axis=1)))
        ax.plot(t[keep] - t_change, inst, lw=0.8)
        first = event.lap - 2
        for i, lap in enumerate(laps[first:event.lap + 1], start=first):
            start, end = lap.t[0] - t_change, lap.t[-1] - t_change
            ax.axvspan(start, end, color="0.9", zorder=0)
            ax.hlines(r["arm_joint_rms_deg"][i], start, end, colors="k", linestyles=":",
                      label="the lap's RMS" if i == first else None)
        ax.axvline(0.0, color="crimson", ls="--", lw=1)
        ax.set_ylabel("error (°)")
        ax.set_title(kind, loc="left", fontsize=10)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[0, 0].annotate(event.label(), (0.0, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(3, -3), textcoords="offset points", va="top",
                        color="crimson", fontsize=9)
    axes[-1, 0].set_xlabel(f"t − t(lap {event.lap} starts) (s); grey: the task proper of "
                           "each lap, the rest its approach and the rest in HOLD")
    fig.suptitle("arm tracking error (RMS over the 6 joints) around the payload change")
    fig.tight_layout()
    path = out / "adapt_payload_error.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_plots(results: dict[str, Any], events: Sequence[Event], out: Path) -> list[Path]:
    """Every PNG of the bench into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    out.mkdir(parents=True, exist_ok=True)
    written = [plot_laps(results, events, out)]
    event = payload_event(events)
    if event is not None:
        written.append(plot_change(results, event, out))
    return written


# -- command line --------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    """Entry point of ``wmmd bench adapt``."""
    from wmmd.cli import config_or_exit

    cfg, _ = config_or_exit(args.config)
    if cfg.backend != "mujoco":
        print("wmmd bench adapt: needs the MuJoCo backend", file=sys.stderr)
        return 2
    task = "open_door_quick" if args.quick else cfg.task
    laps = args.laps or (QUICK_LAPS if args.quick else DEFAULT_LAPS)
    events = args.events if args.events is not None else (
        QUICK_EVENTS if args.quick else DEFAULT_EVENTS)
    kinds = args.controllers.split(",") if args.controllers else list(CONTROLLERS)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        print(f"wmmd bench adapt: unknown controller(s) {unknown}", file=sys.stderr)
        return 2
    names = {j.name for j in cfg.robot.joints}
    strays = [e for e in events if e.kind == "disturbance" and e.joint not in names]
    if strays:
        print(f"wmmd bench adapt: --events: no joint {strays[0].joint!r} (joints: "
              f"{', '.join(sorted(names))})", file=sys.stderr)
        return 2
    late = [e for e in events if e.lap > laps]
    if late:
        print(f"wmmd bench adapt: left out, after lap {laps}: "
              f"{', '.join(f'lap {e.lap} {e.label()}' for e in late)}", file=sys.stderr)
    events = tuple(e for e in events if e.lap <= laps)
    t0 = time.monotonic()
    results = _run_all(cfg, kinds, laps, task, events, t0)
    if args.plots:
        write_plots(results, events, Path(args.plots))
    for r in results.values():
        for key in [k for k in r if k.startswith("_")]:
            del r[key]
    report = {"task": task, "laps": laps, "period_s": cfg.loop.period_s,
              "wall_s": round(time.monotonic() - t0, 1),
              "events": [e.as_json() for e in events], "controllers": results,
              "recovery": recovery_report(results, events, laps)}
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    return 0


def _run_all(cfg: WmmdConfig, kinds: Sequence[str], laps: int, task: str,
             events: Sequence[Event], t0: float) -> dict[str, Any]:
    """Every controller's laps, one after the other, a progress bar on a terminal."""
    done = 0
    results: dict[str, Any] = {}
    for kind in kinds:
        def tick(lap: int, kind: str = kind) -> None:
            nonlocal done
            done += 1
            progress(done, laps * len(kinds), f"{kind} {lap}", t0)

        results[kind] = adapt_controller(cfg, kind, laps, task, events, on_lap=tick)
    return results


def _print_table(report: dict[str, Any]) -> None:
    laps = report["laps"]
    print(f"task {report['task']}, {laps} laps; arm joint RMS per lap (°):")
    for e in report["events"]:
        on = f" on {e['joint']}, {e['omega_rad_s']:g} rad/s" if "joint" in e else ""
        print(f"  before lap {e['lap']}: {e['kind']} {e['value']:g} ({e['unit']}){on}")
    print(f"  {'controller':<16}" + "".join(f"{i:>7}" for i in range(1, laps + 1)))
    for kind, r in report["controllers"].items():
        print(f"  {kind:<16}" + "".join(f"{x:7.3f}" for x in r["arm_joint_rms_deg"]))
    rec = report["recovery"]
    if rec is None:
        return
    print(f"after the payload (lap {rec['event']['lap']}), RMS / the lap before's:")
    for kind, c in rec["controllers"].items():
        ratios = " ".join(f"{x:.2f}" for x in c["ratios"])
        print(f"  {kind:<16} {ratios}   laps to ≤ {rec['ratio']}×: {c['laps_to_recover']}")
    if rec["target_met"] is not None:
        print(f"target (fnn_ekf within {rec['within_laps']} laps, pd_gravity not): "
              f"{'met' if rec['target_met'] else 'NOT met'}")


def add_parser(bench: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``adapt`` on the ``bench`` sub-parsers."""
    p = bench.add_parser("adapt", help="the simulated truth changes between laps: who adapts")
    p.add_argument("--config", help="configuration (default config/wmmd.yaml)")
    p.add_argument("--laps", type=positive_int,
                   help=f"laps per controller (default {DEFAULT_LAPS}, --quick {QUICK_LAPS})")
    p.add_argument("--events", type=parse_events,
                   help="LAP:payload:KG, LAP:friction:SCALE, LAP:disturbance:JOINT:AMP:OMEGA, "
                        "comma-separated (default 3:payload:2,5:friction:2; --quick "
                        "2:payload:2)")
    p.add_argument("--controllers", help=f"comma-separated (default {','.join(CONTROLLERS)})")
    p.add_argument("--quick", action="store_true",
                   help="the short task, 3 laps, the payload at lap 2 (tests)")
    p.add_argument("--plots", metavar="DIR", help="write the per-lap and the error-trace PNGs")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
