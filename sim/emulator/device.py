"""One emulated drive: object dictionary, NMT, CiA 402 state machine, PDOs, faults.

The canopen library's ``LocalNode`` serves SDO from the drive's dictionary and its NMT slave
keeps the NMT state and the heartbeat; this class adds what a drive does beyond that: live
objects (statusword, actual values, 0x2050), the controlword acting on the state machine,
the PDO mappings the master wrote (read back from the dictionary), quick stop, the sync
timeout, the master-heartbeat consumer, commutation and injected faults.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass

import canopen
from canopen.sdo.exceptions import SdoAbortedError

from drivers.base import DriveMode, JointCommand
from drivers.canopen import cia402, emcy, od
from drivers.canopen.cia402 import State
from drivers.canopen.options import JointBusOptions
from drivers.canopen.pdo import PdoCodec
from drivers.canopen.profiles import (
    OBJECT_TYPES,
    PROFILES,
    SUPPORTED_MODES_LWA4,
    SUPPORTED_MODES_WHEEL,
    PdoEntry,
)

logger = logging.getLogger(__name__)

VENDOR_ID = 0x00574D4D
"""Identity vendor of the emulator ("WMM"): not a real vendor's ID."""
EMCY_SYNC_TIMEOUT = 0x8100
EMCY_HEARTBEAT = 0x8130
EMCY_GENERIC = 0x1000
SCHUNK_ERROR = 0x88


@dataclass
class Injected:
    """The faults injected into one drive."""

    heartbeat_stopped: bool = False
    silent: bool = False
    fault_cause: bool = False  # a FAULT that a reset cannot clear until cleared


class EmulatedDrive:
    """A drive of ``opts.profile`` on node ``opts.node_id``; joint ``index`` of the plant."""

    QUICK_STOP_TIME = 0.1
    """s from quick stop to switch-on-disabled (the ramp of a real drive)."""
    COMMUTATION_CYCLES = 10
    """SYNC cycles enabled in mode 7 until the commutation search is done."""

    def __init__(self, opts: JointBusOptions, index: int, *, start_in_fault: bool = False,
                 commutated: bool = False, serial: int = 0) -> None:
        self.opts = opts
        self.index = index
        self.id = opts.node_id
        self.profile = PROFILES[opts.profile]
        self.local = canopen.LocalNode(self.id, od.build(opts.profile))
        self.state = State.FAULT if start_in_fault else State.SWITCH_ON_DISABLED
        self.controlword = 0
        self.mode = 0
        self.injected = Injected(fault_cause=False)
        self.ext_status = (od.EXT_COMMUTATION_DONE | od.EXT_POSITION_VERIFIED
                           if commutated or not self.profile.lwa4 else 0)
        self._commutation_cycles = 0
        self._quick_stop_since: float | None = None
        self.error_code = 0x5441 if start_in_fault else 0
        # live values in device units
        self.position_raw = 0
        self.velocity_raw = 0
        self.torque_raw = 0
        self.setpoint_raw = 0
        self.offset_raw = 0
        self.latched_q = 0.0  # SI: where the joint stopped when disabled
        self._rpdo: bytes | None = None
        self._rpdo_codec: PdoCodec | None = None
        self._tpdo_codecs: list[tuple[int, PdoCodec]] | None = None
        self.last_sync = 0.0
        """Receive time (wall clock, s) of the last SYNC; 0 before the first."""
        self.last_master_heartbeat = 0.0
        """Receive time (wall clock, s) of the master's last heartbeat; 0 before the first."""
        self.sync_timeout_factor = 6 if self.profile.lwa4 else 0
        self.master_timeout = 0.0
        self.rpdo_count = 0
        self.sync_count = 0
        self._lock = threading.Lock()
        supported = SUPPORTED_MODES_LWA4 if self.profile.lwa4 else SUPPORTED_MODES_WHEEL
        for (index_, sub), value in {
            (od.SUPPORTED_MODES, 0): supported,
            (od.IDENTITY, 1): VENDOR_ID,
            (od.IDENTITY, 2): 0x4C574134 if self.profile.lwa4 else 0x57484C31,  # LWA4 / WHL1
            (od.IDENTITY, 3): 0x00010000,
            (od.IDENTITY, 4): serial or 1000 + self.id,
        }.items():
            self._store(index_, sub, value)
        if not self.profile.lwa4:
            self._store(od.RATED_TORQUE, 0, 20_000)  # mN·m
        self.local.add_read_callback(self._on_read)  # type: ignore[no-untyped-call]
        self.local.add_write_callback(self._on_write)  # type: ignore[no-untyped-call]

    # -- dictionary ----------------------------------------------------------------------
    def _obj(self, index: int, sub: int) -> canopen.objectdictionary.ODVariable:
        obj = self.local.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        return obj

    def _store(self, index: int, sub: int, value: int) -> None:
        self.local.data_store.setdefault(index, {})[sub] = self._obj(index, sub).encode_raw(value)

    def value(self, index: int, sub: int = 0) -> int:
        """The dictionary's value of an integer object (stored or default)."""
        obj = self._obj(index, sub)
        raw = self.local.data_store.get(index, {}).get(sub)
        if raw is None:
            return int(obj.default or 0)
        v = obj.decode_raw(raw)
        assert isinstance(v, int)
        return v

    def _on_read(self, index: int, subindex: int, **_: object) -> int | None:
        live = {
            0x6041: self.statusword, 0x6064: self.position_raw, 0x606C: self.velocity_raw,
            0x606B: self.velocity_raw, 0x6077: self.torque_raw, 0x6061: self.mode,
            0x6040: self.controlword, 0x603F: self.error_code,
            0x1001: 0x81 if self.state is State.FAULT else 0,
        }
        if index == 0x2050 and self.profile.lwa4:
            return self.ext_status
        if index in live and subindex == 0:
            return live[index]
        return None

    def _on_write(self, index: int, subindex: int, data: bytes, **_: object) -> None:
        if self.injected.silent:
            raise SdoAbortedError(0x05040000)
        if index == 0x6040:
            self.apply_controlword(struct.unpack("<H", data)[0])
        elif index == 0x6060:
            self.mode = struct.unpack("<b", data)[0]
        elif 0x1400 <= index <= 0x1BFF:
            self._rpdo_codec = None
            self._tpdo_codecs = None
        elif index == od.SYNC_TIMEOUT_FACTOR:
            self.sync_timeout_factor = data[0]
        elif index == od.CONSUMER_HEARTBEAT and subindex == 1:
            self.master_timeout = (struct.unpack("<I", data)[0] & 0xFFFF) / 1000.0

    # -- state machine -------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        """0x6041 from the state and the drive's flags."""
        sw = cia402.STATUSWORD[self.state] | cia402.SW_REMOTE
        if self.state in (State.OPERATION_ENABLED, State.SWITCHED_ON,
                          State.READY_TO_SWITCH_ON, State.QUICK_STOP_ACTIVE):
            sw |= cia402.SW_VOLTAGE_ENABLED
        if self.state is State.OPERATION_ENABLED and self.controlword & 0x10:
            sw |= cia402.SW_IP_MODE_ACTIVE
        return sw

    @property
    def enabled(self) -> bool:
        """The power stage is on and the joint follows its setpoint (or quick-stops)."""
        return self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)

    def apply_controlword(self, cw: int) -> None:
        """A new controlword (from an RPDO at SYNC or by SDO)."""
        with self._lock:
            command = cia402.command_of(cw, self.controlword)
            self.controlword = cw
            before = self.state
            if command is cia402.Command.FAULT_RESET and self.injected.fault_cause:
                return  # the cause persists
            after = cia402.transition(before, command)
            if after is before:
                return
            self.state = after
            if after is State.QUICK_STOP_ACTIVE:
                self._quick_stop_since = time.monotonic()
            if before is State.FAULT:
                self.error_code = 0
                self.send_emcy(0x0000, 0)
            logger.debug("node %d: %s -> %s (cw 0x%04X)", self.id, before.value,
                         after.value, cw)

    def fall_into_fault(self, code: int = EMCY_GENERIC, schunk_code: int = 0,
                        persistent: bool = False) -> None:
        """FAULT with an EMCY (``persistent``: a reset fails until :meth:`clear`). The EMCY
        goes first, as a drive's error handler sends it on the event: a SYNC answered in
        between shows the old statusword, never a FAULT without its EMCY before it."""
        manufacturer = bytes((SCHUNK_ERROR, schunk_code)) if schunk_code else b""
        with self._lock:
            self.send_emcy(code, 0x81, manufacturer)
            self.state = State.FAULT
            self.error_code = code
            self.injected.fault_cause = persistent

    def send_emcy(self, code: int, register: int, manufacturer: bytes = b"") -> None:
        """Send an EMCY (not while silent)."""
        if self.injected.silent or not self.local.has_network():
            return
        self.local.network.send_message(0x80 + self.id, emcy.encode(code, register,
                                                                    manufacturer))

    # -- PDOs ------------------------------------------------------------------------------
    def _mapping(self, map_index: int) -> tuple[PdoEntry, ...]:
        count = self.value(map_index, 0)
        entries = []
        for sub in range(1, count + 1):
            word = self.value(map_index, sub)
            index, subindex, bits = word >> 16, (word >> 8) & 0xFF, word & 0xFF
            _size, signed = OBJECT_TYPES.get((index, subindex), (bits, False))
            entries.append((index, subindex, bits, signed))
        return tuple(entries)

    def rpdo_cob_id(self) -> int | None:
        """The COB-ID of RPDO1 if valid."""
        cob = self.value(od.RPDO_COMM, 1)
        return None if cob & 0x80000000 else cob & 0x7FF

    def rpdo_codec(self) -> PdoCodec | None:
        """RPDO1's layout as the master mapped it."""
        if self._rpdo_codec is None:
            entries = self._mapping(od.RPDO_MAP)
            self._rpdo_codec = PdoCodec(entries) if entries else None
        return self._rpdo_codec

    def tpdo_codecs(self) -> list[tuple[int, PdoCodec]]:
        """(COB-ID, layout) of every valid SYNC-triggered TPDO."""
        if self._tpdo_codecs is None:
            out = []
            for n in range(od.N_TPDO):
                cob = self.value(od.TPDO_COMM + n, 1)
                if cob & 0x80000000 or self.value(od.TPDO_COMM + n, 2) > 240:
                    continue
                entries = self._mapping(od.TPDO_MAP + n)
                if entries:
                    out.append((cob & 0x7FF, PdoCodec(entries)))
            self._tpdo_codecs = out
        return self._tpdo_codecs

    def on_rpdo(self, data: bytes) -> None:
        """Notifier thread: latch the RPDO for the next SYNC."""
        self._rpdo = bytes(data)
        self.rpdo_count += 1

    @property
    def operational(self) -> bool:
        """NMT operational (PDOs are processed)."""
        return self.local.nmt.state == "OPERATIONAL" and not self.injected.silent

    def tpdo_frames(self) -> list[tuple[int, bytes]]:
        """The TPDOs to send at this SYNC (the state as it is now)."""
        if not self.operational:
            return []
        live = {0x6041: self.statusword, 0x6064: self.position_raw, 0x606C: self.velocity_raw,
                0x606B: self.velocity_raw, 0x6077: self.torque_raw, 0x6078: self.torque_raw,
                0x6061: self.mode}
        return [(cob, codec.pack([live.get(i, 0) for i, _s, _b, _g in codec.entries]))
                for cob, codec in self.tpdo_codecs()]

    def on_sync(self, now: float) -> None:
        """Apply the RPDO latched since the last SYNC."""
        self.sync_count += 1
        if not self.operational:
            return
        data, self._rpdo = self._rpdo, None
        codec = self.rpdo_codec()
        if data is None or codec is None:
            return
        try:
            values = codec.unpack(data)
        except ValueError:
            logger.warning("node %d: RPDO of %d bytes does not fit its mapping", self.id,
                           len(data))
            return
        for (index, sub, _b, _s), v in zip(codec.entries, values, strict=True):
            if index == od.CONTROLWORD:
                self.apply_controlword(v)
            elif (index, sub) == self.profile.setpoint:
                self.setpoint_raw = v
            elif index == od.TORQUE_OFFSET:
                self.offset_raw = v

    def tick(self, now: float, period: float) -> None:
        """Per-SYNC housekeeping: quick-stop completion, commutation."""
        if self.state is State.QUICK_STOP_ACTIVE and self._quick_stop_since is not None \
                and now - self._quick_stop_since >= self.QUICK_STOP_TIME:
            self.state = State.SWITCH_ON_DISABLED
        if self.profile.lwa4 and not self.ext_status & od.EXT_COMMUTATION_DONE and \
                self.state is State.OPERATION_ENABLED and self.mode == 7:
            self._commutation_cycles += 1
            if self._commutation_cycles >= self.COMMUTATION_CYCLES:
                self.ext_status |= od.EXT_COMMUTATION_DONE | od.EXT_POSITION_VERIFIED
                logger.info("node %d: commutation search done", self.id)

    def watchdog(self, now: float, period: float) -> None:
        """Sync timeout (LWA4 0x200E) and master-heartbeat consumer (0x1016); ``now`` on
        the frames' clock (see :meth:`Emulator.bus_time`)."""
        if not self.operational or not self.enabled:
            return
        factor = self.sync_timeout_factor
        if factor and self.last_sync and now - self.last_sync > factor * period:
            logger.warning("node %d: no SYNC for %.0f ms: quick stop", self.id,
                           (now - self.last_sync) * 1e3)
            self.apply_controlword(cia402.CW_QUICK_STOP)
            self.send_emcy(EMCY_SYNC_TIMEOUT, 0x11, bytes((SCHUNK_ERROR, 0x00)))
        timeout = self.master_timeout
        if timeout and self.last_master_heartbeat and \
                now - self.last_master_heartbeat > timeout:
            logger.warning("node %d: master heartbeat lost: FAULT", self.id)
            self.fall_into_fault(EMCY_HEARTBEAT)

    def command(self) -> JointCommand | None:
        """The plant command of this SYNC (None: power stage off, joint held)."""
        o = self.opts
        if not self.enabled:
            return None
        offset = o.sign * self.offset_raw / o.torque_scale
        mode = self.profile.drive_mode
        if self.state is State.QUICK_STOP_ACTIVE:
            if mode is DriveMode.POSITION:
                return JointCommand(position=self.latched_q)
            return JointCommand(velocity=0.0) if mode is DriveMode.VELOCITY else \
                JointCommand(effort=0.0)
        if mode is DriveMode.POSITION:
            if not self.controlword & 0x10:  # ip mode not enabled: hold
                return JointCommand(position=self.latched_q)
            q = o.sign * self.setpoint_raw / o.position_scale + o.zero_offset
            return JointCommand(position=q, effort_offset=offset)
        if mode is DriveMode.VELOCITY:
            return JointCommand(velocity=o.sign * self.setpoint_raw / o.velocity_scale,
                                effort_offset=offset)
        return JointCommand(effort=o.sign * self.setpoint_raw / o.torque_scale)

    def update_actuals(self, q: float, v: float, tau: float) -> None:
        """New actual values from the plant (SI)."""
        o = self.opts
        self.position_raw = round(o.sign * o.position_scale * (q - o.zero_offset))
        self.velocity_raw = round(o.sign * o.velocity_scale * v)
        self.torque_raw = max(-32768, min(32767, round(o.sign * o.torque_scale * tau)))
        if self.state is not State.OPERATION_ENABLED:
            self.latched_q = q
