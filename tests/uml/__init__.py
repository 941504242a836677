"""Run a command inside User-Mode-Linux with a real ``vcan0``.

The host kernel of the development and CI machines has no CAN. ``linux.uml`` (Debian package
``user-mode-linux``) boots in a few seconds with the host's root as a read-only hostfs, so the
guest sees the host's Python, virtual environment and working tree. This module builds the
pieces separately so that other guests (systemd as PID 1, for instance) can reuse them:

* :func:`guest_environment` – the variables that cross into the guest (through a file);
* :func:`init_script` – the shell script that runs as PID 1 (mounts, overlays, vcan, command);
* :func:`kernel_cmdline` – the ``linux.uml`` command line;
* :func:`run` – boots, forwards SIGTERM/SIGINT, enforces a timeout, returns the exit code.

Results cross back through hostfs mounts: the per-run results directory (exit code file) and
the directories listed as writable (by default the caller's working directory).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

logger = logging.getLogger(__name__)

UML_KERNEL = "linux.uml"
UML_MODULES = Path("/usr/lib/uml/modules")
GUEST_RESULTS = "/run/wmmd-uml/results"
"""Where the guest mounts the host's per-run results directory."""
MODULE_ROOT = "/run/uml-modroot"
"""The host has no /lib/modules (and its root is read-only in the guest): the UML modules are
bound under this directory and loaded with ``modprobe -d``."""
MODPROBE = f"modprobe -d {MODULE_ROOT}"
RC_FILE = "rc"
ENV_FILE = "env.sh"
EXIT_NO_RESULT = 125
"""Returned when the guest ended without writing an exit code (crash, kill, timeout)."""
EXIT_TIMEOUT = 124
EXIT_SIGNALLED = 143
"""Returned when SIGTERM/SIGINT was forwarded and the guest ended before the command did."""

PASSED_VARIABLES = ("PATH", "HOME", "LANG", "LANGUAGE", "VIRTUAL_ENV", "CI", "MUJOCO_GL",
                    "PYTHONPATH", "PYTHONUNBUFFERED", "PYTHONHASHSEED", "PYTHONDONTWRITEBYTECODE")
PASSED_PREFIXES = ("LC_", "WMMD_", "PYTEST_")
"""The host variables that reach the guest; nothing else crosses (no credentials)."""


def uml_available() -> bool:
    """True when ``linux.uml`` and its modules are installed."""
    return shutil.which(UML_KERNEL) is not None and UML_MODULES.is_dir()


@dataclass(frozen=True)
class GuestSpec:
    """What one guest boot does.

    ``command`` runs in ``cwd`` with ``env``; ``writable`` host directories are mounted
    read-write at the same path (everything else of the host is read-only, with throw-away
    overlays on /tmp, /var, /root, /home); ``vcan`` names the vcan interfaces created.
    """

    command: Sequence[str]
    cwd: Path
    results: Path
    env: Mapping[str, str] = field(default_factory=dict)
    writable: Sequence[Path] = ()
    vcan: Sequence[str] = ("vcan0",)
    overlays: Sequence[str] = ("/tmp", "/var", "/root", "/home")
    txqueuelen: int = 1000
    """Transmit queue of each vcan in frames (bursts of PDOs need more than the default 10)."""
    extra_setup: str = ""
    """Shell run after the mounts and network, before the command (e.g. a systemd exec)."""


def guest_environment(
    host: Mapping[str, str] | None = None, extra: Mapping[str, str] | None = None
) -> dict[str, str]:
    """The environment the guest command gets: an allow-list of the host's variables,
    ``TERM=dumb``, ``TMPDIR=/tmp`` (the guest's overlay), ``WMMD_UML=1``, then ``extra``."""
    host = os.environ if host is None else host
    env = {k: v for k, v in host.items()
           if k in PASSED_VARIABLES or k.startswith(PASSED_PREFIXES)}
    env.update({"TERM": "dumb", "TMPDIR": "/tmp", "WMMD_UML": "1"})
    if extra:
        env.update(extra)
    return env


def mount_commands(spec: GuestSpec) -> list[str]:
    """Shell lines that give PID 1 a usable system: pseudo file systems, modules,
    overlays, the results and writable hostfs mounts."""
    lines = [
        "mount -t proc proc /proc",
        "mount -t sysfs sysfs /sys",
        "mount -t tmpfs -o mode=0755 tmpfs /run",
        "mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev",
        "mkdir -p /dev/shm /dev/pts",
        "mount -t tmpfs -o mode=1777 tmpfs /dev/shm",
        "mount -t devpts devpts /dev/pts",
        f'mkdir -p {MODULE_ROOT}/lib/modules/"$(uname -r)"',
        f'mount --bind {UML_MODULES}/"$(uname -r)" {MODULE_ROOT}/lib/modules/"$(uname -r)"',
        f"{MODPROBE} overlay",
    ]
    for path in spec.overlays:
        name = path.strip("/").replace("/", "_") or "root"
        up, work = f"/run/overlay/{name}/upper", f"/run/overlay/{name}/work"
        lines.append(f"mkdir -p {up} {work}")
        lines.append(f"mount -t overlay overlay -o lowerdir={path},upperdir={up},workdir={work}"
                     f" {path}")
    lines.append("chmod 1777 /tmp")
    lines.append(f"mkdir -p {GUEST_RESULTS}")
    lines.append(f"mount -t hostfs -o {shlex.quote(str(spec.results))} hostfs {GUEST_RESULTS}")
    for directory in spec.writable:
        q = shlex.quote(str(directory))
        lines.append(f"mkdir -p {q} 2>/dev/null; mount -t hostfs -o {q} hostfs {q}")
    return lines


def network_commands(spec: GuestSpec) -> list[str]:
    """Shell lines that bring up loopback and the vcan interfaces."""
    lines = ["ip link set lo up"]
    if spec.vcan:
        lines += [f"{MODPROBE} {m}" for m in ("can", "can-raw", "can-bcm", "vcan")]
    for name in spec.vcan:
        lines.append(f"ip link add dev {name} type vcan")
        lines.append(f"ip link set {name} txqueuelen {spec.txqueuelen}")
        lines.append(f"ip link set up {name}")
    return lines


def init_script(spec: GuestSpec) -> str:
    """The PID 1 script of the guest: set up, run ``spec.command`` in ``spec.cwd``, write its
    exit code to ``<results>/rc``, sync, power off."""
    setup = "\n".join(f"step sh -c {shlex.quote(line)}"
                      for line in mount_commands(spec) + network_commands(spec))
    command = " ".join(shlex.quote(c) for c in spec.command)
    return f"""#!/bin/sh
# PID 1 of a wmmd User-Mode-Linux guest (generated by tests.uml.init_script).
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
stty -onlcr 2>/dev/null
fail() {{ echo "uml-init: $*" >&2; sync; poweroff -f; }}
step() {{ "$@" || fail "setup step failed: $*"; }}
{setup}
{spec.extra_setup}
. {GUEST_RESULTS}/{ENV_FILE}
cd {shlex.quote(str(spec.cwd))} || fail "no directory {spec.cwd}"
{command} </dev/null
echo $? > {GUEST_RESULTS}/{RC_FILE}
sync
poweroff -f
"""


def kernel_cmdline(init: Path, uml_dir: Path, mem_mb: int = 512,
                   extra: Sequence[str] = ()) -> list[str]:
    """The ``linux.uml`` argument list: hostfs root read-only, ``init`` as PID 1, console on
    the caller's stdin/stdout, UML's pid files under ``uml_dir``. ``extra`` words
    (``KEY=VALUE``) reach the init's environment."""
    return [
        f"mem={mem_mb}M", f"uml_dir={uml_dir}", "root=/dev/root", "rootfstype=hostfs",
        "rootflags=/", "ro",
        f"init={init}", "con=null", "con0=fd:0,fd:1", "ssl=null", "quiet", "loglevel=1", *extra,
    ]


def _write_env(path: Path, env: Mapping[str, str]) -> None:
    with path.open("w") as f:
        for key, value in sorted(env.items()):
            f.write(f"export {key}={shlex.quote(value)}\n")


def run(
    command: Sequence[str],
    *,
    cwd: Path | None = None,
    writable: Sequence[Path] | None = None,
    env: Mapping[str, str] | None = None,
    timeout: float = 600.0,
    mem_mb: int = 512,
    vcan: Sequence[str] = ("vcan0",),
) -> int:
    """Boot a guest, run ``command`` in it and return its exit code.

    ``cwd`` defaults to the caller's directory, ``writable`` to ``[cwd]``. ``timeout`` (s) ends
    the guest (TERM, then KILL 10 s later) and returns 124. SIGTERM/SIGINT to this process are
    forwarded to ``linux.uml``, which then shuts down cleanly.
    """
    if not uml_available():
        raise FileNotFoundError(
            f"{UML_KERNEL} not found: apt-get install -y --no-install-recommends "
            "user-mode-linux kmod")
    cwd = (cwd or Path.cwd()).resolve()
    writable = [cwd] if writable is None else [p.resolve() for p in writable]
    results = Path(tempfile.mkdtemp(prefix="wmmd-uml-"))
    try:
        spec = GuestSpec(command=command, cwd=cwd, results=results,
                         env=guest_environment(extra=env), writable=writable, vcan=vcan)
        init = results / "init.sh"
        init.write_text(init_script(spec))
        init.chmod(0o755)
        _write_env(results / ENV_FILE, spec.env)
        argv = ["timeout", "--kill-after=10", f"{timeout:.0f}", UML_KERNEL,
                *kernel_cmdline(init, results / "uml", mem_mb)]
        uml_env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "TERM": "dumb",
                   "TMPDIR": "/dev/shm", "HOME": str(results)}
        t0 = time.monotonic()
        proc = subprocess.Popen(argv, env=uml_env, stdin=subprocess.DEVNULL,
                                start_new_session=True)

        forwarded: list[int] = []

        def forward(signum: int, _frame: FrameType | None) -> None:
            forwarded.append(signum)
            logger.warning("forwarding signal %d to linux.uml", signum)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)

        old = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            status = proc.wait()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        logger.info("guest ran %.1f s, linux.uml status %d", time.monotonic() - t0, status)
        rc_file = results / RC_FILE
        if rc_file.exists():
            return int(rc_file.read_text().strip() or EXIT_NO_RESULT)
        if forwarded:
            return EXIT_SIGNALLED
        if status == EXIT_TIMEOUT:
            print(f"tests.uml: guest timed out after {timeout:.0f} s", file=sys.stderr)
            return EXIT_TIMEOUT
        print(f"tests.uml: guest ended without an exit code (linux.uml status {status})",
              file=sys.stderr)
        return EXIT_NO_RESULT
    finally:
        shutil.rmtree(results, ignore_errors=True)
