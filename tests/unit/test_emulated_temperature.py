"""An emulated LWA4 module's board temperature (0x200D) and error details (0x200B), on an
injected clock: the types and access of SCHUNK's device file, the first-order heating by the
square of the torque, the refresh only every 0x200D:2 ms, the ``heat`` injection.
"""

from __future__ import annotations

import struct
from typing import Any

import pytest
from canopen.sdo.exceptions import SdoAbortedError

from sim.emulator import thermal
from sim.emulator.device import EmulatedDrive
from tests.unit.test_emulated_drive import ARM, WHEEL, FakeClock, enabled, make, write

PEAK = 100.0
"""N·m: the peak torque of the module under test."""


def temperature(d: EmulatedDrive) -> float:
    """0x200D:1 as an SDO upload returns it (REAL32, little-endian)."""
    value: float = struct.unpack("<f", d.local.get_data(0x200D, 1, check_readable=True))[0]
    return value


def module(fake: FakeClock, period_ms: int = 20_000) -> EmulatedDrive:
    d = EmulatedDrive(ARM, 0, clock=fake.clock(), period=0.02, peak_torque=PEAK,
                      temperature_period_ms=period_ms)
    d.send = lambda cob, data: None
    return d


def test_the_objects_as_schunks_device_file_gives_them() -> None:
    fake = FakeClock()
    d = module(fake)
    actual, period = d.objects.variable(0x200D, 1), d.objects.variable(0x200D, 2)
    assert (actual.data_type, actual.access_type) == (0x0008, "ro")  # REAL32
    assert (period.data_type, period.access_type) == (0x0007, "rw")  # UNSIGNED32
    assert actual.pdo_mappable and not period.pdo_mappable
    assert d.local.get_data(0x200D, 2) == struct.pack("<I", 20_000)
    assert [d.objects.variable(0x200B, s).data_type for s in (1, 2, 3)] == [
        0x0008, 0x0009, 0x0006]  # REAL32, VISIBLE_STRING, UNSIGNED16
    assert temperature(d) == thermal.AMBIENT
    with pytest.raises(SdoAbortedError) as err:  # read-only
        d.local.set_data(0x200D, 1, struct.pack("<f", 30.0), check_writable=True)
    assert err.value.code == 0x06010002
    for refused in (999, 3_600_001):  # the device file's limits
        with pytest.raises(SdoAbortedError) as err:
            write(d, 0x200D, 2, "<I", refused)
        assert err.value.code == 0x06090030
    write(d, 0x200D, 2, "<I", 1000)
    assert d.value(0x200D, 2) == 1000


def test_a_wheel_drive_has_neither() -> None:
    d, _ = make(WHEEL, FakeClock())
    assert not d.offers(0x200D, 1) and not d.offers(0x200B, 1)


def test_sustained_torque_heats_first_order_and_is_published_every_period() -> None:
    fake = FakeClock()
    d = module(fake)
    d.update_actuals(0.0, 0.0, PEAK)  # sustained peak torque
    fake.t += 19.0
    d.poll(fake.t)
    assert temperature(d) == thermal.AMBIENT  # not refreshed yet: 20 s
    fake.t += 1.0
    d.poll(fake.t)
    rise = thermal.RISE_AT_PEAK * (1 - 2.718281828 ** (-20.0 / thermal.TIME_CONSTANT))
    assert temperature(d) == pytest.approx(thermal.AMBIENT + rise, abs=1e-3)
    for _ in range(5 * 60):  # five time constants, polled every 5 s
        fake.t += 5.0
        d.poll(fake.t)
    assert temperature(d) == pytest.approx(thermal.AMBIENT + thermal.RISE_AT_PEAK, abs=0.5)
    d.update_actuals(0.0, 0.0, PEAK / 2)  # half the torque: a quarter of the rise
    for _ in range(5 * 60):
        fake.t += 5.0
        d.poll(fake.t)
    assert temperature(d) == pytest.approx(thermal.AMBIENT + thermal.RISE_AT_PEAK / 4,
                                           abs=0.5)


def test_heat_shows_at_the_next_refresh_then_cools_with_the_time_constant() -> None:
    fake = FakeClock()
    d = module(fake, period_ms=1000)
    d.heat(80.0)
    d.poll(fake.t + 0.5)
    assert temperature(d) == thermal.AMBIENT
    fake.t += 1.0
    d.poll(fake.t)
    assert temperature(d) == pytest.approx(80.0, abs=0.2)  # 1 s of a 300 s cooling
    fake.t += thermal.TIME_CONSTANT
    d.poll(fake.t)
    assert temperature(d) == pytest.approx(thermal.AMBIENT + 55.0 / 2.718281828, abs=0.1)


def test_a_fault_fills_the_error_details_and_a_reset_keeps_them() -> None:
    fake = FakeClock()
    d, _ = enabled(ARM, fake)
    assert struct.unpack("<f", d.local.get_data(0x200B, 1))[0] == 0.0
    d.fall_into_fault(0x4310, 0x80)
    assert struct.unpack("<f", d.local.get_data(0x200B, 1))[0] == float(0x4310)
    assert d.local.get_data(0x200B, 2) == b"error 0x4310"
    assert d.local.get_data(0x200B, 3) == struct.pack("<H", 100)  # FaultLine.INJECTED
    fake.t += 0.05
    d.poll(fake.t)  # the fault reaction's end: Fault
    for cw in (0x0000, 0x0080):  # the fault reset's rising edge
        d.apply_controlword(cw)
    assert d.state.name == "SWITCH_ON_DISABLED"
    assert d.local.get_data(0x200B, 2) == b"error 0x4310"  # the last fault's, still


def lose_the_masters_heartbeat(d: EmulatedDrive, fake: FakeClock) -> None:
    write(d, 0x1016, 1, "<I", (0x7F << 16) | 80)
    d.timers.master_seen = fake.t  # its last heartbeat, then none for 100 ms
    fake.t += 0.1
    d.poll(fake.t)


@pytest.mark.parametrize(("cause", "code", "line"), [
    (lambda d, fake: d.fall_into_fault(0x4310), 0x4310, 100),
    (lambda d, fake: d.cut_power(), 0x3222, 110),
    (lose_the_masters_heartbeat, 0x8130, 200),
], ids=["fault", "sto", "master-heartbeat"])
def test_each_cause_of_a_fault_has_its_own_line(cause: Any, code: int, line: int) -> None:
    """0x200B:1 the fault's error code, :3 the emulator's number for the cause
    (``FaultLine``, docs/emulator.md): what the master's report of a fault is tested by."""
    fake = FakeClock()
    d, _ = enabled(ARM, fake)
    cause(d, fake)
    assert d.state.name == "FAULT_REACTION_ACTIVE"
    assert struct.unpack("<f", d.local.get_data(0x200B, 1))[0] == float(code)
    assert struct.unpack("<H", d.local.get_data(0x200B, 3))[0] == line
