"""Supervision: a pure function from one cycle's frames to the fault they show.

Input: every heartbeat frame and EMCY received since the last cycle, the statuswords
decoded in this cycle, each node's silence, and what the driver expects (supervising at
all; every drive in Operation Enabled). Output: the findings, one per failing node, which
:func:`fault_event` joins into one FaultEvent naming every node (the driver gathers a
cycle's more of them first: :mod:`~drivers.canopen.gather`). No clock is read here and
nothing is stored: the caller passes the time.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from drivers.base import FaultEvent, FaultKind
from drivers.canopen import cia402
from drivers.canopen.cia402 import State
from drivers.canopen.emcy import Emcy
from drivers.canopen.heartbeat import (
    NMT_BOOTUP,
    NMT_OPERATIONAL,
    HeartbeatFrame,
    state_name,
)

HEARTBEAT_ERROR = 0x8130
"""Code of a heartbeat-loss finding (the CiA 301 EMCY code for it)."""


@dataclass(frozen=True, slots=True)
class Expectations:
    """What the driver expects of the drives in this cycle."""

    supervising: bool
    """Start-up done and no fault latched: any finding is a fault."""
    enabled: bool
    """Every drive should be in Operation Enabled (ACTIVE, not during the driver's own
    state walks): leaving it is a fault."""
    heartbeat_timeout: float
    """s of silence after which a node is lost."""


@dataclass(frozen=True, slots=True)
class CycleFrames:
    """What one cycle saw (times monotonic, s)."""

    now: float
    """The reference time of the silences (the newest frame processed, or now)."""
    last_heard: Mapping[int, float]
    """Per node, when its newest heartbeat arrived (or supervision began)."""
    heartbeats: Sequence[HeartbeatFrame] = ()
    emcys: Sequence[Emcy] = ()
    statuswords: Mapping[int, int] = field(default_factory=dict)
    """Per node, the statusword decoded in this cycle (nodes without a new one absent)."""


@dataclass(frozen=True, slots=True)
class Finding:
    """One node's fault: its ID, why, and a code (EMCY code, NMT state or statusword)."""

    node_id: int
    cause: str
    code: int
    kind: FaultKind


@dataclass(frozen=True, slots=True)
class Verdict:
    """The findings (at most one per node, first seen first) and the warnings to log."""

    findings: tuple[Finding, ...] = ()
    warnings: tuple[str, ...] = ()


def supervise(frames: CycleFrames, expect: Expectations,
              names: Mapping[int, str]) -> Verdict:
    """The cycle's findings: a node lost, a boot-up frame or an NMT state other than
    operational, a fault EMCY, a drive in FAULT, a drive out of Operation Enabled while
    ``expect.enabled``. ``names``: the joint of every node ID."""
    if not expect.supervising:
        return Verdict()
    found: list[Finding] = list(silent(frames.last_heard, frames.now,
                                       expect.heartbeat_timeout, names))
    found += _nmt(frames.heartbeats, names)
    warnings = []
    for e in frames.emcys:
        if e.is_fault:
            found.append(Finding(e.node_id, e.describe(), e.code, FaultKind.EMCY))
        else:
            warnings.append(e.describe())
    for node_id, sw in frames.statuswords.items():
        finding = _drive_state(node_id, names[node_id], sw, expect.enabled)
        if finding is not None:
            found.append(finding)
    first: dict[int, Finding] = {}
    for f in found:
        first.setdefault(f.node_id, f)
    return Verdict(tuple(first.values()), tuple(warnings))


BEHIND_LIMIT = 10.0
"""Timeouts the receiving thread may be behind the bus before its lateness counts as
silence: a receiver that is stuck, or never catches up, loses every node."""


def reference_time(now: float, latest: float, timeout: float,
                   backlog: Callable[[], bool]) -> float:
    """The time silences are measured to (monotonic s): ``latest``, the newest frame the
    receiving thread processed, while frames arrive; ``now`` once nothing arrived for
    ``timeout``, unless ``backlog()`` says frames still wait in the socket (the receiving
    thread is behind on a loaded machine: the bus is not silent), and then at most
    :data:`BEHIND_LIMIT` timeouts behind ``now``."""
    if now - latest <= timeout:
        return latest
    if backlog():
        return max(latest, now - BEHIND_LIMIT * timeout)
    return now


def sample(reference: Callable[[], float],
           last_heard: Callable[[], Mapping[int, float]]) -> tuple[float, Mapping[int, float]]:
    """The reference time (s), then the nodes' last heartbeats (s), read in that order: a
    thread preempted between the two reads then sees heartbeats newer than the reference,
    never a reference newer than the heartbeats it holds. The other order named every node
    lost after a preemption longer than the heartbeat timeout (5 of 8 in a loaded UML guest,
    "none for 1008 ms", their heartbeats on the wire every 100 ms)."""
    now = reference()
    return now, last_heard()


def silences(last_heard: Mapping[int, float], now: float, timeout: float) -> dict[int, float]:
    """Per node whose last heartbeat is more than ``timeout`` s before ``now``, its
    silence in s."""
    return {n: now - last for n, last in last_heard.items() if now - last > timeout}


def silent(last_heard: Mapping[int, float], now: float, timeout: float,
           names: Mapping[int, str]) -> list[Finding]:
    """A finding per node silent for more than ``timeout`` s at ``now``."""
    return [Finding(n, f"node {n} ({names[n]}): heartbeat lost (none for {age * 1e3:.0f} ms)",
                    HEARTBEAT_ERROR, FaultKind.HEARTBEAT)
            for n, age in silences(last_heard, now, timeout).items()]


def _nmt(heartbeats: Sequence[HeartbeatFrame], names: Mapping[int, str]) -> list[Finding]:
    out = []
    for hb in heartbeats:
        if hb.node_id not in names:
            continue
        who = f"node {hb.node_id} ({names[hb.node_id]})"
        if hb.state == NMT_BOOTUP:
            out.append(Finding(hb.node_id, f"{who}: booted (boot-up heartbeat): its "
                                           "configuration is lost", hb.state, FaultKind.REBOOT))
        elif hb.state != NMT_OPERATIONAL:
            out.append(Finding(hb.node_id, f"{who}: left NMT operational (now "
                                           f"{state_name(hb.state)})",
                               hb.state, FaultKind.NMT))
    return out


def _drive_state(node_id: int, name: str, statusword: int, enabled: bool) -> Finding | None:
    state = cia402.decode(statusword)
    who = f"node {node_id} ({name})"
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        return Finding(node_id, f"{who}: drive reports FAULT (0x6041 statusword "
                                f"0x{statusword:04X})", statusword, FaultKind.DRIVE)
    if enabled and state is not State.OPERATION_ENABLED:
        return Finding(node_id, f"{who}: left Operation Enabled, now {state.value} "
                                f"(0x6041 statusword 0x{statusword:04X})", statusword,
                       FaultKind.DRIVE)
    return None


def fault_event(findings: Sequence[Finding], names: Mapping[int, str], t: float) -> FaultEvent:
    """One FaultEvent for every finding: the causes joined (each names its node), the
    first's code; the joint of the node when there is one, "" for several."""
    nodes = {f.node_id for f in findings}
    joint = names[findings[0].node_id] if len(nodes) == 1 else ""
    return FaultEvent(joint, "; ".join(f.cause for f in findings), findings[0].code, t,
                      frozenset(f.kind for f in findings))
