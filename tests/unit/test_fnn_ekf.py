"""The weight KF and the premise EKFs, alone and inside the network."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmmd.fnn import Fnn, FnnConfig
from wmmd.fnn.ekf import (
    bound_variances,
    decoupled_premise_gain,
    downdate_blocks,
    firing_scale,
    global_premise_step,
    weight_step,
)
from wmmd.fnn.network import firing, premise_gradients, premise_jacobian


def _net(cfg: FnnConfig, r: int, m: int) -> Fnn:
    return Fnn(cfg, r, m, [-1.0] * r, [1.0] * r, [f"x{i}" for i in range(r)],
               [f"y{i}" for i in range(m)], "digest")


def test_weight_kf_recovers_known_weights_of_fixed_centre_network() -> None:
    rng = np.random.default_rng(1)
    u, r, m = 6, 2, 3
    C = rng.uniform(-1, 1, (u, r))
    S = np.full((u, r), 0.6)
    W_true = rng.normal(scale=5.0, size=(m, u))
    W, P = np.zeros((m, u)), np.eye(u) * 100.0
    for _ in range(3000):
        phi, _ = firing(rng.uniform(-1, 1, r), C, S)
        W, P = weight_step(W, P, phi, W_true @ phi - W @ phi, r=1e-4, q=0.0, p_max=1e4)
    np.testing.assert_allclose(W, W_true, atol=1e-6)
    np.testing.assert_array_equal(P, P.T)


def test_decoupled_equals_global_for_one_rule() -> None:
    rng = np.random.default_rng(2)
    r, m = 3, 2
    C, S = rng.uniform(-1, 1, (1, r)), rng.uniform(0.5, 1, (1, r))
    W = rng.normal(size=(m, 1))
    z, e = rng.uniform(-1, 1, r), rng.normal(size=m)
    P0 = np.diag(rng.uniform(0.01, 0.1, 2 * r))
    phi, a = firing(z, C, S)
    step, v = decoupled_premise_gain(P0[None], premise_gradients(phi, a, S), W, e, r=0.5)
    P_dec = P0[None].copy()
    downdate_blocks(P_dec, v, q=1e-5, p_max=1.0, work=np.empty_like(P_dec))
    delta_glob, P_glob = global_premise_step(np.hstack([C, S]).ravel(), P0,
                                             premise_jacobian(z, C, S, W), e, 0.5, 1e-5, 1.0)
    np.testing.assert_allclose(np.hstack([C, S]).ravel() + step.ravel(), delta_glob, rtol=1e-12)
    np.testing.assert_allclose(P_dec[0], P_glob, rtol=1e-10, atol=1e-14)


def test_downdate_keeps_symmetry_psd_and_variance_bound() -> None:
    rng = np.random.default_rng(3)
    u, r, m = 4, 3, 2
    A = rng.normal(size=(u, 2 * r, 2 * r))
    P = A @ A.transpose(0, 2, 1)
    P = 0.5 * (P + P.transpose(0, 2, 1))
    C, S = rng.uniform(-1, 1, (u, r)), rng.uniform(0.5, 1.0, (u, r))
    W = rng.normal(size=(m, u))
    for _ in range(50):
        phi, a = firing(rng.uniform(-1, 1, r), C, S)
        _, v = decoupled_premise_gain(P, premise_gradients(phi, a, S), W, rng.normal(size=m),
                                      r=1e-3)
        downdate_blocks(P, v, q=1e-6, p_max=0.5, work=np.empty_like(P))
        np.testing.assert_array_equal(P, P.transpose(0, 2, 1))
        assert np.diagonal(P, axis1=1, axis2=2).max() <= 0.5 + 1e-12
        assert np.linalg.eigvalsh(P).min() > -1e-9


@pytest.mark.parametrize("mode", ["decoupled", "global"])
def test_premise_ekf_recovers_shifted_centres(mode: str) -> None:
    """Weights right, centres off: the premise EKF alone moves the centres back."""
    rng = np.random.default_rng(4)
    cfg = FnnConfig(premise_mode=mode, max_rules=3, e_max=1e9, e_min=1e9, r_premise=1e-3,
                    q_premise=0.0, p0_centre=1e-2, p0_width=1e-6, p0_weight=1e-12, q_weight=0.0)
    f = _net(cfg, 2, 1)
    C_true = np.array([[-0.5, -0.5], [0.5, 0.0], [0.0, 0.6]])
    W_true = np.array([[2.0, -1.5, 1.0]])
    for c, w in zip(C_true + 0.1, W_true.T, strict=True):
        f._append_rule(c, np.full(2, 0.6), w)
    S = np.full((3, 2), 0.6)
    for _ in range(2000):
        x = rng.uniform(-1, 1, 2)
        f.learn(x, W_true @ firing(x, C_true, S)[0])
    assert np.abs(f.C - C_true).max() < 5e-3  # from 0.1 off


def _state(f: Fnn) -> list[np.ndarray]:
    return [a.copy() for a in (f.C, f.S, f.W, f.P_weight, f.P_premise, f.window.z, f.window.t)]


@pytest.mark.parametrize("x, t", [([np.nan, 0.0], [1.0]), ([0.0, np.inf], [1.0]),
                                  ([0.0, 0.0], [np.nan]), ([0.3, 0.3], [1e308])])
def test_non_finite_step_rejected_with_no_state_change(x, t) -> None:
    f = _net(FnnConfig(max_rules=2, gf_window=4, cap_policy="stop"), 2, 1)
    f.learn([0.0, 0.0], [1.0])
    f.learn([0.9, 0.9], [5.0])
    before, counters = _state(f), dict(f.counters)
    result = f.learn(x, t)
    assert result.rejected
    for a, b in zip(before, _state(f), strict=True):
        np.testing.assert_array_equal(a, b)
    assert f.counters["rejected"] == counters["rejected"] + 1
    assert f.counters["samples"] == counters["samples"]


def test_learns_smooth_2d_function_with_bounded_rules() -> None:
    """sin(2x)·cos(y) + y/2 on [-1, 1]²: RMSE < 0.05 (range ±1.5) with at most 20 rules."""
    rng = np.random.default_rng(5)
    cfg = FnnConfig(e_min=0.01, d_floor=0.2, beta=0.995, gamma=0.995, r_weight=0.01,
                    r_premise=0.01)
    f = _net(cfg, 2, 1)

    def target(x: np.ndarray) -> np.ndarray:
        return np.array([np.sin(2 * x[0]) * np.cos(x[1]) + 0.5 * x[1]])

    for _ in range(4000):
        x = rng.uniform(-1, 1, 2)
        f.learn(x, target(x))
    X = rng.uniform(-1, 1, (500, 2))
    err = np.array([f.predict(x) - target(x) for x in X])
    assert 3 <= f.rules <= 20
    assert np.sqrt(np.mean(err**2)) < 0.05
    assert f.stats()["rejected"] == 0


@pytest.mark.parametrize("mode", ["weights_kf", "gradient"])
def test_baseline_learning_modes(mode: str) -> None:
    """weights_kf leaves premises where growth put them; both baselines reduce the error."""
    rng = np.random.default_rng(6)
    cfg = FnnConfig(parameter_learning=mode, max_rules=4, e_max=1e9, e_min=1e9,
                    gd_rate_weight=0.2, gd_rate_premise=1e-3)
    f = _net(cfg, 2, 1)
    for c in ([-0.5, -0.5], [0.5, 0.5], [-0.5, 0.5], [0.5, -0.5]):
        f._append_rule(np.array(c), np.full(2, 0.7), np.zeros(1))
    C0, S0 = f.C.copy(), f.S.copy()

    def target(x: np.ndarray) -> np.ndarray:
        return np.array([x[0] - 0.5 * x[1]])

    X = rng.uniform(-1, 1, (300, 2))
    before = np.mean([(f.predict(x) - target(x)) ** 2 for x in X])
    for _ in range(3000):
        x = rng.uniform(-1, 1, 2)
        f.learn(x, target(x))
    after = np.mean([(f.predict(x) - target(x)) ** 2 for x in X])
    assert after < 0.2 * before  # 4 fixed-width Gaussians: the linear target is not exact
    if mode == "weights_kf":
        np.testing.assert_array_equal(f.C, C0)
        np.testing.assert_array_equal(f.S, S0)
    else:
        assert not np.array_equal(f.C, C0)


def test_global_step_without_a_positive_definite_innovation_proposes_nan() -> None:
    """A covariance gone indefinite (A = G P Gᵀ + R not positive definite): the proposed
    parameters are all NaN, of their shape, and P is handed back as it was, so that the
    network's finiteness check rejects the step."""
    rng = np.random.default_rng(7)
    r, m = 2, 2
    C, S, W = rng.uniform(-1, 1, (1, r)), np.full((1, r), 0.5), rng.normal(size=(m, 1)) + 3.0
    z = C[0] + 0.2
    delta = np.hstack([C, S]).ravel()
    P = -np.eye(2 * r) * 1e3
    new, P_new = global_premise_step(delta, P, premise_jacobian(z, C, S, W),
                                     rng.normal(size=m), r=1e-3, q=1e-6, p_max=1.0)
    assert new.shape == delta.shape and np.isnan(new).all()
    assert P_new is P


def _over_bound() -> np.ndarray:
    """Two 2×2 covariance blocks: block 0's first variance (4) over the bound 0.5."""
    return np.array([[[4.0, 1.0], [1.0, 0.25]], [[0.1, 0.05], [0.05, 0.2]]])


def _bounded(P: np.ndarray) -> np.ndarray:
    """What bounding to 0.5 must give: only block 0's first row and column scaled."""
    out = P.copy()
    d = np.sqrt(0.5 / 4.0)
    out[0, 0, 0] = 0.5
    out[0, 0, 1] = out[0, 1, 0] = 1.0 * d
    return out


def test_variance_bound_scales_only_what_exceeds_it() -> None:
    P = _over_bound()
    np.testing.assert_allclose(bound_variances(P, 0.5), _bounded(P), rtol=1e-15)
    np.testing.assert_allclose(bound_variances(P[0], 0.5), _bounded(P)[0], rtol=1e-15)
    within = P[1]
    assert bound_variances(within, 0.5) is within  # within the bound: untouched
    blocks = P.copy()
    downdate_blocks(blocks, np.zeros((2, 2)), q=0.0, p_max=0.5, work=np.empty_like(blocks))
    np.testing.assert_allclose(blocks, _bounded(P), rtol=1e-15)


def test_weight_step_holds_the_variance_bound() -> None:
    P = np.diag([1e4, 1.0])
    _, P_new = weight_step(np.zeros((1, 2)), P, np.array([0.0, 1.0]), np.ones(1), r=1.0,
                           q=10.0, p_max=1e4)
    assert P_new[0, 0] == pytest.approx(1e4)  # 1e4 + Q, scaled back to the bound
    assert P_new[1, 1] == pytest.approx(0.5 + 10.0)  # downdated, + Q, within the bound


def test_firing_scale_normalises_to_the_most_excited_rule() -> None:
    np.testing.assert_array_equal(firing_scale(np.array([0.5, 0.25, 0.0])), [1.0, 0.5, 0.0])
    np.testing.assert_array_equal(firing_scale(np.zeros(3)), np.zeros(3))


def _premise_block(f: Fnn, j: int) -> np.ndarray:
    if f.config.premise_mode == "decoupled":
        return np.asarray(f.P_premise[j])
    n = 2 * f.n_inputs
    return np.asarray(f.P_premise[n * j:n * (j + 1), n * j:n * (j + 1)])


def _two_distant_rules(scaled: bool, mode: str) -> Fnn:
    """Rules at x = −0.9 and 0.9, narrowed to σ = 0.1: one never fires where the other does."""
    f = _net(FnnConfig(q_firing_scaled=scaled, premise_mode=mode), 1, 1)
    f.learn([-0.9], [1.0])
    assert f.learn([0.9], [5.0]).added
    f.S[:] = 0.1
    return f


@pytest.mark.parametrize("mode", ["decoupled", "global"])
def test_a_rule_not_fired_keeps_its_covariance_with_q_scaled_by_firing(mode: str) -> None:
    """2000 samples (40 s at 50 Hz) at rule 1 alone (rule 0's φ ≈ 1e-141): scaled, rule 0's
    covariance stays where it was; unscaled, each variance grows by Q every sample. Rule 1,
    the excited one, gets the full Q either way."""
    nets = {flag: _two_distant_rules(flag, mode) for flag in (False, True)}
    before = nets[True].P_weight[0, 0], _premise_block(nets[True], 0).copy()
    for f in nets.values():
        for _ in range(2000):
            f.learn([0.9], [5.0])
    scaled, unscaled = nets[True], nets[False]
    assert scaled.P_weight[0, 0] == pytest.approx(before[0], rel=0, abs=1e-12)
    np.testing.assert_allclose(_premise_block(scaled, 0), before[1], rtol=0, atol=1e-12)
    assert unscaled.P_weight[0, 0] == pytest.approx(before[0] + 2000 * 1e-3)
    assert np.diag(_premise_block(unscaled, 0)) == pytest.approx(
        np.diag(before[1]) + 2000 * 1e-6)
    assert scaled.P_weight[1, 1] == unscaled.P_weight[1, 1]
    np.testing.assert_array_equal(_premise_block(scaled, 1), _premise_block(unscaled, 1))


def test_q_scaled_by_firing_changes_nothing_for_a_single_rule() -> None:
    """One rule is always the most excited: it gets the full Q, the state is bit-identical."""
    rng = np.random.default_rng(7)
    xs = rng.uniform(-0.5, 0.5, (300, 2))
    nets = [_net(FnnConfig(max_rules=1, q_firing_scaled=flag), 2, 2) for flag in (False, True)]
    for f in nets:
        for x in xs:
            f.learn(x, [np.sin(x[0]), x[1] ** 2])
    for name, arr in nets[0]._arrays().items():
        np.testing.assert_array_equal(nets[1]._arrays()[name], arr, err_msg=name)


def _downdate_reference(P: np.ndarray, v: np.ndarray, q: np.ndarray, p_max: float
                        ) -> np.ndarray:
    """P_j − v_j v_jᵀ + q_j I, then D_j P_j D_j with D_j = diag(√min(1, p_max/P_j,aa)),
    block by block and entry by entry as written (Eq. 50 with the variance bound)."""
    out = P.copy()
    u, n = v.shape
    for j in range(u):
        for a in range(n):
            for b in range(n):
                out[j, a, b] = P[j, a, b] - v[j, a] * v[j, b]
            out[j, a, a] += q[j]
        d = [math.sqrt(min(1.0, p_max / out[j, a, a])) for a in range(n)]
        for a in range(n):
            for b in range(n):
                out[j, a, b] *= d[a] * d[b]
    return out


@pytest.mark.parametrize("p_max", [100.0, 3.0, 0.05], ids=["none over", "some over", "all over"])
def test_downdate_equals_the_blockwise_reference_bit_for_bit(p_max: float) -> None:
    rng = np.random.default_rng(7)
    u, n = 5, 4
    A = rng.normal(size=(u, n, n))
    P = A @ A.transpose(0, 2, 1) * (0.3 + 0.4 * np.arange(u))[:, None, None]
    P = 0.5 * (P + P.transpose(0, 2, 1))
    v, q = 0.1 * rng.normal(size=(u, n)), rng.uniform(0.0, 1e-3, u)
    expected = _downdate_reference(P, v, q, p_max)
    work = np.full_like(P, np.nan)  # scratch only: what it held does not matter
    downdate_blocks(P, v, q, p_max, work)
    np.testing.assert_array_equal(P, expected)
