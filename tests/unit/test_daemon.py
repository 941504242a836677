"""The daemon's cycle and requests on the real MuJoCo backend, in lockstep."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.base import FaultEvent, JointStatus, LifecycleState, Snapshot
from drivers.mujoco import MujocoDriver
from wmmd.app import Application
from wmmd.build import build_app
from wmmd.control.base import Learning
from wmmd.daemon import Daemon
from wmmd.options import WmmdConfig, load_config
from wmmd.records import CycleRecord, Event
from wmmd.requests import (
    BaseVelocity,
    EStop,
    MoveJoints,
    RequestError,
    Reset,
    StartTask,
    Stop,
)
from wmmd.safety import Violation
from wmmd.states import DaemonState as S

CONFIG = Path(__file__).resolve().parents[1] / "data" / "run_test.yaml"


def make(**safety: Any) -> tuple[Application, list[Event], list[CycleRecord]]:
    cfg: WmmdConfig = load_config(CONFIG)
    if safety:
        cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, **safety))
    app = build_app(cfg, lockstep=True)
    events: list[Event] = []
    records: list[CycleRecord] = []
    app.event_sinks.append(events.append)
    app.record_sinks.append(records.append)
    app.daemon.start()
    return app, events, records


@pytest.fixture
def daemon_parts() -> Iterator[tuple[Application, list[Event], list[CycleRecord]]]:
    parts = make()
    yield parts
    parts[0].daemon.close()


def cycles(app: Application, n: int) -> None:
    app.loop.run(max_cycles=app.loop.stats.cycles + n)


def arm(daemon: Daemon) -> np.ndarray:
    snap = daemon.last_snapshot
    assert snap is not None
    return snap.position[2:]


def test_start_holds_then_task_runs_to_hold(daemon_parts) -> None:
    app, events, records = daemon_parts
    daemon = app.daemon
    assert daemon.state is S.HOLD
    q0 = arm(daemon).copy()
    cycles(app, 10)
    assert np.allclose(arm(daemon), q0, atol=1e-3)  # HOLD holds
    daemon.submit(StartTask("reach"))
    cycles(app, 1)
    assert daemon.state is S.RUNNING
    cycles(app, 250)
    assert daemon.state is S.HOLD
    assert daemon.sm.reason == "task reach done"
    assert arm(daemon)[0] == pytest.approx(0.5, abs=0.02)
    assert [e.state for e in events] == ["hold", "running", "hold"]
    seqs = [r.seq for r in records]
    assert seqs == list(range(1, len(seqs) + 1))


def test_requests_refused_with_reasons(daemon_parts) -> None:
    app, events, _ = daemon_parts
    daemon = app.daemon
    with pytest.raises(RequestError, match="unknown task 'dance'; known: reach"):
        daemon.submit(StartTask("dance"))
    with pytest.raises(RequestError, match=r"arm_2: goal 3.5 outside \[-2.947, 2.947\]"):
        daemon.submit(MoveJoints({"arm_2": 3.5}))
    with pytest.raises(RequestError, match="unknown joint 'arm_7'"):
        daemon.submit(MoveJoints({"arm_7": 0.0}))
    with pytest.raises(RequestError, match="nothing to reset in state HOLD"):
        daemon.submit(Reset())
    with pytest.raises(RequestError, match="needs wheel_r at 15 rad/s, limit 10"):
        daemon.submit(BaseVelocity(1.0, 2.0))
    with pytest.raises(RequestError, match="finite"):
        daemon.submit(BaseVelocity(float("nan"), 0.0))
    cycles(app, 5)
    assert daemon.state is S.HOLD
    assert [e.state for e in events] == ["hold"]  # nothing happened
    daemon.submit(StartTask("reach"))
    cycles(app, 1)
    with pytest.raises(RequestError, match="cannot start a task in state RUNNING"):
        daemon.submit(StartTask("reach"))


def test_move_joints_refuses_the_wheels_by_role(daemon_parts) -> None:
    app, events, _ = daemon_parts
    daemon = app.daemon
    for name in ("wheel_l", "wheel_r"):
        with pytest.raises(RequestError, match=f"{name} is a wheel_(left|right) joint: the "
                                               "base moves only through base_velocity"):
            daemon.submit(MoveJoints({"arm_1": 0.2, name: 1.0}))
    cycles(app, 5)
    assert daemon.state is S.HOLD and [e.state for e in events] == ["hold"]


def test_completion_tells_the_state_after_the_request(daemon_parts) -> None:
    app, _, _ = daemon_parts
    daemon = app.daemon
    move = MoveJoints({"arm_1": 0.2})
    daemon.submit(move)
    assert not move.done.wait(0.0)  # applied at the next cycle boundary, not before
    cycles(app, 1)
    assert move.done.wait(0.0) and move.done.state is S.RUNNING and move.done.error == ""
    cycles(app, 200)
    assert daemon.state is S.HOLD
    estop, start = EStop("test"), StartTask("reach")
    daemon.submit(estop)
    daemon.submit(start)  # checked in HOLD; dropped when it applies after the e-stop
    cycles(app, 1)
    assert estop.done.wait(0.0) and estop.done.state is S.ESTOP and estop.done.error == ""
    assert start.done.wait(0.0) and start.done.state is S.ESTOP
    assert "cannot start a task in state ESTOP" in start.done.error


def test_autostart_laps_are_events_of_their_own_kind(daemon_parts) -> None:
    app, events, _ = daemon_parts
    daemon = app.daemon
    daemon.submit(StartTask("reach", laps=2, autostart=True))
    cycles(app, 600)
    assert daemon.state is S.HOLD
    daemon.submit(StartTask("reach"))  # a command's start, for comparison
    cycles(app, 1)
    running = [e.kind for e in events if e.state == "running"]
    assert running == ["autostart", "autostart", "command"]


def test_move_joints_reaches_the_goal(daemon_parts) -> None:
    app, _, _ = daemon_parts
    daemon = app.daemon
    daemon.submit(MoveJoints({"arm_1": -0.4, "arm_4": 0.6}))
    cycles(app, 200)
    assert daemon.state is S.HOLD
    assert arm(daemon)[0] == pytest.approx(-0.4, abs=0.02)
    assert arm(daemon)[3] == pytest.approx(0.6, abs=0.02)


def test_stop_ramps_to_rest_within_the_jerk_limits(daemon_parts) -> None:
    app, events, records = daemon_parts
    daemon = app.daemon
    daemon.submit(StartTask("reach"))
    cycles(app, 40)
    daemon.submit(Stop())
    start = len(records)
    cycles(app, 150)
    assert [e.state for e in events][-2:] == ["stopping", "hold"]
    ramp = [r for r in records[start:] if r.state == "stopping"]
    assert ramp, "no stopping cycles recorded"
    assert np.abs(records[-1].v_ref).max() == 0.0
    v = np.array([r.v_ref for r in ramp])
    acc = np.diff(v, axis=0) / 0.02
    assert np.abs(acc[:, 2:]).max() <= 2.0 + 1e-6  # arm acceleration limit of the config
    assert abs(arm(daemon)[0]) < 0.5  # it stopped short of the goal


def test_estop_latches_and_reset_recovers(daemon_parts) -> None:
    app, events, _ = daemon_parts
    daemon = app.daemon
    daemon.submit(StartTask("reach"))
    cycles(app, 30)
    daemon.submit(EStop("test"))
    cycles(app, 1)
    assert daemon.state is S.ESTOP
    assert daemon.driver.state is LifecycleState.FAULT
    with pytest.raises(RequestError):
        daemon.submit(StartTask("reach"))
    frozen = arm(daemon).copy()
    cycles(app, 20)
    assert np.allclose(arm(daemon), frozen, atol=2e-3)  # braked
    daemon.submit(Reset())
    cycles(app, 1)
    assert daemon.state is S.HOLD
    assert daemon.driver.state is LifecycleState.ACTIVE
    assert [e.state for e in events][-3:] == ["estop", "idle", "hold"]


def test_driver_fault_and_reset_while_it_persists(daemon_parts) -> None:
    app, events, _ = daemon_parts
    daemon = app.daemon
    driver = daemon.driver
    assert isinstance(driver, MujocoDriver)
    driver.inject_fault("arm_3", "over-temperature", 0x4310)
    cycles(app, 1)
    assert daemon.state is S.FAULT
    assert app.status()["fault"] == {"joint": "arm_3", "cause": "over-temperature",
                                        "code": 0x4310}
    failed = Reset()
    daemon.submit(failed)
    cycles(app, 1)
    assert daemon.state is S.FAULT  # the cause is still there: the reply says why
    assert failed.done.state is S.FAULT
    assert failed.done.error.startswith("reset failed: fault still present on ['arm_3']")
    driver.clear_injected_fault()
    daemon.submit(Reset())
    cycles(app, 1)
    assert daemon.state is S.HOLD
    # every step of each reset an event, the failed one's saying why
    assert [(e.state, e.reason) for e in events if e.kind == "recovery"] == [
        ("fault", "reset failed: fault still present on ['arm_3']"),
        ("fault", "brakes engaged, fault cleared")]


def test_base_velocity_dead_man(daemon_parts) -> None:
    app, events, _ = daemon_parts
    daemon = app.daemon
    daemon.submit(BaseVelocity(0.3, 0.0))
    for _ in range(10):  # refreshed every 0.2 s for 2 s
        cycles(app, 10)
        daemon.submit(BaseVelocity(0.3, 0.0))
    snap = daemon.last_snapshot
    assert snap is not None and snap.odometry.x > 0.3
    assert daemon.state is S.RUNNING
    cycles(app, 100)  # no refresh: the dead-man time-out (0.5 s) stops the base
    assert [e.reason for e in events if e.state == "stopping"] == [
        "base_velocity not refreshed (dead-man time-out)"]
    assert daemon.state is S.HOLD
    cycles(app, 50)  # the wheels' position loop settles
    x = daemon.last_snapshot.odometry.x
    cycles(app, 20)
    assert daemon.last_snapshot.odometry.x == pytest.approx(x, abs=1e-3)


def test_following_error_violation_holds() -> None:
    app, events, _ = make(following_error_arm=0.002)
    daemon = app.daemon
    try:
        daemon.submit(StartTask("reach"))
        cycles(app, 100)
        assert daemon.state is S.HOLD
        assert daemon.last_violation is not None
        assert daemon.last_violation.check == "following error"
        assert events[-1].kind == "violation"
        assert events[-1].reason.startswith("safety: following error on arm_")
    finally:
        daemon.close()


def test_violation_configured_as_fault_latches() -> None:
    app, _, _ = make(following_error_arm=0.002, on_violation="fault")
    daemon = app.daemon
    try:
        daemon.submit(StartTask("reach"))
        cycles(app, 100)
        assert daemon.state is S.FAULT
        assert daemon.driver.state is LifecycleState.INACTIVE  # brakes on
        daemon.submit(Reset())
        cycles(app, 1)
        assert daemon.state is S.HOLD
    finally:
        daemon.close()


def test_stop_keeps_the_platform_on_its_path(daemon_parts) -> None:
    """Driving a curve (wheel rates 2 and 4 rad/s), a stop ramps both wheels down in the
    same proportion (phase-synchronised): the platform stops on the arc it was on."""
    app, _, records = daemon_parts
    daemon = app.daemon
    daemon.submit(BaseVelocity(0.3, 0.4))
    for _ in range(10):  # 2 s: the wheels reach their rates (5 rad/s², 20 rad/s³)
        cycles(app, 10)
        daemon.submit(BaseVelocity(0.3, 0.4))
    cycles(app, 1)
    daemon.submit(Stop())
    start = len(records)
    cycles(app, 100)
    ramp = [r.v_ref[:2] for r in records[start:] if r.state == "stopping"]
    assert len(ramp) > 5
    moving = [v for v in ramp if abs(v[1]) > 1e-3]
    ratios = [v[0] / v[1] for v in moving]
    assert ratios == pytest.approx([0.5] * len(ratios), abs=1e-6)
    assert daemon.state is S.HOLD


def test_repeated_estop_stays_latched_and_never_stops_the_loop(daemon_parts) -> None:
    app, events, _ = daemon_parts
    daemon = app.daemon
    daemon.submit(StartTask("reach"))
    cycles(app, 5)
    daemon.submit(EStop("first"))
    daemon.submit(EStop("second, same cycle"))
    cycles(app, 1)
    daemon.submit(EStop("third, a cycle later"))
    cycles(app, 3)
    assert daemon.state is S.ESTOP
    assert app.loop.stats.cycles >= 9  # the loop went on
    assert [e.state for e in events].count("estop") == 1
    daemon.submit(Reset())
    cycles(app, 1)
    assert daemon.state is S.HOLD


def test_autostart_laps_ride_on_the_start_request(daemon_parts) -> None:
    """StartTask(laps=2): the task runs twice in a row, then the daemon holds."""
    app, _, _ = daemon_parts
    daemon = app.daemon
    cycles(app, 1)
    daemon.submit(StartTask("reach", laps=2))
    cycles(app, 1)
    assert daemon.laps_left == 1
    for _ in range(2000):
        cycles(app, 1)
        if len(app.tracking.laps) == 2:
            break
    cycles(app, 2)
    assert [task for task, _ in app.tracking.laps] == ["reach", "reach"]
    assert daemon.state is S.HOLD and daemon.laps_left == 0


def test_a_reload_sets_the_interpreter_switch_interval(daemon_parts) -> None:
    """The application, not the daemon, applies the process-wide setting."""
    import sys

    from wmmd.reload import diff

    app, _, _ = daemon_parts
    cfg = load_config(CONFIG)
    new = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, switch_interval_s=1e-3))
    before = sys.getswitchinterval()
    try:
        app.reconfigure(new, diff(cfg, new))
        assert sys.getswitchinterval() == 1e-3
    finally:
        sys.setswitchinterval(before)


def test_new_gains_need_a_retunable_controller_and_state_a_learning_one(daemon_parts) -> None:
    """The controller's optional capabilities are protocols, checked with isinstance."""
    from wmmd.reload import diff
    from wmmd.service import learned_state_source

    app, _, _ = daemon_parts
    daemon = app.daemon
    assert learned_state_source(daemon) is None  # pd_gravity learns nothing

    class Fixed:  # a controller that is neither Retunable nor Learning
        name = "fixed"
        update = daemon.controller.update

    daemon.controller = Fixed()
    cfg = load_config(CONFIG)
    gains = {**cfg.controller.gains,
             "arm_1": dataclasses.replace(cfg.controller.gains["arm_1"], d=0.5)}
    new = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, gains=gains))
    with pytest.raises(ValueError, match="controller fixed takes no new gains"):
        app.reconfigure(new, diff(cfg, new))


def test_a_late_cycle_pauses_the_reference_instead_of_jumping_it(daemon_parts) -> None:
    """Periods a late loop skipped (the drives kept the last setpoint meanwhile: here three
    extra driver periods between two cycles) do not advance the reference: the next
    setpoint is one period's step from the last, not four."""
    app, _, _ = daemon_parts
    daemon = app.daemon
    daemon.submit(StartTask("reach"))
    cycles(app, 40)  # well inside the move: the reference moves every period
    assert daemon.state is S.RUNNING
    before_t, before_q = daemon.trajectory_time, daemon._ref.q.copy()
    for _ in range(3):  # the drives' own cycles while the loop is late
        daemon.driver.read()
    cycles(app, 1)
    assert daemon.trajectory_time - before_t == pytest.approx(daemon.period, abs=1e-9)
    expected = daemon.trajectory.sample(before_t + daemon.period).q
    assert np.allclose(daemon._ref.q, expected, atol=1e-12), (daemon._ref.q, before_q)


def test_a_fault_between_the_state_check_and_the_write_names_its_cause(daemon_parts) -> None:
    """The bus's thread may fault the driver after the daemon saw it ACTIVE and before its
    write: the write is refused, and the daemon's FAULT names the driver's cause, not the
    refusal."""
    app, events, _ = daemon_parts
    daemon = app.daemon
    driver = daemon.driver
    write = driver.write

    def fault_then_write(command):  # what the bus's thread can do in between
        driver.fault(FaultEvent("arm_4", "node 6: heartbeat lost (none for 1001 ms)", 0x8130))
        write(command)

    driver.write = fault_then_write
    cycles(app, 1)
    assert daemon.state is S.FAULT
    assert daemon.sm.reason == "driver fault: node 6: heartbeat lost (none for 1001 ms)"
    assert events[-1].joint == "arm_4" and events[-1].code == 0x8130


class Buggy:
    """A controller with a bug: raises ZeroDivisionError in ``update`` while ``armed``,
    else answers as the real controller it wraps."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = inner.name
        self.armed = True

    def update(self, snap: Any, ref: Any, dt: float) -> Any:
        if self.armed:
            raise ZeroDivisionError("division by zero in the law")
        return self.inner.update(snap, ref, dt)


def test_an_exception_in_the_controller_faults_through_the_drivers_stop(
        daemon_parts, caplog: pytest.LogCaptureFixture) -> None:
    app, events, records = daemon_parts
    daemon = app.daemon
    daemon.submit(StartTask("reach"))
    cycles(app, 20)
    buggy = Buggy(daemon.controller)
    daemon.controller = buggy
    with caplog.at_level("ERROR", logger="wmmd.daemon"):
        cycles(app, 3)
    assert daemon.state is S.FAULT
    fault = daemon.driver.last_fault
    assert daemon.driver.state is LifecycleState.FAULT  # the driver's own stop ran
    assert fault is not None and "ZeroDivisionError" in fault.cause
    assert "exception in the controller" in daemon.sm.reason
    assert events[-1].state == "fault" and "division by zero" in events[-1].reason
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert len(tracebacks) == 1 and "ZeroDivisionError" in caplog.text
    assert records[-1].state == "fault"  # the loop goes on, its records too
    assert app.status()["state"] == "fault"
    buggy.armed = False
    daemon.submit(Reset())
    cycles(app, 1)
    assert daemon.state is S.HOLD and daemon.driver.state is LifecycleState.ACTIVE


def test_a_hook_that_raises_every_cycle_is_logged_once_and_faults_once(
        daemon_parts, caplog: pytest.LogCaptureFixture) -> None:
    app, events, records = daemon_parts
    daemon = app.daemon
    n = len(records)

    def broken_hook() -> None:
        raise KeyError("no such key")

    app.cycle_hooks.insert(0, broken_hook)
    with caplog.at_level("ERROR", logger="wmmd.daemon"):
        cycles(app, 5)
    assert daemon.exceptions == 5
    assert len([r for r in caplog.records if r.exc_info]) == 1
    assert [e.state for e in events].count("fault") == 1
    assert "cycle hook" in daemon.sm.reason and "broken_hook" in daemon.sm.reason
    assert len(records) == n + 5  # the record sinks ran in every cycle


def test_an_exception_building_the_command_faults_and_reset_recovers(daemon_parts) -> None:
    app, _events, _ = daemon_parts
    daemon = app.daemon
    inner = daemon.controller

    class BadOutput:
        """A controller whose output cannot be turned into a drive command."""

        name = inner.name

        def update(self, snap: Any, ref: Any, dt: float) -> Any:
            out = inner.update(snap, ref, dt)
            return dataclasses.replace(out, setpoint=out.setpoint[:1])

    daemon.controller = BadOutput()
    cycles(app, 2)
    assert daemon.state is S.FAULT and daemon.driver.state is LifecycleState.FAULT
    assert "exception in the command's assembly" in daemon.sm.reason
    daemon.controller = inner
    daemon.submit(Reset())
    cycles(app, 1)
    assert daemon.state is S.HOLD


def make_learning(**safety: Any) -> Application:
    """The test daemon with ``fnn_ekf`` (bounded FNN terms) instead of ``pd_gravity``."""
    cfg: WmmdConfig = load_config(CONFIG)
    gains = {n: dataclasses.replace(g, fnn_limit=5.0) for n, g in cfg.controller.gains.items()}
    cfg = dataclasses.replace(
        cfg, autostart=False, controller=dataclasses.replace(
            cfg.controller, kind="fnn_ekf", gains=gains),
        safety=dataclasses.replace(cfg.safety, **safety))
    app = build_app(cfg, lockstep=True)
    app.daemon.start()
    return app


def stat(app: Application, key: str) -> int:
    """The learning statistic ``key`` of the daemon's controller."""
    controller = app.daemon.controller
    assert isinstance(controller, Learning)
    return int(controller.stats()[key])


def samples(app: Application) -> int:
    return stat(app, "samples")


def test_a_fault_and_its_reset_keep_the_learned_state_and_the_odometry() -> None:
    """Issue 15: recovered by one reset with nothing lost (the FNN's parameters unchanged
    by the fault and the reset, learning going on after it; the odometry continued)."""
    app = make_learning()
    daemon = app.daemon
    try:
        daemon.submit(StartTask("reach"))
        cycles(app, 60)
        driver = daemon.driver
        assert isinstance(driver, MujocoDriver)
        driver.inject_fault("arm_3", "over-temperature", 0x4310)
        cycles(app, 1)
        assert daemon.state is S.FAULT
        controller = daemon.controller
        assert isinstance(controller, Learning)
        meta, arrays = controller.fnn.export_state()
        learned = samples(app)
        snap = daemon.last_snapshot
        assert snap is not None and snap.odometry.x > 0.05  # the task moved the base
        x, y = snap.odometry.x, snap.odometry.y
        cycles(app, 5)
        driver.clear_injected_fault()
        daemon.submit(Reset())
        cycles(app, 1)
        assert daemon.state is S.HOLD
        meta_after, arrays_after = controller.fnn.export_state()
        assert meta_after == meta and arrays_after.keys() == arrays.keys()
        assert all(np.array_equal(arrays[k], arrays_after[k]) for k in arrays)
        after = daemon.last_snapshot
        assert after is not None
        assert math.hypot(after.odometry.x - x, after.odometry.y - y) < 1e-3  # braked, kept
        cycles(app, 2)
        assert samples(app) > learned  # learning goes on from where it was
    finally:
        daemon.close()


def test_learning_pauses_in_a_hold_after_a_violation_until_the_next_motion() -> None:
    app = make_learning(following_error_arm=0.002)
    daemon = app.daemon
    try:
        cycles(app, 5)
        assert samples(app) > 0  # it learns in HOLD
        daemon.submit(StartTask("reach"))
        cycles(app, 100)
        assert daemon.state is S.HOLD and daemon.last_violation is not None
        held, paused = samples(app), stat(app, "paused")
        cycles(app, 20)
        assert samples(app) == held
        assert stat(app, "paused") == paused + 20
        daemon.supervisor.options = dataclasses.replace(daemon.supervisor.options,
                                                        following_error_arm=0.5)
        daemon.submit(StartTask("reach"))
        cycles(app, 5)
        assert daemon.state is S.RUNNING
        assert samples(app) > held
    finally:
        daemon.close()


def stale_arm_2(app: Application, monkeypatch: pytest.MonkeyPatch) -> dict[str, bool]:
    """A switch (``["on"]``) that marks arm_2's samples STALE: the MuJoCo plant never misses
    a sample, a bus would."""
    driver = app.daemon.driver
    stale = {"on": False}
    real_read = driver._read

    def read() -> Snapshot:
        snap = real_read()
        if stale["on"]:
            status = snap.status.copy()
            status[3] |= JointStatus.STALE
            snap = dataclasses.replace(snap, status=status)
        return snap

    monkeypatch.setattr(driver, "_read", read)
    return stale


def test_a_state_violation_in_hold_still_commands_the_hold(
        monkeypatch: pytest.MonkeyPatch) -> None:
    app, events, records = make()
    daemon = app.daemon
    stale = stale_arm_2(app, monkeypatch)
    try:
        cycles(app, 3)
        stale["on"] = True
        cycles(app, daemon.supervisor.options.stale_cycles + 3)
        assert daemon.state is S.HOLD
        assert daemon.last_violation is not None
        assert daemon.last_violation.check == "stale data"
        assert [e.kind for e in events].count("violation") == 1  # named once while it lasts
        assert records[-1].terms, "the held cycle commanded nothing"
    finally:
        daemon.close()


def test_learning_pauses_while_a_joint_sample_is_not_ok(monkeypatch: pytest.MonkeyPatch) -> None:
    app = make_learning()
    daemon = app.daemon
    stale = stale_arm_2(app, monkeypatch)
    try:
        cycles(app, 5)
        before = samples(app)
        assert before > 0
        stale["on"] = True
        cycles(app, 2)  # fewer than safety.stale_cycles: no violation, still HOLD
        assert daemon.state is S.HOLD and daemon.last_violation is None
        assert samples(app) == before
        stale["on"] = False
        cycles(app, 1)  # the first good cycle has no pair: the one before was not trusted
        assert samples(app) == before
        cycles(app, 1)
        assert samples(app) == before + 1
    finally:
        daemon.close()


def below_arm_2(app: Application) -> dict[str, bool]:
    """A switch (``["on"]``) that puts arm_2's upper position limit under its hold pose: a
    state violation with every joint's sample OK (no status bit to pause on)."""
    sup = app.daemon.supervisor
    limit = sup.pos_max.copy()
    switch = {"on": False}
    real_check = sup.check_state

    def check_state(snap: Snapshot) -> Any:
        sup.pos_max = np.where(np.arange(limit.size) == 3, -10.0, limit) if switch["on"] \
            else limit
        return real_check(snap)

    sup.check_state = check_state  # type: ignore[method-assign]
    return switch


@pytest.mark.parametrize("trip", ["position", "stale"])
def test_a_state_violation_while_in_hold_pauses_learning_until_the_next_motion(
        trip: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 14: in HOLD from start-up (learning), a state violation (a position limit, or
    a stale joint past safety.stale_cycles) pauses learning from its cycle on, and the HOLD
    after it stays paused once the violation has cleared."""
    app = make_learning()
    daemon = app.daemon
    switch = below_arm_2(app) if trip == "position" else stale_arm_2(app, monkeypatch)
    try:
        cycles(app, 5)
        assert daemon.state is S.HOLD and daemon.last_violation is None
        before, paused = samples(app), stat(app, "paused")
        assert before > 0  # it learns in HOLD
        switch["on"] = True
        n = 1 if trip == "position" else daemon.supervisor.options.stale_cycles + 1
        cycles(app, n)
        assert daemon.last_violation is not None and daemon.state is S.HOLD
        switch["on"] = False
        cycles(app, 20)
        assert samples(app) == before
        assert stat(app, "paused") == paused + n + 20
        daemon.submit(StartTask("reach"))
        cycles(app, 3)
        assert daemon.state is S.RUNNING and samples(app) > before
    finally:
        daemon.close()


def test_a_command_trip_in_hold_pauses_learning_from_the_next_cycle() -> None:
    """A command refused by the supervisor (not written): the cycle's own step learned from
    two trusted samples before the command existed; no pair spans the unwritten command,
    and the HOLD after it learns nothing."""
    app = make_learning()
    daemon = app.daemon
    sup = daemon.supervisor
    real_check = sup.check_command
    trip = {"on": False}

    def check_command(effort: np.ndarray, setpoint: np.ndarray) -> Any:
        return Violation("effort limit", "arm_2", 1e3, 1.0) if trip["on"] else \
            real_check(effort, setpoint)

    sup.check_command = check_command  # type: ignore[method-assign]
    try:
        cycles(app, 5)
        trip["on"] = True
        cycles(app, 1)
        trip["on"] = False
        assert daemon.last_violation is not None and daemon.state is S.HOLD
        after_trip = samples(app)
        cycles(app, 20)
        assert samples(app) == after_trip
    finally:
        daemon.close()
