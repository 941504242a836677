"""Whatever fails, every drive stops and the daemon says why (daemon, emulator and candump as
processes on a vcan; every time below is read from the candump record).

What the fault matrix (test_fault_matrix_vcan.py, every scenario in HOLD) does not: one
daemon serves clock steps and a node rebooted mid-task (its configuration lost, the reset
writes it again, 0x1016 among it), in the order written; SIGSTOP and SIGKILL mid-task get a
daemon each of their own.
On a host vcan the issue's targets are asserted (a fault named within one cycle of its
frame, every drive stopped within 100 ms of the last cycle); under User-Mode-Linux the same
order of events, the times recorded in ``out/can/figures.txt``, a drive's own stop bounded
by 400 ms beyond the bench's configured timeouts.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from tests.vcan.conftest import CHANNEL
from tests.vcan.procs import (
    BENCH,
    HEARTBEAT_LOSS,
    NODES,
    PERIOD,
    PLANT,
    RECORD_DIR,
    START_TIMEOUT,
    TARGETS,
    UML,
    UML_DETECTION,
    UML_SLACK,
    DaemonProcess,
    EmulatorProcess,
    assert_stopped_after_last_cycle,
    command,
    figure,
    reset_until_hold,
)
from tests.vcan.record import SYNC_ID, BusRecorder, frames_of, quick_stop_window

pytestmark = pytest.mark.vcan

CONSUMER_HEARTBEAT_SUB1 = b"\x16\x10\x01"
"""An SDO request's multiplexer for 0x1016 sub1 (index little-endian, then subindex)."""


def daemon_config(tmp_path: Path, name: str, port: int) -> Path:
    """The bench with commands on ``port`` (loopback)."""
    path = tmp_path / f"{name}.yaml"
    path.write_text(f"base: {BENCH}\ntelemetry:\n  enabled: true\n  listen: "
                    f"[tcp/127.0.0.1:{port}]\n  commands: {{enabled: true}}\n")
    return path


class Bench:
    """The shared daemon of this module and its emulator."""

    def __init__(self, emu: EmulatorProcess, daemon: DaemonProcess, cfg: Path) -> None:
        self.emu, self.daemon, self.cfg = emu, daemon, cfg

    def state(self) -> str:
        """The daemon's state, from ``wmmd status``."""
        return str(json.loads(command(self.cfg, "status"))["state"])

    def reset(self) -> None:
        """``wmmd cmd reset`` until the daemon is back in HOLD (a heartbeat comes back
        within a producer period or two)."""
        reset_until_hold(self.cfg, 120.0)


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    tmp = tmp_path_factory.mktemp("stops")
    emu = EmulatorProcess(CHANNEL, RECORD_DIR / "stops.emulator.log", plant=PLANT)
    cfg = daemon_config(tmp, "stops", 7565)
    daemon = DaemonProcess(cfg, RECORD_DIR / "daemon-stops.log")
    try:
        daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
        yield Bench(emu, daemon, cfg)
    finally:
        daemon.stop(timeout=60)
        emu.stop()


@pytest.fixture
def bench(shared: Bench) -> Bench:
    """The shared daemon in HOLD with every injected fault cleared, whatever the test
    before it left."""
    for node in NODES:
        shared.emu.inject(f"clear {node}")
    if shared.daemon.proc.poll() is None and shared.state() != "hold":
        shared.reset()
    return shared


def assert_all_quick_stopped(frames: list[can.Message], t0: float, what: str,
                             t_frame: float) -> None:
    """Every node's quick-stop RPDO before the next SYNC, after ``t0``; on a host vcan within
    one cycle of ``t_frame`` (the frame that shows the fault: at most one SYNC between them,
    the one whose TPDOs came after its deadline) and one period; in UML the time and the
    cycles are figures (the guest's share of a shared host), held to a hang bound."""
    t_qs, _t_sync, nodes = quick_stop_window([m for m in frames if m.timestamp >= t0], NODES)
    assert nodes == set(NODES), f"{what}: no quick stop for nodes {set(NODES) - nodes}"
    syncs = sum(1 for m in frames if m.arbitration_id == SYNC_ID and t_frame < m.timestamp
                < t_qs)
    latency = t_qs - t_frame
    figure(f"{what}: quick stop on all 8 nodes (before the next SYNC) {latency * 1e3:.1f} ms "
           f"and {syncs} SYNC(s) after the frame that showed it")
    if TARGETS:
        assert syncs <= 1, f"{what}: {syncs} cycles between the frame and the quick stop"
        assert latency <= PERIOD, f"{what}: {latency * 1e3:.0f} ms"
    else:
        assert latency <= UML_DETECTION, f"{what}: {latency * 1e3:.0f} ms"


@pytest.mark.skipif(not UML, reason="steps the wall clock: only inside User-Mode-Linux")
def test_wall_clock_steps_change_nothing(bench: Bench) -> None:
    """+2 s: no false loss over 2 s of cycles; then a node falls silent and the clock steps
    -10 s at once: its loss is still named on time (a wall-clock deadline would wait 10 s
    more). The guest's monotonic clock is untouched by ``clock_settime``; the net step is
    undone at the end."""
    stepped = 0.0
    try:
        before = bench.emu.syncs()
        time.clock_settime(time.CLOCK_REALTIME, time.time() + 2.0)
        stepped += 2.0
        while bench.emu.syncs() < before + 2.0 / PERIOD:  # 2 s of cycles
            assert bench.daemon.proc.poll() is None
            time.sleep(PERIOD)  # a polling interval: asked back to back, the emulator's
            # status answers took the guest's CPU from the daemon, whose receiving thread
            # fell seconds behind the bus
        assert not bench.daemon.seen("-> FAULT"), "a +2 s step faulted the daemon"
        t0 = time.monotonic()
        bench.emu.inject("heartbeat-stop 5")
        time.clock_settime(time.CLOCK_REALTIME, time.time() - 10.0)
        stepped -= 10.0
        line = bench.daemon.expect("-> FAULT", HEARTBEAT_LOSS + 10)
        detected = time.monotonic() - t0
    finally:
        time.clock_settime(time.CLOCK_REALTIME, time.time() - stepped)
    assert "node 5" in line and "heartbeat lost" in line, line
    figure(f"clock steps of +2 s, then -10 s as node 5 fell silent: its heartbeat loss named "
           f"{detected * 1e3:.0f} ms after (lost after {HEARTBEAT_LOSS * 1e3:.0f} ms)")
    assert detected <= HEARTBEAT_LOSS + UML_SLACK, f"{detected * 1e3:.0f} ms"
    bench.emu.inject("clear 5")
    bench.reset()


def test_a_rebooted_node_is_named_within_a_cycle_of_its_boot_up_and_reset_recovers(
        bench: Bench, recorder: BusRecorder) -> None:
    """Last of the shared daemon: mid-task, the node's drive stops following while the
    others move. It lost its configuration: the reset writes it again (the consumer
    heartbeat 0x1016 among it, by SDO to that node) and the daemon is back in HOLD; SIGTERM
    still ends the run cleanly."""
    command(bench.cfg, "start", "demo")
    bench.daemon.expect("state HOLD -> RUNNING", 30)
    t0 = time.time()
    bench.emu.inject("reboot 5 operational")
    line = bench.daemon.expect("-> FAULT", 10)
    assert "node 5" in line and "boot-up" in line, line
    t_reset = time.time()
    bench.reset()
    frames = recorder.stop()
    boot = [m.timestamp for m in frames_of(frames, 0x705) if m.timestamp >= t0
            and bytes(m.data[:1]) == b"\x00"]
    assert boot, "no boot-up frame of node 5 in the record"
    assert_all_quick_stopped(frames, t0, "node rebooted (boot-up, then operational)", boot[0])
    written = [m for m in frames_of(frames, 0x605) if m.timestamp >= t_reset
               and bytes(m.data[1:4]) == CONSUMER_HEARTBEAT_SUB1]
    assert written, "the reset wrote no 0x1016 to node 5"
    assert bench.daemon.stop(timeout=60) == 0


def own_daemon(shared: Bench, tmp_path: Path, name: str, port: int) -> tuple[Path,
                                                                         DaemonProcess]:
    """A daemon of its own, in HOLD, on the shared emulator
    (the shared daemon ended first: one master and one set of drives on the bus; a second
    emulator would answer every SDO request twice)."""
    shared.daemon.stop(timeout=60)  # idempotent
    for node in NODES:
        shared.emu.inject(f"clear {node}")
    cfg = daemon_config(tmp_path, name, port)
    daemon = DaemonProcess(cfg, RECORD_DIR / f"daemon-{name}.log")
    try:
        daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
    except BaseException:
        daemon.stop()
        raise
    return cfg, daemon


def test_a_sigstopped_daemon_leaves_every_drive_stopped_and_reset_recovers(
        shared: Bench, recorder: BusRecorder, tmp_path: Path) -> None:
    cfg, daemon = own_daemon(shared, tmp_path, "sigstop", 7567)
    try:
        command(cfg, "start", "demo")
        daemon.expect("state HOLD -> RUNNING", 30)
        t_stop = time.time()
        daemon.proc.send_signal(signal.SIGSTOP)
        try:
            shared.emu.wait_stopped()
        finally:
            daemon.proc.send_signal(signal.SIGCONT)
        line = daemon.expect("-> FAULT", 10)
        assert "node" in line, line
        frames = recorder.stop()
        for node in NODES:
            shared.emu.inject(f"clear {node}")
        reset_until_hold(cfg, 120.0)
    finally:
        rc = daemon.stop(timeout=60)
    assert rc == 0, f"the SIGCONTed daemon exited {rc} on SIGTERM; log {daemon.log}"
    assert_stopped_after_last_cycle(frames, t_stop, "daemon SIGSTOPped mid-task")


def test_a_sigkilled_daemon_leaves_every_drive_stopped(
        shared: Bench, recorder: BusRecorder, tmp_path: Path) -> None:
    cfg, daemon = own_daemon(shared, tmp_path, "kill", 7566)
    try:
        command(cfg, "start", "demo")
        daemon.expect("state HOLD -> RUNNING", 30)
        t_kill = time.time()
        daemon.proc.kill()
        assert daemon.wait(30) == -signal.SIGKILL
        shared.emu.wait_stopped()
    finally:
        daemon.stop()
    frames = recorder.stop()
    assert_stopped_after_last_cycle(frames, t_kill, "daemon SIGKILLed mid-task")
