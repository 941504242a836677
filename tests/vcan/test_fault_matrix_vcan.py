"""The fault matrix (issue 15): every way the bus can fail, played by the emulator through its
control socket, against the daemon as a process; each scenario a test recording when the
fault was detected, whether every drive was quick-stopped before the next SYNC, how it was
recovered and in what time, and that nothing was lost (odometry and learned state).

Times are read from candump's record of the bus (the frame that showed the fault to the
first quick-stop RPDO), except where no frame shows the fault (error frames: candump does not
record them; an exception in the controller): there from the moment of the injection. One
daemon serves every scenario that a ``reset`` recovers from, in the order written (its base
moved first, so that a lost odometry shows), then ends on SIGTERM; the last rows kill a
daemon of their own, start one that cannot start (a node never seen) and, after a power
cycle of the drives with a module in FAULT, one that resets it at start-up. The rows go to
``out/can/matrix.md`` (docs/can.md, "The fault matrix"). On a host vcan the issue's targets
are asserted; under User-Mode-Linux the times are figures, held to bounds that only a hang
breaks (:data:`tests.vcan.procs.UML_DETECTION`, :data:`RESET_DEADLINE`).

The daemon runs with ``safety.on_violation: fault``: stale data (a TPDO missing or short for
``stale_cycles``) then latches FAULT and disables every drive (the deactivation's disable
operation to all 8 in one cycle, each holding its joint while the brake engages); with the
default ``hold`` it holds the measured position instead (docs/can.md).
"""

from __future__ import annotations

import datetime
import itertools
import json
import math
import signal
import struct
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
    HEARTBEAT_LOSS,
    MASTER_LOSS,
    NODES,
    PERIOD,
    PLANT,
    RECORD_DIR,
    START_TIMEOUT,
    TARGETS,
    UML,
    UML_DETECTION,
    DaemonProcess,
    EmulatorProcess,
    ask,
    bus_options,
    command,
    figure,
    reset_until_hold,
)
from tests.vcan.record import (
    SYNC_ID,
    BusRecorder,
    assert_shutdown,
    frames_of,
    own_stop_latency,
    quick_stop_window,
)
from wmmd.cli import EXIT_DRIVES

pytestmark = pytest.mark.vcan

RESET_DEADLINE = 120.0
"""s: the resets' deadline (that only a hang breaks)."""
RECOVERED = 5.0
"""s: the issue's target of a recovery by reset on a host vcan (asserted there). In UML
(target 15 s) the time is a figure: a fresh-clone CI run there once took 18-20 s for two
rows while the guest stalled (a fault reset's walk 15 s, a master heartbeat lost)."""
BUS = bus_options(CHANNEL)
STALE_CYCLES = 40 if UML else 3
"""The bench's safety.stale_cycles (tests/vcan/wmmd-vcan-uml.yaml; the default on a host)."""
ODOMETRY_KEPT = 0.005
"""m: how far the odometry may move across a fault and its reset while the base rests."""
PORT = 7569
CHECKPOINT = 2.0
"""s: the daemon's learned-state checkpoint period (``state.period_s``): what a SIGKILL may
lose of the learning."""
BUGGY = Path(__file__).with_name("buggy_run.py")
ALL = ",".join(str(n) for n in NODES)
MATRIX = RECORD_DIR / "matrix.md"
STATE_BITS, OPERATION_ENABLED = 0x6F, 0x27
HOLD_LEVEL = 75.0
"""°C: socketcan.diagnostics.hold_temperature (the default)."""
COMMUTATION = "commutation search on nodes"
"""The start-up's log line of a commutation search (a reset after power was kept must not
need one)."""
DIAGNOSTICS_UPLOAD = b"\x40\x0d\x20\x01"
"""An SDO upload request of 0x200D:1 (the diagnostics channel's board temperature)."""
DIAGNOSTICS_UPLOADS = (DIAGNOSTICS_UPLOAD, b"\x40\x0b\x20\x01", b"\x40\x0b\x20\x03")
"""The diagnostics channel's SDO uploads: the temperature and a faulted module's error
details (0x200B:1 detail, :3 line), read after a FAULT."""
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

    def start_emulator(self, name: str, *extra: str) -> EmulatorProcess:
        """An emulator on the bench's bus with its control socket (board temperatures
        refreshed every second, the device file's shortest)."""
        return EmulatorProcess(CHANNEL, RECORD_DIR / f"{name}.emulator.log",
                               "--control", str(self.socket), "--temperature-period-ms",
                               "1000", *extra, plant=PLANT)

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

    def reset(self, *, commutation: bool = False) -> tuple[float, str]:
        """``reset`` until HOLD (:func:`reset_until_hold`): the time (s) from the first
        request to HOLD (on a host vcan asserted within :data:`RECOVERED`), and the
        matrix's cell (how many were asked). No commutation search meanwhile unless
        ``commutation`` (the drives lost power)."""
        t0 = time.monotonic()
        asked = reset_until_hold(self.cfg, RESET_DEADLINE)
        took = time.monotonic() - t0
        assert took <= RECOVERED or not TARGETS, f"recovered in {took:.1f} s"
        assert self.daemon.seen(COMMUTATION) is commutation, \
            "a commutation search" if not commutation else "no commutation search"
        return took, "one `reset`" if asked == 1 else (
            f"`reset` asked {asked}× (refused while its cause held)")


def move_base(m: Matrix) -> None:
    """Teleoperate the base (three pushes, each ending in HOLD after the teleoperation's
    dead-man time): the wheels' positions and the odometry away from 0."""
    for _ in range(3):
        command(m.cfg, "base_velocity", "v=0.1", "omega=0.2")
        m.daemon.expect("-> HOLD", 60)
    odo = at_rest(m)
    assert math.hypot(odo["x"], odo["y"]) > 0.01, f"the base did not move: {odo}"


def at_rest(m: Matrix, timeout: float = 30.0) -> dict[str, float]:
    """The odometry once two readings half a second apart agree within 0.1 mm and 0.1
    mrad (the base has settled in HOLD after its last push); AssertionError after
    ``timeout`` s."""
    deadline = time.monotonic() + timeout
    last = m.status()["odometry"]
    while time.monotonic() < deadline:
        time.sleep(0.5)
        odo = m.status()["odometry"]
        if math.hypot(odo["x"] - last["x"], odo["y"] - last["y"]) < 1e-4 \
                and abs(odo["theta"] - last["theta"]) < 1e-4:
            return dict(odo)
        last = odo
    raise AssertionError(f"the base did not come to rest within {timeout:g} s: {last}")


@pytest.fixture(scope="module")
def matrix(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Matrix]:
    m = Matrix(tmp_path_factory.mktemp("matrix"))
    try:
        m.daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
        move_base(m)
        yield m
    finally:
        m.daemon.stop(timeout=60)  # idempotent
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
            reset_until_hold(matrix.cfg, RESET_DEADLINE)
        matrix.daemon.seen("")  # the lines so far taken: the scenario's own come next
    return matrix


@dataclass(frozen=True)
class Kept:
    """What must survive a fault and its recovery, read from the status."""

    odometry: tuple[float, float, float]
    """x, y (m), theta (rad)."""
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
    turned = abs(after.odometry[2] - before.odometry[2])
    assert moved <= ODOMETRY_KEPT, f"{what}: odometry jumped {moved * 1e3:.1f} mm"
    assert turned <= ODOMETRY_KEPT, f"{what}: odometry turned {turned:.4f} rad"
    assert after.rules >= before.rules, f"{what}: rules {before.rules} -> {after.rules}"
    assert after.samples >= before.samples, \
        f"{what}: the learner restarted (samples {before.samples} -> {after.samples})"
    assert before.samples > 0, f"{what}: the learner learned nothing before the fault"
    return (f"odometry Δ {moved * 1e3:.1f} mm, {turned * 1e3:.1f} mrad; {after.rules} "
            f"rule(s), samples "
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
    if TARGETS and bound <= 2 * PERIOD:  # a frame showed it: within a cycle of it
        assert syncs <= 1, f"{what}: {syncs} cycles between the evidence and the stop"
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


def heard_from_every_node(timeout: float = 10.0) -> None:
    """Wait until every node's heartbeat has been on the bus from now on: the record, begun
    before, then holds one of each before the fault the test makes (the emulator killed
    within a heartbeat period of the recorder's start left some nodes without one)."""
    heard: set[int] = set()
    deadline = time.monotonic() + timeout
    with can.Bus(interface="socketcan", channel=CHANNEL,
                 can_filters=[{"can_id": 0x700, "can_mask": 0x780}]) as bus:
        while not set(NODES) <= heard and time.monotonic() < deadline:
            m = bus.recv(0.1)
            if m is not None:
                heard.add(m.arbitration_id - 0x700)
    missing = sorted(set(NODES) - heard)
    assert not missing, f"no heartbeat from node(s) {missing} within {timeout:g} s"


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
    any_of: tuple[str, ...] = ()
    """Causes of which the FAULT must name one (a silent node: its TPDOs' absence, stale
    data, may be seen before its heartbeat's loss)."""


def first_unanswered_sync(frames: list[can.Message], cob: int, t0: float) -> float:
    """The first SYNC after ``t0`` that no frame ``cob`` answered before the next SYNC."""
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == SYNC_ID
             and m.timestamp >= t0]
    for i, j in itertools.pairwise(syncs):
        if not any(m.arbitration_id == cob for m in frames[i + 1:j]):
            return float(frames[i].timestamp)
    raise AssertionError(f"every SYNC after the injection was answered by 0x{cob:03X}")


def _stale_bound() -> float:
    return (STALE_CYCLES + 2) * PERIOD


FAULTS: dict[str, Fault] = {
    "heartbeat stop (node 5)": Fault(
        "heartbeat-stop 5", ("node 5", "heartbeat lost"), "node 5's last heartbeat",
        lambda f, t0: last_heartbeat(f, 5, first_qs_time(f, t0)), HEARTBEAT_LOSS + 0.15,
        timeout=HEARTBEAT_LOSS),
    "silence (node 5: no frame at all)": Fault(
        "silence 5", ("arm_3",), "node 5's last heartbeat",
        lambda f, t0: last_heartbeat(f, 5, first_qs_time(f, t0)), HEARTBEAT_LOSS + 0.15,
        timeout=HEARTBEAT_LOSS, any_of=("heartbeat lost", "stale data")),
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
        "tpdo-short 7", ("stale data on arm_5",), f"node 7's first short TPDO1 "
        f"({STALE_CYCLES} stale cycles tolerated: safety.stale_cycles)",
        lambda f, t0: next(m.timestamp for m in frames_of(f, 0x187) if m.timestamp >= t0
                           and m.dlc < 8), _stale_bound(), DISABLE_OPERATION,
        (STALE_CYCLES + 1) * PERIOD),
    "TPDO missing (node 3)": Fault(
        "tpdo-skip 3", ("stale data on arm_1",), f"the first SYNC node 3 left unanswered "
        f"({STALE_CYCLES} stale cycles tolerated: safety.stale_cycles)",
        lambda f, t0: first_unanswered_sync(f, 0x183, t0), _stale_bound(), DISABLE_OPERATION,
        (STALE_CYCLES + 1) * PERIOD),
    "wheel node rebooted (node 1, configuration lost)": Fault(
        "reboot 1 operational", ("node 1", "boot-up"), "node 1's boot-up frame",
        lambda f, t0: next(m.timestamp for m in frames_of(f, 0x701) if m.timestamp >= t0
                           and bytes(m.data[:1]) == b"\x00")),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_a_bus_fault_stops_every_drive_and_one_reset_recovers(
        name: str, bench: Matrix, recorder: BusRecorder) -> None:
    f = FAULTS[name]
    heard_from_every_node()  # the evidence may be a node's last heartbeat before it
    before = Kept.read(bench)
    t0 = bench.inject(f.inject)
    line = bench.daemon.expect("-> FAULT", 30)
    assert all(n in line for n in f.names), line
    assert not f.any_of or any(c in line for c in f.any_of), line
    bench.clear()
    recovery, how = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, f.find(frames, t0), name, f.bound,
                                    f.controlword)
    ROWS.append(Row(name, f.evidence, detection, stop, how, recovery,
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
    recovery, how = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, emcy_time(frames, NODES, t0), name, PERIOD)
    assert not [m for m in frames if m.timestamp >= t_release
                and 0x600 < m.arbitration_id <= 0x67F
                and bytes(m.data[:4]) not in DIAGNOSTICS_UPLOADS], \
        "an SDO request after the release (but the diagnostics channel's uploads)"
    ROWS.append(Row(name, "the first EMCY (0x3222 LWA4, 0x5441 wheels)", detection,
                    stop + "; one FAULT naming all 8", f"reset refused during the cut; {how} "
                    "after the release (no SDO, no commutation)", recovery,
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
    recovery, how = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, t0, name, PERIOD)
    ROWS.append(Row(f"{name} (synthetic error frames)", "the injection (candump records no "
                    "error frames)", detection, stop, how + (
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


def wait_bus(m: Matrix, done: Callable[[dict[str, Any]], bool], what: str) -> None:
    """Poll the status's ``bus`` until ``done(bus)`` (deadline 30 s)."""
    deadline = time.monotonic() + 30.0
    while not done(m.status()["bus"]):
        assert time.monotonic() < deadline, what
        time.sleep(0.5)  # a polling interval


def test_error_passive_is_counted_and_named_not_a_fault(bench: Matrix) -> None:
    name = "error-passive (synthetic error frame)"
    before = Kept.read(bench)
    bench.inject("error-frame classes=0x004 data=0030")
    wait_bus(bench, lambda bus: bus["error_passive"], "error-passive on the status")
    bench.daemon.expect(f"CAN controller error-passive on {CHANNEL}", 30)  # its warning
    no_fault_for(bench, 20)
    bench.inject("error-frame classes=0x004 data=0040")  # back to error-active
    wait_bus(bench, lambda bus: not bus["error_passive"], "back to error-active")
    ROWS.append(Row(name, "the injection", None, "none (no fault: counted, `bus.error_passive` "
                    "on the status, a warning)", "none needed", None,
                    kept(before, Kept.read(bench), name)))


def test_a_flood_of_unknown_frames_is_counted_not_fatal(bench: Matrix) -> None:
    name = "a flood of unknown and malformed frames (1 kHz, 2 s)"
    before = Kept.read(bench)
    counts = bench.status()["bus"]
    bench.inject("flood 4 duration=2")
    no_fault_for(bench, int(2.0 / PERIOD))
    bus = bench.status()["bus"]
    assert bus["unexpected"] > counts["unexpected"] and bus["malformed"] > counts["malformed"], \
        (counts, bus)
    ROWS.append(Row(name, "the frames", None, "none (no fault: counted as `unexpected`, "
                    "`malformed`)", "none needed", None, kept(before, Kept.read(bench), name)))


def hot_reading(frames: list[can.Message], node: int, celsius: float, t0: float) -> float:
    """The first SDO upload answer of 0x200D:1 from ``node`` after ``t0`` reading at least
    ``celsius`` (REAL32, expedited)."""
    for m in frames_of(frames, 0x580 + node):
        data = bytes(m.data)
        if m.timestamp >= t0 and data[1:4] == DIAGNOSTICS_UPLOAD[1:] and \
                struct.unpack("<f", data[4:8])[0] >= celsius:
            return float(m.timestamp)
    raise AssertionError(f"no 0x200D:1 reading of {celsius} °C from node {node}")


def log_time(line: str) -> float:
    """The wall-clock time (s) of a daemon's log line (``2026-12-21 16:11:33,738 ...``;
    the daemon and this process share the clock and the time zone)."""
    return datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


def test_a_board_temperature_past_the_hold_level_warns(bench: Matrix,
                                                       recorder: BusRecorder) -> None:
    name = "diagnostics threshold crossed (node 6's board at 80 °C)"
    before = Kept.read(bench)
    t0 = bench.inject("heat 6 celsius=80")
    bench.daemon.expect("above the warning level", 60)
    line = bench.daemon.expect("above the HOLD level", 30)
    assert "node 6 (arm_4): board temperature" in line, line
    bench.inject("heat 6 celsius=25")
    frames = recorder.stop()
    detection = log_time(line) - hot_reading(frames, 6, HOLD_LEVEL, t0)
    assert 0 <= detection <= (PERIOD if TARGETS else UML_DETECTION), detection
    ROWS.append(Row(name, "the answer of the first 0x200D:1 read showing it (a module "
                    "refreshes it every 0x200D:2 ms, 1000 here; each read every 0.5 s)",
                    detection * 1e3, "none: a warning event, then HOLD (already held)",
                    "cools by itself", None, kept(before, Kept.read(bench), name)))


def test_the_operators_estop(bench: Matrix, recorder: BusRecorder) -> None:
    name = "the operator's e-stop (`wmmd cmd estop`)"
    before = Kept.read(bench)
    t0 = time.time()
    command(bench.cfg, "estop")
    bench.daemon.expect("-> ESTOP", 30)
    recovery, how = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, t0, name, 2 * PERIOD)
    ROWS.append(Row(name, "the command sent", detection, stop, f"{how} (never "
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
    recovery, how = bench.reset()
    frames = recorder.stop()
    detection, stop = quick_stopped(frames, t0, t0, name, 2 * PERIOD)
    ROWS.append(Row(name, "the signal that armed it", detection, stop, how,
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
    recovery, how = bench.reset()
    frames = recorder.stop()
    detection, stop = own_stops(frames, t_stop, name)
    ROWS.append(Row(name, "the last SYNC", detection, stop, how, recovery,
                    kept(before, Kept.read(bench), name), MASTER_LOSS))


def test_the_emulator_killed_and_restarted(bench: Matrix, recorder: BusRecorder) -> None:
    """Every drive gone at once (kill -9 of the process playing them): every heartbeat
    lost, one FAULT; restarted, every node boots (the wheels count from 0 again): one reset
    configures them all again by SDO and the odometry runs on."""
    name = "the emulator killed (-9) and restarted"
    heard_from_every_node()
    before = Kept.read(bench)
    t0 = time.time()
    bench.emu.proc.kill()
    bench.emu.stop()
    line = bench.daemon.expect("-> FAULT", 30)
    assert "heartbeat lost" in line, line
    bench.emu = bench.start_emulator("matrix-restarted")
    recovery, how = bench.reset(commutation=True)  # the drives lost power: search again
    frames = recorder.stop()
    beats = [last_heartbeat(frames, n, first_qs_time(frames, t0)) for n in NODES]
    detection, stop = quick_stopped(frames, t0, min(beats), name, HEARTBEAT_LOSS + 0.15)
    ROWS.append(Row(name, "the first of the last heartbeats", detection, stop,
                    f"restarted; {how} (every node configured again, commutation)", recovery,
                    kept(before, Kept.read(bench), name), HEARTBEAT_LOSS))


def test_the_daemon_that_lived_through_the_matrix_ends_cleanly(bench: Matrix) -> None:
    """SIGTERM after every scenario above: exit 0, the summary, and no traceback but the
    one the injected exception left."""
    assert bench.daemon.stop(timeout=60) == 0
    log = bench.daemon.log.read_text()
    assert "wmmd run summary" in log
    assert log.count("Traceback") == 1 and "ZeroDivisionError" in log, \
        "a traceback other than the injected exception's"


def test_the_daemon_killed_a_node_never_seen_and_a_module_in_fault_at_power_on(
        bench: Matrix, recorder: BusRecorder) -> None:
    """A daemon SIGKILLed (every drive stops by itself); one started while node 8 is silent
    fails its start-up within boot_timeout naming node 8 (exit 1, no SYNC sent); the drives
    power-cycled with node 4 in FAULT at power-on: a daemon started fault-resets it before
    SYNC starts, reaches HOLD with the learned state of the last checkpoint (odometry is not
    persisted: it starts at 0) and ends cleanly on SIGTERM."""
    bench.daemon = DaemonProcess(bench.cfg, RECORD_DIR / "daemon-matrix-killed.log")
    bench.daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
    before = Kept.read(bench)
    t_kill = time.time()
    bench.daemon.proc.kill()
    assert bench.daemon.wait(30) == -signal.SIGKILL
    bench.emu.wait_stopped()
    bench.inject("silence 8")
    t_start, t_failing = time.monotonic(), time.time()
    failing = DaemonProcess(bench.cfg, RECORD_DIR / "daemon-matrix-node-missing.log")
    rc = failing.wait(START_TIMEOUT)
    failed_after, t_failed = time.monotonic() - t_start, time.time()
    failing.stop()
    log = failing.log.read_text()
    assert rc == EXIT_DRIVES and "node 8 (arm_6): no SDO answer" in log, log[-3000:]
    assert "Traceback" not in log, log[-3000:]
    bench.emu.stop()  # the drives' power cycled: node 4 comes up in FAULT
    bench.emu = bench.start_emulator("matrix-power-on", "--start-in-fault", "4")
    assert bench.emu.states()[4] == "fault"
    t_start = time.monotonic()
    bench.daemon = DaemonProcess(bench.cfg, RECORD_DIR / "daemon-matrix-restarted.log")
    bench.daemon.expect("node 4 (arm_2) came up in FAULT", START_TIMEOUT)
    bench.daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
    restarted = time.monotonic() - t_start
    after = Kept.read(bench)
    assert bench.daemon.stop(timeout=60) == 0
    frames = recorder.stop()
    assert not [m for m in frames if m.arbitration_id == SYNC_ID
                and t_failing <= m.timestamp <= t_failed], "SYNC from the failing start-up"
    assert_shutdown(frames, NODES, path=(0x0007, 0x0006))
    lost = before.samples - after.samples
    assert after.rules >= before.rules and lost <= CHECKPOINT / PERIOD + 1, (before, after)
    detection, stop = own_stops(frames, t_kill, "daemon SIGKILLed")
    ROWS.append(Row("the daemon killed (-9)", "the last SYNC", detection, stop,
                    "the daemon started again (systemd's `Restart=`; here after the next "
                    "two rows)", restarted,
                    f"learned state from the last checkpoint ({CHECKPOINT:g} s): "
                    f"{after.rules} rule(s), samples {before.samples} → {after.samples}; "
                    "odometry from 0", MASTER_LOSS))
    ROWS.append(Row("a node never seen at start-up (node 8 silent)", "the daemon's start "
                    "(its imports, then boot_timeout without an SDO answer)",
                    failed_after * 1e3, f"no drive enabled (no SYNC sent); start-up failed, "
                    f"exit {rc}, naming node 8", "start again once it answers", None, "–"))
    ROWS.append(Row("a module in FAULT at power-on (node 4)", "its statusword at start-up",
                    None, "none needed (no drive enabled)", "fault-reset by the start-up "
                    "before SYNC starts", restarted, "–"))
