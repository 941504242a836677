"""Growth criteria, the generalisation factor, the rule cap and the configuration."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from wmmd.fnn import Fnn, FnnConfig, FnnConfigError
from wmmd.fnn.growth import (
    distance_criterion,
    distance_threshold,
    error_criterion,
    error_threshold,
    generalisation_factor,
)


def _net(cfg: FnnConfig, r: int = 2, m: int = 1) -> Fnn:
    return Fnn(cfg, r, m, [-1.0] * r, [1.0] * r, [f"x{i}" for i in range(r)],
               [f"y{i}" for i in range(m)], "digest")


def test_error_threshold_decays_to_floor() -> None:
    cfg = FnnConfig(e_max=2.0, e_min=0.1, beta=0.5)
    assert error_threshold(0, cfg) == 2.0
    assert error_threshold(3, cfg) == 0.25
    assert error_threshold(100, cfg) == 0.1


def test_error_criterion_accepts_above_and_refuses_at_threshold() -> None:
    cfg = FnnConfig(e_max=2.0, e_min=0.1, beta=0.5)
    assert not error_criterion(0.25, 3, cfg)
    assert error_criterion(0.2501, 3, cfg)
    assert not error_criterion(0.1, 1000, cfg)
    assert error_criterion(0.1001, 1000, cfg)


def test_distance_criterion_accepts_above_and_refuses_at_threshold() -> None:
    cfg = FnnConfig(d_max=1.0, d_floor=0.2, gamma=0.5)
    assert distance_threshold(1, cfg) == 0.5
    assert not distance_criterion(0.5, 1, cfg)
    assert distance_criterion(0.5001, 1, cfg)
    assert not distance_criterion(0.2, 50, cfg)
    assert distance_criterion(0.2001, 50, cfg)


def test_gf_is_one_when_rules_span_targets_and_zero_when_orthogonal() -> None:
    H = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    assert generalisation_factor(H, H @ np.array([[2.0], [-1.0]]), 1e-4) == pytest.approx(1.0)
    assert generalisation_factor(H, np.array([[0.0], [0.0], [1.0], [3.0]]), 1e-4) == 0.0
    D = np.array([[1.0], [0.0], [1.0], [0.0]])  # half its energy in span(H)
    assert generalisation_factor(H, D, 1e-4) == pytest.approx(0.5)


def test_gf_sums_error_reduction_ratios_over_outputs() -> None:
    H = np.array([[1.0], [0.0]])
    D = np.array([[1.0, 0.0], [0.0, 1.0]])  # output 0 explained, output 1 not
    assert generalisation_factor(H, D, 1e-4) == pytest.approx(0.5)


def test_gf_drops_columns_of_negligible_firing_and_dependent_columns() -> None:
    H = np.array([[1.0, 1e-6, 1.0], [0.0, 0.0, 0.0], [0.0, 1e-6, 0.0]])
    D = np.array([[0.0], [0.0], [1.0]])
    # the second column would explain D exactly, but it never fires over the window
    assert generalisation_factor(H, D, 1e-4) == pytest.approx(0.0, abs=1e-12)
    assert generalisation_factor(H, D, 1e-12) == pytest.approx(1.0)


def test_gf_with_the_mean_removed_ignores_a_constant_offset() -> None:
    H = np.ones((4, 1))
    D = 5.0 + np.array([[1.0], [-1.0], [0.0], [0.0]])  # an offset and a zero-mean part
    assert generalisation_factor(H, D, 1e-4) == pytest.approx(100.0 / 102.0)
    assert generalisation_factor(H, D, 1e-4, mean_removed=True) == pytest.approx(0.0)


def test_gf_mean_removed_lets_a_network_grow_under_an_offset() -> None:
    """Seven samples at one rule's centre, target 10 (an offset), then one far off, 10.5:
    on raw targets the offset the rule explains keeps GF at 0.87 > k_gf = 0.5."""
    added = {}
    for flag in (False, True):
        f = _net(FnnConfig(**{**GROW, "k_gf": 0.5, "gf_mean_removed": flag}))
        for _ in range(7):
            f.learn([0.0, 0.0], [10.0])
        added[flag] = f.learn([0.9, 0.0], [10.5]).added
        assert f.stats()["last_gf"] == pytest.approx(0.115 if flag else 0.874, abs=0.01)
    assert added == {False: False, True: True}


def _one_rule(cfg: FnnConfig) -> Fnn:
    f = _net(cfg)
    f.learn([0.0, 0.0], [0.0])
    assert f.rules == 1
    return f


GROW: dict[str, Any] = {"e_max": 0.5, "e_min": 0.5, "d_max": 0.5, "d_floor": 0.5, "k_gf": 0.9,
        "gf_window": 16, "max_rules": 4}


def test_rule_added_when_all_three_criteria_hold() -> None:
    f = _one_rule(FnnConfig(**GROW))
    result = f.learn([0.9, 0.0], [2.0])
    assert result.added and f.rules == 2
    np.testing.assert_allclose(f.C[1], [0.9, 0.0])
    np.testing.assert_allclose(f.S[1], 1.2 * 0.9)  # k_0·d_min
    assert f.W[0, 1] == pytest.approx(2.0 - f.W[0, 0] * np.exp(-(0.9 / 0.5) ** 2))
    assert f.predict([0.9, 0.0])[0] == pytest.approx(2.0)


def test_rule_refused_when_error_small() -> None:
    f = _one_rule(FnnConfig(**GROW))
    assert not f.learn([0.9, 0.0], [0.4]).added  # ‖e‖ = 0.4 < k_e


def test_rule_refused_when_sample_inside_accommodation_boundary() -> None:
    f = _one_rule(FnnConfig(**GROW))
    assert not f.learn([0.45, 0.0], [5.0]).added  # d_min = 0.45 < k_d


def test_rule_refused_when_gf_above_threshold() -> None:
    # On raw targets (Eq. 41): GF = (φ·2)² / ((1 + φ²)·4) with φ = exp(−(0.9/0.5)²) ≈ 0.039,
    # about 1.5e-3
    raw = {**GROW, "gf_mean_removed": False}
    f = _one_rule(FnnConfig(**{**raw, "k_gf": 1e-3}))
    assert not f.learn([0.9, 0.0], [2.0]).added
    phi = np.exp(-(0.9 / 0.5) ** 2)
    assert f.stats()["last_gf"] == pytest.approx(phi**2 / (1 + phi**2))
    g = _one_rule(FnnConfig(**{**raw, "k_gf": 2e-3}))
    assert g.learn([0.9, 0.0], [2.0]).added


def test_gf_not_computed_unless_error_and_distance_hold() -> None:
    f = _one_rule(FnnConfig(**GROW))
    f.learn([0.45, 0.0], [5.0])
    f.learn([0.9, 0.0], [0.1])
    assert f.stats()["last_gf"] == -1.0


def _fill(policy: str) -> Fnn:
    f = _net(FnnConfig(**{**GROW, "max_rules": 2, "k_gf": 1.0, "cap_policy": policy}))
    for x, t in [([0.0, 0.0], 0.0), ([0.9, 0.0], 3.0), ([-0.9, 0.0], 4.0), ([0.0, 0.9], -5.0)]:
        f.learn(x, [t])
    return f


def test_cap_stop_stops_growing() -> None:
    f = _fill("stop")
    assert f.rules == 2
    assert f.stats()["rules_replaced"] == 0


def test_cap_replace_replaces_smallest_contribution() -> None:
    f = _fill("replace")
    assert f.rules == 2
    assert f.stats()["rules_replaced"] == 2
    assert any(np.allclose(c, [0.0, 0.9]) for c in f.C)


def test_config_from_mapping_defaults_and_values() -> None:
    cfg = FnnConfig.from_mapping({"max_rules": 32, "k_gf": 0.99, "e_min": 1}, "ctl.fnn")
    assert cfg.max_rules == 32 and cfg.k_gf == 0.99 and cfg.e_min == 1.0
    assert cfg.gf_window == FnnConfig().gf_window
    assert cfg.gf_mean_removed
    assert not FnnConfig.from_mapping({"gf_mean_removed": False}).gf_mean_removed


@pytest.mark.parametrize("mapping, message", [
    ({"max_rulez": 3}, r"ctl\.fnn\.max_rulez: unknown key"),
    ({"max_rules": 3.5}, r"ctl\.fnn\.max_rules: expected int, got float 3\.5"),
    ({"k_gf": "high"}, r"ctl\.fnn\.k_gf: expected float, got str 'high'"),
    ({"k_gf": True}, r"ctl\.fnn\.k_gf: expected float, got bool"),
    ({"gf_mean_removed": 1}, r"ctl\.fnn\.gf_mean_removed: expected bool, got int 1"),
    ({"gf_mean_removed": "yes"}, r"ctl\.fnn\.gf_mean_removed: expected bool, got str"),
    ({"max_rules": True}, r"ctl\.fnn\.max_rules: expected int, got bool"),
    ({"beta": 1.0}, r"ctl\.fnn\.beta: 1\.0 is out of range, expected a number in \(0, 1\)"),
    ({"k_overlap": 0.9}, r"ctl\.fnn\.k_overlap: .*expected a number > 1"),
    ({"cap_policy": "prune"}, r"ctl\.fnn\.cap_policy: 'prune' .*one of"),
    ({"r_weight": float("nan")}, r"ctl\.fnn\.r_weight: .*finite"),
    ({"max_rules": 300}, r"ctl\.fnn\.gf_window: 256 must exceed max_rules \(300\)"),
    ([1, 2], r"ctl\.fnn: expected a mapping"),
])
def test_config_rejects_bad_values_naming_the_key(mapping, message) -> None:
    with pytest.raises(FnnConfigError, match=message):
        FnnConfig.from_mapping(mapping, "ctl.fnn")


def test_add_rule_places_a_rule_as_growth_would_with_zero_weights() -> None:
    cfg = FnnConfig(max_rules=3, sigma_0=0.5, k_overlap=1.2, sigma_floor=0.05)
    net = Fnn(cfg, 2, 1, [0.0, -2.0], [4.0, 2.0], ["a", "b"], ["y"], "digest")
    net.add_rule([2.0, 0.0])  # the box's centre: z = (0, 0)
    net.add_rule([4.0, 2.0])  # its corner: z = (1, 1), √2 from the first centre
    np.testing.assert_array_equal(net.C, [[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(net.S, [[0.5, 0.5], [1.2 * np.sqrt(2.0)] * 2], rtol=1e-15)
    np.testing.assert_array_equal(net.W, np.zeros((1, 2)))
    np.testing.assert_array_equal(net.predict([3.0, 1.0]), [0.0])
    assert net.P_premise.shape == (2, 4, 4) and net.P_weight.shape == (2, 2)
    assert net.counters["rules_added"] == 2


def test_add_rule_refuses_a_non_finite_input_and_a_full_network() -> None:
    net = _net(FnnConfig(max_rules=1))
    with pytest.raises(ValueError, match="finite"):
        net.add_rule([np.nan, 0.0])
    net.add_rule([0.0, 0.0])
    with pytest.raises(ValueError, match="max_rules = 1"):
        net.add_rule([0.5, 0.5])
    assert net.rules == 1
