"""Reload on SIGHUP: the diff and its classification, and a real daemon receiving SIGHUP
with a valid, an invalid and a restart-requiring change."""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path
from typing import Any

import pytest

from wmmd.build import build_app
from wmmd.options import load_config
from wmmd.records import Event
from wmmd.reload import ConfigDiff, diff, is_live
from wmmd.service import Reloader

ROOT = Path(__file__).resolve().parents[2]
SERVICE = ROOT / "config" / "wmmd-service.yaml"


def _write(path: Path, overrides: str = "") -> Path:
    path.write_text(f"base: {SERVICE}\n{overrides}")
    return path


def test_classification() -> None:
    assert is_live("safety.following_error_arm")
    assert is_live("controller.gains.arm_1.kp")
    assert not is_live("controller.kind")
    assert not is_live("backend")
    assert not is_live("robot.joints[2].velocity_max")
    assert not is_live("loop.period_s")
    assert is_live("loop.switch_interval_s")
    assert is_live("telemetry.commands.teleop_timeout_s")
    assert not is_live("telemetry.listen")
    assert not is_live("realtime.priority")
    assert is_live("state.period_s")
    assert not is_live("something_new")  # unknown: restart, the safe default


def test_diff_of_two_files(tmp_path: Path) -> None:
    a = load_config(_write(tmp_path / "a.yaml"))
    b = load_config(_write(tmp_path / "b.yaml", """
safety: {following_error_arm: 0.3}
loop: {period_s: 0.01}
realtime: {priority: 40}
"""))
    d = diff(a, b)
    assert {c.path for c in d.changes} == {"safety.following_error_arm", "loop.period_s",
                                          "realtime.priority"}
    assert [c.path for c in d.live] == ["safety.following_error_arm"]
    assert not d.applicable
    assert d.sections() == {"safety", "loop", "realtime"}
    assert not diff(a, load_config(_write(tmp_path / "c.yaml"))).changes


def test_diff_descends_into_joints(tmp_path: Path) -> None:
    a = load_config(_write(tmp_path / "a.yaml"))
    joints = list(a.robot.joints)
    import dataclasses

    joints[3] = dataclasses.replace(joints[3], velocity_max=1.0)
    b = dataclasses.replace(a, robot=dataclasses.replace(a.robot, joints=tuple(joints)))
    (change,) = diff(a, b).changes
    assert change.path == "robot.joints[3].velocity_max" and not change.live


class Harness:
    """A lockstep daemon whose cycle hook sends SIGHUP once, then runs until the reload
    outcome came back through the event sinks; its reconfigure is the real one, watched."""

    def __init__(self, path: Path, adjust: Any = None) -> None:
        self.path = path
        self.cfg = load_config(path) if adjust is None else adjust(load_config(path))
        self.app = build_app(self.cfg, lockstep=True)
        self.daemon = self.app.daemon
        self.events: list[Event] = []
        self.reconfigured: list[tuple[Any, ConfigDiff, str, int]] = []
        self.app.event_sinks.append(self.events.append)
        self.cycle = 0
        real = self.daemon.reconfigure

        def reconfigure(cfg: Any, d: ConfigDiff) -> None:
            real(cfg, d)
            self.reconfigured.append((cfg, d, threading.current_thread().name, self.cycle))

        self.daemon.reconfigure = reconfigure  # type: ignore[method-assign,assignment]
        self.reloader = Reloader(self.app, path, self.cfg, adjust=adjust)
        self.reloader.install_signal()

    def reload_with(self, overrides: str) -> Event:
        sent: list[int] = []

        def hook() -> None:
            self.cycle += 1
            if self.cycle == 10:
                _write(self.path, overrides)
                os.kill(os.getpid(), signal.SIGHUP)
                sent.append(self.cycle)
            if any(e.kind == "config" for e in self.events):
                self.app.loop.stop()

        self.app.cycle_hooks.insert(0, hook)
        self.daemon.start()
        self.app.run(max_cycles=100_000)
        self.daemon.close()
        self.reloader.close()
        assert sent, "SIGHUP not sent"
        (event,) = [e for e in self.events if e.kind == "config"]
        return event


@pytest.fixture
def old_handler():
    previous = signal.getsignal(signal.SIGHUP)
    yield
    signal.signal(signal.SIGHUP, previous)


@pytest.mark.usefixtures("old_handler")
def test_sighup_valid_live_change_applies_at_a_cycle_boundary(tmp_path: Path) -> None:
    h = Harness(_write(tmp_path / "svc.yaml"))
    event = h.reload_with("safety: {following_error_arm: 0.3}\n")
    assert event.reason.startswith("reload: applying 1 change(s): "
                                   "safety.following_error_arm: 0.2 -> 0.3"), event.reason
    ((cfg, d, thread, cycle),) = h.reconfigured
    assert thread == threading.main_thread().name  # the control thread, in its cycle hook
    assert cycle > 10  # after the signal, at a later cycle boundary
    assert cfg.safety.following_error_arm == 0.3 and d.applicable
    assert h.reloader.running.safety.following_error_arm == 0.3
    assert h.daemon.supervisor.options.following_error_arm == 0.3  # the running supervisor


@pytest.mark.usefixtures("old_handler")
def test_sighup_live_gains_reach_the_running_controller(tmp_path: Path) -> None:
    h = Harness(_write(tmp_path / "svc.yaml"))
    fnn_before = h.daemon.controller.fnn  # type: ignore[attr-defined]
    event = h.reload_with("controller: {gains: {arm_2: {kp: 60.0, lam: 33.3, d: 5.0}}}\n")
    assert event.reason.startswith("reload: applying"), event.reason
    assert h.daemon.controller.d[3] == 5.0  # type: ignore[attr-defined]
    assert h.daemon.controller.fnn is fnn_before  # type: ignore[attr-defined]  # kept


@pytest.mark.usefixtures("old_handler")
def test_sighup_invalid_file_keeps_the_running_configuration(tmp_path: Path) -> None:
    h = Harness(_write(tmp_path / "svc.yaml"))
    before = h.reloader.running
    event = h.reload_with("safety: {following_error_arm: not-a-number}\n")
    assert event.reason.startswith("reload refused, configuration unchanged: ")
    assert "safety.following_error_arm" in event.reason and "expected a number" in event.reason
    assert not h.reconfigured and h.reloader.running is before
    assert event.state == "hold"


@pytest.mark.usefixtures("old_handler")
def test_sighup_restart_requiring_change_is_refused_whole(tmp_path: Path) -> None:
    h = Harness(_write(tmp_path / "svc.yaml"))
    before = h.reloader.running
    event = h.reload_with("safety: {following_error_arm: 0.3}\nloop: {period_s: 0.01}\n")
    assert "needs a restart: loop.period_s: 0.02 -> 0.01" in event.reason, event.reason
    assert "configuration unchanged" in event.reason
    assert not h.reconfigured and h.reloader.running is before  # not even the live part


@pytest.mark.usefixtures("old_handler")
def test_sighup_change_the_running_parts_cannot_take_is_refused(tmp_path: Path) -> None:
    """K_P sets the drives' own loops: the controller refuses it, nothing changes."""
    h = Harness(_write(tmp_path / "svc.yaml"))
    before = h.reloader.running
    kp_before = h.daemon.controller.kp.copy()  # type: ignore[attr-defined]
    event = h.reload_with("controller: {gains: {arm_2: {kp: 70.0, lam: 33.3}}}\n")
    assert event.reason.startswith("reload failed, configuration unchanged: "), event.reason
    assert "controller.gains.arm_2: kp, lam and ki set the drive's own loop" in event.reason
    assert h.reloader.running is before
    assert (h.daemon.controller.kp == kp_before).all()  # type: ignore[attr-defined]


@pytest.mark.usefixtures("old_handler")
def test_sighup_keeps_the_command_line_overrides(tmp_path: Path) -> None:
    """A daemon started with `--listen …`: the re-read file gets the same override, so a
    live change applies instead of reading as a restart-requiring listen change."""
    import dataclasses

    from wmmd.options import replace_config

    def override(cfg: Any) -> Any:
        tele = dataclasses.replace(cfg.telemetry, listen=("tcp/127.0.0.1:7601",))
        return replace_config(cfg, telemetry=tele)

    h = Harness(_write(tmp_path / "svc.yaml"), adjust=override)
    event = h.reload_with("safety: {following_error_arm: 0.3}\n")
    assert event.reason.startswith("reload: applying 1 change(s)"), event.reason
    assert h.daemon.supervisor.options.following_error_arm == 0.3
