"""One emulated drive: object dictionary, NMT, CiA 402 state machine, process values.

The canopen library's ``LocalNode`` serves SDO from the drive's dictionary
(:mod:`sim.emulator.dictionary`) and its NMT slave keeps the NMT state and the heartbeat;
this class adds what a drive does beyond that: live objects (statusword, actual values,
0x2050, an LWA4 module's board temperature 0x200D from :mod:`sim.emulator.thermal` and its
error details 0x200B), the controlword acting on the state machine
(:mod:`sim.emulator.ds402`), the quick stop option 0x605A, faults with their EMCY first,
the reboot, and the plant's command and actual values. Its PDOs are :mod:`sim.emulator.pdo`,
its own timers (SYNC timeout, master-heartbeat consumer, RPDO deadline, end of a ramp)
:mod:`sim.emulator.watchdog`.
Threads: SDO callbacks, RPDO, SYNC reception and TPDOs in the notifier thread, :meth:`on_sync`
and the plant in the SYNC worker, :meth:`poll` in the watchdog thread, injections in the
caller's; state changes hold the drive's lock. Every time is monotonic (s,
:mod:`sim.emulator.clock`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import canopen
from canopen.sdo.exceptions import SdoAbortedError

from drivers.base import DriveMode, JointCommand
from drivers.canopen.options import JointBusOptions
from drivers.mujoco_options import DriveGains
from sim.emulator import dictionary as odx
from sim.emulator.clock import Clock
from sim.emulator.ds402 import (
    CW_OPERATION_MODE_SPECIFIC,
    QUICK_STOP_OPTIONS,
    TORQUE_ON,
    AbortConnection,
    Command,
    State,
    command_of,
    next_state,
    statusword,
)
from sim.emulator.frames import EMCY_BASE, PdoLayout, emcy_payload
from sim.emulator.objects import DriveObjects
from sim.emulator.pdo import Pdos, is_pdo_object
from sim.emulator.thermal import BoardTemperature
from sim.emulator.watchdog import DriveTimers

logger = logging.getLogger(__name__)

EMCY_RESET = 0x0000
EMCY_GENERIC = 0x1000
EMCY_BRAKE = 0x5441
"""The error of a drive that comes up in FAULT (brake / safety input); also a wheel drive's
STO input (an assumption: docs/can.md, "The E-stop chain")."""
EMCY_DC_LINK_UNDER_VOLTAGE_2 = 0x3222
"""CiA 402 "DC link under-voltage No.2", SCHUNK's "Low voltage" (FZI's EMCY_schunk.ini): an
LWA4 module whose motor supply is cut."""
REGISTER_GENERIC = 0x01
REGISTER_VOLTAGE = 0x04
REGISTER_MANUFACTURER = 0x80
REGISTER_FAULT = REGISTER_GENERIC | REGISTER_MANUFACTURER
SCHUNK_ERROR = 0x88
"""SCHUNK error class, manufacturer byte 0 of an LWA4 EMCY."""
SCHUNK_MOTOR_VOLTAGE_LOW = 0x74
"""SCHUNK error code (libPowerballArm's schunkErrors.h), manufacturer byte 1."""

ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022
"""SDO abort codes (CiA 301)."""

NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_START = 0x01
INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1


def _in_range(index: int, value: int) -> bool:
    """Whether an option code is one the drive offers (0x605A, 0x6007)."""
    if index == odx.QUICK_STOP_OPTION:
        return value in QUICK_STOP_OPTIONS
    if index == odx.ABORT_CONNECTION:
        return value in set(AbortConnection)
    if index == odx.PCB_TEMPERATURE:
        low, high = odx.TEMPERATURE_PERIOD_RANGE_MS
        return low <= value <= high
    return True


@dataclass(frozen=True, slots=True)
class ErrorDetails:
    """An LWA4 module's 0x200B after its last fault. What SCHUNK's firmware puts there is
    not public (docs/can.md); the emulator's: the error code (0x603F) as ``detail``, the
    reason as ``file``, the cause's :class:`~sim.emulator.dictionary.FaultLine` as
    ``line``."""

    detail: float = 0.0
    file: str = ""
    line: int = 0

    def value(self, sub: int) -> float | str | int | None:
        """The value of 0x200B sub ``sub`` (None: not a member)."""
        values: dict[int, float | str | int] = {
            odx.DETAIL: self.detail, odx.DETAIL_FILE: self.file, odx.DETAIL_LINE: self.line}
        return values.get(sub)


@dataclass
class Injected:
    """The faults injected into one drive."""

    heartbeat_stopped: bool = False
    silent: bool = False
    fault_cause: bool = False
    """A FAULT that a reset cannot clear until cleared."""
    power_off: bool = False
    """The power stage's supply is cut (an E-stop circuit, STO) until released: a fault
    reset cannot clear the FAULT meanwhile."""
    tpdo_skip: int = 0
    """SYNCs still to answer with no TPDO at all (-1: until cleared)."""
    tpdo_short: int = 0
    """SYNCs still to answer with a TPDO1 one byte short of its mapping (-1: until
    cleared)."""


class EmulatedDrive:
    """A drive of ``opts.profile`` on node ``opts.node_id``; joint ``index`` of the plant;
    ``period`` (s) is the SYNC period assumed while 0x1006 is 0; ``peak_torque`` (N·m) the
    torque that heats an LWA4 module's board most, ``temperature_period_ms`` its stored
    0x200D:2."""

    COMMUTATION_CYCLES = 10
    """SYNC cycles enabled in mode 7 until the commutation search is done."""

    def __init__(self, opts: JointBusOptions, index: int, *, start_in_fault: bool = False,
                 commutated: bool = False, period: float = 0.02,
                 clock: Clock | None = None, peak_torque: float = 0.0,
                 temperature_period_ms: int = odx.TEMPERATURE_PERIOD_MS) -> None:
        self.opts = opts
        self.index = index
        self.id = opts.node_id
        self.profile = odx.PROFILES[opts.profile]
        self.clock = clock or Clock()
        self.local = canopen.LocalNode(self.id, odx.build(
            opts.profile, self.id, () if opts.write_gains else opts.gains,
            temperature_period_ms))
        self.send: Callable[[int, bytes], None] | None = None
        """Sends a frame (COB-ID, data) on the bus; set by the emulator."""
        self.state = State.FAULT if start_in_fault else State.SWITCH_ON_DISABLED
        self.controlword = 0
        self.injected = Injected()
        self.error_code = EMCY_BRAKE if start_in_fault else EMCY_RESET
        self.error_register = REGISTER_FAULT if start_in_fault else 0
        self._ext_at_boot = (odx.EXT_COMMUTATION_DONE | odx.EXT_POSITION_VERIFIED
                             if commutated or not self.profile.lwa4 else 0)
        """0x2050 as the drive comes up (power-on, reboot): an LWA4 module searches its
        commutation again after each unless the emulator was told it has done it."""
        self.ext_status = self._ext_at_boot
        self._commutation_cycles = 0
        self.board = (BoardTemperature(peak_torque, self.clock.monotonic())
                      if self.profile.lwa4 else None)
        """An LWA4 module's board temperature (0x200D); None on a wheel drive."""
        self.error_details = ErrorDetails(float(EMCY_BRAKE), "in FAULT at power-on",
                                          odx.FaultLine.POWER_ON) if start_in_fault \
            else ErrorDetails()
        """0x200B: the details of the last fault (LWA4)."""
        # live values in device units
        self.position_raw = 0
        self.velocity_raw = 0
        self.torque_raw = 0
        self.torque = 0.0
        """N·m: the plant's joint torque, as last given to :meth:`update_actuals`."""
        self.setpoint_raw = 0
        self.offset_raw = 0
        self.latched_q = 0.0
        """rad: where the joint stopped when its drive left Operation Enabled."""
        self.q = 0.0
        """rad: the plant's joint position, as last given to :meth:`update_actuals`."""
        self.position_origin = opts.zero_offset
        """rad: the plant position 0x6064 counts from (moved to the joint's position at a
        reboot where the profile counts from its boot)."""
        self.objects = DriveObjects(self.local, self.profile)
        self.pdos = Pdos(self.local, self.objects.value)
        self.timers = DriveTimers(self, period)
        self._lock = threading.RLock()
        self.local.add_read_callback(self._on_read)  # type: ignore[no-untyped-call]
        self.local.add_write_callback(self._on_write)  # type: ignore[no-untyped-call]

    # -- dictionary ----------------------------------------------------------------------
    def offers(self, index: int, sub: int = 0) -> bool:
        """Whether the dictionary has the object."""
        return self.objects.offers(index, sub)

    def value(self, index: int, sub: int = 0) -> int:
        """The dictionary's value of an integer object (written or factory default)."""
        return self.objects.value(index, sub)

    def _on_read(self, index: int, subindex: int, **_: object) -> float | str | int | None:
        live = {**self.process_values(), odx.CONTROLWORD: self.controlword,
                odx.ERROR_CODE: self.error_code, odx.ERROR_REGISTER: self.register}
        if index == odx.EXTENDED_STATUS and self.profile.lwa4:
            return self.ext_status
        if index == odx.PCB_TEMPERATURE and subindex == odx.TEMPERATURE_ACTUAL and \
                self.board is not None:
            return self.board.published
        if index == odx.ERROR_DETAILS and self.profile.lwa4:
            return self.error_details.value(subindex)
        if index in live and subindex == 0:
            return live[index]
        return None

    def _on_write(self, index: int, subindex: int, data: bytes, **_: object) -> None:
        if self.injected.silent:
            raise SdoAbortedError(ABORT_DEVICE_STATE)
        value = self.objects.variable(index, subindex).decode_raw(data)
        assert isinstance(value, int)
        if index == odx.CONTROLWORD:
            self.apply_controlword(value)
        elif not _in_range(index, value):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif is_pdo_object(index):
            self.pdos.on_write(index, subindex, value)
            if index == odx.RPDO_COMM and subindex == odx.COMM_EVENT_TIMER:
                self.timers.rpdo_seen = None
        elif index == odx.CONSUMER_HEARTBEAT:
            self.timers.master_seen = None  # monitoring starts at the next heartbeat

    @property
    def mode(self) -> int:
        """0x6060 modes of operation (0x6061 displays it)."""
        return self.value(odx.MODES_OF_OPERATION)

    @property
    def quick_stop_option(self) -> int:
        """0x605A."""
        return self.value(odx.QUICK_STOP_OPTION)

    @property
    def register(self) -> int:
        """0x1001: the error register while in a fault state, else 0."""
        faulted = self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE)
        return self.error_register if faulted else 0

    def gains(self) -> DriveGains | None:
        """The loop gains in the dictionary, SI (None: the drive has no gains record)."""
        return self.objects.gains()

    # -- state machine -------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        """0x6041 from the state (bit 12 in Operation Enabled with controlword bit 4)."""
        return statusword(self.state, mode_specific=self.state is State.OPERATION_ENABLED
                          and bool(self.controlword & CW_OPERATION_MODE_SPECIFIC))

    @property
    def enabled(self) -> bool:
        """The drive function is on: the joint follows its setpoint or stops under control."""
        return self.state in TORQUE_ON

    def enter(self, after: State, why: str, line: int = 0) -> None:
        """Change state (lock held); the quick stop or fault reaction starts its ramp, the
        latter filling 0x200B (``line``: its cause's :class:`~sim.emulator.dictionary.
        FaultLine`)."""
        before, self.state = self.state, after
        if after in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self.timers.stop_since = self.clock.monotonic()
        if after is State.FAULT_REACTION_ACTIVE:  # error_code is the fault's
            self.error_details = ErrorDetails(float(self.error_code), why, line)
        logger.debug("node %d: %s -> %s (%s)", self.id, before, after, why)
        if after is State.QUICK_STOP_ACTIVE and \
                QUICK_STOP_OPTIONS[self.quick_stop_option].ramp is None:
            self.enter(State.SWITCH_ON_DISABLED, "0x605A 0: drive function disabled")

    def apply_controlword(self, cw: int) -> None:
        """A new controlword (from an RPDO at SYNC or by SDO)."""
        with self._lock:
            command = command_of(cw, self.controlword)
            self.controlword = cw
            before = self.state
            if command is Command.FAULT_RESET and (self.injected.fault_cause
                                                   or self.injected.power_off):
                return  # the cause persists
            after = next_state(before, command, self.quick_stop_option)
            if after is before:
                return
            if before is State.FAULT:
                self.error_code = EMCY_RESET
                self.error_register = 0
                self.send_emcy(EMCY_RESET, 0)
            self.enter(after, f"controlword 0x{cw:04X}")

    def local_command(self, command: Command, why: str) -> None:
        """A command from the drive itself (an input, a reaction), through the same table."""
        with self._lock:
            after = next_state(self.state, command, self.quick_stop_option)
            if after is not self.state:
                self.enter(after, why)

    def fall_into_fault(self, code: int = EMCY_GENERIC, schunk_code: int = 0,
                        persistent: bool = False, register: int = REGISTER_FAULT,
                        line: int = odx.FaultLine.INJECTED) -> None:
        """Fault Reaction Active, then Fault (``persistent``: a reset fails until
        :meth:`clear`; ``line``: 0x200B:3). The EMCY goes first, as a drive's error handler
        sends it on the event: a SYNC answered in between shows the old statusword."""
        manufacturer = bytes((SCHUNK_ERROR, schunk_code)) if schunk_code else b""
        with self._lock:
            self.send_emcy(code, register, manufacturer)
            self.error_code = code
            self.error_register = register
            self.injected.fault_cause = persistent
            if self.state is not State.FAULT:
                self.enter(State.FAULT_REACTION_ACTIVE, f"error 0x{code:04X}", line)

    def cut_power(self) -> None:
        """The power stage's supply cut while the logic supply stays on (an E-stop circuit,
        STO): the drive's EMCY, then Fault Reaction Active and Fault, latched until a fault
        reset after :meth:`restore_power`. An LWA4 module reports 0x3222 with SCHUNK error
        0x74 (motor voltage low), a wheel drive 0x5441 (its STO input; an assumption).
        Position, 0x2050 and NMT state are kept (docs/can.md, "The E-stop chain")."""
        with self._lock:
            self.injected.power_off = True
            if self.profile.lwa4:
                self.fall_into_fault(EMCY_DC_LINK_UNDER_VOLTAGE_2, SCHUNK_MOTOR_VOLTAGE_LOW,
                                     persistent=self.injected.fault_cause,
                                     register=REGISTER_GENERIC | REGISTER_VOLTAGE,
                                     line=odx.FaultLine.POWER_CUT)
            else:
                self.fall_into_fault(EMCY_BRAKE, persistent=self.injected.fault_cause,
                                     register=REGISTER_GENERIC)

    def heat(self, celsius: float) -> None:
        """The board at ``celsius`` °C now (an LWA4 module): 0x200D:1 shows it at the
        module's next refresh (0x200D:2), then it cools with the model's time constant."""
        with self._lock:
            assert self.board is not None
            self.board.heat(celsius)

    def restore_power(self) -> None:
        """The power stage's supply is back (the E-stop released): no frame; the FAULT stays
        until the master's fault reset."""
        with self._lock:
            self.injected.power_off = False

    def send_emcy(self, code: int, register: int, manufacturer: bytes = b"") -> None:
        """Send an EMCY (not while silent)."""
        if self.injected.silent or self.send is None:
            return
        self.send(EMCY_BASE + self.id, emcy_payload(code, register, manufacturer))

    # -- PDOs ------------------------------------------------------------------------------
    def rpdo_cob_id(self) -> int | None:
        """The COB-ID of RPDO1 if valid."""
        return self.pdos.rpdo_cob_id()

    def on_rpdo(self, data: bytes, t: float) -> None:
        """Notifier thread: latch the RPDO (received at ``t``) for the next SYNC."""
        self.pdos.latch(data)
        if self.operational:
            self.timers.rpdo_seen = t

    def on_sync_received(self, t: float) -> None:
        """Notifier thread: a SYNC received at ``t`` (the sync timeout watches reception)."""
        self.timers.on_sync_received(t)

    def on_master_heartbeat(self, t: float, node_id: int) -> None:
        """Notifier thread: a heartbeat of ``node_id`` (the master's) received at ``t``."""
        self.timers.on_master_heartbeat(t, node_id)

    @property
    def operational(self) -> bool:
        """NMT operational (PDOs are processed)."""
        return self.local.nmt.state == "OPERATIONAL" and not self.injected.silent

    def process_values(self) -> dict[int, int]:
        """The live objects a TPDO may carry (index -> value in device units)."""
        return {odx.STATUSWORD: self.statusword, odx.POSITION_ACTUAL: self.position_raw,
                odx.VELOCITY_ACTUAL: self.velocity_raw, odx.VELOCITY_DEMAND: self.velocity_raw,
                odx.TORQUE_ACTUAL: self.torque_raw, odx.CURRENT_ACTUAL: self.torque_raw,
                odx.MODES_DISPLAY: self.mode}

    def tpdo_frames(self) -> list[tuple[int, bytes]]:
        """The TPDOs to send at this SYNC (the state as it is now)."""
        if not self.operational:
            return []
        inj = self.injected
        if inj.tpdo_skip:
            inj.tpdo_skip -= inj.tpdo_skip > 0
            return []
        frames = self.pdos.tpdo_frames(self.process_values())
        if inj.tpdo_short and frames:
            inj.tpdo_short -= inj.tpdo_short > 0
            cob, payload = frames[0]
            frames[0] = (cob, payload[:-1])
        return frames

    def on_sync(self) -> None:
        """Worker thread: apply the RPDO latched since the last SYNC, then commutation."""
        if not self.operational:
            return
        rpdo = self.pdos.take()
        if rpdo is not None:
            self._apply_rpdo(*rpdo)
        self._commutate()

    def _apply_rpdo(self, layout: PdoLayout, data: bytes) -> None:
        values = layout.unpack(data)
        if values is None:
            logger.warning("node %d: RPDO of %d bytes does not fit its mapping", self.id,
                           len(data))
            return
        for obj, v in zip(layout.objects, values, strict=True):
            if obj == (odx.CONTROLWORD, 0):
                self.apply_controlword(v)
            elif obj == self.profile.setpoint:
                self.setpoint_raw = v
            elif obj == self.profile.offset:
                self.offset_raw = v

    def _commutate(self) -> None:
        if self.profile.lwa4 and not self.ext_status & odx.EXT_COMMUTATION_DONE and \
                self.state is State.OPERATION_ENABLED and \
                self.mode == odx.MODE_INTERPOLATED_POSITION:
            self._commutation_cycles += 1
            if self._commutation_cycles >= self.COMMUTATION_CYCLES:
                self.ext_status |= odx.EXT_COMMUTATION_DONE | odx.EXT_POSITION_VERIFIED
                logger.info("node %d: commutation search done", self.id)

    # -- the drive's own timers -----------------------------------------------------------
    def poll(self, now: float) -> None:
        """Watchdog thread, every few ms: :meth:`DriveTimers.poll` at ``now`` (monotonic, on
        the frames' time, see :meth:`Emulator.bus_time`) under the drive's lock."""
        with self._lock:
            self.timers.poll(now)
            if self.board is not None:
                self.board.advance(now, self.torque, self.value(
                    odx.PCB_TEMPERATURE, odx.TEMPERATURE_PERIOD) * 1e-3)

    # -- reboot ----------------------------------------------------------------------------
    def reboot(self, operational: bool = False, application: bool = True) -> None:
        """Boot-up frame, then the dictionary at its stored defaults (0x1017 kept), Switch
        On Disabled, NMT pre-operational (or operational: a drive that starts itself); a
        drive that counts its position from its boot counts from where the joint is.
        ``application`` False (NMT reset communication): only the communication objects
        (0x1000...0x1FFF) are reset; the drive's state and its other objects stay."""
        nmt = self.local.nmt
        with self._lock:
            nmt.stop_heartbeat()  # type: ignore[no-untyped-call]
            store = self.local.data_store
            kept = {i: v for i, v in store.items() if i == odx.PRODUCER_HEARTBEAT
                    or not (application or odx.COMMUNICATION_AREA.start <= i
                            < odx.COMMUNICATION_AREA.stop)}
            store.clear()
            store.update(kept)
            if application:
                self._reset_application()
                if self.board is not None:
                    self.board.reboot(self.clock.monotonic())
                if self.profile.position_from_boot:
                    self.position_origin = self.q
            self.pdos.reset()
            self.timers.reset()
            nmt.send_command(NMT_RESET_NODE)  # INITIALISING: the boot-up frame
            nmt.send_command(NMT_START if operational else NMT_ENTER_PRE_OPERATIONAL)
            if not (self.injected.heartbeat_stopped or self.injected.silent):
                nmt.start_heartbeat(self.value(odx.PRODUCER_HEARTBEAT))
        logger.info("node %d rebooted (NMT %s)", self.id, nmt.state)

    def _reset_application(self) -> None:
        self.state = State.SWITCH_ON_DISABLED
        self.ext_status = self._ext_at_boot
        self._commutation_cycles = 0
        self.controlword = 0
        self.error_code = EMCY_RESET
        self.error_register = 0
        self.error_details = ErrorDetails()
        self.setpoint_raw = self.offset_raw = 0

    # -- plant -----------------------------------------------------------------------------
    def command(self) -> JointCommand | None:
        """The plant command of this SYNC (None: drive function off, joint held)."""
        o = self.opts
        if not self.enabled:
            return None
        mode = self.profile.drive_mode
        position = mode is DriveMode.POSITION
        if self.state is not State.OPERATION_ENABLED or (  # stopping: standstill
                position and not self.controlword & CW_OPERATION_MODE_SPECIFIC):  # ip mode off
            return JointCommand.for_mode(mode, self.latched_q if position else 0.0)
        scale = {DriveMode.POSITION: o.position_scale,
                 DriveMode.VELOCITY: o.velocity_scale}.get(mode, o.torque_scale)
        value = o.sign * self.setpoint_raw / scale + (o.zero_offset if position else 0.0)
        offset = None if mode is DriveMode.EFFORT else o.sign * self.offset_raw / o.torque_scale
        return JointCommand.for_mode(mode, value, offset)

    def update_actuals(self, q: float, v: float, tau: float) -> None:
        """New actual values from the plant (SI)."""
        o = self.opts
        self.q = q
        self.torque = tau
        self.position_raw = round(o.sign * o.position_scale * (q - self.position_origin))
        self.velocity_raw = round(o.sign * o.velocity_scale * v)
        self.torque_raw = max(INT16_MIN, min(INT16_MAX, round(o.sign * o.torque_scale * tau)))
        if self.state is not State.OPERATION_ENABLED:
            self.latched_q = q
