"""Heartbeat consumer: every node's heartbeat frames, queued for the cycle's supervision.

The canopen library's NMT master records only the latest heartbeat and never flags a
timeout. This consumer (its callback runs in python-can's notifier thread and only
stores) keeps each node's newest receive time and NMT state and queues every frame, so
that supervision examines each one: a node that rebooted and came back operational between
two cycles shows its boot-up frame. Times are monotonic (:mod:`drivers.canopen.stamps`).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass

from drivers.canopen.stamps import StampClock

HEARTBEAT_BASE = 0x700
NMT_BOOTUP = 0x00
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F
NMT_STATE_NAMES = {NMT_BOOTUP: "boot-up", NMT_STOPPED: "stopped",
                   NMT_OPERATIONAL: "operational", NMT_PRE_OPERATIONAL: "pre-operational"}
NMT_TOGGLE = 0x80
"""The toggle bit of a node-guarding answer, cleared from a heartbeat's state."""


def state_name(state: int) -> str:
    """An NMT state's name (its code for one CiA 301 does not define)."""
    return NMT_STATE_NAMES.get(state, f"0x{state:02X}")


def describe(state: int | None) -> str:
    """A node's last NMT state as the errors name it ("no heartbeat" before any)."""
    return "no heartbeat" if state is None else f"NMT {state_name(state)}"


@dataclass(frozen=True, slots=True)
class HeartbeatFrame:
    """One heartbeat: the node, its NMT state, its monotonic receive time (s)."""

    node_id: int
    state: int
    t: float


@dataclass(slots=True)
class NodeHeartbeat:
    """What the consumer knows of one node."""

    last: float | None = None  # monotonic s
    state: int | None = None
    boots: int = 0
    count: int = 0


class HeartbeatConsumer:
    """Heartbeat consumer for ``node_ids``, receive times converted by ``clock``."""

    def __init__(self, node_ids: Iterable[int], clock: StampClock) -> None:
        self.clock = clock
        self.nodes = {n: NodeHeartbeat() for n in node_ids}
        self.malformed = 0
        self._since = clock.now()
        self._queue: list[HeartbeatFrame] = []
        self._lock = threading.Lock()

    def on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Notifier-thread callback: record and queue the frame."""
        node = self.nodes.get(can_id - HEARTBEAT_BASE)
        if node is None:
            return
        if len(data) != 1:
            self.malformed += 1
            return
        frame = HeartbeatFrame(can_id - HEARTBEAT_BASE, data[0] & ~NMT_TOGGLE,
                               self.clock.convert(timestamp))
        with self._lock:
            node.last = frame.t
            node.state = frame.state
            node.count += 1
            if frame.state == NMT_BOOTUP:
                node.boots += 1
            self._queue.append(frame)

    def arm(self) -> None:
        """Start supervising now: a node never heard from counts as silent from now."""
        with self._lock:
            self._since = self.clock.now()

    def drain(self) -> list[HeartbeatFrame]:
        """Every frame received since the last call, in order of arrival."""
        with self._lock:
            frames, self._queue = self._queue, []
        return frames

    def last_heard(self) -> dict[int, float]:
        """Per node, the monotonic time (s) since which it is silent: its newest heartbeat
        or the arming, whichever is later."""
        with self._lock:
            return {n: self._since if hb.last is None else max(hb.last, self._since)
                    for n, hb in self.nodes.items()}

    def state(self, node_id: int) -> int | None:
        """The NMT state of the node's last heartbeat (None before the first)."""
        with self._lock:
            return self.nodes[node_id].state

    def snapshot(self, node_id: int) -> NodeHeartbeat:
        """A copy of what is known of the node."""
        with self._lock:
            hb = self.nodes[node_id]
            return NodeHeartbeat(hb.last, hb.state, hb.boots, hb.count)
