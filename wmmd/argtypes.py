"""argparse types for the command lines' numbers, shared by every ``wmmd`` tool.

Each parses one argument and checks its range; a bad one raises
:class:`argparse.ArgumentTypeError` with a message naming the value (argparse names the
option: ``argument --count: 0 must be > 0``) and the tool exits 2.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from exc


def _number_of_seconds(text: str) -> float:
    try:
        return float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from exc


def positive_int(text: str) -> int:
    """A whole number > 0 (a count)."""
    value = _whole(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} must be > 0")
    return value


def int_at_least(low: int) -> Callable[[str], int]:
    """The type of a whole number >= ``low``."""

    def parse(text: str) -> int:
        value = _whole(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"{text} must be >= {low}")
        return value

    return parse


def seconds(text: str) -> float:
    """A finite number of seconds > 0 (a duration, a time-out)."""
    value = _number_of_seconds(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} must be a finite time > 0 s")
    return value


def time_point(text: str) -> float:
    """A finite time >= 0 s (an instant from the start)."""
    value = _number_of_seconds(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text} must be a finite time >= 0 s")
    return value


def finite_above_zero(noun: str, unit: str) -> Callable[[str], float]:
    """The type of a finite number > 0 of ``noun`` (an error message names it and ``unit``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number of {noun}") from exc
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{text} must be a finite number of {noun} "
                                             f"> 0 {unit}")
        return value

    return parse


hours = finite_above_zero("hours", "h")
"""A soak's length."""


PORT_MAX = 65535


def port(text: str) -> int:
    """A TCP port number, 1 to 65535."""
    value = _whole(text)
    if not 1 <= value <= PORT_MAX:
        raise argparse.ArgumentTypeError(f"{text} is not a port (1 to {PORT_MAX})")
    return value
