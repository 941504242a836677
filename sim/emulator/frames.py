"""The emulated drives' frames: PDO layouts read from the mapping objects, EMCY payloads.

A PDO mapping entry (0x1600/0x1A00 subn, UNSIGNED32) is index << 16 | subindex << 8 | bit
length (CiA 301); the mapped objects are packed little-endian in mapping order. The sizes
and signedness come from the drive's own dictionary (:mod:`sim.emulator.dictionary`).
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from canopen import objectdictionary as cod
from canopen.objectdictionary import datatypes as dt

logger = logging.getLogger(__name__)

INDEX_SHIFT = 16
SUBINDEX_SHIFT = 8
BYTE_MASK = 0xFF
MAX_PDO_BYTES = 8
_FORMATS = {dt.UNSIGNED8: "B", dt.INTEGER8: "b", dt.UNSIGNED16: "H", dt.INTEGER16: "h",
            dt.UNSIGNED32: "I", dt.INTEGER32: "i"}
"""struct codes of the PDO-mappable data types."""
_SIGNED = frozenset((dt.INTEGER8, dt.INTEGER16, dt.INTEGER32))

EMCY_BASE = 0x080
EMCY_MANUFACTURER_BYTES = 5
_EMCY_HEAD = struct.Struct("<HB")
"""Error code (UINT16) and error register (0x1001)."""


def entry_word(index: int, subindex: int, bits: int) -> int:
    """A mapping entry (UNSIGNED32)."""
    return index << INDEX_SHIFT | subindex << SUBINDEX_SHIFT | bits


def split_entry(word: int) -> tuple[int, int, int]:
    """(index, subindex, bit length) of a mapping entry."""
    return word >> INDEX_SHIFT, (word >> SUBINDEX_SHIFT) & BYTE_MASK, word & BYTE_MASK


def mappable(od: cod.ObjectDictionary, word: int) -> cod.ODVariable | None:
    """The object a mapping entry names, if it exists, is PDO-mappable and has that bit
    length (None otherwise)."""
    index, subindex, bits = split_entry(word)
    if index not in od:
        return None
    obj = od[index]
    if not isinstance(obj, cod.ODVariable):
        if subindex not in obj:
            return None
        obj = obj[subindex]
    if not obj.pdo_mappable or obj.data_type not in _FORMATS or len(obj) != bits:
        return None
    return obj


def _limits(data_type: int, bits: int) -> tuple[int, int]:
    if data_type in _SIGNED:
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


@dataclass(frozen=True)
class PdoLayout:
    """One PDO's mapped objects ``(index, subindex)`` and their packing."""

    objects: tuple[tuple[int, int], ...]
    codec: struct.Struct
    limits: tuple[tuple[int, int], ...]

    @classmethod
    def of(cls, od: cod.ObjectDictionary, words: Sequence[int]) -> PdoLayout | None:
        """The layout of mapping entries ``words`` (None: empty, an entry not mappable, or
        more than 8 bytes)."""
        objs = []
        for w in words:
            obj = mappable(od, w)
            if obj is None:
                return None
            objs.append((obj, int(obj.data_type or 0)))
        if not objs:
            return None
        codec = struct.Struct("<" + "".join(_FORMATS[kind] for _o, kind in objs))
        if codec.size > MAX_PDO_BYTES:
            return None
        return cls(tuple((o.index, o.subindex) for o, _k in objs), codec,
                   tuple(_limits(kind, len(o)) for o, kind in objs))

    def pack(self, values: Sequence[int]) -> bytes:
        """Values in mapping order, each clamped to its type's range."""
        return self.codec.pack(*(min(max(int(v), lo), hi)
                                 for v, (lo, hi) in zip(values, self.limits, strict=True)))

    def unpack(self, data: bytes) -> tuple[int, ...] | None:
        """Values in mapping order; None when the length does not fit."""
        if len(data) != self.codec.size:
            return None
        return tuple(self.codec.unpack(data))


def emcy_payload(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    """An EMCY frame's 8 data bytes: error code, error register, 5 manufacturer bytes."""
    return _EMCY_HEAD.pack(code, register) + \
        manufacturer[:EMCY_MANUFACTURER_BYTES].ljust(EMCY_MANUFACTURER_BYTES, b"\0")
