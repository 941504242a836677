"""The cyclic PDO exchange, driven by the backend itself (not by the canopen library).

The library configures the PDO mappings by SDO at start-up; the cycle then packs RPDOs and
unpacks TPDOs here with precompiled structs: no object lookups, no callbacks doing work in
python-can's notifier thread (a TPDO callback only stores the bytes and a timestamp).
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from drivers.canopen.emcy import CAN_DATA_BYTES
from drivers.canopen.profiles import PdoEntry

_FORMATS = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
            (32, False): "I", (32, True): "i"}

RPDO1_BASE = 0x200
RPDO2_BASE = 0x300
TPDO1_BASE = 0x180
TPDO2_BASE = 0x280
TPDO3_BASE = 0x380
TPDO4_BASE = 0x480


class PdoCodec:
    """Packs and unpacks one PDO of a fixed layout (little-endian, byte-aligned entries)."""

    def __init__(self, entries: Sequence[PdoEntry]) -> None:
        if not entries:
            raise ValueError("a PDO needs at least one mapped object")
        try:
            fmt = "<" + "".join(_FORMATS[(bits, signed)] for _, _, bits, signed in entries)
        except KeyError:
            raise ValueError(f"unsupported PDO entry sizes in {entries}") from None
        self.entries = tuple(entries)
        self._struct = struct.Struct(fmt)
        if self._struct.size > CAN_DATA_BYTES:
            raise ValueError(f"PDO layout of {self._struct.size} bytes exceeds {CAN_DATA_BYTES}")
        self.size = self._struct.size
        self._limits = [_limits(bits, signed) for _, _, bits, signed in entries]
        self.position = {(i, s): k for k, (i, s, _, _) in enumerate(entries)}

    def pack(self, values: Sequence[int]) -> bytes:
        """Values in layout order, each clamped to its type's range."""
        clamped = [min(max(int(v), lo), hi) for v, (lo, hi) in zip(values, self._limits,
                                                                     strict=True)]
        return self._struct.pack(*clamped)

    def unpack(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Values in layout order; ValueError if the length does not fit the layout."""
        if len(data) != self.size:
            raise ValueError(f"PDO of {len(data)} bytes, layout needs {self.size}")
        return tuple(self._struct.unpack(data))


def _limits(bits: int, signed: bool) -> tuple[int, int]:
    if signed:
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


@dataclass(slots=True)
class Received:
    """The latest frame of one COB-ID: payload, monotonic arrival time (s), cycle number."""

    data: bytes
    t: float
    cycle: int


class TpdoCollector:
    """Collects the TPDOs of every node for the current cycle.

    :meth:`begin` starts a cycle (just before SYNC is sent); the notifier thread's
    :meth:`on_frame` stores each TPDO and sets an event when all expected ones are in;
    :meth:`wait` waits for that event against the cycle's deadline.
    """

    def __init__(self, cob_ids: Iterable[int]) -> None:
        self.expected = frozenset(cob_ids)
        self.latest: dict[int, Received] = {}
        self.cycle = 0
        self._pending: set[int] = set(self.expected)
        self._lock = threading.Lock()
        self._done = threading.Event()

    def begin(self) -> int:
        """Start a new cycle; returns its number."""
        with self._lock:
            self.cycle += 1
            self._pending = set(self.expected)
            self._done.clear()
            return self.cycle

    def on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Notifier-thread callback: store the frame (no other work)."""
        now = time.monotonic()
        with self._lock:
            self.latest[can_id] = Received(bytes(data), now, self.cycle)
            self._pending.discard(can_id)
            if not self._pending:
                self._done.set()

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for every expected TPDO of this cycle."""
        return self._done.wait(max(timeout, 0.0))

    def missing(self) -> frozenset[int]:
        """COB-IDs not received in the current cycle."""
        with self._lock:
            return frozenset(self._pending)

    def get(self, cob_id: int) -> Received | None:
        """The latest frame of ``cob_id`` (any cycle)."""
        with self._lock:
            return self.latest.get(cob_id)

    def forget(self, cob_id: int) -> None:
        """Drop the stored frame of ``cob_id`` (as if none had come)."""
        with self._lock:
            self.latest.pop(cob_id, None)
