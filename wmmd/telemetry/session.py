"""A ``zenoh.Config`` from :class:`TelemetryOptions` and the command-line overrides.

Every subcommand that opens a session takes ``--robot``, ``--listen``, ``--connect`` and
``--mode`` (see :func:`add_session_arguments`); the daemon's options come from its
configuration file. Multicast scouting stays off unless the options turn it on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
from typing import Any, cast

import zenoh

from wmmd.telemetry import keys
from wmmd.telemetry.options import ROBOT_ID, TelemetryOptions, TlsOptions

logger = logging.getLogger(__name__)

TELEMETRY_IN = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
TELEMETRY_OUT = ("put", "delete", "liveliness_token")
QUERY_IN = ("query",)
QUERY_OUT = ("reply", "declare_queryable")


def access_control(options: TelemetryOptions) -> dict[str, Any]:
    """The ``access_control`` section: deny by default; telemetry and status for every
    tcp/tls session; commands only for the listed certificate common names."""
    r = options.robot
    acl = options.access_control
    telemetry = [keys.everything(r)]
    status = [keys.key(r, keys.STATUS)]
    commands = [keys.cmd_all(r)]
    rules: list[dict[str, Any]] = [
        {"id": "telemetry_in", "messages": list(TELEMETRY_IN), "flows": ["ingress"],
         "permission": "allow", "key_exprs": telemetry},
        {"id": "telemetry_out", "messages": list(TELEMETRY_OUT), "flows": ["egress"],
         "permission": "allow", "key_exprs": telemetry},
        {"id": "status_in", "messages": list(QUERY_IN), "flows": ["ingress"],
         "permission": "allow", "key_exprs": status},
        {"id": "status_out", "messages": list(QUERY_OUT), "flows": ["egress"],
         "permission": "allow", "key_exprs": status},
        {"id": "commands_in", "messages": list(QUERY_IN), "flows": ["ingress"],
         "permission": "allow", "key_exprs": commands},
        {"id": "commands_out", "messages": list(QUERY_OUT), "flows": ["egress"],
         "permission": "allow", "key_exprs": commands},
    ]
    subjects: list[dict[str, Any]] = [{"id": "anyone", "link_protocols": ["tcp", "tls"]}]
    policies: list[dict[str, Any]] = [{
        "id": "read", "subjects": ["anyone"],
        "rules": ["telemetry_in", "telemetry_out", "status_in", "status_out"]}]
    if acl.command_common_names:
        subjects.append({"id": "operators",
                         "cert_common_names": list(acl.command_common_names)})
        policies.append({"id": "command", "subjects": ["operators"],
                         "rules": ["commands_in", "commands_out"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _tls(tls: TlsOptions) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(tls):
        value = getattr(tls, f.name)
        if isinstance(value, bool):
            out[f.name] = value
        elif value:
            path = os.path.expandvars(value)
            if not os.path.isfile(path):
                raise ValueError(f"telemetry.tls.{f.name}: no such file {path!r}"
                                 + (" (is the variable set?)" if "$" in path else ""))
            out[f.name] = path
    return out


def zenoh_config(options: TelemetryOptions) -> zenoh.Config:
    """The Zenoh configuration of a session with these options."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(options.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(options.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(options.multicast_scouting))
    if options.tls.root_ca_certificate:
        conf.insert_json5("transport/link/tls", json.dumps(_tls(options.tls)))
    if options.access_control.enabled:
        conf.insert_json5("access_control", json.dumps(access_control(options)))
    return conf


def open_session(options: TelemetryOptions) -> zenoh.Session:
    """Open a session (raises zenoh.ZError when an endpoint cannot be used)."""
    logger.info("zenoh %s session: robot %s, listen %s, connect %s, multicast scouting %s",
                options.mode, options.robot, list(options.listen) or "-",
                list(options.connect) or "-", "on" if options.multicast_scouting else "off")
    return zenoh.open(zenoh_config(options))


def undeclare(entity: object) -> None:
    """Undeclare a publisher, subscriber, queryable or token; quiet if already gone."""
    try:
        cast(Any, entity).undeclare()
    except zenoh.ZError as exc:
        logger.debug("undeclare %s: %s", type(entity).__name__, exc)


def close(session: zenoh.Session) -> None:
    """Close a session (its stub is untyped)."""
    cast(Any, session).close()


def add_session_arguments(p: argparse.ArgumentParser) -> None:
    """``--config --robot --listen --connect --mode`` and the TLS files of a client."""
    p.add_argument("--config", help="take the session defaults from this wmmd configuration")
    p.add_argument("--robot", help="robot id (default: the configuration's, rcamc1)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="listen on this endpoint (repeatable; default: none)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="connect to this endpoint (repeatable; default: the daemon's "
                        "configured listen endpoints)")
    p.add_argument("--mode", choices=("peer", "client", "router"),
                   help="Zenoh session mode (default peer)")
    p.add_argument("--tls-ca", metavar="PEM", help="CA certificate (tls/ endpoints)")
    p.add_argument("--tls-cert", metavar="PEM", help="client certificate (mutual TLS)")
    p.add_argument("--tls-key", metavar="PEM", help="client private key (mutual TLS)")


def client_options(base: TelemetryOptions, args: argparse.Namespace) -> TelemetryOptions:
    """The options of a tool's session: it connects to where the daemon listens unless
    told otherwise (its tls/ listeners when given --tls-ca, else the others), listens
    nowhere, and never enforces access control itself."""
    robot = base.robot if args.robot is None else args.robot  # "" is refused, not ignored
    if not ROBOT_ID.match(robot) and robot != "*":
        raise ValueError(f"robot id {robot!r} must be one key chunk (letters, digits, _ - ., "
                         "or * for every robot)")
    tls = TlsOptions()
    if args.tls_ca or args.tls_cert or args.tls_key:
        tls = TlsOptions(root_ca_certificate=args.tls_ca or "",
                         connect_certificate=args.tls_cert or "",
                         connect_private_key=args.tls_key or "",
                         enable_mtls=bool(args.tls_cert))
    # Without --connect: the daemon's listeners, tls/ ones only with a certificate.
    want_tls = bool(tls.root_ca_certificate)
    connect = tuple(args.connect or (e for e in base.listen
                                     if e.startswith("tls/") == want_tls))
    opts = dataclasses.replace(
        base, robot="rcamc1", mode=args.mode or "peer", listen=tuple(args.listen or ()),
        connect=connect, tls=tls,
        access_control=dataclasses.replace(base.access_control, enabled=False))
    object.__setattr__(opts, "robot", robot)  # "*" is allowed for reading only
    return opts


def add_daemon_arguments(p: argparse.ArgumentParser) -> None:
    """``--robot --listen --connect`` for ``wmmd run`` (override the configuration)."""
    p.add_argument("--robot", help="robot id of the telemetry keys (overrides telemetry.robot)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh listen endpoint (repeatable; replaces telemetry.listen)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh connect endpoint (repeatable; replaces telemetry.connect)")


def daemon_options(options: TelemetryOptions, args: argparse.Namespace) -> TelemetryOptions:
    """The daemon's telemetry options with ``wmmd run``'s overrides applied, each validated
    (ValueError naming the option: ``--robot: robot id 'a/b' must be ...``; an empty
    ``--robot`` is refused, not ignored)."""
    out = options
    for name, conv in (("robot", str), ("listen", tuple), ("connect", tuple)):
        value = getattr(args, name, None)
        if value is None:
            continue
        change: dict[str, Any] = {name: conv(value)}
        try:
            out = dataclasses.replace(out, **change)
        except ValueError as exc:
            raise ValueError(f"--{name}: {exc}") from exc
    return out
