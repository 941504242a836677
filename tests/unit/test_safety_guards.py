"""The daemon acts on the supervisor's state and bound checks (real MuJoCo, in lockstep).

tests/unit/test_safety.py checks each supervisor check alone; these check that the daemon's
cycle consults them: with a check left out of the cycle, these tests fail.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from drivers.base import FloatArray, LifecycleState, Snapshot
from drivers.mujoco import MujocoDriver
from tests.unit.test_daemon import cycles, make
from wmmd.control.base import Controller, ControlOutput
from wmmd.plan.moves import Sample
from wmmd.requests import StartTask
from wmmd.states import DaemonState as S

PUSH = 40.0
"""N·m on wheel_l from outside, twice its drive's effort limit: the wheel speeds up by
≈ 5 rad/s per 20 ms cycle, past 1.25 × 10 rad/s within a few cycles."""


def test_a_wheel_pushed_past_its_velocity_limit_faults_the_daemon() -> None:
    """An outside torque spins a wheel up: the state check trips on its speed (the
    wheel's following-error limit of 10 rad would trip only ≈ 10 cycles later)."""
    app, events, _ = make(on_violation="fault")
    daemon = app.daemon
    try:
        driver = daemon.driver
        assert isinstance(driver, MujocoDriver)
        cycles(app, 5)
        assert daemon.state is S.HOLD
        dof = driver.model.joint("wheel_l").dofadr[0]
        driver.data.qfrc_applied[dof] = PUSH
        for _ in range(50):  # ≥ 10× the cycles it takes
            cycles(app, 1)
            if daemon.state is not S.HOLD:
                break
        driver.data.qfrc_applied[dof] = 0.0
        assert daemon.state is S.FAULT
        v = daemon.last_violation
        assert v is not None and (v.check, v.joint, v.limit) == ("velocity limit", "wheel_l",
                                                                 12.5)
        assert v.value > 12.5
        assert events[-1].kind == "violation" and events[-1].joint == "wheel_l"
        assert daemon.driver.state is LifecycleState.INACTIVE  # drives off, brakes on
    finally:
        daemon.close()


class DeclaredBound:
    """The real controller, declaring a bound on one of its terms that the term breaks:
    what a controller with a defect (say, an unsaturated robust term) hands the daemon."""

    def __init__(self, inner: Controller, term: str, bound: float) -> None:
        self.inner, self.term, self.bound = inner, term, bound
        self.name = inner.name

    def update(self, snap: Snapshot, ref: Sample, dt: float) -> ControlOutput:
        out = self.inner.update(snap, ref, dt)
        bounds: Mapping[str, FloatArray] = {
            **out.bounds, self.term: np.full(out.setpoint.size, self.bound)}
        return ControlOutput(out.setpoint, out.effort_offset, out.terms, bounds)


def test_a_term_beyond_its_declared_bound_is_never_written() -> None:
    """pd_gravity's feed-forward holds the arm against gravity, which grows past 1 N·m as
    the arm leaves its upright zero pose; with a declared bound of 1 N·m on that term the
    first command that breaks it is refused, not written."""
    app, events, records = make(on_violation="fault")
    daemon = app.daemon
    try:
        daemon.controller = DeclaredBound(daemon.controller, "feedforward", 1.0)
        cycles(app, 3)
        assert daemon.state is S.HOLD  # upright and still: the term is within its bound
        daemon.submit(StartTask("reach"))
        for _ in range(250):  # the whole task: ≥ 10× the cycles it takes
            cycles(app, 1)
            if daemon.state is not S.RUNNING:
                break
        assert daemon.state is S.FAULT
        v = daemon.last_violation
        assert v is not None and v.check == "feedforward bound" and v.limit == 1.0
        assert v.value > 1.0
        assert events[-1].kind == "violation" and events[-1].joint == v.joint
        assert records[-1].state == "fault" and records[-1].terms == {}  # nothing written
    finally:
        daemon.close()
