"""Object dictionaries of the drives, built in code (no vendor EDS is public).

One dictionary per drive profile holds the objects the backend reads and writes:
communication objects (CiA 301), the CiA 402 drive objects the profile's modes use and,
for the LWA4, its manufacturer objects. ``OPTIONAL_OBJECTS`` are written where a drive
offers them (an SDO abort says it does not).
"""

from __future__ import annotations

from canopen import objectdictionary as cod
from canopen.objectdictionary import datatypes as dt

# CiA 301 communication objects
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
MANUFACTURER_STATUS = 0x1002
COB_ID_SYNC = 0x1005
COMMUNICATION_CYCLE = 0x1006
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
# LWA4 manufacturer objects
SYNC_TIMEOUT_FACTOR = 0x200E
EXTENDED_STATUS = 0x2050
EXT_COMMUTATION_DONE = 0x01
EXT_POSITION_VERIFIED = 0x02
RPDO_EVENT_TIMER = 5
"""Subindex of an RPDO's communication object: its deadline (ms, 0 off)."""
PDO_COB_INVALID = 0x80000000
PDO_COB_NO_RTR = 0x40000000
# CiA 402 drive objects
ABORT_CONNECTION_OPTION = 0x6007
QUICK_STOP_THEN_DISABLED = 2
"""0x605A value: a quick stop ramps down on the quick-stop deceleration, then Switch On
Disabled (power stage off, brakes on): a latched fault never leaves a drive powered."""
ABORT_QUICK_STOP = 3
"""0x6007 value: a lost connection (heartbeat, RPDO deadline) quick-stops the drive."""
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

DEVICE_TYPE_SERVO = 0x00020192
"""CiA 402 (0x192), servo drive."""
DEVICE_PROFILE_MASK = 0xFFFF
DEVICE_PROFILE_CIA402 = 402
"""0x1000's low word of a CiA 402 drive."""

OPTIONAL_OBJECTS: dict[tuple[int, int], str] = {
    (ABORT_CONNECTION_OPTION, 0): "<h", (RPDO_COMM, RPDO_EVENT_TIMER): "<H"}
"""Objects the master writes where a drive offers them, absent from these dictionaries
(the LWA4's list of objects is not public): the struct format of each."""

N_RPDO = 2
N_TPDO = 4
SYNCHRONOUS_TPDOS = 3
"""TPDO1...3 default to SYNC-triggered (transmission type 1), TPDO4 to event-driven (254)."""


def _var(name: str, index: int, subindex: int, data_type: int, access: str = "rw",
         default: int | None = None) -> cod.ODVariable:
    v = cod.ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default
    return v


def _add(od: cod.ObjectDictionary, name: str, index: int, data_type: int,
         access: str = "rw", default: int | None = None) -> None:
    od.add_object(_var(name, index, 0, data_type, access, default))


def _record(od: cod.ObjectDictionary, name: str, index: int,
            members: list[tuple[str, int, int, str, int | None]],
            array: bool = False) -> None:
    rec: cod.ODRecord | cod.ODArray = (cod.ODArray(name, index) if array
                                      else cod.ODRecord(name, index))
    rec.add_member(_var(f"{name} count", index, 0, dt.UNSIGNED8, "ro", len(members)))
    for sub_name, sub, data_type, access, default in members:
        rec.add_member(_var(sub_name, index, sub, data_type, access, default))
    od.add_object(rec)


def _pdo_objects(od: cod.ObjectDictionary) -> None:
    for n in range(N_RPDO):
        _record(od, f"RPDO{n + 1} communication", RPDO_COMM + n, [
            ("COB-ID", 1, dt.UNSIGNED32, "rw", PDO_COB_INVALID | (0x200 + 0x100 * n)),
            ("transmission type", 2, dt.UNSIGNED8, "rw", 1)])
        _record(od, f"RPDO{n + 1} mapping", RPDO_MAP + n, [
            (f"mapped object {i}", i, dt.UNSIGNED32, "rw", 0) for i in range(1, 9)])
        _fix_count(od, RPDO_MAP + n)
    for n in range(N_TPDO):
        _record(od, f"TPDO{n + 1} communication", TPDO_COMM + n, [
            ("COB-ID", 1, dt.UNSIGNED32, "rw", PDO_COB_INVALID | (0x180 + 0x100 * n)),
            ("transmission type", 2, dt.UNSIGNED8, "rw", 1 if n < SYNCHRONOUS_TPDOS else 254),
            ("inhibit time", 3, dt.UNSIGNED16, "rw", 0),
            ("event timer", 5, dt.UNSIGNED16, "rw", 0)])
        _record(od, f"TPDO{n + 1} mapping", TPDO_MAP + n, [
            (f"mapped object {i}", i, dt.UNSIGNED32, "rw", 0) for i in range(1, 9)])
        _fix_count(od, TPDO_MAP + n)


def _fix_count(od: cod.ObjectDictionary, index: int) -> None:
    """A mapping's sub0 is the writable number of mapped objects (default 0)."""
    mapping = od[index]
    assert isinstance(mapping, cod.ODRecord | cod.ODArray)
    count = mapping[0]
    count.access_type = "rw"
    count.default = 0


def build(profile: str) -> cod.ObjectDictionary:
    """The object dictionary of a drive of ``profile`` (see :mod:`drivers.canopen.profiles`)."""
    lwa4 = profile == "schunk_lwa4p"
    od = cod.ObjectDictionary()  # type: ignore[no-untyped-call]
    _add(od, "device type", DEVICE_TYPE, dt.UNSIGNED32, "ro", DEVICE_TYPE_SERVO)
    _add(od, "error register", ERROR_REGISTER, dt.UNSIGNED8, "ro", 0)
    _add(od, "manufacturer status register", MANUFACTURER_STATUS, dt.UNSIGNED32, "ro", 0)
    _add(od, "COB-ID SYNC", COB_ID_SYNC, dt.UNSIGNED32, "rw", 0x80)
    _add(od, "communication cycle period", COMMUNICATION_CYCLE, dt.UNSIGNED32, "rw", 0)
    _record(od, "consumer heartbeat time", CONSUMER_HEARTBEAT,
            [("consumer heartbeat time 1", 1, dt.UNSIGNED32, "rw", 0)], array=True)
    _add(od, "producer heartbeat time", PRODUCER_HEARTBEAT, dt.UNSIGNED16, "rw", 0)
    _record(od, "identity", IDENTITY, [
        ("vendor-ID", 1, dt.UNSIGNED32, "ro", 0), ("product code", 2, dt.UNSIGNED32, "ro", 0),
        ("revision number", 3, dt.UNSIGNED32, "ro", 0),
        ("serial number", 4, dt.UNSIGNED32, "ro", 0)])
    _pdo_objects(od)
    if lwa4:
        _add(od, "sync timeout factor", SYNC_TIMEOUT_FACTOR, dt.UNSIGNED8, "rw", 6)
        _add(od, "extended status", EXTENDED_STATUS, dt.UNSIGNED32, "ro", 0)
    _add(od, "error code", ERROR_CODE, dt.UNSIGNED16, "ro", 0)
    _add(od, "controlword", CONTROLWORD, dt.UNSIGNED16, "rw", 0)
    _add(od, "statusword", STATUSWORD, dt.UNSIGNED16, "ro", 0)
    _add(od, "quick stop option code", QUICK_STOP_OPTION, dt.INTEGER16, "rw", 2)
    _add(od, "modes of operation", MODES_OF_OPERATION, dt.INTEGER8, "rw", 0)
    _add(od, "modes of operation display", MODES_DISPLAY, dt.INTEGER8, "ro", 0)
    _add(od, "position actual value", POSITION_ACTUAL, dt.INTEGER32, "ro", 0)
    _add(od, "velocity demand value", VELOCITY_DEMAND, dt.INTEGER32, "ro", 0)
    _add(od, "velocity actual value", VELOCITY_ACTUAL, dt.INTEGER32, "ro", 0)
    _add(od, "torque actual value", TORQUE_ACTUAL, dt.INTEGER16, "ro", 0)
    _add(od, "current actual value", CURRENT_ACTUAL, dt.INTEGER16, "ro", 0)
    _add(od, "target position", TARGET_POSITION, dt.INTEGER32, "rw", 0)
    _add(od, "torque offset", TORQUE_OFFSET, dt.INTEGER16, "rw", 0)
    _add(od, "supported drive modes", SUPPORTED_MODES, dt.UNSIGNED32, "ro", 0)
    if lwa4:
        _record(od, "interpolation data record", INTERPOLATION_DATA,
                [("interpolation data 1", 1, dt.INTEGER32, "rw", 0)], array=True)
        _record(od, "interpolation time period", INTERPOLATION_PERIOD, [
            ("interpolation time period value", 1, dt.UNSIGNED8, "rw", 20),
            ("interpolation time index", 2, dt.INTEGER8, "rw", -3)])
        _record(od, "position control parameter set", POSITION_GAINS, [
            ("position gain", 1, dt.UNSIGNED32, "rw", 0),
            ("position derivative gain", 2, dt.UNSIGNED32, "rw", 0)])
    else:
        _add(od, "target velocity", TARGET_VELOCITY, dt.INTEGER32, "rw", 0)
        _add(od, "velocity offset", VELOCITY_OFFSET, dt.INTEGER32, "rw", 0)
        _add(od, "target torque", TARGET_TORQUE, dt.INTEGER16, "rw", 0)
        _add(od, "rated torque", RATED_TORQUE, dt.UNSIGNED32, "ro", 0)
        _record(od, "interpolation time period", INTERPOLATION_PERIOD, [
            ("interpolation time period value", 1, dt.UNSIGNED8, "rw", 20),
            ("interpolation time index", 2, dt.INTEGER8, "rw", -3)])
        _record(od, "velocity control parameter set", VELOCITY_GAINS, [
            ("velocity gain", 1, dt.UNSIGNED32, "rw", 0),
            ("velocity integral gain", 2, dt.UNSIGNED32, "rw", 0)])
    return od


def describe(index: int, subindex: int = 0) -> str:
    """``0x6041`` or ``0x60C1 sub1`` plus the object's name where known, for errors."""
    od = build("schunk_lwa4p")
    od2 = build("cia402_csv")
    name = ""
    for d in (od, od2):
        if index in d:
            obj = d[index]
            if isinstance(obj, cod.ODVariable):
                name = obj.name
            elif subindex in obj:
                name = obj[subindex].name
            else:
                name = obj.name
            break
    where = f"0x{index:04X}" + (f" sub{subindex}" if subindex else "")
    return f"{where} ({name})" if name else where
