"""Every key expression wmmd uses, in one place. All live under ``wmm/<robot>/``."""

from __future__ import annotations

ROOT = "wmm"
KEY_PARTS = 3
"""Chunks of a concrete key split at its first two slashes: root, robot, rest."""

STATE = "state"
"""One sample per control cycle (see ``schema.state_payload``)."""
LOOP = "loop"
"""Loop timing and telemetry drops, once per ``stats_period_s``."""
FNN = "fnn"
"""Learning-core statistics, once per ``stats_period_s`` (controllers with ``stats()``)."""
DIAG = "diag"
"""The driver's diagnostics (the bus's counters, each drive's readings), once per
``stats_period_s``; drivers with none (MuJoCo) publish nothing."""
EVENTS = "events"
"""One sample per daemon state change or fault."""
ALIVE = "alive"
"""Liveliness token: present while the daemon's session is up."""
STATUS = "status"
"""Queryable: the daemon's status now."""
CMD = "cmd"
"""Queryable ``cmd/*``: one verb per last chunk."""

PUBLISHED = (STATE, LOOP, FNN, DIAG, EVENTS)
"""Keys the publisher thread puts samples on (the ones ``wmmd record`` writes)."""

VERBS = ("start", "stop", "estop", "reset", "move_joints", "base_velocity")
"""Command verbs, the last chunk of ``wmm/<robot>/cmd/<verb>``."""


def key(robot: str, name: str) -> str:
    """``wmm/<robot>/<name>``."""
    return f"{ROOT}/{robot}/{name}"


def cmd(robot: str, verb: str) -> str:
    """``wmm/<robot>/cmd/<verb>``."""
    return f"{ROOT}/{robot}/{CMD}/{verb}"


def cmd_all(robot: str) -> str:
    """The command queryable's key expression ``wmm/<robot>/cmd/*``."""
    return f"{ROOT}/{robot}/{CMD}/*"


def everything(robot: str) -> str:
    """Every key of one robot (``*`` for every robot): ``wmm/<robot>/**``."""
    return f"{ROOT}/{robot}/**"


def split(key_expr: str) -> tuple[str, str]:
    """(robot, rest) of a concrete key ``wmm/<robot>/<rest>``; raises ValueError otherwise."""
    parts = key_expr.split("/", KEY_PARTS - 1)
    if len(parts) != KEY_PARTS or parts[0] != ROOT:
        raise ValueError(f"not a wmm key: {key_expr!r}")
    return parts[1], parts[2]
