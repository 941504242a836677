"""``wmmd bench windup`` (wmmd/bench/windup.py): rules left unexcited wind up, and what
that does when they are visited again."""

from __future__ import annotations

import json
import subprocess
import sys

from wmmd.bench.windup import CONFIG, RATE_HZ, bench

HOURS = 0.01
"""36 s away: 1800 samples, a few seconds of wall time per run."""


def test_the_unexcited_rule_winds_up_by_q_a_sample_unless_q_is_scaled_by_firing() -> None:
    result = bench(HOURS)
    assert result["samples_away"] == round(HOURS * 3600 * RATE_HZ)
    runs = {(r["q_firing_scaled"], r["hours_away"] > 0): r for r in result["runs"]}
    assert len(runs) == 4
    default, away = runs[False, False], runs[False, True]
    grown = away["p_weight_at_return"] - default["p_weight_at_return"]
    # nearly Q per sample away (the weight KF adds q_weight to every rule's variance)
    assert 0.5 * result["samples_away"] * CONFIG.q_weight < grown \
        <= result["samples_away"] * CONFIG.q_weight
    scaled, scaled_away = runs[True, False], runs[True, True]
    assert scaled_away["p_weight_at_return"] - scaled["p_weight_at_return"] < 0.5 * grown
    for r in result["runs"]:
        assert r["rules"] > 1 and r["rejected"] == 0
        assert 0 < r["error_rms"] <= r["error_max"]
        assert r["p_premise_at_return"] <= CONFIG.p_max_premise


def test_the_command_prints_json_and_refuses_a_bad_duration() -> None:
    cmd = [sys.executable, "-m", "wmmd.cli", "bench", "windup"]
    bad = subprocess.run([*cmd, "--hours", "nan"], capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "--hours" in bad.stderr and "Traceback" not in bad.stderr
    ok = subprocess.run([*cmd, "--hours", "0.002", "--json"], capture_output=True, text=True,
                        check=False)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["samples_away"] == 360
