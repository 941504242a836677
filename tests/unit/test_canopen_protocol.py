"""Protocol logic of the CANopen backend: CiA 402 state machine, EMCY, PDO codec, profiles,
object dictionaries (the heartbeat consumer and supervision: test_canopen_supervise.py)."""

from __future__ import annotations

import struct

import pytest

from drivers.canopen import cia402, emcy, od
from drivers.canopen.cia402 import State
from drivers.canopen.od import QUICK_STOP_THEN_DISABLED
from drivers.canopen.pdo import PdoCodec, TpdoCollector
from drivers.canopen.profiles import (
    PROFILES,
    SUPPORTED_MODES_LWA4,
    SUPPORTED_MODES_WHEEL,
    mode_list,
    parse_entry,
    supports,
)
from sim.emulator import ds402


@pytest.mark.parametrize("state", list(State))
def test_statusword_round_trip(state: State) -> None:
    sw = cia402.STATUSWORD[state]
    assert cia402.decode(sw) is state
    assert cia402.decode(sw | cia402.SW_REMOTE | cia402.SW_TARGET_REACHED) is state


@pytest.mark.parametrize("target", [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
                                    State.SWITCHED_ON, State.OPERATION_ENABLED])
@pytest.mark.parametrize("start", [State.FAULT, State.SWITCH_ON_DISABLED,
                                   State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                                   State.READY_TO_SWITCH_ON])
def test_walk_reaches_every_target(start: State, target: State) -> None:
    """The master's walk against the emulator's state machine, written apart from it from
    the standard's tables (a mistake shared by the two would pass the vcan tests)."""
    state, previous = ds402.State[start.name], 0
    for _ in range(8):
        if state.name == target.name:
            break
        cw = cia402.step_towards(State[state.name], target, cia402.CW_ENABLE_IP_MODE)
        if cw & cia402.CW_FAULT_RESET and previous & cia402.CW_FAULT_RESET:
            cw = cia402.CW_DISABLE_VOLTAGE  # as the bus cycle does: a new rising edge
        state = ds402.next_state(state, ds402.command_of(cw, previous), QUICK_STOP_THEN_DISABLED)
        previous = cw
    assert state.name == target.name


def test_every_statusword_the_emulator_sends_decodes_to_its_state() -> None:
    for state in ds402.State:
        for mode_specific in (False, True):
            assert cia402.decode(ds402.statusword(state, mode_specific=mode_specific)).name \
                == state.name


def test_emcy_decodes_schunk_class_and_code() -> None:
    e = emcy.decode(5, emcy.encode(0xFF00, 0x81, bytes((0x88, 0xDD))))
    assert (e.node_id, e.code, e.register, e.schunk_class, e.schunk_code) == \
        (5, 0xFF00, 0x81, 0x88, 0xDD)
    assert e.is_fault
    assert "node 5" in e.describe() and "commutation" in e.describe()
    warning = emcy.decode(5, emcy.encode(0xFF00, 0x80, bytes((0x89, 0xDF))))
    assert not warning.is_fault and "I²t" in warning.describe()
    assert not emcy.decode(3, emcy.encode(0, 0)).is_fault
    with pytest.raises(ValueError, match="node 4"):
        emcy.decode(4, b"\x00\x10")


def test_another_vendors_manufacturer_bytes_are_never_a_schunk_class() -> None:
    """A wheel drive's EMCY whose first manufacturer byte happens to be 0x89 is an error,
    not a SCHUNK warning that would only be logged."""
    e = emcy.decode(1, emcy.encode(0x2310, 0x03, bytes((0x89, 0x01))), schunk=False)
    assert e.is_fault and e.schunk_class == 0 and "SCHUNK" not in e.describe()


def test_pdo_codec_packs_clamps_and_rejects_wrong_lengths() -> None:
    codec = PdoCodec(PROFILES["schunk_lwa4p"].rpdo)
    data = codec.pack([0x1F, -123456, 40000])
    assert data == struct.pack("<HiH", 0x1F, -123456, 0)[:4 + 2] + struct.pack("<h", 32767)
    assert codec.unpack(data) == (0x1F, -123456, 32767)
    with pytest.raises(ValueError, match="3 bytes"):
        codec.unpack(b"\x00\x01\x02")
    with pytest.raises(ValueError, match="exceeds 8"):
        PdoCodec([parse_entry("6064:00")] * 3)


def test_parse_entry_names_the_object() -> None:
    assert parse_entry("60C1:01") == (0x60C1, 1, 32, True)
    with pytest.raises(ValueError, match="0x1017"):
        parse_entry("1017:00")


def test_supported_modes() -> None:
    assert supports(SUPPORTED_MODES_LWA4, 7) and not supports(SUPPORTED_MODES_LWA4, 9)
    assert supports(SUPPORTED_MODES_WHEEL, 9) and supports(SUPPORTED_MODES_WHEEL, 10)
    assert mode_list(SUPPORTED_MODES_LWA4).startswith("1 (profile position), 2")


def test_dictionaries_hold_the_profile_objects() -> None:
    lwa4, wheel = od.build("schunk_lwa4p"), od.build("cia402_csv")
    assert od.INTERPOLATION_DATA in lwa4 and od.TARGET_VELOCITY not in lwa4
    assert od.TARGET_TORQUE not in lwa4 and od.SYNC_TIMEOUT_FACTOR in lwa4
    assert od.TARGET_VELOCITY in wheel and od.TARGET_TORQUE in wheel
    assert od.describe(0x60C1, 1) == "0x60C1 sub1 (interpolation data 1)"


def test_tpdo_collector_completes_a_cycle() -> None:
    c = TpdoCollector([0x183, 0x283])
    n = c.begin()
    c.on_frame(0x183, bytearray(b"\x01"), 0.0)
    assert not c.wait(0.0) and c.missing() == {0x283}
    c.on_frame(0x283, bytearray(b"\x02"), 0.0)
    assert c.wait(0.0)
    rec = c.get(0x183)
    assert rec is not None and rec.cycle == n and rec.data == b"\x01"
