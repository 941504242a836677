"""The view's sources: the daemon's own recording played as the telemetry would have
shown it (wmmd/view/sources.py, frames.from_cycle)."""

from __future__ import annotations

import json
import queue
from pathlib import Path
from typing import Any

from tests.unit.test_recording import config, wmmd
from wmmd.telemetry import keys
from wmmd.view.sources import Inbox, Recording


def test_the_daemon_s_recording_plays_as_state_fnn_and_event_samples(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    run = wmmd("run", "--config", str(config(tmp_path)), "--lockstep", "--duration", "4",
               "--record", str(out))
    assert run.returncode == 0, run.stderr
    inbox: Inbox = queue.SimpleQueue()
    player = Recording(out, "*", inbox)
    assert player.ended.wait(120)
    samples: list[tuple[str, dict[str, Any]]] = []
    while not inbox.empty():
        key, data = inbox.get()
        samples.append((key, json.loads(data)))
    by_key: dict[str, list[dict[str, Any]]] = {}
    for key, body in samples:
        by_key.setdefault(key, []).append(body)
    states = by_key[keys.key("rcamc1", keys.STATE)]
    assert len(states) == player.count - len(by_key.get(keys.key("rcamc1", keys.EVENTS), []))
    assert len(states) >= 200  # 4 s at 50 Hz
    last = states[-1]
    assert last["joints"][:2] == ["wheel_l", "wheel_r"] and len(last["q"]) == 8
    assert [round(r - q - e, 12) for r, q, e in
            zip(last["q_ref"], last["q"], last["q_error"], strict=True)] == [0.0] * 8
    assert {"x", "y", "theta"} <= last["odometry"].keys()
    assert by_key[keys.key("rcamc1", keys.FNN)][-1]["rules"] > 0
    kinds = [e["kind"] for e in by_key[keys.key("rcamc1", keys.EVENTS)]]
    assert "state" in kinds


def test_another_robot_s_recording_shows_nothing(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    assert wmmd("run", "--config", str(config(tmp_path)), "--lockstep", "--duration", "1",
                "--record", str(out)).returncode == 0
    inbox: Inbox = queue.SimpleQueue()
    player = Recording(out, "other", inbox)
    assert player.ended.wait(120)
    assert inbox.empty() and player.count == 0


def test_a_file_that_is_not_mcap_is_refused_before_the_page_is_served(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a recording")
    run = wmmd("view", "--mcap", str(junk), timeout=60)
    assert run.returncode == 2
    assert f"--mcap {junk}: not an MCAP file" in run.stderr and "http" not in run.stdout
