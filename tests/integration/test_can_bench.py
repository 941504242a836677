"""``wmmd bench can`` in a short run: the JSON's fields, finite and positive; bad arguments."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wmmd.cli", "bench", "can", *args],
                          capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)


def finite_positive(figures: dict[str, float]) -> bool:
    return all(math.isfinite(v) and v > 0 for v in figures.values())


def test_a_short_run_reports_the_master_split_by_thread_and_the_baseline() -> None:
    out = bench("--cycles", "40", "--repeat", "2", "--json")
    assert out.returncode == 0, out.stderr
    report: dict[str, Any] = json.loads(out.stdout)
    assert report["cycles"] == 40 and report["repeat"] == 2 and report["nodes"] == 8
    assert report["baseline"] == "mujoco" and "not SocketCAN" in report["caveat"]
    bus_cases = ("socketcan", "socketcan_diagnostics")
    assert [(r["case"], r["repeat"]) for r in report["runs"]] == [
        (case, k) for k in (0, 1) for case in ("mujoco", *bus_cases)]
    for run in report["runs"]:
        assert run["cycles"] == 40 and run["threads_ended"] == run["threads_unmeasured"] == []
        assert all(math.isfinite(v) and v >= 0 for v in run["lateness_us"].values())
        assert finite_positive(run["cpu_us"]["control"])
        assert finite_positive(run["cpu_us"]["read"]) and finite_positive(run["cpu_us"]["write"])
    for run in (r for r in report["runs"] if r["case"] in bus_cases):
        for group in ("clock", "notifier", "master", "emulator"):
            assert finite_positive(run["cpu_us"][group]), group
        assert run["cpu_us"]["master"]["mean"] > run["cpu_us"]["control"]["mean"]
        threads = run["threads"]
        assert threads["clock"] == ["canopen-sync"]
        assert len(threads["notifier"]) == 1 and "emulator" not in threads["notifier"][0]
        assert {"emulator-sync", "emulator-watchdog"} <= set(threads["emulator"])
        assert sum(n.startswith("Cyclic send task") for n in threads["emulator"]) == 8
        bus = run["bus_counts"]  # every read ran a bus cycle or took the background clock's
        assert bus["cycles"] >= 40 >= bus["cycles"] - bus["background_cycles"]
        # the channel: off, or asking in most cycles (6 modules, each every 8 periods)
        asked = bus["diagnostics_requests"]
        assert asked == 0 if run["case"] == "socketcan" else asked >= 20, bus
    for run in (r for r in report["runs"] if r["case"] == "mujoco"):
        assert run["cpu_us"]["master"] == run["cpu_us"]["control"]  # no thread of its own
        assert "clock" not in run["threads"] and "notifier" not in run["threads"]
    for case in bus_cases:
        ratio = report["summary"][case]["master_to_baseline"]
        assert finite_positive(ratio) and ratio["min"] <= ratio["median"] <= ratio["max"]
        master = report["summary"][case]["cpu_us"]["master"]["mean"]
        assert finite_positive(master) and master["min"] <= master["max"]


def test_a_bad_argument_is_refused_with_exit_2() -> None:
    for args, problem in ((("--cycles", "0"), "argument --cycles: 0 must be > 0"),
                          (("--repeat", "three"),
                           "argument --repeat: 'three' is not a whole number")):
        out = bench(*args)
        assert out.returncode == 2
        assert out.stderr.endswith(f"{problem}\n") and out.stdout == ""
