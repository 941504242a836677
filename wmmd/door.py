"""The door of the open-door task in the simulation: placed at each task start, grasped and
released at the task's phases (docs/tracking.md, "The door").

Simulation only: a cycle hook of the application (control thread, between two reads) that
tells the MuJoCo driver where the door stands and when the gripper holds its handle. The
driver interface has no gripper; neither the controller nor its model knows of the door.

The door opens in the task's last arm run, points 5 → 7 of Table 1: the platform stands at
point 5, then turns 90° left in place while the arm holds the tool nearly still, so the
planned flange runs on a circle about the platform's axle (radius 0.534 m, within 0.03 mm)
and 50 mm down. The hinge axis is that circle's vertical axis, the handle where the flange
is at point 5; the handle is a vertical bar the grip slides on, so the drop is free.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from drivers.base import FloatArray, Pose2D
from drivers.mujoco import MujocoDriver
from wmmd.daemon import Daemon
from wmmd.plan.open_door import OpenDoorTrajectory
from wmmd.states import DaemonState

logger = logging.getLogger(__name__)

GRASP_POINT = 5
"""Table 1's point (1-based) at which the gripper closes on the handle."""
RELEASE_POINT = 7
"""Table 1's point at which it lets go: the end of the pull."""
FIT_SAMPLES = 64
"""Samples of the planned flange path between the two points for the hinge's fit."""


@dataclass(frozen=True, slots=True)
class DoorPlacement:
    """Where the plan puts the door, in the task's odometry frame: hinge axis (x, y, m),
    the handle's direction from it (rad, ccw) and distance (m) at the grasp, its height
    (m), and the angle the pull opens the door to (rad)."""

    hinge: tuple[float, float]
    heading: float
    radius: float
    handle_z: float
    final_angle: float

    def in_world(self, odometry: Pose2D, true: Pose2D) -> DoorPlacement:
        """The placement moved from the odometry frame into the world, the platform
        standing at ``odometry`` there and at ``true`` in the world."""
        turn = true.theta - odometry.theta
        c, s = math.cos(turn), math.sin(turn)
        dx, dy = self.hinge[0] - odometry.x, self.hinge[1] - odometry.y
        hinge = (true.x + c * dx - s * dy, true.y + s * dx + c * dy)
        return DoorPlacement(hinge, self.heading + turn, self.radius, self.handle_z,
                             self.final_angle)


def door_placement(traj: OpenDoorTrajectory) -> DoorPlacement:
    """The door the planned pull opens: the vertical axis of the circle best fitting the
    flange's planned path from :data:`GRASP_POINT` to :data:`RELEASE_POINT` (least
    squares), the handle where the flange is at the grasp."""
    keys = traj.key_times
    times = np.linspace(keys[GRASP_POINT - 1], keys[RELEASE_POINT - 1], FIT_SAMPLES)
    path = np.array([traj.flange_world_reference(float(t))[:3, 3] for t in times])
    x, y = path[:, 0], path[:, 1]
    a = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    cx, cy, _ = np.linalg.lstsq(a, x * x + y * y, rcond=None)[0]
    angles = np.unwrap(np.arctan2(y - cy, x - cx))
    radius = float(np.mean(np.hypot(x - cx, y - cy)))
    return DoorPlacement((float(cx), float(cy)), float(angles[0]), radius, float(path[0, 2]),
                         float(angles[-1] - angles[0]))


class DoorScene:
    """Cycle hook: at each start of an open-door trajectory the door is put, closed, where
    its plan says (from the platform's true pose and odometry then), as soon as the
    gripper has let go of the last lap's (:data:`drivers.mujoco.RELEASE_S`); the grasp
    engages at the first cycle boundary at or after :data:`GRASP_POINT`'s time and starts
    releasing at :data:`RELEASE_POINT`'s, or when the task ends otherwise."""

    def __init__(self, daemon: Daemon, driver: MujocoDriver) -> None:
        self.daemon = daemon
        self.driver = driver
        self.placement: DoorPlacement | None = None
        """The present lap's door, in the world (None before the first open-door task)."""
        self._traj: OpenDoorTrajectory | None = None
        self.trajectory_keys: FloatArray = np.zeros(0)
        """The present lap's key times (s of trajectory time, Table 1's points)."""
        self._pending: DoorPlacement | None = None
        self._fitted: dict[int, tuple[object, DoorPlacement]] = {}
        self._grasped = self._done = False

    def __call__(self) -> None:
        daemon = self.daemon
        traj = daemon.trajectory
        if not isinstance(traj, OpenDoorTrajectory) or daemon.state is not DaemonState.RUNNING:
            self._release()
            return
        if traj is not self._traj:
            self._plan(traj)
        if self._pending is not None and not self.driver.releasing:
            self._place(self._pending)
        if self._done or self._pending is not None:
            return
        t = daemon.trajectory_time
        if not self._grasped and t >= self.trajectory_keys[GRASP_POINT - 1]:
            self.driver.grasp()
            self._grasped = True
        elif self._grasped and t >= self.trajectory_keys[RELEASE_POINT - 1]:
            self._release()
            self._done = True

    def _plan(self, traj: OpenDoorTrajectory) -> None:
        """Where this trajectory's door stands in the world, from the platform's pose now."""
        snap = self.daemon.last_snapshot
        if snap is None:
            return
        self._release()
        self._traj, self.trajectory_keys, self._done = traj, traj.key_times, False
        self._pending = self._placement(traj).in_world(snap.odometry,
                                                       snap.true_pose or snap.odometry)

    def _placement(self, traj: OpenDoorTrajectory) -> DoorPlacement:
        """``traj``'s door in its odometry frame: fitted once per plan (about 3 ms) in the
        frame of the platform at point 1, then only moved to where this start put it."""
        start = Pose2D(*traj.base_pose(traj.task_start))
        plan, task_frame = self._fitted.get(id(traj.plan), (None, None))
        if plan is not traj.plan or task_frame is None:
            task_frame = door_placement(traj).in_world(start, Pose2D())
            self._fitted[id(traj.plan)] = (traj.plan, task_frame)
        return task_frame.in_world(Pose2D(), start)

    def _place(self, here: DoorPlacement) -> None:
        """Put the door there, once the gripper has let go of the last lap's."""
        self.driver.place_door(here.hinge, here.heading, here.radius, here.handle_z)
        self.placement, self._pending = here, None

    def _release(self) -> None:
        if self._grasped:
            self.driver.release()
            self._grasped = False
