"""The emulated drive frame by frame against CiA 402 / CiA 301 and the issue-13 contract.

Expected statuswords, EMCY payloads and object types are written here from the standard's
tables (docs/emulator.md), not computed by the emulator's code. Timers run on an injected
clock: no test waits for real time.
"""

from __future__ import annotations

import io
import itertools
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import can
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.canopen.options import JointBusOptions
from drivers.mujoco_options import DriveGains
from sim.emulator import cli
from sim.emulator.clock import Clock, StampConverter
from sim.emulator.device import EmulatedDrive
from sim.emulator.ds402 import Command, State
from sim.emulator.emulator import Emulator, EmulatorOptions, bench_bus
from sim.emulator.plant import MujocoPlant
from sim.emulator.watchdog import DriveTimers
from tests.unit.test_canopen_backend import WAIT, bench_options, wait_for
from wmmd.signals import Wakeup

WHEEL = next(j for j in bench_bus().joints if j.node_id == 1)  # cia402_csv
ARM = next(j for j in bench_bus().joints if j.node_id == 3)  # schunk_lwa4p
MASTER = 127
EPS = 0.001
"""s either side of a deadline (the deadline itself is a float sum)."""
_channels = itertools.count()

# statuswords of CiA 402 (bits 0-3, 5, 6 of the state; bit 4 voltage enabled; bit 9 remote)
SW = {
    State.NOT_READY_TO_SWITCH_ON: 0x0200,
    State.SWITCH_ON_DISABLED: 0x0240,
    State.READY_TO_SWITCH_ON: 0x0231,
    State.SWITCHED_ON: 0x0233,
    State.OPERATION_ENABLED: 0x0237,
    State.QUICK_STOP_ACTIVE: 0x0217,
    State.FAULT_REACTION_ACTIVE: 0x021F,
    State.FAULT: 0x0208,
}
# EMCY payloads: error code (LE), error register 0x11 (generic + communication), 5 zeros
EMCY_HEARTBEAT = bytes.fromhex("3081110000000000")
EMCY_RPDO = bytes.fromhex("5082110000000000")
EMCY_SYNC = bytes.fromhex("0081110000000000")
# the power stage's supply cut: an LWA4 module's 0x3222 (CiA 402 DC link under-voltage No.2,
# SCHUNK "Low voltage"), register 0x05 (generic + voltage), SCHUNK error 0x88 / 0x74 (motor
# voltage low); a wheel drive's STO input 0x5441, register 0x01 (an assumption)
EMCY_LWA4_POWER_CUT = bytes.fromhex("2232058874000000")
EMCY_WHEEL_STO = bytes.fromhex("4154010000000000")
EMCY_RESET = bytes(8)


@dataclass
class FakeClock:
    """A monotonic clock and a wall clock ``offset`` s apart, both set by the test."""

    t: float = 1000.0
    offset: float = 1.7e9

    def clock(self) -> Clock:
        return Clock(monotonic=lambda: self.t, wall=lambda: self.t + self.offset)


@dataclass
class Sent:
    """Frames a drive sent, each with the statusword a TPDO built at that moment carries."""

    drive: EmulatedDrive
    frames: list[tuple[int, bytes, int]] = field(default_factory=list)

    def __call__(self, cob: int, data: bytes) -> None:
        self.frames.append((cob, bytes(data), self.drive.statusword))


def make(opts: JointBusOptions, fake: FakeClock) -> tuple[EmulatedDrive, Sent]:
    d = EmulatedDrive(opts, 0, clock=fake.clock(), period=0.02)
    sent = Sent(d)
    d.send = sent
    return d, sent


def write(d: EmulatedDrive, index: int, sub: int, fmt: str, value: int) -> None:
    """An SDO download as the master makes it (``fmt``: the object's type, struct code)."""
    d.local.set_data(index, sub, struct.pack(fmt, value), check_writable=True)


def enabled(opts: JointBusOptions, fake: FakeClock) -> tuple[EmulatedDrive, Sent]:
    """A drive NMT operational, walked to Operation Enabled by controlwords."""
    d, sent = make(opts, fake)
    d.local.nmt.send_command(0x01)
    for cw in (0x0006, 0x0007, 0x000F):
        d.apply_controlword(cw)
    assert d.statusword == SW[State.OPERATION_ENABLED]
    return d, sent


# -- the state machine ------------------------------------------------------------------
@pytest.mark.parametrize("state", list(State))
def test_statusword_of_each_state(state: State) -> None:
    d, _ = make(WHEEL, FakeClock())
    d.state = state
    assert d.statusword == SW[state]


TRANSITIONS = [
    # (transition, state before, controlword, state after)
    (2, State.SWITCH_ON_DISABLED, 0x0006, State.READY_TO_SWITCH_ON),
    (3, State.READY_TO_SWITCH_ON, 0x0007, State.SWITCHED_ON),
    ("3+4", State.READY_TO_SWITCH_ON, 0x000F, State.OPERATION_ENABLED),
    (4, State.SWITCHED_ON, 0x000F, State.OPERATION_ENABLED),
    (5, State.OPERATION_ENABLED, 0x0007, State.SWITCHED_ON),
    (6, State.SWITCHED_ON, 0x0006, State.READY_TO_SWITCH_ON),
    (7, State.READY_TO_SWITCH_ON, 0x0002, State.SWITCH_ON_DISABLED),
    (7, State.READY_TO_SWITCH_ON, 0x0000, State.SWITCH_ON_DISABLED),
    (8, State.OPERATION_ENABLED, 0x0006, State.READY_TO_SWITCH_ON),
    (9, State.OPERATION_ENABLED, 0x0000, State.SWITCH_ON_DISABLED),
    (9, State.OPERATION_ENABLED, 0x000D, State.SWITCH_ON_DISABLED),
    (10, State.SWITCHED_ON, 0x0000, State.SWITCH_ON_DISABLED),
    (10, State.SWITCHED_ON, 0x0002, State.SWITCH_ON_DISABLED),
    (11, State.OPERATION_ENABLED, 0x0002, State.QUICK_STOP_ACTIVE),
    (11, State.OPERATION_ENABLED, 0x000B, State.QUICK_STOP_ACTIVE),
    (12, State.QUICK_STOP_ACTIVE, 0x0000, State.SWITCH_ON_DISABLED),
    (15, State.FAULT, 0x0080, State.SWITCH_ON_DISABLED),
    ("none", State.SWITCH_ON_DISABLED, 0x000F, State.SWITCH_ON_DISABLED),
    ("none", State.SWITCH_ON_DISABLED, 0x0007, State.SWITCH_ON_DISABLED),
    ("none", State.SWITCH_ON_DISABLED, 0x0002, State.SWITCH_ON_DISABLED),
    ("none", State.FAULT, 0x000F, State.FAULT),
    ("none", State.FAULT_REACTION_ACTIVE, 0x0080, State.FAULT_REACTION_ACTIVE),
    ("none", State.OPERATION_ENABLED, 0x008F, State.OPERATION_ENABLED),
    ("none", State.QUICK_STOP_ACTIVE, 0x000F, State.QUICK_STOP_ACTIVE),  # 0x605A = 2
    ("none", State.QUICK_STOP_ACTIVE, 0x0006, State.QUICK_STOP_ACTIVE),
]


@pytest.mark.parametrize(("number", "before", "cw", "after"), TRANSITIONS)
def test_controlword_transitions(number: object, before: State, cw: int, after: State) -> None:
    d, _ = make(WHEEL, FakeClock())
    d.state = before
    d.apply_controlword(cw)
    assert d.state is after, f"transition {number}"
    assert d.statusword == SW[after]


def test_fault_reset_acts_on_the_rising_edge_of_bit_7_only() -> None:
    d, sent = make(WHEEL, FakeClock())
    d.state = State.FAULT
    d.controlword = 0x0080  # held since before the fault
    d.apply_controlword(0x0080)
    assert d.state is State.FAULT
    d.apply_controlword(0x0000)
    d.apply_controlword(0x0080)
    assert d.state is State.SWITCH_ON_DISABLED
    assert sent.frames == [(0x081, bytes(8), SW[State.FAULT])]  # EMCY "error reset" first


def test_controlword_by_rpdo_at_sync() -> None:
    """RPDO1 mapped as the master maps it (0x6040, 0x60FF): applied at the next SYNC."""
    d, _ = make(WHEEL, FakeClock())
    write(d, 0x1400, 1, "<I", 0x80000201)
    write(d, 0x1600, 0, "B", 0)
    write(d, 0x1600, 1, "<I", 0x60400010)
    write(d, 0x1600, 2, "<I", 0x60FF0020)
    write(d, 0x1600, 0, "B", 2)
    write(d, 0x1400, 1, "<I", 0x00000201)
    d.local.nmt.send_command(0x01)
    assert d.rpdo_cob_id() == 0x201
    d.on_rpdo(bytes.fromhex("0600" "e8030000"), 0.0)
    assert d.state is State.SWITCH_ON_DISABLED  # latched until the SYNC
    d.on_sync()
    assert d.state is State.READY_TO_SWITCH_ON and d.setpoint_raw == 1000


def test_mapping_an_object_that_is_not_mappable_is_refused() -> None:
    d, _ = make(ARM, FakeClock())
    with pytest.raises(SdoAbortedError) as err:
        write(d, 0x1600, 1, "<I", 0x605A0010)  # quick stop option code
    assert err.value.code == 0x06040041


def test_tpdo_carries_the_statusword_as_mapped() -> None:
    d, _ = enabled(ARM, FakeClock())
    write(d, 0x1A00, 0, "B", 0)
    write(d, 0x1A00, 1, "<I", 0x60410010)
    write(d, 0x1A00, 0, "B", 1)
    write(d, 0x1800, 1, "<I", 0x00000183)
    assert d.tpdo_frames() == [(0x183, bytes.fromhex("3702"))]


# -- quick stop option code 0x605A -----------------------------------------------------
def test_quick_stop_option_2_ramps_then_switch_on_disabled() -> None:
    fake = FakeClock()
    d, sent = enabled(ARM, fake)
    assert d.value(0x605A) == 2
    d.apply_controlword(0x0002)
    assert d.statusword == SW[State.QUICK_STOP_ACTIVE]
    fake.t += DriveTimers.QUICK_STOP_TIME / 2
    d.poll(fake.t)
    assert d.state is State.QUICK_STOP_ACTIVE
    fake.t += DriveTimers.QUICK_STOP_TIME
    d.poll(fake.t)
    assert d.statusword == SW[State.SWITCH_ON_DISABLED]
    assert sent.frames == []


def test_quick_stop_option_6_stays_and_may_return_to_operation_enabled() -> None:
    fake = FakeClock()
    d, _ = enabled(WHEEL, fake)
    write(d, 0x605A, 0, "<h", 6)
    d.apply_controlword(0x0002)
    fake.t += 10 * DriveTimers.QUICK_STOP_TIME
    d.poll(fake.t)
    assert d.state is State.QUICK_STOP_ACTIVE
    d.apply_controlword(0x000F)  # transition 16
    assert d.state is State.OPERATION_ENABLED


def test_quick_stop_option_0_disables_at_once() -> None:
    d, _ = enabled(WHEEL, FakeClock())
    write(d, 0x605A, 0, "<h", 0)
    d.apply_controlword(0x0002)
    assert d.state is State.SWITCH_ON_DISABLED


@pytest.mark.parametrize(("index", "value"), [(0x605A, 9), (0x605A, -1), (0x6007, 4)])
def test_option_codes_out_of_range_are_refused(index: int, value: int) -> None:
    d, _ = make(WHEEL, FakeClock())
    with pytest.raises(SdoAbortedError) as err:
        write(d, index, 0, "<h", value)
    assert err.value.code == 0x06090030


# -- the master-heartbeat consumer 0x1016 -------------------------------------------------
def supervised(opts: JointBusOptions, fake: FakeClock, abort: int | None = None
               ) -> tuple[EmulatedDrive, Sent]:
    """Enabled, consumer 0x1016 = master 127, 80 ms; one heartbeat at ``fake.t``."""
    d, sent = enabled(opts, fake)
    write(d, 0x1016, 1, "<I", (MASTER << 16) | 80)
    if abort is not None:
        write(d, 0x6007, 0, "<h", abort)
    d.on_master_heartbeat(fake.t, MASTER)
    return d, sent


@pytest.mark.parametrize(("abort", "after"), [
    (None, State.FAULT_REACTION_ACTIVE),  # factory default 1
    (0, State.OPERATION_ENABLED), (1, State.FAULT_REACTION_ACTIVE),
    (2, State.SWITCH_ON_DISABLED), (3, State.QUICK_STOP_ACTIVE)])
def test_wheel_heartbeat_timeout_sends_emcy_then_follows_0x6007(abort: int | None,
                                                               after: State) -> None:
    fake = FakeClock()
    d, sent = supervised(WHEEL, fake, abort)
    t0 = fake.t
    d.poll(t0 + 0.080 - EPS)
    assert d.state is State.OPERATION_ENABLED and sent.frames == []
    d.poll(t0 + 0.080 + EPS)
    assert sent.frames == [(0x081, EMCY_HEARTBEAT, SW[State.OPERATION_ENABLED])]
    assert d.statusword == SW[after]
    d.poll(t0 + 0.2)
    assert len(sent.frames) == 1  # once per loss


def test_fault_reaction_ends_in_fault() -> None:
    fake = FakeClock()
    d, _ = supervised(WHEEL, fake)
    fake.t += 0.1
    d.poll(fake.t)
    assert d.state is State.FAULT_REACTION_ACTIVE
    fake.t += DriveTimers.FAULT_REACTION_TIME + EPS
    d.poll(fake.t)
    assert d.statusword == SW[State.FAULT]
    assert d.local.get_data(0x603F, 0) == b"\x30\x81"  # error code: heartbeat error
    assert d.local.get_data(0x1001, 0) == b"\x11"  # error register: generic, communication


def test_lwa4_heartbeat_timeout_faults_and_has_no_0x6007() -> None:
    fake = FakeClock()
    with pytest.raises(SdoAbortedError) as err:
        write(make(ARM, fake)[0], 0x6007, 0, "<h", 3)
    assert err.value.code == 0x06020000
    d, sent = supervised(ARM, fake)
    d.poll(fake.t + 0.080 + EPS)
    assert sent.frames == [(0x083, EMCY_HEARTBEAT, SW[State.OPERATION_ENABLED])]
    assert d.state is State.FAULT_REACTION_ACTIVE


def test_only_the_heartbeat_of_the_node_in_0x1016_feeds_the_consumer() -> None:
    """0x1016 sub1 = node 126, 80 ms: the heartbeats of node 127 keep nothing alive."""
    fake = FakeClock()
    d, sent = enabled(WHEEL, fake)
    write(d, 0x1016, 1, "<I", (126 << 16) | 80)
    d.on_master_heartbeat(fake.t, 126)  # monitoring starts
    for k in range(1, 5):
        d.on_master_heartbeat(fake.t + 0.05 * k, MASTER)
    d.poll(fake.t + 0.2)
    assert [f[1] for f in sent.frames] == [EMCY_HEARTBEAT]


def test_heartbeat_monitoring_starts_at_the_first_heartbeat_after_the_write() -> None:
    fake = FakeClock()
    d, sent = enabled(WHEEL, fake)
    d.on_master_heartbeat(fake.t, MASTER)  # before 0x1016 is written: not supervised
    write(d, 0x1016, 1, "<I", (MASTER << 16) | 80)
    d.poll(fake.t + 10.0)
    assert d.state is State.OPERATION_ENABLED and sent.frames == []
    d.on_master_heartbeat(fake.t + 10.0, MASTER)
    d.poll(fake.t + 10.1)
    assert [f[1] for f in sent.frames] == [EMCY_HEARTBEAT]


# -- the RPDO deadline 0x1400 sub5 ----------------------------------------------------------
def test_wheel_rpdo_deadline_sends_emcy_then_quick_stops() -> None:
    fake = FakeClock()
    d, sent = enabled(WHEEL, fake)
    write(d, 0x1400, 5, "<H", 100)
    write(d, 0x6007, 0, "<h", 3)
    d.on_rpdo(bytes(6), fake.t)
    d.poll(fake.t + 0.100 - EPS)
    assert sent.frames == []
    d.poll(fake.t + 0.100 + EPS)
    assert sent.frames == [(0x081, EMCY_RPDO, SW[State.OPERATION_ENABLED])]
    assert d.statusword == SW[State.QUICK_STOP_ACTIVE]


def test_rpdo_deadline_runs_only_after_an_rpdo_while_operational() -> None:
    fake = FakeClock()
    d, sent = make(WHEEL, fake)
    write(d, 0x1400, 5, "<H", 100)
    d.on_rpdo(bytes(6), fake.t)  # pre-operational: no deadline
    d.local.nmt.send_command(0x01)
    for cw in (0x0006, 0x0007, 0x000F):
        d.apply_controlword(cw)
    d.poll(fake.t + 1.0)
    assert d.state is State.OPERATION_ENABLED and sent.frames == []


def test_rpdo_deadline_restarts_after_nmt_leaves_operational() -> None:
    """Pre-operational for a while, then started again: the deadline runs from the next
    RPDO1, not from the last one before (fault 1: the factory 0x6007)."""
    fake = FakeClock()
    d, sent = enabled(WHEEL, fake)
    write(d, 0x1400, 5, "<H", 100)
    d.on_rpdo(bytes(6), fake.t)
    d.local.nmt.send_command(0x80)
    d.poll(fake.t + 0.05)
    d.local.nmt.send_command(0x01)
    d.poll(fake.t + 5.0)
    assert d.state is State.OPERATION_ENABLED and sent.frames == []
    d.on_rpdo(bytes(6), fake.t + 5.0)
    d.poll(fake.t + 5.1 + EPS)
    assert sent.frames == [(0x081, EMCY_RPDO, SW[State.OPERATION_ENABLED])]
    assert d.state is State.FAULT_REACTION_ACTIVE
    assert d.local.get_data(0x603F, 0) == b"\x50\x82"  # error code: RPDO timeout


def test_lwa4_has_no_rpdo_deadline() -> None:
    d, _ = make(ARM, FakeClock())
    with pytest.raises(SdoAbortedError) as err:
        write(d, 0x1400, 5, "<H", 100)
    assert err.value.code == 0x06090011


# -- the SYNC timeout 0x200E ----------------------------------------------------------------
@pytest.mark.parametrize(("cycle_us", "limit"), [(20_000, 0.080), (0, 0.080), (10_000, 0.040)])
def test_lwa4_sync_timeout_sends_emcy_then_quick_stops(cycle_us: int, limit: float) -> None:
    """Factor 4 (as the master writes it) times 0x1006 (0: the emulator's 20 ms period)."""
    fake = FakeClock()
    d, sent = enabled(ARM, fake)
    write(d, 0x1006, 0, "<I", cycle_us)
    write(d, 0x200E, 0, "B", 4)
    d.on_sync_received(fake.t)
    d.poll(fake.t + limit - EPS)
    assert sent.frames == []
    d.poll(fake.t + limit + EPS)
    assert sent.frames == [(0x083, EMCY_SYNC, SW[State.OPERATION_ENABLED])]
    assert d.statusword == SW[State.QUICK_STOP_ACTIVE]


def test_wheel_drives_have_no_sync_timeout() -> None:
    fake = FakeClock()
    d, sent = enabled(WHEEL, fake)
    d.on_sync_received(fake.t)
    d.poll(fake.t + 10.0)
    assert d.state is State.OPERATION_ENABLED and sent.frames == []


# -- the clock ----------------------------------------------------------------------------
@pytest.mark.parametrize("step", [10.0, -10.0])
def test_a_wall_clock_step_changes_no_timer(step: float) -> None:
    """Frames every 20 ms, stamped on the wall clock; the wall clock steps mid-way."""
    fake = FakeClock()
    stamps = StampConverter(fake.clock())
    d, sent = supervised(ARM, fake)
    write(d, 0x200E, 0, "B", 4)
    converted = []
    for k in range(50):
        stamp = fake.t + fake.offset  # stamped on arrival
        if k == 25:
            fake.offset += step  # the step while this frame is in flight
        fake.t += 0.0005  # handled half a millisecond later
        t = stamps.convert(stamp)
        converted.append(t)
        d.on_sync_received(t)
        d.on_master_heartbeat(t, MASTER)
        d.poll(fake.t)
        assert t <= fake.t
        fake.t += 0.0195
    assert converted == sorted(converted)
    assert d.state is State.OPERATION_ENABLED and sent.frames == []


def test_frames_handled_late_count_from_their_arrival() -> None:
    """A stopped process (SIGSTOP) resumes 1 s later with four SYNCs waiting: each converts to
    the time it arrived, and a drive fed them does not time out."""
    fake = FakeClock()
    stamps = StampConverter(fake.clock())
    d, sent = supervised(ARM, fake)
    write(d, 0x200E, 0, "B", 4)
    arrived = [fake.t + 0.02 * k for k in range(1, 5)]
    fake.t += 1.0
    for a in arrived:
        t = stamps.convert(a + fake.offset)
        assert t == pytest.approx(a)
        d.on_sync_received(t)
        d.on_master_heartbeat(t, MASTER)
        d.poll(stamps.latest)  # the emulator's bus time while frames wait
    assert d.state is State.OPERATION_ENABLED and sent.frames == []


@pytest.mark.parametrize("step", [10.0, -10.0])
def test_frames_queued_across_a_wall_clock_step_keep_their_arrival_times(step: float) -> None:
    """The receiving thread 1 s behind the bus when the wall clock steps: the frames stamped
    before the step convert to their arrival (not all to the moment of conversion), and a
    drive fed them does not time out."""
    fake = FakeClock()
    stamps = StampConverter(fake.clock())
    d, sent = supervised(ARM, fake)
    write(d, 0x200E, 0, "B", 4)
    stamps.convert(fake.t + fake.offset)  # a frame before: today's offset known
    queued = [(fake.t + 0.02 * k, fake.t + 0.02 * k + fake.offset) for k in range(1, 51)]
    fake.t += 1.0
    fake.offset += step  # stepped while the 50 frames wait
    for arrived, stamp in queued:
        fake.t += 0.0005
        t = stamps.convert(stamp)
        assert t == pytest.approx(arrived)
        d.on_sync_received(t)
        d.on_master_heartbeat(t, MASTER)
        d.poll(stamps.latest)
    assert d.state is State.OPERATION_ENABLED and sent.frames == []


def test_a_stamp_never_converts_into_the_future() -> None:
    fake = FakeClock()
    stamps = StampConverter(fake.clock())
    assert stamps.convert(fake.t + fake.offset + 5.0) == fake.t


# -- injections ---------------------------------------------------------------------------
def test_local_inputs_disable_and_quick_stop() -> None:
    fake = FakeClock()
    d, sent = enabled(WHEEL, fake)
    d.local_command(Command.DISABLE_VOLTAGE, "test")
    assert d.statusword == SW[State.SWITCH_ON_DISABLED] and sent.frames == []
    d, sent = enabled(WHEEL, fake)
    d.local_command(Command.QUICK_STOP, "test")
    assert d.statusword == SW[State.QUICK_STOP_ACTIVE] and sent.frames == []


@pytest.mark.parametrize(("opts", "emcy"), [(ARM, EMCY_LWA4_POWER_CUT), (WHEEL, EMCY_WHEEL_STO)],
                         ids=["lwa4", "wheel"])
def test_a_power_cut_faults_until_a_fault_reset_after_its_release(
        opts: JointBusOptions, emcy: bytes) -> None:
    """The EMCY first (a TPDO built then shows Operation Enabled), then Fault Reaction
    Active and Fault; a fault reset while the supply is cut changes nothing; the release
    sends nothing; the next fault reset clears the fault (EMCY 0x0000 first). Position and
    0x2050 are kept (the logic supply stayed on)."""
    fake = FakeClock()
    d, sent = enabled(opts, fake)
    d.ext_status = 0x03  # commutation done, position verified
    d.update_actuals(0.5, 0.0, 0.0)
    position = d.position_raw
    d.cut_power()
    assert sent.frames == [(0x080 + d.id, emcy, SW[State.OPERATION_ENABLED])]
    assert d.state is State.FAULT_REACTION_ACTIVE
    fake.t += DriveTimers.FAULT_REACTION_TIME + EPS
    d.poll(fake.t)
    assert d.statusword == SW[State.FAULT]
    for cw in (0x0000, 0x0080, 0x0000, 0x0080):  # two fault reset edges while it is cut
        d.apply_controlword(cw)
    assert d.statusword == SW[State.FAULT] and len(sent.frames) == 1
    d.restore_power()
    assert d.statusword == SW[State.FAULT] and len(sent.frames) == 1
    d.apply_controlword(0x0000)
    d.apply_controlword(0x0080)
    assert d.statusword == SW[State.SWITCH_ON_DISABLED]
    assert sent.frames[1:] == [(0x080 + d.id, EMCY_RESET, SW[State.FAULT])]
    assert d.ext_status == 0x03 and d.position_raw == position


def test_a_power_cut_of_a_drive_already_in_fault_keeps_its_persistent_cause() -> None:
    d, sent = make(ARM, FakeClock())
    d.fall_into_fault(0xFF00, 0xDD, persistent=True)
    d.cut_power()
    d.restore_power()
    d.apply_controlword(0x0000)
    d.apply_controlword(0x0080)
    assert d.state is not State.SWITCH_ON_DISABLED  # the injected fault still persists
    assert [data for _, data, _ in sent.frames][-1] == EMCY_LWA4_POWER_CUT


class Injections:
    """Records what the CLI's line channel asks of the emulator."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int, dict[str, object]]] = []

    def inject_all(self, kind: str, nodes: list[int], **kw: object) -> None:
        self.calls.extend((kind, node, kw) for node in nodes)

    def status(self) -> str:
        return "syncs=7 5=fault"


def test_cli_lines_of_the_new_injections(monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(
        "disable 5\nquickstop 6\nreboot 7\nreboot 8 operational\nreboot 8 now\n"
        "fault 4,6\nstatus\nsto 1,2,3,4,5,6,7,8\nsto-release 3\nquit\n"))
    rec = Injections()
    cli._commands(rec, threading.Event(), Wakeup())  # type: ignore[arg-type]
    assert rec.calls == [("disable", 5, {}), ("quickstop", 6, {}), ("reboot", 7, {}),
                         ("reboot", 8, {"operational": True}), ("fault", 4, {}),
                         ("fault", 6, {}), *(("sto", n, {}) for n in range(1, 9)),
                         ("sto-release", 3, {})]
    out = capsys.readouterr().out.splitlines()
    assert out[:4] == ["ok disable 5", "ok quickstop 6", "ok reboot 7",
                       "ok reboot 8 operational"]
    assert out[4].startswith("error reboot 8 now")
    assert out[5:] == ["ok fault 4,6", "ok status syncs=7 5=fault", "ok sto 1,2,3,4,5,6,7,8",
                       "ok sto-release 3"]


# -- on the bus: reboot, injections, gains ----------------------------------------------
@pytest.fixture
def emulator() -> Iterator[tuple[Emulator, can.BusABC]]:
    options = bench_options(f"wmmd-drive-{next(_channels)}")
    emu = Emulator(EmulatorOptions(bus=options, plant="ideal"))
    emu.start(can.Bus(interface="virtual", channel=options.channel))
    tap = can.Bus(interface="virtual", channel=options.channel)
    try:
        yield emu, tap
    finally:
        tap.shutdown()
        emu.close()


def after_boot_up(tap: can.BusABC, node: int, n: int) -> list[bytes]:
    """The boot-up frame of ``node`` and the ``n`` heartbeats after it (up to WAIT s)."""
    out: list[bytes] = []

    def take() -> bool:
        m = tap.recv(0.05)
        if m is not None and m.arbitration_id == 0x700 + node and \
                (out or bytes(m.data) == b"\x00"):
            out.append(bytes(m.data))
        return len(out) > n

    assert wait_for(take), out
    return out


@pytest.mark.parametrize(("operational", "nmt", "beat"), [
    (False, "PRE-OPERATIONAL", b"\x7f"), (True, "OPERATIONAL", b"\x05")])
def test_reboot_boots_up_and_resets_the_dictionary(emulator: tuple[Emulator, can.BusABC],
                                                   operational: bool, nmt: str,
                                                   beat: bytes) -> None:
    emu, tap = emulator
    d = emu.drive(1)
    write(d, 0x1017, 0, "<H", 50)
    for index, sub, fmt, value in ((0x1016, 1, "<I", (MASTER << 16) | 80),
                                   (0x6007, 0, "<h", 3), (0x1400, 5, "<H", 100),
                                   (0x6060, 0, "b", 9), (0x60F9, 1, "<i", 1234),
                                   (0x1600, 0, "B", 0), (0x1600, 1, "<I", 0x60400010),
                                   (0x1600, 0, "B", 1)):
        write(d, index, sub, fmt, value)
    d.local.nmt.send_command(0x01)
    for cw in (0x0006, 0x0007, 0x000F):
        d.apply_controlword(cw)
    while tap.recv(0.0) is not None:
        pass
    emu.inject("reboot", 1, operational=operational)
    assert after_boot_up(tap, 1, 2) == [b"\x00", beat, beat]
    assert d.local.nmt.state == nmt and d.statusword == SW[State.SWITCH_ON_DISABLED]
    assert d.value(0x1017) == 50  # kept (stored)
    assert [d.value(*o) for o in ((0x1016, 1), (0x6007, 0), (0x1400, 5), (0x6060, 0),
                                  (0x1600, 0))] == [0, 1, 0, 0, 0]
    assert d.gains() == DriveGains(kv=6.0, ki=30.0)  # factory defaults of wheel_l


def test_after_a_reboot_a_wheel_drive_counts_from_zero_and_an_lwa4_module_does_not(
        emulator: tuple[Emulator, can.BusABC]) -> None:
    """A wheel drive's 0x6064 restarts at its boot (an incremental encoder, assumed); an
    LWA4 module's is pseudo-absolute, the same after it."""
    emu, _ = emulator
    wheel, module = emu.drive(1), emu.drive(3)
    for d in (wheel, module):
        d.update_actuals(0.5, 0.0, 0.0)
    raw = {d.id: d.position_raw for d in (wheel, module)}
    assert raw[1] != 0 and raw[3] != 0
    for d in (wheel, module):
        emu.inject("reboot", d.id)
        d.update_actuals(0.5, 0.0, 0.0)
    assert wheel.position_raw == 0 and module.position_raw == raw[3]
    wheel.update_actuals(0.6, 0.0, 0.0)  # it counts on from there
    assert wheel.position_raw == round(wheel.opts.sign * wheel.opts.position_scale * 0.1)


def test_inject_disable_and_quickstop_on_the_bus(emulator: tuple[Emulator, can.BusABC]
                                                 ) -> None:
    emu, _ = emulator
    for node, kind, after in ((3, "disable", State.SWITCH_ON_DISABLED),
                              (4, "quickstop", State.QUICK_STOP_ACTIVE)):
        d = emu.drive(node)
        d.local.nmt.send_command(0x01)
        for cw in (0x0006, 0x0007, 0x000F):
            d.apply_controlword(cw)
        emu.inject(kind, node)
        assert d.statusword == SW[after]
    # 0x605A = 2: the quick-stopped drive ends in Switch On Disabled by the watchdog thread
    assert wait_for(lambda: emu.drive(4).state is State.SWITCH_ON_DISABLED, WAIT)


def test_one_injection_into_several_nodes_and_the_status_line(
        emulator: tuple[Emulator, can.BusABC]) -> None:
    emu, _ = emulator
    emu.inject_all("fault", [4, 6], persistent=False)
    assert emu.drive(4).state in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    assert emu.drive(6).state in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    assert wait_for(lambda: emu.drive(6).state is State.FAULT, WAIT)
    words = dict(w.split("=") for w in emu.status().split())
    assert words["syncs"] == str(emu.sync_count)
    assert words["4"] == words["6"] == "fault" and words["3"] == "switch_on_disabled"


def test_sto_into_every_node_at_once_on_the_bus_and_its_release(
        emulator: tuple[Emulator, can.BusABC]) -> None:
    """``sto`` into all eight between the same two SYNCs: each sends its EMCY and ends in
    FAULT; ``clear`` does not release it, ``sto-release`` does (the FAULT stays latched)."""
    emu, tap = emulator
    while tap.recv(0.0) is not None:
        pass
    nodes = list(range(1, 9))
    emu.inject_all("sto", nodes)
    emcys: dict[int, bytes] = {}

    def take() -> bool:
        m = tap.recv(0.05)
        if m is not None and 0x081 <= m.arbitration_id <= 0x088:
            emcys[m.arbitration_id - 0x080] = bytes(m.data)
        return len(emcys) == len(nodes)

    assert wait_for(take), emcys
    assert {n: e[:2] for n, e in emcys.items()} == {
        n: (b"\x22\x32" if n >= 3 else b"\x41\x54") for n in nodes}
    assert wait_for(lambda: all(emu.drive(n).state is State.FAULT for n in nodes), WAIT)
    emu.inject("clear", 5)
    assert emu.drive(5).injected.power_off
    emu.inject_all("sto-release", nodes)
    assert not any(emu.drive(n).injected.power_off for n in nodes)
    assert all(emu.drive(n).state is State.FAULT for n in nodes)


def test_servo_gains_are_the_dictionary_values() -> None:
    """Factory defaults (0x60FB / 0x60F9 in thousandths), then what the master wrote."""
    emu = Emulator(EmulatorOptions(bus=bench_options(f"wmmd-gains-{next(_channels)}"),
                                   plant="mujoco"))
    try:
        plant = emu.plant
        assert isinstance(plant, MujocoPlant)
        assert plant.options.gains["arm_1"] == DriveGains(kp=2000.0, kd=60.0)
        assert plant.options.gains["wheel_r"] == DriveGains(kv=6.0, ki=30.0)
        write(emu.drive(3), 0x60FB, 1, "<i", 1_500_000)
        write(emu.drive(3), 0x60FB, 2, "<i", 45_000)
        emu._handle_sync(0.0)
        assert plant.options.gains["arm_1"] == DriveGains(kp=1500.0, kd=45.0)
        assert plant.driver.options.gains["arm_1"] == DriveGains(kp=1500.0, kd=45.0)
    finally:
        emu.close()


@pytest.mark.parametrize(("command", "mode_after"), [(0x81, 0), (0x82, 9)])
def test_nmt_reset_from_the_bus_boots_the_drive_up(emulator: tuple[Emulator, can.BusABC],
                                                   command: int, mode_after: int) -> None:
    """Reset node: the whole dictionary; reset communication: 0x1000...0x1FFF only."""
    emu, tap = emulator
    d = emu.drive(2)
    write(d, 0x1017, 0, "<H", 50)
    write(d, 0x1016, 1, "<I", (MASTER << 16) | 80)
    write(d, 0x6060, 0, "b", 9)
    while tap.recv(0.0) is not None:
        pass
    tap.send(can.Message(arbitration_id=0x000, data=bytes((command, 2)), is_extended_id=False))
    assert after_boot_up(tap, 2, 1) == [b"\x00", b"\x7f"]
    assert wait_for(lambda: d.local.nmt.state == "PRE-OPERATIONAL")
    assert (d.value(0x1017), d.value(0x1016, 1), d.value(0x6060)) == (50, 0, mode_after)


def test_heartbeat_loss_on_the_bus_emcy_before_any_tpdo_shows_the_stop(
        emulator: tuple[Emulator, can.BusABC]) -> None:
    """The tap plays the master: one heartbeat, then SYNCs only. No TPDO before the EMCY
    0x8130 shows anything but Operation Enabled; then the drive quick-stops (0x6007 = 3)."""
    emu, tap = emulator
    d = emu.drive(1)
    for index, sub, fmt, value in ((0x1A00, 0, "B", 0), (0x1A00, 1, "<I", 0x60410010),
                                   (0x1A00, 0, "B", 1), (0x1800, 1, "<I", 0x00000181),
                                   (0x1016, 1, "<I", (MASTER << 16) | 80),
                                   (0x6007, 0, "<h", 3)):
        write(d, index, sub, fmt, value)
    tap.send(can.Message(arbitration_id=0x000, data=b"\x01\x01", is_extended_id=False))
    assert wait_for(lambda: d.operational)
    for cw in (0x0006, 0x0007, 0x000F):
        d.apply_controlword(cw)
    tap.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))
    record: list[tuple[int, bytes]] = []

    def sync_and_take() -> bool:
        tap.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        while (m := tap.recv(0.05)) is not None:
            if m.arbitration_id in (0x081, 0x181):
                record.append((m.arbitration_id, bytes(m.data)))
            if m.arbitration_id == 0x181:
                break
        return (0x181, bytes.fromhex("1702")) in record

    assert wait_for(sync_and_take), record
    emcy = record.index((0x081, EMCY_HEARTBEAT))
    assert {data for _cob, data in record[:emcy]} <= {bytes.fromhex("3702")}
    assert record[-1] == (0x181, bytes.fromhex("1702"))


def test_a_drive_whose_gains_are_fixed_has_the_stated_ones_from_the_factory() -> None:
    """``write_gains: false`` describes a real drive whose loop the master cannot set: the
    emulated one has the gains the configuration states, not the emulator's table."""
    fixed = replace(ARM, write_gains=False, gains=(1500.0, 40.0))
    d, _ = make(fixed, FakeClock())
    assert d.gains() == DriveGains(kp=1500.0, kd=40.0)
    assert make(ARM, FakeClock())[0].gains() != d.gains()  # the table's for arm_1
