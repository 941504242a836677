"""The loop's deadline, overrun and statistics logic under an injected clock."""

from __future__ import annotations

import gc
import logging

import pytest

from wmmd.loop import NS, LockstepClock, Loop, RingStats

P = 20_000_000  # 20 ms in ns


class FakeClock:
    """Virtual time; sleeping wakes ``wake_delay`` ns after the deadline."""

    def __init__(self, wake_delay: int = 0) -> None:
        self.t = 1_000 * NS
        self.wake_delay = wake_delay
        self.sleeps: list[int] = []

    def now(self) -> int:
        return self.t

    def sleep_until(self, deadline: int) -> None:
        self.sleeps.append(deadline)
        if deadline > self.t:
            self.t = deadline + self.wake_delay

    def advance(self, ns: int) -> None:
        self.t += ns


class ScriptedBody:
    """A body whose update takes the scripted (virtual) time per cycle."""

    def __init__(self, clock: FakeClock, durations: list[int]) -> None:
        self.clock = clock
        self.durations = durations
        self.cycle = 0
        self.calls: list[str] = []

    def read(self) -> None:
        self.calls.append("read")

    def update(self) -> None:
        self.calls.append("update")
        self.clock.advance(self.durations[self.cycle] if self.cycle < len(self.durations) else 0)
        self.cycle += 1

    def write(self) -> None:
        self.calls.append("write")


def run(durations: list[int], cycles: int, wake_delay: int = 0) -> tuple[Loop, FakeClock]:
    clock = FakeClock(wake_delay)
    loop = Loop(P / NS, ScriptedBody(clock, durations), clock=clock)
    loop.run(max_cycles=cycles)
    return loop, clock


def test_deadlines_are_absolute_and_phases_ordered() -> None:
    loop, clock = run([5_000_000] * 5, 5, wake_delay=100_000)
    start = clock.sleeps[0]
    assert clock.sleeps == [start + k * P for k in range(5)]
    body = loop.body
    assert isinstance(body, ScriptedBody)
    assert body.calls == ["read", "update", "write"] * 5
    assert loop.stats.overruns == 0


def test_lateness_is_measured_against_the_deadline() -> None:
    loop, _ = run([1_000_000] * 10, 10, wake_delay=300_000)
    lat = loop.stats.lateness.percentiles_us()
    # the first cycle starts at once (deadline = now); every later one wakes 300 µs late
    assert lat["max"] == pytest.approx(300.0)
    assert lat["p50"] == pytest.approx(300.0)


def test_overrun_skips_missed_periods_without_catch_up_burst() -> None:
    # cycle 2 takes 2.5 periods: the deadlines it overlapped are skipped, not replayed
    loop, clock = run([1_000_000, 1_000_000, int(2.5 * P), 1_000_000, 1_000_000], 5)
    start = clock.sleeps[0]
    assert clock.sleeps == [start, start + P, start + 2 * P, start + 5 * P, start + 6 * P]
    assert loop.stats.overruns == 1
    assert loop.stats.missed_cycles == 2


def test_cycle_ending_exactly_on_the_next_deadline_is_not_an_overrun() -> None:
    loop, _ = run([P, P, P], 3)
    assert loop.stats.overruns == 0


def test_overrun_warning_at_most_once_a_second(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="wmmd.loop")
    # 200 overrunning cycles of 1.5 periods each: 200 × 40 ms of virtual time = 8 s
    loop, _ = run([int(1.5 * P)] * 200, 200)
    assert loop.stats.overruns == 200
    warnings = [r for r in caplog.records if "overrun" in r.getMessage()]
    assert 7 <= len(warnings) <= 9


def test_stop_ends_the_loop_after_the_current_cycle() -> None:
    clock = FakeClock()
    body = ScriptedBody(clock, [])
    loop = Loop(0.02, body, clock=clock)
    original = body.write

    def write_then_stop() -> None:
        original()
        if body.cycle == 3:
            loop.stop()

    body.write = write_then_stop  # type: ignore[method-assign]
    loop.run()
    assert loop.stats.cycles == 3


def test_gc_is_off_during_the_loop_and_restored_after() -> None:
    states: list[bool] = []
    clock = FakeClock()
    body = ScriptedBody(clock, [])
    body.read = lambda: states.append(gc.isenabled())  # type: ignore[method-assign]
    assert gc.isenabled()
    Loop(0.02, body, clock=clock).run(max_cycles=3)
    assert states == [False, False, False]
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_lockstep_clock_jumps_to_each_deadline() -> None:
    clock = LockstepClock()
    clock.sleep_until(5 * P)
    assert clock.now() == 5 * P
    clock.sleep_until(2 * P)  # never backwards
    assert clock.now() == 5 * P


def test_ring_stats_bounded_window_and_all_time_max() -> None:
    stats = RingStats(4)
    for v in [10_000, 1_000, 1_000, 1_000, 1_000, 2_000]:
        stats.add(v)
    p = stats.percentiles_us()
    assert stats.count == 6
    assert p["max"] == 10.0  # all-time, though 10 µs left the 4-sample window
    assert p["p50"] == pytest.approx(1.0)


def test_period_must_be_positive() -> None:
    with pytest.raises(ValueError, match="period"):
        Loop(0.0, ScriptedBody(FakeClock(), []))
