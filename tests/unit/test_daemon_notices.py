"""A driver's notices in the daemon (the MuJoCo backend, in lockstep, its notices fed by the
test: the bus's come from the diagnostics channel, tests/unit/test_canopen_diagnostics.py):
a warning is an event and changes nothing; a hold ends a motion in HOLD."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import Notice
from tests.unit.test_daemon import arm, cycles, daemon_parts, make  # noqa: F401 (fixture)
from wmmd.plan.moves import Hold
from wmmd.records import Event
from wmmd.requests import RequestError, StartTask
from wmmd.states import DaemonState as S

WARM = "node 5 (arm_3): board temperature 66.0 °C at or above the warning level 65 °C"
HOT = "node 5 (arm_3): board temperature 76.0 °C at or above the HOLD level 75 °C"


def feed(driver: object, *notices: Notice) -> None:
    """The driver's next notices() returns ``notices`` once."""
    queue = list(notices)

    def take() -> list[Notice]:
        out = queue[:]
        queue.clear()
        return out
    driver.notices = take  # type: ignore[attr-defined]


def test_a_warning_then_a_hold_while_running() -> None:
    app, events, _ = make()
    daemon = app.daemon
    try:
        daemon.submit(StartTask("reach"))
        cycles(app, 20)
        assert daemon.state is S.RUNNING
        feed(daemon.driver, Notice(1.0, "arm_3", WARM))
        cycles(app, 5)
        assert daemon.state is S.RUNNING  # a warning changes nothing
        warned = [e for e in events if e.kind == "warning"]
        assert [(e.state, e.reason, e.joint) for e in warned] == [("running", WARM, "arm_3")]
        feed(daemon.driver, Notice(2.0, "arm_3", HOT, hold=True))
        cycles(app, 1)
        assert daemon.state is S.HOLD
        last: Event = events[-1]
        assert (last.kind, last.state, last.reason, last.joint) == (
            "warning", "hold", HOT, "arm_3")
        assert isinstance(daemon.trajectory, Hold)  # at the measured position
        q = arm(daemon).copy()
        cycles(app, 50)
        assert np.allclose(arm(daemon), q, atol=0.01)  # settled where it stopped
        q = arm(daemon).copy()
        cycles(app, 50)
        assert np.allclose(arm(daemon), q, atol=1e-3)  # and stays
        assert daemon.state is S.HOLD
    finally:
        daemon.close()


def test_a_hold_while_holding_is_an_event(daemon_parts) -> None:  # noqa: F811
    app, events, _ = daemon_parts
    feed(app.daemon.driver, Notice(1.0, "arm_3", HOT, hold=True))
    cycles(app, 1)
    assert app.daemon.state is S.HOLD
    assert [(e.kind, e.state, e.reason) for e in events][-1] == ("warning", "hold", HOT)


def test_a_task_is_not_started_while_a_drive_asks_to_hold(daemon_parts) -> None:  # noqa: F811
    app, _, _ = daemon_parts
    daemon = app.daemon
    reasons = ["node 5 (arm_3): board temperature 76.0 °C, HOLD level 75 °C (until below 72 °C)"]
    daemon.driver.hold_reasons = lambda: reasons
    with pytest.raises(RequestError, match=r"cannot start task 'reach' while a drive asks to "
                                           r"hold: node 5 \(arm_3\): board temperature 76.0 °C"):
        daemon.submit(StartTask("reach"))
    cycles(app, 2)
    assert daemon.state is S.HOLD
    reasons.clear()  # cooled below the hysteresis
    daemon.submit(StartTask("reach"))
    cycles(app, 2)
    assert daemon.state is S.RUNNING


def test_a_notice_in_fault_is_a_warning_event(daemon_parts) -> None:  # noqa: F811
    """The bus's error details come after the driver's FAULT (docs/can.md): the daemon
    drains notices in every state."""
    app, events, _ = daemon_parts
    driver = app.daemon.driver
    driver.inject_fault("arm_3", "over-temperature", 0x4310)
    cycles(app, 1)
    assert app.daemon.state is S.FAULT
    details = "node 5 (arm_3): error details 0x200B: detail 17168, line 100"
    feed(driver, Notice(1.0, "arm_3", details))
    cycles(app, 1)
    assert app.daemon.state is S.FAULT
    assert [(e.kind, e.state, e.reason, e.joint) for e in events][-1] == (
        "warning", "fault", details, "arm_3")
