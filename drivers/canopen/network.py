"""The bus: a canopen Network on a python-can SocketCAN bus, plus what the cycle needs.

The canopen library handles SDO, NMT and PDO configuration for the nodes added here. This
module adds what it lacks: a monitor of every received frame (error frames through
:mod:`~drivers.canopen.errors`, frames nobody expects, the newest frame's monotonic receive
time), frames sent on demand by the cycle (RPDOs, SYNC, the master's heartbeat) through a
replaceable sender, NMT broadcast, and the frame tap (:mod:`drivers.tap`): while one is
set, every frame received (in the notifier thread) and every frame sent (the cycle's, and
the canopen library's SDO and NMT) is put into it. No kernel BCM periodic job sends
anything (the master's heartbeat was one until issue 13); the bus is opened without
``receive_own_messages``, so a sent frame is stamped with ``time.time()`` after its send.
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import threading
import time
from collections.abc import Callable

import can
import canopen
from can.interfaces.socketcan.socketcan import SocketcanBus, build_can_frame

from drivers.canopen.errors import BusErrors, Episode, ErrorLimits
from drivers.canopen.stamps import StampClock
from drivers.tap import FrameTap, TappedFrame

logger = logging.getLogger(__name__)

SYNC_ID = 0x080
NMT_ID = 0x000
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
SDO_TX_BASE = 0x580
"""COB-ID of a node's SDO answers: this + node ID."""
SDO_RX_BASE = 0x600
"""COB-ID of the SDO requests to a node: this + node ID."""
STANDARD_ID_MAX = 0x7FF
"""The largest 11-bit identifier; canopen's network sends a larger one as extended."""

FrameSender = Callable[[int, bytes], None]
"""Sends one standard frame (COB-ID, payload) now; raises OSError or can.CanError."""


def transmit_queue_full(exc: BaseException) -> bool:
    """Whether a send failed on a full transmit queue (ENOBUFS: the socket's or the
    interface's queue, ``txqueuelen``): from the raw socket an OSError, from python-can's
    ``send`` a CanError carrying the errno."""
    code = exc.errno if isinstance(exc, OSError) else getattr(exc, "error_code", None)
    return code == errno.ENOBUFS


def frame_sender(bus: can.BusABC) -> FrameSender:
    """A sender for the cycle's frames on ``bus``.

    On SocketCAN it writes to the bus's raw socket (one system call); python-can's
    ``send`` adds a ``select`` for writability and two debug-log lookups per frame, which
    is ~5x the cost where system calls are dear (350 vs 74 us a frame in User-Mode-Linux).
    A full transmit queue raises OSError (ENOBUFS) at once either way. Other interfaces
    (``virtual`` in the unit tests) go through ``bus.send`` without waiting.
    """
    if isinstance(bus, SocketcanBus):
        sock = bus.socket

        def send_raw(can_id: int, data: bytes) -> None:
            sock.send(build_can_frame(can.Message(arbitration_id=can_id, data=data,
                                                  is_extended_id=False)))
        return send_raw

    def send_bus(can_id: int, data: bytes) -> None:
        bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False),
                 timeout=0.0)
    return send_bus


SO_RCVBUFFORCE = 33
"""Linux: SO_RCVBUF past net.core.rmem_max with CAP_NET_ADMIN (not in Python 3.11's
:mod:`socket`)."""
FRAME_BUFFER_BYTES = 750
"""bytes of socket receive buffer one queued CAN frame takes (the kernel's accounting: a
default 208 KiB buffer held 285 frames in User-Mode-Linux 6.1)."""


def enlarge_receive_buffer(sock: socket.socket, size: int) -> int:
    """Ask for a receive buffer of ``size`` bytes on ``sock``: SO_RCVBUFFORCE where the
    process may (CAP_NET_ADMIN), else SO_RCVBUF, which the kernel caps at
    ``net.core.rmem_max``. Returns the buffer granted (bytes, as the kernel reports it)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size // 2)  # it doubles
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size // 2)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def received(msg: can.Message) -> TappedFrame:
    """A received frame for the tap, with its receive stamp."""
    return TappedFrame(msg.timestamp, msg.arbitration_id, msg.is_extended_id,
                       msg.is_remote_frame, msg.is_error_frame, msg.dlc, bytes(msg.data), True)


def sent(can_id: int, data: bytes, *, remote: bool = False) -> TappedFrame:
    """A frame just sent, for the tap, stamped now (wall clock, as a receive stamp is)."""
    return TappedFrame(time.time(), can_id, can_id > STANDARD_ID_MAX, remote, False, len(data),
                       bytes(data), False)


RECEIVE_RETRY = 0.01
"""s between two receive attempts while receiving fails (an interface gone down)."""


class BusMonitor(can.Listener):
    """Counts received frames by kind; runs in the notifier thread (counting only). Error
    frames go to ``errors`` (:class:`~drivers.canopen.errors.BusErrors`): counted by class,
    bus-off and the rates past their limits passed to ``on_fault`` as a cause. Takes the
    notifier thread's errors, so that python-can keeps that thread (and with it all
    reception) alive: it ends the thread at the first error no listener takes."""

    def __init__(self, clock: StampClock, channel: str = "",
                 limits: ErrorLimits | None = None) -> None:
        self.clock = clock
        self.known: frozenset[int] = frozenset()
        self.received = 0
        self.unexpected = 0
        self.error_frames = 0
        self.errors = BusErrors(channel, limits)
        self._since = clock.now()
        self._stamp: float | None = None  # kernel stamp of the newest frame (wall clock, s)
        self.on_fault: Callable[[str], None] | None = None
        """Called (notifier thread) with the cause of a fault an error frame makes."""
        self.receive_errors = 0
        """Receive attempts (or listeners) that raised, in all."""
        self.failing: Exception | None = None
        self._went_down = False  # a receive failed with ENETDOWN since the last frame
        """The error of the receive attempts failing since the last frame (None: receiving)."""
        self.on_receive_error: Callable[[Exception], None] | None = None
        self.tap: FrameTap | None = None
        """Where every frame received (and, through :class:`CanNetwork`, sent) goes; None:
        no tap (a single assignment, read once a frame)."""

    @property
    def latest(self) -> float:
        """Receive time (monotonic s) of the newest frame processed (before any: when the
        monitor was made), converted when asked: a frame costs the receiving thread no
        clock read (each is a system call in User-Mode-Linux)."""
        stamp = self._stamp
        return self._since if stamp is None else self.clock.at(stamp)

    @property
    def bus_off(self) -> bool:
        """The controller reported bus-off and has not reported its restart since."""
        return self.errors.bus_off

    def on_message_received(self, msg: can.Message) -> None:
        """Count one frame; an error frame to ``errors`` (its time converted: error frames
        only)."""
        self.received += 1
        tap = self.tap
        if tap is not None:
            tap.put(received(msg))
        stamp = self._stamp = msg.timestamp
        errors = self.errors
        if stamp > errors.quiet_after:
            errors.tick(stamp)
        if self.failing is not None:
            logger.warning("CAN receiving again (%d receive errors in all)", self.receive_errors)
            self.failing = None
            if self._went_down:  # the interface is up again: its controller restarted
                self._went_down = False
                errors.restarted(stamp)
        if msg.is_error_frame:
            self.error_frames += 1
            cause = errors.frame(msg.arbitration_id, bytes(msg.data), stamp,
                                 self.clock.convert(stamp))
            if cause is not None and self.on_fault is not None:
                self.on_fault(cause)
            return
        if msg.arbitration_id not in self.known:
            self.unexpected += 1

    def on_error(self, exc: Exception) -> None:
        """The notifier thread's error (receiving, or a listener): counted, logged when a
        run of errors starts, passed to ``on_receive_error``; the next attempt waits
        :data:`RECEIVE_RETRY` s."""
        self.receive_errors += 1
        code = exc.errno if isinstance(exc, OSError) else getattr(exc, "error_code", None)
        self._went_down |= code == errno.ENETDOWN
        if self.failing is None:
            logger.error("CAN receive failed: %s (retrying every %g s)", exc, RECEIVE_RETRY)
        self.failing = exc
        if self.on_receive_error is not None:
            self.on_receive_error(exc)
        time.sleep(RECEIVE_RETRY)

    def stop(self) -> None:
        """Nothing to release."""


class TappedNetwork(canopen.Network):
    """canopen's network whose own frames (SDO requests, NMT) reach ``monitor.tap``."""

    def __init__(self, monitor: BusMonitor) -> None:
        super().__init__()
        self.monitor = monitor

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """The library's send, then the frame into the tap (if one is set)."""
        super().send_message(can_id, data, remote)
        tap = self.monitor.tap
        if tap is not None:
            tap.put(sent(can_id, bytes(data), remote=remote))


class CanNetwork:
    """One CAN bus with the canopen library's network on it."""

    def __init__(self, channel: str, interface: str = "socketcan",
                 clock: StampClock | None = None, receive_buffer: int = 0,
                 limits: ErrorLimits | None = None) -> None:
        self.channel = channel
        self.interface = interface
        self.receive_buffer = receive_buffer
        """Bytes: asked for at connect(); after it, what the kernel granted (SocketCAN)."""
        self.monitor = BusMonitor(clock or StampClock(), channel, limits)
        self.network = TappedNetwork(self.monitor)
        self.network.listeners.append(self.monitor)  # type: ignore[arg-type]
        self._send: FrameSender | None = None
        self._send_lock = threading.Lock()
        self.send_failures = Episode(f"CAN send failing on {channel}", "failed sends")
        """The log of runs of failed sends (kept by the cycle, which counts them)."""
        self._closed = False

    def connect(self) -> None:
        """Open the bus (the bitrate is the system's) and start the notifier."""
        kwargs: dict[str, object] = {"interface": self.interface, "channel": self.channel}
        if self.interface == "socketcan":
            kwargs["receive_own_messages"] = False
        try:
            self.network.connect(**kwargs)
        except (OSError, can.CanError) as exc:
            raise ConnectionError(f"cannot open CAN interface {self.channel!r} "
                                  f"({self.interface}): {exc}") from exc
        self._send = frame_sender(self.bus)
        if isinstance(self.bus, SocketcanBus) and self.receive_buffer:
            self.receive_buffer = enlarge_receive_buffer(self.bus.socket, self.receive_buffer)

    @property
    def bus(self) -> can.BusABC:
        """The python-can bus (after connect)."""
        assert self.network.bus is not None, "not connected"
        return self.network.bus

    @property
    def sender(self) -> FrameSender:
        """What sends every frame (after connect): :func:`frame_sender`'s; a test may
        replace it (e.g. by one raising ``OSError(errno.ENOBUFS, ...)``, which vcan never
        does)."""
        assert self._send is not None, "not connected"
        return self._send

    @sender.setter
    def sender(self, send: FrameSender) -> None:
        self._send = send

    def send(self, can_id: int, data: bytes) -> None:
        """Send one frame now; raises can.CanError or OSError on failure (e.g. a full
        transmit queue)."""
        assert self._send is not None, "not connected"
        with self._send_lock:
            self._send(can_id, data)
            tap = self.monitor.tap
            if tap is not None:
                tap.put(sent(can_id, data))

    @property
    def tap(self) -> FrameTap | None:
        """The frame tap every frame received and sent goes to (None: none)."""
        return self.monitor.tap

    @tap.setter
    def tap(self, tap: FrameTap | None) -> None:
        self.monitor.tap = tap

    def send_sync(self) -> None:
        """Send one SYNC (no counter)."""
        self.send(SYNC_ID, b"")

    def backlog(self) -> bool:
        """True when received frames wait in the socket (the receiving thread is behind);
        False when none do or the interface cannot tell (not SocketCAN)."""
        bus = self.network.bus
        if not isinstance(bus, SocketcanBus):
            return False
        try:
            return bool(select.select([bus.socket], [], [], 0.0)[0])
        except (OSError, ValueError):
            return False

    def nmt(self, command: int, node_id: int = 0) -> None:
        """An NMT command to ``node_id`` (0: every node)."""
        self.send(NMT_ID, bytes((command, node_id)))

    def close(self) -> None:
        """Stop the notifier and the bus (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.network.bus is not None:
                self.network.disconnect()
        except (OSError, can.CanError, RuntimeError) as exc:
            logger.warning("closing %s: %s", self.channel, exc)
