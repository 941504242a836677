"""The ``recording:`` section: what the daemon itself records, and where."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class RecordingOptions:
    """The daemon's own recording (docs/recording.md): off unless ``path`` is set."""

    path: str = field(default="", metadata={
        "doc": "MCAP file the daemon records every cycle into (controller inputs and "
               "outputs, events, odometry, CAN frames); `{utc}` is replaced by the start "
               "time (20261221T183000Z); an existing file is refused, never overwritten; "
               "empty: no recording"})
    queue: int = field(default=4096, metadata={
        "doc": "cycles and events held for the writer thread; beyond, new ones are "
               "dropped and counted (the cycle never waits)", "min": 16})
    can_frames: bool = field(default=True, metadata={
        "doc": "record every CAN frame sent and received (SocketCAN backend only)"})
    can_queue: int = field(default=65536, metadata={
        "doc": "CAN frames held for the writer thread; beyond, new ones are dropped and "
               "counted", "min": 64})
