"""The daemon's timeline: reference time pauses over skipped periods, never jumps."""

from __future__ import annotations

import numpy as np
import pytest

from wmmd.plan.moves import Hold
from wmmd.timeline import Timeline

PERIOD = 0.02


def test_reference_time_follows_driver_time_through_jitter() -> None:
    line = Timeline(2, PERIOD)
    for t in (1.00, 1.02, 1.049, 1.069):  # a 29 ms gap is jitter (< 1.5 periods)
        line.tick(t)
    assert line.now == pytest.approx(1.069)


def test_skipped_periods_pause_the_reference() -> None:
    """A cycle 5 periods late advances the reference by one period, as the drives stood."""
    line = Timeline(2, PERIOD)
    line.tick(1.0)
    line.follow(Hold(np.zeros(2)))
    line.tick(1.02)
    line.tick(1.12)
    assert line.time == pytest.approx(0.04)
    line.tick(1.14)
    assert line.time == pytest.approx(0.06)


def test_an_activation_read_is_not_a_gap() -> None:
    line = Timeline(2, PERIOD)
    line.tick(1.0)
    line.tick(9.0, count_gap=False)  # idle between two activations: no pause
    assert line.now == pytest.approx(9.0)


def test_the_dead_man_fires_once_past_its_deadline_on_driver_time() -> None:
    line = Timeline(2, PERIOD)
    line.tick(2.0)
    line.follow(Hold(np.zeros(2)), teleop_s=0.5)
    assert line.teleop_until == pytest.approx(2.5)
    line.tick(2.5)
    assert not line.dead_man_expired()
    line.tick(2.52)
    assert line.dead_man_expired()
    assert line.teleop_until is None and not line.dead_man_expired()
