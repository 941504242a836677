"""The daemon state machine: every allowed and every refused transition."""

from __future__ import annotations

import itertools

import pytest

from wmmd.states import DaemonState as S
from wmmd.states import StateMachine, TransitionError

# Written out by hand from the README's table, independently of wmmd.states.TRANSITIONS.
ALLOWED: set[tuple[S, S]] = {
    (S.IDLE, S.HOLD), (S.IDLE, S.FAULT), (S.IDLE, S.ESTOP),
    (S.HOLD, S.RUNNING), (S.HOLD, S.IDLE), (S.HOLD, S.FAULT), (S.HOLD, S.ESTOP),
    (S.RUNNING, S.STOPPING), (S.RUNNING, S.HOLD), (S.RUNNING, S.FAULT), (S.RUNNING, S.ESTOP),
    (S.STOPPING, S.HOLD), (S.STOPPING, S.FAULT), (S.STOPPING, S.ESTOP),
    (S.FAULT, S.IDLE), (S.FAULT, S.ESTOP),
    (S.ESTOP, S.IDLE),
}


def machine_in(state: S) -> StateMachine:
    sm = StateMachine()
    sm.state = state
    return sm


def _order(pair: tuple[S, S]) -> tuple[str, str]:
    return (pair[0].value, pair[1].value)


ALLOWED_SORTED = sorted(ALLOWED, key=_order)


@pytest.mark.parametrize(("src", "dst"), ALLOWED_SORTED)
def test_allowed(src: S, dst: S) -> None:
    sm = machine_in(src)
    assert sm.to(dst, "test") is src
    assert sm.state is dst
    assert sm.reason == "test"


REFUSED = sorted(set(itertools.product(S, S)) - ALLOWED, key=_order)


@pytest.mark.parametrize(("src", "dst"), REFUSED)
def test_refused(src: S, dst: S) -> None:
    sm = machine_in(src)
    sm.reason = "before"
    with pytest.raises(TransitionError, match=f"{src.name} to {dst.name}"):
        sm.to(dst, "test")
    assert sm.state is src
    assert sm.reason == "before"


def test_starts_idle() -> None:
    assert StateMachine().state is S.IDLE


def test_fault_and_estop_are_latched() -> None:
    for latched in (S.FAULT, S.ESTOP):
        sm = machine_in(latched)
        for target in (S.HOLD, S.RUNNING, S.STOPPING):
            assert not sm.can(target)
