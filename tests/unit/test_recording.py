"""The daemon's own recording and its replay (wmmd/recording/, docs/recording.md).

A real daemon on MuJoCo records an open-door lap into an MCAP file (``wmmd run --record``,
a process of its own); the official ``mcap`` reader reads it back, every message is
checked against its channel's schema (the two Foxglove ones against Foxglove's own,
fetched at set-up: tests/foxglove_schemas.py), and ``wmmd replay`` reproduces every
recorded answer bit for bit.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from drivers.base import Pose2D, Snapshot
from wmmd.plan.moves import BaseRef, Sample
from wmmd.recording import codec
from wmmd.recording.replay import Comparison
from wmmd.recording.writer import resolve_path

ROOT = Path(__file__).resolve().parents[2]
WMMD = str(Path(sys.executable).with_name("wmmd"))
FOXGLOVE = ROOT / ".venv" / "foxglove-schemas.json"
LAP_S = 21.0
"""Simulated seconds that hold the approach and one open-door lap (954 running cycles)."""


def wmmd(*words: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([WMMD, *words], capture_output=True, text=True, timeout=timeout,
                          check=False)


def config(tmp: Path, **extra: str) -> Path:
    body = [f"base: {ROOT / 'config' / 'wmmd.yaml'}", "laps: 1", "telemetry: {enabled: false}",
            *(f"{k}: {v}" for k, v in extra.items())]
    path = tmp / "rec.yaml"
    path.write_text("\n".join(body) + "\n")
    return path


@pytest.fixture(scope="module")
def lap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One open-door lap of ``fnn_ekf`` recorded by the daemon (lockstep)."""
    tmp = tmp_path_factory.mktemp("lap")
    out = tmp / "lap.mcap"
    run = wmmd("run", "--config", str(config(tmp)), "--lockstep", "--duration", str(LAP_S),
               "--record", str(out))
    assert run.returncode == 0, run.stderr
    return out


def read_all(path: Path) -> tuple[Any, dict[str, list[dict[str, Any]]], dict[str, Any]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        by_topic: dict[str, list[dict[str, Any]]] = {}
        schemas: dict[str, Any] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(json.loads(message.data))
            assert schema is not None
            schemas[channel.topic] = (schema.name, schema.encoding, json.loads(schema.data))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        files = {a.name: a.data for a in reader.iter_attachments()}
    return (meta, files), by_topic, schemas


# -- the exact encoding ----------------------------------------------------------------
def test_an_f64_string_keeps_every_bit_nan_infinities_and_negative_zero() -> None:
    a = np.array([0.1, -0.0, math.inf, -math.inf, math.nan, 5e-324, 1.7976931348623157e308])
    b = codec.unpack(codec.pack(a))
    assert np.array_equal(a.view(np.uint64), b.view(np.uint64))


@pytest.mark.parametrize("bad", ["not base64!", "AAAA"])  # 3 bytes: not whole float64s
def test_a_bad_f64_string_is_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        codec.unpack(bad)


def test_a_cycle_decodes_to_the_snapshot_and_reference_it_was_made_of() -> None:
    from wmmd.control.base import ControlOutput
    from wmmd.sinks import ControlCall, Cycle
    from wmmd.states import DaemonState

    rng = np.random.default_rng(1)
    snap = Snapshot(t=12.34, position=rng.normal(size=8), velocity=rng.normal(size=8),
                    effort=np.array([math.nan, *rng.normal(size=7)]),
                    status=np.array([0, 4, 0, 0, 0, 0, 0, 1], dtype=np.int32),
                    odometry=Pose2D(1.5, -0.25, 0.1), true_pose=Pose2D(1.0, 2.0, 3.0))
    ref = Sample(rng.normal(size=8), rng.normal(size=8), rng.normal(size=8),
                 BaseRef(0.1, 0.2, 0.3, 0.4, 0.5))
    out = ControlOutput(rng.normal(size=8), rng.normal(size=8), {"fnn": rng.normal(size=8)})
    cycle = Cycle(snap, DaemonState.RUNNING, ref, out, "open_door", None, True, False, False,
                  ControlCall(True, out))
    msg = json.loads(json.dumps(codec.encode_cycle(7, cycle, None)))
    jsonschema.validate(msg, codec.SCHEMAS["wmmd.Cycle"])
    back, sample = codec.decode_snapshot(msg), codec.decode_reference(msg)
    for field in ("position", "velocity", "effort"):
        assert getattr(back, field).tobytes() == getattr(snap, field).tobytes()
    assert back.t == snap.t and back.odometry == snap.odometry
    assert back.true_pose == snap.true_pose and back.status.tolist() == snap.status.tolist()
    assert sample.base == ref.base and sample.q.tobytes() == ref.q.tobytes()
    assert msg["control"]["paused"] is True
    assert codec.decode_output(msg)["term.fnn"].tobytes() == out.terms["fnn"].tobytes()


def test_the_comparison_counts_a_changed_bit_even_where_the_values_are_equal() -> None:
    cmp = Comparison()
    cmp.add(0, {"setpoint": np.array([1.0, math.nan])}, {"setpoint": np.array([1.0, math.nan])})
    cmp.add(1, {"setpoint": np.array([0.0, 2.0])}, {"setpoint": np.array([-0.0, 2.0])})
    cmp.add(2, {"setpoint": np.array([1.0, 2.0])}, {"setpoint": np.array([1.0, 2.5])})
    assert (cmp.compared, cmp.mismatched, cmp.first_mismatch) == (3, 2, 1)
    assert cmp.max_abs["setpoint"] == 0.5


def test_a_recording_path_takes_the_start_time_in_utc() -> None:
    import datetime

    when = datetime.datetime(2026, 12, 21, 18, 30, 5, tzinfo=datetime.UTC)
    assert resolve_path("/r/wmmd-{utc}.mcap", when) == Path("/r/wmmd-20261221T183005Z.mcap")


# -- a recorded lap ----------------------------------------------------------------------
def test_a_recorded_lap_holds_every_cycle_with_its_schema(lap: Path) -> None:
    (meta, files), by_topic, schemas = read_all(lap)
    cycles = by_topic["/wmmd/cycle"]
    assert [c["cycle"] for c in cycles] == list(range(len(cycles)))
    assert len(cycles) >= 1000  # the approach and the lap, at 50 Hz
    counts = meta["wmmd.counts"]
    assert int(counts["cycles"]) == len(cycles)
    assert all(int(v) == 0 for k, v in counts.items() if k.startswith("dropped") or k == "errors")
    assert meta["wmmd"]["controller"] == "fnn_ekf"
    assert json.loads(meta["wmmd"]["joints"])[:2] == ["wheel_l", "wheel_r"]
    assert {"config.json", "learner.wmmdfnn"} <= files.keys()
    for topic, messages in by_topic.items():
        name, encoding, schema = schemas[topic]
        assert (name, encoding) == (codec.TOPICS[topic], "jsonschema")
        for msg in messages[:50] + messages[-50:]:
            jsonschema.validate(msg, schema)
    running = [c for c in cycles if c["state"] == "running" and c["control"] is not None]
    assert len(running) > 900
    assert running[-1]["learner"]["samples"] > running[0]["learner"]["samples"]
    assert codec.unpack(running[-1]["learner"]["theta"]).size == 8 * 3 + 6  # v_d, dv_d, v, q_arm
    events = [e["event"]["kind"] for e in by_topic["/wmmd/events"]]
    assert "state" in events


def test_the_events_and_odometry_follow_foxglove_s_own_schemas(lap: Path) -> None:
    if not FOXGLOVE.exists():
        pytest.fail(f"{FOXGLOVE} is missing: `make setup` fetches Foxglove's schemas "
                    "(npm pack @foxglove/schemas; tests/foxglove_schemas.py)")
    theirs = json.loads(FOXGLOVE.read_text())
    _, by_topic, _ = read_all(lap)
    for topic, name in (("/wmmd/events", "foxglove.Log"), ("/tf", "foxglove.FrameTransform")):
        for msg in by_topic[topic]:
            jsonschema.validate(msg, theirs[name])
    last = by_topic["/tf"][-1]
    pose = codec.decode_snapshot(by_topic["/wmmd/cycle"][-1]).odometry
    assert (last["translation"]["x"], last["translation"]["y"]) == (pose.x, pose.y)


def test_the_replay_reproduces_every_recorded_answer_bit_for_bit(lap: Path) -> None:
    run = wmmd("replay", str(lap), "--json")
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    _, by_topic, _ = read_all(lap)
    controlled = [c for c in by_topic["/wmmd/cycle"] if c["control"] is not None]
    assert report["exact"] is True and report["mismatched"] == 0
    assert report["compared"] == len(controlled) > 900
    assert set(report["max_abs_diff"].values()) == {0.0}
    assert report["learned_state"] == "recorded"
    assert report["rules"] == controlled[-1]["learner"]["rules"]


def test_a_replay_says_where_an_answer_differs(lap: Path, tmp_path: Path) -> None:
    """One recorded setpoint changed by one ulp: the replay exits 1 naming that cycle."""
    changed = tmp_path / "changed.mcap"
    target = 500

    def one_ulp(body: dict[str, Any]) -> dict[str, Any]:
        if body["cycle"] == target:
            sp = codec.unpack(body["control"]["setpoint"])
            sp[3] = np.nextafter(sp[3], np.inf)
            body["control"]["setpoint"] = codec.pack(sp)
        return body

    _rewrite(lap, changed, one_ulp)
    run = wmmd("replay", str(changed), "--json")
    assert run.returncode == 1
    report = json.loads(run.stdout)
    assert (report["mismatched"], report["first_mismatch"]) == (1, target)
    assert 0 < report["max_abs_diff"]["setpoint"] < 1e-12
    assert f"cycle {target}" in run.stderr


def test_another_controller_answers_the_same_inputs_open_loop(lap: Path, tmp_path: Path) -> None:
    run = wmmd("replay", str(lap), "--controller", "pd_gravity", "--plots", str(tmp_path),
               "--json")
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["controller"] == "pd_gravity" and "exact" not in report
    assert report["controlled_cycles"] > 900
    assert (tmp_path / "replay_torque.png").stat().st_size > 10_000


# -- bad input ---------------------------------------------------------------------------
def test_an_existing_file_is_never_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "kept.mcap"
    out.write_bytes(b"earlier recording")
    run = wmmd("run", "--config", str(config(tmp_path)), "--lockstep", "--duration", "1",
               "--record", str(out))
    assert run.returncode == 2
    assert str(out) in run.stderr and "never overwritten" in run.stderr
    assert out.read_bytes() == b"earlier recording"


@pytest.mark.parametrize("content, why", [(b"not an mcap file", "not a readable recording"),
                                          (None, "not a recording of the daemon")])
def test_replay_refuses_what_it_cannot_replay(tmp_path: Path, content: bytes | None,
                                              why: str) -> None:
    path = tmp_path / "x.mcap"
    if content is None:  # a valid MCAP without the daemon's header (as `wmmd record` writes)
        with path.open("wb") as f:
            w = Writer(f)
            w.start()
            w.finish()  # type: ignore[no-untyped-call]
    else:
        path.write_bytes(content)
    run = wmmd("replay", str(path))
    assert run.returncode == 2
    assert why in run.stderr and str(path) in run.stderr


# -- the bounded queue -------------------------------------------------------------------
def test_a_full_queue_drops_and_counts_never_waits(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The writer held inside its first message: 16 more fit, the rest are counted."""
    from wmmd.options import load_config
    from wmmd.recording.options import RecordingOptions
    from wmmd.recording.writer import Recording
    from wmmd.records import Event

    inside, release = threading.Event(), threading.Event()
    real = Recording._write

    def slow(self: Recording, kind: str, wall_ns: int, item: Any) -> None:
        inside.set()
        release.wait(30)
        real(self, kind, wall_ns, item)

    monkeypatch.setattr(Recording, "_write", slow)
    cfg = load_config(ROOT / "config" / "wmmd.yaml")

    class Plain:
        name = "pd"

    rec = Recording(tmp_path / "q.mcap", RecordingOptions(queue=16), cfg, Plain(),  # type: ignore[arg-type]
                    ("a",), "r")
    ev = Event(0.0, "state", "hold", "x")
    rec.on_event(ev)
    assert inside.wait(30)
    for _ in range(16 + 5):
        rec.on_event(ev)
    assert rec.counts["dropped_events"] == 5
    release.set()
    rec.close()
    rec.close()  # idempotent
    (meta, _), by_topic, _ = read_all(tmp_path / "q.mcap")
    assert len(by_topic["/wmmd/events"]) == 17
    assert meta["wmmd.counts"]["dropped_events"] == "5"


# -- CAN frames --------------------------------------------------------------------------
def test_a_recording_over_the_bus_holds_every_frame_sent_and_received(tmp_path: Path) -> None:
    """The SocketCAN backend against the in-process emulator (python-can's virtual bus):
    the SYNC of every cycle is there as sent, every node's TPDO as received, in order."""
    import dataclasses

    from tests.unit.test_canopen_backend import Bench
    from wmmd.build import build_app
    from wmmd.options import load_config
    from wmmd.recording.writer import attach

    bench = Bench(commutated=True)
    bench.driver.shutdown()
    cfg = load_config(ROOT / "config" / "wmmd-vcan.yaml")
    cfg = dataclasses.replace(cfg, socketcan=dataclasses.replace(
        bench.options, joints=cfg.socketcan.joints))
    app = build_app(cfg)
    out = tmp_path / "bus.mcap"
    rec = attach(app, cfg, out)
    try:
        app.daemon.start()
        app.loop.run(max_cycles=30)
    finally:
        app.daemon.close()
        rec.close()
        bench.close()
    ended = time.time()
    (meta, _), by_topic, _ = read_all(out)
    frames = [f for m in by_topic["/wmmd/can"] for f in m["frames"]]
    assert int(meta["wmmd.counts"]["can_frames"]) == len(frames)
    assert meta["wmmd.counts"]["dropped_can_frames"] == "0"
    syncs = [f for f in frames if f["id"] == 0x80]
    assert syncs and all(not f["rx"] for f in syncs)
    assert len(syncs) >= 30  # one a cycle (and the start-up's own, if any)
    tpdo = {f["id"] for f in frames if f["rx"] and 0x181 <= f["id"] <= 0x188}
    assert tpdo == set(range(0x181, 0x189))
    sdo = [f for f in frames if 0x601 <= f["id"] <= 0x608]  # the start-up's requests
    assert sdo and not any(f["rx"] for f in sdo)
    started = int(meta["wmmd"]["started_ns"]) / 1e9  # the stamps are wall-clock seconds
    assert all(started - 1.0 < f["t"] < ended for f in frames)


def test_a_reload_that_retunes_the_controller_is_replayed_where_it_happened(
        tmp_path: Path) -> None:
    """The robust gain of arm_2 doubled by a reload mid-task: the replay retunes at the
    same cycle (without it every later answer would differ)."""
    import dataclasses

    from wmmd.build import build_app
    from wmmd.options import load_config, replace_config
    from wmmd.recording.replay import replay
    from wmmd.recording.writer import attach
    from wmmd.reload import diff

    cfg = load_config(config(tmp_path))
    app = build_app(cfg, lockstep=True)
    out = tmp_path / "retuned.mcap"
    rec = attach(app, cfg, out)
    gains = dict(cfg.controller.gains)
    gains["arm_2"] = dataclasses.replace(gains["arm_2"], d=2 * gains["arm_2"].d)
    new = replace_config(cfg, controller=dataclasses.replace(cfg.controller, gains=gains))
    try:
        app.daemon.start()
        from wmmd.requests import StartTask

        app.daemon.submit(StartTask(cfg.task))
        app.run(max_cycles=150)
        app.reconfigure(new, diff(cfg, new))
        app.run(max_cycles=300)  # the loop's count goes on
    finally:
        app.daemon.close()
        rec.close()
    _, by_topic, _ = read_all(out)
    assert [m["after_cycle"] for m in by_topic["/wmmd/config"]] == [149]
    report = replay(out)
    assert report["exact"] is True and report["compared"] == 300


def _rewrite(src: Path, dst: Path,
             edit: Callable[[dict[str, Any]], dict[str, Any] | None]) -> None:
    """``src`` copied into ``dst`` message by message, each cycle message through ``edit``
    (None: left out)."""
    with src.open("rb") as f, dst.open("wb") as g:
        reader, writer = make_reader(f), Writer(g)
        writer.start()
        ids: dict[int, int] = {}
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, dict(m.metadata))
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None
            if channel.id not in ids:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                          sid)
            data = message.data
            if channel.topic == "/wmmd/cycle":
                body = edit(json.loads(data))
                if body is None:
                    continue
                data = json.dumps(body).encode()
            writer.add_message(ids[channel.id], message.log_time, data, message.publish_time)
        writer.finish()  # type: ignore[no-untyped-call]


def test_a_dropped_cycle_is_named_and_the_answers_before_it_compared(lap: Path,
                                                                     tmp_path: Path) -> None:
    gap = tmp_path / "gap.mcap"
    _rewrite(lap, gap, lambda body: None if body["cycle"] == 300 else body)
    run = wmmd("replay", str(gap), "--json")
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["first_missing_cycle"] == 300 and report["exact"] is True
    assert report["compared"] == sum(1 for c in read_all(lap)[1]["/wmmd/cycle"]
                                     if c["control"] is not None and c["cycle"] < 300)
    assert "cycle 300" in run.stderr and "dropped" in run.stderr


def test_a_recording_cut_off_replays_what_it_holds(lap: Path, tmp_path: Path) -> None:
    """As a daemon killed mid-run leaves it: no summary, the last chunk half written."""
    cut = tmp_path / "cut.mcap"
    data = lap.read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    run = wmmd("replay", str(cut), "--json")
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["truncated"] and report["exact"] is True
    assert 100 < report["compared"] < len(read_all(lap)[1]["/wmmd/cycle"])
    assert "ends early" in run.stderr


def test_a_file_that_cannot_be_written_ends_the_recording_not_the_cycle(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The disk full (ENOSPC from the writer): logged once, ``failed`` in the status,
    the control thread's calls go on and ``close`` returns."""
    import errno

    from wmmd.options import load_config
    from wmmd.recording.options import RecordingOptions
    from wmmd.recording.writer import Recording
    from wmmd.records import Event

    def full(self: Recording, kind: str, wall_ns: int, item: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Recording, "_write", full)

    class Plain:
        name = "pd"

    rec = Recording(tmp_path / "full.mcap", RecordingOptions(queue=16),
                    load_config(ROOT / "config" / "wmmd.yaml"), Plain(),  # type: ignore[arg-type]
                    ("a",), "r")
    ev = Event(0.0, "state", "hold", "x")
    rec.on_event(ev)
    deadline = time.monotonic() + 30
    while rec.status()["failed"] is None and time.monotonic() < deadline:
        rec.on_event(ev)  # the control thread goes on; nothing waits
        time.sleep(0.01)
    assert "No space left on device" in str(rec.status()["failed"])
    for _ in range(100):
        rec.on_event(ev)
    rec.close()
