"""``wmmd bench realtime``: the control loop in real time with and without the real-time
settings and with and without checkpointing, interleaved in one run.

Each round runs every variant for ``--cycles`` real-time cycles of the configured daemon on
the MuJoCo backend (the autostart task looping, as ``wmmd bench loop``), in turn, so that a
noisy, shared machine disturbs every variant alike; the settings are undone after each
variant (SCHED_OTHER, munlockall, all CPUs). Checkpointing saves a state of ``--state-mb``
every ``--checkpoint-period`` s through :class:`wmmd.statestore.Checkpointer` into a
temporary directory: the control thread only hands over copies.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import dataclasses
import json
import os
import statistics
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from wmmd.bench.loop import moving_app
from wmmd.fnn.network import Array
from wmmd.options import WmmdConfig
from wmmd.realtime import RealtimeOptions, apply
from wmmd.statestore import Checkpointer, StateStore

VARIANTS = ("plain", "realtime", "plain+checkpoint", "realtime+checkpoint")


class _Blob:
    """A stand-in learned state of a given size (MB of float64)."""

    def __init__(self, mb: float) -> None:
        n = max(1, round(mb * 1e6 / 8))
        self.arrays = {"weights": np.random.default_rng(0).standard_normal(n)}

    def export_state(self) -> tuple[dict[str, Any], dict[str, Array]]:
        return {"bench": True}, {k: v.copy() for k, v in self.arrays.items()}

    def import_state(self, header: Any, arrays: Any) -> None:
        del header, arrays


def _undo() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, range(os.cpu_count() or 1))
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    libc.munlockall()


def run_variant(cfg: WmmdConfig, variant: str, cycles: int, rt: RealtimeOptions,
                checkpoint_period: float, state_mb: float) -> dict[str, Any]:
    """One variant: ``cycles`` real-time cycles; the loop's timing summary."""
    app = moving_app(cfg)
    daemon = app.daemon
    checkpointer = None
    with tempfile.TemporaryDirectory(prefix="wmmd-bench-state-") as tmp:
        if "checkpoint" in variant:
            store = StateStore(Path(tmp))
            store.open()
            checkpointer = Checkpointer(store, _Blob(state_mb), checkpoint_period)
            app.cycle_hooks.append(checkpointer.cycle_hook)
        lines: list[str] = []
        try:
            daemon.start()
            if variant.startswith("realtime"):
                lines = apply(rt)
            stats = app.run(max_cycles=cycles)
        finally:
            _undo()
            daemon.close()
            if checkpointer is not None:
                checkpointer.close(final=False)
    s = stats.summary()
    return {"variant": variant, "cycles": s["cycles"], "overruns": s["overruns"],
            "lateness_us": s["lateness_us"], "compute_us": s["compute_us"],
            "applied": lines,
            "checkpoints": checkpointer.written if checkpointer is not None else 0}


def bench_realtime(cfg: WmmdConfig, *, cycles: int, rounds: int, variants: tuple[str, ...],
                   rt: RealtimeOptions, checkpoint_period: float, state_mb: float
                   ) -> dict[str, Any]:
    """Every variant ``rounds`` times, interleaved; per-variant medians over the rounds."""
    cfg = dataclasses.replace(cfg, autostart=True)
    runs = [run_variant(cfg, v, cycles, rt, checkpoint_period, state_mb)
            for _ in range(rounds) for v in variants]
    summary: dict[str, Any] = {}
    for v in variants:
        mine = [r for r in runs if r["variant"] == v]
        summary[v] = {
            "lateness_p50_us": statistics.median(r["lateness_us"]["p50"] for r in mine),
            "lateness_p99_us": statistics.median(r["lateness_us"]["p99"] for r in mine),
            "lateness_max_us": max(r["lateness_us"]["max"] for r in mine),
            "compute_p99_us": statistics.median(r["compute_us"]["p99"] for r in mine),
            "overruns": sum(r["overruns"] for r in mine),
            "cycles": sum(r["cycles"] for r in mine),
            "checkpoints": sum(r["checkpoints"] for r in mine),
        }
    return {"period_s": cfg.loop.period_s, "rounds": rounds, "summary": summary, "runs": runs,
            "realtime": dataclasses.asdict(rt), "checkpoint_period_s": checkpoint_period,
            "state_mb": state_mb}


def cmd_bench_realtime(args: argparse.Namespace) -> int:
    """Run the benchmark and print its summary (or everything as JSON)."""
    from wmmd.options import ROOT, load_config

    path = Path(args.config) if args.config else ROOT / "config" / "wmmd-service.yaml"
    cfg = load_config(path)
    cpus = tuple(args.cpu) if args.cpu is not None else cfg.realtime.cpu_affinity
    rt = dataclasses.replace(cfg.realtime, sched_fifo=True, mlockall=True, cpu_affinity=cpus)
    result = bench_realtime(cfg, cycles=args.cycles, rounds=args.rounds,
                            variants=tuple(args.variants), rt=rt,
                            checkpoint_period=args.checkpoint_period, state_mb=args.state_mb)
    if args.json:
        print(json.dumps(result))
    else:
        for v, s in result["summary"].items():
            print(f"{v:22s} lateness p50 {s['lateness_p50_us']:7.0f} µs  p99 "
                  f"{s['lateness_p99_us']:7.0f} µs  max {s['lateness_max_us']:7.0f} µs  "
                  f"compute p99 {s['compute_p99_us']:6.0f} µs  overruns {s['overruns']}/"
                  f"{s['cycles']}  checkpoints {s['checkpoints']}")
    return 0


def add_parser(bench_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``wmmd bench realtime``."""
    p = bench_subparsers.add_parser(
        "realtime", help="the loop with/without SCHED_FIFO+mlockall+affinity and checkpoints")
    p.add_argument("--config", help="service configuration (default config/wmmd-service.yaml)")
    p.add_argument("--cycles", type=int, default=1500, help="cycles per variant and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--cpu", type=int, nargs="*", help="CPUs of the control thread "
                   "(default: realtime.cpu_affinity of the configuration)")
    p.add_argument("--checkpoint-period", type=float, default=1.0, help="s (default 1)")
    p.add_argument("--state-mb", type=float, default=1.0, help="checkpoint size, MB")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_realtime)


def main(argv: list[str] | None = None) -> int:
    """``python -m wmmd.bench.realtime …`` until ``wmmd bench realtime`` is wired."""
    parser = argparse.ArgumentParser(prog="wmmd bench")
    add_parser(parser.add_subparsers(dest="bench", required=True))
    args = parser.parse_args(["realtime", *(argv if argv is not None else [])])
    return int(args.func(args))


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
