"""The telemetry service of a running daemon: session, publisher thread, queryables,
liveliness token. ``start(app, cfg)`` before ``daemon.start()``; ``close()`` at exit."""

from __future__ import annotations

import logging
from typing import Any

import zenoh

from wmmd.app import Application
from wmmd.control.base import learning_stats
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


class TelemetryService:
    """Everything the daemon exposes over one Zenoh session."""

    def __init__(self, app: Application, options: TelemetryOptions, *,
                 config_source: str = "", config_digest: str = "") -> None:
        self.app = app
        daemon = app.daemon
        self.options = options
        self._closed = False
        try:
            self.session = open_session(options)
        except (zenoh.ZError, ValueError) as exc:
            raise TelemetryError(
                f"cannot open the Zenoh session ({options.mode}, listen "
                f"{list(options.listen)}, connect {list(options.connect)}): {exc}") from exc
        try:
            controller = daemon.controller
            self.publisher = Publisher(
                self.session, options.robot, daemon.layout.names,
                queue_size=options.queue_size, stats_period_s=options.stats_period_s,
                loop_stats=app.loop.summary,  # cached; follows a replaced LoopStats
                fnn_stats=lambda: learning_stats(controller),
                clock_t=lambda: daemon.elapsed, diagnostics=daemon.driver.diagnostics)
            digest = {"config": config_source, "config_digest": config_digest,
                      "commands_enabled": options.commands.enabled}

            def status() -> dict[str, Any]:
                return {**app.status(), **digest, "telemetry": self.publisher.counters()}

            self.queryables = Queryables(self.session, daemon, options.robot,
                                         commands=options.commands.enabled, status=status)
            self.token = self.session.liveliness().declare_token(
                keys.key(options.robot, keys.ALIVE))
        except BaseException:
            close_session(self.session)
            raise
        app.record_sinks.append(self.publisher.on_record)
        app.event_sinks.append(self.publisher.on_event)
        self.publisher.start()
        logger.info("telemetry on wmm/%s/** (commands %s)", options.robot,
                    "enabled" if options.commands.enabled else "off")

    def close(self) -> None:
        """Detach the sinks, flush and stop the publisher, close the session; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.publisher.on_record in self.app.record_sinks:
            self.app.record_sinks.remove(self.publisher.on_record)
        if self.publisher.on_event in self.app.event_sinks:
            self.app.event_sinks.remove(self.publisher.on_event)
        self.queryables.close()
        self.publisher.close()
        undeclare(self.token)
        close_session(self.session)
        logger.info("telemetry closed: %s", self.publisher.counters())


def start(app: Application, cfg: WmmdConfig) -> TelemetryService:
    """Open the session, attach the sinks to ``app`` and start the publisher thread."""
    return TelemetryService(app, cfg.telemetry, config_source=cfg.source, config_digest=cfg.digest)
