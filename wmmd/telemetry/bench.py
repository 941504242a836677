"""``wmmd bench telemetry``: the loop at 20 ms real time publishing to a subscriber in
another process, in five phases of one run:

* ``baseline``      no subscriber;
* ``normal``        a subscriber receiving: sequence gaps, delivery latency p50/p99/max;
* ``frozen``        the only subscriber stopped with SIGSTOP;
* ``disconnected``  the only subscriber killed (SIGKILL) at the start of the phase;
* ``dead_connect``  the session reopened with a ``connect`` endpoint that accepts TCP but
                    never answers, and a subscriber receiving.

Each phase gets fresh loop statistics (lateness and compute p50/p99/max, overruns).
Latency is the subscriber's receive time minus the sample's ``wall`` (the control
thread's hand-over), both on this host's clock.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from wmmd.signals import TOOL_FORCE_EXIT_AFTER, stop_signals

logger = logging.getLogger(__name__)


# -- the subscriber process -----------------------------------------------------------
def run_subscriber(args: argparse.Namespace) -> int:
    """Subscribe to ``wmm/<robot>/state``; at SIGTERM print gaps and latency as JSON."""
    import numpy as np

    from wmmd.telemetry import keys
    from wmmd.telemetry.session import close, undeclare
    from wmmd.telemetry.tools import client

    stop = stop_signals(force_exit_after=TOOL_FORCE_EXIT_AFTER)
    seqs: list[int] = []
    lat: list[float] = []
    ready = Path(args.ready)

    def on_sample(sample: Any) -> None:
        now = time.time()
        body = json.loads(sample.payload.to_bytes())
        seqs.append(body["seq"])
        lat.append(now - body["wall"])
        if len(seqs) == 1:
            ready.write_text("ready\n")

    session = client(args.connect)
    sub = session.declare_subscriber(keys.key(args.robot, keys.STATE), on_sample)
    stop.wait()
    undeclare(sub)
    close(session)
    s = np.array(seqs, dtype=np.int64)
    gaps = np.diff(s) if s.size > 1 else np.zeros(0, dtype=np.int64)
    ms = np.array(lat) * 1e3
    out = {
        "samples": int(s.size),
        "first_seq": int(s[0]) if s.size else None, "last_seq": int(s[-1]) if s.size else None,
        "gaps": int(np.count_nonzero(gaps != 1)),
        "lost": int(np.sum(gaps[gaps > 1] - 1)) if gaps.size else 0,
        "latency_ms": ({"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                        "max": float(ms.max())} if ms.size else None),
    }
    print(json.dumps(out), flush=True)
    return 0


class _Subscriber:
    def __init__(self, connect: str, robot: str, workdir: Path, name: str) -> None:
        self.ready = workdir / f"{name}.ready"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "wmmd.telemetry.bench", "--subscriber", "--connect",
             connect, "--robot", robot, "--ready", str(self.ready)],
            stdout=subprocess.PIPE, text=True)

    def wait_receiving(self, timeout: float = 20.0) -> None:
        from wmmd.telemetry.tools import wait_until

        if not wait_until(self.ready.exists, timeout, poll=0.05):
            raise TimeoutError("subscriber received nothing")

    def finish(self) -> dict[str, Any]:
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=30)
        return dict(json.loads(out.strip().splitlines()[-1]))

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(10)


def _phase_stats(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: summary[k] for k in ("cycles", "overruns", "missed_cycles", "lateness_us",
                                    "compute_us")}


def bench_telemetry(config: Path, *, phase_s: float, normal_s: float,
                    workdir: Path) -> dict[str, Any]:
    """Run the five phases; return their figures as plain data."""
    import zenoh

    from wmmd.bench.loop import moving_app
    from wmmd.loop import LoopStats
    from wmmd.options import load_config
    from wmmd.telemetry.service import TelemetryService
    from wmmd.telemetry.tools import free_port

    cfg = load_config(config)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tele = dataclasses.replace(cfg.telemetry, enabled=True, listen=(endpoint,), connect=(),
                               robot="bench")
    cfg = dataclasses.replace(cfg, telemetry=tele)
    app = moving_app(cfg)
    daemon = app.daemon
    service = TelemetryService(app, tele, config_source=str(config), config_digest=cfg.digest)
    daemon.start()
    runner = threading.Thread(target=app.run, name="wmmd-loop")
    runner.start()
    phases: dict[str, Any] = {}

    def measure(name: str, seconds: float) -> dict[str, Any]:
        app.loop.stats = LoopStats(cfg.loop.stats_window)
        time.sleep(seconds)  # the phase itself: the loop runs meanwhile
        phases[name] = {"seconds": seconds,
                        "loop": _phase_stats(app.loop.stats.summary())}
        return dict(phases[name])

    blackhole = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        time.sleep(2.0)  # warm-up: imports, first allocations, the task under way
        measure("baseline", phase_s)
        sub = _Subscriber(endpoint, "bench", workdir, "normal")
        sub.wait_receiving()
        measure("normal", normal_s)
        phases["normal"]["subscriber"] = sub.finish()
        sub = _Subscriber(endpoint, "bench", workdir, "frozen")
        sub.wait_receiving()
        os.kill(sub.proc.pid, signal.SIGSTOP)
        measure("frozen", phase_s)
        os.kill(sub.proc.pid, signal.SIGCONT)
        sub.kill()
        sub = _Subscriber(endpoint, "bench", workdir, "disconnected")
        sub.wait_receiving()
        sub.kill()
        measure("disconnected", phase_s)
        # the session again, now with a connect endpoint that never answers
        blackhole.bind(("127.0.0.1", 0))
        blackhole.listen(0)
        dead = f"tcp/127.0.0.1:{blackhole.getsockname()[1]}"
        service.close()
        tele2 = dataclasses.replace(tele, connect=(dead,))
        t0 = time.monotonic()
        service = TelemetryService(app, tele2, config_source=str(config), config_digest=cfg.digest)
        reopen_s = time.monotonic() - t0
        sub = _Subscriber(endpoint, "bench", workdir, "dead_connect")
        sub.wait_receiving()
        measure("dead_connect", phase_s)
        phases["dead_connect"]["subscriber"] = sub.finish()
        phases["dead_connect"]["session_open_s"] = reopen_s
        phases["dead_connect"]["connect"] = dead
        counters = service.publisher.counters()
    finally:
        daemon.request_shutdown()
        runner.join(30)
        daemon.close()
        service.close()
        blackhole.close()
    return {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "zenoh": zenoh.__version__ if hasattr(zenoh, "__version__") else "?",
                    "node": platform.node()},
        "period_s": cfg.loop.period_s,
        "phases": phases,
        "telemetry_last_session": counters,
    }


def run_bench(args: argparse.Namespace) -> int:
    """``wmmd bench telemetry``."""
    import tempfile

    from wmmd.telemetry.tools import COMMANDS_CONFIG

    with tempfile.TemporaryDirectory() as tmp:
        result = bench_telemetry(Path(args.config) if args.config else COMMANDS_CONFIG,
                                 phase_s=args.phase, normal_s=args.normal,
                                 workdir=Path(tmp))
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def add_parser(bench_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``telemetry`` on the ``wmmd bench`` sub-parser."""
    p = bench_subparsers.add_parser(
        "telemetry", help="loop timing with a subscriber normal / frozen / gone / dead "
                          "connect endpoint; sequence gaps and delivery latency (JSON)")
    p.add_argument("--config", help="configuration (default config/wmmd-commands.yaml; its "
                   "endpoints are replaced by a free loopback port)")
    p.add_argument("--phase", type=float, default=20.0, help="seconds per phase (s)")
    p.add_argument("--normal", type=float, default=60.0,
                   help="seconds of the normal-subscriber phase (s)")
    p.add_argument("--json", action="store_true", help="one line of JSON")
    p.set_defaults(func=run_bench)


def _main() -> int:
    p = argparse.ArgumentParser(prog="python -m wmmd.telemetry.bench")
    p.add_argument("--subscriber", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--robot", default="bench")
    p.add_argument("--ready", default=os.devnull)
    args = p.parse_args()
    if args.subscriber:
        return run_subscriber(args)
    p.error("run it as `wmmd bench telemetry` (or python -m wmmd.telemetry.cli bench "
            "telemetry)")
    return 2


if __name__ == "__main__":
    sys.exit(_main())
