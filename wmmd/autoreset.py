"""Automatic recovery: a reset the daemon asks for itself after a transient fault.

Off by default (``recovery.auto``). When on, a driver fault whose every kind is listed in
``recovery.transient`` (e.g. a heartbeat loss whose node comes back) is reset without the
operator: the first try ``delay_s`` after the fault, a failed one (its cause still there)
tried again after twice the wait, up to :data:`MAX_RETRY_S`; at most ``budget`` recoveries
within ``window_s``, after which the fault waits for the operator's ``reset``. Never after
an e-stop (it is not a kind that may be listed, and the daemon asks only in FAULT, never in
ESTOP), never for an unclassified fault or a safety violation. The recovered daemon holds;
a task is never resumed by itself.

:class:`AutoReset` is the policy only (no clock, no I/O): the daemon asks it once a cycle
in FAULT with the driver's fault and its own time, and tells it how each try ended.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from drivers.base import FaultEvent, FaultKind

MAX_RETRY_S = 60.0
"""The longest wait between two failed tries (s)."""


@dataclass(frozen=True)
class RecoveryOptions:
    """Automatic recovery from the faults configured as transient (docs/can.md)."""

    auto: bool = field(default=False, metadata={
        "doc": "reset a transient fault without the operator (never an e-stop)"})
    transient: tuple[str, ...] = field(default=("heartbeat", "reboot", "nmt"), metadata={
        "doc": "the fault kinds reset automatically (a fault of several kinds: only if every "
               "one is listed); kinds: " + ", ".join(k.value for k in FaultKind
                                                     if k is not FaultKind.ESTOP)})
    budget: int = field(default=3, metadata={
        "doc": "automatic recoveries at most within window_s; then the operator resets",
        "min": 1, "max": 100})
    window_s: float = field(default=600.0, metadata={
        "doc": "the window of the budget", "unit": "s", "min": 1.0, "max": 86400.0})
    delay_s: float = field(default=2.0, metadata={
        "doc": "wait after the fault before the first try (doubled after each failed try, "
               "up to 60 s)", "unit": "s", "min": 0.1, "max": 60.0})

    def __post_init__(self) -> None:
        known = {k.value for k in FaultKind}
        for kind in self.transient:
            if kind == FaultKind.ESTOP:
                raise ValueError("recovery.transient: an e-stop is never reset automatically")
            if kind not in known:
                raise ValueError(f"recovery.transient: unknown fault kind {kind!r}; one of "
                                 + ", ".join(sorted(known - {FaultKind.ESTOP.value})))


class AutoReset:
    """The policy of :class:`RecoveryOptions` over the daemon's time (s)."""

    def __init__(self, options: RecoveryOptions) -> None:
        self.options = options
        self._transient = frozenset(FaultKind(k) for k in options.transient)
        self._recovered: collections.deque[float] = collections.deque()
        self._fault: FaultEvent | None = None
        self._next = 0.0
        self._wait = options.delay_s
        self._attempts = 0
        self._refused = False

    def transient(self, fault: FaultEvent) -> bool:
        """Whether ``fault`` is one to reset automatically (every kind of it listed)."""
        return bool(fault.kinds) and fault.kinds <= self._transient

    def due(self, fault: FaultEvent, now: float) -> str | None:
        """Why to try a reset of ``fault`` at ``now`` (the event's reason), or None."""
        if not self.options.auto or not self.transient(fault):
            return None
        if fault is not self._fault:  # a new fault: the first try after the delay
            self._fault, self._attempts, self._refused = fault, 0, False
            self._wait = self.options.delay_s
            self._next = now + self._wait
        if now < self._next or self._spent(now):
            return None
        self._attempts += 1
        return (f"automatic reset (try {self._attempts}; {len(self._recovered) + 1} of "
                f"{self.options.budget} within {self.options.window_s:g} s): "
                f"{', '.join(sorted(fault.kinds))} is configured as transient")

    def refusal(self, fault: FaultEvent, now: float) -> str | None:
        """Once a fault: why no more tries come (the budget spent), else None."""
        if self._refused or fault is not self._fault or not self._spent(now):
            return None
        self._refused = True
        return (f"automatic recovery off for this fault: {len(self._recovered)} within the "
                f"last {self.options.window_s:g} s (recovery.budget {self.options.budget}): "
                "reset by hand")

    def tried(self, ok: bool, now: float) -> None:
        """How the try at ``now`` ended: a recovery counts against the budget; a failure
        doubles the wait (up to :data:`MAX_RETRY_S`)."""
        if ok:
            self._recovered.append(now)
            self._fault = None
            return
        self._wait = min(2 * self._wait, MAX_RETRY_S)
        self._next = now + self._wait

    def _spent(self, now: float) -> bool:
        while self._recovered and now - self._recovered[0] > self.options.window_s:
            self._recovered.popleft()
        return len(self._recovered) >= self.options.budget
