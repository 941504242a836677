"""The diagnostics channel against the in-process emulator on python-can's virtual bus:
every LWA4 module's board temperature read round-robin, one SDO request a cycle at most,
SYNC's period the same with it on as off, a module that does not answer counted and nothing
faulted, the thresholds' notices, and a bad configuration refused.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
import yaml

from drivers.base import LifecycleState, Notice
from drivers.canopen import make_driver
from drivers.canopen.options import DiagnosticsOptions
from sim.emulator.emulator import BENCH_CONFIG, bench_bus, default_joints
from tests.unit.test_canopen_backend import GEOMETRY, Bench, wait_for
from wmmd.config import ConfigError
from wmmd.options import load_config

LWA4 = (3, 4, 5, 6, 7, 8)
"""The bench's LWA4 modules (config/wmmd-vcan.yaml); nodes 1, 2 are the wheel drives."""
ARM_3 = 5
PERIOD = 0.02
FAST = DiagnosticsOptions(interval=0.1, answer_time=0.008, warning_temperature=60.0,
                          hold_temperature=70.0, hysteresis=3.0)
"""Every module due every 0.1 s (the production default: 5 s); an answer awaited 8 ms."""


class DiagBench(Bench):
    """The bench with the driver's diagnostics options ``diag`` and the modules refreshing
    their temperature every second (0x200D:2 = 1000, the device file's minimum); the
    nodes ``start_in_fault`` in FAULT at power-on."""

    def __init__(self, diag: DiagnosticsOptions, start_in_fault: tuple[int, ...] = ()) -> None:
        super().__init__(temperature_period_ms=1000, commutated=True,
                         start_in_fault=start_in_fault)
        self.options = dataclasses.replace(self.options, diagnostics=diag)
        self.driver = make_driver(self.options, default_joints(), GEOMETRY)

    def drives(self) -> dict[str, dict[str, Any]]:
        out = self.driver.diagnostics()["drives"]
        assert isinstance(out, dict)
        return out

    def log(self, seconds: float) -> list[can.Message]:
        """The tap's frames of the next ``seconds`` s (the ones before dropped)."""
        while self.frames.get_message(0.0) is not None:
            pass
        out: list[can.Message] = []
        wait_for(lambda: False, seconds)
        while (m := self.frames.get_message(0.0)) is not None:
            out.append(m)
        return out


@pytest.fixture
def bench() -> Iterator[DiagBench]:
    b = DiagBench(FAST)
    b.driver.configure()
    yield b
    b.close()


def requests_between_syncs(frames: list[can.Message]) -> list[int]:
    """SDO requests (0x601...0x67F) in each interval between two SYNCs (0x080)."""
    counts: list[int] = []
    for m in frames:
        if m.arbitration_id == 0x080:
            counts.append(0)
        elif counts and 0x601 <= m.arbitration_id <= 0x67F:
            counts[-1] += 1
    return counts[1:-1]  # whole intervals only


def test_every_module_is_read_within_a_bounded_number_of_cycles() -> None:
    b = DiagBench(dataclasses.replace(FAST, interval=5.0))  # once each, then in 5 s
    try:
        b.driver.configure()
        start = b.driver.counters.cycles
        assert wait_for(lambda: all(d["reads"] for d in b.drives().values()))
        took = b.driver.counters.cycles - start
        drives = b.drives()
        assert sorted(d["node"] for d in drives.values()) == list(LWA4)  # no wheel
        assert all(d["temperature"] == 25.0 for d in drives.values()), drives
        assert took <= 3 * len(LWA4), took  # one a cycle: 6 when every slack is enough
        assert b.driver.diag.requests == len(LWA4)
    finally:
        b.close()


def test_never_more_than_one_sdo_request_a_cycle(bench: DiagBench) -> None:
    frames = bench.log(1.0)  # ~50 cycles, a module due in every one
    counts = requests_between_syncs(frames)
    assert len(counts) > 30
    assert max(counts) == 1, counts
    assert sum(counts) >= len(counts) // 2  # the channel did read, nearly every cycle
    bench.driver.activate()
    counts = requests_between_syncs(bench.log(1.0))
    assert max(counts) == 1 and sum(counts) >= len(counts) // 2, counts


def late_syncs(frames: list[can.Message]) -> tuple[int, int, float]:
    """SYNC gaps: how many, how many longer than 1.5 periods, the longest (s)."""
    stamps = [m.timestamp for m in frames if m.arbitration_id == 0x080]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    return len(gaps), sum(g > 1.5 * PERIOD for g in gaps), max(gaps)


def test_the_sync_period_is_the_same_with_the_channel_on_as_off() -> None:
    seen = {}
    for enabled in (False, True):
        b = DiagBench(dataclasses.replace(FAST, enabled=enabled))
        try:
            b.driver.configure()
            seen[enabled] = late_syncs(b.log(2.0))
            if enabled:
                assert b.driver.diag.requests > 50
        finally:
            b.close()
    (n_off, late_off, _), (n_on, late_on, longest_on) = seen[False], seen[True]
    assert n_on >= 0.8 * n_off, seen  # as many SYNCs
    assert late_on <= late_off + 0.05 * n_on, seen  # late ones no more than a loaded machine's
    assert longest_on < 10 * PERIOD, seen


def test_a_module_that_does_not_answer_is_counted_and_faults_nothing(
        bench: DiagBench) -> None:
    drive = bench.emulator.drive(ARM_3)  # heartbeat and PDOs on, its SDO server deaf
    bench.emulator.network.unsubscribe(drive.local.sdo.rx_cobid, drive.local.sdo.on_request)
    assert wait_for(lambda: bench.drives()["arm_3"]["timeouts"] >= 3)
    reads = bench.drives()["arm_4"]["reads"]
    assert wait_for(lambda: bench.drives()["arm_4"]["reads"] > reads)
    assert bench.driver.state is LifecycleState.INACTIVE
    bench.driver.activate()
    bench.cycles(20)
    assert bench.driver.state is LifecycleState.ACTIVE
    assert bench.driver.notices() == []
    bench.emulator.network.subscribe(drive.local.sdo.rx_cobid, drive.local.sdo.on_request)
    reads = bench.drives()["arm_3"]["reads"]
    assert wait_for(lambda: bench.drives()["arm_3"]["reads"] > reads)


def notices_until(bench: DiagBench, done: int) -> list[Notice]:
    got: list[Notice] = []
    wait_for(lambda: len(got.__iadd__(bench.driver.notices())) >= done)
    return got


def test_a_hot_module_warns_then_holds_once_a_crossing(bench: DiagBench) -> None:
    bench.emulator.inject("heat", ARM_3, celsius=65.0)
    warning, = notices_until(bench, 1)
    assert (warning.joint, warning.hold) == ("arm_3", False)
    assert warning.message.startswith("node 5 (arm_3): board temperature 6")
    assert "warning level 60 °C" in warning.message
    bench.emulator.inject("heat", ARM_3, celsius=75.0)
    hold, = notices_until(bench, 1)
    assert (hold.joint, hold.hold) == ("arm_3", True)
    assert "HOLD level 70 °C" in hold.message
    reads = bench.drives()["arm_3"]["reads"]
    assert wait_for(lambda: bench.drives()["arm_3"]["reads"] >= reads + 10)
    assert bench.driver.notices() == []  # still hot: no second notice
    hot, = bench.driver.hold_reasons()  # what refuses a task's start meanwhile
    assert hot.startswith("node 5 (arm_3): board temperature 7")
    assert "HOLD level 70 °C (until below 67 °C)" in hot
    bench.emulator.inject("heat", ARM_3, celsius=66.0)  # below the hold level - hysteresis
    assert wait_for(lambda: bench.drives()["arm_3"]["temperature"] < 67)
    assert bench.driver.hold_reasons() == []
    bench.emulator.inject("heat", ARM_3, celsius=72.0)  # crossing again: a hold again
    again, = notices_until(bench, 1)
    assert again.hold
    assert bench.driver.state is LifecycleState.INACTIVE  # a notice is no fault


@pytest.mark.parametrize(("change", "message"), [
    ({"warning_temperature": 80.0}, "warning_temperature (80 °C) must be below "
                                    "hold_temperature (75 °C)"),
    ({"answer_time": 0.012}, "tpdo_deadline (8 ms) + answer_time (12 ms) + sync_margin (2 ms) "
                             "exceed the SYNC period (20 ms, the loop's)"),
])
def test_a_bad_configuration_is_refused(change: dict[str, Any], message: str) -> None:
    bus = bench_bus()
    with pytest.raises(ValueError) as err:
        make_driver(dataclasses.replace(bus, diagnostics=dataclasses.replace(
            DiagnosticsOptions(), **change)),
                    default_joints(), GEOMETRY)
    assert message in str(err.value)
    make_driver(dataclasses.replace(bus, diagnostics=DiagnosticsOptions(
        enabled=False, answer_time=0.012)), default_joints(), GEOMETRY)


@pytest.mark.parametrize(("diagnostics", "message"), [
    ({"interval": 0.0}, "socketcan.diagnostics.interval"),
    ({"hold_temperature": 60.0}, "warning_temperature (65 °C) must be below hold_temperature "
                                 "(60 °C)"),
    ({"enabled": "yes"}, "socketcan.diagnostics.enabled"),
])
def test_a_bad_file_is_refused_naming_the_key(tmp_path: Path, diagnostics: dict[str, object],
                                              message: str) -> None:
    path = tmp_path / "bad-diagnostics.yaml"
    path.write_text(yaml.safe_dump({"base": str(BENCH_CONFIG),
                                    "socketcan": {"diagnostics": diagnostics}}))
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert message in str(err.value)
