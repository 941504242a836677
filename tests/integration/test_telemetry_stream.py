"""Telemetry from a daemon subprocess to subscribers in other processes, on loopback."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.integration.harness import (
    ROOT,
    Collector,
    DaemonProcess,
    close_all,
    derive_config,
    query,
)
from wmmd.telemetry import keys
from wmmd.telemetry.schema import SCHEMA_VERSION, SCHEMAS
from wmmd.telemetry.tools import client as open_client
from wmmd.telemetry.tools import free_port

ROBOT = "streamtest"
WAIT = 60.0
"""s for what a quiet machine delivers in 1-3 s (samples, replies, a tool's start-up): a
loaded one runs the daemon's loop late and the tools' imports slowly; only a hang needs
longer."""
DAEMON_DURATION = 1800
"""s: a test's daemon outlives the test however slowly it runs (stopped by SIGTERM)."""


def run(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    """``python -m module args`` from the repository root, output captured."""
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, check=False,
                          capture_output=True, text=True, timeout=3 * WAIT)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[DaemonProcess, str]]:
    tmp = tmp_path_factory.mktemp("stream")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = derive_config(tmp / "wmmd.yaml", listen=[endpoint], robot=ROBOT)
    proc = DaemonProcess(cfg, tmp, "--duration", str(DAEMON_DURATION))
    session = open_client([endpoint])
    try:
        proc.wait_ready(session, ROBOT)
        yield proc, endpoint
    finally:
        close_all(session)
        assert proc.stop() == 0, proc.log.read_text()[-2000:]


def test_state_fields_schema_and_sequence(daemon: tuple[DaemonProcess, str]) -> None:
    _, endpoint = daemon
    session = open_client([endpoint])
    sink = Collector(session, keys.everything(ROBOT))
    try:
        assert sink.wait(lambda s: sum(x.key.endswith("/state") for x in s) >= 150
                         and any(x.key.endswith("/loop") for x in s)
                         and any(x.key.endswith("/fnn") for x in s), timeout=WAIT)
        alive = list(session.liveliness().get(keys.key(ROBOT, keys.ALIVE), timeout=WAIT))
    finally:
        close_all(sink, session)
    states = sink.of("state")
    first = states[0].body
    n = len(first["joints"])
    assert first["joints"][:2] == ["wheel_l", "wheel_r"] and n == 8
    for s in states:
        b = s.body
        assert s.encoding.startswith("application/json")
        assert b["schema"] == SCHEMA_VERSION
        assert set(SCHEMAS["state"]["required"]) <= set(b)
        for name in ("q", "v", "effort", "q_ref", "v_ref", "q_error", "v_error", "setpoint",
                     "effort_offset"):
            assert len(b[name]) == n, name
        assert all(len(v) == n for v in b["terms"].values())
        assert {"x", "y", "theta"} <= set(b["odometry"])
        assert b["true_pose"] is not None  # simulation: the true pose is published
        assert all(math.isclose(b["q_error"][i], b["q_ref"][i] - b["q"][i], abs_tol=1e-12)
                   for i in range(n))
    seqs = [s.body["seq"] for s in states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "sequence gap"
    ts = [s.body["t"] for s in states]
    assert all(math.isclose(b - a, 0.02, abs_tol=1e-6) for a, b in itertools.pairwise(ts))
    loop = sink.of("loop")[-1].body
    assert loop["schema"] == SCHEMA_VERSION and loop["cycles"] > 0
    assert {"p50", "p99", "max"} <= set(loop["lateness_us"])
    assert loop["telemetry"]["dropped"] == 0
    fnn = sink.of("fnn")[-1].body
    assert fnn["rules"] >= 0 and "trace_p_weight" in fnn
    assert not sink.of("diag")  # the MuJoCo driver has no diagnostics to publish
    assert [str(r.ok.key_expr) for r in alive if r.ok] == [keys.key(ROBOT, keys.ALIVE)]


def test_status_reply(daemon: tuple[DaemonProcess, str]) -> None:
    _, endpoint = daemon
    out = run("wmmd.telemetry.cli", "status", "--compact", "--robot", ROBOT,
              "--connect", endpoint, "--timeout", str(WAIT))
    assert out.returncode == 0, out.stderr
    status = json.loads(out.stdout)
    assert status["state"] == "hold" and status["robot"] == ROBOT
    assert status["commands_enabled"] is True and len(status["config_digest"]) == 16
    assert status["loop"]["cycles"] > 0 and "demo" in status["tasks"]


def test_recording_matches_sequence(daemon: tuple[DaemonProcess, str], tmp_path: Path) -> None:
    _, endpoint = daemon
    out = tmp_path / "rec.mcap"
    done = run("wmmd.telemetry.cli", "record", "--out", str(out), "--duration", "3",
               "--robot", ROBOT, "--connect", endpoint)
    assert done.returncode == 0, done.stderr
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        assert keys.key(ROBOT, keys.STATE) in channels
        for ch in channels.values():
            assert ch.message_encoding == "json"
            sch = summary.schemas[ch.schema_id]
            assert sch.encoding == "jsonschema" and json.loads(sch.data)["type"] == "object"
        state_id = channels[keys.key(ROBOT, keys.STATE)].id
        seqs = []
        for _, channel, message in reader.iter_messages():
            body = json.loads(message.data)
            assert body["schema"] == SCHEMA_VERSION
            if channel.id == state_id:
                seqs.append(body["seq"])
                assert message.sequence == body["seq"]
    assert len(seqs) >= 10  # 150 in 3 s at 50 Hz: fewer when a loaded machine skips cycles
    assert len(seqs) == max(seqs) - min(seqs) + 1 == len(set(seqs))
    assert summary.statistics is not None
    assert summary.statistics.channel_message_counts[state_id] == len(seqs)


def test_two_robots_through_a_router(tmp_path: Path) -> None:
    ends = {r: f"tcp/127.0.0.1:{free_port()}" for r in ("a", "b")}
    procs = {r: DaemonProcess(derive_config(tmp_path / f"{r}.yaml", listen=[e], robot=r),
                              tmp_path, "--duration", str(DAEMON_DURATION), name=r)
             for r, e in ends.items()}
    router = own = None
    try:
        router = open_client(list(ends.values()), mode="router")
        for r, p in procs.items():
            p.wait_ready(router, r)
        own = open_client([ends["a"]])
        everyone = Collector(router, "wmm/*/state")
        only_a = Collector(own, keys.key("a", keys.STATE))
        assert everyone.wait(lambda s: {x.body["seq"] > 0 and x.key for x in s} >= {
            "wmm/a/state", "wmm/b/state"}, timeout=WAIT)
        assert only_a.wait(lambda s: len(s) >= 10, timeout=WAIT)
        assert {x.key for x in only_a.samples} == {"wmm/a/state"}
        st = query(router, "wmm/*/status", timeout=WAIT)
        assert sorted(b["robot"] for ok, b in st if ok) == ["a", "b"]
        close_all(everyone, only_a)
    finally:
        close_all(own, router)
        for p in procs.values():
            assert p.stop() == 0


def test_bad_endpoint_fails_cleanly(tmp_path: Path) -> None:
    cfg = derive_config(tmp_path / "bad.yaml", listen=["tcp/127.0.0.1:not-a-port"])
    out = run("wmmd.cli", "run", "--config", str(cfg), "--lockstep", "--duration", "0.1")
    assert out.returncode != 0
    assert "cannot open the Zenoh session" in out.stderr and "not-a-port" in out.stderr


@pytest.mark.parametrize("tool", ["echo", "record"])
def test_a_wrong_robot_id_gets_a_line_and_exit_3(daemon: tuple[DaemonProcess, str],
                                                 tmp_path: Path, tool: str) -> None:
    """A daemon publishes, but not for this robot id: the tool gives up after --wait."""
    _, endpoint = daemon
    out = tmp_path / "rec.mcap"
    extra = ["--out", str(out)] if tool == "record" else ["state"]
    done = run("wmmd.telemetry.cli", tool, *extra, "--robot", "nosuch", "--wait", "2",
               "--connect", endpoint)
    awaited = keys.key("nosuch", keys.STATE) if tool == "echo" else keys.everything("nosuch")
    assert done.returncode == 3, done.stderr
    assert f"wmmd {tool}: no sample on {awaited} in " in done.stderr
    assert f"(connecting to {endpoint}; is a daemon with robot id 'nosuch' running" \
        in done.stderr
    assert done.stdout == ""
    if tool == "record":
        assert not out.exists() and f"removed {out}" in done.stderr


def test_a_key_that_names_nothing_is_told_apart_from_no_daemon(
        daemon: tuple[DaemonProcess, str]) -> None:
    """The daemon is alive, the key a typo: echo waits on past --wait, and says which."""
    _, endpoint = daemon
    done = run("wmmd.cli", "echo", "nothing", "--robot", ROBOT, "--wait", "1", "--duration",
               "3", "--connect", endpoint)
    assert done.returncode == 3 and done.stdout == ""
    first, last = done.stderr.splitlines()
    assert first.startswith(f"wmmd echo: no sample on wmm/{ROBOT}/nothing in 1 s, but "
                            f"wmm/{ROBOT}/alive is alive: waiting on")
    assert last.startswith(f"wmmd echo: no sample on wmm/{ROBOT}/nothing in ")
    assert last.endswith(f" s (wmm/{ROBOT}/alive is alive: the key is quiet or names nothing)")
    assert float(last.split(" in ")[1].split()[0]) >= 3.0  # waited to --duration, not --wait
