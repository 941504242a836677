"""``wmmd bench loop``: the control loop in real time on the MuJoCo backend.

Runs the configured daemon (the autostart task looping, so the robot moves) for a number
of cycles on the wall clock and reports lateness and compute time. ``--busy-thread`` adds
a Python thread that spins beside the loop, to measure what the interpreter lock costs at
a given switch interval. ``--rules N`` starts a learning controller with N rules spread
over its input box and its cap set to N, the cost of a network that has grown to N.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from wmmd.app import Application, apply_interpreter_settings
from wmmd.build import build_app
from wmmd.control.tracking import CONTROLLERS, FnnEkf
from wmmd.fnn import Fnn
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


def bench_controller(cfg: WmmdConfig, controller: str | None,
                     rules: int | None) -> WmmdConfig:
    """``cfg`` with the controller kind ``controller`` (None: the configured one) and, for
    ``rules``, its rule cap set to that count; ValueError, naming ``--rules``, for a kind
    that does not learn or a cap the configuration cannot take."""
    if controller is not None:
        kind = dataclasses.replace(cfg.controller, kind=controller)  # type: ignore[arg-type]
        cfg = replace_config(cfg, controller=kind)
    if rules is None:
        return cfg
    if not issubclass(CONTROLLERS[cfg.controller.kind], FnnEkf):
        raise ValueError(f"--rules: needs a learning controller (fnn_ekf, fnn_ekf_paper, "
                         f"fnn_ekf_ff); the controller is {cfg.controller.kind}")
    try:
        fnn = dataclasses.replace(cfg.controller.fnn, max_rules=rules)
    except ValueError as exc:
        raise ValueError(f"--rules: {rules} as controller.fnn.max_rules: {exc}") from None
    return replace_config(cfg, controller=dataclasses.replace(cfg.controller, fnn=fnn))


def spread_rules(fnn: Fnn, n: int, seed: int = 0) -> None:
    """Add rules to ``fnn`` up to ``n``, centred at uniform random points of its input box
    (seeded: the same rules every run), zero weights, widths as growth sets them."""
    rng = np.random.default_rng(seed)
    while fnn.rules < n:
        fnn.add_rule(rng.uniform(fnn.input_low, fnn.input_high))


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
               record: Path | None = None, rules: int | None = None) -> dict[str, Any]:
    """Run ``cycles`` real-time cycles; return the timing summary as plain data.
    ``record``: the daemon records every cycle into this new MCAP file meanwhile.
    ``rules``: the learning controller starts with this many rules, its cap set to it
    (:func:`spread_rules`); ValueError as :func:`bench_controller`."""
    cfg = bench_controller(cfg, controller, rules)
    loop_opts = cfg.loop
    if period is not None:
        loop_opts = dataclasses.replace(loop_opts, period_s=period)
    if switch_interval is not None:
        loop_opts = dataclasses.replace(loop_opts, switch_interval_s=switch_interval)
    cfg = replace_config(cfg, loop=loop_opts)
    app = moving_app(cfg)
    daemon = app.daemon
    learner = daemon.controller if isinstance(daemon.controller, FnnEkf) else None
    if learner is not None and rules is not None:
        spread_rules(learner.fnn, rules)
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
        "rules": None if learner is None else learner.fnn.rules,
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
