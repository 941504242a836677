"""Learned state that survives restarts and crashes.

Layout of the state directory (``$STATE_DIRECTORY`` from systemd's ``StateDirectory=``, else
``state.directory``)::

    fnn.state                      the newest checkpoint (wmmd.fnn.persist format)
    fnn.state.prev                 the checkpoint before it (a hard link to the old file)
    fnn.state.mismatch-<UTC time>  a file set aside: another robot or network shape
    fnn.state.corrupt-<UTC time>   a file set aside: unreadable (never written by us whole)

A save first hard-links the current file to ``.prev`` (atomic rename of the link), then
writes the new file with :func:`wmmd.fnn.persist.write` (temp file, fsync, rename, directory
fsync): at every instant ``fnn.state`` is a whole old or new file and ``.prev`` a whole older
one. A ``kill -9`` at any moment leaves at most a ``.fnn.state.*.tmp`` or the link
``.fnn.state.prev.link``, removed at the next open.

The control thread never touches the disk: :class:`Checkpointer` runs as a cycle hook that,
when a checkpoint is due, asks the source for a *copy* of its state
(:meth:`Persistable.export_state`) and drops it in a one-slot mailbox; a saver thread writes
it. A checkpoint not yet written when the next one is due is replaced (newest wins).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

from wmmd.fnn import persist
from wmmd.fnn.persist import FnnStateError
from wmmd.realtime import demote_current_thread

if TYPE_CHECKING:
    from wmmd.fnn.network import Array

logger = logging.getLogger(__name__)

STATE_FILE = "fnn.state"
PREVIOUS_SUFFIX = ".prev"


@dataclass(frozen=True)
class StateOptions:
    """Where and how often the learned state is saved."""

    enabled: bool = field(default=False, metadata={
        "doc": "save the learned state periodically and at stop; load it at start"})
    directory: str = field(default="/var/lib/wmmd", metadata={
        "doc": "state directory when $STATE_DIRECTORY (systemd StateDirectory=) is unset"})
    period_s: float = field(default=60.0, metadata={
        "doc": "checkpoint period of the running daemon (0: only at stop)", "unit": "s",
        "min": 0.0})


class Persistable(Protocol):
    """What owns learned state (:class:`wmmd.fnn.model.Fnn` implements it).

    ``export_state`` runs on the control thread: it must return *copies* quickly and never
    touch the disk. ``import_state`` runs before the loop and raises FnnStateError, leaving
    the state unchanged, when the saved state does not fit (robot model, network shape)."""

    def export_state(self) -> tuple[dict[str, Any], dict[str, Array]]: ...

    def import_state(self, header: Mapping[str, Any], arrays: Mapping[str, Array]) -> None: ...


def state_directory(options: StateOptions, env: Mapping[str, str] | None = None) -> Path:
    """``$STATE_DIRECTORY`` (its first entry) when systemd set it, else the configured one."""
    env = os.environ if env is None else env
    value = env.get("STATE_DIRECTORY", "")
    return Path(value.split(":")[0]) if value else Path(options.directory)


LoadStatus = Literal["loaded", "loaded-previous", "fresh", "set-aside"]


@dataclass(frozen=True)
class LoadResult:
    """What :meth:`StateStore.load_into` did."""

    status: LoadStatus
    message: str
    path: Path | None = None
    set_aside: tuple[Path, ...] = ()


def _stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


class StateStore:
    """The state files in one directory (created when missing)."""

    def __init__(self, directory: Path, name: str = STATE_FILE) -> None:
        self.directory = Path(directory)
        self.path = self.directory / name
        self.previous = self.directory / (name + PREVIOUS_SUFFIX)
        self.saves = 0

    def open(self) -> None:
        """Create the directory and remove the temp files a killed writer left behind."""
        self.directory.mkdir(parents=True, exist_ok=True)
        stale = [*self.directory.glob(f".{self.path.name}.*.tmp"), self._link]
        for path in stale:
            if path.exists():
                logger.info("removing %s left by an interrupted save", path)
                path.unlink(missing_ok=True)

    @property
    def _link(self) -> Path:
        """The new hard link to the current file, renamed to ``.prev`` by a save."""
        return self.directory / f".{self.previous.name}.link"

    def save(self, header: dict[str, Any], arrays: Mapping[str, Array]) -> None:
        """Keep the current file as ``.prev``, then write the new one atomically."""
        if self.path.exists():
            link = self._link
            link.unlink(missing_ok=True)
            os.link(self.path, link)
            os.replace(link, self.previous)
        persist.write(self.path, header, dict(arrays))
        self.saves += 1

    def read(self) -> tuple[Path, dict[str, Any], dict[str, Array]]:
        """The newest readable file: current, else previous (FnnStateError if neither)."""
        errors: list[str] = []
        for candidate in (self.path, self.previous):
            if not candidate.exists():
                continue
            try:
                header, arrays = persist.read(candidate)
            except FnnStateError as exc:
                errors.append(str(exc))
                continue
            return candidate, header, arrays
        raise FnnStateError("; ".join(errors) or f"no state in {self.directory}")

    def set_aside(self, path: Path, why: str) -> Path:
        """Rename ``path`` to ``<path>.<why>-<UTC time>``; the new name."""
        target = path.with_name(f"{path.name}.{why}-{_stamp()}")
        n = 1
        while target.exists():
            n += 1
            target = path.with_name(f"{path.name}.{why}-{_stamp()}-{n}")
        os.replace(path, target)
        return target

    def load_into(self, target: Persistable) -> LoadResult:
        """Load the newest good file into ``target``; on a mismatch (other robot model or
        network shape) or corrupt files, set them aside with a warning: fresh start."""
        self.open()
        aside: list[Path] = []
        for candidate, label in ((self.path, "loaded"), (self.previous, "loaded-previous")):
            if not candidate.exists():
                continue
            try:
                header, arrays = persist.read(candidate)
            except FnnStateError as exc:
                moved = self.set_aside(candidate, "corrupt")
                logger.warning("learned state %s unreadable (%s); set aside as %s",
                               candidate, exc, moved.name)
                aside.append(moved)
                continue
            try:
                target.import_state(header, arrays)
            except FnnStateError as exc:
                mismatched = [self.set_aside(p, "mismatch")
                              for p in (self.path, self.previous) if p.exists()]
                aside.extend(mismatched)
                msg = (f"learned state {candidate} does not match this robot/network ({exc}); "
                       f"set aside as {', '.join(p.name for p in mismatched)}; fresh start")
                logger.warning("%s", msg)
                return LoadResult("set-aside", msg, candidate, tuple(aside))
            status: LoadStatus = label  # type: ignore[assignment]
            msg = f"learned state loaded from {candidate}"
            logger.info("%s", msg)
            return LoadResult(status, msg, candidate, tuple(aside))
        if aside:
            return LoadResult("set-aside", "no readable learned state; fresh start", None,
                              tuple(aside))
        return LoadResult("fresh", f"no learned state in {self.directory}; fresh start")

    def files(self) -> list[Path]:
        """Every state-related file in the directory, sorted."""
        if not self.directory.is_dir():
            return []
        return sorted(p for p in self.directory.iterdir()
                      if p.name.startswith(self.path.name) and not p.name.endswith(".tmp"))


class Checkpointer:
    """Periodic and final checkpoints written by a saver thread.

    ``cycle_hook`` (control thread) costs one clock comparison per cycle, and one
    ``export_state`` (copies) when a checkpoint is due every ``period_s`` (0: only at stop).
    ``clock`` returns monotonic ns."""

    def __init__(self, store: StateStore, source: Persistable, period_s: float,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.store = store
        self.source = source
        self.period_ns = round(period_s * 1e9)
        self.clock = clock
        self.written = 0
        self.superseded = 0
        self.failures = 0
        self.last_error = ""
        self._slot: tuple[dict[str, Any], dict[str, Array]] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._closing = False
        self._idle = threading.Event()
        self._idle.set()
        self._next = clock() + self.period_ns if self.period_ns else None
        self._thread = threading.Thread(target=self._run, name="wmmd-state-saver", daemon=True)
        self._thread.start()

    def cycle_hook(self) -> None:
        """Control thread: hand over a copy of the state when a checkpoint is due."""
        if self._next is None:
            return
        now = self.clock()
        if now < self._next:
            return
        self._next = now + self.period_ns
        self.submit(self.source.export_state())

    def submit(self, state: tuple[dict[str, Any], dict[str, Array]]) -> None:
        """Queue ``state`` for the saver thread (replaces one not yet written); no I/O."""
        with self._lock:
            if self._slot is not None:
                self.superseded += 1
            self._slot = state
            self._idle.clear()
            self._wake.notify()

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything submitted is written (s); True when idle."""
        return self._idle.wait(timeout)

    def close(self, final: bool = True, timeout: float = 30.0) -> None:
        """Submit a final checkpoint (at stop), write it, end the saver thread."""
        if final:
            self.submit(self.source.export_state())
        with self._lock:
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout)
        if self._thread.is_alive():
            logger.error("state saver did not finish within %.0f s", timeout)

    def _run(self) -> None:
        demote_current_thread()
        while True:
            with self._lock:
                while self._slot is None and not self._closing:
                    self._wake.wait()
                state, self._slot = self._slot, None
                if state is None:
                    self._idle.set()
                    return
            try:
                self.store.save(*state)
                self.written += 1
            except (OSError, ValueError) as exc:
                self.failures += 1
                self.last_error = str(exc)
                logger.error("checkpoint to %s failed: %s", self.store.path, exc)
            with self._lock:
                if self._slot is None:
                    self._idle.set()


def attach(app: Any, source: Persistable, options: StateOptions,
           env: Mapping[str, str] | None = None) -> tuple[Checkpointer, LoadResult]:
    """Load the saved state into ``source`` and add a checkpointing cycle hook to ``app``
    (the application, :mod:`wmmd.app`; call before ``app.run``, ``close()`` on the
    result after it)."""
    store = StateStore(state_directory(options, env))
    result = store.load_into(source)
    checkpointer = Checkpointer(store, source, options.period_s)
    app.cycle_hooks.append(checkpointer.cycle_hook)
    return checkpointer, result
