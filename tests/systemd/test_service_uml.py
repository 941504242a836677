"""The shipped ``wmmd.service`` under a real systemd (PID 1 in User-Mode-Linux), with only
paths overridden by a drop-in (plus ``WMMD_DEBUG_STALL=1``, which lets SIGUSR1 stall the
loop): reaches active after READY=1, is killed by the watchdog and restarted when its loop
stalls, stops cleanly, and its hardening keeps AF_CAN (a probe under the same unit opens
vcan0). One boot for all of it (≈ 35 s); each test checks one part of what it recorded."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

from tests.uml.systemd_guest import GUEST_PYTHON, GUEST_SRC, TARGET, run_systemd

pytestmark = [pytest.mark.systemd, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
PYTHON = GUEST_PYTHON  # this venv, visible to a DynamicUser/ProtectHome unit


def _units() -> dict[str, str]:
    shipped = (ROOT / "systemd" / "wmmd.service").read_text()
    return {
        "wmmd.service": shipped,
        "wmmd-vcan0.service": (ROOT / "systemd" / "wmmd-vcan0.service").read_text(),
        # only paths (and the stall test hook) overridden
        "wmmd.service.d/test-paths.conf": (
            "[Service]\n"
            f"Environment=WMMD_CONFIG={GUEST_SRC}/config/wmmd-service.yaml\n"
            f"Environment=PYTHONPATH={GUEST_SRC}\n"
            "Environment=WMMD_DEBUG_STALL=1\n"
            "ExecStart=\n"
            f"ExecStart={PYTHON} -m wmmd.cli run --config ${{WMMD_CONFIG}}\n"),
        # the same unit and hardening with a CAN probe as its main process
        "wmmd-canprobe.service": shipped,
        "wmmd-canprobe.service.d/test-paths.conf": (
            "[Service]\n"
            f"Environment=PYTHONPATH={GUEST_SRC}\n"
            "ExecStart=\n"
            f"ExecStart={PYTHON} -m tests.systemd.canprobe vcan0\n"),
        "wmmd-check.service": (
            "[Unit]\nDescription=wmmd systemd checks\nAfter=basic.target\n"
            "SuccessAction=poweroff-immediate\nFailureAction=poweroff-immediate\n"
            "[Service]\nType=oneshot\nTimeoutStartSec=300\n"
            f"WorkingDirectory={ROOT}\n"
            f"Environment=PYTHONPATH={ROOT} PYTHONDONTWRITEBYTECODE=1 "
            "WMMD_RESULTS=/run/wmmd-uml/results\n"
            f"ExecStart={PYTHON} -m tests.systemd.guest_check\n"
            "StandardOutput=journal+console\n"
            "ExecStopPost=/bin/sh -c 'journalctl -b --no-pager -o short-monotonic > "
            "/run/wmmd-uml/results/journal.txt; sync'\n"),
        # the drives of the vcan scenario (tests/vcan's bench, the ideal plant)
        "wmmd-emulator.service": (
            "[Unit]\nDescription=wmmd drive emulator on vcan0\nRequires=wmmd-vcan0.service\n"
            "After=wmmd-vcan0.service\n[Service]\nType=simple\n"
            f"Environment=PYTHONPATH={GUEST_SRC} PYTHONDONTWRITEBYTECODE=1\n"
            f"ExecStart={PYTHON} -m sim.emulator --channel vcan0 --plant ideal "
            f"--config {GUEST_SRC}/tests/vcan/wmmd-vcan-uml.yaml\n"),
        TARGET: "[Unit]\nDescription=wmmd systemd tests\nRequires=wmmd-check.service\n"
                "After=wmmd-check.service\n",
    }


@pytest.fixture(scope="module")
def guest() -> dict[str, Any]:
    run = run_systemd(_units(), cwd=ROOT, venv=Path(sys.prefix), timeout=420)
    r = run.results
    assert r, (f"the guest wrote no results (status {run.exit_status}):\n{run.console[-3000:]}"
                f"\n{run.journal[-6000:]}")
    assert "error" not in r, r["error"]
    print(f"systemd guest: {run.seconds:.1f} s in all, checks {r['seconds']} s "
          f"(systemd reached the check at {r['uptime_at_check']:.1f} s guest uptime); "
          f"start to READY {r.get('start_s')} s, stall to restarted {r['restarted']['s']} s, "
          f"stop {r.get('stop_s')} s")
    return r


def test_reaches_active_after_ready(guest: dict[str, Any]) -> None:
    assert guest["start"]["rc"] == 0, guest["start"]
    started = guest["started"]
    assert (started["ActiveState"], started["SubState"]) == ("active", "running")
    assert started["StatusText"].startswith("HOLD"), started  # autostart off: it waits
    journal = guest["journal"]
    assert "service ready (systemd notified)" in journal
    assert "sched_fifo: applied (priority 50" in journal  # LimitRTPRIO= lets it
    assert "mlockall: applied" in journal  # LimitMEMLOCK=infinity lets it


def test_watchdog_kills_and_restarts_a_stalled_loop(guest: dict[str, Any]) -> None:
    restarted = guest["restarted"]
    assert restarted["ok"], restarted["timeline"]
    assert int(restarted["last"]["NRestarts"]) == 1
    journal = guest["journal"]
    assert "stalling the control loop on purpose" in journal
    assert "Watchdog timeout" in journal
    assert "Failed with result 'watchdog'" in journal
    assert restarted["last"]["StatusText"].startswith("HOLD")  # back in HOLD, not running


def test_stops_cleanly(guest: dict[str, Any]) -> None:
    assert guest["stop"]["rc"] == 0
    stopped = guest["stopped"]
    assert stopped["ActiveState"] == "inactive" and stopped["Result"] == "success", stopped
    assert stopped["ExecMainCode"] == "1" and stopped["ExecMainStatus"] == "0", stopped
    assert "driver finalized" in guest["journal"]
    # the learned state was saved at stop into StateDirectory= (the FNN-EKF controller)
    assert "fnn.state" in guest["state_dir"]["out"], guest["state_dir"]


def test_hardening_keeps_can(guest: dict[str, Any]) -> None:
    assert guest["vcan_start"]["rc"] == 0, guest["vcan_start"]
    assert "vcan" in guest["vcan_link"]["out"]
    assert guest["probe_start"]["rc"] == 0, guest["probe_journal"]
    assert guest["probe_show"]["ActiveState"] == "active"
    line = next(s for s in guest["probe_journal"].splitlines() if s.startswith("canprobe:"))
    assert line.startswith("canprobe: ok on vcan0 as uid "), line
    assert not line.startswith("canprobe: ok on vcan0 as uid 0:")  # a dynamic user, not root
    assert guest["probe_after"]["Result"] == "success"


def test_runs_the_drives_of_the_emulator_on_vcan0(guest: dict[str, Any]) -> None:
    assert guest["emulator_start"]["rc"] == 0, guest["emulator_journal"]
    assert guest["vcan_unit_start"]["rc"] == 0, guest["vcan_journal"][-3000:]
    started = guest["vcan_started"]
    assert (started["ActiveState"], started["SubState"]) == ("active", "running"), started
    assert started["StatusText"].startswith("HOLD"), started  # READY=1 once the drives are on
    journal = guest["vcan_journal"]
    assert "start-up of 8 nodes on vcan0" in journal
    # the shipped sysctl.d file lets the unit (no CAP_NET_ADMIN) have the buffer it asks
    assert guest["vcan_sysctl"]["rc"] == 0, guest["vcan_sysctl"]
    assert "CAN receive buffer 4096 KiB:" in journal, journal[-3000:]
    assert "not the 4096 KiB asked" not in journal
    assert "emulating nodes [1, 2, 3, 4, 5, 6, 7, 8] on vcan0" in guest["emulator_journal"]
    assert guest["vcan_unit_stop"]["rc"] == 0
    stopped = guest["vcan_stopped"]
    # SIGTERM right after READY: deactivation, disable, NMT stop, exit 0 (the stall
    # supervision once took the deactivation's cycles for a stalled loop: exit 1)
    assert (stopped["ActiveState"], stopped["Result"], stopped["ExecMainStatus"]) == \
        ("inactive", "success", "0"), f"{stopped}\n{journal[-3000:]}"
    assert "driver deactivate: now INACTIVE" in journal, journal[-3000:]
    assert "driver finalized" in journal, journal[-3000:]  # the drives were shut down
    assert "wmmd run summary" in journal, journal[-3000:]
