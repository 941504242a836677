"""wmmd.signals: handlers that only count and wake, on real signals (to this process, or
to a child process where a signal would end the test run)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from wmmd.signals import Flag, SignalFlags, Wakeup, stop_signals

ROOT = Path(__file__).resolve().parents[2]
DEADLINE_S = 60.0
"""Generous: only a hang breaks it (a child starts in < 1 s on a quiet machine)."""


def test_flag_sets_and_clears() -> None:
    flag = Flag()
    assert not flag.is_set()
    flag.set()
    assert flag.is_set()
    flag.clear()
    assert not flag.is_set()


def test_wakeup_wakes_a_waiter_in_another_thread() -> None:
    wakeup = Wakeup()
    woke: list[bool] = []
    waiter = threading.Thread(target=lambda: woke.append(wakeup.wait(DEADLINE_S)))
    waiter.start()
    wakeup.set()
    waiter.join(DEADLINE_S)
    assert woke == [True]
    assert wakeup.wait(0.0) is False  # the wake-up was consumed
    wakeup.close()


def test_wakeup_never_blocks_and_one_wait_consumes_every_pending_byte() -> None:
    wakeup = Wakeup()
    for _ in range(200_000):  # far beyond a pipe's capacity: set() must not block
        wakeup.set()
    assert wakeup.wait(0.0) is True
    assert wakeup.wait(0.0) is False
    wakeup.close()
    wakeup.close()  # idempotent
    wakeup.set()  # after close: nothing, no error
    with pytest.raises(ValueError):
        wakeup.wait(0.0)


def test_signal_to_this_process_is_counted_and_wakes_wait() -> None:
    before = signal.getsignal(signal.SIGUSR1)
    flags = SignalFlags((signal.SIGUSR1, signal.SIGUSR2))
    try:
        assert not flags.is_set() and flags.wait(0.0) is False
        os.kill(os.getpid(), signal.SIGUSR1)  # handled before os.kill returns (main thread)
        assert flags.wait(DEADLINE_S)
        assert flags.counts == {signal.SIGUSR1: 1, signal.SIGUSR2: 0}
        assert flags.last == signal.SIGUSR1 and flags.total == 1
        os.kill(os.getpid(), signal.SIGUSR2)
        assert flags.take(signal.SIGUSR2) == 1
        assert flags.take(signal.SIGUSR2) == 0  # taken once
        assert flags.take() == 1  # the SIGUSR1 not taken yet
        assert flags.take() == 0
    finally:
        flags.restore()
    assert signal.getsignal(signal.SIGUSR1) == before
    flags.restore()  # idempotent


def test_a_shared_wakeup_stays_open_after_restore() -> None:
    wakeup = Wakeup()
    with SignalFlags((signal.SIGUSR1,), wakeup=wakeup) as flags:
        os.kill(os.getpid(), signal.SIGUSR1)
        assert flags.is_set()
    assert wakeup.wait(0.0) is True  # the handler's byte; the pipe is still open
    wakeup.close()


def test_wait_times_out_without_a_signal() -> None:
    with stop_signals() as flags:
        assert flags.wait(0.05) is False


CHILD = textwrap.dedent("""
    import signal, sys
    from wmmd.signals import SignalFlags
    force = None if sys.argv[1] == "none" else int(sys.argv[1])
    flags = SignalFlags((signal.SIGINT, signal.SIGTERM, signal.SIGUSR1),
                        force_exit_after=force)
    print("ready", flush=True)
    seen = 0
    while not sys.stdin.closed:
        flags.wakeup.wait()
        if flags.total != seen:
            seen = flags.total
            print(seen, flush=True)
        if flags.counts[signal.SIGUSR1]:
            break
    print("clean exit", flush=True)
""")


def _child(force: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", CHILD, force], cwd=ROOT, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline() == "ready\n"
    return proc


def _send_and_see(proc: subprocess.Popen[str], signum: int, expect: int) -> None:
    """Send one signal and wait until the child reports ``expect`` signals seen."""
    assert proc.stdout is not None
    proc.send_signal(signum)
    assert proc.stdout.readline() == f"{expect}\n"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_the_third_signal_forces_the_exit_when_asked(signum: int) -> None:
    proc = _child("3")
    try:
        _send_and_see(proc, signum, 1)
        _send_and_see(proc, signum, 2)
        assert proc.poll() is None  # two signals: still running, the owner decides
        proc.send_signal(signum)
        assert proc.wait(DEADLINE_S) == 128 + signum
    finally:
        proc.kill()
        proc.communicate()


def test_without_force_repeated_signals_are_only_counted() -> None:
    proc = _child("none")
    try:
        for n in range(1, 6):
            _send_and_see(proc, (signal.SIGINT, signal.SIGTERM)[n % 2], n)
        proc.send_signal(signal.SIGUSR1)  # the child's own reason to end its loop
        out, _ = proc.communicate(timeout=DEADLINE_S)
    finally:
        proc.kill()
    assert proc.returncode == 0 and out.endswith("clean exit\n")


def test_a_flood_of_signals_never_deadlocks_a_handler() -> None:
    """Signals back to back interrupt each other's handlers (the failure of a handler
    that takes a lock); the child still reaches its own end."""
    proc = _child("none")
    try:
        for i in range(2000):
            proc.send_signal((signal.SIGINT, signal.SIGTERM)[i % 2])
        proc.send_signal(signal.SIGUSR1)
        out, _ = proc.communicate(timeout=DEADLINE_S)
    finally:
        proc.kill()
    assert proc.returncode == 0 and out.endswith("clean exit\n")



LATE = textwrap.dedent("""
    import atexit, signal, sys
    from wmmd.signals import SignalFlags

    def late() -> None:  # registered first: runs after the flags' own exit hook
        ignored = signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
        print("ignored" if ignored else "handled", flush=True)
        sys.stdin.readline()  # the parent signals now, then closes stdin

    atexit.register(late)
    SignalFlags((signal.SIGTERM,), ignore_at_exit=sys.argv[1] == "ignore")
""")


@pytest.mark.parametrize("mode", ["ignore", "keep"])
def test_stop_signals_are_ignored_from_interpreter_exit_on(mode: str) -> None:
    """Later in the exit the interpreter resets handled signals to SIG_DFL: a late SIGTERM
    would kill a process whose work is done (exit -15 instead of its status)."""
    proc = subprocess.Popen([sys.executable, "-c", LATE, mode], cwd=ROOT, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == ("ignored\n" if mode == "ignore" else "handled\n")
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=DEADLINE_S)  # closes stdin: the exit goes on
    finally:
        proc.kill()
        proc.communicate()
    assert proc.returncode == 0
