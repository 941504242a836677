"""The FNN forward pass and its analytic premise Jacobian."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wmmd.fnn import Fnn, FnnConfig
from wmmd.fnn.network import firing, normalise, output, premise_jacobian


def _random_net(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u, r, m = rng.integers(1, 7), rng.integers(1, 6), rng.integers(1, 4)
    z = rng.uniform(-1, 1, r)
    C = rng.uniform(-1, 1, (u, r))
    S = rng.uniform(0.3, 1.5, (u, r))
    W = rng.normal(size=(m, u))
    return z, C, S, W


@pytest.mark.parametrize("seed", range(12))
def test_jacobian_matches_central_differences(seed: int) -> None:
    z, C, S, W = _random_net(seed)
    u, r = C.shape
    J = premise_jacobian(z, C, S, W)
    h = 1e-6
    for j in range(u):
        for k in range(2 * r):
            plus_C, plus_S, minus_C, minus_S = C.copy(), S.copy(), C.copy(), S.copy()
            if k < r:
                plus_C[j, k] += h
                minus_C[j, k] -= h
            else:
                plus_S[j, k - r] += h
                minus_S[j, k - r] -= h
            y_plus = output(W, firing(z, plus_C, plus_S)[0])
            y_minus = output(W, firing(z, minus_C, minus_S)[0])
            numeric = (y_plus - y_minus) / (2 * h)
            np.testing.assert_allclose(J[:, j * 2 * r + k], numeric, rtol=1e-6, atol=1e-8)


def test_rule_fires_one_at_its_centre_and_decays_as_gaussian() -> None:
    C = np.array([[0.2, -0.4]])
    S = np.array([[0.5, 0.25]])
    phi, _ = firing(np.array([0.2, -0.4]), C, S)
    assert phi[0] == pytest.approx(1.0)
    phi, _ = firing(np.array([0.7, -0.4]), C, S)  # one width away in dimension 0
    assert phi[0] == pytest.approx(np.exp(-1.0))
    phi, _ = firing(np.array([0.7, -0.15]), C, S)  # one width away in both: product T-norm
    assert phi[0] == pytest.approx(np.exp(-2.0))


def test_output_is_weighted_sum_of_firings() -> None:
    W = np.array([[1.0, 2.0], [-3.0, 0.5]])
    phi = np.array([0.25, 0.5])
    np.testing.assert_allclose(output(W, phi), [1.25, -0.5])


def test_normalise_maps_range_to_unit_box_and_clips() -> None:
    low, high = np.array([0.0, -10.0]), np.array([2.0, 10.0])
    np.testing.assert_allclose(normalise(low, low, high, 5.0), [-1.0, -1.0])
    np.testing.assert_allclose(normalise(high, low, high, 5.0), [1.0, 1.0])
    np.testing.assert_allclose(normalise(np.array([1.0, 0.0]), low, high, 5.0), [0.0, 0.0])
    np.testing.assert_allclose(normalise(np.array([100.0, 0.0]), low, high, 5.0), [5.0, 0.0])


def _net(cfg: FnnConfig | None = None, r: int = 2, m: int = 2) -> Fnn:
    return Fnn(cfg or FnnConfig(), r, m, [-1.0] * r, [1.0] * r,
               [f"x{i}" for i in range(r)], [f"y{i}" for i in range(m)], "model-digest")


def test_predict_of_non_finite_input_is_zero_and_counted() -> None:
    f = _net()
    f.learn([0.1, 0.2], [3.0, 4.0])
    before = f.predict([0.1, 0.2]).copy()
    assert np.all(f.predict([np.nan, 0.0]) == 0.0)
    assert np.all(f.predict([np.inf, 0.0]) == 0.0)
    assert f.stats()["nonfinite_inputs"] == 2
    np.testing.assert_array_equal(f.predict([0.1, 0.2]), before)


def test_wrong_input_shape_is_an_error() -> None:
    f = _net()
    with pytest.raises(ValueError, match="shape"):
        f.predict([0.0, 0.0, 0.0])


finite = st.floats(min_value=-1e12, max_value=1e12, allow_nan=False)
samples = st.lists(st.tuples(st.tuples(finite, finite), st.tuples(finite, finite)),
                   min_size=1, max_size=25)


@settings(max_examples=60, deadline=None)
@given(samples, st.tuples(finite, finite), st.sampled_from(["decoupled", "global"]))
def test_output_finite_for_any_finite_input_after_any_updates(seq, probe, mode) -> None:
    f = _net(FnnConfig(premise_mode=mode, max_rules=5, gf_window=8, e_min=0.0, d_floor=0.0))
    for x, t in seq:
        f.learn(list(x), list(t))
        assert np.isfinite(f.predict(list(x))).all()
    assert np.isfinite(f.predict(list(probe))).all()
    assert np.isfinite(f.P_weight).all() and np.isfinite(f.P_premise).all()
