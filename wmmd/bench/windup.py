"""``wmmd bench windup``: what the covariance wind-up of rules left unexcited does when
they are visited again.

A small network (2 inputs, 1 output, the default thresholds) learns one smooth target over
two regions of the normalised input box, circles A and B visited in turn at 50 Hz; then
only A for ``--hours`` of simulated time: B's rules are not excited, and their covariances
grow by Q every sample up to the caps ``p_max_premise`` and ``p_max_weight`` (the premise
cap is reached after p_max_premise / q_premise samples: 5.6 h at the defaults); then B
again for a minute. Each Q mode (``q_firing_scaled`` off, the default, and on) runs with no
time away (the reference) and with ``--hours`` away. Reported per run: B's rule's largest
variances when it is visited again, the largest move of its centre (normalised units) and
the peak |w| during the minute back, the a priori error's RMS and maximum over that minute
(output units). Deterministic: the inputs are a fixed path, nothing is random.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from wmmd.argtypes import hours
from wmmd.bench.progress import progress
from wmmd.fnn import Fnn, FnnConfig
from wmmd.fnn.network import Array

logger = logging.getLogger(__name__)

RATE_HZ = 50.0
"""Samples per second of simulated time (the control loop's 20 ms)."""
CENTRES = (-0.6, 0.6)
"""x of the circles A and B (normalised units; y = 0), radius :data:`RADIUS`."""
RADIUS = 0.2
STEP_RAD = 0.05
"""Angle (rad) the input moves along its circle per sample (a turn every 2.5 s)."""
LEARN_TURNS = 20
"""Visits of A and B in turn before the time away, :data:`VISIT` samples each."""
VISIT = 500
BACK_S = 60.0
"""Simulated seconds back on B over which the figures are taken."""
CHUNK = 20_000
"""Samples away between two redraws of the progress bar."""
CONFIG = FnnConfig(max_rules=16, gf_window=64)
"""The default thresholds, the rule cap and GF window sized for a 2-input network."""


def target(z: Array) -> Array:
    """The learned function of a normalised input (output units): an offset and a shape."""
    return np.array([2.0 + math.sin(2.0 * z[0]) + 0.5 * z[1]])


def on_circle(centre: float, k: int) -> Array:
    """Sample ``k``'s input on the circle around (``centre``, 0)."""
    a = k * STEP_RAD
    return np.array([centre + RADIUS * math.cos(a), RADIUS * math.sin(a)])


def new_network(q_firing_scaled: bool) -> Fnn:
    """An empty network of :data:`CONFIG` with the given Q mode."""
    return Fnn(replace(CONFIG, q_firing_scaled=q_firing_scaled), 2, 1, [-1.0, -1.0],
               [1.0, 1.0], ["x0", "x1"], ["y"], "windup")


def rule_at(net: Fnn, z: Array) -> int:
    """The rule firing most at ``z``."""
    return int(np.argmax(np.exp(-(((z - net.C) / net.S) ** 2).sum(axis=1))))


def one_run(q_firing_scaled: bool, samples_away: int, label: str, t0: float) -> dict[str, Any]:
    """One run: learn A and B, ``samples_away`` on A only, then :data:`BACK_S` on B."""
    net = new_network(q_firing_scaled)
    k = 0
    for turn in range(LEARN_TURNS):
        for _ in range(VISIT):
            z = on_circle(CENTRES[turn % 2], k)
            net.learn(z, target(z))
            k += 1
    b = rule_at(net, np.array([CENTRES[1], 0.0]))
    done = 0
    while done < samples_away:
        for _ in range(min(CHUNK, samples_away - done)):
            z = on_circle(CENTRES[0], k)
            net.learn(z, target(z))
            k += 1
            done += 1
        progress(done, samples_away, label, t0)
    centre = net.C[b].copy()
    p_premise = float(net.P_premise[b].diagonal().max())
    p_weight = float(net.P_weight[b, b])
    moved, w_peak, errors = 0.0, 0.0, []
    for _ in range(round(BACK_S * RATE_HZ)):
        z = on_circle(CENTRES[1], k)
        errors.append(float(np.abs(target(z) - net.predict(z)).max()))
        net.learn(z, target(z))
        k += 1
        moved = max(moved, float(np.abs(net.C[b] - centre).max()))
        w_peak = max(w_peak, float(np.abs(net.W).max()))
    err = np.array(errors)
    return {"q_firing_scaled": q_firing_scaled, "hours_away": samples_away / RATE_HZ / 3600,
            "rules": net.rules, "p_premise_at_return": p_premise,
            "p_weight_at_return": p_weight, "centre_moved": moved, "w_peak": w_peak,
            "error_rms": float(np.sqrt(np.mean(err ** 2))), "error_max": float(err.max()),
            "rejected": int(net.stats()["rejected"])}


def bench(hours: float) -> dict[str, Any]:
    """Both Q modes, with no time away and with ``hours`` away."""
    away = round(hours * 3600 * RATE_HZ)
    t0 = time.monotonic()
    runs = [one_run(scaled, n, f"{'scaled' if scaled else 'default'} {n / RATE_HZ / 3600:g} h",
                t0) for scaled in (False, True) for n in (0, away)]
    return {"hours": hours, "samples_away": away, "rate_hz": RATE_HZ,
            "p_max_premise": CONFIG.p_max_premise, "p_max_weight": CONFIG.p_max_weight,
            "runs": runs, "wall_s": time.monotonic() - t0}


def _print(result: dict[str, Any]) -> None:
    print(f"{result['samples_away']} samples away ({result['hours']:g} h at 50 Hz); "
          f"caps: premise {result['p_max_premise']:g}, weight {result['p_max_weight']:g}")
    print(f"{'Q':>8} {'away h':>7} {'P_prem':>8} {'P_w':>8} {'c moved':>8} {'|w| pk':>7} "
          f"{'err rms':>8} {'err max':>8}")
    for r in result["runs"]:
        print(f"{'scaled' if r['q_firing_scaled'] else 'default':>8} {r['hours_away']:>7.2f} "
              f"{r['p_premise_at_return']:>8.3g} {r['p_weight_at_return']:>8.3g} "
              f"{r['centre_moved']:>8.4f} {r['w_peak']:>7.3f} {r['error_rms']:>8.4f} "
              f"{r['error_max']:>8.4f}")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``wmmd bench windup``; returns the exit status."""
    result = bench(args.hours)
    if args.json:
        print(json.dumps(result))
    else:
        _print(result)
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``windup`` on the ``bench`` sub-parsers object."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "windup", help="the covariance wind-up of unexcited rules, and its effect on return")
    p.add_argument("--hours", type=hours, default=6.0,
                   help="simulated hours away from region B (default 6: past the premise "
                        "cap at 5.6 h; about 5 min of wall time per Q mode here)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
    return p

