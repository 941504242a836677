"""``wmmd bench can``: the CANopen master's CPU per cycle on the 8-node bench bus.

The SocketCAN driver and the in-process emulator (the bench's eight drives,
``sim.emulator.emulator.bench_bus()``, ideal plant) on python-can's ``virtual`` bus, driven
as the daemon drives it: ACTIVE, every SYNC period (20 ms) ``read()``, the command,
``write()``, on wmmd's loop (absolute deadlines, the collector managed). Per cycle, on
per-thread CPU clocks (µs):

- ``control``: the control thread, ``time.thread_time_ns`` around ``read()`` and
  ``write()`` (``read`` and ``write`` apart too);
- ``clock`` and ``notifier``: the master's bus clock (``canopen-sync``) and its python-can
  notifier, from one cycle's start to the next (``time.pthread_getcpuclockid``);
- ``master``: their sum, the master's CPU per cycle;
- ``emulator``: the emulator's threads (its notifier, ``emulator-*``, the drives' heartbeat
  producers ``Cyclic send task ...``), apart: they play the drives, not the master.

The baseline, in every repeat, run just before: the same loop on the MuJoCo backend (the
daemon's other driver; its ``read()`` steps 20 ms of physics in C). The daemon runs either
driver in the same loop, so ``master / baseline`` says how the loop's driver share changes
when the bus replaces the simulator, and both are measured minutes apart at most, so a
change in the shared machine's speed moves both.

The virtual bus is not SocketCAN (see :data:`CAVEAT`). ``socketcan`` runs without the
diagnostics channel; ``socketcan_diagnostics`` with it at its most: every module's
temperature asked for as often as the channel allows (one exchange a cycle), in the same
repeats.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import logging
import statistics
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from drivers.base import Command, DriveMode, Driver, JointCommand, JointSpec
from drivers.canopen import make_driver
from drivers.canopen.options import SocketCanOptions
from sim.emulator.emulator import Emulator, EmulatorOptions, bench_bus
from wmmd.app import apply_interpreter_settings
from wmmd.argtypes import positive_int
from wmmd.bench.progress import progress
from wmmd.build import configured_driver
from wmmd.loop import Loop
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, load_config, replace_config

logger = logging.getLogger(__name__)

CAVEAT = ("python-can's virtual bus, not SocketCAN: a frame sent is deep-copied into each "
          "other bus object's queue in the sender's thread and taken from it by the "
          "receiver's notifier, without a system call, a socket buffer or the kernel's CAN "
          "stack; the kernel's cost per frame is absent and the copy's (about 13 µs a frame "
          "on the 2-core host) stands in for it: the master's Python work is measured, its "
          "CPU on SocketCAN is not")
GROUPS = ("control", "clock", "notifier", "emulator", "other")
"""Where a thread's CPU goes; ``control`` is the calling thread, measured around the
driver's calls only (its other threads' figures span the whole cycle)."""
MASTER = ("control", "clock", "notifier")
WARMUP_CYCLES = 50
"""Cycles run before the measured ones (1 s at 20 ms): the activation's holding cycles."""
COMMANDS = {DriveMode.POSITION: JointCommand(position=0.1),
            DriveMode.VELOCITY: JointCommand(velocity=0.2),
            DriveMode.EFFORT: JointCommand(effort=0.0)}
"""Every cycle's command by drive mode: rad, rad/s, N·m (the arm moves to 0.1 rad and holds,
the wheels turn)."""


def emulator_bus_name(channel: str) -> str:
    """The emulator's bus's ``channel_info``, which python-can's notifier puts in its
    thread's name (``Notifier for bus "..."``): it tells that notifier from the master's."""
    return f"emulator on {channel}"


def thread_group(name: str, emulator_bus: str) -> str:
    """The group of a thread by its name (:data:`GROUPS`, the control thread aside)."""
    if name.startswith(("emulator-", "Cyclic send task")) or f'"{emulator_bus}"' in name:
        return "emulator"
    if name == "canopen-sync":
        return "clock"
    if name.startswith("Notifier for bus"):
        return "notifier"
    return "other"


class ThreadClocks:
    """The CPU clocks of the process's threads but the calling one, summed by group."""

    def __init__(self, emulator_bus: str) -> None:
        me = threading.get_ident()
        self.threads = [t for t in threading.enumerate() if t.ident not in (None, me)]
        self.groups = [GROUPS.index(thread_group(t.name, emulator_bus)) for t in self.threads]
        self._clocks = [time.pthread_getcpuclockid(t.ident or 0) for t in self.threads]
        self._last = [0] * len(self.threads)
        self.ended: set[str] = set()
        """Threads that ended meanwhile (counted up to their last sample)."""

    def sample(self, out: npt.NDArray[np.int64]) -> None:
        """Each group's CPU time so far (ns) into ``out`` (one slot per :data:`GROUPS`)."""
        out[:] = 0
        for k, clock in enumerate(self._clocks):
            try:
                self._last[k] = time.clock_gettime_ns(clock)
            except OSError:
                self.ended.add(self.threads[k].name)
            out[self.groups[k]] += self._last[k]

    def unmeasured(self) -> list[str]:
        """Threads started since (none while the bus is healthy): not sampled."""
        known = {t.ident for t in self.threads} | {threading.get_ident()}
        return sorted(t.name for t in threading.enumerate() if t.ident not in known)

    def names(self) -> dict[str, list[str]]:
        """The sampled threads' names by group."""
        out: dict[str, list[str]] = {}
        for t, g in zip(self.threads, self.groups, strict=True):
            out.setdefault(GROUPS[g], []).append(t.name)
        return out


class Hold:
    """The loop's body as the daemon's in ACTIVE: read, the same command, write."""

    def __init__(self, driver: Driver, command: Command) -> None:
        self.driver = driver
        self.command = command

    def read(self) -> None:
        self.driver.read()

    def update(self) -> None:
        """Nothing: the command is the same every cycle."""

    def write(self) -> None:
        self.driver.write(self.command)


class Measured(Hold):
    """:class:`Hold` with the CPU of every cycle recorded (ns): the control thread's
    ``read()`` and ``write()``, and every group's clocks at each cycle's start."""

    def __init__(self, driver: Driver, command: Command, clocks: ThreadClocks,
                 cycles: int) -> None:
        super().__init__(driver, command)
        self.clocks = clocks
        self.at_start = np.zeros((cycles + 1, len(GROUPS)), dtype=np.int64)
        self.read_ns = np.zeros(cycles, dtype=np.int64)
        self.write_ns = np.zeros(cycles, dtype=np.int64)
        self.done = 0

    def read(self) -> None:
        self.clocks.sample(self.at_start[self.done])
        t0 = time.thread_time_ns()
        self.driver.read()
        self.read_ns[self.done] = time.thread_time_ns() - t0

    def write(self) -> None:
        t0 = time.thread_time_ns()
        self.driver.write(self.command)
        self.write_ns[self.done] = time.thread_time_ns() - t0
        self.done += 1

    def per_cycle_us(self) -> dict[str, npt.NDArray[np.float64]]:
        """Each group's CPU per cycle (µs), ``master`` their sum, ``read`` and ``write``."""
        self.clocks.sample(self.at_start[self.done])
        spent = np.diff(self.at_start, axis=0) / 1e3
        out = {g: spent[:, i] for i, g in enumerate(GROUPS)}
        out["control"] = (self.read_ns + self.write_ns) / 1e3
        out["read"], out["write"] = self.read_ns / 1e3, self.write_ns / 1e3
        out["master"] = sum((out[g] for g in MASTER), np.zeros(self.done))
        return out


def command_for(joints: Sequence[JointSpec]) -> Command:
    """:data:`COMMANDS` for every joint, by name."""
    return {j.name: COMMANDS[j.mode] for j in joints}


def bench_options(cfg: WmmdConfig, channel: str, diagnostics: bool = False
                  ) -> SocketCanOptions:
    """The bench's bus on ``channel`` of the virtual interface, the loop's SYNC period and
    the production frame rates (heartbeats every 40 ms), every loss and timeout at 1 s or
    more: the emulator shares this process, whose stalls on a loaded machine would fault
    the production times (as in tests/unit/test_canopen_backend.py). Those times change no
    frame sent or received while the drives are healthy. ``diagnostics``: the channel on,
    each module asked every 8 periods (with the bench's 6 modules, one exchange in most
    cycles: the channel's most); off otherwise."""
    period = cfg.loop.period_s
    cycles_per_s = round(1.0 / period)
    bus = bench_bus()
    diag = dataclasses.replace(bus.diagnostics, enabled=diagnostics, interval=8 * period)
    return dataclasses.replace(
        bus, channel=channel, interface="virtual", sync_period=period, diagnostics=diag,
        heartbeat_loss_periods=1.0 / bus.heartbeat_producer_time,
        master_heartbeat_timeout=2.0, rpdo_deadline=1.0, sync_timeout_factor=cycles_per_s,
        stall_cycles=cycles_per_s, sdo_timeout=3.0, boot_timeout=10.0, state_timeout=3.0)


@contextlib.contextmanager
def socketcan_case(cfg: WmmdConfig, channel: str, diagnostics: bool = False
                   ) -> Iterator[tuple[Driver, str]]:
    """The SocketCAN driver ACTIVE against the emulator on ``channel``, the diagnostics
    channel on or off; the driver and the emulator's bus name (:func:`emulator_bus_name`)."""
    options = bench_options(cfg, channel, diagnostics)
    joints = [j.spec() for j in cfg.robot.joints]
    emulator = Emulator(EmulatorOptions(bus=options, plant="ideal"), joints)
    bus = can.Bus(interface="virtual", channel=channel)
    bus.channel_info = emulator_bus_name(channel)
    emulator.start(bus)
    driver = make_driver(options, joints, cfg.robot.geometry())
    try:
        driver.configure()
        driver.activate()
        yield driver, bus.channel_info
    finally:
        driver.shutdown()
        emulator.close()


@contextlib.contextmanager
def mujoco_case(cfg: WmmdConfig, channel: str) -> Iterator[tuple[Driver, str]]:
    """The baseline: the MuJoCo driver of ``cfg`` ACTIVE (no emulator)."""
    del channel
    driver = configured_driver(replace_config(cfg, backend="mujoco"))
    try:
        driver.configure()
        driver.activate()
        yield driver, ""
    finally:
        driver.shutdown()


Case = Callable[[WmmdConfig, str], contextlib.AbstractContextManager[tuple[Driver, str]]]
CASES: dict[str, Case] = {
    "mujoco": mujoco_case, "socketcan": socketcan_case,
    "socketcan_diagnostics": functools.partial(socketcan_case, diagnostics=True)}
BASELINE = "mujoco"


def stats_us(values: npt.NDArray[np.float64]) -> dict[str, float]:
    """Mean, p50 and p99 (µs)."""
    return {"mean": float(values.mean()), "p50": float(np.percentile(values, 50)),
            "p99": float(np.percentile(values, 99))}


def run_case(cfg: WmmdConfig, case: str, cycles: int, channel: str) -> dict[str, Any]:
    """One case: :data:`WARMUP_CYCLES`, then ``cycles`` measured cycles; per-group CPU per
    cycle, lateness (µs), overruns, the threads sampled."""
    period = cfg.loop.period_s
    with CASES[case](cfg, channel) as (driver, emulator_bus):
        command = command_for(driver.joints)
        Loop(period, Hold(driver, command), stats_window=WARMUP_CYCLES).run(
            max_cycles=WARMUP_CYCLES)
        before = driver.diagnostics()
        clocks = ThreadClocks(emulator_bus)
        body = Measured(driver, command, clocks, cycles)
        loop = Loop(period, body, stats_window=cycles,
                    collect_every=cfg.loop.gc_collect_every)
        loop.run(max_cycles=cycles)
        after = driver.diagnostics()
        cpu = body.per_cycle_us()
        unmeasured = clocks.unmeasured()
    s = loop.stats.summary()
    return {"case": case, "cycles": s["cycles"], "overruns": s["overruns"],
            "lateness_us": s["lateness_us"],
            "cpu_us": {k: stats_us(v) for k, v in cpu.items()},
            "bus_counts": bus_counts(before, after),
            "threads": clocks.names(), "threads_ended": sorted(clocks.ended),
            "threads_unmeasured": unmeasured}


def bus_counts(before: dict[str, object], after: dict[str, object]) -> dict[str, int]:
    """What the bus cycle counted between two ``diagnostics()`` (none on MuJoCo): cycles,
    those the background clock ran (the loop was late), TPDOs past their deadline, the
    diagnostics channel's requests and the cycles it had no slack in."""
    out = {}
    for key in ("cycles", "background_cycles", "late_tpdo", "diagnostics_requests",
                "diagnostics_no_slack"):
        a, b = after.get(key), before.get(key)
        if isinstance(a, int) and isinstance(b, int):
            out[key] = a - b
    return out


def spread(values: Sequence[float]) -> dict[str, float]:
    """Median, min and max over the repeats."""
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def summarise(runs: Sequence[dict[str, Any]], cases: Sequence[str]) -> dict[str, Any]:
    """Per case the spread over the repeats of every CPU figure and of the lateness; per
    bus case the ratio of the master's mean CPU to the baseline's control thread's of the
    same repeat."""
    out: dict[str, Any] = {}
    for case in cases:
        mine = [r for r in runs if r["case"] == case]
        cpu = {g: {stat: spread([r["cpu_us"][g][stat] for r in mine]) for stat in figures}
               for g, figures in mine[0]["cpu_us"].items()}
        late = {stat: spread([r["lateness_us"][stat] for r in mine])
                for stat in ("p50", "p99", "max")}
        out[case] = {"cpu_us": cpu, "lateness_us": late,
                     "overruns": sum(r["overruns"] for r in mine)}
        if case != BASELINE:
            base = [r for r in runs if r["case"] == BASELINE]
            out[case]["master_to_baseline"] = spread(
                [r["cpu_us"]["master"]["mean"] / b["cpu_us"]["control"]["mean"]
                 for r, b in zip(mine, base, strict=True)])
    return out


def bench_can(cfg: WmmdConfig, *, cycles: int, repeat: int,
              cases: Sequence[str] = tuple(CASES)) -> dict[str, Any]:
    """``repeat`` rounds of every case in turn (the baseline first); the runs and their
    spread (see the module docstring)."""
    apply_interpreter_settings(cfg.loop)
    t0 = time.monotonic()
    runs = []
    for k in range(repeat):
        for case in cases:
            runs.append({**run_case(cfg, case, cycles, f"wmmd-bench-can-{k}-{case}"),
                         "repeat": k})
            logger.info("repeat %d %s: master %.0f us a cycle", k, case,
                        runs[-1]["cpu_us"]["master"]["mean"])
            progress(len(runs), repeat * len(cases), case, t0)
    return {"period_s": cfg.loop.period_s, "cycles": cycles, "repeat": repeat,
            "warmup_cycles": WARMUP_CYCLES, "nodes": len(bench_bus().joints),
            "baseline": BASELINE, "bus": "python-can virtual (in-process)", "caveat": CAVEAT,
            "wall_s": round(time.monotonic() - t0, 1), "summary": summarise(runs, cases),
            "runs": runs}


def _print_table(report: dict[str, Any]) -> None:
    print(f"{report['cycles']} cycles of {report['period_s'] * 1e3:g} ms, {report['repeat']} "
          "repeat(s); CPU per cycle, µs, mean (p99), median [min-max] over the repeats")
    for case, s in report["summary"].items():
        print(f"{case}: lateness p99 {s['lateness_us']['p99']['median']:.0f} µs, overruns "
              f"{s['overruns']}")
        for group, figures in s["cpu_us"].items():
            m, p = figures["mean"], figures["p99"]
            print(f"  {group:<9} {m['median']:8.1f} [{m['min']:.1f}-{m['max']:.1f}]  "
                  f"({p['median']:.1f})")
        if "master_to_baseline" in s:
            r = s["master_to_baseline"]
            print(f"  master / {report['baseline']} read+write: {r['median']:.2f} "
                  f"[{r['min']:.2f}-{r['max']:.2f}]")
    print(f"caveat: {report['caveat']}")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``wmmd bench can``."""
    from wmmd.config import ConfigError

    try:
        cfg = load_config(DEFAULT_CONFIG)
    except ConfigError as exc:
        print(f"wmmd: configuration error: {exc}", file=sys.stderr)
        return 2
    report = bench_can(cfg, cycles=args.cycles, repeat=args.repeat)
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    return 0


def add_parser(bench: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``can`` on the ``bench`` sub-parsers."""
    p = bench.add_parser("can", help="the CANopen master's CPU per cycle, 8 nodes, in-process "
                                     "emulator on python-can's virtual bus")
    p.add_argument("--cycles", type=positive_int, default=3000,
                   help="measured cycles per case and repeat (default 3000: 60 s at 20 ms)")
    p.add_argument("--repeat", type=positive_int, default=3,
                   help="rounds of every case (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
