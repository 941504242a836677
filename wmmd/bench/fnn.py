"""``wmmd bench fnn``: time of one predict + learn step of the FNN versus the rule count.

The network is built with exactly u rules at the WMM's size (24 inputs = v_d, v̇_d, v of
8 DOF; 8 outputs) and the cap equal to u with ``cap_policy="stop"``, so every measured step
is the steady-state one: prediction, weight KF and decoupled premise EKF. The GF QR, paid
only on samples where the error and distance criteria hold, is timed separately.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from wmmd.argtypes import positive_int
from wmmd.fnn import Fnn, FnnConfig
from wmmd.fnn.config import MAX_RULES_LIMIT
from wmmd.fnn.growth import generalisation_factor

logger = logging.getLogger(__name__)


def build(u: int, r: int, m: int, seed: int, mode: str = "decoupled") -> Fnn:
    """An FNN with u random rules in [-1, 1]^r, m outputs, growth stopped at the cap."""
    rng = np.random.default_rng(seed)
    cfg = replace(FnnConfig(), max_rules=u, gf_window=max(256, 2 * u), premise_mode=mode)
    fnn = Fnn(cfg, r, m, [-1.0] * r, [1.0] * r, [f"x{i}" for i in range(r)],
              [f"y{i}" for i in range(m)], "bench")
    while fnn.rules < u:  # grow by the public API: far-apart samples with large errors
        fnn.learn(rng.uniform(-1, 1, r), rng.normal(scale=100.0, size=m))
    return fnn


def time_steps(fnn: Fnn, n: int, seed: int) -> np.ndarray:
    """Wall time (µs) of n predict + learn steps on random samples near the centres."""
    rng = np.random.default_rng(seed)
    r, m = fnn.n_inputs, fnn.n_outputs
    centres = fnn.C[rng.integers(0, fnn.rules, n)]
    X = np.clip(centres + rng.normal(scale=0.2, size=(n, r)), -1, 1)
    T = rng.normal(size=(n, m))
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fnn.predict(X[i])
        fnn.learn(X[i], T[i])
        out[i] = time.perf_counter() - t0
    return out * 1e6


def time_gf(fnn: Fnn, n: int) -> float:
    """Median wall time (µs) of one GF evaluation over a full window."""
    H = fnn.window.firing(fnn.C, fnn.S)
    D = fnn.window.targets()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fnn.window.firing(fnn.C, fnn.S)
        generalisation_factor(H, D, fnn.config.gf_firing_eps)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def bench(rules: Sequence[int], r: int, m: int, steps: int, mode: str) -> dict[str, Any]:
    """Percentiles of the step time per rule count and the fitted growth exponent."""
    p50, p99, gf = [], [], []
    for k, u in enumerate(rules):
        fnn = build(u, r, m, seed=k, mode=mode)
        t = time_steps(fnn, steps + steps // 10, seed=100 + k)[steps // 10:]  # drop warm-up
        p50.append(float(np.percentile(t, 50)))
        p99.append(float(np.percentile(t, 99)))
        gf.append(time_gf(fnn, 50))
        logger.info("u=%d p50=%.1f us p99=%.1f us", u, p50[-1], p99[-1])
    slope = float(np.polyfit(np.log(rules), np.log(p50), 1)[0]) if len(rules) > 1 else 0.0
    return {"inputs": r, "outputs": m, "premise_mode": mode, "steps": steps,
            "rules": list(rules), "step_us": {"p50": p50, "p99": p99},
            "gf_us_p50": gf, "growth_exponent": slope}


def run(args: argparse.Namespace) -> int:
    """Entry point of ``wmmd bench fnn``; returns the exit status."""
    result = bench(args.rules, args.inputs, args.outputs, args.steps, args.premise_mode)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"one predict + learn step, {args.inputs} inputs, {args.outputs} outputs "
          f"({args.premise_mode} premise EKF)")
    print(f"{'rules':>6} {'p50 us':>9} {'p99 us':>9} {'GF us':>9}")
    for u, a, b, g in zip(result["rules"], result["step_us"]["p50"], result["step_us"]["p99"],
                          result["gf_us_p50"], strict=True):
        print(f"{u:>6} {a:>9.1f} {b:>9.1f} {g:>9.1f}")
    print(f"growth exponent of p50 vs rules: {result['growth_exponent']:.2f}")
    return 0


def _rule_list(text: str) -> list[int]:
    try:
        rules = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rules: expected integers like 8,16,32, got {text!r}"
                                         ) from None
    if not rules or min(rules) < 1 or max(rules) > MAX_RULES_LIMIT:
        raise argparse.ArgumentTypeError(
            f"--rules: each count must be in [1, {MAX_RULES_LIMIT}], got {text!r}")
    return rules


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rules", type=_rule_list, default=[8, 16, 32, 64, 128],
                   help="comma-separated rule counts (default 8,16,32,64,128)")
    p.add_argument("--inputs", type=positive_int, default=24, help="input count (default 24)")
    p.add_argument("--outputs", type=positive_int, default=8, help="output count (default 8)")
    p.add_argument("--steps", type=positive_int, default=2000, help="timed steps per rule count")
    p.add_argument("--premise-mode", choices=["decoupled", "global"], default="decoupled")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``fnn`` on the ``bench`` sub-parsers object (``func=run``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "fnn", help="time one FNN predict + learn step versus the rule count")
    _arguments(p)
    p.set_defaults(func=run)
    return p


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m wmmd.bench.fnn``)."""
    parser = argparse.ArgumentParser(prog="wmmd bench fnn", description=__doc__)
    _arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main())
