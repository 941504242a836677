"""Reading a drive's object dictionary: which objects it offers, their values (written by
the master or factory defaults) and the loop gains in SI units.

Reads only; called from every thread of the emulator (the SDO server writes the same data
store in the notifier thread, an object at a time).
"""

from __future__ import annotations

from canopen import LocalNode
from canopen.objectdictionary import ODVariable

from drivers.mujoco_options import DriveGains
from sim.emulator import dictionary as odx


class DriveObjects:
    """The objects of ``local``, a drive of ``profile``."""

    def __init__(self, local: LocalNode, profile: odx.DriveProfile) -> None:
        self.local = local
        self.profile = profile

    def variable(self, index: int, sub: int) -> ODVariable:
        """The object (index, subindex); a plain variable whatever ``sub``."""
        obj = self.local.object_dictionary[index]
        if not isinstance(obj, ODVariable):
            obj = obj[sub]
        return obj

    def offers(self, index: int, sub: int = 0) -> bool:
        """Whether the dictionary has the object."""
        od = self.local.object_dictionary
        if index not in od:
            return False
        obj = od[index]
        return isinstance(obj, ODVariable) or sub in obj

    def value(self, index: int, sub: int = 0) -> int:
        """The dictionary's value of an integer object (written or factory default)."""
        obj = self.variable(index, sub)
        raw = self.local.data_store.get(index, {}).get(sub)
        if raw is None:
            return int(obj.default or 0)
        v = obj.decode_raw(raw)
        assert isinstance(v, int)
        return v

    def gains(self) -> DriveGains | None:
        """The loop gains in the dictionary: kp N·m/rad and kd N·m·s/rad (0x60FB), or kv
        N·m·s/rad and ki N·m/rad (0x60F9); None: the drive has no gains record."""
        index = self.profile.gains
        if index is None:
            return None
        first = self.value(index, odx.GAIN_FIRST) / odx.GAIN_UNIT
        second = self.value(index, odx.GAIN_SECOND) / odx.GAIN_UNIT
        if index == odx.POSITION_GAINS:
            return DriveGains(kp=first, kd=second)
        return DriveGains(kv=first, ki=second)
