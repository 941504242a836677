"""The flange's error in the world split into the part odometry sees and the part it does not.

Three platform poses per cycle: the plan's, the odometry's (what the controller sees) and
the simulator's true one. ``odom_vs_plan`` is the platform's tracking error as the
controller measures it (the part whole-body compensation can hold the flange against);
``true_vs_odom`` is odometry's own error (wheel slip and scrub), which no controller on
odometry alone can see. The flange's world position is split likewise: from the odometry
pose and the measured arm against the planned flange, and true against that. Units m, rad.
"""

from __future__ import annotations

import logging

import numpy as np

from drivers.base import FloatArray

logger = logging.getLogger(__name__)

WORLD_KEYS = ("odom_vs_plan_pos_rms_m", "odom_vs_plan_heading_rms_rad", "true_vs_odom_pos_rms_m",
              "true_vs_odom_heading_rms_rad", "flange_odom_vs_plan_rms_m",
              "flange_true_vs_odom_rms_m")
"""The keys of :func:`world_metrics`, in its order."""


def position_rms(ref: FloatArray, real: FloatArray) -> float:
    """RMS (m) of the distance between two (n, k) arrays of positions, row by row."""
    d = np.asarray(real, dtype=np.float64) - np.asarray(ref, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))


def heading_rms(ref: FloatArray, real: FloatArray) -> float:
    """RMS (rad) of the heading difference, wrapped to (−π, π], of two (n,) arrays."""
    d = np.asarray(real, dtype=np.float64) - np.asarray(ref, dtype=np.float64)
    return float(np.sqrt(np.mean(np.arctan2(np.sin(d), np.cos(d)) ** 2)))


def world_metrics(pose_plan: FloatArray, pose_odom: FloatArray, pose_true: FloatArray,
                  flange_plan: FloatArray, flange_odom: FloatArray,
                  flange_true: FloatArray) -> dict[str, float]:
    """The two parts of the platform's and the flange's error over one lap: poses (n, 3) as
    (x, y, θ) in the odometry frame, flange positions (n, 3) in the world."""
    plan, odom, true = (np.asarray(p, dtype=np.float64) for p in (pose_plan, pose_odom,
                                                                 pose_true))
    values = (position_rms(plan[:, :2], odom[:, :2]), heading_rms(plan[:, 2], odom[:, 2]),
              position_rms(odom[:, :2], true[:, :2]), heading_rms(odom[:, 2], true[:, 2]),
              position_rms(flange_plan, flange_odom), position_rms(flange_odom, flange_true))
    return dict(zip(WORLD_KEYS, values, strict=True))
