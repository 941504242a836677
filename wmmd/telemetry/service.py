"""The telemetry service of a running daemon: session, publisher thread, queryables,
liveliness token. ``start(daemon, cfg)`` before ``daemon.start()``; ``close()`` at exit."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from wmmd.daemon import Daemon
from wmmd.options import WmmdConfig
from wmmd.telemetry import keys
from wmmd.telemetry.options import TelemetryOptions
from wmmd.telemetry.publisher import Publisher
from wmmd.telemetry.queryables import Queryables
from wmmd.telemetry.session import close as close_session
from wmmd.telemetry.session import open_session, undeclare

logger = logging.getLogger(__name__)


class TelemetryError(RuntimeError):
    """The telemetry service cannot start (an endpoint in use or malformed, a TLS file
    missing); the message names the endpoints."""


class Service:
    """Everything the daemon exposes over one Zenoh session."""

    def __init__(self, daemon: Daemon, options: TelemetryOptions, *,
                 config_source: str = "", config_digest: str = "") -> None:
        self.daemon = daemon
        self.options = options
        self._closed = False
        try:
            self.session = open_session(options)
        except (zenoh.ZError, ValueError) as exc:
            raise TelemetryError(
                f"cannot open the Zenoh session ({options.mode}, listen "
                f"{list(options.listen)}, connect {list(options.connect)}): {exc}") from exc
        try:
            stats = getattr(daemon.controller, "stats", None)
            fnn: Callable[[], Mapping[str, Any]] | None = stats if callable(stats) else None
            self.publisher = Publisher(
                self.session, options.robot, daemon.layout.names,
                queue_size=options.queue_size, stats_period_s=options.stats_period_s,
                # a lambda, not the bound method: it follows a replaced LoopStats
                loop_stats=daemon.loop_summary,
                fnn_stats=fnn,
                clock_t=lambda: daemon.elapsed)
            digest = {"config": config_source, "config_digest": config_digest,
                      "commands_enabled": options.commands.enabled}

            def extra() -> dict[str, Any]:
                return {**digest, "telemetry": self.publisher.counters()}

            self.queryables = Queryables(self.session, daemon, options.robot,
                                         commands=options.commands.enabled,
                                         extra_status=extra)
            self.token = self.session.liveliness().declare_token(
                keys.key(options.robot, keys.ALIVE))
        except BaseException:
            close_session(self.session)
            raise
        daemon.record_sinks.append(self.publisher.on_record)
        daemon.event_sinks.append(self.publisher.on_event)
        self.publisher.start()
        logger.info("telemetry on wmm/%s/** (commands %s)", options.robot,
                    "enabled" if options.commands.enabled else "off")

    def close(self) -> None:
        """Detach the sinks, flush and stop the publisher, close the session; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.publisher.on_record in self.daemon.record_sinks:
            self.daemon.record_sinks.remove(self.publisher.on_record)
        if self.publisher.on_event in self.daemon.event_sinks:
            self.daemon.event_sinks.remove(self.publisher.on_event)
        self.queryables.close()
        self.publisher.close()
        undeclare(self.token)
        close_session(self.session)
        logger.info("telemetry closed: %s", self.publisher.counters())


def start(daemon: Daemon, cfg: WmmdConfig) -> Service:
    """Open the session, attach the sinks to ``daemon`` and start the publisher thread."""
    return Service(daemon, cfg.telemetry, config_source=cfg.source, config_digest=cfg.digest)
