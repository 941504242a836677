"""``wmmd bench soak`` (wmmd/bench/soak.py): laps with rests, records per lap, resumable."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from wmmd.bench.soak import SoakError, soak
from wmmd.options import load_config

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "wmmd.yaml"
LAP_H = 22.0 / 3600
"""A little more than one open-door lap with its approach (about 20 s simulated)."""


def test_a_soak_records_every_lap_and_continues_where_it_stopped(tmp_path: Path) -> None:
    cfg = load_config(CONFIG)
    first = soak(cfg, CONFIG, LAP_H, hold_every=1, hold_s=2.0, state=tmp_path)
    laps = first["laps"]
    assert len(laps) >= 1 and [r["lap"] for r in laps] == list(range(1, len(laps) + 1))
    lap = laps[0]
    assert lap["rules"] > 0 and lap["samples"] > 0 and lap["rss_mb"] > 0
    assert 0 < lap["p_weight_max"] <= lap["p_weight_cap"]
    assert 0 < lap["p_premise_max"] <= lap["p_premise_cap"]
    assert 0 < lap["arm_rms_deg"] < 1.0
    saved = json.loads((tmp_path / "soak.json").read_text())
    assert saved["laps"] == laps and (tmp_path / "learner.wmmdfnn").exists()
    assert first["simulated_hours"] >= LAP_H

    second = soak(cfg, CONFIG, 2 * LAP_H, hold_every=1, hold_s=2.0, state=tmp_path)
    assert second["laps"][:len(laps)] == laps  # kept as they were
    more = second["laps"][len(laps):]
    assert more and more[0]["lap"] == len(laps) + 1
    assert more[0]["t_s"] > laps[-1]["t_s"]
    # the learned state was loaded (a new network would count its samples from 0 again)
    assert more[0]["samples"] >= laps[-1]["samples"] + 0.5 * laps[0]["samples"]
    assert second["simulated_hours"] >= 2 * LAP_H


def test_a_soak_of_another_rest_pattern_is_not_continued(tmp_path: Path) -> None:
    cfg = load_config(CONFIG)
    soak(cfg, CONFIG, LAP_H, hold_every=1, hold_s=2.0, state=tmp_path)
    before = (tmp_path / "soak.json").read_text()
    with pytest.raises(SoakError, match="another configuration or rest pattern"):
        soak(cfg, CONFIG, 2 * LAP_H, hold_every=5, hold_s=2.0, state=tmp_path)
    assert (tmp_path / "soak.json").read_text() == before


def test_a_soak_whose_learned_state_is_gone_is_not_continued_afresh(tmp_path: Path) -> None:
    cfg = load_config(CONFIG)
    soak(cfg, CONFIG, LAP_H, hold_every=1, hold_s=2.0, state=tmp_path)
    (tmp_path / "learner.wmmdfnn").unlink()
    with pytest.raises(SoakError, match="cannot continue"):
        soak(cfg, CONFIG, 2 * LAP_H, hold_every=1, hold_s=2.0, state=tmp_path)
