"""The daemon as a service: notify, real-time settings, reload on SIGHUP, learned state.

:func:`attach_service` adds all of it to a built daemon; :func:`main` (``python -m
wmmd.service --config FILE``) is the service's run sequence, the one ``systemd/wmmd.service``
starts: ``wmmd run`` plus these pieces. Order matters:

1. build the daemon; attach notify (cycle hook + event sink), the reloader (SIGHUP), the
   learned-state checkpointer (loads the saved state first) — their threads start here;
2. ``daemon.start()`` (drives ACTIVE, HOLD); autostart only if configured (off for the service);
3. :func:`wmmd.realtime.apply` on the control (main) thread, *after* every helper thread
   started, so that only the control thread is real-time;
4. ``daemon.run()``: READY=1 from the first cycle, watchdog pings, STATUS per state change;
5. on SIGTERM/SIGINT: a controlled stop, STOPPING=1, the final checkpoint, exit 0.

The configuration file may carry the ``realtime:`` and ``state:`` sections even while
:class:`wmmd.options.WmmdConfig` does not declare them (:func:`load_service_config` splits
them off); once it does, they are read from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import queue
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from wmmd import realtime, systemd
from wmmd.config import ConfigError, build, digest, load_yaml
from wmmd.daemon import Daemon
from wmmd.fnn.model import Fnn
from wmmd.options import WmmdConfig
from wmmd.realtime import RealtimeOptions
from wmmd.records import Event
from wmmd.reload import ConfigDiff, ReloadOutcome, diff, plan_reload
from wmmd.statestore import Checkpointer, FnnState, LoadResult, Persistable, StateOptions
from wmmd.statestore import attach as attach_state

logger = logging.getLogger(__name__)

SERVICE_SECTIONS: dict[str, type[Any]] = {"realtime": RealtimeOptions, "state": StateOptions}


@dataclass(frozen=True)
class ServiceConfig:
    """The daemon's configuration and the service's own sections."""

    wmmd: WmmdConfig
    realtime: RealtimeOptions
    state: StateOptions


def _merge(base: Any, over: Any) -> Any:
    """``over`` laid onto ``base``: mappings merge key by key, anything else replaces."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for key, value in over.items():
            out[key] = _merge(base.get(key), value) if key in base else value
        return out
    return over


def load_service_data(path: Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The YAML mapping of ``path`` with its ``base:`` file (relative to ``path``'s
    directory) merged underneath, recursively (ConfigError on a cycle or a bad file)."""
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(str(path), "", f"got {data!r}, expected a mapping")
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(str(path), "base", f"got {base!r}, expected a file name")
    base_path = (path.parent / base).resolve()
    if base_path in _seen or base_path == path.resolve():
        raise ConfigError(str(path), "base", f"{base_path} includes itself")
    merged: dict[str, Any] = _merge(load_service_data(base_path, (*_seen, path.resolve())),
                                    data)
    return merged


def load_service_config(path: Path) -> ServiceConfig:
    """Load ``path``: the daemon's tree plus ``realtime:`` and ``state:`` (ConfigError).

    ``base: FILE`` names a configuration the file only overrides (the service's file is the
    robot's configuration with autostart off, real-time on and the learned state saved)."""
    data = load_service_data(path)
    declared = {f.name for f in dataclasses.fields(WmmdConfig)}
    rest = dict(data)
    sections = {name: build(cls, rest.pop(name, None), str(path), name)
                for name, cls in SERVICE_SECTIONS.items() if name not in declared}
    from wmmd.options import _cross_check

    cfg = build(WmmdConfig, rest, str(path))
    _cross_check(cfg, str(path))
    object.__setattr__(cfg, "source", str(path))
    object.__setattr__(cfg, "digest", digest(data))
    rt = sections.get("realtime") or getattr(cfg, "realtime", RealtimeOptions())
    st = sections.get("state") or getattr(cfg, "state", StateOptions())
    assert isinstance(rt, RealtimeOptions) and isinstance(st, StateOptions)
    return ServiceConfig(cfg, rt, st)


def service_diff(old: ServiceConfig, new: ServiceConfig) -> ConfigDiff:
    """Changed leaves of the daemon's tree and of the service sections, one key space."""
    changes = diff(old.wmmd, new.wmmd).changes
    if "realtime" not in {f.name for f in dataclasses.fields(WmmdConfig)}:
        changes += diff(old.realtime, new.realtime, "realtime").changes
        changes += diff(old.state, new.state, "state").changes
    return ConfigDiff(changes)


class Reloader:
    """SIGHUP → re-read and validate off the control thread → apply at a cycle boundary.

    The signal handler only enqueues (``SimpleQueue.put`` is reentrant); a helper thread loads
    and compares; :meth:`cycle_hook` (control thread, end of a cycle) takes the outcome,
    applies an accepted one through ``daemon.reconfigure(cfg, diff)`` and publishes an
    ``Event(kind="config")`` saying what happened and why."""

    def __init__(self, daemon: Daemon, path: Path, running: ServiceConfig,
                 checkpointer: Checkpointer | None = None) -> None:
        self.daemon = daemon
        self.path = path
        self.running = running
        self.checkpointer = checkpointer
        self.outcomes: list[ReloadOutcome] = []
        self._requests: queue.SimpleQueue[int] = queue.SimpleQueue()
        self._results: queue.SimpleQueue[ReloadOutcome] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="wmmd-reload", daemon=True)
        self._thread.start()
        daemon.cycle_hooks.append(self.cycle_hook)

    def install_signal(self, signum: int = signal.SIGHUP) -> None:
        """Reload on ``signum`` (main thread only)."""
        signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self._requests.put(signum)

    def request(self) -> None:
        """Ask for a reload (any thread)."""
        self._requests.put(0)

    def close(self) -> None:
        """End the helper thread."""
        self._requests.put(-1)
        self._thread.join(5.0)

    def _run(self) -> None:
        realtime.demote_current_thread()
        while self._requests.get() >= 0:
            logger.info("reload requested: reading %s", self.path)
            self._results.put(plan_reload(self.path, self.running, load_service_config,
                                          service_diff))

    def cycle_hook(self) -> None:
        """Control thread: apply a reload outcome, if one is waiting."""
        try:
            outcome = self._results.get_nowait()
        except queue.Empty:
            return
        message = outcome.message
        if outcome.accepted:
            message = self._apply(outcome)
        (logger.info if outcome.verdict in ("apply", "unchanged") else logger.warning)(
            "%s", message)
        self.outcomes.append(dataclasses.replace(outcome, message=message))
        snap = getattr(self.daemon, "_snap", None)
        event = Event(snap.t if snap is not None else 0.0, "config", self.daemon.state.value,
                      message)
        for sink in self.daemon.event_sinks:
            sink(event)

    def _apply(self, outcome: ReloadOutcome) -> str:
        new: ServiceConfig = outcome.config
        assert outcome.diff is not None
        reconfigure = getattr(self.daemon, "reconfigure", None)
        if reconfigure is None:
            return ("reload refused, configuration unchanged: this daemon cannot apply "
                    "changes live (no Daemon.reconfigure)")
        try:
            reconfigure(new.wmmd, outcome.diff)
        except (ValueError, TypeError) as exc:
            return f"reload failed, configuration unchanged: {exc}"
        if self.checkpointer is not None and outcome.diff.touches("state.period_s"):
            self.checkpointer.period_ns = round(new.state.period_s * 1e9)
        self.running = new
        return outcome.message


@dataclass
class Service:
    """What :func:`attach_service` added; :meth:`close` after ``daemon.run`` returns."""

    notifier: systemd.DaemonNotifier
    reloader: Reloader
    checkpointer: Checkpointer | None = None
    state_load: LoadResult | None = None

    def close(self) -> None:
        """STOPPING=1, final checkpoint, helper threads ended, notify socket closed."""
        self.notifier.stopping()
        if self.checkpointer is not None:
            self.checkpointer.close(final=True)
        self.reloader.close()
        self.notifier.close()


def learned_state_source(daemon: Daemon) -> Persistable | None:
    """The daemon part that owns learned state (the controller, when it persists)."""
    ctrl = daemon.controller
    if hasattr(ctrl, "export_state") and hasattr(ctrl, "import_state"):
        return ctrl  # type: ignore[return-value]
    fnn = getattr(ctrl, "fnn", None)  # the FNN-EKF tracking controller's network
    if isinstance(fnn, Fnn):
        return FnnState(fnn)
    return None


def attach_service(daemon: Daemon, cfg: ServiceConfig, path: Path,
                   env: dict[str, str] | None = None) -> Service:
    """Attach notify, reload and learned state to ``daemon`` (main thread, before start)."""
    environ = dict(os.environ) if env is None else env
    notifier = systemd.attach(daemon, environ)
    checkpointer = state_load = None
    source = learned_state_source(daemon)
    if cfg.state.enabled and source is not None:
        checkpointer, state_load = attach_state(daemon, source, cfg.state, environ)
    elif cfg.state.enabled:
        logger.info("learned state: controller %s has none to save",
                    getattr(daemon.controller, "name", type(daemon.controller).__name__))
    reloader = Reloader(daemon, path, cfg, checkpointer)
    if threading.current_thread() is threading.main_thread():
        reloader.install_signal()
    return Service(notifier, reloader, checkpointer, state_load)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m wmmd.service --config FILE [--duration S] [--lockstep]``."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    parser = argparse.ArgumentParser(prog="python -m wmmd.service", description=__doc__)
    parser.add_argument("--config", required=True, help="service configuration file")
    parser.add_argument("--duration", type=float, help="stop after this many seconds (s)")
    parser.add_argument("--lockstep", action="store_true")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from wmmd.build import build_daemon
    from wmmd.summary import format_summary, summarize

    path = Path(args.config)
    try:
        cfg = load_service_config(path)
    except ConfigError as exc:
        print(f"wmmd: configuration error: {exc}", file=sys.stderr)
        return 2
    daemon = build_daemon(cfg.wmmd, lockstep=args.lockstep)

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        daemon.request_shutdown()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    service = attach_service(daemon, cfg, path)
    telemetry = None
    try:
        if cfg.wmmd.telemetry.enabled:
            from wmmd.telemetry.service import start as start_telemetry

            telemetry = start_telemetry(daemon, cfg.wmmd)
        daemon.start()
        if cfg.wmmd.autostart:
            from wmmd.daemon import StartTask

            daemon.submit(StartTask(cfg.wmmd.task))
        realtime.apply(cfg.realtime)
        logger.info("running %s (%s), pid %d", path, cfg.wmmd.backend, os.getpid())
        daemon.run(duration=args.duration)
    finally:
        service.notifier.stopping()
        daemon.close()
        service.close()
        if telemetry is not None:
            telemetry.close()
    print(format_summary(summarize(daemon)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
