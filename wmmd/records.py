"""Plain records the control thread hands out: one per cycle, one per event.

They carry raw numbers only (no encoding): whoever consumes them (telemetry, the exit
summary, a recorder) does the formatting in its own thread.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from drivers.base import FloatArray, Pose2D
from wmmd.plan.moves import BaseRef


@dataclass(frozen=True, slots=True)
class CycleRecord:
    """Everything one cycle measured and commanded (SI units, driver joint order)."""

    t: float  # s, driver clock
    seq: int  # one more each cycle
    state: str  # daemon state name
    q: FloatArray  # rad
    v: FloatArray  # rad/s
    effort: FloatArray  # N·m, measured
    q_ref: FloatArray  # rad
    v_ref: FloatArray  # rad/s
    setpoint: FloatArray  # rad, rad/s or N·m per drive mode
    effort_offset: FloatArray  # N·m
    terms: Mapping[str, FloatArray]  # loop-side torque terms, N·m
    odometry: Pose2D
    true_pose: Pose2D | None
    base_ref: BaseRef | None  # the platform's reference pose and twist, where planned


@dataclass(frozen=True, slots=True)
class Event:
    """A daemon state change or a fault: what happened, where, why."""

    t: float  # s, driver clock
    kind: str  # "state", "fault", "violation", "warning", "command", "autostart", "config",
    # "recovery"
    state: str  # daemon state after the event
    reason: str
    joint: str = ""
    code: int = 0
