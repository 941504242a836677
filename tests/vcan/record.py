"""Recording the bus traffic of a vcan test and checking it from the record.

:class:`BusRecorder` listens on its own socket (so it sees every frame on the interface, from
every process) and writes a python-can log file (``.blf`` keeps the kernel's receive
timestamps in ns). The checks below read that file back with :class:`can.LogReader`:
they are independent of the daemon's or the driver's own counters.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

logger = logging.getLogger(__name__)

SYNC_ID = 0x080
NMT_ID = 0x000


class BusRecorder:
    """Records every frame on ``channel`` into ``path`` until :meth:`stop` (idempotent)."""

    def __init__(self, channel: str, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=False)
        self._writer = can.Logger(str(path))
        self._notifier = can.Notifier(self._bus, [self._writer], timeout=0.05)
        self._stopped = False

    def stop(self) -> list[can.Message]:
        """Stop recording, close the file and return its frames (read back from the file)."""
        if not self._stopped:
            self._stopped = True
            self._notifier.stop()  # also stops (flushes and closes) the writer
            self._bus.shutdown()
        return read_record(self.path)

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def read_record(path: Path) -> list[can.Message]:
    """All frames of a recorded log file, in order."""
    return list(can.LogReader(str(path)))


def sync_times(frames: Iterable[can.Message]) -> np.ndarray:
    """Receive timestamps (s) of the SYNC frames."""
    return np.array([m.timestamp for m in frames
                     if m.arbitration_id == SYNC_ID and not m.is_error_frame])


@dataclass(frozen=True)
class PeriodStats:
    """Statistics of the intervals between successive SYNC frames (s)."""

    count: int
    mean: float
    p99_deviation: float  # 99th percentile of |interval - nominal|
    max_deviation: float

    def __str__(self) -> str:
        return (f"{self.count} intervals, mean {self.mean * 1e3:.3f} ms, "
                f"p99 |dev| {self.p99_deviation * 1e3:.3f} ms, "
                f"max |dev| {self.max_deviation * 1e3:.3f} ms")


def sync_period_stats(frames: Sequence[can.Message], nominal: float) -> PeriodStats:
    """SYNC interval statistics against the ``nominal`` period (s)."""
    t = sync_times(frames)
    if len(t) < 2:
        raise AssertionError(f"only {len(t)} SYNC frames in the record")
    d = np.diff(t)
    dev = np.abs(d - nominal)
    return PeriodStats(len(d), float(d.mean()), float(np.percentile(dev, 99)),
                       float(dev.max()))


def frames_between_syncs(frames: Sequence[can.Message], cob_id: int) -> list[int]:
    """For each interval between two successive SYNCs, how many frames with ``cob_id``."""
    counts: list[int] = []
    current: int | None = None
    for m in frames:
        if m.arbitration_id == SYNC_ID:
            if current is not None:
                counts.append(current)
            current = 0
        elif m.arbitration_id == cob_id and current is not None:
            current += 1
    return counts


def rpdo_controlword(msg: can.Message) -> int:
    """The controlword of an RPDO whose layout starts with 0x6040 (the profiles' default)."""
    return int.from_bytes(msg.data[:2], "little")


def frames_of(frames: Sequence[can.Message], cob_id: int) -> list[can.Message]:
    """The frames with ``cob_id``, in order."""
    return [m for m in frames if m.arbitration_id == cob_id and not m.is_error_frame]


def first_sync_index(frames: Sequence[can.Message]) -> int:
    """Index of the first SYNC in the record."""
    for i, m in enumerate(frames):
        if m.arbitration_id == SYNC_ID:
            return i
    raise AssertionError("no SYNC in the record")


def quick_stop_window(frames: Sequence[can.Message], node_ids: Sequence[int],
                      quick_stop: int = 0x0002) -> tuple[float, float, set[int]]:
    """The first quick-stop RPDO (time), the next SYNC after it (time), and the nodes whose
    quick-stop RPDO went out in between."""
    start = None
    for i, m in enumerate(frames):
        if 0x201 <= m.arbitration_id <= 0x27F and m.arbitration_id - 0x200 in node_ids \
                and len(m.data) >= 2 and rpdo_controlword(m) == quick_stop:
            start = i
            break
    if start is None:
        raise AssertionError("no quick-stop controlword in the record")
    nodes: set[int] = set()
    t_sync = float("inf")
    for m in frames[start:]:
        if m.arbitration_id == SYNC_ID:
            t_sync = m.timestamp
            break
        if 0x201 <= m.arbitration_id <= 0x27F and rpdo_controlword(m) == quick_stop:
            nodes.add(m.arbitration_id - 0x200)
    return frames[start].timestamp, t_sync, nodes
