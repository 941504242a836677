"""A drive's PDOs: the mappings the master wrote, the RPDO1 latched until SYNC, TPDO frames.

Writes to the PDO objects (0x1400...0x1A03) are checked and drop the cached layouts in the
notifier thread (SDO); the RPDO is latched there and its values taken by the SYNC worker;
the TPDOs are packed in the notifier thread at SYNC from the values the drive passes.
"""

from __future__ import annotations

from collections.abc import Callable

from canopen import LocalNode
from canopen.sdo.exceptions import SdoAbortedError

from sim.emulator import dictionary as odx
from sim.emulator.frames import PdoLayout, mappable

ABORT_NOT_MAPPABLE = 0x06040041
"""SDO abort code (CiA 301): the object cannot be mapped to the PDO."""
SYNCHRONOUS_MAX = 240
"""Transmission types 1...240: a TPDO sent every n-th SYNC (here: every SYNC)."""
COB_ID_MASK = 0x7FF


def is_pdo_object(index: int) -> bool:
    """Whether ``index`` is a PDO communication or mapping object."""
    return odx.RPDO_COMM <= index < odx.TPDO_MAP + odx.N_TPDO


class Pdos:
    """RPDO1 and the TPDOs of the drive whose dictionary ``local`` serves; ``value`` reads
    an integer object (index, subindex) of it."""

    def __init__(self, local: LocalNode, value: Callable[[int, int], int]) -> None:
        self.local = local
        self._value = value
        self._rpdo: bytes | None = None
        self._rpdo_layout: PdoLayout | None = None
        self._tpdo_layouts: list[tuple[int, PdoLayout]] | None = None

    def reset(self) -> None:
        """No RPDO latched, the layouts read again (a reboot)."""
        self._rpdo = None
        self._rpdo_layout = self._tpdo_layouts = None

    def on_write(self, index: int, subindex: int, value: int) -> None:
        """An SDO write of a PDO object: a mapping entry must be mappable (else SDO abort
        0x06040041); the layouts are read again."""
        is_map = (odx.RPDO_MAP <= index < odx.RPDO_MAP + odx.N_RPDO
                  or odx.TPDO_MAP <= index < odx.TPDO_MAP + odx.N_TPDO)
        if is_map and subindex and value and mappable(self.local.object_dictionary,
                                                      value) is None:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        self._rpdo_layout = None
        self._tpdo_layouts = None

    def _layout(self, map_index: int) -> PdoLayout | None:
        count = self._value(map_index, 0)
        words = [self._value(map_index, sub) for sub in range(1, count + 1)]
        return PdoLayout.of(self.local.object_dictionary, words)

    def rpdo_cob_id(self) -> int | None:
        """The COB-ID of RPDO1 if valid."""
        cob = self._value(odx.RPDO_COMM, odx.COMM_COB_ID)
        return None if cob & odx.INVALID else cob & COB_ID_MASK

    def rpdo_layout(self) -> PdoLayout | None:
        """RPDO1's layout as the master mapped it."""
        if self._rpdo_layout is None:
            self._rpdo_layout = self._layout(odx.RPDO_MAP)
        return self._rpdo_layout

    def tpdo_layouts(self) -> list[tuple[int, PdoLayout]]:
        """(COB-ID, layout) of every valid SYNC-triggered TPDO."""
        if self._tpdo_layouts is None:
            out = []
            for n in range(odx.N_TPDO):
                cob = self._value(odx.TPDO_COMM + n, odx.COMM_COB_ID)
                kind = self._value(odx.TPDO_COMM + n, odx.COMM_TRANSMISSION_TYPE)
                if cob & odx.INVALID or kind > SYNCHRONOUS_MAX:
                    continue
                layout = self._layout(odx.TPDO_MAP + n)
                if layout is not None:
                    out.append((cob & COB_ID_MASK, layout))
            self._tpdo_layouts = out
        return self._tpdo_layouts

    def latch(self, data: bytes) -> None:
        """Keep the RPDO for the next SYNC (a newer one replaces it)."""
        self._rpdo = bytes(data)

    def take(self) -> tuple[PdoLayout, bytes] | None:
        """The RPDO latched since the last SYNC and its layout (None: none or unmapped)."""
        data, self._rpdo = self._rpdo, None
        layout = self.rpdo_layout()
        if data is None or layout is None:
            return None
        return layout, data

    def tpdo_frames(self, live: dict[int, int]) -> list[tuple[int, bytes]]:
        """(COB-ID, payload) of every TPDO, ``live``: object index -> value (others 0)."""
        return [(cob, layout.pack([live.get(i, 0) for i, _s in layout.objects]))
                for cob, layout in self.tpdo_layouts()]
