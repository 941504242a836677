"""One, two and three quick SIGINTs or SIGTERMs to every long-running command, in real
subprocesses on loopback: each exits, with the exit code its documentation promises
(``wmmd run``: 0 after the controlled stop, however many signals; a tool: 0, or 128 + the
signal when a third one forced it). The hang of issue #11 lasted 587 s; the goal is an exit
within :data:`GOAL_S`, printed per run as a figure (``pytest -s``), while the assertion is a
bound only a hang breaks (on a machine loaded 5x over, ``wmmd run`` took up to 4.4 s).

Signals sent back to back may merge in the kernel (a standard signal pending twice is
delivered once), so "three signals" means up to three handler runs; what must hold holds
for any of them. ``wmmd emulate`` needs a CAN bus: not here (tests/unit/test_signals.py
covers its mechanism).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.integration.harness import (
    ROOT,
    DaemonProcess,
    close_all,
    derive_config,
)
from wmmd.telemetry.tools import client as open_client
from wmmd.telemetry.tools import free_port, wait_until

ROBOT = "sigtest"
GOAL_S = 5.0
"""s from the first signal to the exit, the goal of issue #11 (a figure, not asserted)."""
HANG_S = 30.0
"""s: the asserted bound, > 10x the usual exit (``wmmd run``, ramping a task to rest, takes
≈ 2 s; a tool under 1 s, plus the interpreter's finalization)."""
READY_S = 120.0
"""Generous start-up deadline (a daemon starts in ≈ 5 s on a quiet machine)."""
RUN_CONFIG = ROOT / "tests" / "data" / "run_test.yaml"
SIGNALS = [signal.SIGINT, signal.SIGTERM]
COUNTS = [1, 2, 3]


class Child:
    """A subprocess whose stdout and stderr lines are collected by reader threads
    (a chatty tool never blocks on a full pipe; a test waits for a line by event)."""

    def __init__(self, argv: list[str], workdir: Path) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"}
        self.proc = subprocess.Popen(argv, cwd=ROOT, env=env, text=True,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE)
        self.workdir = workdir
        self.out: list[str] = []
        self.err: list[str] = []
        self._cond = threading.Condition()
        self._readers = [threading.Thread(target=self._read, args=(pipe, lines), daemon=True)
                         for pipe, lines in ((self.proc.stdout, self.out),
                                             (self.proc.stderr, self.err))]
        for r in self._readers:
            r.start()

    def _read(self, pipe: object, lines: list[str]) -> None:
        for line in pipe:  # type: ignore[attr-defined]
            with self._cond:
                lines.append(line)
                self._cond.notify_all()

    def wait_for(self, predicate: Callable[[], bool], what: str) -> None:
        """Until ``predicate()`` (over ``out``/``err``) holds; fails naming ``what``."""
        with self._cond:
            ok = self._cond.wait_for(lambda: predicate() or self.proc.poll() is not None,
                                     READY_S)
            if ok and predicate():
                return
        pytest.fail(f"{what}: not within {READY_S} s (exit {self.proc.poll()})\n"
                    + self.log())

    def signal_and_wait(self, signum: signal.Signals, count: int) -> tuple[int, float]:
        """Send ``count`` signals back to back; (exit code, s from the first to the exit).
        A child still running after :data:`HANG_S` gets SIGABRT (its threads' stacks land
        in the log; exit -6) and fails the test; one that ends meanwhile was slow, not hung."""
        t0 = time.monotonic()
        for _ in range(count):
            os.kill(self.proc.pid, signum)
        try:
            code = self.proc.wait(HANG_S)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGABRT)
            late = self.proc.wait(30)
            self.join()
            pytest.fail(f"still running {HANG_S} s after {count} x {signum.name}; then exit "
                        f"{late} {time.monotonic() - t0:.2f} s after the first\n" + self.log())
        elapsed = time.monotonic() - t0
        self.join()
        return code, elapsed

    def join(self) -> None:
        """The reader threads, once the pipes closed."""
        for r in self._readers:
            r.join(30)

    def log(self) -> str:
        """The tail of both streams."""
        with self._cond:
            return ("--- stdout\n" + "".join(line[:160].rstrip() + "\n" for line in self.out[-5:])
                    + "--- stderr\n" + "".join(self.err[-80:]))

    def kill(self) -> None:
        """Whatever the test did: no child outlives it."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
        self.join()


@pytest.fixture
def child(tmp_path: Path) -> Iterator[Callable[[list[str]], Child]]:
    started: list[Child] = []

    def start(argv: list[str]) -> Child:
        c = Child(argv, tmp_path)
        started.append(c)
        return c

    yield start
    for c in started:
        c.kill()


@pytest.fixture(scope="module")
def publisher(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A daemon publishing telemetry on a loopback port, for the tools to connect to."""
    tmp = tmp_path_factory.mktemp("publisher")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = derive_config(tmp / "wmmd.yaml", listen=[endpoint], robot=ROBOT)
    proc = DaemonProcess(cfg, tmp, "--duration", "3600")
    session = open_client([endpoint])
    try:
        proc.wait_ready(session, ROBOT, timeout=READY_S)
        yield endpoint
    finally:
        close_all(session)
        assert proc.stop() == 0, proc.log.read_text()[-2000:]


def _figure(what: str, code: int, elapsed: float) -> None:
    """The exit time as a figure (``pytest -s``), marked when over :data:`GOAL_S`."""
    print(f"{what}: exit {code} in {elapsed:.2f} s{' OVER GOAL' if elapsed > GOAL_S else ''}")


def _wmmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "wmmd.cli", *args]


def _tool(*args: str) -> list[str]:
    """The same tools without ``wmmd``'s heavy imports (≈ 10 s on a loaded machine)."""
    return [sys.executable, "-m", "wmmd.telemetry.cli", *args]


def _tool_code_ok(code: int, signum: signal.Signals, count: int) -> bool:
    """0, or (three signals, each handled apart) the forced exit 128 + signal."""
    return code == 0 or (count == 3 and code == 128 + signum)


@pytest.mark.parametrize("count", COUNTS)
@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_run_stops_the_drives_however_many_signals(
        child: Callable[[list[str]], Child], tmp_path: Path, signum: signal.Signals,
        count: int) -> None:
    """Mid-task (laps without end), with telemetry on loopback: the controlled stop runs
    to its end, the drives are deactivated and finalized, the summary is printed."""
    cfg = derive_config(tmp_path / "run.yaml", listen=[f"tcp/127.0.0.1:{free_port()}"],
                        robot=ROBOT + "run", base=RUN_CONFIG, extra={"telemetry": {
                            "enabled": True, "multicast_scouting": False}})
    c = child(_wmmd("run", "--config", str(cfg), "--laps", "1000"))
    c.wait_for(lambda: any("HOLD -> RUNNING" in line for line in c.err), "a running task")
    code, elapsed = c.signal_and_wait(signum, count)
    log = "".join(c.err)
    assert code == 0, c.log()
    assert "RUNNING -> STOPPING: stop requested" in log, c.log()
    assert "STOPPING -> HOLD: stopped" in log, c.log()
    assert "driver deactivate: now INACTIVE" in log, c.log()
    assert "driver finalized" in log, c.log()
    assert any("wmmd run summary" in line for line in c.out), c.log()
    _figure(f"run {count} x {signum.name}", code, elapsed)


@pytest.mark.parametrize("count", COUNTS)
@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_echo_exits(child: Callable[[list[str]], Child], publisher: str,
                    signum: signal.Signals, count: int) -> None:
    c = child(_tool("echo", "state", "--robot", ROBOT, "--connect", publisher))
    c.wait_for(lambda: bool(c.out), "a first sample")
    code, elapsed = c.signal_and_wait(signum, count)
    assert _tool_code_ok(code, signum, count), f"exit {code}\n" + c.log()
    assert json.loads(c.out[0])["seq"] >= 0
    _figure(f"echo {count} x {signum.name}", code, elapsed)


def test_wmmd_echo_exits_after_the_two_sigterms_of_timeout(
        child: Callable[[list[str]], Child], publisher: str) -> None:
    """The reported hang, through the ``wmmd`` command itself (its log listener too)."""
    c = child(_wmmd("echo", "state", "--robot", ROBOT, "--connect", publisher))
    c.wait_for(lambda: bool(c.out), "a first sample")
    code, elapsed = c.signal_and_wait(signal.SIGTERM, 2)
    assert code == 0, f"exit {code}\n" + c.log()
    _figure("wmmd echo 2 x SIGTERM", code, elapsed)


@pytest.mark.parametrize("count", COUNTS)
@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_record_exits_with_a_readable_file(child: Callable[[list[str]], Child],
                                           publisher: str, tmp_path: Path,
                                           signum: signal.Signals, count: int) -> None:
    out, ready = tmp_path / "rec.mcap", tmp_path / "rec.ready"
    c = child(_tool("record", "--out", str(out), "--ready-file", str(ready), "--robot", ROBOT,
                    "--connect", publisher))
    assert wait_until(ready.exists, READY_S), c.log()  # written by the tool itself
    code, elapsed = c.signal_and_wait(signum, count)
    assert _tool_code_ok(code, signum, count), f"exit {code}\n" + c.log()
    if code == 0:  # a clean stop finished the file: summary and index
        assert json.loads(c.out[-1])["out"] == str(out)
        with out.open("rb") as f:
            assert make_reader(f).get_summary() is not None
    _figure(f"record {count} x {signum.name}", code, elapsed)


@pytest.mark.parametrize("count", COUNTS)
@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_cmd_repeat_exits(child: Callable[[list[str]], Child], publisher: str,
                          signum: signal.Signals, count: int) -> None:
    """``wmmd cmd stop --repeat``: a harmless command resent until stopped."""
    c = child(_tool("cmd", "stop", "--repeat", "0.2", "--for", "3600", "--robot", ROBOT,
                    "--connect", publisher))
    c.wait_for(lambda: bool(c.out), "a first reply")
    code, elapsed = c.signal_and_wait(signum, count)
    assert _tool_code_ok(code, signum, count), f"exit {code}\n" + c.log()
    _figure(f"cmd {count} x {signum.name}", code, elapsed)


@pytest.mark.parametrize("count", COUNTS)
@pytest.mark.parametrize("signum", SIGNALS, ids=lambda s: s.name)
def test_bench_subscriber_exits_with_its_figures(child: Callable[[list[str]], Child],
                                                 publisher: str, tmp_path: Path,
                                                 signum: signal.Signals, count: int) -> None:
    ready = tmp_path / "sub.ready"
    c = child([sys.executable, "-m", "wmmd.telemetry.bench", "--subscriber", "--connect",
               publisher, "--robot", ROBOT, "--ready", str(ready)])
    assert wait_until(ready.exists, READY_S), c.log()  # written at the first sample
    code, elapsed = c.signal_and_wait(signum, count)
    assert _tool_code_ok(code, signum, count), f"exit {code}\n" + c.log()
    if code == 0:
        assert json.loads(c.out[-1])["samples"] >= 1
    _figure(f"bench subscriber {count} x {signum.name}", code, elapsed)
