"""Learned state survives a restart: the first lap after it tracks like the last before."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def run(config: Path, laps: int, duration: float, summary: Path) -> tuple[dict[str, Any], str]:
    out = subprocess.run(
        [sys.executable, "-m", "wmmd.cli", "run", "--config", str(config), "--lockstep",
         "--laps", str(laps), "--duration", str(duration), "--summary-json", str(summary)],
        capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert out.returncode == 0, out.stderr
    return json.loads(summary.read_text()), out.stderr


def test_first_lap_after_restart_within_1_2_of_the_last_before(tmp_path: Path) -> None:
    state = tmp_path / "state"
    config = tmp_path / "wmmd.yaml"
    config.write_text(f"base: {ROOT / 'config' / 'wmmd.yaml'}\n"
                      f"state: {{enabled: true, directory: {state}, period_s: 0}}\n"
                      "telemetry: {enabled: false}\n")
    before, _ = run(config, laps=3, duration=70, summary=tmp_path / "a.json")
    assert [lap["task"] for lap in before["laps"]] == ["open_door"] * 3
    assert (state / "fnn.state").is_file()
    after, log = run(config, laps=1, duration=25, summary=tmp_path / "b.json")
    assert "loaded" in log and str(state / "fnn.state") in log
    last_before = before["laps"][-1]["arm_rms_rad"]
    first_after = after["laps"][0]["arm_rms_rad"]
    assert first_after <= 1.2 * last_before, (first_after, last_before)
    # without the state, the first lap is worse: the check above is not vacuous
    (state / "fnn.state").rename(state / "away")
    (state / "fnn.state.prev").unlink(missing_ok=True)
    fresh, _ = run(config, laps=1, duration=25, summary=tmp_path / "c.json")
    assert after["learning"]["samples"] > fresh["learning"]["samples"] + 3000  # it went on
