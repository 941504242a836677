"""The command plane: each verb's effect, each bad payload's error, the dead-man time-out,
FAULT refusing a start, and access control (mutual TLS) refusing the unauthenticated."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from tests.integration.harness import (
    ACL_CONFIG,
    ROOT,
    Collector,
    DaemonProcess,
    close_all,
    derive_config,
    make_test_certs,
    query,
)
from wmmd.telemetry import keys
from wmmd.telemetry.options import TlsOptions
from wmmd.telemetry.tools import client as open_client
from wmmd.telemetry.tools import free_port, wait_until

ROBOT = "cmdtest"
TIMEOUT = 15.0


@dataclass
class Plant:
    """A daemon subprocess, a client session and everything it received."""

    proc: DaemonProcess
    session: zenoh.Session
    seen: Collector
    endpoint: str

    def cmd(self, verb: str, payload: object = None) -> tuple[bool, dict[str, object]]:
        raw = payload if isinstance(payload, str | None) else json.dumps(payload)
        replies = query(self.session, keys.cmd(ROBOT, verb), raw)
        assert len(replies) == 1, replies
        return replies[0]

    def state(self) -> str:
        ok, body = query(self.session, keys.key(ROBOT, keys.STATUS))[0]
        assert ok
        return str(body["state"])

    def events(self) -> list[dict[str, object]]:
        return [e.body for e in self.seen.of("events")]

    def wait_state(self, state: str, after: int = 0) -> dict[str, object]:
        """The first event at index >= ``after`` entering ``state``."""
        def found(_: object) -> bool:
            return any(e["state"] == state for e in self.events()[after:])
        assert self.seen.wait(found, TIMEOUT), (state, self.events())
        return next(e for e in self.events()[after:] if e["state"] == state)

    def to_hold(self) -> None:
        if self.state() in ("estop", "fault"):
            assert self.cmd("reset")[0]
        if self.state() != "hold":
            n = len(self.events())
            self.cmd("stop")
            self.wait_state("hold", n)


@pytest.fixture(scope="module")
def plant(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Plant]:
    tmp = tmp_path_factory.mktemp("cmd")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = derive_config(tmp / "wmmd.yaml", listen=[endpoint], robot=ROBOT)
    proc = DaemonProcess(cfg, tmp, "--duration", "300")
    session = open_client([endpoint])
    seen = Collector(session, keys.everything(ROBOT))
    try:
        proc.wait_ready(session, ROBOT)
        yield Plant(proc, session, seen, endpoint)
    finally:
        close_all(seen, session)
        assert proc.stop() == 0, proc.log.read_text()[-2000:]


BAD = [
    ("bogus", None, "unknown verb"),
    ("start", {"task": 3}, "string NAME"),
    ("start", {"task": "no_such_task"}, "unknown task"),
    ("start", "{not json", "not JSON"),
    ("start", "[1, 2]", "JSON object"),
    ("base_velocity", '{"v": NaN, "omega": 0}', "NaN"),
    ("base_velocity", {"v": "fast", "omega": 0}, "must be a number"),
    ("base_velocity", {"v": 0.1}, "missing 'omega'"),
    ("base_velocity", {"v": 50.0, "omega": 0.0}, "limit"),
    ("move_joints", {"goal": {"arm_1": 3.5}}, "outside"),
    ("move_joints", {"goal": {"elbow": 0.1}}, "unknown joint"),
    ("move_joints", {"goal": {"arm_1": True}}, "must be a number"),
    ("stop", {"now": True}, "unknown field"),
    ("move_joints", {"goal": {"wheel_l": 1.0}}, "wheel_l is a wheel"),
    ("base_velocity", '{"v": 0.1, "omega": 0, "v": 0.2}', "key 'v' twice"),
    ("reset", None, "nothing to reset"),
]


@pytest.mark.parametrize(("verb", "payload", "message"), BAD,
                         ids=[f"{v}-{m}" for v, _, m in BAD])
def test_bad_command_gets_an_error_and_changes_nothing(
        plant: Plant, verb: str, payload: object, message: str) -> None:
    plant.to_hold()
    events = len(plant.events())
    ok, body = plant.cmd(verb, payload)
    assert not ok and message in str(body["error"]), body
    assert plant.state() == "hold"
    assert len(plant.events()) == events


def test_echo_of_a_quiet_key_waits_on_while_the_daemon_is_alive(plant: Plant) -> None:
    """``wmmd echo events`` with the daemon idle in HOLD: past ``--wait`` it says the daemon
    is there and waits on (it gave up, exit 3, asking whether a daemon ran); the e-stop's
    event is printed then."""
    plant.to_hold()
    echo = subprocess.Popen([sys.executable, "-m", "wmmd.cli", "echo", "events", "--robot",
                             ROBOT, "--connect", plant.endpoint, "--wait", "1", "--count", "1",
                             "--duration", str(8 * TIMEOUT)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert echo.stderr is not None
        note = echo.stderr.readline()  # written once --wait passed with nothing heard
        assert plant.cmd("estop", {"reason": "echo waits"})[0]
        out, err = echo.communicate(timeout=4 * TIMEOUT)
    finally:
        echo.kill()
        echo.wait()
    assert note == (f"wmmd echo: no sample on wmm/{ROBOT}/events in 1 s, but wmm/{ROBOT}/alive "
                    "is alive: waiting on (events come with state changes; --duration, --count "
                    "or Ctrl-C ends it)\n")
    assert echo.returncode == 0 and err == "", err
    event = json.loads(out)
    assert (event["state"], event["reason"]) == ("estop", "echo waits")
    plant.to_hold()


def test_start_then_stop(plant: Plant) -> None:
    plant.to_hold()
    n = len(plant.events())
    ok, body = plant.cmd("start", {"task": "demo"})
    assert ok and body["accepted"] is True
    assert body["applied"] is True and body["state"] == "running"  # the state after it
    ev = plant.wait_state("running", n)
    assert ev["kind"] == "command" and "demo" in str(ev["reason"])
    ok, body = plant.cmd("start", {"task": "demo"})
    assert not ok and "RUNNING" in str(body["error"])
    n = len(plant.events())
    assert plant.cmd("stop")[0]
    plant.wait_state("stopping", n)
    plant.wait_state("hold", n)


def test_move_joints_reaches_the_goal(plant: Plant) -> None:
    plant.to_hold()
    n = len(plant.events())
    assert plant.cmd("move_joints", {"goal": {"arm_1": 0.25, "arm_6": -0.2}})[0]
    plant.wait_state("running", n)
    held = plant.wait_state("hold", n + 1)
    assert plant.seen.wait(lambda s: s[-1].key.endswith("/state")
                           and s[-1].body["t"] > held["t"], TIMEOUT)
    last = plant.seen.of("state")[-1].body
    joints = list(last["joints"])
    assert last["state"] == "hold"
    assert abs(last["q"][joints.index("arm_1")] - 0.25) < 0.02
    assert abs(last["q_ref"][joints.index("arm_6")] + 0.2) < 1e-3


def test_base_velocity_dead_man(plant: Plant) -> None:
    plant.to_hold()
    n = len(plant.events())
    for _ in range(3):
        assert plant.cmd("base_velocity", {"v": 0.2, "omega": 0.0})[0]
    running = plant.wait_state("running", n)
    stopping = plant.wait_state("stopping", n)
    assert "dead-man" in str(stopping["reason"])
    # the last refresh was sent before the RUNNING event was seen: the stop comes from the
    # 0.5 s time-out of wmmd-commands.yaml, counted in driver time
    assert 0.45 <= float(stopping["t"]) - float(running["t"]) <= 1.5  # type: ignore[arg-type]
    plant.wait_state("hold", n)
    moving = [s.body for s in plant.seen.of("state")
              if float(running["t"]) < s.body["t"] < float(stopping["t"])]  # type: ignore[arg-type]
    assert max(b["v_ref"][0] for b in moving) > 1.0  # wheel rad/s for 0.2 m/s


def test_estop_within_a_cycle_then_reset(plant: Plant) -> None:
    plant.to_hold()
    n = len(plant.events())
    assert plant.cmd("move_joints", {"goal": {"arm_2": 0.9}})[0]
    plant.wait_state("running", n)
    before = plant.seen.of("state")[-1].body
    ok, body = plant.cmd("estop", {"reason": "test"})
    assert ok and body["applied"] is True and body["state"] == "estop"
    ev = plant.wait_state("estop", n)
    assert ev["reason"] == "test"
    assert float(ev["t"]) - before["t"] <= 0.1  # type: ignore[arg-type]
    ok, body = plant.cmd("start", {"task": "demo"})
    assert not ok and "ESTOP" in str(body["error"])
    n = len(plant.events())
    ok, body = plant.cmd("reset")
    assert ok and body["state"] == "hold"
    plant.wait_state("hold", n)


def test_start_refused_in_fault(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # a following-error bound no servo meets: the supervisor latches FAULT at once
    cfg = derive_config(tmp_path / "fault.yaml", listen=[endpoint], robot=ROBOT + "f",
                        extra={"safety": {"on_violation": "fault",
                                          "following_error_arm": 1e-9}})
    proc = DaemonProcess(cfg, tmp_path, "--duration", "60")
    session = open_client([endpoint])
    try:
        proc.wait_ready(session, ROBOT + "f")

        def status() -> dict[str, object]:
            return query(session, keys.key(ROBOT + "f", keys.STATUS))[0][1]

        seen = Collector(session, keys.key(ROBOT + "f", keys.EVENTS))
        if status()["state"] != "fault":
            assert seen.wait(lambda s: any(x.body["state"] == "fault" for x in s), TIMEOUT)
        replies = query(session, keys.cmd(ROBOT + "f", "start"), '{"task": "demo"}')
        assert len(replies) == 1 and not replies[0][0]
        assert "FAULT" in str(replies[0][1]["error"])
        assert status()["state"] == "fault"
        close_all(seen)
    finally:
        close_all(session)
        proc.stop()


def test_access_control_mutual_tls(tmp_path: Path) -> None:
    certs = make_test_certs(tmp_path / "certs")
    plain, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    cfg = derive_config(tmp_path / "acl.yaml", listen=[plain, tls], robot=ROBOT + "s",
                        base=ACL_CONFIG)
    os.environ["WMMD_TLS_DIR"] = str(certs)  # inherited by the daemon only
    try:
        proc = DaemonProcess(cfg, tmp_path, "--duration", "60", name="acl")
    finally:
        del os.environ["WMMD_TLS_DIR"]

    def tls_client(cn: str) -> zenoh.Session:
        return open_client([tls], tls=TlsOptions(
            root_ca_certificate=str(certs / "ca.pem"),
            connect_certificate=str(certs / f"{cn}.pem"),
            connect_private_key=str(certs / f"{cn}.key")))

    anonymous = operator = intruder = None
    robot = ROBOT + "s"
    try:
        anonymous = open_client([plain])
        proc.wait_ready(anonymous, robot)
        operator, intruder = tls_client("operator"), tls_client("intruder")
        proc.wait_ready(operator, robot)
        reading = Collector(anonymous, keys.key(robot, keys.STATE))
        assert reading.wait(lambda s: len(s) >= 5, TIMEOUT)  # telemetry for everyone
        reading.close()
        for who in (anonymous, intruder):  # no queryable visible, nothing done
            assert query(who, keys.cmd(robot, "estop"), timeout=1.0) == []
        assert query(operator, keys.key(robot, keys.STATUS))[0][1]["state"] == "hold"
        ok, body = query(operator, keys.cmd(robot, "estop"), '{"reason": "acl"}')[0]
        assert ok and body["accepted"] is True
        assert wait_until(lambda: query(anonymous, keys.key(robot, keys.STATUS))[0][1][
            "state"] == "estop", TIMEOUT)
    finally:
        close_all(anonymous, operator, intruder)
        proc.stop()
