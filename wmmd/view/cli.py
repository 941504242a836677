"""``wmmd view``: the live view's command (``wmmd view --help``; docs/view.md).

Exit codes as the other tools: 0 after a signal, 2 bad usage, a missing ``view`` extra or
a port in use, 3 when no sample arrived within ``--wait`` (or the recording held none of
the robot).
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wmmd.argtypes import finite_above_zero, port
from wmmd.telemetry import keys
from wmmd.telemetry.cli import (
    EXIT_NO_REPLY,
    EXIT_OK,
    UsageError,
    _add_wait,
    _guard,
    _nothing_arrived,
    _open,
    _options,
    _stop_on_signals,
)
from wmmd.telemetry.session import add_session_arguments, close
from wmmd.view import frames
from wmmd.view.sources import Inbox, Live, Recording

if TYPE_CHECKING:
    from wmmd.signals import SignalFlags
    from wmmd.view.page import Page

logger = logging.getLogger(__name__)

EXTRA = "rerun-sdk==0.41.0"
"""What the ``view`` extra installs (pyproject.toml)."""
DEFAULT_RATE_HZ = 20.0
"""Frames a second sent to the page: what a browser needs, well below the 50 Hz state."""
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


_rate = finite_above_zero("frames a second", "Hz")


def _model(args: argparse.Namespace) -> Path:
    """The MJCF the robot is drawn from: the configuration's ``robot.model``."""
    from wmmd.config import ConfigError
    from wmmd.options import DEFAULT_CONFIG, load_config

    try:
        return load_config(Path(args.config) if args.config else DEFAULT_CONFIG
                           ).robot.model_path()
    except ConfigError as exc:
        raise UsageError(f"configuration error: {exc}") from exc


def _page(args: argparse.Namespace) -> Page:
    """The served page, or UsageError naming what is missing or in use."""
    try:
        from wmmd.view.page import Page
    except ModuleNotFoundError as exc:
        if not (exc.name or "").startswith("rerun"):
            raise
        raise UsageError(f"needs the view extra ({EXTRA}, not installed: {exc}): "
                         "pip install -e '.[view]'") from exc
    from wmmd.view.scene import Scene

    try:
        return Page(Scene(_model(args)), web_port=args.port, grpc_port=args.grpc_port)
    except (OSError, RuntimeError, ValueError) as exc:
        raise UsageError(f"cannot serve the page (ports {args.port}, {args.grpc_port}): "
                         f"{exc}") from exc


def _drain(inbox: Inbox, timeout: float) -> list[tuple[str, bytes]]:
    """What arrived: waits up to ``timeout`` s for the first pair, takes the rest."""
    try:
        items = [inbox.get(timeout=timeout)]
    except queue.Empty:
        return []
    while True:
        try:
            items.append(inbox.get_nowait())
        except queue.Empty:
            return items


def show(page: Page, items: list[tuple[str, bytes]], robot: str) -> int:
    """Hand a batch to the page: every loop, fnn and events sample, the newest state of
    each robot (the page needs no more); returns the samples of the batch taken."""
    latest: dict[str, dict[str, Any]] = {}
    taken = 0
    for key, data in items:
        try:
            name, kind = frames.robot_of(key)
            body = json.loads(data)
        except ValueError:
            logger.debug("%s: not a telemetry sample", key)
            continue
        if not frames.wanted(name, robot) or not isinstance(body, dict):
            continue
        taken += 1
        if kind == keys.STATE:
            latest[name] = body
        elif kind == keys.LOOP:
            page.loop(name, body)
        elif kind == keys.FNN:
            page.fnn(name, body)
        elif kind == keys.EVENTS:
            page.event(name, body)
    now = time.monotonic()
    for name, body in latest.items():
        page.state(name, body, now)
    return taken


def pump(page: Page, inbox: Inbox, robot: str, stop: SignalFlags, *, rate: float,
         wait: float | None, ended: threading.Event | None = None) -> int:
    """Show what arrives, at most ``rate`` frames a second, until a signal (or no first
    sample within ``wait`` s; a recording's end, ``ended``, is said once, the page stays);
    returns the samples shown."""
    period = 1.0 / rate
    start = time.monotonic()
    shown = 0
    said = False
    while not stop.is_set():
        frame = time.monotonic()
        shown += show(page, _drain(inbox, period), robot)
        if wait is not None and not shown and time.monotonic() - start >= wait:
            break
        if ended is not None and ended.is_set() and inbox.empty() and not said:
            said = True
            print(f"wmmd view: the recording played to its end ({shown} samples shown); "
                  "the page stays up until SIGINT or SIGTERM", file=sys.stderr)
        stop.wait(max(0.0, frame + period - time.monotonic()))
    return shown


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _check_mcap(path: Path) -> None:
    """UsageError unless ``path`` is a file that starts as an MCAP file does."""
    try:
        with path.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise UsageError(f"--mcap {path}: {exc.strerror or exc}") from exc
    if head != MCAP_MAGIC:
        raise UsageError(f"--mcap {path}: not an MCAP file")


def run_view(args: argparse.Namespace) -> int:
    """Serve the live view of ``--robot`` (or a recording's) until SIGINT or SIGTERM."""
    stop = _stop_on_signals()  # first: a signal while the page starts is noticed
    if args.mcap is not None:
        _check_mcap(Path(args.mcap))
    opts = _options(args)  # a bad --robot or configuration: refused before anything opens
    page = _page(args)
    print(page.url, flush=True)
    inbox: Inbox = queue.SimpleQueue()
    start = time.monotonic()
    if args.mcap is not None:
        recording = Recording(Path(args.mcap), opts.robot, inbox)
        try:
            shown = pump(page, inbox, opts.robot, stop, rate=args.rate, wait=None,
                         ended=recording.ended)
        finally:
            recording.close()
        if not recording.count:
            print(f"wmmd view: {args.mcap} holds no sample of {keys.everything(opts.robot)}",
                  file=sys.stderr)
            return EXIT_NO_REPLY
        return EXIT_OK
    session, opts = _open(args)
    try:
        live = Live(session, opts.robot, inbox)
        try:
            shown = pump(page, inbox, opts.robot, stop, rate=args.rate, wait=args.wait)
        finally:
            live.close()
    finally:
        close(session)
    if not shown:
        _nothing_arrived("view", live.selector, opts, time.monotonic() - start)
        return EXIT_NO_REPLY
    return EXIT_OK


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``view`` on a ``wmmd`` sub-parser."""
    view = subparsers.add_parser(
        "view", help="a live view of the robot(s) in a web browser (the view extra)")
    view.add_argument("--port", type=port, default=DEFAULT_WEB_PORT,
                      help=f"the web page's port (default {DEFAULT_WEB_PORT})")
    view.add_argument("--grpc-port", type=port, default=DEFAULT_GRPC_PORT,
                      help=f"the data server's port, the page's source "
                           f"(default {DEFAULT_GRPC_PORT})")
    view.add_argument("--mcap", metavar="FILE",
                      help="play this recording (of wmmd record, or the daemon's own) instead "
                           "of the live telemetry")
    view.add_argument("--rate", type=_rate, metavar="HZ", default=DEFAULT_RATE_HZ,
                      help=f"frames a second at most (default {DEFAULT_RATE_HZ:g})")
    _add_wait(view, " (live only)")
    add_session_arguments(view)
    view.set_defaults(func=_guard(run_view))
