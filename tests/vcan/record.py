"""Recording the bus traffic of a vcan test and checking it from the record.

:class:`BusRecorder` runs can-utils' ``candump`` on the interface (its own socket, so it sees
every frame from every process, with the kernel's receive timestamps) and writes the candump
log format, which python-can reads and writes (``.log``). A C recorder costs the bus's
processes nothing; in User-Mode-Linux a Python recorder took ~150 us of CPU per frame, a
third of the single CPU at the bench's ~1600 frames/s. The checks below read the file back
with :class:`can.LogReader`: they are independent of the daemon's or the driver's counters.
"""

from __future__ import annotations

import logging
import shutil
import signal
import subprocess
import time
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

logger = logging.getLogger(__name__)

SYNC_ID = 0x080
NMT_ID = 0x000
CANDUMP = "candump"
"""can-utils' recorder (Debian package ``can-utils``)."""


RCVBUF = 8 << 20
"""bytes: candump's socket receive buffer (seconds of the bench's ~1600 frames/s)."""
MARKER_ID = 0x1FFFFFFF
"""Extended CAN ID of the end-of-record marker (no drive, no daemon uses extended IDs)."""
MARKER = b"wmmd-end"
MARKER_TIMEOUT = 10.0
"""s for candump to write the marker."""
READY_TIMEOUT = 5.0
"""s for candump to bind its socket."""
RCVLIST = Path("/proc/net/can/rcvlist_all")


def _receivers(channel: str) -> int:
    """How many sockets receive every frame of ``channel`` (from the kernel's list)."""
    text = RCVLIST.read_text() if RCVLIST.exists() else ""
    return sum(1 for line in text.splitlines() if line.split()[:1] == [channel])


class BusRecorder:
    """Records every frame on ``channel`` into ``path`` (candump log format, ``.log``)
    until :meth:`stop` (idempotent)."""

    def __init__(self, channel: str, path: Path) -> None:
        if shutil.which(CANDUMP) is None:
            raise FileNotFoundError("candump not found: apt-get install -y can-utils")
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._out = path.open("wb")
        before = _receivers(channel)
        # -L: log format on stdout; -d: report frames the socket dropped (on stderr); -r: a
        # receive buffer for seconds of traffic (a loaded host stalls the guest that long)
        # stdbuf -oL: each frame reaches the file as candump takes it (see stop())
        self._proc = subprocess.Popen(["stdbuf", "-oL", CANDUMP, "-L", "-d", "-r",
                                       str(RCVBUF), channel], stdout=self._out,
                                      stderr=subprocess.PIPE)
        self.channel = channel
        self._stopped = False
        self._errors = ""
        deadline = time.monotonic() + READY_TIMEOUT
        while _receivers(channel) <= before:  # bound: recording from here on
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self._terminate()
                raise AssertionError(f"candump did not start on {channel}: {self._errors}")
            time.sleep(0.01)

    def stop(self) -> list[can.Message]:
        """Stop recording once every frame sent before this call is on file, close the
        file and return its frames (read back from the file). AssertionError when candump
        dropped frames or failed."""
        if not self._stopped:
            self._wait_for_marker()
        self._terminate()
        if self._errors:
            raise AssertionError(f"candump: {self._errors}")
        return read_record(self.path)

    def _wait_for_marker(self) -> None:
        """Send a marker frame and wait until candump has written it: the frames sent
        before it (by any process: the interface delivers in order) are on file then; a
        stop right after an event would otherwise lose those still in candump's socket
        queue (a loaded guest is that slow)."""
        with can.Bus(interface="socketcan", channel=self.channel,
                     receive_own_messages=False) as bus:
            bus.send(can.Message(arbitration_id=MARKER_ID, data=MARKER, is_extended_id=True))
        line = f"{MARKER_ID:08X}#{MARKER.hex().upper()}".encode()
        deadline = time.monotonic() + MARKER_TIMEOUT
        while line not in self.path.read_bytes():
            if self._proc.poll() is not None or time.monotonic() > deadline:
                return  # stopped, or too slow: what is on file is the record
            time.sleep(0.01)

    def _terminate(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self._proc.send_signal(signal.SIGINT)  # candump flushes and exits on SIGINT
        try:
            _, err = self._proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            _, err = self._proc.communicate()
        self._out.close()
        self._errors = err.decode(errors="replace").strip()

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def read_record(path: Path) -> list[can.Message]:
    """All frames of a recorded log file, in order (without the end marker)."""
    return [m for m in can.LogReader(str(path))
            if not (m.is_extended_id and m.arbitration_id == MARKER_ID)]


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


def own_stop_latency(frames: Sequence[can.Message], node_ids: Sequence[int], t_stop: float,
                     period: float) -> dict[int, float]:
    """Per node, its first EMCY (a drive's own stop when the master is gone) after the last
    SYNC sent before ``t_stop`` (within a ``period`` of it), in s from that SYNC; an
    AssertionError names a node that sent none."""
    last_sync = max(m.timestamp for m in frames if m.arbitration_id == SYNC_ID
                    and m.timestamp <= t_stop + period)
    latencies = {}
    for node in node_ids:
        emcys = [m.timestamp for m in frames_of(frames, 0x80 + node) if m.timestamp > last_sync]
        assert emcys, f"node {node} sent no EMCY after the last SYNC"
        latencies[node] = float(emcys[0] - last_sync)
    return latencies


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


def controlword_path(frames: Sequence[can.Message], node: int) -> list[int]:
    """The controlwords of ``node``'s RPDOs in order, each run of equal ones once."""
    path: list[int] = []
    for m in frames_of(frames, 0x200 + node):
        cw = rpdo_controlword(m)
        if not path or path[-1] != cw:
            path.append(cw)
    return path


def assert_shutdown(frames: Sequence[can.Message], node_ids: Sequence[int], *,
                    path: Sequence[int] = (), faulted: Collection[int] = ()) -> float:
    """Every node disabled before the last NMT stop of the record: its last RPDO
    controlword 0 (disable voltage), reached through ``path`` (the controlwords before it,
    runs collapsed, e.g. disable operation 0x0007 then shut down 0x0006), its last
    statusword 'switch on disabled' (or, for a node in ``faulted``, 'fault': its power
    stage is off, its fault kept for the next start-up); after the NMT stop no SYNC and no
    RPDO. Returns the NMT stop's receive time (s, the record's clock)."""
    nmt_stop = [i for i, m in enumerate(frames) if m.arbitration_id == NMT_ID and
                bytes(m.data[:1]) == b"\x02"]
    assert nmt_stop, "no NMT stop in the record"
    before, after = frames[:nmt_stop[-1]], frames[nmt_stop[-1] + 1:]
    for node in node_ids:
        cws = controlword_path(before, node)
        assert cws and cws[-1] == 0x0000, f"node {node} not disabled: controlwords {_hex(cws)}"
        want = [*path, 0x0000]
        assert cws[-len(want):] == want, \
            f"node {node}: controlwords end {_hex(cws[-len(want) - 2:])}, not {_hex(want)}"
        tpdos = frames_of(before, 0x180 + node)
        state = int.from_bytes(tpdos[-1].data[:2], "little") & 0x4F
        ok = (0x40, 0x08) if node in faulted else (0x40,)
        assert state in ok, f"node {node} reports statusword state bits 0x{state:02X}, not " \
                            f"switch on disabled{' or fault' if node in faulted else ''}"
    cyclic = [m for m in after if m.arbitration_id == SYNC_ID or
              m.arbitration_id - 0x200 in node_ids]
    assert not cyclic, f"{len(cyclic)} SYNC/RPDO frames after the NMT stop"
    return float(frames[nmt_stop[-1]].timestamp)


def _hex(words: Iterable[int]) -> str:
    return "[" + ", ".join(f"0x{w:04X}" for w in words) + "]"
