"""The ``wmmd`` command line: subcommands registered lazily by name."""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("wmmd.plan.splines", "wmmd.daemon", "wmmd.build", "scipy", "pinocchio", "ruckig")


def loaded_after_parsing(words: list[str]) -> set[str]:
    """Which of HEAVY a fresh interpreter has imported after parsing ``wmmd WORDS``."""
    code = ("import sys\nfrom wmmd.cli import _parser\n"
            f"_parser({words[0]!r}).parse_args({words!r})\n"
            f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, timeout=120).stdout
    return set(out.split())


@pytest.mark.parametrize("words", [["cmd", "reset"], ["status"], ["echo", "state"]])
def test_a_telemetry_tool_starts_without_the_run_time_core(words: list[str]) -> None:
    assert loaded_after_parsing(words) == set()


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """A parser's subcommands by name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def test_every_subcommand_is_still_registered() -> None:
    from wmmd.cli import OPTIONAL, _parser

    top = subcommands(_parser())
    assert set(OPTIONAL) | {"run", "check-config", "snapshot", "bench"} <= set(top)
    assert {"loop", "telemetry", "fnn", "realtime", "tracking", "can"} <= \
        set(subcommands(top["bench"]))
    assert set(subcommands(subcommands(_parser("bench"))["bench"])) == \
        set(subcommands(top["bench"]))


@pytest.mark.parametrize("robot", ["a/b", "*", "rc**", ""])
def test_run_refuses_a_robot_id_that_is_not_one_key_chunk(
        robot: str, capsys: pytest.CaptureFixture[str]) -> None:
    from wmmd.cli import EXIT_CONFIG, main

    assert main(["run", "--robot", robot, "--duration", "1"]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert err == f"wmmd run: --robot: robot id {robot!r} must be one key chunk (letters, " \
                  "digits, _ - .)\n"


def test_run_refuses_laps_without_autostart(capsys: pytest.CaptureFixture[str]) -> None:
    """``--laps`` only sets autostart's repetitions: without autostart it was ignored."""
    from wmmd.cli import EXIT_CONFIG, main

    config = ROOT / "config" / "wmmd-commands.yaml"
    assert main(["run", "--config", str(config), "--laps", "2", "--duration", "1"]) == \
        EXIT_CONFIG
    assert capsys.readouterr().err == (f"wmmd run: --laps: only with autostart ({config} has "
                                       "autostart: false; there each start command runs one "
                                       "lap)\n")


@pytest.mark.parametrize("option", ["--listen", "--connect"])
def test_run_names_the_endpoint_option_it_refuses(
        option: str, capsys: pytest.CaptureFixture[str]) -> None:
    from wmmd.cli import EXIT_CONFIG, main

    assert main(["run", option, "127.0.0.1:7447", "--duration", "1"]) == EXIT_CONFIG
    assert capsys.readouterr().err == (f"wmmd run: {option}: endpoint '127.0.0.1:7447' must "
                                       "look like tcp/HOST:PORT\n")


def test_log_levels_per_command() -> None:
    import logging

    from wmmd.cli import log_level

    assert [log_level("echo", v) for v in (0, 1, 2, 3)] == [
        logging.WARNING, logging.INFO, logging.DEBUG, logging.DEBUG]
    assert [log_level("run", v) for v in (0, 1)] == [logging.INFO, logging.DEBUG]
    assert log_level("emulate", 0) == logging.INFO


def nowhere() -> str:
    """An endpoint on which nothing listens (no daemon)."""
    from wmmd.telemetry.tools import free_port

    return f"tcp/127.0.0.1:{free_port()}"


def wmmd(*words: str) -> subprocess.CompletedProcess[str]:
    """``wmmd WORDS`` in a process of its own (a tool installs signal handlers)."""
    return subprocess.run([sys.executable, "-m", "wmmd.cli", *words], capture_output=True,
                          text=True, timeout=120, check=False)


@pytest.mark.parametrize(("flags", "info"), [([], False), (["-v"], True)])
def test_a_tool_is_quiet_unless_verbose(flags: list[str], info: bool) -> None:
    """``wmmd echo`` with nothing to hear: its only line is the one saying so (-v: INFO)."""
    out = wmmd(*flags, "echo", "--wait", "0.5", "--connect", nowhere())
    assert out.returncode == 3
    assert ("INFO wmmd.telemetry.session: zenoh peer session" in out.stderr) is info
    lines = out.stderr.splitlines()
    assert lines[-1].startswith("wmmd echo: no sample on wmm/rcamc1/**")
    assert len(lines) == 1 + info, out.stderr


@pytest.mark.parametrize("tool", ["echo", "status", "record"])
@pytest.mark.parametrize("robot", ["a/b", "", "rc**"])
def test_a_tool_refuses_a_robot_id_that_is_not_one_key_chunk(
        tool: str, robot: str, tmp_path: Path) -> None:
    out = wmmd(tool, "--robot", robot, "--connect", nowhere(),
               *(["--out", str(tmp_path / "r.mcap")] if tool == "record" else []))
    assert out.returncode == 2
    assert out.stderr == f"wmmd {tool}: robot id {robot!r} must be one key chunk (letters, " \
                         "digits, _ - ., or * for every robot)\n"
    assert not (tmp_path / "r.mcap").exists()


def test_cmd_refuses_every_robot_at_once() -> None:
    """``--robot '*'`` reads every robot (echo, status); a command would reach them all."""
    out = wmmd("cmd", "--robot", "*", "estop", "--connect", nowhere())
    assert out.returncode == 2
    assert out.stderr == "wmmd cmd: --robot '*': a command goes to one robot; give its id\n"


@pytest.mark.parametrize(("words", "selector", "tail"), [
    (["status"], "wmm/rcamc1/status", "?)"),
    (["cmd", "stop"], "wmm/rcamc1/cmd/stop", ", its command plane on and access allowed?)"),
])
def test_no_reply_names_what_was_asked_and_where(words: list[str], selector: str,
                                                 tail: str) -> None:
    endpoint = nowhere()
    out = wmmd(*words, "--timeout", "0.5", "--connect", endpoint)
    assert out.returncode == 3
    assert out.stderr == (f"wmmd {words[0]}: no reply on {selector} within 0.5 s (connecting "
                          f"to {endpoint}; is a daemon with robot id 'rcamc1' running and "
                          f"reachable{tail}\n")


@pytest.mark.parametrize("tool", ["echo", "record"])
def test_no_daemon_and_a_duration_shorter_than_the_wait(tool: str, tmp_path: Path) -> None:
    """Nothing arrived before --duration ended the tool: said so, exit 3, no empty MCAP."""
    out_file = tmp_path / "r.mcap"
    endpoint = nowhere()
    out = wmmd(tool, "--duration", "0.5", "--connect", endpoint,
               *(["--out", str(out_file)] if tool == "record" else []))
    assert out.returncode == 3 and out.stdout == ""
    lines = out.stderr.splitlines()
    assert lines[0].startswith(f"wmmd {tool}: no sample on wmm/rcamc1/** in ")
    assert lines[0].endswith(f" s (connecting to {endpoint}; is a daemon with robot id "
                             "'rcamc1' running and reachable?)")
    assert lines[1:] == ([f"wmmd record: removed {out_file}: it would hold no message"]
                         if tool == "record" else [])
    assert not out_file.exists()



@pytest.fixture
def no_render(monkeypatch: pytest.MonkeyPatch) -> None:
    """``wmmd snapshot`` fails the test if it builds the application it would render."""
    import wmmd.snapshot

    def refuse(*_: object, **__: object) -> None:
        raise AssertionError("the snapshot's application was built")

    monkeypatch.setattr(wmmd.snapshot, "build_app", refuse)


@pytest.mark.usefixtures("no_render")
def test_snapshot_refuses_another_backend_before_building_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A socketcan configuration would enable the robot's drives (and autostart its task)."""
    from wmmd.cli import EXIT_CONFIG, main

    config = ROOT / "config" / "wmmd-vcan.yaml"
    out = tmp_path / "s.png"
    assert main(["snapshot", "--config", str(config), "--out", str(out)]) == EXIT_CONFIG
    assert capsys.readouterr().err == (f"wmmd snapshot: {config}: backend socketcan: a "
                                       "snapshot renders the MuJoCo simulation (backend: "
                                       "mujoco) and never opens the drives\n")
    assert not out.exists()


@pytest.mark.usefixtures("no_render")
@pytest.mark.parametrize(("name", "problem"), [
    ("", "is a directory; give a file name ending in .png"),
    ("s.jpg", "a PNG file's name ends in .png"),
    ("nowhere/s.png", "{tmp}/nowhere is not a directory"),
])
def test_snapshot_refuses_an_out_path_before_rendering(
        name: str, problem: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from wmmd.cli import EXIT_CONFIG, main

    out = tmp_path / name
    assert main(["snapshot", "--out", str(out)]) == EXIT_CONFIG
    assert capsys.readouterr().err == \
        f"wmmd snapshot: --out {out}: {problem.format(tmp=tmp_path)}\n"


@pytest.mark.parametrize("at", ["-1", "inf", "nan"])
def test_snapshot_refuses_a_time_that_is_not_finite_and_non_negative(
        at: str, capsys: pytest.CaptureFixture[str]) -> None:
    from wmmd.cli import _parser

    with pytest.raises(SystemExit) as exited:
        _parser("snapshot").parse_args(["snapshot", "--at", at, "--out", "s.png"])
    assert exited.value.code == 2
    assert capsys.readouterr().err.endswith(
        f"wmmd snapshot: error: argument --at: {at} must be a finite time >= 0 s\n")


@pytest.mark.parametrize(("words", "option", "problem"), [
    (["run", "--duration", "0"], "--duration", "0 must be a finite time > 0 s"),
    (["snapshot", "--out", "s.png", "--width", "0"], "--width", "0 must be > 0"),
    (["echo", "--count", "0"], "--count", "0 must be > 0"),
    (["echo", "--count", "1.5"], "--count", "'1.5' is not a whole number"),
    (["echo", "--duration", "-1"], "--duration", "-1 must be a finite time > 0 s"),
    (["echo", "--wait", "inf"], "--wait", "inf must be a finite time > 0 s"),
    (["record", "--out", "r.mcap", "--duration", "0"], "--duration",
     "0 must be a finite time > 0 s"),
    (["status", "--timeout", "-1"], "--timeout", "-1 must be a finite time > 0 s"),
    (["cmd", "stop", "--timeout", "0"], "--timeout", "0 must be a finite time > 0 s"),
    (["cmd", "stop", "--repeat", "0"], "--repeat", "0 must be a finite time > 0 s"),
    (["cmd", "stop", "--repeat", "1", "--for", "nan"], "--for",
     "nan must be a finite time > 0 s"),
])
def test_a_tool_refuses_a_number_out_of_range(words: list[str], option: str, problem: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Each was taken (0 s waited nothing, --count 0 printed nothing; a negative time-out
    raised a traceback in Zenoh): now argparse's exit 2, naming the option."""
    from wmmd.cli import _parser

    with pytest.raises(SystemExit) as exited:
        _parser(words[0]).parse_args(words)
    assert exited.value.code == 2
    assert capsys.readouterr().err.endswith(
        f"wmmd {words[0]}: error: argument {option}: {problem}\n")


@pytest.mark.parametrize(("name", "text", "problem"), [
    ("positive_int", "0", "0 must be > 0"),
    ("positive_int", "1.5", "'1.5' is not a whole number"),
    ("int_at_least_60", "59", "59 must be >= 60"),
    ("seconds", "x", "'x' is not a number of seconds"),
    ("seconds", "0", "0 must be a finite time > 0 s"),
    ("seconds", "inf", "inf must be a finite time > 0 s"),
    ("time_point", "-0.1", "-0.1 must be a finite time >= 0 s"),
])
def test_an_argument_type_refuses_a_value_naming_it(name: str, text: str, problem: str) -> None:
    """The shared argparse types (wmmd.argtypes), each at its bound."""
    parse = types()[name]
    with pytest.raises(argparse.ArgumentTypeError) as refused:
        parse(text)
    assert str(refused.value) == problem


@pytest.mark.parametrize(("name", "text", "value"), [
    ("positive_int", "1", 1), ("int_at_least_60", "60", 60),
    ("seconds", "1e-3", 1e-3),
    ("time_point", "0", 0.0),
])
def test_an_argument_type_takes_a_value_at_its_bound(name: str, text: str, value: float) -> None:
    assert types()[name](text) == value


def types() -> dict[str, Callable[[str], float]]:
    from wmmd import argtypes

    return {"positive_int": argtypes.positive_int, "int_at_least_60": argtypes.int_at_least(60),
            "seconds": argtypes.seconds,
            "time_point": argtypes.time_point}


def test_bench_loop_refuses_an_infinite_period(capsys: pytest.CaptureFixture[str]) -> None:
    """It was taken, and the check against the model's time step raised an OverflowError."""
    from wmmd.cli import _parser

    with pytest.raises(SystemExit) as exited:
        _parser("bench").parse_args(["bench", "loop", "--period", "inf"])
    assert exited.value.code == 2
    assert capsys.readouterr().err.endswith(
        "wmmd bench loop: error: argument --period: inf must be a finite time > 0 s\n")


def test_bench_loop_refuses_rules_for_a_controller_that_does_not_learn() -> None:
    out = wmmd("bench", "loop", "--controller", "pd", "--rules", "64")
    assert out.returncode == 2
    assert out.stderr == ("wmmd bench loop: --rules: needs a learning controller (fnn_ekf, "
                          "fnn_ekf_paper, fnn_ekf_ff); the controller is pd\n")


def test_cmd_refuses_an_unknown_verb_without_asking() -> None:
    out = wmmd("cmd", "jump", "--connect", nowhere())
    assert out.returncode == 2
    assert out.stderr.endswith("wmmd cmd: error: argument VERB: invalid choice: 'jump' "
                               "(choose from 'start', 'stop', 'estop', 'reset', "
                               "'move_joints', 'base_velocity')\n")


def test_cmd_refuses_for_without_repeat() -> None:
    out = wmmd("cmd", "stop", "--for", "5", "--connect", nowhere())
    assert out.returncode == 2
    assert out.stderr == "wmmd cmd: --for: only with --repeat (how long to resend)\n"


def test_record_refuses_a_directory_as_its_file(tmp_path: Path) -> None:
    out = wmmd("record", "--out", str(tmp_path), "--connect", nowhere())
    assert out.returncode == 2
    assert out.stderr == f"wmmd record: --out {tmp_path}: is a directory; give a file name\n"


@pytest.mark.parametrize(("bus", "named"), [
    ("interface: virtual, channel: wmmd-unit-empty, boot_timeout: 0.2, sdo_timeout: 0.05",
     "start-up failed on 8 nodes: node 1 (wheel_l): no SDO answer within 0.2 s (reading "
     "0x1000 (device type) failed: "),
    ("channel: wmmd-no-such-can", "wmmd-no-such-can"),
], ids=["no-node-answers", "no-interface"])
def test_run_whose_drives_do_not_start_exits_1_naming_why(
        bus: str, named: str, tmp_path: Path) -> None:
    """No node on the (in-process, empty) bus, or no such interface: ``wmmd run`` says why
    in one line and exits 1 (systemd's Restart=on-failure tries again), no traceback. A
    process of its own: a run sets the interpreter's switch interval and signal handlers."""
    config = tmp_path / "bus.yaml"
    config.write_text(f"base: {ROOT / 'config' / 'wmmd-vcan.yaml'}\nsocketcan: {{{bus}}}\n"
                      "telemetry: {enabled: false}\n")
    wmmd = str(Path(sys.executable).with_name("wmmd"))
    run = subprocess.run([wmmd, "run", "--config", str(config), "--duration", "1"],
                         check=False, capture_output=True, text=True, timeout=300, cwd=ROOT)
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("wmmd run:")]
    assert run.returncode == 1, run.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("wmmd run: the drives did not start: ") \
        and named in lines[0], run.stderr[-3000:]
    assert "Traceback" not in run.stderr, run.stderr[-3000:]
