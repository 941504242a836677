"""Drive profiles: one per interface set of the driver interface.

A profile says which CiA 402 mode the drive runs, which object carries the setpoint, the
default PDO layout, and which start-up steps apply (LWA4: interpolation period, sync timeout
factor, commutation search). Layout entries are ``(index, subindex, bits, signed)``.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.base import DriveMode
from drivers.canopen import cia402, od

PdoEntry = tuple[int, int, int, bool]
"""(index, subindex, size in bits, signed)."""

MODE_PROFILE_POSITION = 1
MODE_VELOCITY = 2
MODE_PROFILE_VELOCITY = 3
MODE_PROFILE_TORQUE = 4
MODE_HOMING = 6
MODE_INTERPOLATED_POSITION = 7
MODE_CSP = 8
MODE_CSV = 9
MODE_CST = 10

MODE_NAMES = {1: "profile position", 2: "velocity", 3: "profile velocity",
              4: "profile torque", 6: "homing", 7: "interpolated position",
              8: "cyclic synchronous position", 9: "cyclic synchronous velocity",
              10: "cyclic synchronous torque"}

# sizes and signedness of every object a PDO may carry
OBJECT_TYPES: dict[tuple[int, int], tuple[int, bool]] = {
    (od.CONTROLWORD, 0): (16, False), (od.STATUSWORD, 0): (16, False),
    (od.INTERPOLATION_DATA, 1): (32, True), (od.TARGET_POSITION, 0): (32, True),
    (od.TORQUE_OFFSET, 0): (16, True), (od.TARGET_VELOCITY, 0): (32, True),
    (od.VELOCITY_OFFSET, 0): (32, True), (od.TARGET_TORQUE, 0): (16, True),
    (od.POSITION_ACTUAL, 0): (32, True), (od.VELOCITY_ACTUAL, 0): (32, True),
    (od.VELOCITY_DEMAND, 0): (32, True), (od.TORQUE_ACTUAL, 0): (16, True),
    (od.CURRENT_ACTUAL, 0): (16, True), (od.MODES_DISPLAY, 0): (8, True),
}


def entry(index: int, subindex: int = 0) -> PdoEntry:
    """The layout entry of a PDO-mappable object."""
    try:
        bits, signed = OBJECT_TYPES[(index, subindex)]
    except KeyError:
        raise ValueError(f"object {od.describe(index, subindex)} is not PDO-mappable "
                         "here") from None
    return (index, subindex, bits, signed)


def parse_entry(text: str) -> PdoEntry:
    """``'60C1:01'`` (hex index, hex subindex) → layout entry."""
    try:
        index_s, _, sub_s = text.partition(":")
        return entry(int(index_s, 16), int(sub_s or "0", 16))
    except ValueError as exc:
        raise ValueError(f"PDO entry {text!r}: {exc}") from None


@dataclass(frozen=True, slots=True)
class Profile:
    """What a drive profile needs from the drive and how it is commanded."""

    name: str
    drive_mode: DriveMode
    op_mode: int
    setpoint: tuple[int, int]
    """The object carrying the primary setpoint (position, velocity or torque)."""
    offset: tuple[int, int] | None
    """The torque feed-forward object, if the profile has one."""
    rpdo: tuple[PdoEntry, ...]
    tpdo1: tuple[PdoEntry, ...]
    tpdo2: tuple[PdoEntry, ...]
    gains: int | None
    """Object of the drive's loop gains (sub1, sub2), if the profile writes them."""
    lwa4: bool
    """LWA4 manufacturer steps: sync timeout factor 0x200E, commutation check 0x2050."""
    enable_bits: int
    """Controlword bits set in Operation Enabled beyond 0x000F (mode 7: bit 4)."""

    @property
    def position_from_boot(self) -> bool:
        """0x6064 counts from 0 at each boot (an incremental encoder: the assumption for the
        wheel drives, docs/can.md); an LWA4 module's position is pseudo-absolute (0x2050
        bit 1), the same after a reboot."""
        return not self.lwa4


_TPDO1 = (entry(od.STATUSWORD), entry(od.TORQUE_ACTUAL), entry(od.POSITION_ACTUAL))
_TPDO2 = (entry(od.VELOCITY_ACTUAL),)

PROFILES: dict[str, Profile] = {
    "schunk_lwa4p": Profile(
        "schunk_lwa4p", DriveMode.POSITION, MODE_INTERPOLATED_POSITION,
        (od.INTERPOLATION_DATA, 1), (od.TORQUE_OFFSET, 0),
        (entry(od.CONTROLWORD), entry(od.INTERPOLATION_DATA, 1), entry(od.TORQUE_OFFSET)),
        _TPDO1, (entry(od.VELOCITY_DEMAND), entry(od.VELOCITY_ACTUAL)),
        od.POSITION_GAINS, True, cia402.CW_ENABLE_IP_MODE),
    "cia402_csv": Profile(
        "cia402_csv", DriveMode.VELOCITY, MODE_CSV, (od.TARGET_VELOCITY, 0),
        (od.TORQUE_OFFSET, 0),
        (entry(od.CONTROLWORD), entry(od.TARGET_VELOCITY), entry(od.TORQUE_OFFSET)),
        _TPDO1, _TPDO2, od.VELOCITY_GAINS, False, 0),
    "cia402_cst": Profile(
        "cia402_cst", DriveMode.EFFORT, MODE_CST, (od.TARGET_TORQUE, 0), None,
        (entry(od.CONTROLWORD), entry(od.TARGET_TORQUE)),
        _TPDO1, _TPDO2, None, False, 0),
}
"""``schunk_lwa4p``: interpolated position (7), setpoint 0x60C1 sub1, feed-forward 0x60B2,
positions in 0.001°. ``cia402_csv``: cyclic synchronous velocity (9), 0x60FF + 0x60B2.
``cia402_cst``: cyclic synchronous torque (10), 0x6071 in thousandths of rated torque."""

SUPPORTED_MODES_LWA4 = 0x00000043
"""0x6502 of an LWA4 module: profile position (1), velocity (2), interpolated position (7)."""
SUPPORTED_MODES_WHEEL = (1 << (MODE_CSV - 1)) | (1 << (MODE_CST - 1)) | 0x0D
"""0x6502 of the bench's wheel drives: pp, pv, tq, csv, cst."""


def supports(modes: int, op_mode: int) -> bool:
    """Whether a 0x6502 bit field lists ``op_mode`` (bit n-1 for mode n)."""
    return bool(modes >> (op_mode - 1) & 1)


def mode_list(modes: int) -> str:
    """The modes of a 0x6502 bit field, e.g. ``1 (profile position), 7 (...)``."""
    return ", ".join(f"{m} ({MODE_NAMES[m]})" for m in sorted(MODE_NAMES) if supports(modes, m))
