"""The daemon as a service: notify, reload on SIGHUP, learned state.

:func:`attach_service` adds all of it to a built application (:mod:`wmmd.app`), before
``start()``; ``wmmd run`` (the command ``systemd/wmmd.service`` starts) calls it. Order
matters:

1. build the application; attach notify (cycle hook + event sink), the reloader (SIGHUP), the
   learned-state checkpointer (loads the saved state first): their threads start here;
2. :func:`wmmd.realtime.lock_memory` (``mlockall``, process-wide and slow), then
   ``daemon.start()`` (drives ACTIVE, HOLD); autostart only if configured (off for the service);
3. :func:`wmmd.realtime.apply` on the control (main) thread, *after* every helper thread
   started, so that only the control thread is real-time;
4. ``app.run()``: READY=1 from the first cycle, watchdog pings, STATUS per state change;
5. on SIGTERM/SIGINT: a controlled stop, STOPPING=1, the final checkpoint, exit 0.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from wmmd import realtime, systemd
from wmmd.app import Application
from wmmd.control.base import Learning
from wmmd.daemon import Daemon
from wmmd.options import WmmdConfig, load_config
from wmmd.records import Event
from wmmd.reload import ReloadOutcome, diff, plan_reload
from wmmd.signals import Flag, SignalFlags, Wakeup
from wmmd.statestore import Checkpointer, LoadResult, Persistable
from wmmd.statestore import attach as attach_state

logger = logging.getLogger(__name__)

class Reloader:
    """SIGHUP → re-read and validate off the control thread → apply at a cycle boundary.

    The signal handler only counts the signal and writes a wake-up byte
    (:class:`wmmd.signals.SignalFlags`); a helper thread, woken by it, loads and compares
    (requests that arrive while it reads are served by one reload: it reads the file as it
    is after them); :meth:`cycle_hook` (control thread, end of a cycle) takes the outcome,
    applies an accepted one through ``app.reconfigure(cfg, diff)`` and publishes an
    ``Event(kind="config")`` saying what happened and why."""

    def __init__(self, app: Application, path: Path, running: WmmdConfig,
                 checkpointer: Checkpointer | None = None,
                 adjust: Callable[[WmmdConfig], WmmdConfig] | None = None) -> None:
        """``adjust`` applies to every re-read file what the command line overrode at
        start (``wmmd run --listen …``), so that those keys compare equal."""
        self.app = app
        self.path = path
        self.running = running
        self._adjust = adjust or (lambda cfg: cfg)
        self.checkpointer = checkpointer
        self.outcomes: list[ReloadOutcome] = []
        self._wakeup = Wakeup()
        self._requested = Flag()  # request(): any thread
        self._closing = Flag()
        self._signals: SignalFlags | None = None
        self._results: queue.SimpleQueue[ReloadOutcome] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="wmmd-reload", daemon=True)
        self._thread.start()
        app.cycle_hooks.append(self.cycle_hook)

    def install_signal(self, signum: int = signal.SIGHUP) -> None:
        """Reload on ``signum`` (main thread only; the handler stays after :meth:`close`,
        waking nothing, so that a late SIGHUP does not end the process)."""
        self._signals = SignalFlags((signum,), wakeup=self._wakeup)

    def request(self) -> None:
        """Ask for a reload (any thread)."""
        self._requested.set()
        self._wakeup.set()

    def close(self) -> None:
        """End the helper thread (waits up to 5 s for a reload in progress)."""
        self._closing.set()
        self._wakeup.set()
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self._wakeup.close()

    def _run(self) -> None:
        realtime.demote_current_thread()
        while True:
            self._wakeup.wait()
            if self._closing.is_set():
                return
            signalled = self._signals is not None and self._signals.take() > 0
            if self._requested.is_set() or signalled:
                self._requested.clear()  # before reading: a later request reads again
                logger.info("reload requested: reading %s", self.path)
                self._results.put(plan_reload(self.path, self.running, self._load, diff))

    def _load(self, path: Path) -> WmmdConfig:
        return self._adjust(load_config(path))

    def cycle_hook(self) -> None:
        """Control thread: apply a reload outcome, if one is waiting."""
        try:
            outcome = self._results.get_nowait()
        except queue.Empty:
            return
        message = outcome.message
        if outcome.accepted:
            message = self._apply(outcome)
        applied = outcome.verdict in ("apply", "unchanged") and message == outcome.message
        (logger.info if applied else logger.warning)("%s", message)
        self.outcomes.append(dataclasses.replace(outcome, message=message))
        daemon = self.app.daemon
        snap = daemon.last_snapshot
        self.app.event_sinks(Event(snap.t if snap is not None else 0.0, "config",
                                   daemon.state.value, message))

    def _apply(self, outcome: ReloadOutcome) -> str:
        new: WmmdConfig = outcome.config
        assert outcome.diff is not None
        try:
            self.app.reconfigure(new, outcome.diff)
        except (ValueError, TypeError) as exc:
            return f"reload failed, configuration unchanged: {exc}"
        if self.checkpointer is not None and outcome.diff.touches("state.period_s"):
            self.checkpointer.period_ns = round(new.state.period_s * 1e9)
        self.running = new
        return outcome.message


@dataclass
class Service:
    """What :func:`attach_service` added; :meth:`close` after ``app.run`` returns."""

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
    """The learned state to persist: a learning controller's network (None otherwise)."""
    ctrl = daemon.controller
    return ctrl.fnn if isinstance(ctrl, Learning) else None


def attach_service(app: Application, cfg: WmmdConfig, path: Path,
                   env: dict[str, str] | None = None,
                   adjust: Callable[[WmmdConfig], WmmdConfig] | None = None) -> Service:
    """Attach notify, reload and learned state to ``app`` (main thread, before start)."""
    environ = dict(os.environ) if env is None else env
    daemon = app.daemon
    notifier = systemd.attach(app, environ)
    checkpointer = state_load = None
    source = learned_state_source(daemon)
    if cfg.state.enabled and source is not None:
        checkpointer, state_load = attach_state(app, source, cfg.state, environ)
    elif cfg.state.enabled:
        logger.info("learned state: controller %s has none to save", daemon.controller.name)
    reloader = Reloader(app, path, cfg, checkpointer, adjust)
    if threading.current_thread() is threading.main_thread():
        reloader.install_signal()
    return Service(notifier, reloader, checkpointer, state_load)

