"""EMCY decoding: CiA 301 / 402 error codes and the SCHUNK LWA4 classes and codes.

An EMCY frame (COB-ID 0x80 + node ID) carries the error code (UINT16, little-endian), the
error register (0x1001) and five manufacturer bytes. The LWA4 reports its own error class
(0x88 error, 0x89 warning, 0x8A info) and error code there; this backend reads them from
manufacturer byte 0 (class) and byte 1 (code), the layout its emulator uses (to be confirmed
on a real module: the vendor manual is not public).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

EMCY_BASE = 0x080
"""COB-ID of a node's EMCY: this + node ID."""
CAN_DATA_BYTES = 8
"""bytes of a classic CAN frame's data field (ISO 11898-1): an EMCY fills it (CiA 301), a
PDO fits in it."""

ERROR_CODES: dict[int, str] = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x2300: "current, device output side",
    0x2310: "continuous over-current",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3222: "DC link under-voltage No.2",
    0x4210: "excess temperature, device",
    0x5441: "brake / safety input",
    0x6100: "internal software",
    0x7121: "motor blocked",
    0x7300: "sensor",
    0x7305: "incremental sensor 1 fault",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8100: "communication, generic (e.g. SYNC timeout)",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8612: "reference limit",
    0xFF00: "manufacturer specific",
}
"""Error codes of CiA 301 and CiA 402 (the ones these drives are known or assumed to send;
0x3222, an LWA4 module's motor supply cut: SCHUNK's "Low voltage" in FZI's EMCY_schunk.ini)."""

SCHUNK_CLASSES = {0x88: "error", 0x89: "warning", 0x8A: "info"}

SCHUNK_CODES: dict[int, str] = {
    0x74: "motor voltage low",
    0x75: "motor voltage high",
    0x79: "brake voltage",
    0xDD: "commutation",
    0xDF: "I²t",
}
"""The SCHUNK error codes named by public sources (configuration files; 0x74/0x75 in
libPowerballArm's schunkErrors.h); others decode as "unknown" with their number."""


@dataclass(frozen=True, slots=True)
class Emcy:
    """One decoded EMCY of a node."""

    node_id: int
    code: int
    register: int
    manufacturer: bytes
    t: float = 0.0
    schunk: bool = True
    """The node is a SCHUNK module: its manufacturer bytes are a SCHUNK class and code
    (another vendor's bytes mean something else and are never read as a class)."""

    @property
    def schunk_class(self) -> int:
        """SCHUNK error class byte (0x88/0x89/0x8A), or 0 when none."""
        return self.manufacturer[0] if self.schunk and self.manufacturer[:1] and \
            self.manufacturer[0] in SCHUNK_CLASSES else 0

    @property
    def schunk_code(self) -> int:
        """SCHUNK error code byte, or 0 when the frame carries no SCHUNK class."""
        return self.manufacturer[1] if self.schunk_class and len(self.manufacturer) > 1 else 0

    @property
    def is_reset(self) -> bool:
        """The drive reports its errors cleared (code 0x0000)."""
        return self.code == 0

    @property
    def is_fault(self) -> bool:
        """Whether this EMCY stops the backend: any error but a reset, a SCHUNK warning or
        info."""
        if self.is_reset:
            return False
        return self.schunk_class not in (0x89, 0x8A)

    def describe(self) -> str:
        """E.g. ``node 5 EMCY 0xFF00 (manufacturer specific), register 0x81, SCHUNK error
        0xDD (commutation)``."""
        generic = ERROR_CODES.get(self.code) or ERROR_CODES.get(self.code & 0xFF00, "unknown")
        text = (f"node {self.node_id} EMCY 0x{self.code:04X} ({generic}), "
                f"register 0x{self.register:02X}")
        if self.schunk_class:
            name = SCHUNK_CODES.get(self.schunk_code, "unknown")
            text += (f", SCHUNK {SCHUNK_CLASSES[self.schunk_class]} 0x{self.schunk_code:02X} "
                     f"({name})")
        return text


def decode(node_id: int, data: bytes, t: float = 0.0, *, schunk: bool = True) -> Emcy:
    """Decode an EMCY payload (``schunk``: of a SCHUNK module); raise ValueError unless it
    is 8 bytes long."""
    if len(data) != CAN_DATA_BYTES:
        raise ValueError(f"node {node_id}: EMCY of {len(data)} bytes ({CAN_DATA_BYTES} expected)")
    code, register = struct.unpack_from("<HB", data)
    return Emcy(node_id, code, register, bytes(data[3:8]), t, schunk)


def encode(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    """An EMCY payload (the emulator sends these)."""
    return struct.pack("<HB", code, register) + manufacturer[:5].ljust(5, b"\0")
