"""``python -m tests.vcan.cpu [--plant P] [--seconds S]``: where the vcan bench's CPU goes.

Starts the emulator and a daemon (the bench's configuration, telemetry off) on vcan0, waits
for HOLD, then prints as JSON each thread's share of one CPU over ``S`` seconds, read from
``/proc/<pid>/task/<tid>/stat``. The two processes run under ``--named MODULE ARGS``, which
gives every Python thread its ``threading`` name as its OS name (``prctl``), so that the
rows say which thread it is. Meant for the User-Mode-Linux guest, whose one CPU the bench
shares (``python -m tests.uml -- .venv/bin/python -m tests.vcan.cpu``); docs/can.md has the
figures.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import runpy
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

PR_SET_NAME = 15
"""prctl option: the calling thread's name (15 bytes)."""


def run_named(module: str, argv: list[str]) -> None:
    """Run ``module`` as ``__main__`` with ``argv``, every thread named after its
    ``threading`` name."""
    libc = ctypes.CDLL(None)
    start = threading.Thread._bootstrap_inner  # type: ignore[attr-defined]

    def named(self: threading.Thread) -> None:
        libc.prctl(PR_SET_NAME, self.name[:15].encode(), 0, 0, 0)
        start(self)

    threading.Thread._bootstrap_inner = named  # type: ignore[attr-defined]
    libc.prctl(PR_SET_NAME, b"main", 0, 0, 0)
    sys.argv = [module, *argv]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


def ticks(pids: dict[str, int]) -> dict[tuple[str, str], int]:
    """CPU ticks (user + system) per (process, thread name) of ``pids``."""
    out: dict[tuple[str, str], int] = {}
    for process, pid in pids.items():
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                stat = (task / "stat").read_text()
            except OSError:  # the thread ended
                continue
            name = stat[stat.index("(") + 1:stat.rindex(")")]
            fields = stat[stat.rindex(")") + 2:].split()
            key = (process, f"{name} ({task.name})")
            out[key] = out.get(key, 0) + int(fields[11]) + int(fields[12])
    return out


def measure(plant: str, seconds: float, logs: Path) -> dict[str, Any]:
    """Each thread's share of one CPU (%) over ``seconds`` with the bench in HOLD."""
    from tests.vcan.conftest import CHANNEL
    from tests.vcan.procs import BENCH, DaemonProcess, LineProcess

    named = [sys.executable, "-m", "tests.vcan.cpu", "--named"]
    emu = LineProcess([*named, "sim.emulator", "--channel", CHANNEL, "--config", str(BENCH),
                       "--plant", plant], logs / "cpu.emulator.log")
    cfg = logs / "cpu.yaml"
    cfg.write_text(f"base: {BENCH}\ntelemetry: {{enabled: false}}\n")
    try:
        emu.expect("ready", 120.0)
        daemon = DaemonProcess(cfg, logs / "cpu.daemon.log", argv0=[*named, "wmmd.cli"])
        try:
            daemon.expect("state IDLE -> HOLD", 300.0)
            pids = {"emulator": emu.proc.pid, "daemon": daemon.proc.pid}
            before, t0 = ticks(pids), time.monotonic()
            time.sleep(seconds)  # the measurement window itself
            after, dt = ticks(pids), time.monotonic() - t0
        finally:
            daemon.stop(30.0)
    finally:
        emu.stop(30.0)
    hz = os.sysconf("SC_CLK_TCK")
    share = {f"{p}: {t}": round((n - before.get((p, t), 0)) / hz / dt * 100.0, 1)
             for (p, t), n in after.items()}
    busy = {k: v for k, v in sorted(share.items(), key=lambda kv: -kv[1]) if v >= 0.5}
    return {"plant": plant, "seconds": round(dt, 1), "loadavg": os.getloadavg()[0],
            "total_percent": round(sum(share.values()), 1), "threads_percent": busy}


def main(argv: list[str]) -> int:
    """Parse the options; measure, or run a module with named threads."""
    if argv[:1] == ["--named"]:
        run_named(argv[1], argv[2:])
        return 0
    parser = argparse.ArgumentParser(prog="python -m tests.vcan.cpu", description=__doc__)
    parser.add_argument("--plant", default="ideal", choices=("ideal", "mujoco"))
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="wmmd-cpu-") as tmp:
        print(json.dumps(measure(args.plant, args.seconds, Path(tmp)), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
