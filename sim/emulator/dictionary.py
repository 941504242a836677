"""The emulated drives' object dictionaries, per profile, from CiA 301 / CiA 402 and the
public LWA4 facts (docs/emulator.md), independently of the master's ``drivers.canopen.od``.

Three profiles: ``schunk_lwa4p`` (an LWA4 module: interpolated position, manufacturer objects
0x200B error details, 0x200D board temperature, 0x200E and 0x2050, position loop gains 0x60FB;
no 0x6007, no RPDO deadline), ``cia402_csv``
and ``cia402_cst`` (wheel drives: cyclic synchronous velocity or torque, 0x6007, RPDO1
deadline 0x1400 sub5; velocity loop gains 0x60F9 on csv). Dictionaries are built with the
canopen library's ObjectDictionary API; their defaults are the drives' factory values.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

from canopen import objectdictionary as cod
from canopen.objectdictionary import datatypes as dt

from drivers.base import DriveMode

logger = logging.getLogger(__name__)

# CiA 301 communication objects
COMMUNICATION_AREA = range(0x1000, 0x2000)
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
COMMUNICATION_CYCLE = 0x1006
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
N_RPDO = 2
N_TPDO = 4
MAPPED_OBJECTS = 8
"""Mapping entries per PDO (sub1...8)."""
COMM_COB_ID = 1
COMM_TRANSMISSION_TYPE = 2
COMM_INHIBIT_TIME = 3
COMM_EVENT_TIMER = 5
"""RPDO communication sub5: the deadline (ms, 0 off); TPDO: the event timer."""
# LWA4 manufacturer objects (names, types and access as SCHUNK's device file Schunk_0_63.dcf)
ERROR_DETAILS = 0x200B
DETAIL, DETAIL_FILE, DETAIL_LINE = 1, 2, 3
"""0x200B subindices: detail REAL32, file VISIBLE_STRING, line UNSIGNED16 (all ro)."""


class FaultLine(enum.IntEnum):
    """What an emulated module puts in 0x200B:3 ``line`` for each cause of a fault. The
    firmware's own (the source line of the check that failed) is not public: these fixed
    numbers stand in for it, one per reaction of the emulator, so that a test predicts them."""

    INJECTED = 100
    """``fault N``"""
    POWER_CUT = 110
    """``sto N``: the power stage's supply cut"""
    MASTER_HEARTBEAT = 200
    """the master's heartbeat lost (0x1016)"""
    POWER_ON = 300
    """in FAULT at power-on (``--start-in-fault N``)"""
PCB_TEMPERATURE = 0x200D
TEMPERATURE_ACTUAL, TEMPERATURE_PERIOD = 1, 2
"""0x200D subindices: actual_pcb_temperature REAL32 ro (°C assumed), and
pcb_temperature_update_period_ms UNSIGNED32 rw."""
TEMPERATURE_PERIOD_MS = 20_000
TEMPERATURE_PERIOD_RANGE_MS = (1_000, 3_600_000)
"""The factory value and the limits of 0x200D:2 (the device file's)."""
SYNC_TIMEOUT_FACTOR = 0x200E
EXTENDED_STATUS = 0x2050
EXT_COMMUTATION_DONE = 0x01
EXT_POSITION_VERIFIED = 0x02
# CiA 402 drive objects
ABORT_CONNECTION = 0x6007
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_DEMAND = 0x606B
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
CURRENT_ACTUAL = 0x6078
TARGET_POSITION = 0x607A
VELOCITY_OFFSET = 0x60B1
TORQUE_OFFSET = 0x60B2
INTERPOLATION_DATA = 0x60C1
INTERPOLATION_PERIOD = 0x60C2
VELOCITY_GAINS = 0x60F9
POSITION_GAINS = 0x60FB
TARGET_VELOCITY = 0x60FF
SUPPORTED_MODES = 0x6502
GAIN_FIRST, GAIN_SECOND = 1, 2
"""Subindices of a gains record: kp, kd (0x60FB) or kv, ki (0x60F9)."""

SYNC_COB_ID = 0x080
INVALID = 0x80000000
"""COB-ID bit 31: the PDO does not exist (is off)."""
RPDO_BASE = 0x200
TPDO_BASE = 0x180
PDO_STEP = 0x100
"""COB-IDs of PDO n (0-based): base + n * step + node ID."""
SYNCHRONOUS = 1
EVENT_DRIVEN = 254
SYNCHRONOUS_TPDOS = 3
"""TPDO1...3 are SYNC-triggered by default, TPDO4 event-driven."""

DEVICE_TYPE_SERVO = 0x00020192
"""Device profile 402, servo drive."""
VENDOR_ID = 0x00574D4D
"""Identity vendor of the emulator ("WMM"): not a real vendor's ID."""
REVISION = 0x00010000
SERIAL_BASE = 1000
"""Factory serial number = this + node ID."""
RATED_TORQUE_MNM = 20_000
"""mN·m: 0x6076 of the emulated wheel drives."""
DEFAULT_SYNC_TIMEOUT_FACTOR = 6
DEFAULT_QUICK_STOP_OPTION = 2
DEFAULT_ABORT_CONNECTION = 1
INTERPOLATION_PERIOD_MS = 20
MILLI_EXPONENT = -3
MODE_PROFILE_POSITION = 1
MODE_VELOCITY = 2
MODE_PROFILE_VELOCITY = 3
MODE_PROFILE_TORQUE = 4
MODE_INTERPOLATED_POSITION = 7
MODE_CSV = 9
MODE_CST = 10
GAIN_UNIT = 1000
"""Gains are stored in thousandths of N·m/rad, N·m·s/rad."""


def _mode_bits(*modes: int) -> int:
    """0x6502: bit n - 1 for mode n."""
    return sum(1 << (m - 1) for m in modes)


@dataclass(frozen=True, slots=True)
class DriveProfile:
    """What one kind of emulated drive offers and how the plant sees it."""

    name: str
    drive_mode: DriveMode
    op_mode: int
    supported_modes: int
    product: int
    setpoint: tuple[int, int]
    """The object carrying the setpoint (position, velocity or torque)."""
    offset: tuple[int, int] | None
    """The torque offset object, if the drive adds one."""
    gains: int | None
    """The loop gains record (sub1, sub2), if offered."""
    lwa4: bool
    """SCHUNK LWA4 module: 0x200E, 0x2050, commutation search; no 0x6007, no RPDO
    deadline (assumptions: no public LWA4 object list names them)."""

    @property
    def supervises_connection(self) -> bool:
        """Offers 0x6007 and the RPDO1 deadline 0x1400 sub5."""
        return not self.lwa4

    @property
    def position_from_boot(self) -> bool:
        """0x6064 counts from 0 at each boot (an incremental encoder: the assumption for the
        wheel drives, docs/can.md); an LWA4 module's position is pseudo-absolute (0x2050
        bit 1), the same after a reboot."""
        return not self.lwa4


PRODUCT_LWA4 = 0x4C574134
"""0x1018 sub2 of the emulated LWA4 modules ("LWA4")."""
PRODUCT_WHEEL = 0x57484C31
"""0x1018 sub2 of the emulated wheel drives ("WHL1")."""
WHEEL_MODES = _mode_bits(MODE_PROFILE_POSITION, MODE_PROFILE_VELOCITY, MODE_PROFILE_TORQUE,
                         MODE_CSV, MODE_CST)
PROFILES: dict[str, DriveProfile] = {
    "schunk_lwa4p": DriveProfile(
        "schunk_lwa4p", DriveMode.POSITION, MODE_INTERPOLATED_POSITION,
        _mode_bits(MODE_PROFILE_POSITION, MODE_VELOCITY, MODE_INTERPOLATED_POSITION),
        PRODUCT_LWA4,
        (INTERPOLATION_DATA, 1), (TORQUE_OFFSET, 0), POSITION_GAINS, True),
    "cia402_csv": DriveProfile(
        "cia402_csv", DriveMode.VELOCITY, MODE_CSV, WHEEL_MODES, PRODUCT_WHEEL,
        (TARGET_VELOCITY, 0), (TORQUE_OFFSET, 0), VELOCITY_GAINS, False),
    "cia402_cst": DriveProfile(
        "cia402_cst", DriveMode.EFFORT, MODE_CST, WHEEL_MODES, PRODUCT_WHEEL,
        (TARGET_TORQUE, 0), None, None, False),
}

FACTORY_GAINS: dict[int, tuple[int, int]] = {
    1: (6_000, 30_000), 2: (6_000, 30_000),  # the wheel drives
    3: (2_000_000, 60_000), 4: (2_000_000, 60_000),  # the LWA4P's first Powerball pair
    5: (1_000_000, 30_000), 6: (500_000, 15_000),  # the second
    7: (100_000, 3_500), 8: (80_000, 3_000),  # the wrist
}
"""Factory loop gains (thousandths) of the emulated drives per node ID of the bench
(config/wmmd-vcan.yaml): the module sizes of the LWA4P's three Powerball pairs and the
wheel drives (assumed figures: not published)."""
FALLBACK_GAINS: dict[str, tuple[int, int]] = {
    "schunk_lwa4p": (500_000, 15_000), "cia402_csv": (6_000, 30_000)}
"""Factory gains of a drive on a node not in :data:`FACTORY_GAINS`."""


def factory_gains(profile: str, node_id: int) -> tuple[int, int] | None:
    """The factory values of a drive's gains record (None: it has none)."""
    if PROFILES[profile].gains is None:
        return None
    return FACTORY_GAINS.get(node_id, FALLBACK_GAINS[profile])


Value = int | float | str
"""An object's default: an integer, a REAL32 or a VISIBLE_STRING."""


def _var(name: str, index: int, subindex: int, data_type: int, access: str,
         default: Value, mappable: bool = False) -> cod.ODVariable:
    v = cod.ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default  # type: ignore[assignment]  # canopen stores REAL32 and strings too
    v.pdo_mappable = mappable
    return v


def _add(od: cod.ObjectDictionary, name: str, index: int, data_type: int, access: str,
         default: int = 0, mappable: bool = False) -> None:
    od.add_object(_var(name, index, 0, data_type, access, default, mappable))


Member = tuple[str, int, int, str, Value]
"""(name, subindex, data type, access, default) of a record's member."""


def _record(od: cod.ObjectDictionary, name: str, index: int, members: list[Member],
            *, writable_count: bool = False, mappable: bool = False) -> None:
    rec = cod.ODRecord(name, index)
    count = 0 if writable_count else len(members)
    rec.add_member(_var(f"{name}: entries", index, 0, dt.UNSIGNED8,
                        "rw" if writable_count else "ro", count))
    for sub_name, sub, data_type, access, default in members:
        rec.add_member(_var(sub_name, index, sub, data_type, access, default, mappable))
    od.add_object(rec)


def _pdo_objects(od: cod.ObjectDictionary, node_id: int, rpdo_deadline: bool) -> None:
    mapping: list[Member] = [(f"mapped object {i}", i, dt.UNSIGNED32, "rw", 0)
               for i in range(1, MAPPED_OBJECTS + 1)]
    for n in range(N_RPDO):
        comm: list[Member] = [
            ("COB-ID", COMM_COB_ID, dt.UNSIGNED32, "rw",
             INVALID | (RPDO_BASE + PDO_STEP * n + node_id)),
            ("transmission type", COMM_TRANSMISSION_TYPE, dt.UNSIGNED8, "rw", SYNCHRONOUS)]
        if rpdo_deadline:
            comm.append(("event timer (deadline)", COMM_EVENT_TIMER, dt.UNSIGNED16, "rw", 0))
        _record(od, f"RPDO{n + 1} communication", RPDO_COMM + n, comm)
        _record(od, f"RPDO{n + 1} mapping", RPDO_MAP + n, mapping, writable_count=True)
    for n in range(N_TPDO):
        _record(od, f"TPDO{n + 1} communication", TPDO_COMM + n, [
            ("COB-ID", COMM_COB_ID, dt.UNSIGNED32, "rw",
             INVALID | (TPDO_BASE + PDO_STEP * n + node_id)),
            ("transmission type", COMM_TRANSMISSION_TYPE, dt.UNSIGNED8, "rw",
             SYNCHRONOUS if n < SYNCHRONOUS_TPDOS else EVENT_DRIVEN),
            ("inhibit time", COMM_INHIBIT_TIME, dt.UNSIGNED16, "rw", 0),
            ("event timer", COMM_EVENT_TIMER, dt.UNSIGNED16, "rw", 0)])
        _record(od, f"TPDO{n + 1} mapping", TPDO_MAP + n, mapping, writable_count=True)


def _communication(od: cod.ObjectDictionary, profile: DriveProfile, node_id: int) -> None:
    _add(od, "device type", DEVICE_TYPE, dt.UNSIGNED32, "ro", DEVICE_TYPE_SERVO)
    _add(od, "error register", ERROR_REGISTER, dt.UNSIGNED8, "ro")
    _add(od, "COB-ID SYNC", COB_ID_SYNC, dt.UNSIGNED32, "rw", SYNC_COB_ID)
    _add(od, "communication cycle period (µs)", COMMUNICATION_CYCLE, dt.UNSIGNED32, "rw")
    _record(od, "consumer heartbeat time", CONSUMER_HEARTBEAT,
            [("consumer heartbeat time 1", 1, dt.UNSIGNED32, "rw", 0)])
    _add(od, "producer heartbeat time (ms)", PRODUCER_HEARTBEAT, dt.UNSIGNED16, "rw")
    _record(od, "identity", IDENTITY, [
        ("vendor-ID", 1, dt.UNSIGNED32, "ro", VENDOR_ID),
        ("product code", 2, dt.UNSIGNED32, "ro", profile.product),
        ("revision number", 3, dt.UNSIGNED32, "ro", REVISION),
        ("serial number", 4, dt.UNSIGNED32, "ro", SERIAL_BASE + node_id)])
    _pdo_objects(od, node_id, profile.supervises_connection)


def _drive(od: cod.ObjectDictionary, profile: DriveProfile) -> None:
    if profile.supervises_connection:
        _add(od, "abort connection option code", ABORT_CONNECTION, dt.INTEGER16, "rw",
             DEFAULT_ABORT_CONNECTION)
    _add(od, "error code", ERROR_CODE, dt.UNSIGNED16, "ro")
    _add(od, "controlword", CONTROLWORD, dt.UNSIGNED16, "rw", mappable=True)
    _add(od, "statusword", STATUSWORD, dt.UNSIGNED16, "ro", mappable=True)
    _add(od, "quick stop option code", QUICK_STOP_OPTION, dt.INTEGER16, "rw",
         DEFAULT_QUICK_STOP_OPTION)
    _add(od, "modes of operation", MODES_OF_OPERATION, dt.INTEGER8, "rw")
    _add(od, "modes of operation display", MODES_DISPLAY, dt.INTEGER8, "ro", mappable=True)
    for name, index in (("position actual value", POSITION_ACTUAL),
                        ("velocity demand value", VELOCITY_DEMAND),
                        ("velocity actual value", VELOCITY_ACTUAL)):
        _add(od, name, index, dt.INTEGER32, "ro", mappable=True)
    _add(od, "torque actual value", TORQUE_ACTUAL, dt.INTEGER16, "ro", mappable=True)
    _add(od, "current actual value", CURRENT_ACTUAL, dt.INTEGER16, "ro", mappable=True)
    _add(od, "target position", TARGET_POSITION, dt.INTEGER32, "rw", mappable=True)
    _add(od, "torque offset", TORQUE_OFFSET, dt.INTEGER16, "rw", mappable=True)
    _add(od, "supported drive modes", SUPPORTED_MODES, dt.UNSIGNED32, "ro",
         profile.supported_modes)
    _record(od, "interpolation time period", INTERPOLATION_PERIOD, [
        ("interpolation time period value", 1, dt.UNSIGNED8, "rw", INTERPOLATION_PERIOD_MS),
        ("interpolation time index", 2, dt.INTEGER8, "rw", MILLI_EXPONENT)])


def _manufacturer_lwa4(od: cod.ObjectDictionary, temperature_period_ms: int) -> None:
    _record(od, "error_details", ERROR_DETAILS, [
        ("detail", DETAIL, dt.REAL32, "ro", 0.0),
        ("file", DETAIL_FILE, dt.VISIBLE_STRING, "ro", ""),
        ("line", DETAIL_LINE, dt.UNSIGNED16, "ro", 0)])
    _record(od, "pcb_temperature", PCB_TEMPERATURE, [
        ("actual_pcb_temperature", TEMPERATURE_ACTUAL, dt.REAL32, "ro", 25.0),
        ("pcb_temperature_update_period_ms", TEMPERATURE_PERIOD, dt.UNSIGNED32, "rw",
         temperature_period_ms)])
    temperature = od[PCB_TEMPERATURE]
    assert isinstance(temperature, cod.ODRecord)
    temperature[TEMPERATURE_ACTUAL].pdo_mappable = True  # the device file's PDOMapping=1
    _add(od, "sync timeout factor", SYNC_TIMEOUT_FACTOR, dt.UNSIGNED8, "rw",
         DEFAULT_SYNC_TIMEOUT_FACTOR)
    _add(od, "extended status", EXTENDED_STATUS, dt.UNSIGNED32, "ro")
    _record(od, "interpolation data record", INTERPOLATION_DATA,
            [("interpolation data 1", 1, dt.INTEGER32, "rw", 0)], mappable=True)


def _wheel(od: cod.ObjectDictionary) -> None:
    _add(od, "target velocity", TARGET_VELOCITY, dt.INTEGER32, "rw", mappable=True)
    _add(od, "velocity offset", VELOCITY_OFFSET, dt.INTEGER32, "rw", mappable=True)
    _add(od, "target torque", TARGET_TORQUE, dt.INTEGER16, "rw", mappable=True)
    _add(od, "rated torque (mN·m)", RATED_TORQUE, dt.UNSIGNED32, "ro", RATED_TORQUE_MNM)


def build(profile_name: str, node_id: int, fixed_gains: tuple[float, ...] = (),
          temperature_period_ms: int = TEMPERATURE_PERIOD_MS) -> cod.ObjectDictionary:
    """The dictionary of a drive of ``profile_name`` on ``node_id``,
    every object at its factory default; ``fixed_gains`` (SI, the gains record's order) are
    the factory gains of a drive whose gains the configuration states as fixed (it
    describes that real drive), else :func:`factory_gains`; ``temperature_period_ms`` the
    stored value of an LWA4 module's 0x200D:2 (a module set up so)."""
    profile = PROFILES[profile_name]
    od = cod.ObjectDictionary()  # type: ignore[no-untyped-call]
    _communication(od, profile, node_id)
    _drive(od, profile)
    if profile.lwa4:
        _manufacturer_lwa4(od, temperature_period_ms)
    else:
        _wheel(od)
    gains = (tuple(round(g * GAIN_UNIT) for g in fixed_gains) if fixed_gains
             else factory_gains(profile_name, node_id))
    if profile.gains is not None and gains is not None:
        names = (("kp", "kd") if profile.gains == POSITION_GAINS else ("kv", "ki"))
        _record(od, "loop gains (thousandths)", profile.gains, [
            (names[0], GAIN_FIRST, dt.INTEGER32, "rw", gains[0]),
            (names[1], GAIN_SECOND, dt.INTEGER32, "rw", gains[1])])
    return od
