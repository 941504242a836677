"""``wmm/<robot>/diag``: the SocketCAN driver's diagnostics (the emulator on python-can's
virtual bus, the diagnostics channel reading the modules' board temperature) published by
the real publisher thread on a real Zenoh session, received by a subscriber on loopback."""

from __future__ import annotations

import dataclasses
import threading

from tests.integration.harness import Collector, Received, close_all
from tests.unit.test_canopen_backend import Bench
from tests.unit.test_canopen_bus_errors import active, bench  # noqa: F401 (the fixture)
from wmmd.telemetry import keys
from wmmd.telemetry.publisher import Publisher
from wmmd.telemetry.schema import SCHEMA_VERSION, SCHEMAS
from wmmd.telemetry.tools import client as open_client
from wmmd.telemetry.tools import free_port

ROBOT = "diagtest"
WAIT = 60.0
"""s for what a quiet machine delivers in 2-3 s (a round of readings, a 1 Hz sample)."""


def test_the_drives_readings_and_the_bus_counters_arrive_once_a_period(
        bench: Bench) -> None:  # noqa: F811
    fast = dataclasses.replace(bench.options.diagnostics, interval=0.2)  # a round in ~1 s
    d, _ = active(bench, diagnostics=fast)
    stop = threading.Event()

    def control_loop() -> None:  # as the daemon's: read, command, write every period
        while not stop.is_set():
            bench.cycles(1)

    loop = threading.Thread(target=control_loop)
    loop.start()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon_side = open_client([], listen=(endpoint,))
    subscriber = open_client([endpoint])
    sink = Collector(subscriber, keys.key(ROBOT, keys.DIAG))
    publisher = Publisher(daemon_side, ROBOT, [j.name for j in d.joints], queue_size=16,
                          stats_period_s=0.25, loop_stats=dict, fnn_stats=None,
                          clock_t=lambda: 0.0, diagnostics=d.diagnostics)
    publisher.start()

    def read_everywhere(samples: list[Received]) -> bool:
        drives = samples[-1].body.get("drives", {}) if samples else {}
        return len(drives) == 6 and all(v["reads"] > 0 for v in drives.values())

    try:
        assert sink.wait(read_everywhere, timeout=WAIT), sink.of("diag")[-1:]
    finally:
        publisher.close()
        close_all(sink, subscriber, daemon_side)
        stop.set()
        loop.join(WAIT)
    body = sink.of("diag")[-1].body
    assert body["schema"] == SCHEMA_VERSION and set(SCHEMAS["diag"]["required"]) <= set(body)
    assert body["channel"] == bench.channel and body["cycles"] > 0
    assert set(body["drives"]) == {f"arm_{i}" for i in range(1, 7)}  # the LWA4 modules
    assert all(20.0 < v["temperature"] < 40.0 for v in body["drives"].values())  # ambient
