"""An LWA4 module's detailed error, 0x200B ``error_details``, read once after it reports
FAULT (docs/can.md, "Diagnostics channel"): what the channel asks for and what it made of
each answer. Pure bookkeeping; the channel (:mod:`~drivers.canopen.diagnostics`) sends.

SCHUNK's device file names sub 1 ``detail`` REAL32, sub 2 ``file`` VISIBLE_STRING and sub 3
``line`` UNSIGNED16, all ro. Subs 1 and 3 are one expedited upload each; sub 2, a string, is
a segmented upload (several exchanges) and is not read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

ERROR_DETAILS = 0x200B


@dataclass(frozen=True, slots=True)
class Member:
    """One sub of 0x200B the channel reads: its name, (index, sub), size in bytes and the
    struct format of its value."""

    name: str
    obj: tuple[int, int]
    size: int
    fmt: str

    def decode(self, payload: bytes) -> float | int:
        """The value from an expedited upload's ``size`` data bytes."""
        value: float | int = struct.unpack(self.fmt, payload)[0]
        return value


DETAIL = Member("detail", (ERROR_DETAILS, 1), 4, "<f")
LINE = Member("line", (ERROR_DETAILS, 3), 2, "<H")
MEMBERS = (DETAIL, LINE)
TRIES = 3
"""Requests of one sub before it is given up as "no answer" (each one in its own cycle)."""


@dataclass(slots=True)
class FaultDetails:
    """0x200B of one fault of one module, as far as read (the cycle's thread writes, any
    thread reads)."""

    t: float
    """Driver clock (s) when the module was seen in FAULT."""
    todo: list[Member] = field(default_factory=lambda: list(MEMBERS))
    values: dict[str, float | int] = field(default_factory=dict)
    unread: dict[str, str] = field(default_factory=dict)
    """Per sub given up: why ("not supported (SDO abort 0x06020000)", "no answer …")."""
    tries: int = 0
    """Requests of ``todo[0]`` so far."""

    @property
    def next(self) -> Member | None:
        """The sub to ask for next; None once every one is settled."""
        return self.todo[0] if self.todo else None

    def asked(self) -> None:
        """A request for :attr:`next` went out."""
        self.tries += 1

    def took(self, member: Member, value: float | int) -> None:
        self.values[member.name] = value
        self._done(member)

    def refused(self, member: Member, why: str) -> None:
        self.unread[member.name] = why
        self._done(member)

    def timed_out(self, member: Member) -> None:
        """No usable answer within the slack: asked again, up to :data:`TRIES` requests."""
        if self.tries >= TRIES:
            self.refused(member, f"no answer ({TRIES} requests)")

    def _done(self, member: Member) -> None:
        if self.todo and self.todo[0] is member:
            self.todo.pop(0)
            self.tries = 0

    def describe(self) -> str:
        """``detail 65280, line 100``: each sub read, or why not; one reason when none was
        read and every sub gave the same (``not supported (SDO abort 0x06020000)``)."""
        reasons = set(self.unread.values())
        if not self.values and len(reasons) == 1:
            return reasons.pop()
        parts = []
        for m in MEMBERS:
            if m.name in self.values:
                parts.append(f"{m.name} {self.values[m.name]:g}")
            elif m.name in self.unread:
                parts.append(f"{m.name} {self.unread[m.name]}")
        return ", ".join(parts)

    def status(self) -> dict[str, object]:
        """The ``error_details`` entry of a module in ``diagnostics()``."""
        return {"t": round(self.t, 3), "detail": self.values.get(DETAIL.name),
                "line": self.values.get(LINE.name), "complete": not self.todo,
                "unread": dict(self.unread)}
