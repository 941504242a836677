"""Runs inside the User-Mode-Linux guest under systemd (``wmmd-check.service``, as root):
drives the units with ``systemctl`` and writes what it saw to ``$WMMD_RESULTS/results.json``.
The assertions are made on the host (tests/systemd/test_service_uml.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tests.uml.systemd_guest import GUEST_SRC

UNIT = "wmmd.service"
VCAN_CONFIG = f"{GUEST_SRC}/tests/systemd/wmmd-service-vcan.yaml"


def sh(*cmd: str, timeout: float = 120.0) -> dict[str, Any]:
    """Run ``cmd``; its exit code, output and duration (s)."""
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    return {"cmd": " ".join(cmd), "rc": out.returncode, "out": out.stdout[-4000:],
            "err": out.stderr[-4000:], "s": round(time.monotonic() - t0, 2)}


def show(unit: str, *props: str) -> dict[str, str]:
    """``systemctl show -p …`` as a dict."""
    out = sh("systemctl", "show", unit, "-p", ",".join(props))["out"]
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


def journal(unit: str) -> str:
    """The unit's whole journal (messages only; :func:`sh` keeps only an output's end, which
    cut the start-up lines the tests look for once the driver logged more)."""
    out = subprocess.run(["journalctl", "--no-pager", "-o", "cat", "-u", unit],
                         capture_output=True, text=True, timeout=120.0, check=False)
    return out.stdout


def wait_for(unit: str, pred: Any, timeout: float, *props: str) -> tuple[bool, dict[str, str],
                                                                        list[Any]]:
    """Poll ``systemctl show`` until ``pred(props)``; (met, last props, timeline)."""
    t0 = time.monotonic()
    timeline: list[Any] = []
    last: dict[str, str] = {}
    while time.monotonic() - t0 < timeout:
        last = show(unit, *props)
        if not timeline or timeline[-1][1] != last:
            timeline.append((round(time.monotonic() - t0, 2), last))
        if pred(last):
            return True, last, timeline
        time.sleep(0.2)  # polling systemd's view; each call itself takes ~0.2 s here
    return False, last, timeline


PROPS = ("ActiveState", "SubState", "Result", "NRestarts", "MainPID", "StatusText",
         "ExecMainCode", "ExecMainStatus")


VCAN_DROP_IN = Path("/run/systemd/system/wmmd.service.d/vcan.conf")


def vcan_scenario(r: dict[str, Any]) -> None:
    """The same unit against the emulator (wmmd-emulator.service) on vcan0: only the
    configuration path changes, by a runtime drop-in."""
    VCAN_DROP_IN.parent.mkdir(parents=True, exist_ok=True)
    VCAN_DROP_IN.write_text(f"[Service]\nEnvironment=WMMD_CONFIG={VCAN_CONFIG}\n")
    r["vcan_reload"] = sh("systemctl", "daemon-reload")
    r["vcan_sysctl"] = sh("sysctl", "-p", f"{GUEST_SRC}/systemd/60-wmmd-can.conf")
    r["emulator_start"] = sh("systemctl", "start", "wmmd-emulator.service")
    t = time.monotonic()
    r["vcan_unit_start"] = sh("systemctl", "start", UNIT)
    r["vcan_unit_start_s"] = round(time.monotonic() - t, 2)
    r["vcan_started"] = show(UNIT, *PROPS)
    r["vcan_unit_stop"] = sh("systemctl", "stop", UNIT)
    r["vcan_stopped"] = show(UNIT, *PROPS)
    r["vcan_journal"] = journal(UNIT)
    r["emulator_journal"] = journal("wmmd-emulator.service")
    r["emulator_stop"] = sh("systemctl", "stop", "wmmd-emulator.service")


def main() -> int:
    """Run every scenario once; write results.json; always exit 0 (the host judges)."""
    results_dir = Path(os.environ.get("WMMD_RESULTS", "/run/wmmd-uml/results"))
    r: dict[str, Any] = {"t0": time.monotonic()}
    t_boot = float(Path("/proc/uptime").read_text().split()[0])
    r["uptime_at_check"] = t_boot
    try:
        r["vcan_start"] = sh("systemctl", "start", "wmmd-vcan0.service")
        r["vcan_link"] = sh("ip", "-details", "link", "show", "vcan0")
        # the shipped hardening with a CAN probe as the main process
        r["probe_start"] = sh("systemctl", "start", "wmmd-canprobe.service")
        r["probe_show"] = show("wmmd-canprobe.service", *PROPS)
        r["probe_stop"] = sh("systemctl", "stop", "wmmd-canprobe.service")
        r["probe_after"] = show("wmmd-canprobe.service", *PROPS)
        r["probe_journal"] = journal("wmmd-canprobe.service")

        t = time.monotonic()
        r["start"] = sh("systemctl", "start", UNIT)
        r["start_s"] = round(time.monotonic() - t, 2)
        r["started"] = show(UNIT, *PROPS)
        first_pid = r["started"].get("MainPID", "0")
        if int(first_pid) <= 1:
            raise RuntimeError(f"wmmd.service has no main process: {r['started']}")

        # stall the loop on purpose: the watchdog must kill it and systemd restart it
        t = time.monotonic()
        r["stall"] = sh("kill", "-USR1", first_pid)
        ok, last, timeline = wait_for(
            UNIT, lambda p: int(p.get("NRestarts", "0")) >= 1 and p.get("ActiveState") ==
            "active" and p.get("SubState") == "running" and p.get("MainPID") != first_pid
            and p.get("StatusText", "").startswith("HOLD"), 60.0, *PROPS)
        r["restarted"] = {"ok": ok, "last": last, "timeline": timeline,
                          "s": round(time.monotonic() - t, 2)}

        t = time.monotonic()
        r["stop"] = sh("systemctl", "stop", UNIT)
        r["stop_s"] = round(time.monotonic() - t, 2)
        r["stopped"] = show(UNIT, *PROPS)
        r["journal"] = journal(UNIT)
        r["state_dir"] = sh("ls", "-la", "/var/lib/private/wmmd")
        vcan_scenario(r)
    except Exception as exc:  # the host reports it
        r["error"] = f"{type(exc).__name__}: {exc}"
    r["seconds"] = round(time.monotonic() - r.pop("t0"), 2)
    (results_dir / "results.json").write_text(json.dumps(r, indent=1))
    os.sync()
    return 0


if __name__ == "__main__":
    sys.exit(main())
