"""wmmd bench adapt: the event schedule, the recovery figure, a short run's report."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drivers.mujoco import MujocoDriver
from drivers.mujoco_options import Disturbance, Perturbations
from tests.unit.test_mujoco_backend import make
from wmmd.bench.adapt import Event, Truth, parse_events, recovery, recovery_report, run_schedule
from wmmd.bench.tracking import lockstep_app
from wmmd.cli import main
from wmmd.control.tracking import LawController
from wmmd.model import RobotModel
from wmmd.options import DEFAULT_CONFIG, load_config
from wmmd.records import CycleRecord
from wmmd.states import DaemonState

Q_ARM = np.array([0.0, 1.2, 0.6, 0.0, 0.5, 0.0])
"""A pose at which the payload weighs on the arm (rad)."""


def test_events_parse_from_the_command_line():
    assert parse_events("5:friction:2, 3:payload:2,6:disturbance:arm_4:2.5:1.5") == (
        Event(3, "payload", 2.0), Event(5, "friction", 2.0),
        Event(6, "disturbance", 2.5, "arm_4", 1.5))
    for bad in ("3:payload", "x:payload:2", "3:mass:2", "0:payload:2", "3:friction:-1",
                "3:disturbance:arm_4:2", "3:payload:nan", "3:payload:inf",
                "3:disturbance:arm_4:1:nan"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_events(bad)


def test_the_truth_adds_each_payload_picked_up_and_each_disturbance():
    d = make(perturbations=Perturbations(
        payload_mass=1.5, disturbance={"arm_1": Disturbance(3.0, 0.3)}))
    truth = Truth(d)
    payload = d.model.body("payload").id
    truth.apply(Event(2, "payload", 2.0))
    truth.apply(Event(3, "payload", 0.5))
    assert d.model.body_mass[payload] == pytest.approx(4.0)
    truth.apply(Event(4, "disturbance", 5.0, "arm_4", 1.0))
    assert sorted(d._dist_dof) == sorted(d._dadr[[2, 5]])
    truth.apply(Event(5, "friction", 3.0))
    np.testing.assert_allclose(d.model.dof_frictionloss[d._dadr], 0.0)  # none configured


def test_the_schedule_changes_the_truth_at_its_lap_and_the_oracle_keeps_the_nominal():
    cfg = load_config(DEFAULT_CONFIG)
    app, recorder, arm = lockstep_app(cfg, "computed_torque")
    driver = app.daemon.driver
    assert isinstance(driver, MujocoDriver)
    seen: list[set[float]] = [set()]
    oracle_gravity = []

    def sink(rec: CycleRecord) -> None:
        if rec.state == DaemonState.RUNNING.value:
            seen[-1].add(float(driver.model.body_mass[driver.model.body("payload").id]))

    def on_lap(lap: int) -> None:
        seen.append(set())
        controller = app.daemon.controller
        assert isinstance(controller, LawController)
        oracle_gravity.append(controller.model.gravity(Q_ARM))

    app.record_sinks.append(sink)
    told = cfg.mujoco.perturbations.payload_mass
    try:
        app.daemon.start()
        laps = run_schedule(app, recorder, arm, "open_door_quick", 2,
                            [Event(2, "payload", 2.0)], on_lap)
    finally:
        app.daemon.close()
    assert seen[:2] == [{told}, {told + 2.0}]  # every running cycle of lap 2, none of lap 1
    assert laps[0]["changed_at"] is None
    assert laps[1]["changed_at"] == pytest.approx(laps[0]["last"].t[-1], abs=5.0)
    nominal = RobotModel.from_mjcf(cfg.robot.model_path(), payload_mass=told).gravity(Q_ARM)
    loaded = RobotModel.from_mjcf(cfg.robot.model_path(), payload_mass=told + 2).gravity(Q_ARM)
    assert np.abs(loaded - nominal).max() > 1.0
    for g in oracle_gravity:
        np.testing.assert_allclose(g, nominal, atol=1e-9)


def test_recovery_counts_the_laps_with_the_payload_until_the_next_event():
    events = [Event(3, "payload", 2.0), Event(5, "friction", 2.0)]
    rms = [0.2, 0.1, 0.3, 0.11, 0.09, 0.1]
    got = recovery(rms, events, len(rms))
    assert got == {"pre_rms_deg": 0.1, "ratios": pytest.approx([3.0, 1.1]),
                   "laps_to_recover": 2}
    stuck = recovery([0.2, 0.1, 0.3, 0.3, 0.1], events, 5)
    assert stuck is not None and stuck["laps_to_recover"] is None
    report = recovery_report({"fnn_ekf": {"arm_joint_rms_deg": rms},
                              "pd_gravity": {"arm_joint_rms_deg": [0.2, 0.2, 0.4, 0.4, 0.4, 0.4]}},
                             events, len(rms))
    assert report is not None and report["target_met"] is True
    assert recovery_report({}, [Event(1, "payload", 2.0)], 3) is None


def test_a_short_run_reports_every_lap_and_the_recovery(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]):
    plots = tmp_path / "plots"
    assert main(["bench", "adapt", "--quick", "--laps", "2", "--controllers",
                 "fnn_ekf,pd_gravity", "--json", "--plots", str(plots)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["laps"] == 2
    assert report["events"] == [{"lap": 2, "kind": "payload", "value": 2.0,
                                 "unit": "kg picked up at the flange"}]
    for kind in ("fnn_ekf", "pd_gravity"):
        r = report["controllers"][kind]
        assert len(r["arm_joint_rms_deg"]) == 2
        assert all(math.isfinite(x) and x > 0 for x in r["arm_joint_rms_deg"])
        rec = report["recovery"]["controllers"][kind]
        assert len(rec["ratios"]) == 1 and math.isfinite(rec["ratios"][0])
    assert isinstance(report["recovery"]["target_met"], bool)
    for name in ("adapt_laps.png", "adapt_payload_error.png"):
        assert (plots / name).stat().st_size > 10_000
