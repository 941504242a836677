"""The fixed-period scheduler and its timing statistics. Knows nothing of robots.

Each cycle sleeps to an absolute monotonic deadline, then runs the body's ``read``,
``update`` and ``write`` in that order, timing each on the CPU's performance counter
(real durations even under a virtual clock). When a cycle's work ends past the
next deadline the cycle is an overrun: the deadline moves past every missed period (no
burst of catch-up cycles) and a warning is logged at most once a second. Garbage
collection is kept out of the cycles: objects alive at start are frozen, the automatic
collector is off, and the young generation is collected after ``write``, in the slack.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from time import perf_counter_ns
from typing import Protocol

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

NS = 1_000_000_000


class Clock(Protocol):
    """Monotonic time in integer nanoseconds and a sleep to an absolute deadline."""

    def now(self) -> int: ...

    def sleep_until(self, deadline: int) -> None: ...


class MonotonicClock:
    """Wall-clock pacing on ``time.monotonic_ns`` (the daemon's real-time clock)."""

    def now(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline: int) -> None:
        delay = deadline - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / NS)


class LockstepClock:
    """Virtual time that jumps to each deadline: cycles run as fast as the machine allows."""

    def __init__(self) -> None:
        self._t = 0

    def now(self) -> int:
        return self._t

    def sleep_until(self, deadline: int) -> None:
        self._t = max(self._t, deadline)


class Body(Protocol):
    """The three phases of one cycle."""

    def read(self) -> None: ...

    def update(self) -> None: ...

    def write(self) -> None: ...


class RingStats:
    """The last ``capacity`` samples of one quantity plus its all-time max, in bounded memory."""

    def __init__(self, capacity: int) -> None:
        self._buf: npt.NDArray[np.int64] = np.zeros(capacity, dtype=np.int64)
        self._n = 0
        self.max = 0

    def add(self, value: int) -> None:
        """Record one sample (ns)."""
        self._buf[self._n % self._buf.size] = value
        self._n += 1
        self.max = max(self.max, value)

    @property
    def count(self) -> int:
        """Samples recorded since start."""
        return self._n

    def percentiles_us(self) -> dict[str, float]:
        """p50 / p99 over the window and the all-time max, in microseconds."""
        n = min(self._n, self._buf.size)
        if n == 0:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        k50, k99 = (n - 1) // 2, min(n - 1, (99 * n) // 100)  # nearest-rank, one partition
        part = np.partition(self._buf[:n], (k50, k99))
        return {"p50": float(part[k50]) / 1e3, "p99": float(part[k99]) / 1e3,
                "max": self.max / 1e3}


@dataclass
class LoopStats:
    """Timing of the loop: per-cycle lateness and phase durations (ns), overruns."""

    window: int
    lateness: RingStats = field(init=False)
    read: RingStats = field(init=False)
    update: RingStats = field(init=False)
    write: RingStats = field(init=False)
    compute: RingStats = field(init=False)
    cycles: int = 0
    overruns: int = 0
    missed_cycles: int = 0

    def __post_init__(self) -> None:
        for name in ("lateness", "read", "update", "write", "compute"):
            setattr(self, name, RingStats(self.window))

    def summary(self) -> dict[str, object]:
        """A plain-data summary (µs) for the exit report, benchmarks and telemetry."""
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "missed_cycles": self.missed_cycles,
            "lateness_us": self.lateness.percentiles_us(),
            "compute_us": self.compute.percentiles_us(),
            "read_us": self.read.percentiles_us(),
            "update_us": self.update.percentiles_us(),
            "write_us": self.write.percentiles_us(),
        }


class Loop:
    """Runs ``body`` every ``period_s`` on ``clock`` until stopped."""

    def __init__(
        self,
        period_s: float,
        body: Body,
        clock: Clock | None = None,
        stats_window: int = 8192,
        collect_every: int = 1,
        manage_gc: bool = True,
    ) -> None:
        if period_s <= 0:
            raise ValueError(f"period must be > 0 s, got {period_s}")
        self.period = round(period_s * NS)
        self.body = body
        self.clock: Clock = clock or MonotonicClock()
        self.stats = LoopStats(stats_window)
        self.collect_every = collect_every
        self.manage_gc = manage_gc
        self._stop = threading.Event()
        self._last_warning: int | None = None
        self._summary: tuple[float, dict[str, object]] | None = None

    def stop(self) -> None:
        """Ask the loop to end after the current cycle (thread- and signal-safe)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """True once ``stop`` has been called."""
        return self._stop.is_set()

    def summary(self, max_age_s: float = 1.0) -> dict[str, object]:
        """The timing summary, recomputed at most every ``max_age_s`` (wall clock): its
        percentiles hold the interpreter lock ≈ 0.3 ms, which a client polling the daemon's
        status must not be able to multiply; any thread."""
        now = time.monotonic()
        cached = self._summary
        if cached is None or now - cached[0] >= max_age_s:
            cached = (now, self.stats.summary())
            self._summary = cached
        return cached[1]

    def settle_heap(self) -> None:
        """Collect, then freeze every object made so far, so that :meth:`run`'s own
        collection at the start scans only what came after. The full collection took 170 ms
        in the UML guest (70 ms on the host); call this before the drives are enabled (a pause
        after it stalls the bus cycle). Nothing when the loop does not manage the collector."""
        if self.manage_gc:
            t0 = perf_counter_ns()
            gc.collect()
            gc.freeze()
            logger.info("heap settled: %d objects collected and frozen in "
                        "%.0f ms", gc.get_freeze_count(), (perf_counter_ns() - t0) / 1e6)

    def run(self, max_cycles: int | None = None,
            until: Callable[[], bool] | None = None) -> LoopStats:
        """Run cycles until ``stop()``, ``until()`` is true or ``max_cycles`` ran."""
        if not self.manage_gc:  # benchmarks only: the interpreter's own collection
            self._run(max_cycles, until)
            return self.stats
        gc.collect()  # after settle_heap(): what came since
        gc.freeze()
        was_enabled = gc.isenabled()
        gc.disable()
        try:
            self._run(max_cycles, until)
        finally:
            if was_enabled:
                gc.enable()
            gc.unfreeze()
        return self.stats

    def _run(self, max_cycles: int | None, until: Callable[[], bool] | None) -> None:
        clock, body, stats = self.clock, self.body, self.stats
        deadline = clock.now()
        while not self._stop.is_set():
            if max_cycles is not None and stats.cycles >= max_cycles:
                break
            if until is not None and until():
                break
            clock.sleep_until(deadline)
            late = clock.now() - deadline
            t0 = perf_counter_ns()
            body.read()
            t1 = perf_counter_ns()
            body.update()
            t2 = perf_counter_ns()
            body.write()
            t3 = perf_counter_ns()
            self._record(late, t1 - t0, t2 - t1, t3 - t2)
            if self.collect_every and stats.cycles % self.collect_every == 0:
                gc.collect(0)
            deadline = self._next_deadline(deadline, clock.now())

    def _record(self, late: int, read: int, update: int, write: int) -> None:
        s = self.stats
        s.cycles += 1
        s.lateness.add(max(late, 0))
        s.read.add(read)
        s.update.add(update)
        s.write.add(write)
        s.compute.add(read + update + write)

    def _next_deadline(self, deadline: int, now: int) -> int:
        """The next deadline; past missed periods when this cycle overran."""
        deadline += self.period
        if now <= deadline:
            return deadline
        missed = (now - deadline) // self.period + 1
        self.stats.overruns += 1
        self.stats.missed_cycles += missed
        if self._last_warning is None or now - self._last_warning >= NS:
            self._last_warning = now
            logger.warning(
                "overrun: cycle ended %.2f ms past its deadline; skipped %d period(s) "
                "(%d overruns so far)", (now - deadline) / 1e6, missed, self.stats.overruns)
        return deadline + missed * self.period
