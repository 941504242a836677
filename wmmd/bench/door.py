"""The door's figures per lap for ``wmmd bench tracking``: how far the pull opened it, the
peak force on the handle and the grasp constraint's largest residual (a rigid grasp would
make "the door opened" true by construction; the residual shows it was the arm's doing).

Sampled once per control period, after the period's last physics step (the driver's
:class:`drivers.mujoco.DoorState`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

from drivers.mujoco import DoorState
from wmmd.app import Application
from wmmd.door import DoorScene

logger = logging.getLogger(__name__)


@dataclass
class DoorLap:
    """The door's state at every cycle of one lap."""

    states: list[DoorState] = field(default_factory=list)


class DoorRecorder:
    """A cycle hook after the door's scene hook: records the door each cycle, and each
    lap's metrics when told the lap ended (:meth:`end_lap`)."""

    def __init__(self, scene: DoorScene) -> None:
        self.scene = scene
        self.lap = DoorLap()
        self.laps: list[dict[str, Any]] = []

    @classmethod
    def attach(cls, app: Application) -> DoorRecorder | None:
        """A recorder on ``app``'s door (None when its scene has no door)."""
        scene = next((h for h in app.cycle_hooks if isinstance(h, DoorScene)), None)
        if scene is None:
            return None
        recorder = cls(scene)
        app.cycle_hooks.append(recorder)
        return recorder

    def __call__(self) -> None:
        self.lap.states.append(self.scene.driver.door_state())

    def end_lap(self) -> None:
        """Close the present lap: its metrics to :attr:`laps`, a new lap started."""
        placement = self.scene.placement
        if placement is None:
            raise RuntimeError("the lap placed no door (no open-door task ran)")
        self.laps.append(door_metrics(self.lap, placement.final_angle,
                                      self.scene.driver.grasp_offset))
        self.lap = DoorLap()


def door_metrics(lap: DoorLap, final_angle: float, grasp_offset: float) -> dict[str, Any]:
    """One lap: the largest door angle reached (rad, °) against the task's final angle
    (rad), the peak force on the handle (N) and the largest residual of the grasp (m)
    while grasped, the number of grasped cycles, and how far the flange was from the
    handle when it grasped (``grasp_offset``, m)."""
    held = [s for s in lap.states if s.grasped]
    if not held:
        raise RuntimeError("the door was never grasped in the lap")
    angle = max(s.angle for s in lap.states)
    return {
        "angle_rad": angle,
        "angle_deg": math.degrees(angle),
        "final_angle_rad": final_angle,
        "peak_force_n": max(s.force for s in held),
        "max_residual_m": max(s.residual for s in held),
        "grasped_cycles": len(held),
        "grasp_offset_m": grasp_offset,
    }


def door_summary(laps: list[dict[str, Any]]) -> dict[str, Any]:
    """The per-lap metrics as lists per key (the bench's JSON), the final angle once."""
    out: dict[str, Any] = {k: [lap[k] for lap in laps] for k in (
        "angle_rad", "angle_deg", "peak_force_n", "max_residual_m", "grasped_cycles",
        "grasp_offset_m")}
    out["final_angle_rad"] = laps[-1]["final_angle_rad"]
    out["final_angle_deg"] = math.degrees(laps[-1]["final_angle_rad"])
    return out
