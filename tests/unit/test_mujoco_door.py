"""The door of the open-door task: only in the simulator's scene, grasped at the task's
phase without dragging the hand, opened by the arm, released softly; its options, its
bench figures (real MuJoCo, lockstep)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
import yaml

from drivers.base import Pose2D
from drivers.mujoco import DoorState, MujocoDriver
from wmmd.app import Application
from wmmd.bench.door import DoorLap, door_metrics
from wmmd.build import build_app
from wmmd.cli import main
from wmmd.config import ConfigError
from wmmd.door import GRASP_POINT, RELEASE_POINT, DoorPlacement, DoorScene, door_placement
from wmmd.model import RobotModel
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, load_config, replace_config
from wmmd.plan.open_door import OpenDoorTrajectory
from wmmd.requests import StartTask
from wmmd.states import DaemonState

CFG = load_config(DEFAULT_CONFIG)
ROBOT_BODIES = 12  # the world, base, 2 wheels, arm_base, 6 arm links, payload
TABLE1_TURN = math.radians(90.0)  # θ_B from −45° (point 5) to +45° (point 7), Table 1


def with_door(cfg: WmmdConfig, **changes: object) -> WmmdConfig:
    door = dataclasses.replace(cfg.mujoco.door, **changes)  # type: ignore[arg-type]
    return replace_config(cfg, mujoco=dataclasses.replace(cfg.mujoco, door=door))


def driver(cfg: WmmdConfig = CFG) -> MujocoDriver:
    d = MujocoDriver([j.spec() for j in cfg.robot.joints], cfg.robot.geometry(),
                     cfg.mujoco_options())
    d.configure()
    return d


@dataclasses.dataclass
class Row:
    t: float
    state: DaemonState
    flange: np.ndarray
    door: DoorState


def run_lap(app: Application, task: str, rows: list[Row]) -> None:
    daemon = app.daemon
    daemon.submit(StartTask(task))
    app.loop.run(max_cycles=app.loop.stats.cycles + 1)
    app.loop.run(max_cycles=app.loop.stats.cycles + 2000,
                 until=lambda: daemon.state is not DaemonState.RUNNING)
    assert daemon.state is DaemonState.HOLD, daemon.sm.reason


def recorded_app(kind: str, cfg: WmmdConfig = CFG) -> tuple[Application, list[Row]]:
    controller = dataclasses.replace(cfg.controller, kind=kind)  # type: ignore[arg-type]
    cfg = replace_config(cfg, controller=controller)
    app = build_app(cfg, lockstep=True)
    d, drv = app.daemon, app.daemon.driver
    assert isinstance(drv, MujocoDriver)
    rows: list[Row] = []

    def record() -> None:
        rows.append(Row(d.trajectory_time, d.state, drv.data.xpos[drv.model.body("payload").id]
                        .copy(), drv.door_state()))

    app.cycle_hooks.append(record)  # after the door's scene hook
    app.daemon.start()
    return app, rows


def scene(app: Application) -> DoorScene:
    [hook] = [h for h in app.cycle_hooks if isinstance(h, DoorScene)]
    return hook


def test_the_door_is_in_the_simulators_scene_only() -> None:
    d = driver()
    names = {d.model.body(i).name for i in range(d.model.nbody)}
    assert {"door_frame", "door_leaf", "door_grip"} <= names
    assert d.model.joint("door_hinge").type == mujoco.mjtJoint.mjJNT_HINGE
    assert d.joint_names == tuple(j.name for j in CFG.robot.joints)  # the driver's 8
    nominal = RobotModel.from_mjcf(CFG.robot.model_path())
    pin_names = [*nominal.model.names, *(f.name for f in nominal.model.frames)]
    assert not [n for n in pin_names if "door" in n]
    assert (nominal.model.nq, nominal.model.nv) == (15, 14)
    assert "door" not in CFG.robot.model_path().read_text()
    # no geom of the door collides with anything
    door = d.model.body_rootid[d.model.geom_bodyid] == d.model.body("door_frame").id
    assert door.sum() >= 4
    assert not d.model.geom_contype[door].any() and not d.model.geom_conaffinity[door].any()


def test_the_option_off_gives_the_scene_before_the_door() -> None:
    old = mujoco.MjModel.from_xml_path(str(CFG.robot.model_path()))
    off = driver(with_door(CFG, enabled=False)).model
    assert (off.nbody, off.njnt, off.nq, off.nv, off.ngeom) == (
        old.nbody, old.njnt, old.nq, old.nv, old.ngeom)
    assert off.neq == 8  # the brakes only
    assert old.nbody == ROBOT_BODIES
    on = driver().model
    assert (on.nbody, on.njnt, on.neq) == (old.nbody + 3, old.njnt + 2, 8 + 1)
    with pytest.raises(Exception, match="no door"):
        driver(with_door(CFG, enabled=False)).grasp()


def test_the_door_parameters_reach_the_hinge() -> None:
    m = driver(with_door(CFG, mass=7.0, hinge_friction=3.0, stiffness=4.0, damping=0.5)).model
    hinge = m.joint("door_hinge")
    assert m.dof_frictionloss[hinge.dofadr[0]] == 3.0
    assert m.jnt_stiffness[hinge.id] == 4.0 and m.qpos_spring[hinge.qposadr[0]] == 0.0
    assert m.dof_damping[hinge.dofadr[0]] == 0.5
    assert m.body_mass[m.body("door_leaf").id] == 7.0


def _config_with(tmp_path: Path, door: dict[str, Any]) -> Path:
    data = copy.deepcopy(yaml.safe_load(DEFAULT_CONFIG.read_text()))
    data["mujoco"]["door"] = door
    path = tmp_path / "door.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(("door", "key"), [
    ({"mass": -1.0}, "mujoco.door.mass"),
    ({"hinge_friction": "stiff"}, "mujoco.door.hinge_friction"),
    ({"stiffness": -5.0}, "mujoco.door.stiffness"),
    ({"enabled": "maybe"}, "mujoco.door.enabled"),
    ({"colour": "red"}, "mujoco.door.colour"),
])
def test_bad_door_options_are_refused_naming_the_key(tmp_path: Path, door: dict[str, Any],
                                                     key: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    path = _config_with(tmp_path, door)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(path)
    with pytest.raises(SystemExit) as stopped:
        main(["check-config", str(path)])
    assert stopped.value.code == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err


def test_a_grasp_where_the_handle_is_not_drags_nothing() -> None:
    # the arm on its brakes, the handle 5 cm from the flange: the grasp anchors where the
    # flange is, so neither hand nor handle moves; anchored on the handle's own origin, the
    # constraint pulls the two together
    d = driver()
    payload, grip = d.model.body("payload").id, d.model.body("door_grip").id
    grasp = d.model.equality("door_grasp").id
    d.read()
    flange = d.data.xpos[payload].copy()
    d.place_door((float(flange[0]) + 0.55, float(flange[1])), math.pi, 0.55,
                 float(flange[2]) + 0.05)
    handle = d.data.xpos[grip].copy()
    d.grasp()
    assert d.grasp_offset == pytest.approx(float(np.linalg.norm(handle - flange)), abs=1e-4)
    assert d.door_state().residual < 1e-12
    for _ in range(10):
        d.read()
    state = d.door_state()
    assert state.grasped and state.residual < 1e-3
    assert np.linalg.norm(d.data.xpos[payload] - flange) < 1e-3
    assert np.linalg.norm(d.data.xpos[grip] - handle) < 1e-3
    anchor = d.model.eq_data[grasp].copy()
    d.change_truth(payload_mass=3.0)  # mj_setConst inside: the anchor must stay
    assert np.array_equal(d.model.eq_data[grasp], anchor)
    d.read()
    assert d.door_state().residual < 1e-3
    assert np.linalg.norm(d.data.xpos[grip] - handle) < 1e-3
    d.model.eq_data[grasp, 3:6] = 0.0  # the handle's own origin, 5 cm away
    d.read()
    assert np.linalg.norm(d.data.xpos[grip] - handle) > 0.02  # dragged


def test_the_release_takes_half_a_second() -> None:
    d = driver()
    d.activate()
    d.read()
    d.place_door((0.6, -0.6), 0.0, 0.5, 0.5)
    d.grasp()
    d.read()
    d.release()
    assert d.releasing and not d.door_state().grasped
    reads = 0
    while d.releasing:
        d.read()
        reads += 1
    assert reads == 25  # 0.5 s of 20 ms periods
    assert not d.data.eq_active[d.model.equality("door_grasp").id]


def test_a_lap_grasps_at_point_5_opens_the_door_and_releases_at_point_7() -> None:
    app, rows = recorded_app("fnn_ekf")
    try:
        run_lap(app, "open_door", rows)
    finally:
        app.daemon.close()
    placement = scene(app).placement
    assert placement is not None
    kt = scene(app).trajectory_keys
    held = [i for i, r in enumerate(rows) if r.door.grasped]
    first, last = held[0], held[-1]
    # the grasp engages at the first cycle boundary at or after point 5 ...
    assert rows[first].t >= kt[GRASP_POINT - 1] > rows[first - 1].t
    # ... with zero residual: the hand is not dragged (just before / one period after)
    assert rows[first].door.residual < 1e-9
    assert np.linalg.norm(rows[first + 1].flange - rows[first - 1].flange) < 1e-3
    # held to point 7 (the task's end), never more than 1 mm off the handle
    assert rows[last].t < kt[RELEASE_POINT - 1] == kt[-1]
    assert rows[last + 1].state is DaemonState.HOLD
    assert max(r.door.residual for r in rows[first:last + 1]) < 1e-3
    # the arm opened it: the door turned as the hand went round the hinge, to about the
    # task's angle
    assert placement.final_angle == pytest.approx(TABLE1_TURN, abs=math.radians(2.0))

    def about_hinge(flange: np.ndarray) -> float:
        return math.atan2(flange[1] - placement.hinge[1], flange[0] - placement.hinge[0])

    opened = rows[last].door.angle
    went_round = about_hinge(rows[last].flange) - about_hinge(rows[first].flange)
    assert opened == pytest.approx(went_round, abs=math.radians(0.5))
    assert opened > placement.final_angle - math.radians(6.0)
    assert max(r.door.force for r in rows[first:last + 1]) > 5.0  # it resisted


def test_every_lap_opens_a_closed_door_and_the_spring_closes_it() -> None:
    app, rows = recorded_app("pd_gravity")
    laps: list[list[Row]] = []
    placed: list[tuple[DoorPlacement, DoorPlacement]] = []  # (the scene's, fitted anew)

    def check_placement() -> None:
        d, here = app.daemon, scene(app).placement
        if here is not None and (not placed or placed[-1][0] is not here):
            traj, snap = d.trajectory, d.last_snapshot
            assert isinstance(traj, OpenDoorTrajectory) and snap is not None
            placed.append((here, door_placement(traj).in_world(snap.odometry,
                                                               snap.true_pose or snap.odometry)))

    app.cycle_hooks.append(check_placement)
    try:
        for _ in range(2):
            rows.clear()
            run_lap(app, "open_door_quick", rows)
            laps.append(list(rows))
            opened = rows[-1].door.angle
            rows.clear()
            app.loop.run(max_cycles=app.loop.stats.cycles + 100)  # 2 s in HOLD, let go
            assert rows[-1].door.angle < opened - math.radians(10.0)  # the spring closes it
    finally:
        app.daemon.close()
    # the second lap starts elsewhere: its door is the plan's fit moved there (once fitted)
    assert len(placed) == 2 and placed[0][0].hinge != pytest.approx(placed[1][0].hinge)
    for mine, fresh in placed:
        assert mine.hinge == pytest.approx(fresh.hinge, abs=1e-9)
        assert mine.heading == pytest.approx(fresh.heading, abs=1e-9)
        assert (mine.radius, mine.handle_z) == pytest.approx((fresh.radius, fresh.handle_z))
    for lap in laps:
        running = [r for r in lap if r.state is DaemonState.RUNNING]
        assert abs(running[0].door.angle) < 1e-9  # placed closed
        assert max(r.door.angle for r in lap) > math.radians(45.0)


def test_door_metrics_by_hand() -> None:
    lap = DoorLap([DoorState(0.0, 0.0, 0.0, False), DoorState(0.5, 30.0, 2e-4, True),
                   DoorState(1.2, 12.0, 5e-4, True), DoorState(1.1, 0.0, 0.0, False)])
    m = door_metrics(lap, 1.5, 0.003)
    assert m == {"angle_rad": 1.2, "angle_deg": pytest.approx(68.755, abs=1e-3),
                 "final_angle_rad": 1.5, "peak_force_n": 30.0, "max_residual_m": 5e-4,
                 "grasped_cycles": 2, "grasp_offset_m": 0.003}
    with pytest.raises(RuntimeError, match="never grasped"):
        door_metrics(DoorLap([DoorState(0.0, 0.0, 0.0, False)]), 1.5, 0.0)


def test_the_bench_reports_the_door_and_runs_without_it(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "tracking", "--quick", "--controllers", "pd_gravity", "--json"]) == 0
    door = json.loads(capsys.readouterr().out)["controllers"]["pd_gravity"]["door"]
    assert len(door["angle_rad"]) == len(door["peak_force_n"]) == 1
    assert door["angle_deg"][0] == pytest.approx(math.degrees(door["angle_rad"][0]))
    assert door["angle_rad"][0] > math.radians(45.0)
    assert 0.0 < door["max_residual_m"][0] < 1e-3 and door["peak_force_n"][0] > 0.0
    assert 0.0 <= door["grasp_offset_m"][0] < 0.1
    assert door["final_angle_rad"] == pytest.approx(TABLE1_TURN, abs=math.radians(2.0))
    assert main(["bench", "tracking", "--quick", "--controllers", "pd_gravity", "--json",
                 "--no-door"]) == 0
    assert "door" not in json.loads(capsys.readouterr().out)["controllers"]["pd_gravity"]


def test_the_door_is_placed_from_the_platforms_true_pose() -> None:
    # odometry and truth apart (after laps they drift): the door goes where the plan puts
    # it relative to the platform's true pose
    here = DoorPlacement((1.0, 0.0), 0.5, 0.5, 0.6, 1.5)
    world = here.in_world(Pose2D(0.0, 0.0, 0.0), Pose2D(2.0, 1.0, math.pi / 2))
    assert world.hinge == pytest.approx((2.0, 2.0))
    assert world.heading == pytest.approx(0.5 + math.pi / 2)
    assert (world.radius, world.handle_z, world.final_angle) == (0.5, 0.6, 1.5)
