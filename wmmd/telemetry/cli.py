"""``wmmd echo | status | cmd | record``: tools that open their own Zenoh session.

Each takes ``--config --robot --listen --connect --mode`` (and ``--tls-*`` for a mutual-TLS
command endpoint). By default a tool is a peer that listens nowhere and connects to where
the configured daemon listens (tcp/127.0.0.1:7447). Exit codes: 0 ok, 1 refused (an error
reply), 2 bad usage or configuration, 3 no reply (nothing answered, or access denied; for
``echo`` and ``record``: no sample arrived, within ``--wait`` or before they ended).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any, cast

import zenoh

from wmmd.argtypes import positive_int, seconds
from wmmd.signals import TOOL_FORCE_EXIT_AFTER, SignalFlags, stop_signals
from wmmd.telemetry import keys
from wmmd.telemetry.options import TelemetryOptions
from wmmd.telemetry.session import (
    add_session_arguments,
    client_options,
    close,
    open_session,
    undeclare,
)

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_NO_REPLY = 3
DEFAULT_WAIT_S = 10.0
"""How long ``echo`` and ``record`` wait for a first sample before giving up (s)."""

POSITIONAL = {"start": ("task",), "estop": ("reason",), "base_velocity": ("v", "omega")}
"""How bare ``wmmd cmd VERB ARG ...`` arguments map onto payload fields."""


class UsageError(Exception):
    """Bad command-line arguments (exit 2)."""


def _options(args: argparse.Namespace) -> TelemetryOptions:
    base = TelemetryOptions()
    if args.config:
        from wmmd.config import ConfigError
        from wmmd.options import load_config

        try:
            base = load_config(Path(args.config)).telemetry
        except ConfigError as exc:
            raise UsageError(f"configuration error: {exc}") from exc
    try:
        return client_options(base, args)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def _open(args: argparse.Namespace) -> tuple[zenoh.Session, TelemetryOptions]:
    opts = _options(args)
    try:
        return open_session(opts), opts
    except (zenoh.ZError, ValueError) as exc:
        raise UsageError(f"cannot open a Zenoh session: {exc}") from exc


def _stop_on_signals() -> SignalFlags:
    """SIGINT/SIGTERM ask the tool to finish (the loops look at the flag at least every
    0.2 s); a third signal ends it at once (:data:`wmmd.signals.TOOL_FORCE_EXIT_AFTER`)."""
    return stop_signals(force_exit_after=TOOL_FORCE_EXIT_AFTER)


def _where(opts: TelemetryOptions) -> str:
    """Where a tool looked, and what it expected there (for its no-answer line)."""
    where = ", ".join(opts.connect) or "no endpoint (--connect)"
    return (f"connecting to {where}; is a daemon with robot id {opts.robot!r} running and "
            "reachable")


def _nothing_arrived(tool: str, selector: str, opts: TelemetryOptions, waited: float) -> None:
    """The stderr line of a tool that received no sample: what it awaited, where."""
    print(f"wmmd {tool}: no sample on {selector} in {waited:.1f} s ({_where(opts)}?)",
          file=sys.stderr)


def _key_expr(robot: str, key: str | None) -> str:
    if key is None:
        return keys.everything(robot)
    return key if "/" in key or "*" in key else keys.key(robot, key)


def _row(body: dict[str, Any]) -> str:
    q = body.get("q") or []
    q_error = body.get("q_error") or []
    err = max((abs(x) for x in q_error if x is not None), default=0.0)
    odo = body.get("odometry") or {}
    return (f"seq {body.get('seq', 0):>8}  t {body.get('t', 0.0):9.3f} s  "
            f"{body.get('state', ''):<8}  |q_error|max {err:8.5f} rad  "
            f"odom ({odo.get('x', 0.0):+.3f}, {odo.get('y', 0.0):+.3f}, "
            f"{odo.get('theta', 0.0):+.3f})  q "
            + " ".join(f"{v:+.3f}" for v in q if v is not None))


def run_echo(args: argparse.Namespace) -> int:
    """Print every sample of KEY (default every key of the robot) as one JSON line."""
    stop = _stop_on_signals()  # first: a signal while the session opens is noticed
    session, opts = _open(args)
    sel = _key_expr(opts.robot, args.key)
    concrete = "*" not in sel
    lines: list[str] = []
    cond = threading.Condition()
    wanted = args.count

    def emit(line: str) -> None:
        with cond:
            lines.append(line)
            cond.notify()

    def on_sample(sample: zenoh.Sample) -> None:
        raw = sample.payload.to_string()
        if args.table:
            try:
                emit(_row(json.loads(raw)) if str(sample.key_expr).endswith("/state")
                     else f"{sample.key_expr}: {raw}")
            except ValueError:
                emit(f"{sample.key_expr}: {raw}")
        else:
            emit(raw if concrete else
                 f'{{"key":{json.dumps(str(sample.key_expr))},"sample":{raw}}}')

    def on_alive(sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        emit(json.dumps({"key": str(sample.key_expr), "alive": alive}))

    alive = threading.Event()  # the daemon's liveliness token seen: it is there, the key quiet
    token = _alive_key(sel, opts.robot)
    if sel.endswith("/" + keys.ALIVE):
        subs = [session.liveliness().declare_subscriber(sel, on_alive, history=True)]
    else:
        subs = [session.declare_subscriber(sel, on_sample),
                session.liveliness().declare_subscriber(token, lambda _: alive.set(),
                                                        history=True)]
    start = time.monotonic()
    end = None if args.duration is None else start + args.duration
    printed = 0
    quiet_noted = False
    try:
        while not stop.is_set() and (wanted is None or printed < wanted):
            now = time.monotonic()
            if end is not None and now >= end:
                break
            if not printed and not quiet_noted and now - start >= args.wait:
                if not alive.is_set():
                    break  # nobody there: give up (the line below says what and where)
                _quiet_key(sel, token, args.wait)
                quiet_noted = True
            with cond:
                cond.wait_for(lambda: bool(lines), timeout=0.2)
                batch, lines[:] = lines[:], []
            for line in batch[: None if wanted is None else wanted - printed]:
                print(line, flush=True)
                printed += 1
    except BrokenPipeError:
        pass
    finally:
        for sub in subs:
            undeclare(sub)
        close(session)
    if not printed:
        waited = time.monotonic() - start
        if alive.is_set():
            print(f"wmmd echo: no sample on {sel} in {waited:.1f} s ({token} is alive: the key "
                  "is quiet or names nothing)", file=sys.stderr)
        else:
            _nothing_arrived("echo", sel, opts, waited)
        return EXIT_NO_REPLY
    return EXIT_OK


def _alive_key(selector: str, robot: str) -> str:
    """The liveliness token of the robot(s) ``selector`` reads (``robot``'s when it names
    none): ``wmm/<robot chunk>/alive``."""
    root, _, rest = selector.partition("/")
    chunk = rest.split("/", 1)[0] if root == keys.ROOT and rest else robot
    return keys.key(chunk, keys.ALIVE)


def _quiet_key(selector: str, token: str, wait: float) -> None:
    """The stderr line of ``echo`` when the daemon is there but its key has been quiet."""
    print(f"wmmd echo: no sample on {selector} in {wait:g} s, but {token} is alive: waiting "
          "on (events come with state changes; --duration, --count or Ctrl-C ends it)",
          file=sys.stderr, flush=True)


def ask(session: zenoh.Session, selector: str, payload: bytes | None,
        timeout: float) -> list[tuple[bool, str]]:
    """Every reply (ok, text) to a query of ``selector`` within ``timeout`` s."""
    replies: list[tuple[bool, str]] = []
    for reply in session.get(selector, payload=payload, timeout=timeout,
                             encoding=zenoh.Encoding.APPLICATION_JSON):
        if reply.ok is not None:
            replies.append((True, reply.ok.payload.to_string()))
        elif reply.err is not None:
            replies.append((False, reply.err.payload.to_string()))
    return replies


def run_status(args: argparse.Namespace) -> int:
    """Query ``wmm/<robot>/status`` and print the reply (pretty JSON)."""
    session, opts = _open(args)
    selector = keys.key(opts.robot, keys.STATUS)
    try:
        replies = ask(session, selector, None, args.timeout)
    finally:
        close(session)
    if not replies:
        print(f"wmmd status: no reply on {selector} within {args.timeout:g} s "
              f"({_where(opts)}?)", file=sys.stderr)
        return EXIT_NO_REPLY
    for _, text in replies:
        print(json.dumps(json.loads(text), indent=None if args.compact else 2))
    return EXIT_OK if all(ok for ok, _ in replies) else EXIT_REFUSED


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def command_payload(verb: str, items: Sequence[str], raw: str | None) -> bytes:
    """The JSON payload of ``wmmd cmd VERB ITEMS`` (``k=v`` pairs or positionals)."""
    if raw is not None:
        if items:
            raise UsageError("give either --json or arguments, not both")
        return raw.encode()
    body: dict[str, Any] = {}
    names = POSITIONAL.get(verb, ())
    positional = [i for i in items if "=" not in i]
    if len(positional) > len(names):
        raise UsageError(f"{verb} takes {len(names)} positional argument(s) "
                         f"({', '.join(names) or 'none'}); use NAME=VALUE for the others")
    for name, text in zip(names, positional, strict=False):
        body[name] = text if name in ("task", "reason") else _value(text)
    goal: dict[str, Any] = {}
    for item in items:
        if "=" in item:
            k, _, v = item.partition("=")
            fields = goal if verb == "move_joints" else body
            if k in fields:  # as the daemon refuses a key given twice: no last-one-wins
                raise UsageError(f"{verb}: {k} given twice")
            fields[k] = _value(v)
    if verb == "move_joints":
        body["goal"] = goal
    return json.dumps(body).encode() if body else b""


def run_cmd(args: argparse.Namespace) -> int:
    """Send one command (``--repeat`` resends it, e.g. to keep base_velocity alive)."""
    try:
        payload = command_payload(args.verb, args.args, args.json)
    except UsageError as exc:
        print(f"wmmd cmd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.for_s is not None and args.repeat is None:
        print("wmmd cmd: --for: only with --repeat (how long to resend)", file=sys.stderr)
        return EXIT_USAGE
    if args.robot == "*":  # reading every robot is fine; commanding them all at once is not
        print("wmmd cmd: --robot '*': a command goes to one robot; give its id",
              file=sys.stderr)
        return EXIT_USAGE
    stop = _stop_on_signals()  # first: a signal while the session opens is noticed
    session, opts = _open(args)
    selector = keys.cmd(opts.robot, args.verb)
    code = EXIT_OK
    end = time.monotonic() + (args.for_s or 0.0)
    try:
        while True:
            replies = ask(session, selector, payload, args.timeout)
            if not replies:
                print(f"wmmd cmd: no reply on {selector} within {args.timeout:g} s "
                      f"({_where(opts)}, its command plane on and access allowed?)",
                      file=sys.stderr)
                return EXIT_NO_REPLY
            for ok, text in replies:
                print(text, flush=True)
                if not ok:
                    code = EXIT_REFUSED
            if code or args.repeat is None or time.monotonic() >= end or stop.is_set():
                return code
            stop.wait(args.repeat)
    finally:
        close(session)


def run_record(args: argparse.Namespace) -> int:
    """Record every telemetry key into an MCAP file until SIGINT or ``--duration``."""
    from wmmd.telemetry.record import Recorder

    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out}: is a directory; give a file name")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: {out.parent} is not a directory")
    stop = _stop_on_signals()  # first: a signal while the session opens is noticed
    session, opts = _open(args)
    start = time.monotonic()
    try:
        recorder = Recorder(session, opts.robot, out)
        try:
            first = partial(Path(args.ready_file).write_text, "ready\n") \
                if args.ready_file else None
            counts = recorder.run(args.duration, cast(threading.Event, stop),  # is_set only
                                  wait=args.wait, on_first=first)
        finally:
            recorder.close()
    finally:
        close(session)
    if not counts:
        _nothing_arrived("record", keys.everything(opts.robot), opts,
                         time.monotonic() - start)
        out.unlink()
        print(f"wmmd record: removed {out}: it would hold no message", file=sys.stderr)
        return EXIT_NO_REPLY
    print(json.dumps({"out": args.out, "messages": counts}))
    return EXIT_OK


def _guard(func: Any) -> Any:
    def run(args: argparse.Namespace) -> int:
        try:
            return int(func(args))
        except UsageError as exc:
            print(f"wmmd {args.command}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    run.__doc__ = func.__doc__
    return run


def _add_wait(p: argparse.ArgumentParser, unless: str = "") -> None:
    p.add_argument("--wait", type=seconds, default=DEFAULT_WAIT_S, metavar="S",
                   help="give up (exit 3) when no sample arrived within S seconds "
                        f"(default {DEFAULT_WAIT_S:g}){unless}")


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``echo``, ``status``, ``cmd`` and ``record`` on a ``wmmd`` sub-parser."""
    echo = subparsers.add_parser("echo", help="print telemetry samples as JSON lines")
    echo.add_argument("key", nargs="?", help="state | loop | fnn | diag | events | alive, or a "
                      "key expression (default: every key of the robot)")
    echo.add_argument("--table", action="store_true", help="a compact line per state sample")
    echo.add_argument("--count", type=positive_int, help="stop after this many samples")
    echo.add_argument("--duration", type=seconds, help="stop after this many seconds (s)")
    _add_wait(echo, "; while the robot's alive token is there, say so and wait on")
    add_session_arguments(echo)
    echo.set_defaults(func=_guard(run_echo))

    status = subparsers.add_parser("status", help="query the daemon's status")
    status.add_argument("--timeout", type=seconds, default=2.0, help="s (default 2)")
    status.add_argument("--compact", action="store_true", help="one JSON line")
    add_session_arguments(status)
    status.set_defaults(func=_guard(run_status))

    cmd = subparsers.add_parser(
        "cmd", help="send a command: start TASK | stop | estop [REASON] | reset | "
                    "move_joints JOINT=RAD ... | base_velocity V OMEGA")
    cmd.add_argument("verb", choices=keys.VERBS, metavar="VERB", help=", ".join(keys.VERBS))
    cmd.add_argument("args", nargs="*", help="positional values or NAME=VALUE")
    cmd.add_argument("--json", help="the payload as JSON (instead of arguments)")
    cmd.add_argument("--timeout", type=seconds, default=2.0, help="reply time-out (s)")
    cmd.add_argument("--repeat", type=seconds, metavar="S",
                     help="resend every S seconds (keeps base_velocity alive)")
    cmd.add_argument("--for", dest="for_s", type=seconds, metavar="S",
                     help="with --repeat: for this long (s)")
    add_session_arguments(cmd)
    cmd.set_defaults(func=_guard(run_cmd))

    rec = subparsers.add_parser("record", help="record telemetry into an MCAP file")
    rec.add_argument("--out", required=True, help="MCAP file to write")
    rec.add_argument("--duration", type=seconds, help="stop after this many seconds (s)")
    _add_wait(rec)
    rec.add_argument("--ready-file", help=argparse.SUPPRESS)  # written at the first sample
    add_session_arguments(rec)
    rec.set_defaults(func=_guard(run_record))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m wmmd.telemetry.cli`` until ``wmmd`` registers these subcommands."""
    p = argparse.ArgumentParser(prog="wmmd", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_parser(sub)
    from wmmd.telemetry.bench import add_parser as add_bench

    bench = sub.add_parser("bench", help="benchmarks")
    add_bench(bench.add_subparsers(dest="bench", required=True, metavar="BENCH"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
