"""The reset's plan (:func:`drivers.canopen.recovery.plan`), node by node, from the state
supervision left: pure data in, a plan or a refusal naming every node out."""

from __future__ import annotations

import pytest

from drivers.base import DriverError
from drivers.canopen.heartbeat import (
    NMT_BOOTUP,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
)
from drivers.canopen.recovery import ResetPlan, plan

NAMES = {3: "arm_1", 4: "arm_2", 5: "arm_3"}
BASELINE = {3: 1, 4: 1, 5: 1}
"""Each node's boot-up frames counted at its configuration."""
OPERATIONAL = dict.fromkeys(NAMES, NMT_OPERATIONAL)


def test_a_bus_as_configured_is_left_alone() -> None:
    assert plan(BASELINE, BASELINE, OPERATIONAL, {}, NAMES) == ResetPlan()


@pytest.mark.parametrize("state", [NMT_BOOTUP, NMT_PRE_OPERATIONAL, NMT_OPERATIONAL])
def test_a_node_that_booted_is_configured_again_whatever_its_state(state: int) -> None:
    boots = BASELINE | {5: 2}
    assert plan(boots, BASELINE, OPERATIONAL | {5: state}, {}, NAMES) == ResetPlan(
        reconfigure=(5,))


def test_a_rebooted_nodes_heartbeat_loss_is_excused() -> None:
    """Its producer time is back at its default (off) until the reset writes 0x1017."""
    boots = BASELINE | {4: 2}
    assert plan(boots, BASELINE, OPERATIONAL, {4: 1.5}, NAMES) == ResetPlan(reconfigure=(4,))


@pytest.mark.parametrize("state", [NMT_STOPPED, NMT_PRE_OPERATIONAL])
def test_a_node_out_of_operational_without_a_boot_is_only_started(state: int) -> None:
    assert plan(BASELINE, BASELINE, OPERATIONAL | {3: state}, {}, NAMES) == ResetPlan(
        restart=(3,))


def test_lost_heartbeats_refuse_the_reset_naming_every_node() -> None:
    with pytest.raises(DriverError, match=r"^cannot reset: heartbeat still lost from node 3 "
                                          r"\(arm_1, 250 ms\), node 5 \(arm_3, 1200 ms\)$"):
        plan(BASELINE, BASELINE, OPERATIONAL, {3: 0.25, 5: 1.2}, NAMES)


def test_a_state_no_drive_should_report_refuses_the_reset() -> None:
    """A heartbeat whose state CiA 301 does not define, and a node never heard."""
    with pytest.raises(DriverError, match=r"^cannot reset: node 4 \(arm_2\): NMT 0x06 \(0x1017 "
                                          r"heartbeat\); node 5 \(arm_3\): no heartbeat "):
        plan(BASELINE, BASELINE, OPERATIONAL | {4: 0x06, 5: None}, {}, NAMES)
