"""``wmmd bench loop --rules N``: the learning controller starts with N rules."""

from __future__ import annotations

import numpy as np
import pytest

from wmmd.bench.loop import bench_controller, bench_loop, spread_rules
from wmmd.fnn import Fnn, FnnConfig
from wmmd.options import DEFAULT_CONFIG, load_config


def test_the_bench_runs_with_the_rules_asked_for_and_reports_them() -> None:
    cfg = load_config(DEFAULT_CONFIG)
    result = bench_loop(cfg, period=None, cycles=25, switch_interval=None, busy_thread=False,
                        controller="fnn_ekf", rules=20)
    assert result["rules"] == 20  # the cap is 20: the network neither grew nor shrank
    assert result["cycles"] == 25 and result["controller"] == "fnn_ekf"


def test_without_rules_a_controller_that_does_not_learn_reports_none() -> None:
    result = bench_loop(load_config(DEFAULT_CONFIG), period=None, cycles=5,
                        switch_interval=None, busy_thread=False, controller="pd")
    assert result["rules"] is None


def test_rules_set_the_cap_of_the_configured_network() -> None:
    cfg = bench_controller(load_config(DEFAULT_CONFIG), None, 100)
    assert cfg.controller.fnn.max_rules == 100
    assert cfg.controller.kind == "fnn_ekf"


@pytest.mark.parametrize(("controller", "rules", "message"), [
    ("pd", 8, "--rules: needs a learning controller .* the controller is pd"),
    (None, 300, "--rules: 300 as controller.fnn.max_rules: gf_window: 256 must exceed"),
])
def test_rules_the_configuration_cannot_take_are_refused(controller: str | None, rules: int,
                                                         message: str) -> None:
    with pytest.raises(ValueError, match=message):
        bench_controller(load_config(DEFAULT_CONFIG), controller, rules)


def test_spread_rules_fills_the_input_box_the_same_way_every_time() -> None:
    def net() -> Fnn:
        return Fnn(FnnConfig(max_rules=16), 3, 2, [-2.0, 0.0, 5.0], [2.0, 1.0, 6.0],
                   ["a", "b", "c"], ["y", "z"], "digest")

    first, second = net(), net()
    spread_rules(first, 16)
    spread_rules(second, 16)
    assert first.rules == 16
    np.testing.assert_array_equal(first.C, second.C)
    assert np.abs(first.C).max() <= 1.0  # inside the box, normalised
    assert np.ptp(first.C, axis=0).min() > 1.0  # spread over it, not clustered
