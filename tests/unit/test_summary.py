"""The exit summary's account of driver time against wall time."""

from __future__ import annotations

from wmmd.summary import format_summary, time_note


def test_skipped_periods_explain_the_simulation_falling_behind() -> None:
    """The reported run: 30 s of wall time under load, 236 skipped 20 ms periods."""
    note = time_note(simulated=True, lockstep=False, skipped=236, period_s=0.02,
                     elapsed_s=30.34, wall_s=35.06)
    assert note == ("the loop skipped 236 periods it woke too late for (4.72 s); the "
                    "simulation advances one period per cycle, so it fell 4.72 s behind "
                    "the wall clock")


def test_a_duration_reached_while_moving_is_followed_by_the_stop() -> None:
    """The reported run again: --duration 30 came mid-task; the ramp to rest took 0.34 s."""
    note = time_note(simulated=True, lockstep=False, skipped=236, period_s=0.02,
                     elapsed_s=30.34, wall_s=35.06, duration_s=30.0)
    assert note.endswith("behind the wall clock; --duration 30 s ended the run while it "
                         "moved: the controlled stop to rest took 0.34 s more")
    in_hold = time_note(simulated=True, lockstep=False, skipped=0, period_s=0.02,
                        elapsed_s=30.019, wall_s=30.02, duration_s=30.0)
    assert "--duration" not in in_hold  # ended at the first cycle past it


def test_the_other_clocks() -> None:
    kept = time_note(simulated=True, lockstep=False, skipped=0, period_s=0.02,
                     elapsed_s=30.0, wall_s=30.02)
    assert "kept to the wall clock" in kept
    assert time_note(simulated=False, lockstep=False, skipped=9, period_s=0.01,
                     elapsed_s=30.0, wall_s=30.0).startswith("driver time is the drives'")
    assert time_note(simulated=True, lockstep=True, skipped=0, period_s=0.02,
                     elapsed_s=5.0, wall_s=1.2).startswith("lockstep")


def test_the_first_lines_give_both_times() -> None:
    s = {"state": "hold", "state_reason": "task done", "elapsed_s": 30.34, "wall_s": 35.06,
         "time_note": "why", "cycles": 1517, "overruns": 3, "missed_cycles": 236,
         "lateness_us": {"p50": 0, "p99": 1, "max": 2},
         "compute_us": {"p50": 0, "p99": 1, "max": 2}, "tracked_cycles": 0,
         "tracking_rms_rad": {}, "tracking_max_rad": {}, "laps": [], "roles": {},
         "rss_mb": {"end": 100.0, "after_first_minute": None}, "learning": {},
         "last_violation": None}
    lines = format_summary(s).splitlines()
    assert lines[1] == ("  ended       hold (task done) after 30.34 s of driver time, "
                        "35.06 s of wall time")
    assert lines[2] == "  time        why"
    s["time_note"] = time_note(simulated=True, lockstep=False, skipped=236, period_s=0.02,
                               elapsed_s=30.34, wall_s=35.06)
    lines = format_summary(s).splitlines()
    assert lines[2:4] == [  # wrapped under its heading
        "  time        the loop skipped 236 periods it woke too late for (4.72 s); the simulation",
        "              advances one period per cycle, so it fell 4.72 s behind the wall clock"]
