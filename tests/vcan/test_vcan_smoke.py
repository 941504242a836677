"""The vcan interface carries frames between sockets and the recorder sees them."""

from __future__ import annotations

import can
import pytest

from tests.vcan.procs import figure
from tests.vcan.record import BusRecorder, frames_between_syncs, sync_period_stats

pytestmark = pytest.mark.vcan


def test_frames_cross_between_sockets_and_are_recorded(channel: str,
                                                        recorder: BusRecorder) -> None:
    with can.Bus(interface="socketcan", channel=channel) as tx, \
            can.Bus(interface="socketcan", channel=channel) as rx:
        task = tx.send_periodic(can.Message(arbitration_id=0x80, data=b"",
                                            is_extended_id=False), 0.01)
        seen = 0
        while seen < 20:
            m = rx.recv(10.0)  # every 10 ms (kernel-timed): only a dead bus misses this
            assert m is not None, "no SYNC received within 10 s"
            if m.arbitration_id == 0x80:
                seen += 1
            if m.arbitration_id == 0x80 and seen == 10:
                tx.send(can.Message(arbitration_id=0x203, data=b"\x0f\x00",
                                    is_extended_id=False))
        task.stop()
    frames = recorder.stop()
    stats = sync_period_stats(frames, 0.01)
    assert stats.count >= 19
    figure(f"kernel-timed 10 ms SYNC (send_periodic): {stats}")
    assert 0.005 < stats.mean < 0.05, stats  # the timer runs; its jitter is a figure
    assert sum(frames_between_syncs(frames, 0x203)) == 1
