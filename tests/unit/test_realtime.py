"""Real-time settings: applied to the calling thread only, refusals reported with reasons.

Each probe runs in a subprocess so that SCHED_FIFO, affinity and mlockall never leak into the
pytest process. The refusals are real: as root, the probe drops to uid 65534 without
capabilities (``setpriv``), where the kernel answers EPERM / ENOMEM."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from typing import Any

import pytest

from wmmd.config import ConfigError, build
from wmmd.realtime import RealtimeOptions, apply

PROBE = textwrap.dedent("""
    import json, os, sys, threading
    from wmmd.realtime import RealtimeOptions, apply, current_thread_settings, \\
        demote_current_thread
    opts = RealtimeOptions(**json.loads(sys.argv[1]))
    seen = {}
    def helper():
        seen["helper_before"] = current_thread_settings()
        demote_current_thread()
        seen["helper_after"] = current_thread_settings()
    other = {}
    def bystander(ev):
        ev.wait()
        other.update(current_thread_settings())
    ev = threading.Event()
    t0 = threading.Thread(target=bystander, args=(ev,)); t0.start()
    lines = apply(opts)
    ev.set(); t0.join()
    t = threading.Thread(target=helper); t.start(); t.join()
    print(json.dumps({"lines": lines, "control": current_thread_settings(),
                      "bystander": other, **seen}))
""")


def _probe(options: dict[str, object], user: str | None = None) -> dict[str, Any]:
    cmd = [sys.executable, "-c", PROBE, json.dumps(options)]
    if user is not None:
        cmd = ["setpriv", f"--reuid={user}", f"--regid={user}", "--clear-groups",
               "--inh-caps=-all", "--bounding-set=-all", *cmd]
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env,
                         check=False)
    assert out.returncode == 0, out.stderr
    return dict(json.loads(out.stdout))


def _fifo_allowed() -> bool:
    try:
        out = _probe({"sched_fifo": True, "priority": 1})
    except AssertionError:
        return False
    return "applied" in str(out["lines"])


def test_all_off_is_reported() -> None:
    assert apply(RealtimeOptions()) == ["realtime: all settings off (time-shared control thread)"]


def test_options_are_validated() -> None:
    with pytest.raises(ConfigError, match="priority"):
        build(RealtimeOptions, {"priority": 100}, "x.yaml")
    with pytest.raises(ConfigError, match=r"cpu_affinity\[0\]"):
        build(RealtimeOptions, {"cpu_affinity": [-1]}, "x.yaml")
    assert build(RealtimeOptions, {"sched_fifo": True, "cpu_affinity": [0]}).cpu_affinity == (0,)


@pytest.mark.skipif(not _fifo_allowed(), reason="SCHED_FIFO not permitted here")
def test_fifo_and_affinity_on_the_control_thread_only() -> None:
    cpu = sorted(os.sched_getaffinity(0))[-1]
    out = _probe({"sched_fifo": True, "priority": 20, "cpu_affinity": [cpu]})
    lines = out["lines"]
    assert any(s.startswith("sched_fifo: applied (priority 20") for s in lines)
    assert any(s.startswith(f"cpu_affinity: applied (CPUs [{cpu}])") for s in lines)
    control, bystander = out["control"], out["bystander"]
    assert control["policy"] == "fifo" and control["priority"] == 20
    assert control["cpus"] == [cpu]
    # a thread that already existed keeps SCHED_OTHER and all CPUs
    assert bystander["policy"] == "other"
    assert bystander["cpus"] == sorted(os.sched_getaffinity(0))
    # a thread started later inherits FIFO until it demotes itself
    assert out["helper_before"]["policy"] == "fifo"
    assert out["helper_after"]["policy"] == "other"


def test_mlockall_applied_or_refused_with_reason() -> None:
    out = _probe({"mlockall": True})
    (line,) = out["lines"]
    if line.startswith("mlockall: applied"):
        assert out["control"]["locked_kib"] > 10_000
    else:
        assert line.startswith("mlockall: refused: ")


def test_unknown_cpu_is_refused() -> None:
    out = _probe({"cpu_affinity": [4096]})
    (line,) = out["lines"]
    assert line.startswith("cpu_affinity: refused: EINVAL"), line


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged user")
def test_refused_without_privileges_eperm() -> None:
    out = _probe({"sched_fifo": True, "mlockall": True}, user="65534")
    lines = out["lines"]
    fifo = next(s for s in lines if s.startswith("sched_fifo"))
    assert fifo.startswith("sched_fifo: refused: EPERM"), fifo
    assert "LimitRTPRIO=" in fifo
    assert out["control"]["policy"] == "other"
    lock = next(s for s in lines if s.startswith("mlockall"))
    # with a RLIMIT_MEMLOCK below the process size mlockall fails (ENOMEM or EPERM)
    assert lock.startswith(("mlockall: refused: ENOMEM", "mlockall: refused: EPERM")), lock
