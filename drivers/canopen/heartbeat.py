"""Heartbeat: a consumer that flags lost nodes, and the master's own producer.

The canopen library's NMT master records heartbeats but never flags a timeout; this consumer
keeps the kernel receive time and NMT state of every node's heartbeat (the callback only
stores them). :meth:`HeartbeatConsumer.lost` measures each node's silence against the newest
frame the receiving thread has processed (``latest``), not against the wall clock: when
that thread is late (a loaded machine), heartbeats still queued in the socket are not
mistaken for lost ones. Only when nothing at all arrived for longer than the timeout is the
wall clock used (a silent bus loses every node).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

logger = logging.getLogger(__name__)

HEARTBEAT_BASE = 0x700
NMT_BOOTUP = 0x00
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F
NMT_STATE_NAMES = {NMT_BOOTUP: "boot-up", NMT_STOPPED: "stopped",
                   NMT_OPERATIONAL: "operational", NMT_PRE_OPERATIONAL: "pre-operational"}


@dataclass(slots=True)
class NodeHeartbeat:
    """What the consumer knows of one node."""

    last: float | None = None  # monotonic s
    state: int | None = None
    boots: int = 0
    count: int = 0


class HeartbeatConsumer:
    """Heartbeat consumer for ``node_ids`` with a loss timeout in s."""

    def __init__(self, node_ids: Iterable[int], timeout: float) -> None:
        self.timeout = timeout
        self.nodes = {n: NodeHeartbeat() for n in node_ids}
        self.malformed = 0
        self._since = time.time()
        self._lock = threading.Lock()

    def on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Notifier-thread callback: record arrival time and state."""
        node = self.nodes.get(can_id - HEARTBEAT_BASE)
        if node is None:
            return
        if len(data) != 1:
            self.malformed += 1
            return
        with self._lock:
            node.last = timestamp
            node.state = data[0] & 0x7F
            node.count += 1
            if node.state == NMT_BOOTUP:
                node.boots += 1

    def arm(self) -> None:
        """Start supervising now: a node never heard from counts as lost after the timeout
        from this moment."""
        with self._lock:
            self._since = time.time()

    def lost(self, now: float | None = None,
             latest: float | None = None) -> list[tuple[int, float]]:
        """Nodes silent for longer than the timeout, with the silence in s.

        ``now`` is the wall-clock time (s, default ``time.time()``), ``latest`` the kernel
        receive time of the newest frame processed (see the module docstring).
        """
        now = time.time() if now is None else now
        ref = now if latest is None or now - latest > self.timeout else max(latest, 0.0)
        out = []
        with self._lock:
            for node_id, hb in self.nodes.items():
                last = self._since if hb.last is None else max(hb.last, self._since)
                age = ref - last
                if age > self.timeout:
                    out.append((node_id, age))
        return out

    def state(self, node_id: int) -> int | None:
        """The NMT state of the node's last heartbeat (None before the first)."""
        with self._lock:
            return self.nodes[node_id].state

    def snapshot(self, node_id: int) -> NodeHeartbeat:
        """A copy of what is known of the node."""
        with self._lock:
            hb = self.nodes[node_id]
            return NodeHeartbeat(hb.last, hb.state, hb.boots, hb.count)
