"""Options of the Zenoh session, the telemetry publisher and the command plane.

Defaults are safe: a peer listening on loopback only, multicast scouting off, the command
plane off. Certificate paths may use environment variables (``$WMMD_TLS_DIR/ca.pem``),
expanded when the session opens.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

ROBOT_ID = re.compile(r"^[A-Za-z0-9_\-.]+$")
"""A robot id is one key-expression chunk: no ``/``, no wildcards, no ``$ ? # @``."""


@dataclass(frozen=True)
class CommandOptions:
    """The command plane (queryables under ``wmm/<robot>/cmd/*``)."""

    enabled: bool = field(default=False, metadata={
        "doc": "serve commands; off by default (telemetry only)"})
    teleop_timeout_s: float = field(default=0.5, metadata={
        "doc": "base_velocity dead-man time-out: the base stops when not refreshed",
        "unit": "s", "min": 0.02, "max": 10.0})


@dataclass(frozen=True)
class TlsOptions:
    """TLS of the session's ``tls/`` endpoints (PEM files; ``$VARS`` expanded)."""

    root_ca_certificate: str = field(default="", metadata={
        "doc": "CA that signs the peers' certificates (verifies them); empty: no TLS"})
    listen_certificate: str = field(default="", metadata={
        "doc": "this session's certificate on its tls/ listeners"})
    listen_private_key: str = field(default="", metadata={
        "doc": "the private key of listen_certificate"})
    connect_certificate: str = field(default="", metadata={
        "doc": "this session's client certificate on its tls/ connections (mTLS)"})
    connect_private_key: str = field(default="", metadata={
        "doc": "the private key of connect_certificate"})
    enable_mtls: bool = field(default=True, metadata={
        "doc": "require and verify a client certificate (mutual TLS)"})
    verify_name_on_connect: bool = field(default=True, metadata={
        "doc": "check the listener's certificate names the connected host"})


@dataclass(frozen=True)
class AccessControlOptions:
    """Zenoh access control: who may read telemetry and who may command."""

    enabled: bool = field(default=False, metadata={
        "doc": "enforce access control (deny by default): every session may read "
               "telemetry and status; only sessions authenticated with a certificate "
               "whose common name is listed in command_common_names may command"})
    command_common_names: tuple[str, ...] = field(default=(), metadata={
        "doc": "certificate common names allowed to use wmm/<robot>/cmd/*"})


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
    stats_period_s: float = field(default=1.0, metadata={
        "doc": "period of the wmm/<robot>/loop and wmm/<robot>/fnn samples", "unit": "s",
        "min": 0.05, "max": 60.0})
    tls: TlsOptions = field(default_factory=TlsOptions, metadata={
        "doc": "TLS for tls/ endpoints"})
    access_control: AccessControlOptions = field(
        default_factory=AccessControlOptions, metadata={"doc": "Zenoh access control"})
    commands: CommandOptions = field(default_factory=CommandOptions, metadata={
        "doc": "command plane"})

    def __post_init__(self) -> None:
        if not ROBOT_ID.match(self.robot):
            raise ValueError(f"robot id {self.robot!r} must be one key chunk "
                             "(letters, digits, _ - .)")
        for endpoint in (*self.listen, *self.connect):
            if "/" not in endpoint:
                raise ValueError(f"endpoint {endpoint!r} must look like tcp/HOST:PORT")
