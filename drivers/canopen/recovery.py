"""Recovery: what one ``reset`` does after a latched fault, node by node (a pure plan).

:func:`plan` reads the nodes as supervision left them (boot-up frames counted, each node's
last NMT state, the heartbeats still lost) and decides, before anything is sent:

- **refused** while a cause persists: a heartbeat still lost from a node that did not boot
  again, or an NMT state no drive should report (the reset would enable a drive that is not
  there);
- **configured again** where a node booted since its configuration (it lost it: PDO
  mapping, heartbeat, stop-on-loss objects and gains are at their stored defaults): NMT
  pre-operational, the start-up's own SDO steps, NMT start;
- **started** where a node is stopped or pre-operational without having booted (an NMT
  command from elsewhere: its objects are kept, CiA 301 7.3.2): NMT start only;
- every other node is left alone (no SDO, no NMT).

The driver (:meth:`~drivers.canopen.backend.SocketCanDriver._reset_fault`) carries the plan
out and notes every step (``Driver.recovery``), then fault-resets and checks each drive.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from drivers.base import DriverError
from drivers.canopen.heartbeat import (
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
    describe,
)

RESTARTABLE = frozenset((NMT_STOPPED, NMT_PRE_OPERATIONAL))
"""NMT states a node keeps its configuration in, left by an NMT start."""


@dataclass(frozen=True)
class ResetPlan:
    """The nodes a reset sends anything to before the fault reset (node IDs, in order)."""

    reconfigure: tuple[int, ...] = ()
    """Booted since their configuration: configured again as at start-up."""
    restart: tuple[int, ...] = ()
    """Out of NMT operational without a boot: NMT start only."""


def plan(boots: Mapping[int, int], baseline: Mapping[int, int],
         nmt: Mapping[int, int | None], lost: Mapping[int, float],
         names: Mapping[int, str]) -> ResetPlan:
    """The reset's plan for the nodes ``names`` (node ID → joint): ``boots`` counted now
    and at the last configuration (``baseline``), each node's last NMT state (None: never
    heard), the silence (s) of each node whose heartbeat is lost. Raises DriverError
    ("cannot reset: ...") naming every node that refuses it."""
    rebooted = tuple(n for n in names if boots[n] > baseline[n])
    still_lost = [(n, age) for n, age in lost.items() if n not in rebooted]
    if still_lost:  # a rebooted node's heartbeat may be off until 0x1017 is written again
        raise DriverError("cannot reset: heartbeat still lost from " + ", ".join(
            f"node {n} ({names[n]}, {age * 1e3:.0f} ms)" for n, age in still_lost))
    restart = tuple(n for n in names if n not in rebooted and nmt[n] in RESTARTABLE)
    odd = [n for n in names
           if n not in rebooted and n not in restart and nmt[n] != NMT_OPERATIONAL]
    if odd:
        raise DriverError("cannot reset: " + "; ".join(
            f"node {n} ({names[n]}): {describe(nmt[n])} (0x1017 heartbeat)" for n in odd))
    return ResetPlan(rebooted, restart)
