"""Configuration validation: every broken file is refused with file, key path, value."""

from __future__ import annotations

import copy
import dataclasses
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from drivers.mujoco_options import DriveGains
from wmmd.config import ConfigError
from wmmd.options import DEFAULT_CONFIG, WmmdConfig, load_config

BASE: dict[str, Any] = yaml.safe_load(DEFAULT_CONFIG.read_text())


def write(tmp_path: Path, mutate: Callable[[dict[str, Any]], None]) -> Path:
    data = copy.deepcopy(BASE)
    mutate(data)
    path = tmp_path / "broken.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_default_config_loads() -> None:
    cfg = load_config(DEFAULT_CONFIG)
    assert isinstance(cfg, WmmdConfig)
    assert [j.name for j in cfg.robot.joints][:2] == ["wheel_l", "wheel_r"]
    assert [j.role.value for j in cfg.robot.joints] == ["wheel_left", "wheel_right",
                                                        *["arm"] * 6]
    assert cfg.loop.period_s == 0.02
    assert len(cfg.digest) == 16


def test_mujoco_options_realise_the_controllers_kp_xi() -> None:
    cfg = load_config(DEFAULT_CONFIG)
    options = cfg.mujoco_options()
    arm_1, wheel_l = cfg.controller.gains["arm_1"], cfg.controller.gains["wheel_l"]
    assert options.gains["arm_1"] == DriveGains(kp=arm_1.kp * arm_1.lam, kd=arm_1.kp)
    assert options.gains["wheel_l"] == DriveGains(kv=wheel_l.kp, ki=wheel_l.ki)
    assert set(options.gains) == {j.name for j in cfg.robot.joints}
    assert options.model == str(cfg.robot.model_path())
    assert options.period == cfg.loop.period_s
    assert options.perturbations == cfg.mujoco.perturbations


HEAVY = ("ruckig", "pinocchio", "mujoco", "zenoh", "can", "wmmd.fnn.model",
         "wmmd.fnn.network", "wmmd.control.tracking", "drivers.mujoco",
         "drivers.canopen.backend")
"""What loading a configuration must not import: the planner, the models, the simulator,
the bus, the network and the controllers."""


def test_loading_the_configuration_imports_nothing_heavy() -> None:
    probe = ("import sys, wmmd.options\n"
             "wmmd.options.load_config(wmmd.options.DEFAULT_CONFIG)\n"
             f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "[]"


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(data: dict[str, Any]) -> None:
        node: Any = data
        keys = path.split(".")
        for key in keys[:-1]:
            node = node[int(key)] if isinstance(node, list) else node[key]
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return mutate


def _del(path: str) -> Callable[[dict[str, Any]], None]:
    def mutate(data: dict[str, Any]) -> None:
        node: Any = data
        keys = path.split(".")
        for key in keys[:-1]:
            node = node[int(key)] if isinstance(node, list) else node[key]
        del node[keys[-1]]
    return mutate


CASES = [
    ("unknown top-level key", _set("colour", "red"), "colour: unknown key"),
    ("unknown nested key", _set("robot.joints.2.stiffness", 3.0),
     "robot.joints[2].stiffness: unknown key"),
    ("wrong type", _set("loop.period_s", "fast"),
     "loop.period_s: got 'fast', expected a number"),
    ("bool is not a number", _set("loop.period_s", True),
     "loop.period_s: got True, expected a number"),
    ("out of range low", _set("loop.period_s", 0.0),
     "loop.period_s: got 0.0, expected >= 0.0005 s"),
    ("out of range high", _set("safety.velocity_factor", 0.5),
     "safety.velocity_factor: got 0.5, expected >= 1.0"),
    ("missing required", _del("robot.joints.0.mode"),
     "robot.joints[0].mode: missing required key"),
    ("bad enum", _set("robot.joints.3.mode", "torque"),
     "robot.joints[3].mode: got 'torque', expected one of 'effort', 'position', 'velocity'"),
    ("bad literal", _set("backend", "ethercat"), "backend: got 'ethercat', expected one of"),
    ("integer expected", _set("safety.stale_cycles", 2.5),
     "safety.stale_cycles: got 2.5, expected an integer"),
    ("list expected", _set("robot.joints", {"name": "x"}), "robot.joints: got"),
    ("limits inverted", _set("robot.joints.2.position_min", 3.0),
     "robot.joints[2]: joint arm_1: position_min 3.0 must be below position_max"),
    ("duplicate joint", _set("robot.joints.3.name", "arm_1"),
     "robot.joints[3].name: duplicate joint 'arm_1'"),
    ("missing wheel", _set("robot.joints.0.role", "arm"),
     "robot.joints: no joint of role wheel_left"),
    ("missing role", _del("robot.joints.2.role"),
     "robot.joints[2].role: missing required key"),
    ("bad role", _set("robot.joints.1.role", "wheel"),
     "robot.joints[1].role: got 'wheel', expected one of 'wheel_left', 'wheel_right', 'arm'"),
    ("second wheel of a side", _set("robot.joints.1.role", "wheel_left"),
     "robot.joints[1].role: a second wheel_left (joint wheel_l is the first)"),
    ("unknown joint in a task", _set("tasks.demo.waypoints.0.arm_9", 1.0),
     "tasks.demo.waypoints[0].arm_9: unknown joint"),
    ("autostart task missing", _set("task", "dance"),
     "task: got 'dance', expected one of the tasks: demo"),
    ("model file missing", _set("robot.model", "sim/models/nope.xml"),
     "robot.model: no such file"),
    ("NaN", _set("safety.following_error_arm", float("nan")),
     "safety.following_error_arm: got NaN"),
    ("unknown joint in the perturbations", _set("mujoco.perturbations.friction_loss",
                                                 {"arm_9": 1.0}),
     "mujoco.perturbations.friction_loss.arm_9: unknown joint"),
    ("negative damping", _set("mujoco.perturbations.damping", {"arm_1": -100.0}),
     "mujoco.perturbations.damping.arm_1: got -100.0, expected >= 0.0"),
    ("initial position beyond a limit", _set("mujoco.initial_positions", {"arm_3": 3.0}),
     "mujoco.initial_positions.arm_3: got 3.0, expected within the joint's limits"),
    ("gains for an unknown joint", _set("controller.gains.arm_7", {"kp": 1.0}),
     "controller.gains.arm_7: unknown joint"),
    ("duplicated source of truth", _set("mujoco.period", 0.01),
     "mujoco.period: set by loop.period_s"),
    ("the SYNC period is the loop's", _set("socketcan", {"sync_period": 0.01}),
     "socketcan.sync_period: set by loop.period_s"),
    ("negative gain", _set("controller.gains.arm_1.kp", -1.0),
     "controller.gains.arm_1.kp: got -1.0, expected >= 0.0"),
    ("drive gains have one source", _set("mujoco.gains", {}),
     "mujoco.gains: set by controller.gains"),
    ("gains for every joint", _del("controller.gains.arm_6"),
     "controller.gains: no gains for joint(s) arm_6"),
    ("bad controller kind", _set("controller.kind", "mpc"), "controller.kind: got 'mpc'"),
    ("fnn threshold refused by the fnn's own validation", _set("controller.fnn", {"beta": 2.0}),
     "controller.fnn.beta"),
    ("whole-body compensation is on or off", _set("tasks.open_door.whole_body", "yes please"),
     "tasks.open_door.whole_body: got 'yes please', expected"),
    ("whole-body compensation is not a number", _set("tasks.open_door.whole_body", 1),
     "tasks.open_door.whole_body: got 1, expected"),
    ("whole-body compensation only where there is a world target",
     _set("tasks.demo.whole_body", True), "whole_body applies to open_door tasks only"),
]


@pytest.mark.parametrize(("name", "mutate", "message"), CASES, ids=[c[0] for c in CASES])
def test_broken_file_refused(tmp_path: Path, name: str,
                             mutate: Callable[[dict[str, Any]], None], message: str) -> None:
    path = write(tmp_path, mutate)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value)


def test_malformed_yaml_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("loop:\n  period_s: [0.02\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: not valid YAML at line \d+"):
        load_config(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.yaml")


def test_check_config_cli_exit_status(tmp_path: Path) -> None:
    bad = write(tmp_path, _set("loop.period_s", -1.0))
    out = subprocess.run([sys.executable, "-m", "wmmd.cli", "check-config", str(bad)],
                         capture_output=True, text=True, check=False)
    assert out.returncode == 2
    assert f"{bad}: loop.period_s: got -1.0, expected >= 0.0005 s" in out.stderr
    good = subprocess.run([sys.executable, "-m", "wmmd.cli", "check-config",
                           str(DEFAULT_CONFIG)], capture_output=True, text=True, check=False)
    assert good.returncode == 0, good.stderr
    assert "ok" in good.stdout


def test_robust_term_the_loop_cannot_realise_is_refused(tmp_path: Path) -> None:
    """d·T/(δ·λ) ≥ 2 on the wrist (λ ≈ 0.03 kg·m²) is refused when the daemon is built."""
    from wmmd.build import build_app

    path = write(tmp_path, _set("controller.gains.arm_6.delta", 0.01))
    with pytest.raises(ConfigError, match=r"controller.gains.arm_6.delta: d·T/\(δ·λ\) = 1[23]"):
        build_app(load_config(path), lockstep=True)


def test_reference_in_the_docs_is_current() -> None:
    """docs/configuration.md holds the output of `wmmd check-config --reference`."""
    out = subprocess.run([sys.executable, "-m", "wmmd.cli", "check-config", "--reference"],
                         capture_output=True, text=True, check=True)
    doc = (DEFAULT_CONFIG.parent.parent / "docs" / "configuration.md").read_text()
    assert doc.endswith(out.stdout), "regenerate docs/configuration.md (see its header)"
    for key in ("`controller.gains.<name>.kp`", "`robot.joints[].mode`", "`loop.period_s`",
                "`tasks.<name>.kind`", "`state.period_s`", "`realtime.sched_fifo`"):
        assert key in out.stdout
    assert "`mujoco.gains`" not in out.stdout  # refused in a file: not documented as a key


def _swap_joints(i: int, k: int) -> Callable[[dict[str, Any]], None]:
    def mutate(data: dict[str, Any]) -> None:
        joints = data["robot"]["joints"]
        joints[i], joints[k] = joints[k], joints[i]
    return mutate


BUILD_CASES = [
    ("period off the physics step", _set("loop.period_s", 0.0015),
     "loop.period_s: got 0.0015 s, expected a multiple of the model's physics step 0.001 s"),
    ("wheel radius unlike the model's", _set("robot.wheel_radius", 0.12),
     "robot.wheel_radius: got 0.12 m, but wmm.xml has 0.1 m"),
    ("arm limits beyond the model's", _set("robot.joints.4.position_max", 3.0),
     "robot.joints[4]: arm_3: limits [-2.694, 3.0] rad exceed the model's"),
    ("a task that breaks a limit", _set("tasks.open_door.speed", 2.0),
     "tasks.open_door: "),
    ("joints in another order than the model's", _swap_joints(5, 6),
     "robot.joints: joints ['wheel_l', 'wheel_r', 'arm_1', 'arm_2', 'arm_3', 'arm_5', "
     "'arm_4', 'arm_6'], but wmm.xml's actuated joints are ['wheel_l', 'wheel_r', 'arm_1', "),
]


@pytest.mark.parametrize(("name", "mutate", "message"), BUILD_CASES,
                         ids=[c[0] for c in BUILD_CASES])
def test_check_config_builds_everything(tmp_path: Path, name: str,
                                        mutate: Callable[[dict[str, Any]], None],
                                        message: str) -> None:
    """What needs the robot model or the planner is checked by check-config too (exit 2),
    not found only when the daemon starts."""
    path = write(tmp_path, mutate)  # relative paths resolve against the repository
    out = subprocess.run([sys.executable, "-m", "wmmd.cli", "check-config", str(path)],
                         capture_output=True, text=True, check=False)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


SHIPPED = sorted(DEFAULT_CONFIG.parent.glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_configuration_builds(path: Path) -> None:
    from wmmd.build import build_app

    cfg = load_config(path)
    daemon = build_app(cfg, lockstep=True).daemon
    try:
        assert daemon.driver.joint_names == tuple(j.name for j in cfg.robot.joints)
        assert set(daemon.tasks) == set(cfg.tasks)
    finally:
        daemon.close()


def test_vcan_configuration_drives_the_socketcan_backend() -> None:
    from drivers.canopen import SocketCanDriver
    from wmmd.build import build_app

    cfg = load_config(DEFAULT_CONFIG.parent / "wmmd-vcan.yaml")
    daemon = build_app(cfg, lockstep=True).daemon
    try:
        assert isinstance(daemon.driver, SocketCanDriver)
        assert cfg.socketcan.channel == "vcan0" and cfg.autostart is False
    finally:
        daemon.close()


def test_a_robot_joint_without_a_drive_on_the_bus_is_refused(tmp_path: Path) -> None:
    """The bus layout is configuration only: check-config names the joint and the key."""
    vcan = DEFAULT_CONFIG.parent / "wmmd-vcan.yaml"
    drives = yaml.safe_load(vcan.read_text())["socketcan"]["joints"]
    path = tmp_path / "no-arm_4.yaml"
    path.write_text(yaml.safe_dump({"base": str(vcan), "socketcan": {
        "joints": [d for d in drives if d["name"] != "arm_4"]}}))
    out = subprocess.run([sys.executable, "-m", "wmmd.cli", "check-config", str(path)],
                         capture_output=True, text=True, check=False)
    assert out.returncode == 2, out.stderr
    assert "socketcan.joints: no drive for robot joint(s) arm_4:" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_a_reset_timeout_shorter_than_what_a_reset_waits_for_is_refused(
        tmp_path: Path) -> None:
    vcan = DEFAULT_CONFIG.parent / "wmmd-vcan.yaml"
    path = tmp_path / "short-reset.yaml"
    path.write_text(yaml.safe_dump({"base": str(vcan), "socketcan": {
        "state_timeout": 5.0, "reset_timeout": 20.0}}))
    out = subprocess.run([sys.executable, "-m", "wmmd.cli", "check-config", str(path)],
                         capture_output=True, text=True, check=False)
    assert out.returncode == 2, out.stderr
    assert "socketcan.reset_timeout (20 s) must be at least boot_timeout + " \
        "commutation_timeout + 2 x state_timeout (22 s)" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_the_vcan_tests_drivers_use_the_benchs_bus_options() -> None:
    from tests.vcan.procs import PERIOD, ROOT, UML, bus_options
    from wmmd.build import configured_driver

    for uml, file in ((False, "config/wmmd-vcan.yaml"), (True, "tests/vcan/wmmd-vcan-uml.yaml")):
        cfg = load_config(ROOT / file)
        daemon = configured_driver(cfg).options  # type: ignore[attr-defined]
        assert bus_options("vcan0", uml=uml) == daemon, file
        if uml == UML:
            assert cfg.loop.period_s == PERIOD, file


def test_the_emulator_mirrors_the_daemons_validated_configuration() -> None:
    from sim.emulator.cli import _load
    from wmmd.build import configured_driver

    path = DEFAULT_CONFIG.parent / "wmmd-vcan.yaml"
    cfg = load_config(path)
    bus, joints, geometry, mujoco, switch_interval = _load(path)
    assert bus.sync_period == cfg.loop.period_s  # the SYNC period is the loop's
    assert switch_interval == cfg.loop.switch_interval_s
    master = configured_driver(cfg).options  # type: ignore[attr-defined]
    unwritten = tuple(dataclasses.replace(j, gains=()) for j in master.joints)
    assert bus == dataclasses.replace(master, joints=unwritten)  # gains: the master's SDO
    assert joints == [j.spec() for j in cfg.robot.joints]
    assert geometry == cfg.robot.geometry()
    assert mujoco is not None and mujoco.model == str(cfg.robot.model_path())


def test_the_emulator_refuses_a_broken_file_as_the_daemon_does(tmp_path: Path) -> None:
    from sim.emulator.cli import _load

    bad = write(tmp_path, _set("robot.joints.0.velocity_max", -1.0))
    with pytest.raises(ConfigError, match=r"broken\.yaml: robot\.joints\[0\]\.velocity_max: "
                                          r"got -1\.0, expected >= "):
        _load(bad)
