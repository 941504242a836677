"""Reload on SIGHUP: which configuration changes apply live, which need a restart.

:func:`diff` walks two configuration trees (frozen dataclasses) leaf by leaf and classifies
every changed key path with :data:`RULES` (longest matching prefix wins; a path no rule names
needs a restart, the safe default). :func:`plan_reload` loads and validates the new file and
returns a :class:`ReloadOutcome`: ``apply`` (only live changes), ``unchanged``, ``invalid``
(the file does not load: the running configuration stays) or ``restart`` (at least one change
needs a restart: nothing is applied, not even the live part).

Live changes are applied by the daemon at a cycle boundary (see ``Daemon.reconfigure`` in
docs/service.md); the file is read and validated here, off the control thread.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from wmmd.config import ConfigError

logger = logging.getLogger(__name__)

SHOWN_RESTARTS = 3
"""How many of the changes that need a restart a refused reload names."""
SHOWN_LIVE = 4
"""How many of the changes an applied reload names."""

RULES: tuple[tuple[str, bool], ...] = (
    # (key path prefix, applies live)
    ("backend", False),
    ("robot", False),  # joints, limits, model, geometry: the driver and model are built once
    ("mujoco", False),  # the simulated robot
    ("socketcan", False),  # the bus
    ("loop", False),  # period and statistics window
    ("loop.switch_interval_s", True),  # sys.setswitchinterval at a cycle boundary
    ("loop.gc_collect_every", True),
    ("controller", True),  # gains and thresholds (K_P, Λ and the network's shape: restart,
    # refused by LawController.retune)
    ("controller.kind", False),  # another controller is another object
    ("safety", True),  # supervisor thresholds and the violation policy
    ("recovery", False),  # the automatic-reset policy is built at start-up
    ("telemetry", False),  # the session: endpoints, mode, robot id, queue
    ("telemetry.commands.teleop_timeout_s", True),
    ("autostart", True),  # only read at start-up: no effect until the next start
    ("laps", True),  # likewise
    ("task", True),  # likewise
    ("tasks", False),  # task plans are built (the open-door task planned) at start-up
    ("realtime", False),  # applied once, before the loop
    ("state", False),
    ("state.period_s", True),  # checkpoint cadence
)
"""Key path prefixes and whether a change under them can apply at a cycle boundary."""


def is_live(path: str) -> bool:
    """True when a change at key ``path`` can apply at a cycle boundary (longest prefix)."""
    best, live = -1, False
    for prefix, rule_live in RULES:
        if (path == prefix or path.startswith((prefix + ".", prefix + "["))) and \
                len(prefix) > best:
            best, live = len(prefix), rule_live
    return live


@dataclass(frozen=True)
class Change:
    """One changed leaf: key path, old and new value, and whether it applies live."""

    path: str
    old: Any
    new: Any
    live: bool

    def __str__(self) -> str:
        return f"{self.path}: {self.old!r} -> {self.new!r}"


@dataclass(frozen=True)
class ConfigDiff:
    """Every changed leaf between two configurations."""

    changes: tuple[Change, ...]

    @property
    def live(self) -> tuple[Change, ...]:
        """Changes that can apply at a cycle boundary."""
        return tuple(c for c in self.changes if c.live)

    @property
    def restart(self) -> tuple[Change, ...]:
        """Changes that need a restart."""
        return tuple(c for c in self.changes if not c.live)

    @property
    def applicable(self) -> bool:
        """True when nothing needs a restart."""
        return not self.restart

    def sections(self) -> frozenset[str]:
        """Top-level sections touched (``controller``, ``safety`` …)."""
        return frozenset(c.path.split(".", 1)[0].split("[", 1)[0] for c in self.changes)

    def touches(self, prefix: str) -> bool:
        """True when some change is at or under ``prefix``."""
        return any(c.path == prefix or c.path.startswith((prefix + ".", prefix + "["))
                   for c in self.changes)


def diff(old: Any, new: Any, prefix: str = "") -> ConfigDiff:
    """The changed leaves between two configuration trees of the same type; key paths
    start with ``prefix`` (for a section diffed on its own, e.g. ``realtime``)."""
    out: list[Change] = []
    _walk(old, new, prefix, out)
    return ConfigDiff(tuple(out))


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _walk(old: Any, new: Any, path: str, out: list[Change]) -> None:
    if dataclasses.is_dataclass(old) and type(old) is type(new):
        for f in dataclasses.fields(old):
            if f.init:
                _walk(getattr(old, f.name), getattr(new, f.name), _join(path, f.name), out)
    elif isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new), key=str):
            sub = _join(path, str(key))
            if key not in old or key not in new:
                out.append(Change(sub, old.get(key), new.get(key), is_live(sub)))
            else:
                _walk(old[key], new[key], sub, out)
    elif isinstance(old, tuple) and isinstance(new, tuple) and len(old) == len(new) and any(
            dataclasses.is_dataclass(v) or isinstance(v, dict) for v in old):
        for i, (a, b) in enumerate(zip(old, new, strict=True)):
            _walk(a, b, f"{path}[{i}]", out)
    elif old != new:
        out.append(Change(path, old, new, is_live(path)))


Verdict = Literal["apply", "unchanged", "invalid", "restart"]


@dataclass(frozen=True)
class ReloadOutcome:
    """What a reload decided, with the new configuration when it is to be applied."""

    verdict: Verdict
    message: str
    diff: ConfigDiff | None = None
    config: Any = None

    @property
    def accepted(self) -> bool:
        """True when the daemon must apply ``config`` at the next cycle boundary."""
        return self.verdict == "apply"


def plan_reload(path: Path, running: Any, load: Callable[[Path], Any],
                compare: Callable[[Any, Any], ConfigDiff] = diff) -> ReloadOutcome:
    """Load ``path`` with ``load`` (raising ConfigError), ``compare`` it with ``running``.

    Never raises for a bad file: the outcome says why and the caller keeps ``running``."""
    try:
        new = load(path)
    except ConfigError as exc:
        return ReloadOutcome("invalid", f"reload refused, configuration unchanged: {exc}")
    d = compare(running, new)
    if not d.changes:
        return ReloadOutcome("unchanged", f"reload: {path} has no changes", d)
    if not d.applicable:
        return ReloadOutcome(
            "restart", f"reload refused, configuration unchanged: needs a restart: "
            f"{_listed(d.restart, SHOWN_RESTARTS)}", d)
    return ReloadOutcome("apply", f"reload: applying {len(d.live)} change(s): "
                         f"{_listed(d.live, SHOWN_LIVE)}", d, new)


def _listed(changes: Sequence[object], most: int) -> str:
    """The first ``most`` of ``changes``, then how many more there are."""
    more = f" (+{len(changes) - most} more)" if len(changes) > most else ""
    return "; ".join(str(c) for c in changes[:most]) + more
