"""The paper's Sect. 5.1 simulation: the FNN-EKF learning g(θ) of a 2-link arm online.

``wmmd paper [--json] [--plots DIR] [--compare]``. The plant, friction, disturbance, gains and
bounds are the paper's (sim/two_link.py); the rates and the training target are this
project's reading (docs/fnn.md):

* the 20 ms loop applies τ_ff = FNN(θ) + d·sat(ξ/δ) with θ = [v_d, v̇_d, v] at the cycle start;
  K_P·ξ + K_D·ξ̇ acts inside the plant integration (implicit form of Eq. 67);
* feedback-error learning: the target of a cycle is the applied torque averaged over the
  cycle, with θ taken at the middle of the cycle.

7200 cycles on the training reference q_r = (0.1 sin t, 0.1 sin t): the first 6000 train, the
last 1200 validate (learning on, and a copy frozen after training); then 1200 cycles of the
prediction reference (0.5 sin t, 0.5 cos t) from the trained state (learning on and frozen).
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.two_link import (
    JOINTS,
    InnerLoop,
    Reference,
    TwoLinkArm,
    TwoLinkParams,
    Vec2,
    desired_velocity,
    model_uncertainty,
)
from wmmd.argtypes import int_at_least
from wmmd.fnn import Fnn, FnnConfig
from wmmd.fnn.network import Array

logger = logging.getLogger(__name__)

PERIOD = 0.02
"""Control period, s (the 20 ms cycle of Sect. 5.2; 5.1 gives none)."""
B_EPS, B_D, KAPPA, B_W, EPSILON = 0.20, 0.10, 0.01, 0.01, 0.01
"""Bounds of Eq. (66) as given in Sect. 5.1."""
D_ROBUST = B_EPS + B_D + KAPPA * B_W**2 / 4 + EPSILON
"""Robust gain d of Eq. (66), N·m (the smallest admissible value)."""
DELTA = 0.05
"""Boundary layer δ of sat(ξ/δ), rad/s; d·T/(δ·λ_min(M)) ≈ 0.5 < 2 so the sampled robust
term is stable (λ_min(M) ≈ 0.245 kg·m² at q2 = 0)."""
INPUT_NAMES = ["vd1", "vd2", "vdd1", "vdd2", "v1", "v2"]
OUTPUT_NAMES = ["tau1", "tau2"]
INPUT_RANGE = 0.6
"""θ components are normalised over [-0.6, 0.6] (rad/s, rad/s²): covers both references."""
MODEL_DIGEST = "paper-5.1-two-link-eq74"
PROGRESS_INTERVAL_S = 0.2
"""s between redraws of the progress bar."""
MIN_SAMPLES = 60
"""The fewest cycles ``--samples`` accepts (5/6 of them train, the rest validate)."""

PAPER_FNN = FnnConfig(
    max_rules=64, e_max=5.0, e_min=0.1, beta=0.995, d_max=1.0, d_floor=0.1, gamma=0.995,
    k_gf=0.9995, gf_window=400, k_overlap=1.2, sigma_0=0.3, r_weight=0.05, r_premise=0.05,
    q_weight=1e-3, q_premise=1e-7, p0_weight=100.0, p0_centre=1e-3, p0_width=1e-3,
)
"""Thresholds of the paper experiment (torques in N·m, inputs normalised). The GF window
(400 cycles = 8 s) spans one period (6.3 s) of the reference orbit."""


def training_reference(t: float) -> tuple[Vec2, Vec2, Vec2]:
    """q_r = (0.1 sin t, 0.1 sin t) with its first two derivatives."""
    s, c = 0.1 * math.sin(t), 0.1 * math.cos(t)
    return (s, s), (c, c), (-s, -s)


def prediction_reference(t: float) -> tuple[Vec2, Vec2, Vec2]:
    """q_r = (0.5 sin t, 0.5 cos t) with its first two derivatives."""
    s, c = 0.5 * math.sin(t), 0.5 * math.cos(t)
    return (s, c), (c, -s), (-s, -c)


def new_fnn(config: FnnConfig = PAPER_FNN) -> Fnn:
    """An empty FNN with θ = [v_d, v̇_d, v] inputs and two torque outputs."""
    return Fnn(config, 6, 2, [-INPUT_RANGE] * 6, [INPUT_RANGE] * 6, INPUT_NAMES, OUTPUT_NAMES,
               MODEL_DIGEST)


@dataclass
class Trace:
    """Per-cycle records of one run (n cycles)."""

    q_err: list[Vec2] = field(default_factory=list)
    """q_r − q at the cycle start, rad."""
    theta: list[list[float]] = field(default_factory=list)
    """Mid-cycle θ = [v_d, v̇_d, v] (the training input)."""
    target: list[Vec2] = field(default_factory=list)
    """Cycle-mean applied torque (the training target), N·m."""
    predicted: list[Array] = field(default_factory=list)
    """A priori FNN output at the training input, N·m."""
    g_true: list[Vec2] = field(default_factory=list)
    """g(θ) of Eq. (59) at the cycle start on the true plant, N·m."""
    g_est: list[Array] = field(default_factory=list)
    """FNN output applied at the cycle start, N·m."""
    rules: list[int] = field(default_factory=list)

    def arrays(self, name: str) -> Array:
        """One record as an array (n × k)."""
        return np.asarray(getattr(self, name), dtype=float)


class Progress:
    """A hand-rolled progress bar on stderr, redrawn at most every 0.2 s (TTY only)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.done, self.enabled = total, 0, enabled and sys.stderr.isatty()
        self._last = 0.0

    def advance(self, n: int = 1) -> None:
        """Count n more units of work."""
        self.done += n
        now = time.monotonic()
        if self.enabled and (now - self._last > PROGRESS_INTERVAL_S or self.done >= self.total):
            self._last = now
            frac = min(self.done / self.total, 1.0)
            bar = "#" * int(40 * frac)
            sys.stderr.write(f"\r[{bar:<40}] {100 * frac:5.1f}%")
            if self.done >= self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def run_loop(arm: TwoLinkArm, fnn: Fnn | None, reference: Reference, n: int, learn: bool,
             progress: Progress) -> Trace:
    """Run n control cycles; the FNN (None: PD + robust only) learns if ``learn``."""
    trace, lam = Trace(), arm.inner.lam
    for _ in range(n):
        ref = reference(arm.t)
        vd, vdd = desired_velocity(arm.q, arm.qd, ref, lam)
        theta = np.array([*vd, *vdd, *arm.qd])
        ff = fnn.predict(theta) if fnn is not None else np.zeros(2)
        robust = [D_ROBUST * max(-1.0, min(1.0, (vd[i] - arm.qd[i]) / DELTA)) for i in (0, 1)]
        trace.q_err.append((ref[0][0] - arm.q[0], ref[0][1] - arm.q[1]))
        trace.g_true.append(model_uncertainty(arm.q, arm.qd, vd, vdd, arm.t, arm.params))
        trace.g_est.append(ff)
        res = arm.cycle(PERIOD, (float(ff[0]) + robust[0], float(ff[1]) + robust[1]), reference)
        theta_mid = [*res.mid_vd, *res.mid_vdd, *res.mid_v]
        trace.theta.append(theta_mid)
        trace.target.append(res.tau_mean)
        if fnn is not None:
            trace.predicted.append(fnn.predict(theta_mid))
            if learn:
                fnn.learn(theta_mid, list(res.tau_mean))
            trace.rules.append(fnn.rules)
        progress.advance()
    return trace


def rmse(pred: Array, target: Array) -> float:
    """Root-mean-square error over all samples and outputs."""
    return float(np.sqrt(np.mean((pred - target) ** 2)))


def nrmse(pred: Array, target: Array) -> float:
    """RMSE over both outputs divided by the pooled standard deviation of the target
    (each output's own mean removed)."""
    spread = np.sqrt(np.mean((target - target.mean(axis=0)) ** 2))
    return rmse(pred, target) / float(spread)


def tracking_rms(trace: Trace, start: int = 0) -> float:
    """RMS joint position error (both joints) from cycle ``start`` on, rad."""
    return float(np.sqrt(np.mean(trace.arrays("q_err")[start:] ** 2)))


def _fit(trace: Trace, start: int = 0, stop: int | None = None) -> dict[str, float]:
    pred = trace.arrays("predicted")[start:stop]
    target = trace.arrays("target")[start:stop]
    return {"rmse": rmse(pred, target), "nrmse": nrmse(pred, target)}


@dataclass
class Experiment:
    """All runs of the experiment and their traces."""

    n_total: int
    n_train: int
    fnn: Fnn
    pd: Trace
    train: Trace
    valid: Trace
    frozen: Trace
    gen: Trace
    gen_frozen: Trace
    gen_pd: Trace
    seconds: float


def run_experiment(n_total: int = 7200, n_train: int = 6000, n_gen: int = 1200,
                   progress: bool = True) -> Experiment:
    """Run the PD-only baseline, the FNN-EKF run and its frozen/generalisation variants."""
    start = time.perf_counter()
    n_valid = n_total - n_train
    bar = Progress(2 * n_total + n_valid + 3 * n_gen, progress)
    params, inner = TwoLinkParams(), InnerLoop()
    arm_pd = TwoLinkArm(params, inner)
    pd = run_loop(arm_pd, None, training_reference, n_total, False, bar)
    arm_pd_gen = copy.deepcopy(arm_pd)
    arm, fnn = TwoLinkArm(params, inner), new_fnn()
    train = run_loop(arm, fnn, training_reference, n_train, True, bar)
    trained_arm, trained_fnn = copy.deepcopy(arm), copy.deepcopy(fnn)
    frozen = run_loop(copy.deepcopy(arm), copy.deepcopy(fnn), training_reference, n_valid,
                      False, bar)
    valid = run_loop(arm, fnn, training_reference, n_valid, True, bar)
    gen = run_loop(copy.deepcopy(trained_arm), copy.deepcopy(trained_fnn),
                   prediction_reference, n_gen, True, bar)
    gen_frozen = run_loop(copy.deepcopy(trained_arm), copy.deepcopy(trained_fnn),
                          prediction_reference, n_gen, False, bar)
    gen_pd = run_loop(arm_pd_gen, None, prediction_reference, n_gen, False, bar)
    return Experiment(n_total, n_train, fnn, pd, train, valid, frozen, gen, gen_frozen, gen_pd,
                      time.perf_counter() - start)


def summary(ex: Experiment) -> dict[str, Any]:
    """The measured figures of the experiment as one JSON-able object."""
    settle = min(250, len(ex.gen.q_err) // 4)  # skip the reference switch transient (5 s)
    valid, frozen = _fit(ex.valid), _fit(ex.frozen)
    return {
        "samples": {"total": ex.n_total, "train": ex.n_train, "period_s": PERIOD},
        "rules": ex.fnn.rules,
        "train_rmse": _fit(ex.train)["rmse"],
        "train_rmse_last_1000": _fit(ex.train, max(0, ex.n_train - 1000))["rmse"],
        "valid_rmse": valid["rmse"],
        "valid_nrmse": valid["nrmse"],
        "tracking_rms_rad": {
            "pd": tracking_rms(ex.pd, ex.n_train),
            "fnn_ekf": tracking_rms(ex.valid),
            "fnn_frozen": tracking_rms(ex.frozen),
        },
        "frozen": {"valid_rmse": frozen["rmse"], "valid_nrmse": frozen["nrmse"]},
        "generalisation": {
            "cycles": len(ex.gen.q_err),
            "settle_cycles_skipped": settle,
            "learning_on": {**_fit(ex.gen, settle),
                            "tracking_rms_rad": tracking_rms(ex.gen, settle)},
            "frozen": {**_fit(ex.gen_frozen, settle),
                       "tracking_rms_rad": tracking_rms(ex.gen_frozen, settle)},
            "pd_tracking_rms_rad": tracking_rms(ex.gen_pd, settle),
            "rules_after": ex.gen.rules[-1] if ex.gen.rules else ex.fnn.rules,
        },
        "fnn_stats": ex.fnn.stats(),
        "seconds": ex.seconds,
    }


def write_plots(ex: Experiment, out: Path) -> list[str]:
    """PNGs equivalent to the paper's Fig. 5-9 in ``out``; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    n_train = ex.n_train
    k = np.arange(ex.n_total)
    kv = k[n_train:]
    valid_pred, valid_target = ex.valid.arrays("predicted"), ex.valid.arrays("target")
    figures: list[tuple[str, str, Callable[[Any, int], object]]] = [
        ("fig5_rules.png", "Fuzzy rule generation",
         lambda ax, j: ax.plot(k, ex.train.rules + ex.valid.rules)),
        ("fig6_trained.png", "Desired output and training output (a priori), N·m",
         lambda ax, j: (ax.plot(k[:n_train], ex.train.arrays("target")[:, j], label="desired"),
                        ax.plot(k[:n_train], ex.train.arrays("predicted")[:, j], "--",
                                label="FNN"))),
        ("fig7_predicted.png", "Desired output and predicted output (validation), N·m",
         lambda ax, j: (ax.plot(kv, valid_target[:, j], label="desired"),
                        ax.plot(kv, valid_pred[:, j], "--", label="FNN"))),
        ("fig8_prediction_error.png", "Prediction error (validation), N·m",
         lambda ax, j: ax.plot(kv, valid_target[:, j] - valid_pred[:, j], label="error")),
        ("fig9_uncertainty.png", "Model uncertainty g(θ) and its estimate (validation), N·m",
         lambda ax, j: (ax.plot(kv, ex.valid.arrays("g_true")[:, j], label="g(θ)"),
                        ax.plot(kv, ex.valid.arrays("g_est")[:, j], "--", label="FNN"))),
    ]
    names = []
    for name, title, draw in figures:
        rows = 1 if name.startswith("fig5") else JOINTS
        fig, axes = plt.subplots(rows, 1, figsize=(8, 3 * rows), squeeze=False)
        for j in range(rows):
            ax = axes[j, 0]
            draw(ax, j)
            ax.set_xlabel("sample (20 ms)")
            ax.set_ylabel("rules" if rows == 1 else f"joint {j + 1}")
            if rows == JOINTS:
                ax.legend(loc="upper right")
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        names.append(name)
    return names


GD_RATES_WEIGHT = (0.01, 0.03, 0.1, 0.3)
GD_RATES_PREMISE = (0.0, 1e-4, 1e-3)
"""Grid searched for the gradient-descent baseline (best validation NRMSE is reported)."""
RMSE_GOAL = 0.5
"""'Samples to RMSE' counts samples until the trailing-300 a priori RMSE ≤ this, N·m."""


def replay(config: FnnConfig, theta: Array, target: Array, n_train: int) -> dict[str, Any]:
    """Train a fresh FNN on a recorded stream; evaluate the last samples frozen and learning."""
    fnn = new_fnn(config)
    pred = np.zeros_like(target)
    spent = 0.0
    for i in range(n_train):
        pred[i] = fnn.predict(theta[i])
        t0 = time.perf_counter()
        fnn.learn(theta[i], target[i])
        spent += time.perf_counter() - t0
    frozen = np.array([fnn.predict(x) for x in theta[n_train:]])
    for i in range(n_train, len(theta)):
        pred[i] = fnn.predict(theta[i])
        fnn.learn(theta[i], target[i])
    err2 = np.mean((pred - target) ** 2, axis=1)
    trailing = np.sqrt(np.convolve(err2, np.ones(300) / 300, mode="valid"))
    below = np.nonzero(trailing[: n_train - 299] <= RMSE_GOAL)[0]
    blocks = range(0, n_train, 600)
    return {
        "rules": fnn.rules,
        "valid_nrmse_frozen": nrmse(frozen, target[n_train:]),
        "valid_nrmse_learning": nrmse(pred[n_train:], target[n_train:]),
        "samples_to_rmse_goal": int(below[0] + 300) if below.size else None,
        "learning_curve_rmse": [float(np.sqrt(err2[b:b + 600].mean())) for b in blocks],
        "us_per_update": 1e6 * spent / n_train,
    }


def compare(ex: Experiment, progress: bool) -> dict[str, Any]:
    """EKF pair vs weight KF alone vs tuned gradient descent on the recorded FNN-EKF stream."""
    theta = np.vstack([ex.train.arrays("theta"), ex.valid.arrays("theta")])
    target = np.vstack([ex.train.arrays("target"), ex.valid.arrays("target")])
    grid = [(w, p) for w in GD_RATES_WEIGHT for p in GD_RATES_PREMISE]
    bar = Progress(2 + len(grid), progress)
    out: dict[str, Any] = {"stream_samples": len(theta), "train_samples": ex.n_train,
                           "rmse_goal_nm": RMSE_GOAL, "curve_block_samples": 600}
    out["ekf_pair"] = replay(PAPER_FNN, theta, target, ex.n_train)
    bar.advance()
    out["weights_kf_only"] = replay(replace(PAPER_FNN, parameter_learning="weights_kf"),
                                    theta, target, ex.n_train)
    bar.advance()
    tuning = []
    for w, p in grid:
        cfg = replace(PAPER_FNN, parameter_learning="gradient", gd_rate_weight=w,
                      gd_rate_premise=p)
        tuning.append({"rate_weight": w, "rate_premise": p,
                       **replay(cfg, theta, target, ex.n_train)})
        bar.advance()
    best = min(tuning, key=lambda r: r["valid_nrmse_frozen"])
    out["gradient_best"] = best
    out["gradient_grid"] = [{k: r[k] for k in ("rate_weight", "rate_premise", "rules",
                                               "valid_nrmse_frozen", "samples_to_rmse_goal")}
                            for r in tuning]
    return out


def run(args: argparse.Namespace) -> int:
    """Entry point of ``wmmd paper``; returns the exit status."""
    n_train = round(args.samples * 6000 / 7200)
    ex = run_experiment(args.samples, n_train, min(1200, args.samples - n_train),
                        progress=not args.json or sys.stderr.isatty())
    result = summary(ex)
    if args.plots:
        result["plots"] = write_plots(ex, Path(args.plots))
    if args.compare:
        result["compare"] = compare(ex, progress=not args.json or sys.stderr.isatty())
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_human(result)
    return 0


def _print_human(result: dict[str, Any]) -> None:
    t = result["tracking_rms_rad"]
    print(f"rules: {result['rules']}")
    print(f"train RMSE {result['train_rmse']:.4f} N·m, valid RMSE {result['valid_rmse']:.4f} "
          f"N·m, valid NRMSE {result['valid_nrmse']:.4f}")
    print(f"tracking RMS: PD {t['pd']:.5f} rad, FNN-EKF {t['fnn_ekf']:.5f} rad, "
          f"frozen {t['fnn_frozen']:.5f} rad")
    if "compare" in result:
        _print_compare(result["compare"])


def _print_compare(c: dict[str, Any]) -> None:
    print(f"\ncompare: the same stream ({c['stream_samples']} samples, "
          f"{c['train_samples']} train), samples to a trailing RMSE of {c['rmse_goal_nm']} N·m")
    print(f"  {'method':<34} {'rules':>5} {'NRMSE frozen':>12} {'NRMSE learning':>14} "
          f"{'to goal':>8} {'µs/update':>9}")
    best = c["gradient_best"]
    rows = [("EKF pair", c["ekf_pair"]), ("weight KF alone", c["weights_kf_only"]),
            (f"gradient (η_w {best['rate_weight']}, η_p {best['rate_premise']})", best)]
    for name, r in rows:
        goal = r["samples_to_rmse_goal"]
        print(f"  {name:<34} {r['rules']:>5} {r['valid_nrmse_frozen']:>12.4f} "
              f"{r['valid_nrmse_learning']:>14.4f} {goal if goal is not None else 'never':>8} "
              f"{r['us_per_update']:>9.0f}")
    print(f"  learning curves, RMSE (N·m) per {c['curve_block_samples']} training samples:")
    for name, r in rows:
        print(f"    {name:<32} " + " ".join(f"{x:.3f}" for x in r["learning_curve_rmse"]))


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``paper`` on an argparse sub-parsers object (``func=run``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "paper", help="reproduce the paper's Sect. 5.1 simulation with numbers")
    _arguments(p)
    p.set_defaults(func=run)
    return p


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plots", metavar="DIR", help="write PNGs equivalent to Fig. 5-9")
    p.add_argument("--compare", action="store_true",
                   help="EKF pair vs consequent KF alone vs gradient descent on the same stream")
    p.add_argument("--samples", type=int_at_least(MIN_SAMPLES), default=7200,
                   help="total cycles on the training reference (default 7200; 5/6 train)")


def main(argv: list[str] | None = None, build: Callable[[], argparse.ArgumentParser] | None = None
         ) -> int:
    """Standalone entry (``python -m wmmd.paper``)."""
    parser = build() if build else argparse.ArgumentParser(prog="wmmd paper",
                                                           description=__doc__)
    _arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main())
