"""The systemd notify protocol, without extra dependencies.

systemd gives a ``Type=notify`` service the address of a datagram socket in ``$NOTIFY_SOCKET``
(a path, or an abstract name when it starts with ``@``) and, with ``WatchdogSec=``, the
watchdog timeout in ``$WATCHDOG_USEC`` (µs). The daemon sends newline-separated
``KEY=VALUE`` datagrams:

* ``READY=1`` once, from the first control cycle that finds the drives ACTIVE: the loop runs;
* ``STATUS=...`` on every daemon state change (from an event sink);
* ``WATCHDOG=1`` from the control loop itself every half of ``WATCHDOG_USEC``, so a stalled
  loop stops the pings and systemd kills and restarts the service;
* ``WATCHDOG_USEC=...`` (systemd 236 and later change the timeout at run time) before a
  driver call that may keep the loop longer than the timeout (a fault reset: a
  re-configuration and a commutation search take seconds), its bound plus the timeout, and
  the configured timeout again once it returned, each with a ping;
* ``STOPPING=1`` once a shutdown is requested (and at the latest on :meth:`Notifier.close`).

Every send is one non-blocking ``sendto`` (``MSG_DONTWAIT``): the control thread never waits
on the socket; a datagram the socket cannot take is dropped and counted. Without
``$NOTIFY_SOCKET`` nothing is sent and the hooks cost a comparison.

A test hook: with ``WMMD_DEBUG_STALL=1`` in the environment, :func:`attach` installs a
SIGUSR1 handler; the next control cycle after the signal then blocks forever (until killed),
which is how the watchdog is shown to work under a real systemd.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

from drivers.base import LifecycleState
from wmmd.records import Event
from wmmd.signals import SignalFlags

if TYPE_CHECKING:
    from wmmd.app import Application
    from wmmd.daemon import Daemon

logger = logging.getLogger(__name__)

STALL_VARIABLE = "WMMD_DEBUG_STALL"
"""Environment variable enabling the SIGUSR1 stall hook (tests of the watchdog only)."""
STATUS_MAX = 200
"""Longest STATUS= text sent (characters); longer texts are cut."""


def socket_address(value: str) -> str | None:
    """The ``sendto`` address for a ``$NOTIFY_SOCKET`` value; None when unusable.

    A leading ``@`` names the abstract namespace (a leading NUL byte for the kernel)."""
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None


def watchdog_interval_ns(env: Mapping[str, str], pid: int | None = None) -> int | None:
    """Half of ``$WATCHDOG_USEC`` in ns, or None when no watchdog applies to ``pid``.

    ``$WATCHDOG_PID``, when set, must name this process (systemd sets it for the main PID)."""
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    owner = env.get("WATCHDOG_PID", "")
    if owner and owner.isdigit() and int(owner) != (os.getpid() if pid is None else pid):
        return None
    try:
        value = int(usec)
    except ValueError:
        logger.warning("ignoring malformed WATCHDOG_USEC=%r", usec)
        return None
    return value * 1000 // 2 if value > 0 else None


class Notifier:
    """Sends notify datagrams to systemd; a no-op when ``address`` is None.

    ``watchdog_ns`` is the ping interval (ns, half the watchdog timeout) or None; ``clock``
    returns monotonic ns (injectable for tests)."""

    def __init__(self, address: str | None, watchdog_ns: int | None = None,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.address = address
        self.watchdog_ns = watchdog_ns
        self.clock = clock
        self.sent = 0
        self.dropped = 0
        self.watchdog_pings = 0
        self.is_ready = False
        self.is_stopping = False
        self._next_ping: int | None = None
        self._sock: socket.socket | None = None
        self._last_error: str = ""
        if address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @classmethod
    def from_environment(cls, env: Mapping[str, str] | None = None) -> Notifier:
        """A notifier for ``$NOTIFY_SOCKET`` / ``$WATCHDOG_USEC`` (``os.environ`` by default)."""
        env = os.environ if env is None else env
        address = socket_address(env.get("NOTIFY_SOCKET", ""))
        return cls(address, watchdog_interval_ns(env) if address else None)

    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify."""
        return self._sock is not None

    def send(self, message: str) -> bool:
        """Send one datagram without blocking; False (counted, logged once) if dropped."""
        sock = self._sock
        if sock is None or self.address is None:
            return False
        try:
            sock.sendto(message.encode("utf-8", "replace"), socket.MSG_DONTWAIT, self.address)
        except OSError as exc:
            self.dropped += 1
            text = f"{type(exc).__name__}: {exc}"
            if text != self._last_error:
                self._last_error = text
                logger.warning("notify datagram %r dropped: %s", message[:40], text)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> None:
        """``READY=1`` (once), with an optional status text."""
        if self.is_ready:
            return
        self.is_ready = True
        self.send("READY=1" + (f"\nSTATUS={_clip(status)}" if status else ""))
        if self.watchdog_ns is not None:
            self._next_ping = self.clock() + self.watchdog_ns
        logger.info("service ready%s", " (systemd notified)" if self.enabled else "")

    def status(self, text: str) -> None:
        """``STATUS=text``."""
        self.send(f"STATUS={_clip(text)}")

    def stopping(self, status: str = "stopping") -> None:
        """``STOPPING=1`` (once)."""
        if self.is_stopping:
            return
        self.is_stopping = True
        self.send(f"STOPPING=1\nSTATUS={_clip(status)}")

    def watchdog(self) -> None:
        """``WATCHDOG=1`` now."""
        self.watchdog_pings += 1
        self.send("WATCHDOG=1")

    def extend_watchdog(self, seconds: float | None) -> None:
        """The watchdog's timeout raised by ``seconds`` while the control thread is in a
        call that long at most; None: back to the configured one. A ping with each."""
        if self.watchdog_ns is None:
            return
        usec = 2 * self.watchdog_ns // 1000 + (0 if seconds is None else round(seconds * 1e6))
        self.watchdog_pings += 1
        self.send(f"WATCHDOG_USEC={usec}\nWATCHDOG=1")
        if seconds is None and self._next_ping is not None:
            self._next_ping = self.clock() + self.watchdog_ns

    def tick(self) -> None:
        """Ping the watchdog when the interval has passed (called once per cycle)."""
        if self._next_ping is None:
            return
        now = self.clock()
        if now >= self._next_ping:
            self.watchdog()
            assert self.watchdog_ns is not None
            self._next_ping = now + self.watchdog_ns

    def close(self) -> None:
        """Send ``STOPPING=1`` if not done yet and close the socket; idempotent."""
        self.stopping()
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _clip(text: str) -> str:
    text = text.replace("\n", " ")
    return text if len(text) <= STATUS_MAX else text[: STATUS_MAX - 1] + "…"


def status_text(state: str, reason: str) -> str:
    """The STATUS= line for a daemon state and its reason."""
    return f"{state.upper()}: {reason}" if reason else state.upper()


class DaemonNotifier(Notifier):
    """A :class:`Notifier` driven by a daemon's cycle hook and event sink."""

    def __init__(self, daemon: Daemon, address: str | None, watchdog_ns: int | None = None,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__(address, watchdog_ns, clock)
        self.daemon = daemon

    def cycle_hook(self) -> None:
        """Control thread, end of every cycle: READY once the drives are ACTIVE, watchdog
        pings, STOPPING once a shutdown is requested. A few comparisons per cycle."""
        if not self.is_ready:
            if self.daemon.driver.state is LifecycleState.ACTIVE:
                st = self.daemon.sm
                self.ready(status_text(st.state.value, st.reason))
            return
        self.tick()
        if not self.is_stopping and self.daemon.shutdown_requested:
            self.stopping()

    def event_sink(self, event: Event) -> None:
        """Control thread, every state change: one non-blocking STATUS= datagram."""
        if event.kind == "violation" and event.state == self.daemon.state.value:
            self.status(f"{event.state.upper()}: {event.reason}")
        else:
            self.status(status_text(event.state, event.reason))


def attach(app: Application, env: Mapping[str, str] | None = None) -> DaemonNotifier:
    """Wire notify into ``app`` (cycle hook + event sink) from the environment.

    Call from the main thread before ``daemon.start()`` (the stall hook installs a signal
    handler). Returns the notifier; call its ``close()`` after ``app.run()`` returns."""
    env = os.environ if env is None else env
    address = socket_address(env.get("NOTIFY_SOCKET", ""))
    notifier = DaemonNotifier(app.daemon, address,
                              watchdog_interval_ns(env) if address else None)
    app.cycle_hooks.append(notifier.cycle_hook)
    app.event_sinks.append(notifier.event_sink)
    app.daemon.blocking_hooks.append(notifier.extend_watchdog)
    if notifier.enabled:
        logger.info("systemd notify on %s, watchdog ping every %s", env.get("NOTIFY_SOCKET"),
                    f"{notifier.watchdog_ns / 1e9:g} s" if notifier.watchdog_ns else "(off)")
    if env.get(STALL_VARIABLE) == "1":
        install_stall_hook(app)
    return notifier


class Stall:
    """The stall test hook: ``trigger`` set (by a thread, or at the cycle after ``signals``
    received one) blocks the next cycle until ``release`` is set (never, in the service:
    the watchdog kills the process first)."""

    def __init__(self, signals: SignalFlags | None = None) -> None:
        self.trigger = threading.Event()
        self.release = threading.Event()
        self.stalled = threading.Event()
        self._signals = signals

    def hook(self) -> None:
        """Cycle hook: block while triggered and not released."""
        if self._signals is not None and self._signals.take():
            self.trigger.set()
        if self.trigger.is_set() and not self.release.is_set():
            logger.warning("stalling the control loop on purpose (%s)", STALL_VARIABLE)
            self.stalled.set()
            self.release.wait()
            self.trigger.clear()


def install_stall_hook(app: Application, signum: int | None = signal.SIGUSR1) -> Stall:
    """Test hook: after ``signum`` (installed only from the main thread; None: none) the
    next cycle blocks until the returned :class:`Stall` is released."""
    signals = None
    if signum is not None and threading.current_thread() is threading.main_thread():
        signals = SignalFlags((signum,))  # the handler only counts; the hook acts
        logger.warning("%s=1: signal %d stalls the control loop", STALL_VARIABLE, signum)
    stall = Stall(signals)
    app.cycle_hooks.append(stall.hook)
    return stall
