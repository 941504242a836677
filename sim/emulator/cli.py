"""``wmmd emulate --channel vcan0 [--config PATH]``: the drives of the WMM on a CAN bus.

Runs until SIGINT/SIGTERM. Prints ``ready`` on stdout once it serves the bus. Faults are
injected by lines on stdin, ``KIND NODE [key=value ...]`` with KIND one of heartbeat-stop,
heartbeat-start, emcy (code=, schunk=), fault (code=, schunk=, persistent=0|1), silence,
flood (duration=), disable (the drive drops to Switch On Disabled), quickstop (it enters
Quick Stop Active, then follows 0x605A), reboot [operational] (boot-up, dictionary reset,
back pre-operational or operational), sto (the power stage's supply cut: EMCY, FAULT until
a fault reset after sto-release), sto-release, heat (celsius=: an LWA4 module's board
temperature, 0x200D:1 at its next refresh), tpdo-skip and tpdo-short (cycles=N, default
until cleared: no TPDO at all, or TPDO1 one byte short of its mapping), clear; each
answered by ``ok ...`` or ``error ...``. NODE may list several, ``4,6`` or
``1,2,3,4,5,6,7,8`` (an E-stop): injected between the same two SYNCs. A fault of the bus
takes no NODE: ``error-frame classes=0x80 [data=HEX] [count=N]`` sends synthetic error
frames (linux/can/error.h) from the emulator's socket. ``status`` answers
``ok status syncs=N 1=operation_enabled 2=...`` (the SYNCs handled, each node's state).
With ``--control PATH`` the same lines are served on a Unix socket (``wmmd emulate
--control PATH --send 'fault 5'`` is its client). SIGUSR1 puts the ``--signal-node`` into
FAULT, SIGUSR2 stops its heartbeat.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import signal
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from drivers.base import BaseGeometry, JointSpec
from drivers.canopen.options import SocketCanOptions
from drivers.mujoco_options import MujocoOptions
from sim.emulator.dictionary import TEMPERATURE_PERIOD_RANGE_MS
from sim.emulator.emulator import (
    BENCH_CONFIG,
    BUS_KINDS,
    FAULT_KINDS,
    Emulator,
    EmulatorOptions,
    mirrored_bus,
)
from wmmd.argtypes import int_at_least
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
    p.add_argument("--temperature-period-ms", type=temperature_period_ms, default=None,
                   metavar="MS",
                   help="0x200D:2 of the LWA4 modules as they come up: how often each "
                        "refreshes its board temperature (default: SCHUNK's 20000; the "
                        "device file allows 1000 ... 3600000)")
    p.add_argument("--signal-node", type=int, default=5,
                   help="node that SIGUSR1 (FAULT) and SIGUSR2 (heartbeat stop) act on")
    p.add_argument("--control", type=Path, default=None, metavar="PATH",
                   help="also serve the injection protocol on a Unix socket at PATH")
    p.add_argument("--send", action="append", default=[], metavar="LINE",
                   help="do not emulate: send LINE (repeatable) to the emulator serving "
                        "--control PATH and print its replies (exit 1 on an error reply)")
    p.add_argument("--log-level", default="INFO")


def temperature_period_ms(text: str) -> int:
    """``--temperature-period-ms``: a whole number of ms within the device file's range of
    0x200D:2 (:data:`~sim.emulator.dictionary.TEMPERATURE_PERIOD_RANGE_MS`); the shared
    argparse type (:func:`wmmd.argtypes.int_at_least`) checks the number and its lower
    bound, so argparse names the option and exits 2."""
    low, high = TEMPERATURE_PERIOD_RANGE_MS
    value = int_at_least(low)(text)
    if value > high:
        raise argparse.ArgumentTypeError(f"{text} must be <= {high}")
    return value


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
    """Serve the bus until SIGINT/SIGTERM (or, with ``--send``, be a client of a running
    emulator's control socket); returns the exit status."""
    if args.send:
        return _client(args.control, args.send)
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
    if args.temperature_period_ms is not None:
        options = dataclasses.replace(options, temperature_period_ms=args.temperature_period_ms)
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
    try:
        control = None if args.control is None else ControlSocket(emulator, args.control)
    except OSError as exc:
        emulator.close()
        print(f"wmmd emulate: cannot serve {args.control}: {exc}", file=sys.stderr)
        return 1
    print("ready", flush=True)
    try:
        while not (stop.is_set() or done.is_set()):
            wakeup.wait()
            for _ in range(faults.take(signal.SIGUSR1)):
                emulator.inject("fault", args.signal_node)
            for _ in range(faults.take(signal.SIGUSR2)):
                emulator.inject("heartbeat-stop", args.signal_node)
    finally:
        if control is not None:
            control.close()
        emulator.close()
    return 0


def _client(path: Path | None, lines: list[str]) -> int:
    """``--send``: the lines to ``path``'s emulator, its replies on stdout."""
    if path is None:
        print("wmmd emulate: --send needs --control PATH (the running emulator's socket)",
              file=sys.stderr)
        return 2
    try:
        replies = send_lines(path, lines)
    except OSError as exc:
        print(f"wmmd emulate: no emulator at {path}: {exc}", file=sys.stderr)
        return 2
    for reply in replies:
        print(reply)
    return 1 if any(not r.startswith("ok") for r in replies) else 0


def _commands(emulator: Emulator, done: threading.Event, wakeup: Wakeup) -> None:
    """Fault injection from stdin lines; EOF leaves the emulator running; "quit" sets
    ``done`` and wakes the main thread."""
    for line in sys.stdin:
        if line.split()[:1] == ["quit"]:
            done.set()
            wakeup.set()
            return
        reply = answer(emulator, line)
        if reply:
            print(reply, flush=True)


def answer(emulator: Emulator, line: str) -> str:
    """The reply to one line of the injection protocol (see the module docstring): ``ok
    LINE`` once injected, ``ok status ...``, ``error LINE: why`` (nothing injected), or
    "" for an empty line."""
    words = line.split()
    if not words:
        return ""
    kind, *rest = words
    try:
        if kind == "status":
            if rest:
                raise ValueError("status takes no arguments")
            return f"ok status {emulator.status()}"
        if kind in BUS_KINDS:
            emulator.inject_bus(kind, **_keywords(kind, rest))
        elif kind in FAULT_KINDS:
            if not rest:
                raise ValueError(f"{kind} needs a NODE (e.g. 5 or 4,6)")
            try:
                nodes = [int(n, 0) for n in rest[0].split(",")]
            except ValueError:
                raise ValueError(f"NODE {rest[0]!r}: node IDs, e.g. 5 or 4,6") from None
            emulator.inject_all(kind, nodes, **_keywords(kind, rest[1:]))
        elif kind == "quit":
            raise ValueError("quit: only on stdin")
        else:
            raise ValueError(f"unknown fault {kind!r}; one of "
                             f"{', '.join((*FAULT_KINDS, *BUS_KINDS))}, status, quit")
    except (ValueError, OSError, can.CanError) as exc:
        return f"error {line.strip()}: {exc}"
    return f"ok {line.strip()}"


def _flag(value: str) -> bool:
    if value not in ("0", "1", "false", "true"):
        raise ValueError(value)
    return value in ("1", "true")


_NUMBERS: dict[str, tuple[str, Callable[[str], Any]]] = {
    "code": ("code", lambda v: int(v, 0)), "schunk": ("schunk_code", lambda v: int(v, 0)),
    "celsius": ("celsius", float), "duration": ("duration", float),
    "cycles": ("cycles", int), "classes": ("classes", lambda v: int(v, 0)),
    "count": ("count", int), "data": ("data", bytes.fromhex),
    "persistent": ("persistent", _flag),
}
"""key= words of the protocol: the keyword of :meth:`Emulator.inject` and its parser."""
_KEYS: dict[str, frozenset[str]] = {
    "emcy": frozenset(("code", "schunk")), "fault": frozenset(("code", "schunk", "persistent")),
    "flood": frozenset(("duration",)), "heat": frozenset(("celsius",)),
    "tpdo-skip": frozenset(("cycles",)), "tpdo-short": frozenset(("cycles",)),
    "error-frame": frozenset(("classes", "data", "count")),
}
"""The keys each kind takes (none where absent)."""


def _keywords(kind: str, words: list[str]) -> dict[str, Any]:
    """The keywords of an injection from its ``key=value`` words (ValueError naming a key
    the kind does not take or a bad value)."""
    kw: dict[str, Any] = {}
    allowed = _KEYS.get(kind, frozenset())
    for word in words:
        if kind == "reboot" and word == "operational":
            kw["operational"] = True
            continue
        key, _, value = word.partition("=")
        if key not in allowed:
            takes = ", ".join(sorted(allowed)) or "none" + (" (but 'operational')"
                                                            if kind == "reboot" else "")
            raise ValueError(f"{kind} takes no key {key!r} (its keys: {takes})")
        name, parse = _NUMBERS[key]
        try:
            kw[name] = parse(value)
        except ValueError:
            raise ValueError(f"{key}={value!r} is no valid value") from None
    return kw


CLIENT_TIMEOUT = 30.0
"""s a control-socket client may stay silent before it is dropped (the next one waits)."""


class ControlSocket:
    """The injection protocol on a Unix stream socket at ``path`` (one line in, one line
    out, per line; any number of clients one after the other), served by a thread until
    :meth:`close` (idempotent); the emulator's own channel for tools and tests, beside
    stdin."""

    def __init__(self, emulator: Emulator, path: Path) -> None:
        self.path = path
        if path.is_socket():
            if _served(path):
                raise FileExistsError(f"another emulator serves {path}")
            path.unlink()  # a previous run's, left by a SIGKILL
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._server.bind(str(path))
            self._server.listen(4)
        except OSError:
            self._server.close()
            raise
        self._emulator = emulator
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="emulator-control",
                                        daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return  # closed
            conn.settimeout(CLIENT_TIMEOUT)
            with conn, conn.makefile("rw", encoding="utf-8", errors="replace",
                                     newline="\n") as f:
                try:
                    for line in f:
                        f.write(self._answer(line) + "\n")
                        f.flush()
                except OSError as exc:
                    logger.warning("control socket: client dropped: %s", exc)

    def _answer(self, line: str) -> str:
        try:
            return answer(self._emulator, line)
        except Exception as exc:  # a defect: the channel stays served
            logger.exception("control socket: %r", line)
            return f"error {line.strip()}: {type(exc).__name__}: {exc}"

    def close(self) -> None:
        """Stop serving and remove the socket file."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            self._server.shutdown(socket.SHUT_RDWR)  # wakes the accept()
        self._server.close()
        self._thread.join(timeout=5.0)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


def _served(path: Path) -> bool:
    """Whether a process accepts connections on the Unix socket ``path``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        try:
            probe.connect(str(path))
        except OSError:
            return False
    return True


def send_lines(path: Path, lines: list[str], timeout: float = 5.0) -> list[str]:
    """Send ``lines`` to a running emulator's control socket; its replies, one per line
    (OSError when no emulator serves ``path``)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(str(path))
        with sock.makefile("rw", encoding="utf-8", newline="\n") as f:
            replies = []
            for line in lines:
                f.write(line.strip() + "\n")
                f.flush()
                replies.append(f.readline().rstrip("\n"))
            return replies


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.emulator``."""
    parser = argparse.ArgumentParser(prog="python -m sim.emulator", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(parser)
    return run(parser.parse_args(argv))
