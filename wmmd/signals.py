"""Signal handlers that only set a flag and write a wake-up byte.

A Python signal handler runs on the main thread between two bytecodes of whatever that
thread was doing, and a second signal can interrupt the first handler the same way. A
handler that takes a lock (``threading.Event.set`` takes the Event's lock, logging takes
the handler's lock) deadlocks when the interrupted code held it: ``wmmd echo`` hung for
good after two quick SIGTERMs that way. The handlers here only count the signal in a
plain attribute and write one byte to a non-blocking pipe (no lock, nothing to block on);
a waiter polls the pipe, and the code that owns the work reads the counts.

Why not ``signal.set_wakeup_fd``: it is one file descriptor per process, and the daemon
has independent users (stop on SIGINT/SIGTERM in the main thread, reload on SIGHUP in a
helper thread, the stall test hook); each :class:`SignalFlags` has its own :class:`Wakeup`
or shares one on purpose. A blocked main thread wakes anyway: its ``poll``/``select``/
lock acquisition fails with EINTR, the handler runs and writes the byte, the call resumes
and sees it.

What repeated signals do is the owner's choice: by default they are only counted, so a
controlled stop in progress (the daemon disabling its drives) runs to its end;
``force_exit_after=N`` makes the N-th signal end the process at once with
``os._exit(128 + signum)`` (no clean-up: what a user pressing Ctrl-C three times wants of
a tool, never used by ``wmmd run``). :func:`stop_signals` keeps SIGINT/SIGTERM handled to
the process's end and ignored during the interpreter's exit, which would otherwise reset
them to SIG_DFL: a late signal cannot kill a process whose work is done.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import select
import signal
import time
from collections.abc import Callable, Iterable
from types import FrameType, TracebackType

logger = logging.getLogger(__name__)

Handler = Callable[[int, FrameType | None], object] | int | signal.Handlers | None
"""What ``signal.signal`` returns: a previous handler (a callable, SIG_DFL, SIG_IGN or None)."""

TOOL_FORCE_EXIT_AFTER = 3
"""The tools' ``force_exit_after``: two signals (``timeout`` sends SIGTERM twice) still
stop a tool cleanly, a third ends it at once."""


class Flag:
    """A boolean that any thread or signal handler may set: one attribute store, no lock
    (unlike ``threading.Event.set``). Waiting on it is the owner's business (a cycle that
    reads it, or a :class:`Wakeup`)."""

    __slots__ = ("_value",)

    def __init__(self) -> None:
        self._value = False

    def set(self) -> None:
        """Raise the flag."""
        self._value = True

    def clear(self) -> None:
        """Lower the flag."""
        self._value = False

    def is_set(self) -> bool:
        """True while raised."""
        return self._value


class Wakeup:
    """A non-blocking pipe that wakes one waiting thread.

    :meth:`set` is safe in a signal handler and from any thread (one ``write`` of one
    byte; a full pipe already holds a pending wake-up). One thread at a time may
    :meth:`wait`. Pending bytes persist, so a wake-up between a waiter's check of its
    flags and its :meth:`wait` is not lost."""

    def __init__(self) -> None:
        self._r, self.write_fd = os.pipe()
        """The pipe's write end (-1 once closed): what a signal handler writes to."""
        os.set_blocking(self._r, False)
        os.set_blocking(self.write_fd, False)
        self._poll = select.poll()
        self._poll.register(self._r, select.POLLIN)

    def set(self) -> None:
        """Wake the waiter (or the next :meth:`wait`); never blocks, never raises."""
        w = self.write_fd
        if w < 0:
            return
        with contextlib.suppress(OSError):  # full (a wake-up is pending) or just closed
            os.write(w, b"\0")

    def wait(self, timeout: float | None = None) -> bool:
        """Block until woken or ``timeout`` s passed (None: no limit); True if woken.
        Consumes every pending wake-up."""
        if self._r < 0:
            raise ValueError("wait on a closed Wakeup")
        ms = None if timeout is None else max(0, round(timeout * 1e3))
        if not self._poll.poll(ms):
            return False
        try:
            while os.read(self._r, 512):
                pass
        except BlockingIOError:
            pass
        return True

    def close(self) -> None:
        """Close the pipe; idempotent. Later :meth:`set` calls do nothing."""
        r, w = self._r, self.write_fd
        self.write_fd = self._r = -1  # first, so that a handler running now writes nowhere
        for fd in (w, r):
            if fd >= 0:
                os.close(fd)


class SignalFlags:
    """Handlers for ``signums`` that count each signal and write a wake-up byte.

    Installs on construction (main thread only: ``signal.signal`` raises ValueError
    elsewhere); :meth:`restore` puts the previous handlers back. ``wakeup`` may be shared
    with other wake-up sources (then :meth:`restore` leaves it open); by default the
    flags own one. ``force_exit_after``: see the module docstring. ``ignore_at_exit``: from
    interpreter exit on (``atexit``), these signals are ignored unless restored before."""

    def __init__(self, signums: Iterable[int], *, wakeup: Wakeup | None = None,
                 force_exit_after: int | None = None, ignore_at_exit: bool = False) -> None:
        self.counts: dict[int, int] = {int(s): 0 for s in signums}
        """Signals received per number since installation (only the handler writes)."""
        self.last: int | None = None
        """The latest signal received."""
        self.total = 0
        """Signals received since installation, all numbers together."""
        self.wakeup = wakeup if wakeup is not None else Wakeup()
        self._owns_wakeup = wakeup is None
        self._force_after = force_exit_after
        self._taken = dict.fromkeys(self.counts, 0)
        self._previous: dict[int, Handler] = {}
        for s in self.counts:
            self._previous[s] = signal.signal(s, self._handle)
        if ignore_at_exit:
            atexit.register(self._ignore)

    def _ignore(self) -> None:
        """At interpreter exit: ignore the signals still handled here. The interpreter
        would reset them to SIG_DFL, so that a late one (the second SIGTERM of ``timeout``)
        killed a process whose work is done and changed its exit status."""
        for s in self._previous:
            signal.signal(s, signal.SIG_IGN)

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        # No lock, no logging, no I/O but the wake-up byte (see the module docstring), and
        # no Python-level call: each is a point where the next signal nests a handler run
        # (a flood of them would exhaust the recursion limit).
        self.counts[signum] += 1
        self.total += 1
        self.last = signum
        if self._force_after is not None and self.total >= self._force_after:
            os._exit(128 + signum)
        w = self.wakeup.write_fd
        if w >= 0:
            try:  # noqa: SIM105 (contextlib.suppress: three Python-level calls)
                os.write(w, b"\0")
            except OSError:  # full (a wake-up is pending) or just closed
                pass

    def is_set(self) -> bool:
        """True once any of the signals arrived."""
        return self.total > 0

    def wait(self, timeout: float | None = None) -> bool:
        """Block until one of the signals has arrived (at once if one has) or ``timeout``
        s passed (None: no limit); True if one has. Other wake-ups of a shared
        :class:`Wakeup` are consumed."""
        end = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                return False
            self.wakeup.wait(left)
        return True

    def take(self, signum: int | None = None) -> int:
        """How many of ``signum`` (None: of every installed signal) arrived since the last
        :meth:`take` of it; one consumer thread."""
        new = 0
        for s in self.counts if signum is None else (signum,):
            seen = self.counts[s]
            new += seen - self._taken[s]
            self._taken[s] = seen
        return new

    def restore(self) -> None:
        """Put the previous handlers back (main thread) and close an owned wake-up;
        idempotent."""
        previous, self._previous = self._previous, {}
        for s, handler in previous.items():
            signal.signal(s, handler)
        if previous:
            logger.debug("signal handlers restored for %s", sorted(previous))
        if self._owns_wakeup:
            self.wakeup.close()

    def __enter__(self) -> SignalFlags:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.restore()


def stop_signals(*, force_exit_after: int | None = None) -> SignalFlags:
    """:class:`SignalFlags` for SIGINT and SIGTERM, the two that ask a process to stop; for
    a command's whole life (ignored from interpreter exit on)."""
    return SignalFlags((signal.SIGINT, signal.SIGTERM), force_exit_after=force_exit_after,
                       ignore_at_exit=True)
