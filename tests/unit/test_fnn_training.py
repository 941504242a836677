"""What the FNN is trained on and that it keeps adapting (feedback-error learning, Q).

* The target is the torque the drive applied less the robust term and the model's
  feed-forward: on a joint held still against a load the nominal model gets wrong, the
  network learns the model's error, not the whole load.
* The weight filter's process noise Q keeps its covariance from collapsing: after a long
  time on one plant, the network still follows a change of the plant.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import DriveMode, JointRole, JointSpec, Pose2D, Snapshot
from wmmd.control.options import JointGains, TrackingOptions
from wmmd.control.tracking import FnnEkf, ModelTerms, make_controller
from wmmd.fnn import Fnn, FnnConfig
from wmmd.plan.moves import Sample

NAMES = ["wheel_l", "wheel_r"] + [f"arm_{i}" for i in range(1, 7)]
JOINTS = [JointSpec(n, DriveMode.VELOCITY, -math.inf, math.inf, 10.0, 20.0, role)
          for n, role in zip(NAMES[:2], (JointRole.WHEEL_LEFT, JointRole.WHEEL_RIGHT), strict=True)]
JOINTS += [JointSpec(n, DriveMode.POSITION, -2.9, 2.9, 1.26, 100.0, JointRole.ARM)
           for n in NAMES[2:]]
GAINS = {n: JointGains(kp=6.0, lam=2.0, d=0.4, delta=0.5, fnn_limit=5.0) for n in NAMES[:2]}
GAINS |= {n: JointGains(kp=50.0, lam=20.0, kd=2.0, d=1.0, delta=0.2, fnn_limit=5.0)
          for n in NAMES[2:]}
INERTIA = np.array([0.4, 0.4, 0.7, 1.9, 0.45, 0.15, 0.1, 0.1])  # kg·m²
PERIOD = 0.02  # s

Q = np.array([0.0, 0.0, 0.3, -0.6, 0.9, 0.0, 0.4, 0.0])  # rad: the pose held
OFFSET = np.array([0.1, 0.1] + [0.005] * 6)  # rad short of the reference: ξ = Λ·OFFSET
NOMINAL = np.array([0.0, 0.0, 2.0, -12.0, 6.0, 0.5, 1.0, 0.0])  # N·m the model says
TRUE = np.array([0.3, -0.3, 3.5, -14.0, 5.0, 0.5, 2.0, -1.0])  # N·m the load needs


def _still(t: float, effort: np.ndarray) -> Snapshot:
    """The joints at rest at Q at time t (s), the drives applying ``effort`` (N·m)."""
    return Snapshot(t, Q.copy(), np.zeros(8), effort, np.zeros(8, dtype=np.int32), Pose2D())


def _controller() -> FnnEkf:
    terms = ModelTerms(gravity=lambda q: NOMINAL[2:],
                       inverse_dynamics=lambda pose, q, v, dv: NOMINAL.copy())
    c = make_controller(JOINTS, TrackingOptions(gains=GAINS, kind="fnn_ekf_ff"), terms,
                        (0.1, 0.5), "digest", inertia=INERTIA, period_s=PERIOD)
    assert isinstance(c, FnnEkf)
    return c


def test_the_network_learns_the_model_error_not_the_whole_load() -> None:
    """At rest the drive applies what the load needs (TRUE); the controller's own terms
    give NOMINAL + robust; the network must supply the rest, TRUE − NOMINAL − robust."""
    c = _controller()
    ref = Sample(q=Q + OFFSET, v=np.zeros(8), a=np.zeros(8))
    for k in range(200):  # the first 10 cycles the brakes still hold the load: no effort
        effort = TRUE.copy() if k >= 10 else np.zeros(8)
        out = c.update(_still(k * PERIOD, effort), ref, PERIOD)
    robust, ff = out.terms["robust"], out.terms["feedforward"]
    assert np.abs(robust).min() > 0.1 and np.array_equal(ff, NOMINAL)  # both in play
    residual = TRUE - NOMINAL - robust
    np.testing.assert_allclose(out.terms["fnn"], residual, atol=0.02)
    assert c.fallbacks == 0


def test_a_missed_cycle_is_not_learnt_across() -> None:
    """A cycle missed (2 periods between samples) is a gap: the pair spanning it is not
    learnt; the next regular pair is."""
    c = _controller()
    ref = Sample(q=Q + OFFSET, v=np.zeros(8), a=np.zeros(8))
    c.update(_still(0.0, TRUE.copy()), ref, PERIOD)
    c.update(_still(PERIOD, TRUE.copy()), ref, PERIOD)
    assert c.fnn is not None
    learnt = c.fnn.counters["samples"]
    c.update(_still(3 * PERIOD, TRUE.copy()), ref, PERIOD)
    assert c.fnn.counters["samples"] == learnt
    c.update(_still(4 * PERIOD, TRUE.copy()), ref, PERIOD)
    assert c.fnn.counters["samples"] == learnt + 1


def test_every_rejected_update_is_counted_and_learning_goes_on() -> None:
    c = _controller()
    ref = Sample(q=Q + OFFSET, v=np.zeros(8), a=np.zeros(8))
    nan = np.full(8, math.nan)
    for k, effort in enumerate([TRUE, nan, TRUE, nan, TRUE, TRUE]):
        out = c.update(_still(k * PERIOD, effort.copy()), ref, PERIOD)
    assert c.fallbacks == 2
    assert c.fnn is not None and c.fnn.counters["rejected"] == 2
    assert np.isfinite(out.terms["fnn"]).all()


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_network_torque_stays_within_its_bound_both_ways(sign: float) -> None:
    """A load far beyond what the network may supply (fnn_limit 5 N·m): its torque
    saturates at the bound, on either side."""
    c = _controller()
    ref = Sample(q=Q + OFFSET, v=np.zeros(8), a=np.zeros(8))
    for k in range(30):
        out = c.update(_still(k * PERIOD, NOMINAL + sign * 50.0), ref, PERIOD)
    np.testing.assert_array_equal(out.terms["fnn"], np.full(8, sign * 5.0))


def _one_rule_network() -> Fnn:
    """One rule (the cap) at the one input the test uses: only its weights learn."""
    cfg = FnnConfig(max_rules=1)
    return Fnn(cfg, 2, 1, [-1.0, -1.0], [1.0, 1.0], ["x0", "x1"], ["y"], "digest")


@pytest.mark.parametrize("settled", [500, 5000])
def test_the_weight_filter_follows_a_changed_plant_after_a_long_time(settled: int) -> None:
    """``settled`` samples of target 2, then the plant changes to 5: within 300 samples
    (6 s at 50 Hz) the output is there. With a collapsed covariance (Q = 0, gain ≈ 1/n)
    it would have moved by less than a third of the way after 500 samples."""
    f = _one_rule_network()
    x = np.array([0.2, -0.4])
    for _ in range(settled):
        f.learn(x, [2.0])
    assert f.predict(x)[0] == pytest.approx(2.0, abs=1e-3)
    for _ in range(300):
        f.learn(x, [5.0])
    assert f.predict(x)[0] == pytest.approx(5.0, abs=0.05)
    assert f.rules == 1 and f.counters["rejected"] == 0


@pytest.mark.parametrize("latency", [0, 1, 2])
def test_each_training_pair_holds_the_effort_its_command_produced(
        latency: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the driver's command latency L (cycles), cycle k trains θ of cycle k − 1 − L
    on the efforts measured at k − 1 and k: on CAN (L = 1) those of the command computed
    two cycles before, as on MuJoCo (L = 0) those of the one before."""
    terms = ModelTerms(gravity=lambda q: NOMINAL[2:],
                       inverse_dynamics=lambda pose, q, v, dv: NOMINAL.copy())
    c = make_controller(JOINTS, TrackingOptions(gains=GAINS, kind="fnn_ekf_ff"), terms,
                        (0.1, 0.5), "digest", inertia=INERTIA, period_s=PERIOD,
                        command_latency=latency)
    assert isinstance(c, FnnEkf)
    pairs: list[tuple[np.ndarray, np.ndarray]] = []
    real = c.fnn.learn

    def spy(theta: np.ndarray, target: np.ndarray) -> object:
        pairs.append((theta.copy(), target.copy()))
        return real(theta, target)

    monkeypatch.setattr(c.fnn, "learn", spy)
    thetas, others, efforts = [], [], []
    for k in range(8):
        efforts.append(np.full(8, float(k)))
        ref = Sample(q=Q + OFFSET * (1 + k), v=np.zeros(8), a=np.zeros(8))  # θ differs a cycle
        out = c.update(_still(k * PERIOD, efforts[-1]), ref, PERIOD)
        assert c.theta is not None
        thetas.append(c.theta.copy())
        others.append(out.terms["robust"] + out.terms["feedforward"])
    assert len(pairs) == 8 - 1 - latency  # none before the first command's effort is seen
    for i, (theta, target) in enumerate(pairs):
        k = i + 1 + latency  # the cycle that trained it
        j = k - 1 - latency  # the cycle whose command produced efforts k − 1 and k
        np.testing.assert_array_equal(theta, thetas[j])
        np.testing.assert_allclose(target, 0.5 * (efforts[k - 1] + efforts[k]) - others[j],
                                   rtol=0, atol=1e-12)
