"""A command's reply and the control thread: the state after the command took effect, or,
when the loop does not apply it within the reply's wait, that it was accepted, not applied.

A real daemon (MuJoCo, lockstep: it cycles only when the test says) behind the real
queryables on a Zenoh session that listens nowhere (scouting off)."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from tests.unit.test_daemon import cycles, make
from wmmd.app import Application
from wmmd.requests import EStop, Request
from wmmd.states import DaemonState as S
from wmmd.telemetry import queryables
from wmmd.telemetry.queryables import Queryables
from wmmd.telemetry.session import close
from wmmd.telemetry.tools import client

REPLY_DEADLINE_S = 30.0
"""How long the test waits for a reply that waits on the control thread (s)."""


@pytest.fixture
def served() -> Iterator[tuple[Application, Queryables]]:
    app, _, _ = make()
    session = client([])
    q = Queryables(session, app.daemon, "unit", commands=True, status=app.status)
    try:
        yield app, q
    finally:
        q.close()
        close(session)
        app.daemon.close()


def test_the_reply_gives_the_state_after_the_cycle_that_applied_it(
        served: tuple[Application, Queryables]) -> None:
    app, q = served
    replies: list[tuple[bool, dict[str, object]]] = []
    asker = threading.Thread(target=lambda: replies.append(q.handle("estop", None)))
    asker.start()
    while asker.is_alive() and app.daemon.state is S.HOLD:  # the reply waits for a cycle
        cycles(app, 1)
    asker.join(REPLY_DEADLINE_S)
    assert replies == [(True, {"schema": 1, "robot": "unit", "verb": "estop",
                               "accepted": True, "applied": True, "state": "estop"})]


def test_a_command_the_loop_has_not_applied_is_accepted_not_applied(
        served: tuple[Application, Queryables], monkeypatch: pytest.MonkeyPatch) -> None:
    app, q = served
    monkeypatch.setattr(queryables, "APPLY_TIMEOUT_S", 0.2)
    ok, body = q.handle("estop", b'{"reason": "late loop"}')  # no cycle runs meanwhile
    assert ok and body["accepted"] is True and body["applied"] is False
    assert body["state"] == "hold" and "see events for its outcome" in str(body["note"])
    cycles(app, 1)  # the loop comes back: the accepted command takes effect then
    assert app.daemon.state is S.ESTOP and app.daemon.sm.reason == "late loop"


def test_a_request_dropped_when_it_applies_is_refused_with_the_state_then(
        served: tuple[Application, Queryables], monkeypatch: pytest.MonkeyPatch) -> None:
    """A start checked in HOLD, queued behind an e-stop: dropped at the cycle boundary."""
    app, q = served
    daemon = app.daemon
    submitted = threading.Event()
    submit = daemon.submit

    def submit_and_tell(request: Request) -> None:
        submit(request)
        submitted.set()

    daemon.submit(EStop("first"))  # queued, not applied: the daemon is still in HOLD
    monkeypatch.setattr(daemon, "submit", submit_and_tell)
    replies: list[tuple[bool, dict[str, object]]] = []
    asker = threading.Thread(target=lambda: replies.append(
        q.handle("start", b'{"task": "reach"}')))
    asker.start()
    assert submitted.wait(REPLY_DEADLINE_S)  # the start passed the check in HOLD
    cycles(app, 1)
    asker.join(REPLY_DEADLINE_S)
    assert replies == [(False, {"schema": 1, "robot": "unit", "verb": "start",
                                "error": "cannot start a task in state ESTOP (needs HOLD)",
                                "state": "estop"})]
    assert q.refused == 1 and q.accepted == 0
