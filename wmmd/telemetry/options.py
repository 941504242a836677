"""Options of the Zenoh session, the telemetry publisher and the command plane."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class CommandOptions:
    """The command plane (queryables under ``wmm/<robot>/cmd/*``)."""

    enabled: bool = field(default=False, metadata={
        "doc": "serve commands; off by default (telemetry only)"})
    teleop_timeout_s: float = field(default=0.5, metadata={
        "doc": "base_velocity dead-man time-out: the base stops when not refreshed",
        "unit": "s", "min": 0.02, "max": 10.0})


@dataclass(frozen=True)
class TelemetryOptions:
    """The Zenoh session and what is published."""

    enabled: bool = field(default=False, metadata={"doc": "open a Zenoh session"})
    robot: str = field(default="rcamc1", metadata={
        "doc": "robot id: every key is under wmm/<robot>/"})
    mode: Literal["peer", "client", "router"] = field(default="peer", metadata={
        "doc": "Zenoh session mode"})
    listen: tuple[str, ...] = field(default=("tcp/127.0.0.1:7447",), metadata={
        "doc": "endpoints to listen on"})
    connect: tuple[str, ...] = field(default=(), metadata={"doc": "endpoints to connect to"})
    multicast_scouting: bool = field(default=False, metadata={
        "doc": "Zenoh multicast scouting (off: only the configured endpoints)"})
    queue_size: int = field(default=256, metadata={
        "doc": "state samples buffered between the control thread and the publisher "
               "(drop-oldest)", "min": 1})
    commands: CommandOptions = field(default_factory=CommandOptions, metadata={
        "doc": "command plane"})
