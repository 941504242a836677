"""Separate processes of the vcan tests: the emulator (and the daemon), with a line
protocol on stdin/stdout and a log file each."""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import can

from drivers.canopen import SocketCanOptions
from tests.vcan.record import own_stop_latency
from wmmd.build import socketcan_options
from wmmd.options import load_config
from wmmd.telemetry import keys
from wmmd.telemetry.cli import ask as replies
from wmmd.telemetry.cli import command_payload
from wmmd.telemetry.session import close, open_session

ROOT = Path(__file__).resolve().parents[2]
UML = bool(os.environ.get("WMMD_UML"))
"""Inside User-Mode-Linux (tests.uml sets it): one CPU, ~50 us per system call."""
BENCH = ROOT / ("tests/vcan/wmmd-vcan-uml.yaml" if UML else "config/wmmd-vcan.yaml")
"""The bench's daemon configuration; the emulator mirrors it (:func:`bench_config`)."""
PERIOD = 0.05 if UML else 0.02
"""s: the SYNC period of the bench (loop.period_s of BENCH)."""
TARGETS = not UML
"""The issue's timing targets are asserted on a host vcan; under User-Mode-Linux they are
measured, recorded (out/can/figures.txt) and only checked against looser bounds."""
PLANT = "ideal" if UML else "mujoco"
"""MuJoCo steps ~200x slower under User-Mode-Linux (mj_step 2 ms instead of 10 us): there
the emulator cannot hold a SYNC period with MuJoCo physics, so it runs the ideal plant."""
NODES = tuple(range(1, 9))
"""The bench's node IDs: the wheels on 1 and 2, the LWA4 modules on 3...8."""
RECORD_DIR = Path(os.environ.get("WMMD_CAN_RECORD_DIR", "out/can"))
"""Where the tests' bus records, process logs and figures go."""
FIGURES = RECORD_DIR / "figures.txt"
UML_DETECTION = 5.0
"""s: the bound of a fault's detection under User-Mode-Linux, where the daemon's receiving
thread falls behind the bus on a shared host (measured 17-472 ms with one guest, up to
2.2 s with two guests side by side; docs/can.md): a bound that only a hang breaks; the time
itself is the figure."""
TPDO_DEADLINE = 0.03 if UML else 0.008
"""s: the emulator's 16 TPDOs arrive 4-10 ms after SYNC in UML (on a host, under 2 ms)."""


def figure(line: str) -> None:
    """Append a measured figure, tagged with where it was measured, to out/can/figures.txt
    (for docs/can.md)."""
    FIGURES.parent.mkdir(parents=True, exist_ok=True)
    with FIGURES.open("a") as f:
        f.write(("[UML] " if UML else "[host] ") + line + "\n")


def bench_config(uml: bool = UML) -> Path:
    """The bench's daemon configuration file (:data:`BENCH` for this process)."""
    return ROOT / ("tests/vcan/wmmd-vcan-uml.yaml" if uml else "config/wmmd-vcan.yaml")


def bus_options(channel: str, uml: bool = UML) -> SocketCanOptions:
    """The bench's options for a driver in the test process (tests/vcan, tests/contract):
    the daemon's, read from the bench's file (the SYNC period is its loop period, the drives'
    gains derived from its controller's)."""
    cfg = load_config(bench_config(uml))
    joints = [j.spec() for j in cfg.robot.joints]
    return dataclasses.replace(socketcan_options(cfg, joints), channel=channel)


class LineProcess:
    """A child process whose stdout lines are queued; stderr goes to ``log``."""

    def __init__(self, argv: Sequence[str], log: Path, env: dict[str, str] | None = None,
                 cwd: Path | None = None, *, merge_stderr: bool = False) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        self.log = log
        self._log = log.open("w")
        self._tee = merge_stderr
        self.proc = subprocess.Popen(list(argv), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT if merge_stderr else self._log,
                                     text=True, bufsize=1,
                                     env={**os.environ, **(env or {})}, cwd=cwd)
        self.lines: queue.Queue[str | None] = queue.Queue()  # None: the output ended
        self._pumping = threading.Thread(target=self._pump, daemon=True)
        self._pumping.start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if self._tee:
                self._log.write(line)
                self._log.flush()
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def expect(self, prefix: str | tuple[str, ...], timeout: float) -> str:
        """Wait up to ``timeout`` s in all for a stdout line starting with ``prefix`` (or
        one of several); AssertionError on timeout (other lines arriving meanwhile do not
        extend it) or, at once, when the process's output ends without it."""
        prefixes = (prefix,) if isinstance(prefix, str) else prefix
        deadline = time.monotonic() + timeout
        try:
            while True:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
                if line is None:
                    self.lines.put(None)  # for the next caller
                    raise AssertionError(f"no {prefix!r}: {self.proc.args!r} ended (exit "
                                         f"{self.proc.wait(10)}); log {self.log}:\n"
                                         f"{self.log.read_text()[-3000:]}")
                if line.startswith(prefixes) or (self._tee and any(p in line for p in prefixes)):
                    return line
                if line.startswith("error"):
                    raise AssertionError(f"{line} (log {self.log})")
        except queue.Empty:
            raise AssertionError(f"no {prefix!r} within {timeout} s from "
                                 f"{self.proc.args!r}; log {self.log}:\n"
                                 f"{self.log.read_text()[-3000:]}") from None

    def seen(self, text: str) -> bool:
        """Whether a line not yet taken by :meth:`expect` contains ``text`` (the lines
        looked at are taken)."""
        found = False
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                return found
            if line is None:
                self.lines.put(None)
                return found
            found |= text in line

    def send(self, line: str) -> None:
        """One line to stdin."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait, then SIGKILL (idempotent); returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._pumping.join(timeout=5.0)
        self._log.close()
        return self.proc.returncode

    def wait(self, timeout: float) -> int:
        """Wait for the process to end by itself; AssertionError after ``timeout`` s."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.proc.args!r} still running after {timeout} s; log "
                                 f"{self.log}") from None


class EmulatorProcess(LineProcess):
    """``python -m sim.emulator`` on ``channel``."""

    def __init__(self, channel: str, log: Path, *extra: str, plant: str = "mujoco") -> None:
        super().__init__([sys.executable, "-m", "sim.emulator", "--channel", channel,
                          "--config", str(BENCH), "--plant", plant, *extra], log)
        self.expect("ready", 60.0)

    def inject(self, command: str) -> str:
        """A fault-injection (or query) line; waits for its ``ok``, returns what follows."""
        self.send(command)
        return self.expect(f"ok {command}", 5.0)[len(f"ok {command}"):].strip()

    def status(self) -> dict[str, str]:
        """The emulator's ``status`` answer: ``syncs`` and each node's CiA 402 state."""
        return dict(word.split("=", 1) for word in self.inject("status").split())

    def states(self) -> dict[int, str]:
        """Each node's CiA 402 state (e.g. ``operation_enabled``)."""
        return {int(k): v for k, v in self.status().items() if k.isdigit()}

    def syncs(self) -> int:
        """SYNC frames the emulator has received."""
        return int(self.status()["syncs"])

    def wait_stopped(self, timeout: float = 30.0) -> None:
        """Wait until no emulated drive is in Operation Enabled any more (each stopped by
        itself: the master is gone); AssertionError after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            states = self.states()
            if not any(s == "operation_enabled" for s in states.values()):
                return
            assert time.monotonic() < deadline, f"drives still enabled: {states}"
            time.sleep(0.05)  # a polling interval: each query costs the guest's CPU


class DaemonProcess(LineProcess):
    """``wmmd run --config CONFIG ARGS`` (``argv0``: another command in place of ``wmmd``);
    its log (stderr) is read line by line: ``expect`` matches a substring of a log line."""

    def __init__(self, config: Path, log: Path, *extra: str,
                 argv0: Sequence[str] = ()) -> None:
        wmmd = (str(Path(sys.executable).with_name("wmmd")),)
        super().__init__([*(argv0 or wmmd), "run", "--config", str(config), *extra], log,
                         merge_stderr=True)


START_TIMEOUT = 180.0
"""s: a cold start of the daemon under User-Mode-Linux (imports, planning, bus start-up)."""
_BUS = bus_options("vcan0")
HEARTBEAT_LOSS = _BUS.heartbeat_producer_time * _BUS.heartbeat_loss_periods
"""s: the bench's heartbeat silence before a node counts as lost."""
MASTER_LOSS = max(_BUS.master_heartbeat_timeout, _BUS.sync_timeout_factor * PERIOD)
"""s: the drives' own time to notice that the master is gone (0x1016, 0x200E). Under
User-Mode-Linux the bench's 2 s (the guest's bus stalls for up to a second on a slow host;
with 300 ms a daemon that had just reached HOLD faulted, every drive timed out), so the
issue's 400 ms bound there is a figure, not an assertion."""

UML_SLACK = 0.4
"""s: what User-Mode-Linux may add to a timeout: a drive's own, or the heartbeat's before a
loss is named."""


def assert_stopped_after_last_cycle(frames: list[can.Message], t_stop: float,
                                    what: str) -> float:
    """Every node's own EMCY (its stop on master loss) after the last SYNC before
    ``t_stop``, within the targets (100 ms on a host, the drives' timeouts and
    :data:`UML_SLACK` in UML); recorded as a figure; the worst (s)."""
    latencies = own_stop_latency(frames, NODES, t_stop, PERIOD)
    worst = max(latencies.values())
    figure(f"{what}: every drive stopped by itself {worst * 1e3:.0f} ms after the last SYNC "
           f"(per node, ms: { {n: round(v * 1e3) for n, v in latencies.items()} }; "
           f"drives' timeouts {MASTER_LOSS * 1e3:.0f} ms)")
    assert worst <= (0.100 if TARGETS else MASTER_LOSS + UML_SLACK), \
        f"{what}: a drive stopped {worst * 1e3:.0f} ms after the last cycle"
    return worst


REPLY_TIMEOUT = 30.0
"""s a command's or status query's reply is awaited (the tools' default is 2 s)."""


RESET_RETRY = 1.0
"""s between two refused resets (a polling interval)."""


def ask(config: Path, *words: str) -> list[tuple[bool, str]]:
    """The daemon's replies (ok, JSON text) to what ``wmmd cmd WORDS --config CONFIG``
    sends (``wmmd status`` for ``("status",)``), from a Zenoh session of this process, as
    the tools open theirs: connected to the daemon's listeners, scouting off. A ``wmmd``
    process per query took 2.5 s of the UML guest's one CPU (numpy and Zenoh imported),
    which the daemon and the emulator lacked meanwhile: the daemon's receiving thread fell
    11 s behind the bus in the fault scenarios, which call a dozen of them. The tools
    themselves are tested on the host (tests/integration)."""
    base = load_config(config).telemetry
    opts = dataclasses.replace(
        base, mode="peer", listen=(), connect=base.listen,
        access_control=dataclasses.replace(base.access_control, enabled=False))
    if words == ("status",):
        selector, payload = keys.key(opts.robot, keys.STATUS), None
    else:
        selector, payload = keys.cmd(opts.robot, words[0]), command_payload(
            words[0], words[1:], None)
    session = open_session(opts)
    try:
        return replies(session, selector, payload, REPLY_TIMEOUT)
    finally:
        close(session)


def reset_until_hold(config: Path, deadline: float) -> int:
    """``reset`` until ``status`` says HOLD, within ``deadline`` s: a reset refused or
    failed (a heartbeat still lost: on a loaded guest the daemon's receiving thread lags
    the bus by a second at times) is asked again after :data:`RESET_RETRY`. Returns how
    many were asked."""
    end = time.monotonic() + deadline
    asked = 0
    while True:
        replies = ask(config, "reset")
        asked += 1
        state = json.loads(command(config, "status"))["state"]
        if state == "hold":
            return asked
        assert time.monotonic() < end, \
            f"no reset took within {deadline} s (state {state}): {replies}"
        time.sleep(RESET_RETRY)  # a polling interval, not a wait for an event


def command(config: Path, *words: str, deadline: float | None = None) -> str:
    """The reply (JSON text) to ``wmmd cmd WORDS`` (``wmmd status`` for ``("status",)``),
    asserted accepted (as the tools' exit 0); with ``deadline`` (s) retried until then."""
    end = time.monotonic() + (deadline or 0.0)
    while True:  # a reply may take seconds in a loaded guest (the tools wait 2 s)
        replies = ask(config, *words)
        if replies and all(ok for ok, _ in replies):
            return replies[0][1]
        assert time.monotonic() < end, f"{' '.join(words)}: {replies or 'no reply'}"
