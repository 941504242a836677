"""One fault from several nodes: what every node reports around the first finding.

An E-stop cuts every drive's power stage at once, and each drive reports it on its own:
its EMCY, then FAULT in the TPDO answering the next SYNC. The frames of eight drives may
straddle a cycle's end. The driver quick-stops every drive at the first finding (as for any
fault) and gathers here what the other nodes report until the end of the next cycle in which
every node not named yet answered its SYNC (at once when every node is named): normally the
cycle after the first finding, at most :data:`GATHER_CYCLES` cycles after it. Then the one
FaultEvent goes to the lifecycle: one FAULT naming every node and what each reported first.

Not thread-safe by itself: the driver holds its lock around every call.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from drivers.base import FaultEvent
from drivers.canopen.supervision import Finding, fault_event

logger = logging.getLogger(__name__)

GATHER_CYCLES = 3
"""Cycles after the first finding at most before the fault goes to the lifecycle, whatever
is still missing (a node whose TPDOs stay late: its loss or its state is the next fault)."""


@dataclass
class Gathering:
    """The findings (one per node, first seen first) and the bus's faults (no node) since
    the first, which came after cycle ``started`` (the cycle count then)."""

    started: int
    findings: dict[int, Finding] = field(default_factory=dict)
    others: list[FaultEvent] = field(default_factory=list)
    t: float | None = None
    """The first report's time (s, the driver's clock)."""

    def add(self, findings: Sequence[Finding], t: float) -> None:
        """Each node's first finding (later ones of a node already named are dropped)."""
        for f in findings:
            self.findings.setdefault(f.node_id, f)
        self._first(t)

    def add_event(self, event: FaultEvent) -> None:
        """A fault of the bus (a stall, send errors, bus-off), once per cause."""
        if all(e.cause != event.cause for e in self.others):
            self.others.append(event)
        self._first(event.t)

    def _first(self, t: float) -> None:
        if self.t is None:
            self.t = t

    def complete(self, cycles: int, answered: Iterable[int], nodes: Iterable[int]) -> bool:
        """Whether the gathering ends at the end of cycle ``cycles``: at once when every
        node is named, else a cycle after the first report in which every node not named
        answered its SYNC (``answered``: its TPDOs fresh), or :data:`GATHER_CYCLES` cycles
        after it."""
        nodes = list(nodes)
        if all(n in self.findings for n in nodes):
            return True
        if cycles <= self.started:
            return False
        if cycles - self.started >= GATHER_CYCLES:
            return True
        heard = set(answered)
        return all(n in self.findings or n in heard for n in nodes)

    def event(self, names: Mapping[int, str]) -> FaultEvent:
        """The one FaultEvent: the nodes' findings (:func:`fault_event`: the joint of a single
        node, else ""), then the bus's causes; the first finding's code, else the bus's."""
        t = 0.0 if self.t is None else self.t
        if not self.findings:
            first = self.others[0]
            if len(self.others) == 1:
                return first
            return FaultEvent("", "; ".join(e.cause for e in self.others), first.code, t,
                              frozenset().union(*(e.kinds for e in self.others)))
        nodes = fault_event(list(self.findings.values()), names, t)
        if not self.others:
            return nodes
        return FaultEvent("", "; ".join([nodes.cause, *(e.cause for e in self.others)]),
                          nodes.code, t, nodes.kinds.union(*(e.kinds for e in self.others)))
