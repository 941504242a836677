"""``wmmd bench recording``: what the daemon's own recording costs the loop.

Rounds of two real-time runs of ``wmmd bench loop`` in the same process, one without the
recording and one with it (alternating, so a change of the machine's load falls on both),
each reporting lateness and compute p99; the ratios with / without per round and over all
rounds (the median). The recordings go to a temporary directory, removed after.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path
from typing import Any

from wmmd.argtypes import positive_int
from wmmd.bench.loop import bench_loop
from wmmd.options import DEFAULT_CONFIG, WmmdConfig


def run_rounds(cfg: WmmdConfig, config: Path, cycles: int, rounds: int) -> dict[str, Any]:
    """``rounds`` pairs of ``cycles``-cycle runs of ``cfg`` (loaded from ``config``),
    without then with the recording."""
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(rounds):
            pair: dict[str, Any] = {}
            for recorded in (False, True):
                path = Path(tmp) / f"round{k}.mcap" if recorded else None
                r = bench_loop(cfg, period=None, cycles=cycles, switch_interval=None,
                               busy_thread=False, record=path)
                pair["with" if recorded else "without"] = {
                    "lateness_p99_us": r["lateness_us"]["p99"],
                    "compute_p99_us": r["compute_us"]["p99"], "recording": r["recording"]}
            for key in ("lateness_p99_us", "compute_p99_us"):
                base = pair["without"][key]
                pair[f"{key}_ratio"] = pair["with"][key] / base if base > 0 else None
            runs.append(pair)
    out: dict[str, Any] = {"config": str(config), "cycles": cycles, "rounds": runs}
    for key in ("lateness_p99_us_ratio", "compute_p99_us_ratio"):
        values = [r[key] for r in runs if r[key] is not None]
        out[f"median_{key}"] = statistics.median(values) if values else None
    return out


def run(args: argparse.Namespace) -> int:
    """The bench's command."""
    from wmmd.cli import config_or_exit

    cfg, path = config_or_exit(args.config)
    result = run_rounds(cfg, path, args.cycles, args.rounds)
    print(json.dumps(result) if args.json else json.dumps(result, indent=1))
    return 0


def add_parser(bench: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``recording`` on the ``bench`` sub-parsers."""
    p = bench.add_parser("recording", help="the loop's lateness and compute p99 with the "
                                           "daemon's recording on and off, same run")
    p.add_argument("--config", help=f"configuration (default {DEFAULT_CONFIG})")
    p.add_argument("--cycles", type=positive_int, default=1500,
                   help="cycles per run (default 1500: 30 s at 20 ms)")
    p.add_argument("--rounds", type=positive_int, default=3,
                   help="pairs of runs, without and with (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
