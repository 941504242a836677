"""Each supervisor check trips on its own, with the joint, value and limit named."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import DriveMode, JointRole, JointSpec, JointStatus, Pose2D, Snapshot
from wmmd.safety import SafetyOptions, Supervisor

JOINTS = [
    JointSpec("wheel_l", DriveMode.VELOCITY, -math.inf, math.inf, 10.0, 20.0,
              JointRole.WHEEL_LEFT),
    JointSpec("arm_1", DriveMode.POSITION, -2.0, 2.0, 1.0, 100.0, JointRole.ARM),
    JointSpec("arm_2", DriveMode.POSITION, -1.0, 1.0, 1.0, 50.0, JointRole.ARM),
]
OPTS = SafetyOptions(position_margin=0.01, velocity_factor=1.25, following_error_arm=0.2,
                     following_error_wheel=5.0, stale_cycles=2)


def snap(q: list[float] | None = None, v: list[float] | None = None,
         effort: list[float] | None = None, status: list[int] | None = None) -> Snapshot:
    return Snapshot(
        t=0.0,
        position=np.array(q or [0.0, 0.0, 0.0]),
        velocity=np.array(v or [0.0, 0.0, 0.0]),
        effort=np.array(effort or [0.0, 0.0, 0.0]),
        status=np.array(status or [0, 0, 0], dtype=np.int32),
        odometry=Pose2D())


@pytest.fixture
def sup() -> Supervisor:
    return Supervisor(JOINTS, OPTS)


def test_good_state_passes(sup: Supervisor) -> None:
    assert sup.check_state(snap(q=[100.0, 1.9, -0.9], v=[12.0, 1.2, -1.2])) is None


def test_position_above_limit(sup: Supervisor) -> None:
    v = sup.check_state(snap(q=[0.0, 2.02, 0.0]))
    assert v is not None
    assert (v.check, v.joint, v.value, v.limit) == ("position above limit", "arm_1", 2.02, 2.01)


def test_position_below_limit(sup: Supervisor) -> None:
    v = sup.check_state(snap(q=[0.0, 0.0, -1.05]))
    assert v is not None and (v.check, v.joint) == ("position below limit", "arm_2")


def test_velocity_limit(sup: Supervisor) -> None:
    v = sup.check_state(snap(v=[0.0, 0.0, -1.3]))
    assert v is not None
    assert (v.check, v.joint, v.value, v.limit) == ("velocity limit", "arm_2", 1.3, 1.25)


@pytest.mark.parametrize("field", ["q", "v", "effort"])
def test_non_finite_numbers(sup: Supervisor, field: str) -> None:
    values = [0.0, math.nan, 0.0]
    kwargs: dict[str, list[float]] = {field: values}
    v = sup.check_state(snap(**kwargs))  # type: ignore[arg-type]
    assert v is not None and v.check.startswith("non-finite") and v.joint == "arm_1"


def test_drive_fault_flag(sup: Supervisor) -> None:
    v = sup.check_state(snap(status=[0, 0, int(JointStatus.FAULT)]))
    assert v is not None and (v.check, v.joint) == ("drive fault", "arm_2")


def test_a_drive_that_is_not_enabled_trips_at_once(sup: Supervisor) -> None:
    """A drive that left operation by itself (switch on disabled, quick stop) while the
    daemon commands it: no control or learning goes on with a dead joint."""
    v = sup.check_state(snap(status=[0, 0, int(JointStatus.NOT_ENABLED)]))
    assert v is not None and (v.check, v.joint) == ("drive not enabled", "arm_2")


def test_stale_data_tolerated_for_the_configured_cycles(sup: Supervisor) -> None:
    stale = snap(status=[int(JointStatus.STALE), 0, 0])
    assert sup.check_state(stale) is None
    assert sup.check_state(stale) is None
    v = sup.check_state(stale)
    assert v is not None and (v.check, v.joint, v.value) == ("stale data", "wheel_l", 3.0)


def test_fresh_sample_resets_the_stale_count(sup: Supervisor) -> None:
    stale = snap(status=[0, int(JointStatus.MISSING), 0])
    sup.check_state(stale)
    sup.check_state(stale)
    assert sup.check_state(snap()) is None
    assert sup.check_state(stale) is None


def test_following_error(sup: Supervisor) -> None:
    measured = np.array([0.0, 0.5, 0.0])
    assert sup.check_following(measured, np.array([4.9, 0.69, 0.0])) is None
    v = sup.check_following(measured, np.array([0.0, 0.75, 0.0]))
    assert v is not None and (v.check, v.joint) == ("following error", "arm_1")
    assert v.value == pytest.approx(0.25)
    v = sup.check_following(measured, np.array([5.5, 0.5, 0.0]))
    assert v is not None and (v.joint, v.limit) == ("wheel_l", 5.0)


def test_command_effort_limit(sup: Supervisor) -> None:
    ok = np.zeros(3)
    assert sup.check_command(np.array([20.0, -100.0, 50.0]), ok) is None
    v = sup.check_command(np.array([0.0, 0.0, 50.5]), ok)
    assert v is not None and (v.check, v.joint, v.limit) == ("effort limit", "arm_2", 50.0)


def test_command_not_finite(sup: Supervisor) -> None:
    v = sup.check_command(np.array([0.0, math.inf, 0.0]), np.zeros(3))
    assert v is not None and (v.check, v.joint) == ("effort limit", "arm_1")
    v = sup.check_command(np.zeros(3), np.array([math.nan, 0.0, 0.0]))
    assert v is not None and (v.check, v.joint) == ("non-finite setpoint", "wheel_l")


def test_term_within_its_bound_passes(sup: Supervisor) -> None:
    bound = np.array([1.0, 4.0, 2.0])
    terms = {"fnn": np.array([-1.0, 3.9, 0.0]), "robust": np.array([50.0, 50.0, 50.0])}
    assert sup.check_bounds(terms, {"fnn": bound}) is None  # at the bound; unbounded term
    assert sup.check_bounds(terms, {}) is None


@pytest.mark.parametrize("value", [4.01, -4.01, math.nan, math.inf])
def test_term_beyond_its_bound_trips(sup: Supervisor, value: float) -> None:
    terms = {"fnn": np.array([0.5, value, 0.0])}
    v = sup.check_bounds(terms, {"fnn": np.array([1.0, 4.0, 2.0])})
    assert v is not None and (v.check, v.joint, v.limit) == ("fnn bound", "arm_1", 4.0)
    assert v.value == abs(value) or math.isnan(v.value)


def test_every_bounded_term_is_checked(sup: Supervisor) -> None:
    terms = {"fnn": np.zeros(3), "robust": np.array([0.0, 0.0, -2.5])}
    bounds = {"fnn": np.ones(3), "robust": np.array([1.0, 1.0, 2.0])}
    v = sup.check_bounds(terms, bounds)
    assert v is not None and (v.check, v.joint, v.value) == ("robust bound", "arm_2", 2.5)


def test_a_violation_names_its_limit_in_words(sup: Supervisor) -> None:
    v = sup.check_command(np.zeros(3), np.array([0.0, 0.0, math.inf]))
    assert v is not None and v.limit == 0.0
    assert str(v) == "non-finite setpoint on arm_2: inf (limit 0)"


def test_reset_restarts_the_stale_count(sup: Supervisor) -> None:
    """After a reset of the drives, a joint gets its full tolerance of stale samples."""
    stale = snap(status=[0, int(JointStatus.STALE), 0])
    sup.check_state(stale)
    sup.check_state(stale)
    sup.reset()
    assert sup.check_state(stale) is None
    assert sup.check_state(stale) is None
    v = sup.check_state(stale)
    assert v is not None and (v.check, v.joint, v.value) == ("stale data", "arm_1", 3.0)


def test_a_fresh_sample_gives_back_the_full_stale_tolerance(sup: Supervisor) -> None:
    stale, fresh = snap(status=[int(JointStatus.MISSING), 0, 0]), snap()
    sup.check_state(stale)
    sup.check_state(stale)
    assert sup.check_state(fresh) is None
    assert sup.check_state(stale) is None
    assert sup.check_state(stale) is None
    v = sup.check_state(stale)
    assert v is not None and (v.check, v.value, v.limit) == ("stale data", 3.0, 2.0)


def test_drive_fault_reports_the_status_word(sup: Supervisor) -> None:
    v = sup.check_state(snap(status=[0, int(JointStatus.FAULT), 0]))
    assert v is not None
    assert (v.check, v.joint, v.value, v.limit) == ("drive fault", "arm_1",
                                                    float(JointStatus.FAULT), 0.0)


@pytest.mark.parametrize("field, name", [("q", "position"), ("v", "velocity"),
                                         ("effort", "effort")])
def test_non_finite_names_the_quantity(sup: Supervisor, field: str, name: str) -> None:
    kwargs: dict[str, list[float]] = {field: [math.inf, 0.0, 0.0]}
    v = sup.check_state(snap(**kwargs))  # type: ignore[arg-type]
    assert v is not None and (v.check, v.joint, v.limit) == (f"non-finite {name}", "wheel_l",
                                                             0.0)


def test_following_error_at_its_limit_passes(sup: Supervisor) -> None:
    measured = np.zeros(3)
    assert sup.check_following(measured, np.array([5.0, 0.2, -0.2])) is None
    assert sup.check_following(measured, np.array([math.nan, 0.0, 0.0])) is not None


def test_position_below_limit_names_value_and_limit(sup: Supervisor) -> None:
    assert sup.check_state(snap(q=[0.0, 0.0, -1.005])) is None  # within the margin
    v = sup.check_state(snap(q=[0.0, 0.0, -1.05]))
    assert v is not None and (v.check, v.joint, v.value) == ("position below limit", "arm_2",
                                                             -1.05)
    assert v.limit == pytest.approx(-1.01)


def test_state_exactly_at_its_limits_passes(sup: Supervisor) -> None:
    """The limits are inclusive: positions at limit ± margin, speed at factor × limit."""
    at = snap(q=[0.0, 2.0 + 0.01, -1.0 - 0.01], v=[12.5, -1.25, 1.25])
    assert sup.check_state(at) is None
