"""The robot's geometry from its MJCF, posed by MuJoCo's forward kinematics.

The viewer loads the model the daemon runs (``robot.model``), sets ``qpos`` from a state
sample (the joints by name; x, y, θ of a planar pose onto the base's free joint, its height
and tilt left as in the file) and reads each geom's world pose. Units: m, rad.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import numpy.typing as npt

from wmmd.view.frames import Pose2D

logger = logging.getLogger(__name__)

Array = npt.NDArray[np.float64]

FLANGE_SITE = "flange"


@dataclass(frozen=True)
class ShapeGroup:
    """The geoms of one primitive kind: ``ids`` into the model, ``size`` per geom
    (box: half sizes x, y, z; cylinder: radius, half length; sphere: radius), m;
    ``rgba`` per geom in 0..255."""

    kind: str
    ids: tuple[int, ...]
    size: Array
    rgba: npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Posed:
    """World positions (n, 3) m and orientations (n, 4) as x, y, z, w quaternions."""

    position: Array
    quat_xyzw: Array


KINDS = {int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
         int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere"}
"""The MuJoCo primitives drawn; a plane (the floor) and any other kind are left out."""


class Scene:
    """One robot model and one ``MjData`` to pose it (not thread-safe: one user)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.model = mujoco.MjModel.from_xml_path(str(path))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._free = next(int(m.jnt_qposadr[j]) for j in range(m.njnt)
                          if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE)
        self._qpos0 = m.qpos0.copy()
        self._adr = {m.joint(j).name: int(m.jnt_qposadr[j]) for j in range(m.njnt)
                     if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE}
        self._flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, FLANGE_SITE)
        self.groups = self._groups()
        logger.debug("%s: %s", path, {g.kind: len(g.ids) for g in self.groups})

    def _groups(self) -> tuple[ShapeGroup, ...]:
        m = self.model
        out = []
        for kind_id, kind in KINDS.items():
            ids = tuple(i for i in range(m.ngeom)
                        if int(m.geom_type[i]) == kind_id and m.geom_bodyid[i] != 0)
            if not ids:
                continue
            rgba = np.array([m.mat_rgba[m.geom_matid[i]] if m.geom_matid[i] >= 0
                             else m.geom_rgba[i] for i in ids])
            out.append(ShapeGroup(kind, ids, np.array([m.geom_size[i] for i in ids]),
                                  np.round(rgba * 255).astype(np.uint8)))
        return tuple(out)

    @property
    def joints(self) -> tuple[str, ...]:
        """The hinge and slide joints by name (the free joint of the base left out)."""
        return tuple(self._adr)

    def pose(self, joints: Mapping[str, float], base: Pose2D) -> None:
        """Set the joints named (the others at their reference position) and the base's
        planar pose, then run the forward kinematics."""
        qpos = self.data.qpos
        qpos[:] = self._qpos0
        for name, value in joints.items():
            adr = self._adr.get(name)
            if adr is not None:
                qpos[adr] = value
        x, y, theta = base
        f = self._free
        qpos[f:f + 2] = x, y
        qpos[f + 3:f + 7] = math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)
        mujoco.mj_kinematics(self.model, self.data)

    def posed(self, group: ShapeGroup) -> Posed:
        """The world poses of a group's geoms after :meth:`pose`."""
        ids = list(group.ids)
        pos = self.data.geom_xpos[ids].copy()
        quat = np.empty((len(ids), 4))
        wxyz = np.empty(4)
        for row, mat in enumerate(self.data.geom_xmat[ids]):
            mujoco.mju_mat2Quat(wxyz, mat)
            quat[row] = wxyz[1], wxyz[2], wxyz[3], wxyz[0]
        return Posed(pos, quat)

    def flange(self) -> Array:
        """The flange site's world position after :meth:`pose` (m)."""
        return np.asarray(self.data.site_xpos[self._flange], dtype=np.float64).copy()
