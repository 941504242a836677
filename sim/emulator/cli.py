"""``wmmd emulate --channel vcan0 [--config PATH]``: the drives of the WMM on a CAN bus.

Runs until SIGINT/SIGTERM. Prints ``ready`` on stdout once it serves the bus. Faults are
injected by lines on stdin, ``KIND NODE [key=value ...]`` with KIND one of heartbeat-stop,
heartbeat-start, emcy (code=, schunk=), fault (code=, schunk=, persistent=0|1), silence,
flood (duration=), disable (the drive drops to Switch On Disabled), quickstop (it enters
Quick Stop Active, then follows 0x605A), reboot [operational] (boot-up, dictionary reset,
back pre-operational or operational), sto (the power stage's supply cut: EMCY, FAULT until
a fault reset after sto-release), sto-release, heat (celsius=: an LWA4 module's board
temperature, 0x200D:1 at its next refresh), clear; each answered by ``ok ...`` or
``error ...``. NODE may list several, ``4,6`` or ``1,2,3,4,5,6,7,8`` (an E-stop): injected
between the same two SYNCs. ``status`` answers
``ok status syncs=N 1=operation_enabled 2=...`` (the SYNCs handled, each node's state).
SIGUSR1 puts the ``--signal-node`` into FAULT, SIGUSR2 stops its heartbeat.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from drivers.base import BaseGeometry, JointSpec
from drivers.canopen.options import SocketCanOptions
from drivers.mujoco_options import MujocoOptions
from sim.emulator.emulator import BENCH_CONFIG, FAULT_KINDS, Emulator, EmulatorOptions, mirrored_bus
from wmmd.options import load_config
from wmmd.signals import TOOL_FORCE_EXIT_AFTER, SignalFlags, Wakeup

logger = logging.getLogger(__name__)

def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``emulate`` subcommand (``func=run``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "emulate", help="emulate the WMM's CANopen drives on a CAN bus",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(p)
    p.set_defaults(func=run)
    return p


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--channel", default=None, help="CAN interface (default: the config's)")
    p.add_argument("--config", type=Path, default=None,
                   help="daemon configuration whose socketcan, robot and mujoco sections the "
                        f"emulator mirrors (default: {BENCH_CONFIG.name})")
    p.add_argument("--plant", choices=("mujoco", "ideal"), default="mujoco",
                   help="physics: the MuJoCo model, or ideal first-order joints")
    p.add_argument("--offset-shift", type=float, default=0.0, metavar="RAD",
                   help="ideal plant: how far a torque offset at a joint's peak torque moves "
                        "its rest point (rad; or its rate, as a fraction of top speed). 0: "
                        "offsets cancel loads the ideal plant does not have (gravity)")
    p.add_argument("--start-in-fault", type=int, action="append", default=[],
                   metavar="NODE", help="node that comes up in FAULT (repeatable)")
    p.add_argument("--commutated", action="store_true",
                   help="LWA4 modules come up with the commutation search done")
    p.add_argument("--signal-node", type=int, default=5,
                   help="node that SIGUSR1 (FAULT) and SIGUSR2 (heartbeat stop) act on")
    p.add_argument("--log-level", default="INFO")


def _load(path: Path | None) -> tuple[SocketCanOptions, list[JointSpec], BaseGeometry,
                                      MujocoOptions, float]:
    """Bus options, joints, geometry, MuJoCo options and the loop's interpreter switch
    interval (s) from a daemon configuration (the bench's by default), loaded and validated
    as the daemon loads it (raises ConfigError)."""
    cfg = load_config(path or BENCH_CONFIG)
    mujoco = dataclasses.replace(cfg.mujoco, model=str(cfg.robot.model_path()))
    return (mirrored_bus(cfg), [j.spec() for j in cfg.robot.joints], cfg.robot.geometry(),
            mujoco, cfg.loop.switch_interval_s)


def run(args: argparse.Namespace) -> int:
    """Serve the bus until SIGINT/SIGTERM; returns the exit status."""
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s emulator %(levelname)s %(name)s: %(message)s")
    logging.getLogger("canopen").setLevel(logging.WARNING)
    try:
        bus, joints, geometry, mujoco, switch_interval = _load(args.config)
    except ValueError as exc:
        print(f"wmmd emulate: configuration error: {exc}", file=sys.stderr)
        return 2
    sys.setswitchinterval(switch_interval)  # the daemon's: the SYNC handler is not delayed
    if args.channel:
        bus = dataclasses.replace(bus, channel=args.channel)
    if args.plant == "mujoco":
        mujoco = dataclasses.replace(mujoco, period=bus.sync_period)
    options = EmulatorOptions(bus=bus, plant=args.plant,
                              start_in_fault=tuple(args.start_in_fault),
                              commutated=args.commutated, offset_shift=args.offset_shift)
    try:
        emulator = Emulator(options, joints, geometry, mujoco_options=mujoco)
        emulator.start()
    except (OSError, ValueError) as exc:
        print(f"wmmd emulate: cannot start on {bus.channel}: {exc}", file=sys.stderr)
        return 1
    # The handlers only count (a third SIGINT/SIGTERM ends the process at once); this
    # thread injects what SIGUSR1/SIGUSR2 asked for and stops on the others or "quit".
    wakeup = Wakeup()
    stop = SignalFlags((signal.SIGINT, signal.SIGTERM), wakeup=wakeup,
                       force_exit_after=TOOL_FORCE_EXIT_AFTER, ignore_at_exit=True)
    faults = SignalFlags((signal.SIGUSR1, signal.SIGUSR2), wakeup=wakeup)
    done = threading.Event()
    threading.Thread(target=_commands, args=(emulator, done, wakeup), name="emulator-stdin",
                     daemon=True).start()
    print("ready", flush=True)
    try:
        while not (stop.is_set() or done.is_set()):
            wakeup.wait()
            for _ in range(faults.take(signal.SIGUSR1)):
                emulator.inject("fault", args.signal_node)
            for _ in range(faults.take(signal.SIGUSR2)):
                emulator.inject("heartbeat-stop", args.signal_node)
    finally:
        emulator.close()
    return 0


def _commands(emulator: Emulator, done: threading.Event, wakeup: Wakeup) -> None:
    """Fault injection from stdin lines; EOF leaves the emulator running; "quit" sets
    ``done`` and wakes the main thread."""
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        if words[0] == "quit":
            done.set()
            wakeup.set()
            return
        if words[0] == "status":
            print(f"ok status {emulator.status()}", flush=True)
            continue
        try:
            kind, nodes = words[0], [int(n, 0) for n in words[1].split(",")]
            if kind not in FAULT_KINDS:
                raise ValueError(f"unknown fault {kind!r}")
            kw: dict[str, Any] = {}
            for word in words[2:]:
                key, _, value = word.partition("=")
                if kind == "reboot" and word == "operational":
                    kw["operational"] = True
                elif key == "code":
                    kw["code"] = int(value, 0)
                elif key == "schunk":
                    kw["schunk_code"] = int(value, 0)
                elif key == "celsius":
                    kw["celsius"] = float(value)
                elif key == "duration":
                    kw["duration"] = float(value)
                elif key == "persistent":
                    kw["persistent"] = value not in ("0", "false", "no")
                else:
                    raise ValueError(f"unknown key {key!r}")
            emulator.inject_all(kind, nodes, **kw)
            print(f"ok {line.strip()}", flush=True)
        except (ValueError, IndexError) as exc:
            print(f"error {line.strip()}: {exc}", flush=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.emulator``."""
    parser = argparse.ArgumentParser(prog="python -m sim.emulator", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(parser)
    return run(parser.parse_args(argv))
