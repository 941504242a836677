"""The driver contract: what every backend guarantees, run against each of BACKENDS.

Timing is counted in control cycles (one ``read()`` each), never in wall-clock sleeps.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from drivers.base import (
    CommandError,
    DriveMode,
    Driver,
    DriverError,
    JointCommand,
    JointStatus,
    LifecycleError,
    LifecycleState,
    Pose2D,
    Snapshot,
)
from tests.contract.backends import BACKENDS, GEOMETRY, MARKS, BackendFactory

S = LifecycleState
HOLD_TOLERANCE = 2e-3  # rad: how far a joint may creep while held (brake or servo hold)
FAULT_JOINT = "arm_3"


@pytest.fixture(params=[pytest.param(name, marks=MARKS.get(name, ())) for name in sorted(BACKENDS)])
def backend(request: pytest.FixtureRequest) -> BackendFactory:
    return BACKENDS[request.param]()


@pytest.fixture
def driver(backend: BackendFactory) -> Iterator[Driver]:
    d = backend.make()
    yield d
    d.shutdown()


def enter(backend: BackendFactory, d: Driver, state: LifecycleState) -> Driver:
    """Bring a fresh driver ``d`` into ``state`` through allowed transitions."""
    if state is S.FINALIZED:
        d.shutdown()
        return d
    if state is not S.UNCONFIGURED:
        d.configure()
    if state is S.ACTIVE:
        d.activate()
    if state is S.FAULT:
        backend.inject_fault(d, FAULT_JOINT)
    assert d.state is state
    return d


def run(d: Driver, cycles: int, command: Callable[[Snapshot], dict[str, JointCommand]]
        | None = None) -> Snapshot:
    """Read ``cycles`` times, writing ``command(snapshot)`` after each read if given."""
    snap = d.read()
    for _ in range(cycles - 1):
        if command is not None:
            d.write(command(snap))
        snap = d.read()
    return snap


def hold_command(d: Driver, snap: Snapshot, **override: JointCommand) -> dict[str, JointCommand]:
    """Hold every joint where ``snap`` has it (velocity drives at rest); ``override`` wins."""
    cmd = {joint.name: JointCommand.for_mode(
               joint.mode, float(q) if joint.mode is DriveMode.POSITION else 0.0)
           for joint, q in zip(d.joints, snap.position, strict=True)}
    return cmd | override


def assert_state(d: Driver, state: LifecycleState) -> None:
    """Assert the driver's state (a call, so that type narrowing does not carry over)."""
    assert d.state is state, f"state {d.state.name}, expected {state.name}"


def index(d: Driver, name: str) -> int:
    return d.joint_names.index(name)


# -- lifecycle -----------------------------------------------------------------------

ALLOWED = {  # operation -> {from state: to state}
    "configure": {S.UNCONFIGURED: S.INACTIVE},
    "activate": {S.INACTIVE: S.ACTIVE},
    "deactivate": {S.ACTIVE: S.INACTIVE},
    "reset_fault": {S.FAULT: S.INACTIVE},
}


@pytest.mark.parametrize("state", list(S), ids=lambda s: s.name)
@pytest.mark.parametrize("operation", sorted(ALLOWED))
def test_transition_allowed_or_refused(backend, driver, state, operation):
    enter(backend, driver, state)
    target = ALLOWED[operation].get(state)
    if target is None:
        with pytest.raises(LifecycleError):
            getattr(driver, operation)()
        assert driver.state is state
        return
    if operation == "reset_fault":
        backend.clear_fault(driver, FAULT_JOINT)
    getattr(driver, operation)()
    assert driver.state is target


@pytest.mark.parametrize("state", list(S), ids=lambda s: s.name)
def test_shutdown_is_idempotent_from_every_state(backend, driver, state):
    enter(backend, driver, state)
    driver.shutdown()
    assert driver.state is S.FINALIZED
    driver.shutdown()
    assert driver.state is S.FINALIZED
    with pytest.raises(LifecycleError):
        driver.read()


@pytest.mark.parametrize("state", list(S), ids=lambda s: s.name)
def test_read_only_in_inactive_active_fault(backend, driver, state):
    enter(backend, driver, state)
    if state in (S.INACTIVE, S.ACTIVE, S.FAULT):
        assert isinstance(driver.read(), Snapshot)
    else:
        with pytest.raises(LifecycleError):
            driver.read()
    assert driver.state is state


# -- snapshots -----------------------------------------------------------------------

def check_snapshot(d: Driver, snap: Snapshot) -> None:
    n = len(d.joints)
    for arr in (snap.position, snap.velocity, snap.effort):
        assert isinstance(arr, np.ndarray)
        assert arr.shape == (n,)
        assert arr.dtype == np.float64
        assert np.all(np.isfinite(arr))
    assert snap.status.shape == (n,)
    assert snap.status.dtype == np.int32
    assert isinstance(snap.t, float) and math.isfinite(snap.t)
    assert isinstance(snap.odometry, Pose2D)
    assert all(math.isfinite(v) for v in (snap.odometry.x, snap.odometry.y,
                                          snap.odometry.theta))


def test_snapshots_well_formed_with_strictly_increasing_time(driver):
    driver.configure()
    snaps = [driver.read() for _ in range(3)]
    driver.activate()
    snaps += [driver.read() for _ in range(3)]
    driver.deactivate()
    snaps += [driver.read() for _ in range(3)]
    for snap in snaps:
        check_snapshot(driver, snap)
    times = [s.t for s in snaps]
    assert all(b > a for a, b in itertools.pairwise(times))


def test_status_flags_follow_the_drives(backend, driver):
    driver.configure()
    assert np.all(driver.read().status & JointStatus.NOT_ENABLED)
    driver.activate()
    assert settles(driver, lambda snap: bool(np.all(snap.status == JointStatus.OK)))
    backend.inject_fault(driver, FAULT_JOINT)
    status = driver.read().status
    assert status[index(driver, FAULT_JOINT)] & JointStatus.FAULT
    assert np.all(status & JointStatus.NOT_ENABLED)


# -- commands ------------------------------------------------------------------------

@pytest.mark.parametrize("state", [S.UNCONFIGURED, S.INACTIVE, S.FAULT, S.FINALIZED],
                         ids=lambda s: s.name)
def test_write_refused_unless_active(backend, driver, state):
    enter(backend, driver, state)
    before = driver.read() if state in (S.INACTIVE, S.FAULT) else None
    push = hold_command(driver, before, arm_1=JointCommand(position=1.0, effort_offset=50.0),
                        wheel_l=JointCommand(velocity=5.0)) if before is not None else {}
    with pytest.raises(LifecycleError):
        driver.write(push)
    assert driver.state is state
    if before is not None:  # and it had no effect: the joints stay on their brakes
        after = run(driver, 25)
        np.testing.assert_allclose(after.position, before.position, atol=HOLD_TOLERANCE)


def bad_commands(d: Driver, snap: Snapshot) -> dict[str, dict[str, JointCommand]]:
    good = hold_command(d, snap)
    missing = dict(good)
    del missing["arm_2"]
    return {
        "undeclared interface": {**good, "arm_1": JointCommand(position=0.0, effort=1.0)},
        "primary interface missing": {**good, "arm_1": JointCommand(effort_offset=1.0)},
        "missing joint": missing,
        "unknown joint": {**good, "arm_7": JointCommand(position=0.0)},
        "NaN": {**good, "arm_1": JointCommand(position=math.nan)},
        "inf offset": {**good, "wheel_l": JointCommand(velocity=0.0, effort_offset=math.inf)},
    }


@pytest.mark.parametrize("case", ["undeclared interface", "primary interface missing",
                                  "missing joint", "unknown joint", "NaN", "inf offset"])
def test_invalid_command_refused_and_changes_nothing(driver, case):
    driver.configure()
    driver.activate()
    snap = driver.read()
    driver.write(hold_command(driver, snap))
    with pytest.raises(CommandError):
        driver.write(bad_commands(driver, snap)[case])
    assert driver.state is S.ACTIVE
    after = run(driver, 25)  # the last valid command (hold) is still the one applied
    np.testing.assert_allclose(after.position, snap.position, atol=HOLD_TOLERANCE)


def test_deactivation_leaves_no_stale_command(driver):
    driver.configure()
    driver.activate()
    snap = driver.read()
    arm_1 = index(driver, "arm_1")
    push = hold_command(driver, snap, arm_1=JointCommand(position=float(snap.position[arm_1]),
                                                         effort_offset=200.0),
                        wheel_l=JointCommand(velocity=5.0, effort_offset=10.0))
    moving = run(driver, 5, lambda s: push)
    assert abs(moving.position[arm_1] - snap.position[arm_1]) > 1e-3
    driver.deactivate()
    held = driver.read()
    after = run(driver, 50)
    np.testing.assert_allclose(after.position, held.position, atol=HOLD_TOLERANCE)
    driver.activate()  # and re-activation does not bring the old command back
    again = run(driver, 25)
    np.testing.assert_allclose(again.position, held.position, atol=HOLD_TOLERANCE)


def test_activation_holds_the_measured_position(driver):
    driver.configure()
    driver.activate()
    start = driver.read()
    goal = start.position[index(driver, "arm_2")] + 0.4
    ramp = iter(np.linspace(start.position[index(driver, "arm_2")], goal, 40))
    run(driver, 40, lambda s: hold_command(driver, start,
                                           arm_2=JointCommand(position=float(next(ramp)))))
    run(driver, 25, lambda s: hold_command(driver, start, arm_2=JointCommand(position=goal)))
    driver.deactivate()
    before = run(driver, 10)
    driver.activate()
    after = run(driver, 25)  # no command yet: every joint stays where it was
    np.testing.assert_allclose(after.position, before.position, atol=HOLD_TOLERANCE)
    assert abs(after.position[index(driver, "arm_2")] - goal) < 0.02


# -- faults --------------------------------------------------------------------------

def test_fault_stops_the_drives_and_refuses_writes(backend, driver):
    driver.configure()
    driver.activate()
    snap = driver.read()
    push = hold_command(driver, snap, wheel_l=JointCommand(velocity=5.0),
                        wheel_r=JointCommand(velocity=5.0))
    run(driver, 10, lambda s: push)
    backend.inject_fault(driver, FAULT_JOINT)
    assert driver.state is S.FAULT
    fault = driver.last_fault
    assert fault is not None and fault.joint == FAULT_JOINT
    with pytest.raises(LifecycleError):
        driver.write(push)
    stopped = run(driver, 10)
    after = run(driver, 40)
    np.testing.assert_allclose(after.position, stopped.position, atol=HOLD_TOLERANCE)


def test_reset_fault_fails_while_the_cause_persists(backend, driver):
    enter(backend, driver, S.FAULT)
    with pytest.raises(DriverError):
        driver.reset_fault()
    assert_state(driver, S.FAULT)
    assert driver.read().status[index(driver, FAULT_JOINT)] & JointStatus.FAULT
    backend.clear_fault(driver, FAULT_JOINT)
    driver.reset_fault()
    assert_state(driver, S.INACTIVE)
    assert driver.last_fault is None
    assert not np.any(driver.read().status & JointStatus.FAULT)
    driver.activate()
    assert_state(driver, S.ACTIVE)


# -- odometry and drives -------------------------------------------------------------

SETTLE_CYCLES = 50
"""Reads within which a status must hold: on the bus one read's TPDOs may come after its
deadline (STALE for that cycle) in a guest of a loaded host; in the simulation the first."""


def settles(d: Driver, ok: Callable[[Snapshot], bool]) -> bool:
    """Whether ``ok`` holds for a snapshot within :data:`SETTLE_CYCLES` reads."""
    return any(ok(d.read()) for _ in range(SETTLE_CYCLES))


def drive_wheels(d: Driver, left: float, right: float, cycles: int) -> tuple[Snapshot,
                                                                            Snapshot]:
    """The snapshots before and after ``cycles`` cycles of the wheels at ``left``, ``right``
    (rad/s); the last one read once both wheels' samples come from the same SYNC (on the bus
    one wheel's TPDO may miss a cycle's deadline, its position then a cycle old)."""
    d.configure()
    d.activate()
    start = d.read()
    cmd = hold_command(d, start, wheel_l=JointCommand(velocity=left),
                       wheel_r=JointCommand(velocity=right))
    end = run(d, cycles, lambda s: cmd)
    wheels = [index(d, w) for w in ("wheel_l", "wheel_r")]
    for _ in range(SETTLE_CYCLES):
        if not np.any(end.status[wheels] & JointStatus.STALE):
            break
        d.write(cmd)
        end = d.read()
    return start, end


def test_odometry_forward_grows_x_by_r_dphi(driver):
    start, end = drive_wheels(driver, 3.0, 3.0, 60)
    dl, dr = (end.position[index(driver, w)] - start.position[index(driver, w)]
              for w in ("wheel_l", "wheel_r"))
    assert dl > 2.0 and dr > 2.0
    r = GEOMETRY.wheel_radius
    assert end.odometry.x - start.odometry.x == pytest.approx(r * (dl + dr) / 2, rel=1e-3)
    assert abs(end.odometry.theta - start.odometry.theta) < 1e-3
    if end.true_pose is not None and start.true_pose is not None:
        assert end.true_pose.x - start.true_pose.x == pytest.approx(r * dl, rel=0.05)


def test_odometry_turn_rotates_by_2_r_dphi_over_track(driver):
    start, end = drive_wheels(driver, -2.0, 2.0, 60)
    dl, dr = (end.position[index(driver, w)] - start.position[index(driver, w)]
              for w in ("wheel_l", "wheel_r"))
    assert dr > 1.5 and dl < -1.5
    r, b = GEOMETRY.wheel_radius, GEOMETRY.track
    turn = end.odometry.theta - start.odometry.theta
    assert turn == pytest.approx(r * (dr - dl) / b, rel=1e-9)
    assert turn == pytest.approx(r * dr * 2 / b, rel=0.02)
    assert math.hypot(end.odometry.x, end.odometry.y) < 1e-2
    if end.true_pose is not None and start.true_pose is not None:
        assert end.true_pose.theta - start.true_pose.theta == pytest.approx(turn, rel=0.05)


def test_position_drive_reaches_its_setpoint(driver):
    driver.configure()
    driver.activate()
    start = driver.read()
    pos = [i for i, j in enumerate(driver.joints) if j.mode is DriveMode.POSITION]
    goal = start.position.copy()
    goal[pos] += 0.2
    steps = 25  # 0.2 rad in 25 cycles: 0.4 rad/s at 20 ms, within 1.26 rad/s
    k = 0

    def ramp(snap: Snapshot) -> dict[str, JointCommand]:
        nonlocal k
        k = min(k + 1, steps)
        target = start.position + (goal - start.position) * k / steps
        return {**hold_command(driver, start),
                **{driver.joints[i].name: JointCommand(position=float(target[i]))
                   for i in pos}}

    end = run(driver, steps + 50, ramp)
    np.testing.assert_allclose(end.position[pos], goal[pos], atol=0.01)
    np.testing.assert_allclose(end.velocity[pos], 0.0, atol=0.01)


def test_velocity_drive_reaches_its_rate(driver):
    _, end = drive_wheels(driver, 2.0, -1.0, 60)
    assert end.velocity[index(driver, "wheel_l")] == pytest.approx(2.0, abs=0.05)
    assert end.velocity[index(driver, "wheel_r")] == pytest.approx(-1.0, abs=0.05)
