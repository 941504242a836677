"""Run a command inside User-Mode-Linux with a real ``vcan0``.

The host kernel of the development and CI machines has no CAN. ``linux.uml`` (Debian package
``user-mode-linux``) boots in a few seconds with the host's root as a read-only hostfs, so the
guest sees the host's Python, virtual environment and working tree. This module builds the
pieces separately so that other guests (systemd as PID 1, for instance) can reuse them:

* :func:`guest_environment` – the variables that cross into the guest (through a file);
* :func:`init_script` – the shell script that runs as PID 1 (mounts, overlays, vcan, command);
* :func:`kernel_cmdline` – the ``linux.uml`` command line;
* :func:`kernel` – which kernel boots here (:mod:`tests.uml.kernel`: the distribution's, or a
  newer one fetched from Debian where it panics), probed once per host boot;
* :func:`boot` – boots a guest, forwards SIGTERM/SIGINT, enforces a timeout;
* :func:`run` – :func:`boot` with a command, returns its exit code.

Results cross back through hostfs mounts: the per-run results directory (exit code file) and
the directories listed as writable (by default the caller's working directory).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from types import FrameType

from tests.uml.kernel import (
    ENV_CHOICE,
    Choice,
    Kernel,
    NoKernelError,
    Verdict,
    cache_dir,
    candidates,
    choose,
    in_ci,
)

logger = logging.getLogger(__name__)

__all__ = ["Choice", "Kernel", "NoKernelError", "in_ci"]

GUEST_RESULTS = "/run/wmmd-uml/results"
"""Where the guest mounts the host's per-run results directory."""
MODULE_ROOT = "/run/uml-modroot"
"""The host has no /lib/modules (and its root is read-only in the guest): the kernel's modules
are bound under this directory and loaded with ``modprobe -d``."""
MODPROBE = f"modprobe -d {MODULE_ROOT}"
MODPROBE_HELPER = "/run/uml-modprobe"
"""What ``/proc/sys/kernel/modprobe`` names in the guest: ``modprobe -d MODULE_ROOT "$@"``, so
the kernel's own module loading (can-raw, can-bcm on the first socket) finds the modules."""
RC_FILE = "rc"
ENV_FILE = "env.sh"
CONSOLE_FILE = "console.log"
EXIT_NO_RESULT = 125
"""Returned when the guest ended without writing an exit code (crash, kill, timeout)."""
EXIT_TIMEOUT = 124
EXIT_SIGNALLED = 143
"""Returned when SIGTERM/SIGINT was forwarded and the guest ended before the command did."""
PROBE_TIMEOUT = 180.0
"""s: a probe boot (3–8 s here; a loaded machine may be much slower)."""
HOST_TOOLS = ("modprobe", "ip")
"""Host programs the guest's init runs (kmod, iproute2): the guest's root is the host's."""
FORWARDED = (signal.SIGTERM, signal.SIGINT)

PASSED_VARIABLES = ("PATH", "HOME", "LANG", "LANGUAGE", "VIRTUAL_ENV", "CI", "MUJOCO_GL",
                    "PYTHONPATH", "PYTHONUNBUFFERED", "PYTHONHASHSEED", "PYTHONDONTWRITEBYTECODE")
PASSED_PREFIXES = ("LC_", "WMMD_", "PYTEST_")
"""The host variables that reach the guest; nothing else crosses (no credentials)."""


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


@dataclass(frozen=True)
class Boot:
    """How a guest ended."""

    status: int
    """Exit status of ``timeout linux.uml`` (124: timed out; negative: killed by a signal)."""
    rc: int | None
    """The exit code the guest wrote, None when it wrote none (panic, kill, timeout)."""
    signalled: bool
    """SIGTERM/SIGINT reached this process and was forwarded to the guest."""
    seconds: float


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


def module_commands(modules: Path) -> list[str]:
    """Shell lines that make ``modules`` (the kernel's module tree) loadable: bound under a
    tmpfs as ``MODULE_ROOT/lib/modules/<release>``, and the kernel's own module loading
    pointed at a helper that uses the same root."""
    target = f'{MODULE_ROOT}/lib/modules/"$(uname -r)"'
    helper = f'#!/bin/sh\nexec "$(command -v modprobe)" -d {MODULE_ROOT} "$@"\n'
    return [
        f"mkdir -p {target}",
        f"mount --bind {shlex.quote(str(modules))} {target}",
        f"printf '{helper}' > {MODPROBE_HELPER}",
        f"chmod 755 {MODPROBE_HELPER}",
        f"echo {MODPROBE_HELPER} > /proc/sys/kernel/modprobe",
    ]


def mount_commands(spec: GuestSpec, modules: Path) -> list[str]:
    """Shell lines that give PID 1 a usable system: pseudo file systems, the kernel's
    ``modules``, overlays, the results and writable hostfs mounts."""
    lines = [
        "mount -t proc proc /proc",
        "mount -t sysfs sysfs /sys",
        "mount -t tmpfs -o mode=0755 tmpfs /run",
        "mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev",
        "mkdir -p /dev/shm /dev/pts",
        "mount -t tmpfs -o mode=1777 tmpfs /dev/shm",
        "mount -t devpts devpts /dev/pts",
        *module_commands(modules),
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
    """Shell lines that bring up loopback and the vcan interfaces (``vcan`` is loaded here;
    can, can-raw and can-bcm by the kernel when a socket first needs them)."""
    lines = ["ip link set lo up"]
    if spec.vcan:
        lines.append(f"{MODPROBE} vcan")
    for name in spec.vcan:
        lines.append(f"ip link add dev {name} type vcan")
        lines.append(f"ip link set {name} txqueuelen {spec.txqueuelen}")
        lines.append(f"ip link set up {name}")
    return lines


def init_script(spec: GuestSpec, modules: Path) -> str:
    """The PID 1 script of the guest: set up (``modules`` is the kernel's module tree), run
    ``spec.command`` in ``spec.cwd``, write its exit code to ``<results>/rc``, sync, power
    off."""
    setup = "\n".join(f"step sh -c {shlex.quote(line)}"
                      for line in mount_commands(spec, modules) + network_commands(spec))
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


def _wait_forwarding(proc: subprocess.Popen[bytes]) -> bool:
    """Wait for ``proc``; SIGTERM/SIGINT received meanwhile are forwarded to its process
    group as SIGTERM (``linux.uml`` then shuts down cleanly). The handler only records the
    signal; the wake-up byte (``signal.set_wakeup_fd``) ends the ``select`` here, which does
    the logging and the kill. True if a signal was forwarded. Outside the main thread
    (no handlers there) it only waits."""
    if threading.current_thread() is not threading.main_thread():
        proc.wait()
        return False
    received: list[int] = []

    def note(signum: int, _frame: FrameType | None) -> None:
        received.append(signum)

    wake_r, wake_w = os.pipe()
    pidfd = os.pidfd_open(proc.pid)
    for fd in (wake_r, wake_w):
        os.set_blocking(fd, False)
    old_wakeup = signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
    old = {s: signal.signal(s, note) for s in FORWARDED}
    forwarded = 0
    try:
        while proc.poll() is None:
            select.select([pidfd, wake_r], [], [])
            with contextlib.suppress(BlockingIOError):
                os.read(wake_r, 512)
            while forwarded < len(received):
                logger.warning("forwarding signal %d to linux.uml", received[forwarded])
                forwarded += 1
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        signal.set_wakeup_fd(old_wakeup)
        for fd in (wake_r, wake_w, pidfd):
            os.close(fd)
    return forwarded > 0


def boot(kernel: Kernel, spec: GuestSpec, *, timeout: float, mem_mb: int = 512,
         console: Path | None = None) -> Boot:
    """Boot ``kernel`` with ``spec`` (its results directory must exist): write the init
    script and the environment file there, run ``linux.uml`` under ``timeout`` (s: TERM,
    then KILL 10 s later), forward SIGTERM/SIGINT, read the exit code the guest wrote.
    The console goes to ``console`` (a file) or this process's stdout."""
    init = spec.results / "init.sh"
    init.write_text(init_script(spec, kernel.modules))
    init.chmod(0o755)
    _write_env(spec.results / ENV_FILE, spec.env)
    argv = ["timeout", "--kill-after=10", f"{timeout:.0f}", str(kernel.path),
            *kernel_cmdline(init, spec.results / "uml", mem_mb)]
    uml_env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "TERM": "dumb",
               "TMPDIR": "/dev/shm", "HOME": str(spec.results)}
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        out = stack.enter_context(console.open("wb")) if console is not None else None
        proc = subprocess.Popen(argv, env=uml_env, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT if out else None,
                                start_new_session=True)
        try:
            signalled = _wait_forwarding(proc)
        except BaseException:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            raise
    seconds = time.monotonic() - t0
    rc_file = spec.results / RC_FILE
    text = rc_file.read_text().strip() if rc_file.exists() else ""
    rc = int(text) if text.lstrip("-").isdigit() else None
    logger.info("guest ran %.1f s, linux.uml status %d", seconds, proc.returncode)
    return Boot(proc.returncode, rc, signalled, seconds)


def _console_reason(console: str, status: int) -> str:
    """One line saying why a probe boot failed: the panic, the failed init step, else the
    console's last line and the exit status."""
    lines = [" ".join(ln.split()) for ln in console.splitlines() if ln.strip()]
    for marker in ("Kernel panic", "uml-init:"):
        for line in lines:
            if marker in line:
                return line
    last = f", last console line: {lines[-1][:200]}" if lines else ""
    return f"ended without an exit code (linux.uml status {status}){last}"


def probe_boot(kernel: Kernel, timeout: float = PROBE_TIMEOUT) -> Verdict:
    """Boot ``kernel`` with ``true`` and the usual setup (modules, overlays, vcan0).
    KeyboardInterrupt when SIGTERM/SIGINT ended the probe."""
    results = Path(tempfile.mkdtemp(prefix="wmmd-uml-probe-"))
    try:
        spec = GuestSpec(command=["true"], cwd=Path("/"), results=results,
                         env=guest_environment())
        console = results / CONSOLE_FILE
        b = boot(kernel, spec, timeout=timeout, console=console)
        if b.signalled:  # the user, not the kernel: stop here rather than fetch another
            raise KeyboardInterrupt("interrupted during the UML kernel probe")
        if b.rc == 0:
            return Verdict(True, "", b.seconds)
        if b.status == EXIT_TIMEOUT:
            return Verdict(False, f"the probe boot timed out after {timeout:.0f} s", b.seconds,
                           definite=False)
        if b.rc is not None:
            return Verdict(False, f"`true` exited {b.rc} in the guest", b.seconds)
        return Verdict(False, _console_reason(console.read_text(errors="replace"), b.status),
                       b.seconds)
    finally:
        shutil.rmtree(results, ignore_errors=True)


def _host_tools_missing() -> list[str]:
    path = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])
    return [t for t in HOST_TOOLS if shutil.which(t, path=path) is None]


@cache
def _chosen(setting: str, cache_path: Path) -> Choice:
    missing = _host_tools_missing()
    if missing:
        raise NoKernelError(f"the guest needs {', '.join(missing)} on the host (apt-get "
                                "install -y --no-install-recommends kmod iproute2)")
    choice = choose(candidates(setting, cache_path), probe_boot, cache_path)
    print(choice.line(), file=sys.stderr, flush=True)
    return choice


def kernel() -> Choice:
    """The kernel guests boot here (once per process; probes kept per host boot), its
    reason printed once. NoKernelError (one line) when none can be had or boots."""
    return _chosen(os.environ.get(ENV_CHOICE, "").strip(), cache_dir())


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
    forwarded to ``linux.uml``, which then shuts down cleanly. NoKernelError when no
    kernel boots here (:func:`kernel`).
    """
    chosen = kernel().kernel
    cwd = (cwd or Path.cwd()).resolve()
    writable = [cwd] if writable is None else [p.resolve() for p in writable]
    results = Path(tempfile.mkdtemp(prefix="wmmd-uml-"))
    try:
        spec = GuestSpec(command=command, cwd=cwd, results=results,
                         env=guest_environment(extra=env), writable=writable, vcan=vcan)
        b = boot(chosen, spec, timeout=timeout, mem_mb=mem_mb)
        if b.rc is not None:
            return b.rc
        if b.signalled:
            return EXIT_SIGNALLED
        if b.status == EXIT_TIMEOUT:
            print(f"tests.uml: guest timed out after {timeout:.0f} s", file=sys.stderr)
            return EXIT_TIMEOUT
        print(f"tests.uml: guest ended without an exit code (linux.uml status {b.status})",
              file=sys.stderr)
        return EXIT_NO_RESULT
    finally:
        shutil.rmtree(results, ignore_errors=True)
