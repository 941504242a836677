"""End-to-end: the `wmmd` command as a user runs it, in real subprocesses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
TEST_CONFIG = ROOT / "tests" / "data" / "run_test.yaml"
WMMD = [sys.executable, "-m", "wmmd.cli"]


def test_lockstep_run_reaches_the_goal(tmp_path: Path) -> None:
    summary_file = tmp_path / "summary.json"
    out = subprocess.run(
        [*WMMD, "run", "--config", str(TEST_CONFIG), "--lockstep", "--duration", "5",
         "--summary-json", str(summary_file)],
        capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert "wmmd run summary" in out.stdout
    assert "lateness" in out.stdout and "tracking" in out.stdout
    s = json.loads(summary_file.read_text())
    assert s["state"] == "hold"
    assert s["cycles"] == pytest.approx(250, abs=2)  # 5 s at 20 ms
    assert s["overruns"] == 0  # lockstep: the clock waits for the work
    assert s["tracked_cycles"] > 0
    assert s["elapsed_s"] == pytest.approx(5.0, abs=0.05) and s["wall_s"] > 0
    assert s["time_note"].startswith("lockstep: the simulation advanced one period per cycle")
    assert f"s of driver time, {s['wall_s']:.2f} s of wall time" in out.stdout
    assert "  time        lockstep:" in out.stdout
    goal = yaml.safe_load(TEST_CONFIG.read_text())["tasks"]["reach"]["waypoints"][0]
    for joint, target in goal.items():
        if joint.startswith("arm_"):
            assert s["final_position_rad"][joint] == pytest.approx(target, abs=0.02), joint
    # both wheels turned 2 rad forward: the base drove r·Δφ = 0.2 m straight ahead
    assert s["odometry"]["x"] == pytest.approx(0.2, abs=0.005)
    assert s["odometry"]["y"] == pytest.approx(0.0, abs=0.005)
    for joint, rms in s["tracking_rms_rad"].items():
        assert 0.0 <= rms < 0.1, joint
    # the full collection of the start-up's garbage comes before the drives are enabled
    log = out.stderr
    assert 0 <= log.index("heap settled:") < log.index("driver activate: now ACTIVE")


def test_a_duration_ending_a_task_says_what_the_stop_added(tmp_path: Path) -> None:
    """--duration 1 comes while the 5 s task runs: the summary says why it ran longer."""
    summary_file = tmp_path / "summary.json"
    out = subprocess.run(
        [*WMMD, "run", "--config", str(TEST_CONFIG), "--lockstep", "--duration", "1",
         "--summary-json", str(summary_file)],
        capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    s = json.loads(summary_file.read_text())
    assert s["elapsed_s"] > 1.02, s["elapsed_s"]  # more than one 20 ms period past it
    assert s["time_note"].endswith(
        "; --duration 1 s ended the run while it moved: the controlled stop to rest took "
        f"{s['elapsed_s'] - 1:.2f} s more")


def test_sigterm_stops_in_a_controlled_way(tmp_path: Path) -> None:
    """A real-time daemon gets SIGTERM mid-task: it ramps to rest, deactivates, exits 0."""
    summary_file = tmp_path / "summary.json"
    proc = subprocess.Popen(
        [*WMMD, "run", "--config", str(TEST_CONFIG), "--summary-json", str(summary_file)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:  # wait until the task runs
        lines.append(line)
        if "HOLD -> RUNNING" in line:
            break
    else:
        pytest.fail("daemon never started its task:\n" + "".join(lines))
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    log = "".join(lines) + stderr
    assert proc.returncode == 0, log
    assert "RUNNING -> STOPPING: stop requested" in log
    assert "STOPPING -> HOLD: stopped" in log
    assert "driver deactivate: now INACTIVE" in log
    assert "driver finalized" in log
    s = json.loads(summary_file.read_text())
    assert s["state"] == "hold"


def test_snapshot_writes_a_picture(tmp_path: Path) -> None:
    out_png = tmp_path / "wmm.png"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = subprocess.run([*WMMD, "snapshot", "--at", "1.0", "--out", str(out_png),
                          "--width", "320", "--height", "240"],
                         capture_output=True, text=True, timeout=120, env=env, check=False)
    if out.returncode != 0 and ("EGL" in out.stderr or "OpenGL" in out.stderr):
        pytest.skip(f"no offscreen OpenGL here: {out.stderr.strip().splitlines()[-1]}")
    assert out.returncode == 0, out.stderr
    data = out_png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    image = matplotlib.image.imread(out_png)
    assert image.shape[:2] == (240, 320)
    assert image[..., :3].std() > 0.01  # not a blank frame


def test_bad_config_exits_2_and_starts_nothing(tmp_path: Path) -> None:
    data = yaml.safe_load(TEST_CONFIG.read_text())
    data["robot"]["model"] = str(ROOT / data["robot"]["model"])
    data["loop"] = {"period_s": 0}
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    out = subprocess.run([*WMMD, "run", "--config", str(bad), "--lockstep", "--duration", "1"],
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    assert "configuration error" in out.stderr and "loop.period_s" in out.stderr
    assert "driver" not in out.stderr
