"""The application around a daemon: the loop that runs it, the sinks of its cycle, and
what a control process sets once (``wmmd run``, the benchmarks, the tests build one with
:func:`wmmd.build.build_app`).

Threads: the loop, the daemon's phases, the sinks and the cycle hooks all run on the
control thread; other threads only ``submit`` requests to the daemon, ask for a shutdown
or read ``status``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from wmmd.control.base import learning_stats
from wmmd.daemon import Daemon
from wmmd.loop import Clock, Loop, LoopStats
from wmmd.options import LoopOptions, WmmdConfig
from wmmd.records import CycleRecord
from wmmd.reload import ConfigDiff
from wmmd.sinks import Cycle, EventSinks, RecordAssembler, TrackingStats
from wmmd.states import DaemonState

S = DaemonState


def apply_interpreter_settings(loop: LoopOptions) -> None:
    """Set the process-wide interpreter settings of ``loop``: the thread switch interval
    ``loop.switch_interval_s`` (s), the longest a helper thread keeps the interpreter lock
    from the control thread. At start-up and after each accepted reload."""
    sys.setswitchinterval(loop.switch_interval_s)


def _name(fn: Callable[..., None]) -> str:
    """A callable's name for a log line (a bound method: Class.method)."""
    return str(getattr(fn, "__qualname__", type(fn).__name__))


class Application:
    """A daemon, the loop that runs it and the sinks of its cycle.

    The loop calls this object's ``read`` / ``update`` / ``write``: the daemon's three
    phases, then the cycle's sinks (records to ``record_sinks``, the tracking statistics)
    and the ``cycle_hooks`` (notify, reload, checkpoints, the viewer), each in the order
    it attached. ``event_sinks`` is the list the daemon hands its events to."""

    def __init__(self, daemon: Daemon, events: EventSinks, options: LoopOptions, *,
                 clock: Clock | None = None) -> None:
        n = len(daemon.driver.joints)
        self.daemon = daemon
        self.event_sinks = events
        self.records = RecordAssembler(n)
        self.record_sinks: list[Callable[[CycleRecord], None]] = self.records.consumers
        self.tracking = TrackingStats(n)
        self.cycle_sinks: list[Callable[[Cycle], None]] = [self.records, self.tracking]
        """What takes each cycle (control thread, in order): the record assembler, the
        tracking statistics, then what attached (the recording)."""
        self.cycle_hooks: list[Callable[[], None]] = []
        self.reconfigure_hooks: list[Callable[[WmmdConfig], None]] = []
        """Called with a reload's configuration once the daemon took it (control thread)."""
        self.status_parts: dict[str, Callable[[], object]] = {}
        """More parts of :meth:`status`, by key (each safe to call from any thread)."""
        self.loop = Loop(daemon.period, self, clock=clock, stats_window=options.stats_window,
                         collect_every=options.gc_collect_every)

    # -- the loop's body -------------------------------------------------------------
    def read(self) -> None:
        """Phase 1: the daemon's ``read``."""
        self.daemon.read()

    def update(self) -> None:
        """Phase 2: the daemon's ``update``."""
        self.daemon.update()

    def write(self) -> None:
        """Phase 3: the daemon's ``write``, then the sinks and the cycle hooks; one that
        raises is contained (:meth:`Daemon.contain`) and the others still run."""
        cycle = self.daemon.write()
        for sink in self.cycle_sinks:
            try:
                sink(cycle)
            except Exception as exc:  # a bug in a sink must not end the loop
                self.daemon.contain(f"cycle sink {_name(sink)}", exc)
        for hook in self.cycle_hooks:
            try:
                hook()
            except Exception as exc:  # a bug in a hook must not end the loop
                self.daemon.contain(f"cycle hook {_name(hook)}", exc)

    # -- life ------------------------------------------------------------------------
    def run(self, duration: float | None = None, max_cycles: int | None = None) -> LoopStats:
        """Run cycles until shut down (or ``duration`` s of driver time), stopping
        motion in a controlled way before returning."""
        daemon = self.daemon

        def done() -> bool:
            if duration is not None and daemon.elapsed >= duration:
                daemon.request_shutdown()
            return daemon.shutdown_requested and daemon.state not in (S.RUNNING, S.STOPPING)

        return self.loop.run(max_cycles=max_cycles, until=done)

    def reconfigure(self, cfg: WmmdConfig, diff: ConfigDiff) -> None:
        """Apply a reloaded configuration's live changes (control thread, at a cycle
        boundary): the daemon's (all or nothing, ValueError changing nothing), then the
        loop's and the interpreter's."""
        self.daemon.reconfigure(cfg, diff)
        self.loop.collect_every = cfg.loop.gc_collect_every
        apply_interpreter_settings(cfg.loop)
        for hook in self.reconfigure_hooks:
            hook(cfg)

    def status(self) -> dict[str, object]:
        """Plain data about the daemon now, with the loop's timing summary, the driver's
        diagnostics (``bus``), the odometry of the last cycle (m, rad) and the controller's
        learning statistics; safe to call from any thread (it only reads)."""
        d = self.daemon
        fault, snap = d.driver.last_fault, d.last_snapshot
        traj, t = d.timeline.trajectory, d.timeline.time
        progress = 0.0
        if d.state is S.RUNNING and traj.duration > 0 and snap is not None:
            progress = min(1.0, t / traj.duration)
        return {
            "state": d.state.value,
            "reason": d.sm.reason,
            "driver": d.driver.state.value,
            "task": d.task_name if d.state in (S.RUNNING, S.STOPPING) else "",
            "progress": progress,
            "elapsed_s": d.elapsed,
            "fault": None if fault is None else {
                "joint": fault.joint, "cause": fault.cause, "code": fault.code},
            "last_violation": str(d.last_violation) if d.last_violation else None,
            "loop": self.loop.summary(),
            "tasks": sorted(d.tasks),
            "bus": d.driver.diagnostics(),
            "odometry": None if snap is None else {
                "x": snap.odometry.x, "y": snap.odometry.y, "theta": snap.odometry.theta},
            "learning": learning_stats(d.controller),
            **{key: part() for key, part in self.status_parts.items()},
        }
