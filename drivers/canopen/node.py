"""One drive as the master sees it: start-up by SDO and the conversions of the cycle.

Start-up steps are methods that raise :class:`NodeError` naming the node, the joint and the
object. The cyclic part (packing RPDOs, decoding TPDOs) works on plain integers and runs in
the control thread; nothing here blocks except the SDO steps of start-up.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import canopen
from canopen.sdo.client import SdoClient
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from drivers.base import DriverError, JointCommand, JointSpec
from drivers.canopen import cia402, od
from drivers.canopen.emcy import EMCY_BASE
from drivers.canopen.network import SDO_RX_BASE
from drivers.canopen.options import JointBusOptions, SocketCanOptions
from drivers.canopen.pdo import (
    RPDO1_BASE,
    RPDO2_BASE,
    TPDO1_BASE,
    TPDO2_BASE,
    TPDO3_BASE,
    TPDO4_BASE,
    PdoCodec,
)
from drivers.canopen.profiles import (
    MODE_CSV,
    MODE_INTERPOLATED_POSITION,
    PROFILES,
    Profile,
    mode_list,
    parse_entry,
    supports,
)

logger = logging.getLogger(__name__)

T = TypeVar("T")
LATE_ANSWER = "instead"
"""In the canopen SDO client's error for an answer about another object than asked."""
SDO_DOWNLOAD_2_BYTES = 0x2B
"""SDO client command: initiate an expedited download of 2 bytes (CiA 301)."""


class NodeError(DriverError):
    """A step with one node failed; the message names node, joint and object."""

    def __init__(self, node_id: int, joint: str, message: str) -> None:
        self.node_id = node_id
        self.joint = joint
        self.reason = message
        """What failed, without the node's name."""
        super().__init__(f"node {node_id} ({joint}): {message}")


@dataclass(frozen=True, slots=True)
class Identity:
    """0x1018 of a node."""

    vendor: int
    product: int
    revision: int
    serial: int

    def __str__(self) -> str:
        return (f"vendor 0x{self.vendor:08X} product 0x{self.product:08X} "
                f"revision 0x{self.revision:08X} serial {self.serial}")


@dataclass(frozen=True, slots=True)
class StopOnLoss:
    """What a drive accepted of the objects that stop it on its own when the master is
    gone (each written non-zero and not refused by an SDO abort)."""

    heartbeat: bool
    """0x1016: the master's heartbeat consumed."""
    quick_stop: bool
    """0x6007 = 3: its reaction to a lost connection is a quick stop (else its own)."""
    sync_timeout: bool
    """LWA4 0x200E: a quick stop after missed SYNCs."""
    rpdo_deadline: bool
    """0x1400 sub5: a stop when RPDO1 stops coming."""

    @property
    def any(self) -> bool:
        """At least one mechanism stops the drive on its own."""
        return self.heartbeat or self.sync_timeout or self.rpdo_deadline

    def describe(self) -> str:
        """E.g. ``heartbeat consumer 0x1016 (reaction: quick stop, 0x6007 = 3), ...``."""
        reaction = "quick stop, 0x6007 = 3" if self.quick_stop else \
            "the drive's own, 0x6007 not offered"
        parts = {f"heartbeat consumer 0x1016 (reaction: {reaction})": self.heartbeat,
                 "SYNC timeout 0x200E": self.sync_timeout,
                 "RPDO deadline 0x1400 sub5": self.rpdo_deadline}
        accepted = [k for k, v in parts.items() if v]
        return ", ".join(accepted) or "none"


@dataclass(slots=True)
class Feedback:
    """The latest decoded TPDO values of a node, SI units."""

    statusword: int = 0
    position: float = math.nan
    velocity: float = math.nan
    effort: float = math.nan


class DriveNode:
    """The master's side of one drive: ``opts`` on the bus, ``joint`` in the driver."""

    def __init__(self, opts: JointBusOptions, joint: JointSpec, bus: SocketCanOptions) -> None:
        self.opts = opts
        self.joint = joint
        self.bus_opts = bus
        self.id = opts.node_id
        self.profile: Profile = PROFILES[opts.profile]
        if self.profile.drive_mode is not joint.mode:
            raise ValueError(f"joint {joint.name}: profile {opts.profile} drives "
                             f"{self.profile.drive_mode} but the joint is a {joint.mode} joint")
        self.rpdo = PdoCodec(tuple(parse_entry(e) for e in opts.rpdo) if opts.rpdo
                             else self.profile.rpdo)
        self.tpdo1 = PdoCodec(tuple(parse_entry(e) for e in opts.tpdo1) if opts.tpdo1
                              else self.profile.tpdo1)
        self.tpdo2 = PdoCodec(tuple(parse_entry(e) for e in opts.tpdo2) if opts.tpdo2
                              else self.profile.tpdo2)
        self._check_layout()
        self.rpdo_id = RPDO1_BASE + self.id
        self.tpdo1_id = TPDO1_BASE + self.id
        self.tpdo2_id = TPDO2_BASE + self.id
        self.emcy_id = EMCY_BASE + self.id
        self.remote: canopen.RemoteNode | None = None
        self.identity: Identity | None = None
        self.supported_modes = 0
        self.feedback = Feedback()
        self.position_shift = 0.0
        """rad added to 0x6064: where a drive counting from its boot rebooted, the position
        it had then (:meth:`continue_position`), so the joint's angle runs on."""
        self.state = cia402.State.NOT_READY_TO_SWITCH_ON
        # the raw RPDO values sent every cycle, layout order
        self._cw_pos = self.rpdo.position[(od.CONTROLWORD, 0)]
        self._sp_pos = self.rpdo.position[self.profile.setpoint]
        self._off_pos = (self.rpdo.position.get(self.profile.offset)
                         if self.profile.offset else None)
        self.rpdo_values = [0] * len(self.rpdo.entries)
        self.last_setpoint = 0.0  # SI, the primary interface's last value

    @property
    def name(self) -> str:
        """The joint's name."""
        return self.joint.name

    def error(self, message: str) -> NodeError:
        """A NodeError for this node."""
        return NodeError(self.id, self.name, message)

    def _check_layout(self) -> None:
        need = [(od.CONTROLWORD, 0), self.profile.setpoint]
        for key in need:
            if key not in self.rpdo.position:
                raise ValueError(f"joint {self.name}: RPDO layout lacks "
                                 f"{od.describe(*key)}")
        for key in ((od.STATUSWORD, 0), (od.POSITION_ACTUAL, 0)):
            if key not in self.tpdo1.position and key not in self.tpdo2.position:
                raise ValueError(f"joint {self.name}: TPDO layouts lack {od.describe(*key)}")

    # -- start-up (SDO) ----------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        """Create the canopen RemoteNode for this drive on ``network``."""
        self.remote = canopen.RemoteNode(self.id, od.build(self.opts.profile))
        network.add_node(self.remote)
        self.remote.sdo.RESPONSE_TIMEOUT = self.bus_opts.sdo_timeout
        self.remote.sdo.MAX_RETRIES = 2

    def _sdo(self) -> SdoClient:
        if self.remote is None:
            raise self.error("not attached to a network")
        sdo: SdoClient = self.remote.sdo
        return sdo

    def read(self, index: int, subindex: int = 0) -> int:
        """Upload an integer object by SDO (any size the drive sends, little-endian)."""
        sdo = self._sdo()
        try:
            data = self._exchange(lambda: sdo.upload(index, subindex))
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise self.error(f"reading {od.describe(index, subindex)} failed: {exc}") from exc
        signed = index in (od.MODES_DISPLAY, od.MODES_OF_OPERATION)
        return int.from_bytes(data, "little", signed=signed)

    def upload(self, index: int, subindex: int) -> bytes:
        """Upload an object's bytes by SDO as the drive sends them; the canopen library's
        ``SdoAbortedError`` (the drive refused) and ``SdoCommunicationError`` (no answer)
        are left to the caller."""
        sdo = self._sdo()
        return self._exchange(lambda: sdo.upload(index, subindex))

    def write(self, index: int, subindex: int, value: int) -> None:
        """Download an integer object by SDO, sized by the dictionary."""
        try:
            self._exchange(lambda: self._download(index, subindex, value))
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise self.error(f"writing {od.describe(index, subindex)} = {value} failed: "
                             f"{exc}") from exc

    def offer(self, index: int, subindex: int, value: int) -> bool:
        """Download an object the drive may lack: False (logged) when it refuses with an
        SDO abort, a NodeError when it does not answer."""
        try:
            self._exchange(lambda: self._download(index, subindex, value))
        except SdoAbortedError as exc:
            logger.info("node %d (%s): %s not offered (%s)", self.id, self.name,
                        od.describe(index, subindex), exc)
            return False
        except SdoCommunicationError as exc:
            raise self.error(f"writing {od.describe(index, subindex)} = {value} failed: "
                             f"{exc}") from exc
        return True

    def _exchange(self, request: Callable[[], T]) -> T:
        """One SDO exchange, asked once more when the answer was a late one to an earlier
        request (the client's retry got the first answer; the second, arriving after the
        next request went out, is taken for that one's). The canopen client has no
        exception type of its own for it: its message says ``instead``."""
        try:
            return request()
        except SdoCommunicationError as exc:
            if LATE_ANSWER not in str(exc):
                raise
            logger.warning("node %d (%s): %s; asking again", self.id, self.name, exc)
            return request()

    def _download(self, index: int, subindex: int, value: int) -> None:
        sdo = self._sdo()
        fmt = od.OPTIONAL_OBJECTS.get((index, subindex))
        if fmt is not None:
            sdo.download(index, subindex, struct.pack(fmt, value))
            return
        obj = sdo.od.get(index)
        if isinstance(obj, canopen.objectdictionary.ODRecord | canopen.objectdictionary.ODArray):
            obj = obj.get(subindex)
        if obj is None:
            raise self.error(f"object {od.describe(index, subindex)} not in its dictionary")
        sdo.download(index, subindex, obj.encode_raw(value))

    def wait_present(self, timeout: float) -> None:
        """Poll the device type (0x1000) until the node answers."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                device_type = self.read(od.DEVICE_TYPE)
                break
            except NodeError as exc:
                if time.monotonic() > deadline:
                    raise self.error(f"no SDO answer within {timeout:g} s "
                                     f"({exc.reason})") from exc
        if device_type & od.DEVICE_PROFILE_MASK != od.DEVICE_PROFILE_CIA402:
            raise self.error(f"{od.describe(od.DEVICE_TYPE)} = 0x{device_type:08X}: not a "
                             "CiA 402 drive")

    def read_identity(self) -> Identity:
        """0x1018 sub1…4."""
        self.identity = Identity(*(self.read(od.IDENTITY, s) for s in (1, 2, 3, 4)))
        logger.info("node %d (%s): %s", self.id, self.name, self.identity)
        return self.identity

    def check_modes(self) -> None:
        """Read 0x6502; refuse a profile whose mode the drive does not list."""
        self.supported_modes = self.read(od.SUPPORTED_MODES)
        mode = self.profile.op_mode
        if not supports(self.supported_modes, mode):
            raise self.error(
                f"profile {self.profile.name} needs mode {mode} but "
                f"{od.describe(od.SUPPORTED_MODES)} = 0x{self.supported_modes:08X} lists only "
                f"{mode_list(self.supported_modes) or 'none'}")

    def configure_pdos(self) -> None:
        """Map RPDO1, TPDO1, TPDO2 (SYNC-triggered, type 1); disable RPDO2, TPDO3, TPDO4."""
        remote = self.remote
        assert remote is not None
        net = remote.network
        try:
            for pdo_map, codec, cob in ((remote.rpdo[1], self.rpdo, self.rpdo_id),
                                        (remote.tpdo[1], self.tpdo1, self.tpdo1_id),
                                        (remote.tpdo[2], self.tpdo2, self.tpdo2_id)):
                pdo_map.clear()
                for index, sub, _bits, _signed in codec.entries:
                    pdo_map.add_variable(index, sub)
                pdo_map.cob_id = cob
                pdo_map.trans_type = 1
                pdo_map.enabled = True
                pdo_map.save()
                # the cycle decodes TPDOs itself: drop the library's own subscription
                if pdo_map in (remote.tpdo[1], remote.tpdo[2]):
                    net.unsubscribe(cob, pdo_map.on_message)
            # the others off: one SDO each (COB-ID with the invalid bit)
            for comm, cob in ((od.RPDO_COMM + 1, RPDO2_BASE + self.id),
                              (od.TPDO_COMM + 2, TPDO3_BASE + self.id),
                              (od.TPDO_COMM + 3, TPDO4_BASE + self.id)):
                self.write(comm, 1, od.PDO_COB_INVALID | od.PDO_COB_NO_RTR | cob)
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise self.error(f"PDO configuration (0x1400/0x1600, 0x1800/0x1A00) failed: "
                             f"{exc}") from exc

    def configure_drive(self, master_id: int) -> StopOnLoss:
        """Timing, heartbeat, stop on master loss, mode of operation and gains, by SDO;
        returns which stop-on-loss objects the drive accepted."""
        b = self.bus_opts
        period_ms = round(b.sync_period * 1000)
        self.write(od.COMMUNICATION_CYCLE, 0, round(b.sync_period * 1e6))
        self.write(od.INTERPOLATION_PERIOD, 1, period_ms)
        self.write(od.INTERPOLATION_PERIOD, 2, -3)  # 10^-3 s
        self.write(od.PRODUCER_HEARTBEAT, 0, round(b.heartbeat_producer_time * 1000))
        stops = self._configure_stop_on_loss(master_id)
        if not self.offer(od.QUICK_STOP_OPTION, 0, od.QUICK_STOP_THEN_DISABLED):
            logger.warning("node %d (%s): %s not writable: after a quick stop the drive "
                           "follows its own option (it may stay in Quick Stop Active, "
                           "powered, until a reset)", self.id, self.name,
                           od.describe(od.QUICK_STOP_OPTION))
        self.write(od.MODES_OF_OPERATION, 0, self.profile.op_mode)
        if self.opts.write_gains and self.opts.gains and self.profile.gains is not None:
            for sub, gain in enumerate(self.opts.gains[:2], start=1):
                self.write(self.profile.gains, sub, round(gain * 1000))
        return stops

    def _configure_stop_on_loss(self, master_id: int) -> StopOnLoss:
        """0x1016 master heartbeat consumer, 0x6007 quick stop on a lost connection,
        0x1400 sub5 RPDO deadline, LWA4 0x200E SYNC timeout: each where offered."""
        b = self.bus_opts
        consumer_ms = round(b.master_heartbeat_timeout * 1000)
        consumer = (master_id << 16) | consumer_ms if consumer_ms else 0
        heartbeat = self.offer(od.CONSUMER_HEARTBEAT, 1, consumer) and consumer_ms > 0
        quick_stop = self.offer(od.ABORT_CONNECTION_OPTION, 0, od.ABORT_QUICK_STOP)
        deadline_ms = round(b.rpdo_deadline * 1000)
        deadline = self.offer(od.RPDO_COMM, od.RPDO_EVENT_TIMER, deadline_ms) and \
            deadline_ms > 0
        sync_timeout = self.profile.lwa4 and \
            self.offer(od.SYNC_TIMEOUT_FACTOR, 0, b.sync_timeout_factor) and \
            b.sync_timeout_factor > 0
        return StopOnLoss(heartbeat, quick_stop, sync_timeout, deadline)

    def read_statusword(self) -> int:
        """0x6041 by SDO (start-up only)."""
        return self.read(od.STATUSWORD)

    def commutation_done(self) -> bool:
        """LWA4 0x2050 bit 0 (True for drives without the object)."""
        if not self.profile.lwa4:
            return True
        return bool(self.read(od.EXTENDED_STATUS) & od.EXT_COMMUTATION_DONE)

    # -- cycle ---------------------------------------------------------------------------
    def to_device(self, value: float, scale: float, offset: float = 0.0) -> int:
        """SI → device units with this joint's sign."""
        return round(self.opts.sign * scale * (value - offset))

    def from_device(self, raw: int, scale: float, offset: float = 0.0) -> float:
        """Device units → SI."""
        return self.opts.sign * raw / scale + offset

    def set_command(self, controlword: int, jc: JointCommand | None) -> None:
        """Fill the RPDO values: ``controlword`` plus ``jc``'s setpoint (None: hold)."""
        o = self.opts
        v = self.rpdo_values
        v[self._cw_pos] = controlword
        if jc is not None:
            offset = jc.effort_offset or 0.0
            if self.profile.op_mode == MODE_INTERPOLATED_POSITION:
                assert jc.position is not None
                self.last_setpoint = jc.position
                v[self._sp_pos] = self.to_device(jc.position, o.position_scale, o.zero_offset)
            elif self.profile.op_mode == MODE_CSV:
                assert jc.velocity is not None
                self.last_setpoint = jc.velocity
                v[self._sp_pos] = self.to_device(jc.velocity, o.velocity_scale)
            else:
                assert jc.effort is not None
                self.last_setpoint = jc.effort
                v[self._sp_pos] = self.to_device(jc.effort, o.torque_scale)
            if self._off_pos is not None:
                v[self._off_pos] = self.to_device(offset, o.torque_scale)

    def hold(self, controlword: int) -> None:
        """RPDO values that keep the joint still: position held at the measured value,
        velocity and torque zero."""
        o = self.opts
        v = self.rpdo_values
        v[self._cw_pos] = controlword
        if self.profile.op_mode == MODE_INTERPOLATED_POSITION:
            q = self.feedback.position
            if math.isfinite(q):
                self.last_setpoint = q
                v[self._sp_pos] = self.to_device(q, o.position_scale, o.zero_offset)
        else:
            self.last_setpoint = 0.0
            v[self._sp_pos] = 0
        if self._off_pos is not None:
            v[self._off_pos] = 0

    def set_controlword(self, controlword: int) -> None:
        """Change only the controlword of the next RPDOs."""
        self.rpdo_values[self._cw_pos] = controlword

    @property
    def controlword(self) -> int:
        """The controlword of the next RPDO."""
        return self.rpdo_values[self._cw_pos]

    def quick_stop_sdo(self) -> tuple[int, bytes]:
        """The one SDO request writing the quick-stop controlword to 0x6040 (COB-ID,
        payload): for a node that processes no RPDO (not NMT operational, CiA 301), sent
        without waiting for its answer."""
        return SDO_RX_BASE + self.id, struct.pack("<BHBH2x", SDO_DOWNLOAD_2_BYTES,
                                                  od.CONTROLWORD, 0, cia402.CW_QUICK_STOP)

    def rpdo_payload(self) -> bytes:
        """The RPDO of this cycle."""
        return self.rpdo.pack(self.rpdo_values)

    def continue_position(self, before: float) -> float:
        """After a reboot that restarted 0x6064 from 0: the position reads ``before`` (rad,
        the last one before it) from now on; returns the shift added (rad)."""
        if not math.isfinite(before) or not math.isfinite(self.feedback.position):
            return 0.0
        shift = before - self.feedback.position
        self.position_shift += shift
        self.feedback.position = before
        return shift

    def decode(self, codec: PdoCodec, data: bytes) -> bool:
        """Apply one TPDO's values to the feedback (ValueError if malformed); True when
        it carried the statusword."""
        values = codec.unpack(data)
        o = self.opts
        fb = self.feedback
        status = False
        for (index, _sub, _b, _s), raw in zip(codec.entries, values, strict=True):
            if index == od.STATUSWORD:
                fb.statusword = raw
                self.state = cia402.decode(raw)
                status = True
            elif index == od.POSITION_ACTUAL:
                fb.position = self.from_device(raw, o.position_scale, o.zero_offset) + \
                    self.position_shift
            elif index == od.VELOCITY_ACTUAL:
                fb.velocity = self.from_device(raw, o.velocity_scale)
            elif index == od.TORQUE_ACTUAL:
                fb.effort = self.from_device(raw, o.torque_scale)
        return status
