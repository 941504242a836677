"""Real-time settings of the control thread: SCHED_FIFO, mlockall, CPU affinity.

:func:`apply` runs on the control thread just before the loop. Linux applies
``sched_setscheduler(0, …)`` and ``sched_setaffinity(0, …)`` to the *calling thread*, so only
the control thread becomes real-time; threads it creates later inherit its policy, which is
why helper threads call :func:`demote_current_thread` first thing. Each setting is reported
as applied or refused with the reason: without privileges (``LimitRTPRIO=`` /
``LimitMEMLOCK=`` in the unit, or CAP_SYS_NICE / CAP_IPC_LOCK) the kernel answers EPERM and
the daemon runs on, time-shared.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import logging
import os
import threading
from dataclasses import dataclass, field

logger = logging.getLogger(__name__)

MCL_CURRENT = 1
MCL_FUTURE = 2
"""Linux ``mlockall`` flags (asm-generic; the same on x86-64 and arm64)."""

_HINTS = {
    "sched_fifo": "LimitRTPRIO= in the unit or CAP_SYS_NICE",
    "mlockall": "LimitMEMLOCK=infinity in the unit or CAP_IPC_LOCK",
}


@dataclass(frozen=True)
class RealtimeOptions:
    """Real-time settings of the control thread (all off: an ordinary time-shared thread)."""

    sched_fifo: bool = field(default=False, metadata={
        "doc": "run the control thread (only) under SCHED_FIFO at `priority`"})
    priority: int = field(default=50, metadata={
        "doc": "SCHED_FIFO priority of the control thread (1 lowest … 99 highest); keep it "
               "below the kernel's IRQ threads (50 on PREEMPT_RT) unless measured otherwise",
        "min": 1, "max": 99})
    mlockall: bool = field(default=False, metadata={
        "doc": "lock all current and future pages in RAM (mlockall MCL_CURRENT|MCL_FUTURE): "
               "no page fault stalls the loop"})
    cpu_affinity: tuple[int, ...] = field(default=(), metadata={
        "doc": "CPUs the control thread may run on (empty: leave as inherited)", "min": 0})


def _errno_text(err: int) -> str:
    return f"{errno.errorcode.get(err, str(err))} ({os.strerror(err)})"


def _refused(setting: str, exc: OSError) -> str:
    err = exc.errno or 0
    hint = f"; needs {_HINTS[setting]}" if err == errno.EPERM and setting in _HINTS else ""
    return f"{setting}: refused: {_errno_text(err)}{hint}"


def apply_sched_fifo(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for the calling thread; the report line."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return _refused("sched_fifo", exc)
    return f"sched_fifo: applied (priority {priority}, control thread {_tid()})"


def apply_mlockall() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE) for the process; the report line."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return _refused("mlockall", OSError(ctypes.get_errno(), "mlockall"))
    return f"mlockall: applied (locked {_locked_kib()} KiB)"


def apply_affinity(cpus: tuple[int, ...]) -> str:
    """Pin the calling thread to ``cpus``; the report line."""
    try:
        os.sched_setaffinity(0, set(cpus))
    except OSError as exc:
        return _refused("cpu_affinity", exc) + f" for CPUs {list(cpus)}"
    return f"cpu_affinity: applied (CPUs {sorted(os.sched_getaffinity(0))})"


def lock_memory(options: RealtimeOptions) -> list[str]:
    """``mlockall`` now when configured (it is process-wide, and locking ~1 GB can take half
    a second: done before the drives are enabled, not between their activation and the
    loop); the report line, logged."""
    if not options.mlockall:
        return []
    return _report([apply_mlockall()])


def apply(options: RealtimeOptions, memory_locked: bool = False) -> list[str]:
    """Apply ``options`` to the calling (control) thread (and ``mlockall`` unless
    ``memory_locked``: :func:`lock_memory` did it); one report line per setting, each also
    logged (info when applied, warning when refused). Never raises on refusal."""
    lines: list[str] = []
    if options.cpu_affinity:
        lines.append(apply_affinity(options.cpu_affinity))
    if options.mlockall and not memory_locked:
        lines.append(apply_mlockall())
    if options.sched_fifo:
        lines.append(apply_sched_fifo(options.priority))
    if not lines and not options.mlockall:
        lines.append("realtime: all settings off (time-shared control thread)")
    return _report(lines)


def _report(lines: list[str]) -> list[str]:
    for line in lines:
        (logger.warning if ": refused:" in line else logger.info)("%s", line)
    return lines


def demote_current_thread() -> None:
    """Return the calling thread to SCHED_OTHER (helper threads started by a real-time
    thread inherit its policy); a no-op when it is not real-time."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:  # pragma: no cover - lowering a priority is always allowed
        logger.warning("could not return thread %d to SCHED_OTHER: %s", _tid(), exc)


def current_thread_settings() -> dict[str, object]:
    """The calling thread's policy, priority and CPUs, and the process's locked memory."""
    policy = os.sched_getscheduler(0)
    names = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}
    return {"policy": names.get(policy, str(policy)),
            "priority": os.sched_getparam(0).sched_priority,
            "cpus": sorted(os.sched_getaffinity(0)), "locked_kib": _locked_kib()}


def _tid() -> int:
    return threading.get_native_id()


def _locked_kib() -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0
