"""The cycle's sinks alone: tracking statistics, record assembly, event fan-out."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import Pose2D, Snapshot
from wmmd.plan.moves import Sample
from wmmd.records import CycleRecord, Event
from wmmd.sinks import Cycle, EventSinks, RecordAssembler, TrackingStats
from wmmd.states import DaemonState as S

N = 2


def cycle(t: float, tracked: list[float] | None = None, *, in_lap: bool = True,
          started: bool = False, ended: bool = False,
          state: S = S.RUNNING) -> Cycle:
    z = np.zeros(N)
    snap = Snapshot(t, z, z, z, np.zeros(N, dtype=np.int32), Pose2D())
    err = None if tracked is None else np.array(tracked)
    return Cycle(snap, state, Sample(z, z, z), None, "reach", err, in_lap, started, ended)


def test_tracking_takes_a_lap_start_its_errors_and_its_end_in_that_order() -> None:
    stats = TrackingStats(N)
    stats(cycle(0.0, [1.0, 0.0], in_lap=False))  # before any lap: counts for the run only
    stats(cycle(0.1, [3.0, 0.0], started=True))  # the lap's sums start before its error
    stats(cycle(0.2, [4.0, 0.0]))
    stats(cycle(0.3, None, ended=True, state=S.HOLD))
    assert stats.samples == 3
    assert stats.peak.tolist() == [4.0, 0.0]
    ((task, rms),) = stats.laps
    assert task == "reach" and rms[0] == np.sqrt((9.0 + 16.0) / 2)


def test_records_are_assembled_and_numbered_only_while_someone_takes_them() -> None:
    assembler = RecordAssembler(N)
    assembler(cycle(0.0))  # no consumer: nothing built, nothing counted
    got: list[CycleRecord] = []
    assembler.consumers.append(got.append)
    assembler(cycle(0.1, [0.0, 0.0]))
    assembler(cycle(0.2, state=S.HOLD))
    assert [(r.seq, r.t, r.state) for r in got] == [(1, 0.1, "running"), (2, 0.2, "hold")]
    assert got[0].setpoint.tolist() == [0.0, 0.0] and got[0].terms == {}  # nothing commanded


def test_event_sinks_hand_each_event_to_every_consumer_in_order() -> None:
    sinks = EventSinks()
    seen: list[tuple[str, str]] = []
    sinks.append(lambda e: seen.append(("a", e.reason)))
    sinks.append(lambda e: seen.append(("b", e.reason)))
    sinks(Event(0.0, "state", "hold", "start-up"))
    assert seen == [("a", "start-up"), ("b", "start-up")]


def test_an_event_sink_that_raises_is_logged_once_and_the_others_still_take_it(
        caplog: pytest.LogCaptureFixture) -> None:
    got: list[Event] = []

    def broken(event: Event) -> None:
        raise RuntimeError("subscriber bug")

    sinks = EventSinks([broken, got.append])
    events = [Event(float(t), "state", "hold", "why") for t in range(3)]
    with caplog.at_level("ERROR", logger="wmmd.sinks"):
        for e in events:
            sinks(e)
    assert got == events and sinks.failures == 3
    assert len([r for r in caplog.records if r.exc_info]) == 1
