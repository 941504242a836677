"""The ``wmmd`` command and its subcommands.

BLAS is pinned to one thread before numpy loads: the control loop must not share its two
cores with a thread pool of the linear algebra library. Without a display, MuJoCo renders
through EGL (``wmmd snapshot``).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render offscreen (MuJoCo reads it once)

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import logging.handlers  # noqa: E402
import queue  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

from wmmd.argtypes import positive_int, seconds, time_point  # noqa: E402
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, load_config  # noqa: E402
from wmmd.signals import stop_signals  # noqa: E402

if TYPE_CHECKING:  # the run-time core loads with the subcommand that runs it
    from wmmd.app import Application
    from wmmd.recording.writer import Recording

logger = logging.getLogger("wmmd")

EXIT_CONFIG = 2
EXIT_DRIVES = 1
"""``wmmd run``: the drives did not start (a node never seen, a refused configuration, no
such CAN interface): the error names it; systemd's ``Restart=on-failure`` tries again."""
DAEMONS = ("run", "emulate")
"""Subcommands that run until stopped: they log what they do at INFO by default (the
journal's record); every other command logs only warnings and errors unless ``-v``."""


def config_or_exit(path: str | None) -> tuple[WmmdConfig, Path]:
    """The configuration at ``path`` (default: the shipped one) and its path; on a
    ConfigError the message on stderr and exit 2 (every command that reads one)."""
    from wmmd.config import ConfigError

    cfg_path = Path(path) if path else DEFAULT_CONFIG
    try:
        return load_config(cfg_path), cfg_path
    except ConfigError as exc:
        print(f"wmmd: configuration error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from exc


def cmd_check_config(args: argparse.Namespace) -> int:
    """Validate a configuration file without running anything (or print the reference)."""
    if args.reference:
        from wmmd.config import reference_markdown
        from wmmd.options import NOT_IN_FILE

        print(reference_markdown(WmmdConfig, NOT_IN_FILE), end="")
        return 0
    cfg, path = config_or_exit(args.path)
    _built_or_exit(cfg, lockstep=True).daemon.close()  # the model, the controller, every task
    print(f"{path}: ok (backend {cfg.backend}, {len(cfg.robot.joints)} joints, "
          f"period {cfg.loop.period_s * 1e3:g} ms, tasks: {', '.join(sorted(cfg.tasks))})")
    return 0


def _built_or_exit(cfg: WmmdConfig, lockstep: bool) -> Application:
    """The application built from ``cfg``, or exit 2 with what does not fit: checks that need
    the robot model (geometry, limits, the robust term) and the planning of every task."""
    from wmmd.build import build_app
    from wmmd.config import ConfigError

    try:
        return build_app(cfg, lockstep=lockstep)
    except ConfigError as exc:
        print(f"wmmd: configuration error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from exc


def cmd_run(args: argparse.Namespace) -> int:
    """Run the daemon until SIGINT / SIGTERM or ``--duration`` (the service's command too:
    notify, SIGHUP reload and learned state are attached; see wmmd/service.py)."""
    from drivers.base import DriverError
    from wmmd import realtime
    from wmmd.app import apply_interpreter_settings
    from wmmd.options import replace_config
    from wmmd.service import attach_service
    from wmmd.summary import MemoryProbe, format_summary, summarize
    from wmmd.telemetry.session import daemon_options

    def with_overrides(loaded: WmmdConfig) -> WmmdConfig:
        return replace_config(loaded, telemetry=daemon_options(loaded.telemetry, args))

    cfg, path = config_or_exit(args.config)
    try:
        cfg = with_overrides(cfg)
    except ValueError as exc:  # a robot id or an endpoint the options refuse
        print(f"wmmd run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.laps and not cfg.autostart:
        print(f"wmmd run: --laps: only with autostart ({path} has autostart: false; there "
              "each start command runs one lap)", file=sys.stderr)
        return EXIT_CONFIG
    app = _built_or_exit(cfg, lockstep=args.lockstep)
    daemon = app.daemon
    apply_interpreter_settings(cfg.loop)
    memory = MemoryProbe(app)

    # Every signal only counted, to the process's end (the controlled stop always runs,
    # a late signal cannot change the exit status): wmmd/signals.py.
    stop = stop_signals()

    def stop_on_signal() -> None:  # cycle hook: the loop notices the handler's flag
        if stop.is_set():
            daemon.request_shutdown()

    app.cycle_hooks.append(stop_on_signal)
    viewer = None
    telemetry = None
    service = attach_service(app, cfg, path, adjust=with_overrides)
    try:
        recording = _recording(app, cfg, args.record)
    except ValueError as exc:  # the file exists, or cannot be made
        service.close()
        daemon.close()
        print(f"wmmd run: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        if cfg.telemetry.enabled:
            from wmmd.telemetry.service import TelemetryError
            from wmmd.telemetry.service import start as start_telemetry

            try:
                telemetry = start_telemetry(app, cfg)
            except TelemetryError as exc:
                print(f"wmmd: {exc}\nwmmd: if another wmmd or a Zenoh router holds the port, "
                      "join it as a client (telemetry.mode: client, listen: [], connect: "
                      "[its endpoint]) or listen elsewhere (--listen)", file=sys.stderr)
                return EXIT_CONFIG
        realtime.lock_memory(cfg.realtime)  # before the drives are enabled: it takes a while
        app.loop.settle_heap()  # so is the collection of the start-up's garbage
        try:
            daemon.start()
        except (DriverError, OSError) as exc:  # OSError: no such CAN interface, say
            print(f"wmmd run: the drives did not start: {exc}", file=sys.stderr)
            return EXIT_DRIVES
        if cfg.autostart:
            from wmmd.requests import StartTask

            daemon.submit(StartTask(cfg.task, laps=args.laps or cfg.laps, autostart=True))
        if args.view:
            from wmmd.build import open_viewer

            try:
                viewer = open_viewer(app)
            except Exception as exc:  # GLFW without a display raises one of several kinds
                logger.warning("--view: cannot open MuJoCo's viewer (%s); running without it",
                               exc)
        realtime.apply(cfg.realtime, memory_locked=True)  # last: only this thread (logged)
        logger.info("running %s (%s, %s clock), pid %d", path, cfg.backend,
                    "lockstep" if args.lockstep else "real-time", os.getpid())
        started = time.monotonic()
        app.run(duration=args.duration)
        wall_s = time.monotonic() - started
    finally:
        with contextlib.ExitStack() as closing:  # each step runs even when one before raises
            if recording is not None:
                closing.callback(recording.close)  # last: it records the stop's cycles
            if viewer is not None:
                closing.callback(viewer.close)
            if telemetry is not None:
                closing.callback(telemetry.close)
            closing.callback(service.close)
            closing.callback(daemon.close)  # second: the drives disabled, the driver shut down
            closing.callback(service.notifier.stopping)  # first (the stack unwinds backwards)
    summary = summarize(app, memory, wall_s=wall_s, lockstep=args.lockstep,
                        duration_s=args.duration)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2) + "\n")
    print(format_summary(summary))
    return 0


def _recording(app: Application, cfg: WmmdConfig, override: str | None) -> Recording | None:
    """The daemon's own recording when ``--record`` or ``recording.path`` names a file
    (ValueError naming it when it exists or cannot be made); None otherwise."""
    template = override or cfg.recording.path
    if not template:
        return None
    from wmmd.recording.writer import RecordingError, attach, resolve_path

    try:
        return attach(app, cfg, resolve_path(template))
    except RecordingError as exc:
        raise ValueError(str(exc)) from exc


def cmd_snapshot(args: argparse.Namespace) -> int:
    """Render the simulated robot offscreen to a PNG, framed whole."""
    from wmmd.snapshot import SnapshotError, snapshot

    cfg, path = config_or_exit(args.config)
    out = Path(args.out)
    problem = _not_a_png_path(out)
    if problem:
        print(f"wmmd snapshot: --out {out}: {problem}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        snapshot(cfg, at=args.at, out=out, width=args.width, height=args.height)
    except SnapshotError as exc:
        print(f"wmmd snapshot: {path}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"wrote {out}")
    return 0


def _not_a_png_path(out: Path) -> str:
    """Why ``out`` cannot take the PNG file (empty: it can), checked before rendering."""
    if out.is_dir():
        return "is a directory; give a file name ending in .png"
    if out.suffix.lower() != ".png":
        return "a PNG file's name ends in .png"
    if not out.parent.is_dir():
        return f"{out.parent} is not a directory"
    return ""


def cmd_bench_loop(args: argparse.Namespace) -> int:
    """Measure the control loop in real time on the MuJoCo backend."""
    from wmmd.bench.loop import bench_controller, bench_loop

    cfg, _ = config_or_exit(args.config)
    try:
        bench_controller(cfg, args.controller, args.rules)
    except ValueError as exc:
        print(f"wmmd bench loop: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    result = bench_loop(cfg, period=args.period, cycles=args.cycles,
                        switch_interval=args.switch_interval, busy_thread=args.busy_thread,
                        manage_gc=not args.interpreter_gc, controller=args.controller,
                        rules=args.rules)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


def _parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``wmmd`` parser; ``command``: the subcommand named (see :data:`OPTIONAL`)."""
    p = argparse.ArgumentParser(prog="wmmd", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="more log lines on stderr: INFO (-vv: DEBUG); run and emulate log "
                        "INFO already (-v: DEBUG), the other commands only warnings")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run the daemon")
    run.add_argument("--config", help=f"configuration file (default {DEFAULT_CONFIG})")
    run.add_argument("--duration", type=seconds,
                     help="stop after this many seconds of driver time (s; simulated time on "
                          "MuJoCo: the summary gives the wall time beside it)")
    run.add_argument("--lockstep", action="store_true",
                     help="advance simulated time one period per cycle, as fast as possible")
    run.add_argument("--laps", type=positive_int, help="autostart: run the task this many times "
                     "(default: the configuration's laps; refused without autostart)")
    run.add_argument("--view", action="store_true", help="open MuJoCo's viewer (needs a display)")
    run.add_argument("--summary-json", metavar="FILE", help="also write the exit summary as JSON")
    run.add_argument("--record", metavar="FILE", help="record every cycle into this MCAP file "
                     "(recording.path; docs/recording.md; an existing file is refused)")
    from wmmd.telemetry.session import add_daemon_arguments

    add_daemon_arguments(run)
    run.set_defaults(func=cmd_run)

    chk = sub.add_parser("check-config", help="validate a configuration file")
    chk.add_argument("path", nargs="?", help=f"configuration file (default {DEFAULT_CONFIG})")
    chk.add_argument("--reference", action="store_true",
                     help="print the reference of every key (Markdown) instead")
    chk.set_defaults(func=cmd_check_config)

    snap = sub.add_parser("snapshot", help="render the simulated robot to a PNG")
    snap.add_argument("--config")
    snap.add_argument("--at", type=time_point, default=0.0,
                      help="simulated time of the picture (s, >= 0)")
    snap.add_argument("--out", required=True, help="PNG file to write")
    snap.add_argument("--width", type=positive_int, default=800)
    snap.add_argument("--height", type=positive_int, default=600)
    snap.set_defaults(func=cmd_snapshot)

    bench = sub.add_parser("bench", help="benchmarks (print JSON with --json)")
    bsub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    loop = bsub.add_parser("loop", help="the control loop in real time (MuJoCo backend)")
    loop.add_argument("--config")
    loop.add_argument("--period", type=seconds,
                      help="loop period (s); default from config")
    loop.add_argument("--cycles", type=positive_int, default=3000)
    loop.add_argument("--switch-interval", type=float,
                      help="sys.setswitchinterval (s); default from config")
    loop.add_argument("--busy-thread", action="store_true",
                      help="run a busy Python thread beside the loop")
    loop.add_argument("--controller", choices=["pd", "pd_gravity", "fnn_ekf", "fnn_ekf_paper",
                                               "fnn_ekf_ff", "computed_torque"],
                      help="controller kind (default: the configuration's)")
    loop.add_argument("--rules", type=positive_int,
                      help="start the learning controller with this many rules spread over "
                           "its input box, its cap set to it (default: none, it grows)")
    loop.add_argument("--interpreter-gc", action="store_true",
                      help="leave garbage collection to the interpreter (the baseline)")
    loop.add_argument("--json", action="store_true")
    loop.set_defaults(func=cmd_bench_loop)
    _add_optional(sub, bsub, command)
    return p


OPTIONAL: dict[str, tuple[str, ...]] = {
    "paper": ("wmmd.paper",),
    "state": ("wmmd.statecli",),
    "emulate": ("sim.emulator.cli",),
    "echo": ("wmmd.telemetry.cli",), "status": ("wmmd.telemetry.cli",),
    "cmd": ("wmmd.telemetry.cli",), "record": ("wmmd.telemetry.cli",),
    "replay": ("wmmd.recording.replay",), "view": ("wmmd.view.cli",),
}
"""Subcommands registered by other modules, by name: a command line naming one imports only
its module (``wmmd cmd`` starts in a fraction of a second instead of importing the
planner, the solvers and the benchmarks); any other imports them all (``--help``)."""
BENCHES = ("wmmd.telemetry.bench", "wmmd.bench.fnn", "wmmd.bench.realtime",
           "wmmd.bench.tracking", "wmmd.bench.can", "wmmd.bench.recording", "wmmd.bench.soak",
           "wmmd.bench.adapt", "wmmd.bench.windup")
"""Modules adding ``wmmd bench`` subcommands (besides ``loop``)."""


def _add_optional(sub: argparse._SubParsersAction[argparse.ArgumentParser],
                  bsub: argparse._SubParsersAction[argparse.ArgumentParser],
                  command: str | None) -> None:
    """Subcommands owned by other modules, each registering itself (see OPTIONAL)."""
    import importlib

    top: tuple[str, ...]
    benches: tuple[str, ...]
    if command in OPTIONAL:
        top, benches = OPTIONAL[command], ()
    elif command == "bench":
        top, benches = (), BENCHES
    else:
        top, benches = tuple(dict.fromkeys(m for ms in OPTIONAL.values() for m in ms)), BENCHES
    for name in top:
        importlib.import_module(name).add_parser(sub)
    for name in benches:
        importlib.import_module(name).add_parser(bsub)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``wmmd`` console script."""
    words = sys.argv[1:] if argv is None else list(argv)
    named = next((w for w in words if not w.startswith("-")), None)
    args = _parser(named).parse_args(words)
    listener = _log_through_a_queue(log_level(args.command, args.verbose))
    try:
        return int(args.func(args))
    finally:
        listener.stop()


def log_level(command: str, verbose: int) -> int:
    """The stderr log level of ``command`` given ``-v`` ``verbose`` times."""
    levels = (logging.WARNING, logging.INFO, logging.DEBUG)
    return levels[min(len(levels) - 1, verbose + (command in DAEMONS))]


def _log_through_a_queue(level: int) -> logging.handlers.QueueListener:
    """Log records go to a queue; a listener thread writes them to stderr, so that a
    log line on the control thread never waits on the terminal or the journal."""
    records: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    stream = logging.StreamHandler(sys.stderr)
    stream.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.setLevel(level)
    root.addHandler(logging.handlers.QueueHandler(records))
    listener = logging.handlers.QueueListener(records, stream)
    listener.start()
    return listener


if __name__ == "__main__":
    sys.exit(main())
