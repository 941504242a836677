"""Boot the host's systemd as PID 1 inside User-Mode-Linux, with units under test.

Built from :mod:`tests.uml`'s pieces (mounts, overlays, the init script, the kernel command
line, the environment that crosses); what this adds runs in the init script just before it
``exec``\\ s systemd (``/../shared/notes/systemd-in-uml.md``): an overlay on /etc, the units
put into /etc/systemd/system, what a read-only device-less root cannot use masked, a fresh
machine id, and ``container=`` emptied so that systemd does not take the host's /.dockerenv
for Docker.

The guest boots ``wmmd-test.target``, which must pull a unit that writes its results into
``$WMMD_RESULTS`` (:data:`tests.uml.GUEST_RESULTS`) and powers the guest off
(``SuccessAction=`` / ``FailureAction=poweroff-immediate``).
"""

from __future__ import annotations

import json
import logging
import shlex
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.uml import CONSOLE_FILE, GUEST_RESULTS, GuestSpec, boot, guest_environment, kernel

logger = logging.getLogger(__name__)

TARGET = "wmmd-test.target"
RESULTS_FILE = "results.json"
MASKED = (
    "systemd-remount-fs.service", "systemd-timesyncd.service", "systemd-pstore.service",
    "getty.target", "console-getty.service", "serial-getty@ttyS0.service",
    "systemd-firstboot.service", "systemd-update-utmp.service",
    "systemd-update-utmp-runlevel.service", "systemd-random-seed.service",
    "systemd-sysusers.service", "systemd-binfmt.service", "proc-sys-fs-binfmt_misc.automount",
    "systemd-udevd.service", "systemd-udevd-control.socket", "systemd-udevd-kernel.socket",
    "systemd-udev-trigger.service", "systemd-udev-settle.service", "timers.target",
    "systemd-networkd.service", "systemd-resolved.service", "apt-daily.timer",
    "systemd-journal-flush.service", "e2scrub_reap.service", "ssh.service", "cron.service",
)
"""Units a read-only, device-less guest root cannot or need not run (udev alone costs ~6 s)."""


@dataclass
class SystemdRun:
    """What one boot produced."""

    exit_status: int
    results: dict[str, Any]
    console: str
    seconds: float
    journal: str = ""
    """The boot's journal when the guest saved it as ``journal.txt`` in the results."""


GUEST_VENV = "/run/wmmd-venv"
"""A virtual environment a sandboxed unit can use (see :func:`venv_setup`)."""
GUEST_PYTHON = f"{GUEST_VENV}/bin/python"
GUEST_SRC = "/run/wmmd-src"
"""The checkout under test, bound where a ``PrivateTmp=`` / ``ProtectHome=`` unit can read it
(CI may clone into /tmp, which such a unit does not see)."""
_GUEST_BASE = "/run/wmmd-python"


def venv_setup(venv: Path) -> list[str]:
    """Shell lines giving the guest :data:`GUEST_VENV`: ``venv``'s packages on its base
    interpreter bound at a path that ``ProtectHome=`` and ``DynamicUser=`` units can read
    (a pyenv interpreter lives under /root, which they cannot see)."""
    cfg = dict(line.split(" = ", 1) for line in (venv / "pyvenv.cfg").read_text().splitlines()
               if " = " in line)
    home = Path(cfg["home"])  # the base interpreter's bin directory
    base = home.parent
    version = "python" + ".".join(cfg.get("version", "3.11").split(".")[:2])
    exe = Path(cfg.get("executable", home / version)).name
    q = shlex.quote
    return [
        f"mkdir -p {_GUEST_BASE} {GUEST_VENV}/bin {GUEST_VENV}/lib",
        f"mount --bind {q(str(base))} {_GUEST_BASE}",
        f"ln -s {_GUEST_BASE}/bin/{exe} {GUEST_VENV}/bin/python",
        f"mkdir -p {GUEST_VENV}/lib/{version}",
        f"mount --bind {q(str(venv / 'lib' / version))} {GUEST_VENV}/lib/{version}",
        f"printf 'home = {_GUEST_BASE}/bin\\ninclude-system-site-packages = false\\n' >"
        f" {GUEST_VENV}/pyvenv.cfg",
    ]


def _setup(units_dir: str, venv: Path, src: Path) -> str:
    """Shell run by PID 1 before ``exec systemd`` (units are in ``units_dir``). No module is
    loaded here: the kernel loads vcan, can, can-raw on demand through the helper that
    :func:`tests.uml.module_commands` installs."""
    lines = venv_setup(venv)
    lines += [f"mkdir -p {GUEST_SRC}", f"mount --bind {shlex.quote(str(src))} {GUEST_SRC}"]
    lines += [
        "mkdir -p /etc/systemd/system /etc/tmpfiles.d",
        f"cp -r {units_dir}/. /etc/systemd/system/",
        *(f"ln -sf /dev/null /etc/systemd/system/{u}" for u in MASKED),
        "ln -sf /dev/null /etc/tmpfiles.d/tmp.conf",
        "rm -f /etc/machine-id; cat /proc/sys/kernel/random/uuid | tr -d - > /etc/machine-id",
        "export container=",
        f"exec /lib/systemd/systemd --unit={TARGET} --log-level=notice --show-status=0",
    ]
    return "\n".join(lines)


def run_systemd(units: Mapping[str, str], *, cwd: Path, venv: Path, timeout: float = 240.0,
                mem_mb: int = 1536, env: Mapping[str, str] | None = None) -> SystemdRun:
    """Boot systemd with ``units`` (relative path under /etc/systemd/system → text); the
    units run ``venv``'s packages as :data:`GUEST_PYTHON`, the checkout ``cwd`` being at
    :data:`GUEST_SRC` too.

    Returns the guest's ``results.json`` (empty if it wrote none), its console and the
    duration. ``timeout`` (s) ends the guest with TERM, then KILL; SIGTERM/SIGINT are
    forwarded to it. NoKernelError when no kernel boots here (:func:`tests.uml.kernel`)."""
    chosen = kernel().kernel
    results = Path(tempfile.mkdtemp(prefix="wmmd-uml-systemd-"))
    try:
        units_dir = results / "units"
        for rel, text in units.items():
            target = units_dir / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text)
        spec = GuestSpec(command=["true"], cwd=cwd, results=results,
                         env=guest_environment(extra={"WMMD_RESULTS": GUEST_RESULTS,
                                                      **(env or {})}),
                         writable=(), vcan=(), overlays=("/etc", "/tmp", "/var", "/root",
                                                         "/home"),
                         extra_setup=_setup(f"{GUEST_RESULTS}/units", venv, cwd))
        console = results / CONSOLE_FILE
        b = boot(chosen, spec, timeout=timeout, mem_mb=mem_mb, console=console)
        data: dict[str, Any] = {}
        if (results / RESULTS_FILE).exists():
            data = json.loads((results / RESULTS_FILE).read_text())
        logger.info("systemd guest ran %.1f s (linux.uml status %d)", b.seconds, b.status)
        saved = results / "journal.txt"
        return SystemdRun(b.status, data, console.read_text(errors="replace"), b.seconds,
                          saved.read_text(errors="replace") if saved.exists() else "")
    finally:
        shutil.rmtree(results, ignore_errors=True)
