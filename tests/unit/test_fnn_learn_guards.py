"""What one :meth:`Fnn.learn` step reports and the guards around its filter step.

Written for the survivors of the mutation run over ``Fnn.learn`` and ``Fnn._filter_step``
(docs/mutation.md): each step reports what it did, a target too large to square is refused
quietly, the bounds on weights and centres hold on both sides, each learning mode takes its
own step and a finite one is never counted as rejected, and a non-finite proposal (from a
covariance gone indefinite) is rejected with nothing written.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from wmmd.fnn import Fnn, FnnConfig, LearnResult

GROW = FnnConfig(e_max=0.5, e_min=0.5, d_max=0.5, d_floor=0.5, gf_window=16, max_rules=4)
"""Growth whenever ‖e‖ > 0.5 and d_min > 0.5 (normalised units), GF permitting."""


def _net(cfg: FnnConfig, m: int = 1) -> Fnn:
    """A network with one input on [-1, 1] (normalised units equal raw ones)."""
    return Fnn(cfg, 1, m, [-1.0], [1.0], ["x"], [f"y{k}" for k in range(m)], "digest")


def _flags(r: LearnResult) -> tuple[bool, bool, bool]:
    return r.added, r.replaced, r.rejected


def _state(f: Fnn) -> list[np.ndarray]:
    return [a.copy() for a in (f.C, f.S, f.W, f.P_weight, f.P_premise, f.window.z, f.window.t)]


def test_a_sample_of_the_wrong_shape_names_what_is_wrong() -> None:
    f = _net(FnnConfig(), m=2)
    with pytest.raises(ValueError, match=r"^x must have shape \(1,\), got \(2,\)$"):
        f.learn([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"^target must have shape \(2,\), got \(1,\)$"):
        f.learn([0.0], [1.0])
    assert f.rules == 0 and f.counters["samples"] == 0


def test_each_step_reports_what_it_did_and_its_a_priori_error() -> None:
    """First sample: a rule, no error known yet (0). A filter step: the error before it,
    ‖target − y‖. A growth step: a rule, and the error that made it."""
    f = _net(GROW, m=2)
    assert f.learn([0.0], [1.0, -2.0]) == LearnResult(added=True, error_norm=0.0)
    before = f.predict([0.1])
    result = f.learn([0.1], [1.5, -1.0])
    assert _flags(result) == (False, False, False)
    assert result.error_norm == pytest.approx(np.linalg.norm([1.5, -1.0] - before))
    before = f.predict([0.9])
    result = f.learn([0.9], [4.0, 3.0])
    assert _flags(result) == (True, False, False)
    assert result.error_norm == pytest.approx(np.linalg.norm([4.0, 3.0] - before))
    assert f.rules == 2 and f.counters["samples"] == 3


@pytest.mark.parametrize("x, target", [([np.nan], [1.0]), ([0.2], [np.inf]), ([0.2], [1e200])])
def test_a_sample_without_a_finite_error_is_refused_quietly(x, target) -> None:
    """A non-finite sample, or a target whose squared error overflows (1e200): rejected,
    counted, no error reported (0), nothing written, and no numpy warning on the way."""
    f = _net(FnnConfig())
    f.learn([0.0], [1.0])
    before = _state(f)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = f.learn(x, target)
    assert result == LearnResult(rejected=True, error_norm=0.0)
    for a, b in zip(before, _state(f), strict=True):
        np.testing.assert_array_equal(a, b)
    assert f.counters["rejected"] == 1 and f.counters["samples"] == 1


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_weight_filter_keeps_every_weight_within_its_bound(sign: float) -> None:
    """A target 5× what one rule's weight may reach (weight_bound 1): the filter's steps push
    the weight out, the bound holds it at ±1 on either side."""
    f = _net(FnnConfig(max_rules=1, weight_bound=1.0))
    for _ in range(20):
        assert not f.learn([0.0], [sign * 5.0]).rejected
    assert np.abs(f.W).max() <= 1.0
    assert f.predict([0.0])[0] == pytest.approx(sign * 1.0)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_premise_filter_keeps_every_centre_within_its_bound(sign: float) -> None:
    """A rule placed at 0.9 with centre_bound 0.5: its first filter step brings the centre
    within the bound, on either side, and the later ones keep it there."""
    f = _net(FnnConfig(max_rules=1, centre_bound=0.5))
    f.learn([sign * 0.9], [1.0])
    for k in range(10):
        assert not f.learn([sign * 0.9], [1.0 + 0.1 * k]).rejected
        assert np.abs(f.C).max() <= 0.5


def test_gradient_learning_takes_a_gradient_step_not_a_filter_step() -> None:
    """parameter_learning="gradient": the weight moves by η·e·φ (η = gd_rate_weight)."""
    f = _net(FnnConfig(parameter_learning="gradient", max_rules=1, gd_rate_weight=0.05))
    f.learn([0.0], [5.0])
    phi = float(np.exp(-((0.3 - f.C[0, 0]) / f.S[0, 0]) ** 2))
    w, e = f.W[0, 0], 1.0 - f.predict([0.3])[0]
    assert not f.learn([0.3], [1.0]).rejected
    assert f.W[0, 0] == pytest.approx(w + 0.05 * e * phi, rel=1e-12)


@pytest.mark.parametrize("cfg", [
    FnnConfig(max_rules=1),
    FnnConfig(max_rules=1, premise_mode="global"),
    FnnConfig(max_rules=1, parameter_learning="weights_kf"),
    FnnConfig(max_rules=1, parameter_learning="gradient"),
], ids=["ekf", "ekf-global", "weights_kf", "gradient"])
def test_a_finite_step_of_every_learning_mode_is_kept_and_not_counted_as_rejected(cfg) -> None:
    f = _net(cfg)
    f.learn([0.0], [1.0])
    for k in range(1, 20):
        w = f.W.copy()
        assert not f.learn([0.05 * k], [2.0]).rejected
        assert not np.array_equal(f.W, w)
    assert f.counters["rejected"] == 0 and f.counters["samples"] == 20


def _broken_global() -> Fnn:
    """Global premise EKF whose covariance has gone indefinite (−I): the innovation
    covariance is not positive definite and the step proposes NaN."""
    f = _net(FnnConfig(max_rules=1, premise_mode="global"))
    f.learn([0.0], [5.0])
    f.P_premise = -np.eye(2)
    return f


def _broken_weights_kf() -> Fnn:
    """Weight KF alone whose covariance has gone indefinite far beyond its bound: the
    downdate overflows."""
    f = _net(FnnConfig(max_rules=1, parameter_learning="weights_kf"))
    f.learn([0.0], [5.0])
    f.P_weight = np.array([[-1e200]])
    return f


@pytest.mark.parametrize("make", [_broken_global, _broken_weights_kf],
                         ids=["ekf-global", "weights_kf"])
def test_a_non_finite_proposal_is_rejected_with_nothing_written(make) -> None:
    f = make()
    before, e_norm = _state(f), float(np.linalg.norm(1.0 - f.predict([0.3])))
    with np.errstate(over="ignore", invalid="ignore"):
        result = f.learn([0.3], [1.0])
    assert _flags(result) == (False, False, True)
    assert result.error_norm == pytest.approx(e_norm)
    for a, b in zip(before, _state(f), strict=True):
        np.testing.assert_array_equal(a, b)
    assert f.counters["rejected"] == 1 and f.counters["samples"] == 1
