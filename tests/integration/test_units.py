"""The shipped systemd units: ``systemd-analyze verify`` and ``security`` where available,
and the settings the real-time daemon relies on."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from wmmd.options import load_config

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "systemd"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze not installed (apt-get install -y systemd)")


def _unit(name: str) -> dict[str, list[str]]:
    """KEY -> values of a unit file (all sections; repeated keys kept in order)."""
    values: dict[str, list[str]] = {}
    for raw in (UNITS / name).read_text().splitlines():
        line = raw.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            key, value = line.split("=", 1)
            values.setdefault(key, []).append(value)
    return values


def _staged(tmp_path: Path) -> Path:
    """The units copied to a directory, with a drop-in that points ExecStart at this
    checkout's interpreter (the shipped /opt/wmmd path does not exist here)."""
    for f in ("wmmd.service", "wmmd-vcan0.service"):
        shutil.copy(UNITS / f, tmp_path / f)
    drop = tmp_path / "wmmd.service.d"
    drop.mkdir()
    shutil.copy(UNITS / "wmmd.service.d" / "config.conf", drop / "config.conf")
    (drop / "paths.conf").write_text(
        "[Service]\nExecStart=\n"
        f"ExecStart={sys.executable} -m wmmd.cli run --config ${{WMMD_CONFIG}}\n")
    return tmp_path


@needs_analyze
@pytest.mark.parametrize("unit", ["wmmd.service", "wmmd-vcan0.service"])
def test_systemd_analyze_verify(tmp_path: Path, unit: str) -> None:
    assert ANALYZE is not None
    staged = _staged(tmp_path)
    out = subprocess.run([ANALYZE, "verify", str(staged / unit)], capture_output=True,
                         text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip() == "", out.stderr


@needs_analyze
def test_verify_catches_a_broken_path(tmp_path: Path) -> None:
    """The check is real: a wrong ExecStart path fails verification."""
    assert ANALYZE is not None
    staged = _staged(tmp_path)
    (staged / "wmmd.service.d" / "paths.conf").write_text(
        "[Service]\nExecStart=\nExecStart=/nonexistent/python -m wmmd.cli run\n")
    out = subprocess.run([ANALYZE, "verify", str(staged / "wmmd.service")],
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode != 0 and "not executable" in out.stderr


@needs_analyze
def test_security_exposure_is_low(tmp_path: Path) -> None:
    assert ANALYZE is not None
    staged = _staged(tmp_path)
    out = subprocess.run([ANALYZE, "security", "--offline=yes", "--threshold=30",
                          str(staged / "wmmd.service")], capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr
    assert "Overall exposure level for wmmd.service" in out.stdout


def test_service_settings_keep_can_and_realtime() -> None:
    u = _unit("wmmd.service")
    assert u["Type"] == ["notify"]
    assert u["Restart"] == ["on-failure"]
    assert u["WatchdogSec"] == ["2s"]
    assert u["DynamicUser"] == ["yes"] and u["StateDirectory"] == ["wmmd"]
    assert u["LimitMEMLOCK"] == ["infinity"] and int(u["LimitRTPRIO"][0]) >= 50
    families = u["RestrictAddressFamilies"][0].split()
    assert "AF_CAN" in families and "AF_UNIX" in families  # CAN_RAW and the notify socket
    for forbidden in ("RestrictRealtime", "PrivateNetwork", "CPUSchedulingPolicy"):
        assert forbidden not in u, f"{forbidden}= would break the control loop"
    # the service's realtime priority fits under the unit's limit
    cfg = load_config(ROOT / "config" / "wmmd-service.yaml")
    assert cfg.realtime.priority <= int(u["LimitRTPRIO"][0])


def test_service_configuration() -> None:
    cfg = load_config(ROOT / "config" / "wmmd-service.yaml")
    assert cfg.autostart is False
    assert cfg.realtime.sched_fifo and cfg.realtime.mlockall
    assert cfg.state.enabled
    assert cfg.telemetry.enabled and cfg.telemetry.commands.enabled  # it moves on commands
    assert all(e.startswith("tcp/127.0.0.1:") for e in cfg.telemetry.listen)


def test_can0_network() -> None:
    parser = configparser.ConfigParser(strict=True, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(UNITS / "80-can0.network")
    assert parser["Match"]["Name"] == "can0"
    assert parser["CAN"]["BitRate"] == "500K"
    assert parser["CAN"]["RestartSec"] == "100ms"  # bus-off recovery


def test_vcan_oneshot() -> None:
    u = _unit("wmmd-vcan0.service")
    assert u["Type"] == ["oneshot"] and u["RemainAfterExit"] == ["yes"]
    assert any("type vcan" in v for v in u["ExecStart"])
