"""The emulator's fault injections of the fault matrix (missing and short TPDOs, synthetic
error frames) seen by the SocketCAN driver, and its injection protocol: parsed lines, and
the control socket (a real Unix socket) that tools and the vcan tests use beside stdin."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.base import JointStatus, LifecycleState
from sim.emulator.cli import ControlSocket, answer, send_lines
from sim.emulator.cli import main as emulate
from sim.emulator.ds402 import State
from tests.unit.test_canopen_backend import Bench

STALE = JointStatus.STALE | JointStatus.MISSING
NODE = 7
"""arm_5: joint index 6 of the driver (wheels 0, 1, then arm_1...)."""
JOINT = NODE - 1
SYNC = 0x080
TPDO1 = 0x180 + NODE


@pytest.fixture
def active() -> Iterator[Bench]:
    """An emulator and an active driver on a private virtual bus."""
    b = Bench()
    b.driver.configure()
    b.driver.activate()
    b.cycles(5)
    yield b
    b.close()


class Answers:
    """Node 7's answers to each SYNC, as the emulator's SYNC handler builds them: the
    skip/short count the drive had before it, and the length of its TPDO1 (None: none).
    A spy on the real method (it returns what the drive built); the injection and each
    SYNC's answer are serialised by the emulator's lock, so the record is exact whatever
    the machine's load (the tap's frames are not: a loaded machine delivers a TPDO after
    the next SYNC)."""

    def __init__(self, b: Bench) -> None:
        self.drive = drive = b.emulator.drive(NODE)
        self.seen: list[tuple[int, int | None]] = []
        build = drive.tpdo_frames

        def spy() -> list[tuple[int, bytes]]:
            pending = drive.injected.tpdo_skip or drive.injected.tpdo_short
            frames = build()
            tpdo1 = [len(p) for cob, p in frames if cob == TPDO1]
            self.seen.append((pending, tpdo1[0] if tpdo1 else None))
            return frames

        drive.tpdo_frames = spy  # type: ignore[method-assign]

    def wait(self, count: int) -> list[tuple[int, int | None]]:
        """The record once it holds ``count`` answers (deadline 10 s)."""
        deadline = time.monotonic() + 10.0
        while len(self.seen) < count:
            assert time.monotonic() < deadline, self.seen
            time.sleep(0.01)  # a polling interval: the SYNCs come every 20 ms
        return list(self.seen)


def answered(b: Bench, inject: str, count: int = 20) -> list[int | None]:
    """The TPDO1 lengths of node 7's next ``count`` answers after ``inject`` (a line)."""
    spy = Answers(b)
    assert answer(b.emulator, inject).startswith(f"ok {inject}")
    start = len(spy.seen)  # the answers before the injection (no count pending yet)
    return [length for _, length in spy.wait(start + count)[start:]]


def test_tpdo_skip_leaves_the_syncs_asked_unanswered(active: Bench) -> None:
    lengths = answered(active, f"tpdo-skip {NODE} cycles=5")
    assert lengths[:5] == [None] * 5 and None not in lengths[5:], lengths


def test_tpdo_skip_until_cleared_and_the_driver_sees_the_node_stale(active: Bench) -> None:
    assert answered(active, f"tpdo-skip {NODE}") == [None] * 20
    assert active.cycles_until(lambda snap: bool(snap.status[JOINT] & STALE))
    lengths = answered(active, f"clear {NODE}", 5)
    assert None not in lengths, lengths


def test_a_short_tpdo_is_counted_malformed(active: Bench) -> None:
    full = answered(active, "status", 1)[0]
    assert full is not None
    lengths = answered(active, f"tpdo-short {NODE} cycles=5")
    assert lengths == [full - 1] * 5 + [full] * 15, lengths
    assert active.cycles_until(lambda _: active.driver.counters.malformed >= 1)


def test_synthetic_error_frames_reach_the_driver_by_class(active: Bench) -> None:
    reply = answer(active.emulator, "error-frame classes=0x004 data=0010 count=3")
    assert reply.startswith("ok"), reply

    def counted(_: object) -> bool:
        errors = active.driver.diagnostics()["errors"]
        return isinstance(errors, dict) and errors.get("controller") == 3

    assert active.cycles_until(counted), active.driver.diagnostics()
    assert active.driver.diagnostics()["error_passive"] is True
    assert active.driver.state is LifecycleState.ACTIVE  # error-passive alone is no fault


@pytest.mark.parametrize(("line", "why"), [
    ("tpdo-skip", "needs a NODE"),
    ("tpdo-skip 7 cycles=0", "cycles must be at least 1"),
    ("tpdo-short 7 cycles=x", "cycles='x' is no valid value"),
    ("fault 5 colour=red", "fault takes no key 'colour'"),
    ("fault 5 count=3", "fault takes no key 'count' (its keys: code, persistent, schunk)"),
    ("fault 5 persistent=maybe", "persistent='maybe' is no valid value"),
    ("error-frame cycles=2", "error-frame takes no key 'cycles'"),
    ("disable 4 code=1", "disable takes no key 'code' (its keys: none)"),
    ("fault 99", "no emulated node 99"),
    ("fault 5,99", "no emulated node 99"),
    ("heat 3,1", "node 1 is no LWA4 module"),
    ("tpdo-skip 5,x", "NODE '5,x': node IDs"),
    ("bogus 5", "unknown fault 'bogus'"),
    ("status now", "status takes no arguments"),
    ("quit", "only on stdin"),
    ("error-frame classes=0", "classes 1...0x1FFFFFFF"),
    ("error-frame data=00112233445566778899", "at most 8 bytes"),
])
def test_a_bad_line_is_refused_naming_what_is_wrong_and_injects_nothing(
        active: Bench, line: str, why: str) -> None:
    reply = answer(active.emulator, line)
    assert reply.startswith(f"error {line}:") and why in reply, reply
    assert all(d.state is State.OPERATION_ENABLED for d in active.emulator.drives)
    assert all(not d.injected.fault_cause for d in active.emulator.drives)  # none, not some
    assert all(not (d.injected.tpdo_skip or d.injected.tpdo_short)
               for d in active.emulator.drives)


def test_the_control_socket_answers_lines_and_injects(active: Bench, tmp_path: Path) -> None:
    path = tmp_path / "emulator.sock"
    control = ControlSocket(active.emulator, path)
    try:
        replies = send_lines(path, ["status", "fault 5 persistent=0", "bogus 5"])
        assert replies[0].startswith("ok status syncs="), replies
        assert replies[1] == "ok fault 5 persistent=0"
        assert replies[2].startswith("error bogus 5: unknown fault"), replies
        assert active.emulator.drive(5).state in (State.FAULT, State.FAULT_REACTION_ACTIVE)
        assert send_lines(path, ["status"])[0].startswith("ok status")  # a second client
        assert emulate(["--control", str(path), "--send", "status"]) == 0
        assert emulate(["--control", str(path), "--send", "bogus 1"]) == 1
    finally:
        control.close()
    control.close()  # idempotent
    assert not path.exists()
    with pytest.raises(OSError):
        send_lines(path, ["status"])


def test_the_control_socket_survives_bad_bytes_and_is_not_taken_over(
        active: Bench, tmp_path: Path) -> None:
    path = tmp_path / "emulator.sock"
    control = ControlSocket(active.emulator, path)
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as raw:
            raw.connect(str(path))
            raw.sendall(b"fault \xff\n")
            assert raw.makefile("rb").readline().startswith(b"error fault ")
        assert send_lines(path, ["status"])[0].startswith("ok status")  # still served
        with pytest.raises(FileExistsError, match="another emulator serves"):
            ControlSocket(active.emulator, path)
        assert send_lines(path, ["status"])[0].startswith("ok status")
    finally:
        control.close()
    path.touch()  # not a socket: a path of something else is never removed
    with pytest.raises(OSError):
        ControlSocket(active.emulator, path)
    assert path.exists()


def test_the_client_without_an_emulator_says_so(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert emulate(["--control", str(tmp_path / "none.sock"), "--send", "status"]) == 2
    assert "no emulator at" in capsys.readouterr().err
    assert emulate(["--send", "status"]) == 2
    assert "--send needs --control PATH" in capsys.readouterr().err


@pytest.mark.parametrize(("value", "why"), [("999", "999 must be >= 1000"),
                                            ("3600001", "3600001 must be <= 3600000"),
                                            ("1e4", "'1e4' is not a whole number")])
def test_a_temperature_period_outside_the_device_file_is_refused(
        value: str, why: str, capsys: pytest.CaptureFixture[str]) -> None:
    """By the shared argparse types (wmmd.argtypes): exit 2, the option named."""
    with pytest.raises(SystemExit) as exc:
        emulate(["--channel", "none", "--temperature-period-ms", value])
    assert exc.value.code == 2
    assert f"argument --temperature-period-ms: {why}" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["1000", "3600000"])
def test_a_temperature_period_at_the_device_files_bounds_is_taken(value: str) -> None:
    from sim.emulator.cli import temperature_period_ms
    assert temperature_period_ms(value) == int(value)
