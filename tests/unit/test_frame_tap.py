"""The frame tap (issue 16): the bounded queue itself, and the SocketCAN driver feeding it
every frame it receives and sends, checked against an independent listener on the same
python-can virtual channel (the bench's tap)."""

from __future__ import annotations

import threading
from collections import defaultdict
from collections.abc import Iterable

import can
import pytest

from drivers.tap import FrameTap, TappedFrame
from tests.unit.test_canopen_backend import Bench, wait_for
from tests.unit.test_mujoco_backend import make

NMT_STOP_ALL = (0x000, b"\x02\x00")


def frame(i: int, *, rx: bool = True) -> TappedFrame:
    return TappedFrame(float(i), 0x180 + i % 8, False, False, False, 2, bytes((i % 256, 0)), rx)


def test_a_full_tap_keeps_the_oldest_frames_and_counts_the_new_ones_it_drops() -> None:
    tap = FrameTap(3)
    for i in range(5):
        tap.put(frame(i))
    assert len(tap) == 3 and tap.dropped == 2
    assert [f.timestamp for f in tap.drain()] == [0.0, 1.0, 2.0]
    assert tap.drain() == [] and len(tap) == 0
    tap.put(frame(9))  # room again after the drain
    assert [f.timestamp for f in tap.drain()] == [9.0] and tap.dropped == 2


def test_a_closed_tap_takes_nothing_more_but_hands_over_what_it_holds() -> None:
    tap = FrameTap(4)
    tap.put(frame(0))
    tap.close()
    tap.close()
    tap.put(frame(1))
    assert tap.closed and tap.dropped == 0
    assert [f.timestamp for f in tap.drain()] == [0.0]


def test_a_tap_holds_at_least_one_frame() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        FrameTap(0)


def test_frames_put_from_several_threads_are_each_queued_or_counted() -> None:
    tap = FrameTap(10_000)
    drained: list[TappedFrame] = []
    done = threading.Event()

    def put(offset: int) -> None:
        for i in range(5000):
            tap.put(frame(offset + i))

    def drain() -> None:
        while not done.is_set():
            drained.extend(tap.drain())

    threads = [threading.Thread(target=put, args=(k * 5000,)) for k in range(4)]
    drainer = threading.Thread(target=drain)
    drainer.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done.set()
    drainer.join()
    drained.extend(tap.drain())
    assert len(drained) + tap.dropped == 20_000
    assert len({f.timestamp for f in drained}) == len(drained)  # none twice
    for k in range(4):  # each thread's frames in the order it put them
        mine = [f.timestamp for f in drained if k * 5000 <= f.timestamp < (k + 1) * 5000]
        assert mine == sorted(mine)


def test_the_mujoco_backend_has_no_bus_and_no_tap() -> None:
    assert make().open_frame_tap(10) is None


# -- the SocketCAN driver on the virtual bus ----------------------------------------------
Key = tuple[int, bytes, float]


def keyed(frames: Iterable[can.Message | TappedFrame]) -> dict[int, list[Key]]:
    """Per COB-ID, its frames in order as (id, data, stamp)."""
    out: dict[int, list[Key]] = defaultdict(list)
    for m in frames:
        out[m.arbitration_id].append((m.arbitration_id, bytes(m.data), m.timestamp))
    return out


def bench_frames(bench: Bench, tapped: list[TappedFrame]) -> list[can.Message]:
    """Every frame the bench's listener got, up to the driver's last one (its NMT stop) and
    every frame the driver received (its notifier may have taken one the bench's had not)."""
    out: list[can.Message] = []
    wanted = {(f.arbitration_id, f.timestamp) for f in tapped if f.rx}

    def complete() -> bool:
        while (m := bench.frames.get_message(0.0)) is not None:
            out.append(m)
            wanted.discard((m.arbitration_id, m.timestamp))
        return not wanted and any((m.arbitration_id, bytes(m.data)) == NMT_STOP_ALL
                                  for m in out)

    assert wait_for(complete)
    return out


def test_every_frame_received_and_sent_is_tapped_in_order_with_its_stamp() -> None:
    bench = Bench()
    try:
        tap = bench.driver.open_frame_tap(100_000)  # before the bus opens: the start-up too
        bench.driver.configure()
        bench.driver.activate()
        bench.cycles(20)
        bench.driver.deactivate()
        bench.driver.shutdown()  # closes the tap after its NMT stop
        assert tap.closed and tap.dropped == 0
        tapped = tap.drain()
        seen = bench_frames(bench, tapped)  # before the bench's listener stops
    finally:
        bench.close()
    sent = {f.arbitration_id for f in tapped if not f.rx}
    got = {f.arbitration_id for f in tapped if f.rx}
    assert not sent & got
    assert {0x000, 0x080, 0x201, 0x208, 0x603, 0x77F} <= sent  # NMT, SYNC, RPDOs, SDO, heartbeat
    assert {0x181, 0x288, 0x583, 0x701, 0x708} <= got  # TPDOs, SDO answers, heartbeats
    last = [f for f in tapped if not f.rx][-1]
    assert (last.arbitration_id, last.data) == NMT_STOP_ALL

    # sent: exactly what left the driver, each COB-ID in order, stamped just after the send
    # (the virtual bus stamps the copies it delivers when send() starts)
    ours = keyed(m for m in seen if m.arbitration_id in sent)
    mine = keyed(f for f in tapped if not f.rx)
    assert {i: [k[:2] for k in v] for i, v in mine.items()} == \
        {i: [k[:2] for k in v] for i, v in ours.items()}
    assert all(0.0 <= t[2] - o[2] < 1.0
               for i in ours for t, o in zip(mine[i], ours[i], strict=True))
    # the cycle's frames (all but SDO requests) go out under one lock: one order for all
    cyclic = [(m.arbitration_id, bytes(m.data)) for m in seen
              if m.arbitration_id in sent and not 0x600 <= m.arbitration_id < 0x680]
    assert [(f.arbitration_id, f.data) for f in tapped
            if not f.rx and not 0x600 <= f.arbitration_id < 0x680] == cyclic

    # received: per COB-ID a run of what the bus carried, with the bus's own stamps
    theirs = keyed(m for m in seen if m.arbitration_id in got)
    for cob, frames in keyed(f for f in tapped if f.rx).items():
        start = theirs[cob].index(frames[0])
        assert theirs[cob][start:start + len(frames)] == frames, hex(cob)
    assert all(f.dlc == len(f.data) and not f.is_extended_id and not f.is_remote_frame
               and not f.is_error_frame for f in tapped)


def test_the_bound_holds_on_the_bus_and_a_second_tap_waits_for_the_first() -> None:
    bench = Bench()
    try:
        tap = bench.driver.open_frame_tap(20)
        with pytest.raises(ValueError, match="open already"):
            bench.driver.open_frame_tap(20)
        bench.driver.configure()
        assert len(tap) == 20 and tap.dropped > 0
        first = tap.drain()
        assert (first[0].arbitration_id, first[0].data) == (0x000, b"\x80\x00")  # step 1
        assert not first[0].rx
        tap.close()
        again = bench.driver.open_frame_tap(1000)  # replaces it on the running bus
        assert bench.driver.cycle.net is not None and bench.driver.cycle.net.tap is again
        assert wait_for(lambda: any(f.arbitration_id == 0x080 for f in list(again.drain())))
        assert tap.drain() == []
    finally:
        bench.close()
    with pytest.raises(ValueError, match="shut down"):
        bench.driver.open_frame_tap(10)


def test_without_a_tap_the_bus_has_none() -> None:
    bench = Bench()
    try:
        bench.driver.configure()
        net = bench.driver.cycle.net
        assert net is not None and net.tap is None and net.monitor.tap is None
        bench.cycles(3)
    finally:
        bench.close()
