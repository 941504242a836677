"""``wmmd bench loop``: the control loop in real time on the MuJoCo backend.

Runs the configured daemon (the autostart task looping, so the robot moves) for a number
of cycles on the wall clock and reports lateness and compute time. ``--busy-thread`` adds
a Python thread that spins beside the loop, to measure what the interpreter lock costs at
a given switch interval.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from pathlib import Path
from typing import Any

from wmmd.app import Application, apply_interpreter_settings
from wmmd.build import build_app
from wmmd.options import WmmdConfig, replace_config
from wmmd.recording.writer import attach
from wmmd.requests import StartTask
from wmmd.states import DaemonState


def _spin(stop: threading.Event) -> None:
    """Pure-Python busy work that holds the interpreter lock whenever it can."""
    x = 0
    while not stop.is_set():
        for i in range(1000):
            x += i * i
    del x


def moving_app(cfg: WmmdConfig) -> Application:
    """A real-time application of ``cfg`` whose daemon starts the configured task again
    whenever it holds (the robot keeps moving for the whole benchmark), with the
    interpreter settings applied; the daemon not yet started."""
    app = build_app(cfg, lockstep=False)
    daemon = app.daemon
    apply_interpreter_settings(cfg.loop)

    def keep_moving() -> None:
        if daemon.state is DaemonState.HOLD and not app.loop.stopping:
            daemon.submit(StartTask(cfg.task))

    app.cycle_hooks.append(keep_moving)
    return app


def bench_loop(cfg: WmmdConfig, *, period: float | None, cycles: int,
               switch_interval: float | None, busy_thread: bool,
               manage_gc: bool = True, controller: str | None = None,
               record: Path | None = None) -> dict[str, Any]:
    """Run ``cycles`` real-time cycles; return the timing summary as plain data.
    ``record``: the daemon records every cycle into this new MCAP file meanwhile."""
    if controller is not None:
        kind = dataclasses.replace(cfg.controller, kind=controller)  # type: ignore[arg-type]
        cfg = replace_config(cfg, controller=kind)
    loop_opts = cfg.loop
    if period is not None:
        loop_opts = dataclasses.replace(loop_opts, period_s=period)
    if switch_interval is not None:
        loop_opts = dataclasses.replace(loop_opts, switch_interval_s=switch_interval)
    cfg = replace_config(cfg, loop=loop_opts)
    app = moving_app(cfg)
    daemon = app.daemon
    app.loop.manage_gc = manage_gc
    recording = None if record is None else attach(app, cfg, record)
    stop = threading.Event()
    spinner = threading.Thread(target=_spin, args=(stop,), daemon=True) if busy_thread else None
    try:
        daemon.start()
        if spinner is not None:
            spinner.start()
        stats = app.run(max_cycles=cycles)
    finally:
        stop.set()
        daemon.close()
        if recording is not None:
            recording.close()
    s = stats.summary()
    return {
        "period_s": cfg.loop.period_s,
        "controller": cfg.controller.kind,
        "cycles": s["cycles"],
        "overruns": s["overruns"],
        "missed_cycles": s["missed_cycles"],
        "lateness_us": s["lateness_us"],
        "compute_us": s["compute_us"],
        "read_us": s["read_us"],
        "update_us": s["update_us"],
        "write_us": s["write_us"],
        "switch_interval_s": sys.getswitchinterval(),
        "busy_thread": busy_thread,
        "gc_managed": manage_gc,
        "recording": None if recording is None else recording.status(),
    }
