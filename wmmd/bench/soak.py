"""``wmmd bench soak``: the learner over many simulated hours, resumable.

The configured task (the open-door task by default) runs lap after lap in lockstep, with a
rest in HOLD every few laps (nothing excited: where covariances of rules not visited wind
up); after every lap a record: the arm's RMS error, rules, the largest entry of each
covariance against its cap, rejected updates and fallbacks, the process's resident memory.
Lockstep runs at about ten times real time here, so a 12-hour soak takes more than an
hour: with ``--state DIR`` the soak saves its records and the learned state after every
lap (each file atomically: the records after the learned state, so the state is never
older than the records) and a later call with the same DIR continues where it stopped (a
fresh daemon at the start pose, the learned state loaded, the laps counted on; the
network's GF gating restarts: its last GF sample is not in the state file).
docs/fnn.md, "Soak".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

import numpy as np

from wmmd.app import Application
from wmmd.argtypes import hours, positive_int, time_point
from wmmd.build import build_app
from wmmd.control.base import Learning
from wmmd.fnn.persist import FnnStateError
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, replace_config
from wmmd.requests import StartTask
from wmmd.states import DaemonState
from wmmd.summary import rss_mb

logger = logging.getLogger(__name__)

PROGRESS_S = 30.0
"""Wall seconds between two progress lines on stderr."""
HOUR_S = 3600.0


class SoakError(Exception):
    """The soak cannot run or resume (the message says why)."""


@dataclasses.dataclass
class Soak:
    """Where a soak stands: its parameters and its records, one per lap."""

    config: str
    digest: str
    hold_every: int
    hold_s: float
    simulated_s: float = 0.0
    laps: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def save(self, directory: Path, app: Application) -> None:
        """Write the records and the learned state into ``directory`` (each atomically)."""
        ctrl = app.daemon.controller
        if isinstance(ctrl, Learning):
            ctrl.fnn.save(directory / "learner.wmmdfnn")
        fd, tmp = tempfile.mkstemp(prefix=".soak.", dir=directory)
        with os.fdopen(fd, "w") as f:
            json.dump(dataclasses.asdict(self), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, directory / "soak.json")


def _resumed(directory: Path, cfg: WmmdConfig, path: Path, hold_every: int,
             hold_s: float) -> Soak:
    """The soak saved in ``directory``, or a new one; SoakError for one of another
    configuration or rest pattern (it would not be the same soak)."""
    fresh = Soak(str(path), cfg.digest, hold_every, hold_s)
    file = directory / "soak.json"
    if not file.exists():
        return fresh
    try:
        soak = Soak(**json.loads(file.read_text()))
    except (ValueError, TypeError) as exc:
        raise SoakError(f"{file}: not a soak's records ({exc})") from exc
    mine = (fresh.digest, fresh.hold_every, fresh.hold_s)
    if (soak.digest, soak.hold_every, soak.hold_s) != mine:
        raise SoakError(f"{file}: a soak of another configuration or rest pattern "
                        f"(config digest {soak.digest}, hold every {soak.hold_every} laps "
                        f"for {soak.hold_s} s); use another --state directory")
    return soak


def _lap_record(app: Application, lap: int, rms: np.ndarray, t: float) -> dict[str, Any]:
    ctrl = app.daemon.controller
    arm = app.daemon.layout.arm
    rec: dict[str, Any] = {"lap": lap, "t_s": t, "arm_rms_deg": float(np.degrees(
        np.sqrt(np.mean(rms[arm] ** 2)))), "rss_mb": rss_mb()}
    if isinstance(ctrl, Learning):
        fnn = ctrl.fnn
        rec.update(rules=fnn.rules, rejected=fnn.counters["rejected"],
                   samples=fnn.counters["samples"], fallbacks=getattr(ctrl, "fallbacks", 0),
                   p_weight_max=float(np.max(np.diagonal(fnn.P_weight, axis1=-2, axis2=-1))),
                   p_premise_max=float(np.max(np.diagonal(fnn.P_premise, axis1=-2, axis2=-1))),
                   p_weight_cap=fnn.config.p_max_weight,
                   p_premise_cap=fnn.config.p_max_premise)
    return rec


def soak(cfg: WmmdConfig, path: Path, simulated_hours: float, *, hold_every: int, hold_s: float,
         state: Path | None, progress: IO[str] | None = None) -> dict[str, Any]:
    """Run (or continue) the soak to ``hours`` simulated hours; returns the report."""
    cfg = replace_config(cfg, autostart=False, telemetry=dataclasses.replace(
        cfg.telemetry, enabled=False), state=dataclasses.replace(cfg.state, enabled=False))
    directory = state or Path(tempfile.mkdtemp(prefix="wmmd-soak."))
    directory.mkdir(parents=True, exist_ok=True)
    record = _resumed(directory, cfg, path, hold_every, hold_s)
    app = build_app(cfg, lockstep=True)
    daemon = app.daemon
    learner = directory / "learner.wmmdfnn"
    if record.laps and isinstance(daemon.controller, Learning):
        try:
            daemon.controller.fnn.load(learner)  # a soak's laps go on with its network
        except FnnStateError as exc:
            daemon.close()
            raise SoakError(f"{learner}: {exc} (the soak's records are there, its "
                            "learned state not: it cannot continue)") from exc
    goal = simulated_hours * HOUR_S
    rest_until = [-1.0]
    shown = [time.monotonic()]
    base_t = record.simulated_s
    done_before = len(record.laps)

    def on_cycle() -> None:
        t = base_t + daemon.elapsed
        laps = app.tracking.laps
        if len(laps) > len(record.laps) - done_before:
            record.simulated_s = t
            record.laps.append(_lap_record(app, len(record.laps) + 1, laps[-1][1], t))
            record.save(directory, app)
            if len(record.laps) % hold_every == 0:
                rest_until[0] = daemon.elapsed + hold_s
        if t >= goal:
            daemon.request_shutdown()
        elif daemon.state is DaemonState.HOLD and daemon.elapsed >= rest_until[0]:
            daemon.submit(StartTask(cfg.task))
        if progress is not None and time.monotonic() - shown[0] >= PROGRESS_S:
            shown[0] = time.monotonic()
            last = record.laps[-1] if record.laps else {}
            progress.write(f"soak: {t / HOUR_S:.2f} of {simulated_hours:g} h simulated, lap "
                           f"{len(record.laps)}, {last.get('rules', '-')} rules, arm RMS "
                           f"{last.get('arm_rms_deg', float('nan')):.4f}°\n")
            progress.flush()

    app.cycle_hooks.append(on_cycle)
    started = time.perf_counter()
    try:
        daemon.start()
        if base_t < goal:
            app.run()
    finally:
        daemon.close()
    record.simulated_s = max(record.simulated_s, base_t + daemon.elapsed)
    record.save(directory, app)
    return _report(record, directory, time.perf_counter() - started)


def _report(record: Soak, directory: Path, wall_s: float) -> dict[str, Any]:
    """The records and, where there are laps, the first and last hour compared."""
    out: dict[str, Any] = {"config": record.config, "state": str(directory),
                           "simulated_hours": record.simulated_s / HOUR_S,
                           "wall_s_this_call": wall_s, "hold_every": record.hold_every,
                           "hold_s": record.hold_s, "laps": record.laps}
    if record.laps:
        def hour(first: bool) -> list[dict[str, Any]]:
            t_end = record.laps[-1]["t_s"]
            return [r for r in record.laps
                    if (r["t_s"] <= HOUR_S if first else r["t_s"] >= t_end - HOUR_S)]

        first, last = hour(True), hour(False)
        out["first_hour_arm_rms_deg"] = float(np.mean([r["arm_rms_deg"] for r in first]))
        out["last_hour_arm_rms_deg"] = float(np.mean([r["arm_rms_deg"] for r in last]))
        out["rss_mb_first_last"] = [record.laps[0]["rss_mb"], record.laps[-1]["rss_mb"]]
        for key in ("p_weight_max", "p_premise_max", "rules", "rejected"):
            if key in record.laps[-1]:
                out[f"{key}_peak"] = max(r[key] for r in record.laps)
    return out


def run(args: argparse.Namespace) -> int:
    """The bench's command: the report as JSON on stdout, progress on stderr."""
    from wmmd.cli import config_or_exit

    cfg, path = config_or_exit(args.config)
    try:
        report = soak(cfg, path, args.simulated_hours, hold_every=args.hold_every,
                      hold_s=args.hold_s, state=Path(args.state) if args.state else None,
                      progress=None if args.json and not sys.stderr.isatty() else sys.stderr)
    except SoakError as exc:
        print(f"wmmd bench soak: {exc}", file=sys.stderr)
        return 2
    if not args.laps_in_output:
        report["laps"] = report["laps"][-3:]
    print(json.dumps(report) if args.json else json.dumps(report, indent=1))
    return 0


def add_parser(bench: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``soak`` on the ``bench`` sub-parsers."""
    p = bench.add_parser("soak", help="the learner over many simulated hours in lockstep, "
                                      "resumable (--state DIR)")
    p.add_argument("--config", help=f"configuration (default {DEFAULT_CONFIG})")
    p.add_argument("--simulated-hours", type=hours, required=True,
                   help="run until this much simulated time, in all calls with one --state")
    p.add_argument("--hold-every", type=positive_int, default=10,
                   help="rest in HOLD after every N laps (default 10)")
    p.add_argument("--hold-s", type=time_point, default=600.0,
                   help="simulated seconds of each rest (default 600)")
    p.add_argument("--state", metavar="DIR",
                   help="save records and learned state here after every lap; continue a "
                        "soak saved here (default: a new temporary directory)")
    p.add_argument("--laps-in-output", action="store_true",
                   help="print every lap's record (default: the last three)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
