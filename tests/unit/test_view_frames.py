"""The pure parts of ``wmmd view``: what it takes from a state payload, the robot
wildcard, the geometry posed by MuJoCo."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmmd.options import DEFAULT_CONFIG, load_config
from wmmd.view import frames
from wmmd.view.scene import Scene

STATE = {"t": 12.345, "seq": 617, "state": "running", "joints": ["wheel_l", "arm_1", "arm_2"],
         "q": [0.5, 0.1, None], "q_error": [0.01, None, -0.02],
         "odometry": {"x": 1.0, "y": -0.5, "theta": 0.3}, "base_ref": None}


def test_the_pose_of_a_state_payload():
    assert frames.measured_pose(STATE) == (1.0, -0.5, 0.3)
    assert frames.reference_pose(STATE) == (1.0, -0.5, 0.3)  # no base_ref: where it is
    planned = {**STATE, "base_ref": {"x": 2.0, "y": 0.0, "theta": 0.0, "v": 0.1, "omega": 0}}
    assert frames.reference_pose(planned) == (2.0, 0.0, 0.0)
    assert frames.measured_pose({"odometry": None}) == (0.0, 0.0, 0.0)
    assert frames.measured_pose({"odometry": {"x": None, "y": 0, "theta": 0}}) == (0, 0, 0)


def test_joints_by_name_and_series_with_gaps():
    assert frames.per_joint(STATE, "q") == {"wheel_l": 0.5, "arm_1": 0.1}
    values = frames.series(STATE, "q_error")
    assert values[0] == 0.01 and math.isnan(values[1]) and values[2] == -0.02


@pytest.mark.parametrize(("robot", "selector", "wanted"), [
    ("a", "*", True), ("a", "a", True), ("b", "a", False), ("a*", "a", False)])
def test_the_robot_wildcard(robot, selector, wanted):
    assert frames.wanted(robot, selector) is wanted


def test_robot_of_a_key():
    assert frames.robot_of("wmm/rcamc1/state") == ("rcamc1", "state")
    with pytest.raises(ValueError):
        frames.robot_of("other/rcamc1/state")


def test_the_readout_and_an_event_line():
    assert frames.readout("rcamc1", STATE).startswith("### t = 12.35 s")
    text, level = frames.event_line({"kind": "fault", "state": "fault", "reason": "lost",
                                     "node": "arm_3", "code": 0x8130})
    assert level == "ERROR" and "arm_3" in text and "0x8130" in text
    assert frames.event_line({"kind": "state"})[1] == "INFO"


def test_the_geometry_follows_the_joints_and_the_base():
    scene = Scene(load_config(DEFAULT_CONFIG).robot.model_path())
    assert {g.kind for g in scene.groups} == {"box", "cylinder", "sphere"}
    scene.pose({}, (0.0, 0.0, 0.0))
    straight = scene.flange()
    np.testing.assert_allclose(straight[:2], [-0.05, 0.0], atol=1e-9)  # the arm stands up
    assert straight[2] == pytest.approx(0.10 + 0.20 + 0.205 + 0.35 + 0.305 + 0.10)
    scene.pose({}, (1.0, 2.0, math.pi / 2))  # the base moved and turned a quarter
    np.testing.assert_allclose(scene.flange(), [1.0, 2.0 - 0.05, straight[2]], atol=1e-9)
    scene.pose({"arm_2": math.pi / 2}, (0.0, 0.0, 0.0))  # the shoulder pitched forward
    bent = scene.flange()
    assert bent[0] > 0.7 and bent[2] == pytest.approx(0.10 + 0.20 + 0.205, abs=1e-9)
    posed = scene.posed(scene.groups[0])
    np.testing.assert_allclose(np.linalg.norm(posed.quat_xyzw, axis=1), 1.0)
