"""The automatic-reset policy (pure: times given), and the daemon using it on the real
MuJoCo backend in lockstep."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from drivers.base import FaultEvent, FaultKind, LifecycleState
from drivers.mujoco import MujocoDriver
from wmmd.app import Application
from wmmd.autoreset import AutoReset, RecoveryOptions
from wmmd.build import build_app
from wmmd.config import ConfigError
from wmmd.options import load_config
from wmmd.records import Event
from wmmd.requests import EStop, StartTask
from wmmd.states import DaemonState as S

CONFIG = Path(__file__).resolve().parents[1] / "data" / "run_test.yaml"
LOST = FaultEvent("arm_4", "node 6 (arm_4): heartbeat lost", 0x8130, 1.0,
                  frozenset((FaultKind.HEARTBEAT,)))


def policy(**options: object) -> AutoReset:
    return AutoReset(RecoveryOptions(**{"auto": True, **options}))  # type: ignore[arg-type]


def test_off_by_default_and_for_kinds_not_listed() -> None:
    assert AutoReset(RecoveryOptions()).due(LOST, 100.0) is None
    p = policy(transient=("reboot",))
    assert p.due(LOST, 100.0) is None
    several = dataclasses.replace(LOST, kinds=frozenset((FaultKind.HEARTBEAT, FaultKind.EMCY)))
    assert policy().due(several, 100.0) is None  # every kind must be listed
    assert policy().due(dataclasses.replace(LOST, kinds=frozenset()), 100.0) is None


def test_the_first_try_after_the_delay_a_failed_one_after_twice_the_wait() -> None:
    p = policy(delay_s=2.0)
    assert p.due(LOST, 10.0) is None
    assert p.due(LOST, 11.9) is None
    reason = p.due(LOST, 12.0)
    assert reason == ("automatic reset (try 1; 1 of 3 within 600 s): heartbeat is configured "
                      "as transient")
    p.tried(False, 12.0)
    assert p.due(LOST, 15.9) is None  # 4 s after the failed try
    assert p.due(LOST, 16.0) is not None
    p.tried(False, 16.0)
    assert p.due(LOST, 23.9) is None and p.due(LOST, 24.0) is not None  # 8 s
    p.tried(True, 24.0)


def test_the_wait_between_failed_tries_is_capped() -> None:
    p = policy(delay_s=40.0)
    p.due(LOST, 0.0)
    assert p.due(LOST, 40.0) is not None
    p.tried(False, 40.0)
    assert p.due(LOST, 99.9) is None and p.due(LOST, 100.0) is not None  # 60 s, not 80 s


def test_the_budget_then_the_operator_until_the_window_has_passed() -> None:
    p = policy(budget=2, window_s=100.0, delay_s=1.0)
    t = 0.0
    for _ in range(2):
        fault = dataclasses.replace(LOST, t=t)  # each fault a new event
        assert p.due(fault, t) is None
        assert p.due(fault, t + 1.0) is not None
        p.tried(True, t + 1.0)
        t += 10.0
    third = dataclasses.replace(LOST, t=t)
    assert p.due(third, t + 5.0) is None
    assert p.refusal(third, t + 5.0) == (
        "automatic recovery off for this fault: 2 within the last 100 s (recovery.budget 2): "
        "reset by hand")
    assert p.refusal(third, t + 6.0) is None  # said once
    assert p.due(third, 101.5) is not None  # the first recovery (at 1 s) left the window


@pytest.mark.parametrize(("kinds", "message"), [
    (("estop",), "recovery.transient: an e-stop is never reset automatically"),
    (("heartbeat", "lost"), "recovery.transient: unknown fault kind 'lost'; one of bus, "),
])
def test_bad_kinds_are_refused(kinds: tuple[str, ...], message: str) -> None:
    with pytest.raises(ValueError, match=f"^{message}"):
        RecoveryOptions(auto=True, transient=kinds)


def make(tmp_path: Path, **recovery: object) -> tuple[Application, list[Event]]:
    cfg = load_config(CONFIG)
    cfg = dataclasses.replace(cfg, recovery=RecoveryOptions(**recovery))  # type: ignore[arg-type]
    app = build_app(cfg, lockstep=True)
    events: list[Event] = []
    app.event_sinks.append(events.append)
    app.daemon.start()
    return app, events


def cycles(app: Application, n: int) -> None:
    app.loop.run(max_cycles=app.loop.stats.cycles + n)


def test_the_daemon_resets_a_transient_fault_once_its_cause_is_gone(tmp_path: Path) -> None:
    app, events = make(tmp_path, auto=True, transient=("injected",), delay_s=0.2)
    daemon = app.daemon
    driver = daemon.driver
    assert isinstance(driver, MujocoDriver)
    try:
        daemon.submit(StartTask("reach"))
        cycles(app, 20)
        driver.inject_fault("arm_3", "over-temperature", 0x4310)
        cycles(app, 12)  # 0.2 s after the fault: the first try, the cause still there
        assert daemon.state is S.FAULT
        tries = [e.reason for e in events if e.kind == "recovery" and "try" in e.reason]
        assert tries == ["automatic reset (try 1; 1 of 3 within 600 s): injected is "
                         "configured as transient"]
        driver.clear_injected_fault()
        cycles(app, 25)  # the second try 0.4 s after the first
        assert daemon.state is S.HOLD and driver.state is LifecycleState.ACTIVE
        assert daemon.sm.reason == "reset"
        assert sum("try 2" in e.reason for e in events) == 1
    finally:
        daemon.close()


def test_the_daemon_never_resets_an_estop_or_a_fault_not_listed(tmp_path: Path) -> None:
    app, events = make(tmp_path, auto=True, transient=("heartbeat",), delay_s=0.1)
    daemon = app.daemon
    driver = daemon.driver
    assert isinstance(driver, MujocoDriver)
    try:
        driver.inject_fault("arm_3", "over-temperature", 0x4310)
        cycles(app, 5)
        driver.clear_injected_fault()
        cycles(app, 50)
        assert daemon.state is S.FAULT  # injected is not listed
        daemon.submit(EStop("test"))
        cycles(app, 50)
        assert daemon.state is S.ESTOP
        assert not [e for e in events if e.kind == "recovery"]
    finally:
        daemon.close()


def test_check_config_names_a_bad_kind(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(f"base: {CONFIG}\nrecovery: {{auto: true, transient: [estop]}}\n")
    with pytest.raises(ConfigError, match=r"recovery\.transient: an e-stop is never reset"):
        load_config(path)
