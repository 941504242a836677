"""The fault matrix (issue 15): every way the bus can fail, played by the emulator through its
control socket, against the daemon as a process; each scenario a test recording when the
fault was detected, whether every drive was quick-stopped before the next SYNC, how it was
recovered and in what time, and that nothing was lost (odometry and learned state).

Times are read from candump's record of the bus (the frame that showed the fault to the
first quick-stop RPDO), except where no frame shows the fault (error frames: candump does not
record them; an exception in the controller): there from the moment of the injection. One
daemon serves every scenario that a ``reset`` recovers from, in the order written (its base
moved first, so that a lost odometry shows); the last ones end it by SIGKILL, start one that
cannot start (a node never seen) and one that resets the drives it finds in FAULT. The rows
go to ``out/can/matrix.md`` (docs/can.md, "The fault matrix"). On a host vcan the issue's
targets are asserted; under User-Mode-Linux the times are figures, held to bounds that only
a hang breaks (:data:`tests.vcan.procs.UML_DETECTION`).

The daemon runs with ``safety.on_violation: fault``: stale data (a TPDO missing or short for
``stale_cycles``) then latches FAULT and disables every drive (the deactivation's disable
operation to all 8 in one cycle, each holding its joint while the brake engages); with the
default ``hold`` it holds the measured position instead (docs/can.md).
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest

from sim.emulator.cli import send_lines
from tests.vcan.conftest import CHANNEL
from tests.vcan.procs import (
    BENCH,
    NODES,
    PERIOD,
    PLANT,
    RECORD_DIR,
    TARGETS,
    UML,
    UML_DETECTION,
    DaemonProcess,
    EmulatorProcess,
    ask,
    bus_options,
    command,
    figure,
)
from tests.vcan.record import (
    SYNC_ID,
    BusRecorder,
    assert_shutdown,
    frames_of,
    own_stop_latency,
    quick_stop_window,
)

pytestmark = pytest.mark.vcan

START_TIMEOUT = 180.0
"""s: a cold start of the daemon under User-Mode-Linux."""
RESET_DEADLINE = 120.0
"""s: a reset's deadline (15 s is the UML target; a loaded guest takes longer)."""
RESET_RETRY = 1.0
"""s between two resets refused (a heartbeat comes back within a producer period or two)."""
BUS = bus_options(CHANNEL)
HEARTBEAT_LOSS = BUS.heartbeat_producer_time * BUS.heartbeat_loss_periods
STALE_CYCLES = 40 if UML else 3
"""The bench's safety.stale_cycles (tests/vcan/wmmd-vcan-uml.yaml; the default on a host)."""
ODOMETRY_KEPT = 0.005
"""m: how far the odometry may move across a fault and its reset while the base rests."""
PORT = 7569
CHECKPOINT = 2.0
"""s: the daemon's learned-state checkpoint period (``state.period_s``): what a SIGKILL may
lose of the learning."""
MASTER_LOSS = max(BUS.master_heartbeat_timeout, BUS.sync_timeout_factor * PERIOD)
"""s: the drives' own time to notice that the master is gone."""
BUGGY = Path(__file__).with_name("buggy_run.py")
ALL = ",".join(str(n) for n in NODES)
MATRIX = RECORD_DIR / "matrix.md"
STATE_BITS, OPERATION_ENABLED = 0x6F, 0x27
DIAGNOSTICS_UPLOAD = b"\x40\x0d\x20\x01"
"""An SDO upload request of 0x200D:1 (the diagnostics channel's board temperature)."""
QUICK_STOP = 0x0002
DISABLE_OPERATION = 0x0007
"""The first controlword of the deactivation that ``on_violation: fault`` makes (a
controlled stop: each drive holds its joint while its brake engages)."""


@dataclass
class Row:
    """One scenario's line of the matrix (times in ms and s; None: not applicable)."""

    scenario: str
    evidence: str
    detection_ms: float | None
    quick_stop: str
    recovery: str
    recovery_s: float | None
    kept: str
    timeout: float = 0.0
    """s the fault must last before it is one (a heartbeat's loss time, stale_cycles)."""

    def markdown(self) -> str:
        det = "–" if self.detection_ms is None else f"{self.detection_ms:.0f}"
        if self.detection_ms is not None and self.timeout:
            det += (f" ({self.detection_ms - self.timeout * 1e3:.0f} past its "
                    f"{self.timeout * 1e3:.0f} ms timeout)")
        rec = "–" if self.recovery_s is None else f"{self.recovery_s:.1f}"
        return (f"| {self.scenario} | {self.evidence} | {det} | {self.quick_stop} | "
                f"{self.recovery} | {rec} | {self.kept} |")


ROWS: list[Row] = []


class Matrix:
    """The emulator (with its control socket), the shared daemon and its configuration."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.socket = tmp / "emulator.sock"
        self.cfg = tmp / "matrix.yaml"
        self.cfg.write_text(
            f"base: {BENCH}\nsafety: {{on_violation: fault}}\n"
            f"state: {{enabled: true, directory: {tmp / 'state'}, period_s: {CHECKPOINT}}}\n"
            "socketcan:\n  diagnostics: {interval: 0.5}\n"
            f"telemetry:\n  enabled: true\n  listen: [tcp/127.0.0.1:{PORT}]\n"
            "  commands: {enabled: true}\n")
        self.emu = self.start_emulator("matrix")
        self.daemon = DaemonProcess(self.cfg, RECORD_DIR / "daemon-matrix.log",
                                    argv0=(sys.executable, str(BUGGY)))

    def start_emulator(self, name: str) -> EmulatorProcess:
        """An emulator on the bench's bus with its control socket (board temperatures
        refreshed every second, the device file's shortest)."""
        return EmulatorProcess(CHANNEL, RECORD_DIR / f"{name}.emulator.log",
                               "--control", str(self.socket), "--temperature-period-ms",
                               "1000", plant=PLANT)

    def inject(self, line: str) -> float:
        """One injection through the control socket; the time (s, wall clock, the
        record's) it was sent (no frame it makes is older)."""
        t = time.time()
        reply = send_lines(self.socket, [line])[0]
        assert reply.startswith(f"ok {line}"), reply
        return t

    def status(self) -> dict[str, Any]:
        """``wmmd status`` as JSON."""
        return dict(json.loads(command(self.cfg, "status")))

    def clear(self) -> None:
        """Every injected fault cleared (the cut supply released)."""
        self.inject(f"clear {ALL}")
        self.inject(f"sto-release {ALL}")

    def reset(self) -> float:
        """``reset`` until HOLD (refused or failed resets asked again); the time (s) from
        the first request to HOLD."""
        t0 = time.monotonic()
        while True:
            replies = ask(self.cfg, "reset")
            state = self.status()["state"]
            if state == "hold":
                return time.monotonic() - t0
            assert time.monotonic() - t0 < RESET_DEADLINE, \
                f"no reset took within {RESET_DEADLINE} s (state {state}): {replies}"
            time.sleep(RESET_RETRY)  # a polling interval, not a wait for an event


def move_base(m: Matrix) -> None:
    """Teleoperate the base (three pushes, each ending in HOLD after the teleoperation's
    dead-man time): the wheels' positions and the odometry away from 0."""
    for _ in range(3):
        command(m.cfg, "base_velocity", "v=0.1", "omega=0.2")
        m.daemon.expect("-> HOLD", 60)
    odo = m.status()["odometry"]
    assert math.hypot(odo["x"], odo["y"]) > 0.01, f"the base did not move: {odo}"


@pytest.fixture(scope="module")
def matrix(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Matrix]:
    m = Matrix(tmp_path_factory.mktemp("matrix"))
    try:
        m.daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
        move_base(m)
        yield m
    finally:
        m.daemon.stop(timeout=60)
        m.emu.stop()
        _write_table()


def _write_table() -> None:
    """The rows measured, as docs/can.md's table (``out/can/matrix.md``)."""
    if not ROWS:
        return
    where = "User-Mode-Linux (one CPU)" if UML else "host vcan"
    lines = [f"Measured on {where}, SYNC period {PERIOD * 1e3:.0f} ms, by "
             "`python -m tests.vcan -- -m vcan tests/vcan/test_fault_matrix_vcan.py`.", "",
             "| scenario | evidence on the bus | detected (ms) | quick stop | recovery | "
             "recovered in (s) | nothing lost |", "|---|---|---|---|---|---|---|",
             *(r.markdown() for r in ROWS)]
    MATRIX.parent.mkdir(parents=True, exist_ok=True)
    MATRIX.write_text("\n".join(lines) + "\n")


@pytest.fixture
def bench(matrix: Matrix) -> Matrix:
    """The shared daemon in HOLD with every injected fault cleared, whatever the scenario
    before it left."""
    if matrix.daemon.proc.poll() is None:
        matrix.clear()
        if matrix.status()["state"] != "hold":
            matrix.reset()
    return matrix


@dataclass(frozen=True)
class Kept:
    """What must survive a fault and its recovery, read from the status."""

    odometry: tuple[float, float, float]
    rules: int
    samples: int

    @classmethod
    def read(cls, m: Matrix) -> Kept:
        s = m.status()
        odo, learning = s["odometry"], s["learning"]
        return cls((odo["x"], odo["y"], odo["theta"]), int(learning["rules"]),
                   int(learning["samples"]))


def kept(before: Kept, after: Kept, what: str) -> str:
    """Assert the odometry continuous (the base rests) and the learned state kept (rules
    not fewer, the learner's sample count not restarted); the matrix's cell."""
    moved = math.hypot(after.odometry[0] - before.odometry[0],
                       after.odometry[1] - before.odometry[1])
    assert moved <= ODOMETRY_KEPT, f"{what}: odometry jumped {moved * 1e3:.1f} mm"
    assert after.rules >= before.rules, f"{what}: rules {before.rules} -> {after.rules}"
    assert after.samples >= before.samples, \
        f"{what}: the learner restarted (samples {before.samples} -> {after.samples})"
    assert before.samples > 0, f"{what}: the learner learned nothing before the fault"
    return (f"odometry Δ {moved * 1e3:.1f} mm; {after.rules} rules, samples "
            f"{before.samples} → {after.samples}")


def quick_stopped(frames: list[can.Message], t0: float, t_evidence: float,
                  what: str, bound: float, controlword: int = QUICK_STOP) -> tuple[float, str]:
    """Every node's quick-stop RPDO (or ``controlword``'s) before the next SYNC (after
    ``t0``): the detection (the first of them − evidence, ms) asserted within ``bound`` s
    (UML: its hang bound beyond), and the cell."""
    t_qs, _t_sync, nodes = quick_stop_window([m for m in frames if m.timestamp >= t0], NODES,
                                             controlword)
    assert nodes == set(NODES), f"{what}: no 0x{controlword:04X} for nodes " \
                                f"{set(NODES) - nodes}"
    syncs = sum(1 for m in frames if m.arbitration_id == SYNC_ID
                and t_evidence < m.timestamp < t_qs)
    latency = t_qs - t_evidence
    assert latency >= 0, f"{what}: a quick stop before its evidence"
    assert latency <= (bound if TARGETS else bound + UML_DETECTION), \
        f"{what}: detected {latency * 1e3:.0f} ms after the evidence"
    stop = "quick stop" if controlword == QUICK_STOP else f"controlword 0x{controlword:04X}"
    figure(f"matrix, {what}: {stop} on all 8 nodes {latency * 1e3:.1f} ms after the "
           f"evidence, {syncs} SYNC(s) between")
    return latency * 1e3, (f"{stop} to all 8 before the next SYNC ({syncs} SYNC(s) since "
                           "the evidence)")


def emcy_time(frames: list[can.Message], nodes: tuple[int, ...], t0: float,
              last: bool = False) -> float:
    """The first (``last``: the latest first) EMCY of ``nodes`` after ``t0``."""
    firsts = []
    for n in nodes:
        times = [m.timestamp for m in frames_of(frames, 0x80 + n) if m.timestamp >= t0]
        assert times, f"no EMCY from node {n} in the record"
        firsts.append(times[0])
    return max(firsts) if last else min(firsts)


def last_heartbeat(frames: list[can.Message], node: int, before: float) -> float:
    """The node's last heartbeat before ``before``."""
    beats = [m.timestamp for m in frames_of(frames, 0x700 + node) if m.timestamp < before]
    assert beats, f"no heartbeat of node {node} in the record"
    return float(beats[-1])


def leaving_operation(frames: list[can.Message], node: int, t0: float) -> float:
    """The node's first TPDO1 after ``t0`` whose statusword is not Operation Enabled."""
    for m in frames_of(frames, 0x180 + node):
        if m.timestamp >= t0 and int.from_bytes(m.data[:2], "little") & STATE_BITS \
                != OPERATION_ENABLED:
            return float(m.timestamp)
    raise AssertionError(f"node {node}: no TPDO left Operation Enabled")


def first_qs_time(frames: list[can.Message], t0: float) -> float:
    """The first quick-stop RPDO after ``t0``."""
    return quick_stop_window([m for m in frames if m.timestamp >= t0], NODES)[0]


@dataclass(frozen=True)
class Fault:
    """A scenario that faults the shared daemon and a reset recovers: what to inject, what
    the FAULT names, the frame that shows it, how close the stop must follow (s)."""

    inject: str
    names: tuple[str, ...]
    evidence: str
    find: Callable[[list[can.Message], float], float]
    bound: float = PERIOD
    controlword: int = QUICK_STOP
    """The stop every node must get before the next SYNC."""
    timeout: float = 0.0
    """s the fault must last before it is one (:attr:`Row.timeout`)."""


def _stale_bound() -> float:
    return (STALE_CYCLES + 2) * PERIOD


FAULTS: dict[str, Fault] = {
    "heartbeat stop (node 5)": Fault(
        "heartbeat-stop 5", ("node 5", "heartbeat lost"), "node 5's last heartbeat",
        lambda f, t0: last_heartbeat(f, 5, first_qs_time(f, t0)), HEARTBEAT_LOSS + 0.15,
        timeout=HEARTBEAT_LOSS),
    "silence (node 5: no frame at all)": Fault(
        "silence 5", ("node 5", "heartbeat lost"), "node 5's last heartbeat",
        lambda f, t0: last_heartbeat(f, 5, first_qs_time(f, t0)), HEARTBEAT_LOSS + 0.15,
        timeout=HEARTBEAT_LOSS),
    "EMCY (node 5, no state change)": Fault(
        "emcy 5", ("node 5", "EMCY 0xFF00"), "node 5's EMCY",
        lambda f, t0: emcy_time(f, (5,), t0)),
    "drive FAULT (node 5, persistent)": Fault(
        "fault 5", ("node 5", "EMCY 0xFF00"), "node 5's EMCY",
        lambda f, t0: emcy_time(f, (5,), t0)),
    "drive disabled by itself (node 4)": Fault(
        "disable 4", ("node 4", "left Operation Enabled"), "node 4's TPDO1 not enabled",
        lambda f, t0: leaving_operation(f, 4, t0)),
    "quick stop by itself (node 6)": Fault(
        "quickstop 6", ("node 6", "left Operation Enabled"), "node 6's TPDO1 not enabled",
        lambda f, t0: leaving_operation(f, 6, t0)),
    "two nodes FAULT in one cycle (4, 6)": Fault(
        "fault 4,6", ("node 4", "node 6"), "the later EMCY of nodes 4 and 6",
        lambda f, t0: emcy_time(f, (4, 6), t0, last=True)),
    "TPDO of wrong length (node 7)": Fault(
        "tpdo-short 7", ("stale data", "arm_5"), f"node 7's first short TPDO1 "
        f"({STALE_CYCLES} stale cycles tolerated: safety.stale_cycles)",
        lambda f, t0: next(m.timestamp for m in frames_of(f, 0x187) if m.timestamp >= t0
                           and m.dlc < 8), _stale_bound(), DISABLE_OPERATION,
        STALE_CYCLES * PERIOD),
    "TPDO missing (node 3)": Fault(
        "tpdo-skip 3", ("stale data", "arm_1"), f"the first SYNC node 3 left unanswered "
        f"({STALE_CYCLES} stale cycles tolerated: safety.stale_cycles)",
        lambda f, t0: next(m.timestamp for m in f if m.arbitration_id == SYNC_ID
                           and m.timestamp >= t0), _stale_bound(), DISABLE_OPERATION,
        STALE_CYCLES * PERIOD),
    "wheel node rebooted (node 1, configuration lost)": Fault(
        "reboot 1 operational", ("node 1", "boot-up"), "node 1's boot-up frame",
        lambda f, t0: next(m.timestamp for m in frames_of(f, 0x701) if m.timestamp >= t0
                           and bytes(m.data[:1]) == b"\x00")),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_a_bus_fault_stops_every_drive_and_one_reset_recovers(
        name: str, bench: Matrix, recorder: BusRecorder) -> None:
    f = FAULTS[name]
    before = Kept.read(bench)
    t0 = bench.inject(f.inject)
    line = bench.daemon.expect("-> FAULT", 30)
    assert all(n in line for n in f.names), line
    bench.clear()
    recovery = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, f.find(frames, t0), name, f.bound,
                                    f.controlword)
    ROWS.append(Row(name, f.evidence, detection, stop, "one `reset`", recovery,
                    kept(before, Kept.read(bench), name), f.timeout))


def test_sto_on_every_drive_then_release(bench: Matrix, recorder: BusRecorder) -> None:
    name = "STO on all 8 drives, then release"
    before = Kept.read(bench)
    t0 = bench.inject(f"sto {ALL}")
    line = bench.daemon.expect("-> FAULT", 30)
    assert all(f"node {n} EMCY" in line for n in NODES), line
    ask(bench.cfg, "reset")  # refused while the cut holds: every node still in FAULT
    bench.daemon.expect("still in fault after the fault reset", 120)
    t_release = bench.inject(f"sto-release {ALL}")
    recovery = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, emcy_time(frames, NODES, t0), name, PERIOD)
    assert not [m for m in frames if m.timestamp >= t_release
                and 0x600 < m.arbitration_id <= 0x67F
                and bytes(m.data[:4]) != DIAGNOSTICS_UPLOAD], \
        "an SDO request after the release (but the diagnostics channel's 0x200D:1 uploads)"
    ROWS.append(Row(name, "the first EMCY (0x3222 LWA4, 0x5441 wheels)", detection,
                    stop + "; one FAULT naming all 8", "reset refused during the cut; one "
                    "`reset` after the release (no SDO, no commutation)", recovery,
                    kept(before, Kept.read(bench), name)))


ERROR_FRAMES = {  # scenario: (line, what the FAULT names)
    f"bus errors past the limit ({BUS.bus_error_limit + 5} at once)": (
        f"error-frame classes=0x088 data=0000040A count={BUS.bus_error_limit + 5}",
        "CAN bus errors"),
    "bus-off, then the controller restarted": ("error-frame classes=0x040", "bus off"),
}


@pytest.mark.parametrize("name", list(ERROR_FRAMES))
def test_error_frames_fault_and_one_reset_recovers(name: str, bench: Matrix,
                                                   recorder: BusRecorder) -> None:
    inject, named = ERROR_FRAMES[name]
    before = Kept.read(bench)
    t0 = bench.inject(inject)
    line = bench.daemon.expect("-> FAULT", 30)
    assert named in line, line
    if "bus-off" in name:  # a reset is refused until then (test_can_errors_vcan.py)
        bench.inject("error-frame classes=0x100")  # restart-ms on a real adapter
    recovery = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, t0, name, PERIOD)
    ROWS.append(Row(f"{name} (synthetic error frames)", "the injection (candump records no "
                    "error frames)", detection, stop, "one `reset`" + (
                        " once the interface is back" if "bus-off" in name else ""),
                    recovery, kept(before, Kept.read(bench), name)))


def no_fault_for(m: Matrix, cycles: int) -> None:
    """``cycles`` SYNCs pass (counted by the emulator) and the daemon is still in HOLD."""
    target = m.emu.syncs() + cycles
    deadline = time.monotonic() + 60.0
    while m.emu.syncs() < target:
        assert time.monotonic() < deadline, "the bus stopped"
        time.sleep(PERIOD)  # a polling interval
    assert not m.daemon.seen("-> FAULT"), "faulted"
    assert m.status()["state"] == "hold"


def test_error_passive_is_counted_and_named_not_a_fault(bench: Matrix) -> None:
    name = "error-passive (synthetic error frame)"
    before = Kept.read(bench)
    bench.inject("error-frame classes=0x004 data=0030")
    deadline = time.monotonic() + 30.0
    while not bench.status()["bus"].get("error_passive"):
        assert time.monotonic() < deadline, "error-passive not on the status"
        time.sleep(0.5)  # a polling interval
    no_fault_for(bench, 20)
    bench.inject("error-frame classes=0x004 data=0040")  # back to error-active
    ROWS.append(Row(name, "the injection", None, "none (no fault: counted, `bus.error_passive` "
                    "on the status, a warning)", "none needed", None,
                    kept(before, Kept.read(bench), name)))


def test_a_flood_of_unknown_frames_is_counted_not_fatal(bench: Matrix) -> None:
    name = "a flood of unknown and malformed frames (1 kHz, 2 s)"
    before = Kept.read(bench)
    unexpected = int(bench.status()["bus"]["unexpected"])
    bench.inject("flood 4 duration=2")
    no_fault_for(bench, int(2.0 / PERIOD))
    bus = bench.status()["bus"]
    assert int(bus["unexpected"]) > unexpected, bus
    ROWS.append(Row(name, "the frames", None, "none (no fault: counted as `unexpected`, "
                    "`malformed`)", "none needed", None, kept(before, Kept.read(bench), name)))


def test_a_board_temperature_past_the_hold_level_warns(bench: Matrix) -> None:
    name = "diagnostics threshold crossed (node 6's board at 80 °C)"
    before = Kept.read(bench)
    t0 = time.monotonic()
    bench.inject("heat 6 celsius=80")
    bench.daemon.expect("above the warning level", 60)
    line = bench.daemon.expect("above the HOLD level", 30)
    detection = time.monotonic() - t0
    assert "node 6" in line, line
    bench.inject("heat 6 celsius=25")
    assert bench.status()["state"] == "hold"
    ROWS.append(Row(name, "the module's next 0x200D:1 refresh (every 1 s) and read (every "
                    "0.5 s per module)", detection * 1e3, "none: a warning event, then HOLD",
                    "cools by itself", None, kept(before, Kept.read(bench), name)))


def test_the_operators_estop(bench: Matrix, recorder: BusRecorder) -> None:
    name = "the operator's e-stop (`wmmd cmd estop`)"
    before = Kept.read(bench)
    t0 = time.time()
    command(bench.cfg, "estop")
    bench.daemon.expect("-> ESTOP", 30)
    recovery = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, t0, name, 2 * PERIOD)
    ROWS.append(Row(name, "the command sent", detection, stop, "one `reset` (never "
                    "automatic)", recovery, kept(before, Kept.read(bench), name)))


def test_an_exception_in_the_controller(bench: Matrix, recorder: BusRecorder) -> None:
    name = "an exception in the controller"
    before = Kept.read(bench)
    t0 = time.time()
    bench.daemon.proc.send_signal(signal.SIGUSR2)  # arm: the controller raises
    try:
        line = bench.daemon.expect("-> FAULT", 30)
    finally:
        bench.daemon.proc.send_signal(signal.SIGUSR2)  # disarm
    assert "exception in the controller" in line and "ZeroDivisionError" in line, line
    recovery = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, t0, name, 2 * PERIOD)
    ROWS.append(Row(name, "the signal that armed it", detection, stop, "one `reset`",
                    recovery, kept(before, Kept.read(bench), name)))


def own_stops(frames: list[can.Message], t_stop: float, what: str) -> tuple[float, str]:
    """Every node's own EMCY after the last SYNC before ``t_stop``: the worst (ms)."""
    worst = max(own_stop_latency(frames, NODES, t_stop, PERIOD).values())
    assert worst <= (0.1 if TARGETS else MASTER_LOSS + UML_DETECTION), \
        f"{what}: a drive stopped {worst * 1e3:.0f} ms after the last SYNC"
    return worst * 1e3, "every drive by itself (its EMCY: 0x1016 or 0x200E)"


def test_a_hung_daemon(bench: Matrix, recorder: BusRecorder) -> None:
    name = "the daemon hung (SIGSTOP), then continued"
    before = Kept.read(bench)
    t_stop = time.time()
    bench.daemon.proc.send_signal(signal.SIGSTOP)
    try:
        bench.emu.wait_stopped()
    finally:
        bench.daemon.proc.send_signal(signal.SIGCONT)
    bench.daemon.expect("-> FAULT", 30)
    recovery = bench.reset()
    frames = recorder.stop()
    detection, stop = own_stops(frames, t_stop, name)
    ROWS.append(Row(name, "the last SYNC", detection, stop, "one `reset`", recovery,
                    kept(before, Kept.read(bench), name), MASTER_LOSS))


def test_the_emulator_killed_and_restarted(bench: Matrix, recorder: BusRecorder) -> None:
    """Every drive gone at once (kill -9 of the process playing them): every heartbeat
    lost, one FAULT; restarted, every node boots (the wheels count from 0 again): one reset
    configures them all again by SDO and the odometry runs on."""
    name = "the emulator killed (-9) and restarted"
    before = Kept.read(bench)
    t0 = time.time()
    bench.emu.proc.kill()
    bench.emu.stop()
    line = bench.daemon.expect("-> FAULT", 30)
    assert "heartbeat lost" in line, line
    bench.emu = bench.start_emulator("matrix-restarted")
    recovery = bench.reset()
    frames = recorder.stop()
    beats = [last_heartbeat(frames, n, first_qs_time(frames, t0)) for n in NODES]
    detection, stop = quick_stopped(frames, t0, max(beats), name, HEARTBEAT_LOSS + 0.15)
    ROWS.append(Row(name, "the last heartbeat", detection, stop, "restarted; one `reset` "
                    "(every node configured again)", recovery,
                    kept(before, Kept.read(bench), name), HEARTBEAT_LOSS))


def test_the_daemon_killed_then_a_node_never_seen_then_drives_found_in_fault(
        bench: Matrix, recorder: BusRecorder) -> None:
    """Last: the shared daemon SIGKILLed (every drive stops by itself, in FAULT); a daemon
    started while node 8 is silent fails its start-up within boot_timeout naming node 8;
    with node 8 back, a daemon started fault-resets the drives it finds in FAULT before
    SYNC starts, reaches HOLD with the learned state of the last checkpoint (odometry is not
    persisted: it starts at 0) and ends cleanly on SIGTERM."""
    before = Kept.read(bench)
    t_kill = time.time()
    bench.daemon.proc.kill()
    assert bench.daemon.wait(30) == -signal.SIGKILL
    bench.emu.wait_stopped()
    bench.inject("silence 8")
    t_start = time.monotonic()
    failing = DaemonProcess(bench.cfg, RECORD_DIR / "daemon-matrix-node-missing.log")
    rc = failing.wait(START_TIMEOUT)
    failed_after = time.monotonic() - t_start
    failing.stop()
    log = failing.log.read_text()
    assert rc != 0 and "node 8" in log and "Traceback" not in log, log[-3000:]
    bench.inject("clear 8")
    t_start = time.monotonic()
    bench.daemon = DaemonProcess(bench.cfg, RECORD_DIR / "daemon-matrix-restarted.log")
    bench.daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
    restarted = time.monotonic() - t_start
    after = Kept.read(bench)
    assert bench.daemon.stop(timeout=60) == 0
    frames = recorder.stop()
    assert_shutdown(frames, NODES, path=(0x0007, 0x0006))
    lost = before.samples - after.samples
    assert after.rules >= before.rules and lost <= CHECKPOINT / PERIOD + 1, (before, after)
    detection, stop = own_stops(frames, t_kill, "daemon SIGKILLed")
    ROWS.append(Row("the daemon killed (-9)", "the last SYNC", detection, stop,
                    "the daemon started again (systemd's `Restart=`)", restarted,
                    f"learned state from the last checkpoint ({CHECKPOINT:g} s): {after.rules} "
                    f"rules, samples {before.samples} → {after.samples}; odometry from 0",
                    MASTER_LOSS))
    ROWS.append(Row("a node never seen at start-up (node 8 silent)", "no boot-up or "
                    "heartbeat within boot_timeout", None, f"no drive enabled (start-up "
                    f"failed, exit {rc}, naming node 8)", "start again once it answers",
                    failed_after, "–"))
    ROWS.append(Row("drives in FAULT at start-up (left by the killed daemon)", "their "
                    "statusword at start-up", None, "none needed (no drive enabled)",
                    "fault-reset by the start-up before SYNC", restarted, "–"))
