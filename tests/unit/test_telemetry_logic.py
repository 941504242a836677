"""Telemetry logic without a network: the drop-oldest queue, payloads, command
validation, the CLI's payload building, the session configuration and options."""

from __future__ import annotations

import argparse
import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest

from drivers.base import Pose2D
from wmmd.config import ConfigError, build
from wmmd.plan.moves import BaseRef
from wmmd.records import CycleRecord, Event
from wmmd.requests import BaseVelocity, EStop, MoveJoints, Reset, StartTask, Stop
from wmmd.telemetry import keys, schema
from wmmd.telemetry.cli import UsageError, command_payload
from wmmd.telemetry.options import TelemetryOptions
from wmmd.telemetry.publisher import DropOldestQueue
from wmmd.telemetry.queryables import CommandContext, CommandError, parse_payload, to_request
from wmmd.telemetry.session import access_control, client_options, daemon_options, zenoh_config

CTX = CommandContext(frozenset({"demo"}), {"drive_a": (-math.inf, math.inf),
                                           "arm_1": (-2.9, 2.9)}, frozenset({"drive_a"}))
"""``drive_a``: a joint of wheel role; refused by its role, whatever its name."""


def record(seq: int = 7, nan: bool = False) -> CycleRecord:
    a = np.array([0.1, math.nan if nan else 0.2])
    return CycleRecord(t=1.5, seq=seq, state="hold", q=a, v=a * 2, effort=a * 3,
                       q_ref=a + 0.01, v_ref=a, setpoint=a, effort_offset=a,
                       terms={"gravity": a}, odometry=Pose2D(1.0, 2.0, 0.5), true_pose=None,
                       base_ref=BaseRef(1.0, 2.0, 0.4, 0.1, 0.0))


def test_queue_drops_oldest_and_counts() -> None:
    wake = threading.Event()
    q: DropOldestQueue[int] = DropOldestQueue(3, wake)
    for i in range(5):
        q.push(i)
    assert wake.is_set() and len(q) == 3
    assert q.drain() == [2, 3, 4]
    assert q.dropped == 2 and q.pushed == 5 and q.drain() == []
    with pytest.raises(ValueError, match=">= 1"):
        DropOldestQueue(0)


def test_state_payload_fields_and_units() -> None:
    body = json.loads(schema.encode(schema.state_payload(record(), ("wheel_l", "arm_1"), 9.0)))
    assert body["schema"] == schema.SCHEMA_VERSION and body["seq"] == 7
    assert set(schema.SCHEMAS["state"]["required"]) <= set(body)
    assert body["q_error"] == pytest.approx([0.01, 0.01])
    assert body["v_error"] == pytest.approx([-0.1, -0.2])  # v_ref − v
    assert body["terms"]["gravity"] == pytest.approx([0.1, 0.2])
    assert body["odometry"] == {"x": 1.0, "y": 2.0, "theta": 0.5}
    assert body["true_pose"] is None and body["wall"] == 9.0
    assert body["base_ref"] == {"x": 1.0, "y": 2.0, "theta": 0.4, "v": 0.1, "omega": 0.0}


def test_non_finite_numbers_become_null() -> None:
    raw = schema.encode(schema.state_payload(record(nan=True), ("wheel_l", "arm_1"), 0.0))
    body = json.loads(raw)  # strict JSON: no NaN token
    assert b"NaN" not in raw and body["q"] == [0.1, None]


def test_event_and_loop_payloads() -> None:
    ev = schema.event_payload(Event(2.0, "fault", "fault", "over-current", "arm_3", 0x2310),
                              5.0)
    assert ev["node"] == "arm_3" and ev["code"] == 0x2310 and ev["kind"] == "fault"
    loop = schema.loop_payload({"cycles": 3, "overruns": 0, "lateness_us": {}},
                               {"dropped": 2}, 1.0, 2.0)
    assert loop["telemetry"] == {"dropped": 2} and loop["cycles"] == 3
    for name in keys.PUBLISHED:
        assert schema.SCHEMAS[name]["type"] == "object"


@pytest.mark.parametrize(("verb", "payload", "expected"), [
    ("start", {"task": "demo"}, StartTask("demo")),
    ("stop", {}, Stop()),
    ("estop", {}, EStop("e-stop (command)")),
    ("estop", {"reason": "hand"}, EStop("hand")),
    ("reset", {}, Reset()),
    ("move_joints", {"goal": {"arm_1": 1}}, MoveJoints({"arm_1": 1.0})),
    ("base_velocity", {"v": 0.2, "omega": -0.1}, BaseVelocity(0.2, -0.1)),
])
def test_valid_commands(verb: str, payload: dict[str, object], expected: object) -> None:
    assert to_request(verb, payload, CTX) == expected


@pytest.mark.parametrize(("verb", "payload", "message"), [
    ("jump", {}, "unknown verb"),
    ("start", {}, "string NAME"),
    ("start", {"task": "nope"}, "unknown task"),
    ("start", {"task": "demo", "x": 1}, "unknown field"),
    ("move_joints", {"goal": {}}, "at least one joint"),
    ("move_joints", {"goal": {"arm_1": 1, "drive_a": 1.0}},
     "drive_a is a wheel: the base moves only through base_velocity or a task"),
    ("move_joints", {"goal": {"arm_1": 3.0}}, "outside"),
    ("move_joints", {"goal": {"arm_9": 0.0}}, "unknown joint"),
    ("move_joints", {"goal": {"arm_1": "1"}}, "must be a number"),
    ("move_joints", {"goal": {"arm_1": math.inf}}, "finite"),
    ("base_velocity", {"v": True, "omega": 0}, "must be a number"),
    ("base_velocity", {"omega": 0}, "missing 'v'"),
    ("estop", {"reason": 5}, "reason must be a string"),
])
def test_invalid_commands(verb: str, payload: dict[str, object], message: str) -> None:
    with pytest.raises(CommandError, match=message):
        to_request(verb, payload, CTX)


@pytest.mark.parametrize(("raw", "message"), [
    (b'{"v": NaN}', "NaN"), (b'{"v": Infinity}', "Infinity"), (b"[]", "JSON object"),
    (b"{", "not JSON"), (b"\xff\xfe", "UTF-8|not JSON"), (b" " * 5000, None),
    (b'{"v": 1, "omega": 0, "v": 2}', "key 'v' twice"),
    (b'{"goal": {"arm_1": 0.1, "arm_1": 0.2}}', "key 'arm_1' twice"),
])
def test_parse_payload(raw: bytes, message: str | None) -> None:
    if message is None:
        assert parse_payload(raw) == {}  # blank means no payload
        return
    with pytest.raises(CommandError, match=message):
        parse_payload(raw)
    assert parse_payload(None) == {} and parse_payload(b'{"a": 1}') == {"a": 1}


def test_cli_payloads() -> None:
    assert json.loads(command_payload("start", ["demo"], None)) == {"task": "demo"}
    assert json.loads(command_payload("base_velocity", ["0.2", "0"], None)) == {
        "v": 0.2, "omega": 0}
    assert json.loads(command_payload("move_joints", ["arm_1=0.5"], None)) == {
        "goal": {"arm_1": 0.5}}
    assert command_payload("stop", [], None) == b""
    assert command_payload("stop", [], '{"x":1}') == b'{"x":1}'
    with pytest.raises(UsageError):
        command_payload("stop", ["now"], None)


@pytest.mark.parametrize(("verb", "items", "message"), [
    ("move_joints", ["arm_1=0.1", "arm_1=0.2"], "move_joints: arm_1 given twice"),
    ("base_velocity", ["0.1", "0", "v=0.2"], "base_velocity: v given twice"),
])
def test_cli_payload_refuses_a_name_given_twice(verb: str, items: list[str],
                                                message: str) -> None:
    with pytest.raises(UsageError, match=f"^{message}$"):
        command_payload(verb, items, None)


def _ns(**kw: object) -> argparse.Namespace:
    base = {"robot": None, "listen": None, "connect": None, "mode": None, "tls_ca": None,
            "tls_cert": None, "tls_key": None}
    return argparse.Namespace(**{**base, **kw})


def test_session_defaults_and_overrides() -> None:
    opts = TelemetryOptions()
    assert opts.listen == ("tcp/127.0.0.1:7447",) and not opts.multicast_scouting
    conf = json.loads(str(zenoh_config(opts)))
    assert conf["mode"] == "peer" and conf["scouting"]["multicast"]["enabled"] is False
    assert conf["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    tool = client_options(TelemetryOptions(listen=("tcp/127.0.0.1:1", "tls/127.0.0.1:2")),
                          _ns(robot="b"))
    assert tool.connect == ("tcp/127.0.0.1:1",) and tool.listen == () and tool.robot == "b"
    run = daemon_options(opts, _ns(robot="a", connect=["tcp/127.0.0.1:9"]))
    assert run.robot == "a" and run.connect == ("tcp/127.0.0.1:9",)
    assert run.listen == opts.listen


def test_access_control_rules() -> None:
    acl = access_control(TelemetryOptions(robot="r"))
    assert acl["default_permission"] == "deny"
    assert [p["id"] for p in acl["policies"]] == ["read"]  # nobody may command
    from wmmd.telemetry.options import AccessControlOptions
    acl = access_control(TelemetryOptions(robot="r", access_control=AccessControlOptions(
        enabled=True, command_common_names=("op",))))
    command = next(p for p in acl["policies"] if p["id"] == "command")
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects[command["subjects"][0]]["cert_common_names"] == ["op"]
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["commands_in"]["key_exprs"] == ["wmm/r/cmd/*"]
    read = next(p for p in acl["policies"] if p["id"] == "read")
    assert not {"commands_in", "commands_out"} & set(read["rules"])


def test_options_refuse_bad_robot_and_endpoint(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="robot id"):
        build(TelemetryOptions, {"robot": "a/b"}, "t.yaml", "telemetry")
    with pytest.raises(ConfigError, match="endpoint"):
        build(TelemetryOptions, {"listen": ["127.0.0.1:7447"]}, "t.yaml", "telemetry")
    with pytest.raises(ConfigError, match="queue_size"):
        build(TelemetryOptions, {"queue_size": 0}, "t.yaml", "telemetry")
