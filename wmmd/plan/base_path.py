"""The platform's path: rotate-in-place and straight-drive segments of a differential drive,
turned into wheel angle, rate and acceleration references and the base pose over time.

Poses are ``(x, y, θ)`` in m and rad, θ counter-clockwise (as odometry, drivers.base.Pose2D).
Wheel angles are rad, positive rolling forward. Consecutive key poses that neither only turn
nor only move along the heading break the nonholonomic constraint and are refused.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from drivers.base import BaseGeometry, FloatArray, JointRole
from wmmd.plan.moves import PlanningError
from wmmd.plan.splines import (
    MATRIX_NDIM,
    MIN_KEYS,
    Piece,
    PiecewisePolynomial,
    constant_piece,
    rest_to_rest,
    spline_piece,
    tabulate,
)

logger = logging.getLogger(__name__)

BASE_COLUMNS: tuple[str, ...] = ("x", "y", "theta", JointRole.WHEEL_LEFT.value,
                                 JointRole.WHEEL_RIGHT.value)
"""Columns of the base pieces: pose (m, m, rad) then the drive wheels' angles (rad)."""
POSE_COLUMNS = 3
"""The first columns of the base pieces: the pose (x, y, θ)."""
POSITION_TOL = 1e-4
"""m: key positions closer than this are the same place; largest accepted sideways offset."""
HEADING_TOL = 1e-3
"""rad: key headings closer than this are the same heading."""

Kind = Literal["hold", "rotate", "drive"]


@dataclass(frozen=True, slots=True)
class Primitive:
    """A run of segments of one kind and direction, from key point ``first`` to ``last``
    (indices), with the signed progress at each of its points (rad turned or m driven)."""

    kind: Kind
    first: int
    last: int
    progress: tuple[float, ...]


def wheel_rates(v: float, omega: float, geometry: BaseGeometry) -> tuple[float, float]:
    """Left and right wheel rates (rad/s) of a forward speed ``v`` (m/s) and yaw rate
    ``omega`` (rad/s, counter-clockwise)."""
    half = 0.5 * geometry.track * omega
    return (v - half) / geometry.wheel_radius, (v + half) / geometry.wheel_radius


def _segment(poses: FloatArray, k: int) -> tuple[Kind, float]:
    """Kind and signed length of the segment from key pose ``k`` to ``k + 1``."""
    (x0, y0, th0), (x1, y1, th1) = poses[k], poses[k + 1]
    dx, dy, dth = x1 - x0, y1 - y0, th1 - th0
    moved = float(np.hypot(dx, dy))
    turned = abs(dth) > HEADING_TOL
    if moved <= POSITION_TOL:
        return ("rotate", dth) if turned else ("hold", 0.0)
    where = f"base, points {k + 1}→{k + 2}"
    if turned:
        raise PlanningError(
            f"{where}: the platform would move {moved * 1e3:.1f} mm while turning "
            f"{np.degrees(dth):.2f}°; a differential drive turns in place or drives straight")
    along = dx * np.cos(th0) + dy * np.sin(th0)
    lateral = -dx * np.sin(th0) + dy * np.cos(th0)
    if abs(lateral) > POSITION_TOL:
        raise PlanningError(
            f"{where}: point {k + 2} lies {lateral * 1e3:.1f} mm sideways of the heading "
            f"{np.degrees(th0):.2f}° (ccw) at point {k + 1}; a differential drive cannot "
            "move sideways (is θ_B's sign convention right?)")
    return "drive", float(along)


def primitives(poses: FloatArray) -> list[Primitive]:
    """Group the segments between key ``poses`` (n × 3) into runs of one kind and direction.

    Raises :class:`PlanningError` naming the points of a segment a differential drive
    cannot follow."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != MATRIX_NDIM or poses.shape[1] != POSE_COLUMNS or poses.shape[0] < MIN_KEYS:
        raise PlanningError(f"base: need at least two poses (x, y, θ), got {poses.shape}")
    runs: list[Primitive] = []
    for k in range(poses.shape[0] - 1):
        kind, length = _segment(poses, k)
        last = runs[-1] if runs else None
        same = (last is not None and last.kind == kind
                and np.sign(length) == np.sign(last.progress[-1]))
        if same and last is not None:
            runs[-1] = Primitive(kind, last.first, k + 1, (*last.progress,
                                                           last.progress[-1] + length))
        else:
            runs.append(Primitive(kind, k, k + 1, (0.0, length)))
    return runs


def _check_monotone(spline_rate: FloatArray, run: Primitive, times: FloatArray) -> None:
    direction = np.sign(run.progress[-1])
    if np.min(direction * spline_rate) < -1e-9 * max(1.0, float(np.max(abs(spline_rate)))):
        raise PlanningError(
            f"base, points {run.first + 1}→{run.last + 1}: with the segment times "
            f"{np.diff(times[run.first:run.last + 1]).tolist()} s the platform would reverse "
            "along its path; make the durations more even")


def base_pieces(poses: FloatArray, times: FloatArray, geometry: BaseGeometry,
                wheels: tuple[float, float] = (0.0, 0.0), degree: int = 7) -> list[Piece]:
    """Pieces over the columns :data:`BASE_COLUMNS` passing key pose ``k`` at ``times[k]`` s,
    starting with the wheels at ``wheels`` (rad).

    Each run's progress is a rest-to-rest B-spline of ``degree`` through its key points; the
    pose and wheel angles are affine in it, so the lateral velocity is zero by construction."""
    poses = np.asarray(poses, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    r, b = geometry.wheel_radius, geometry.track
    state = np.array([*poses[0], *wheels], dtype=np.float64)
    pieces: list[Piece] = []
    for run in primitives(poses):
        t = times[run.first:run.last + 1]
        if run.kind == "hold":
            pieces.append(constant_piece(float(t[0]), float(t[-1]), state))
            continue
        th = state[2]
        scale = (np.array([0.0, 0.0, 1.0, -0.5 * b / r, 0.5 * b / r]) if run.kind == "rotate"
                 else np.array([np.cos(th), np.sin(th), 0.0, 1.0 / r, 1.0 / r]))
        spline = rest_to_rest(t, np.array(run.progress), degree)
        _check_monotone(spline(np.linspace(t[0], t[-1], 64 * t.size), 1), run, times)
        pieces.append(spline_piece(spline, state.copy(), scale))
        state = state + scale * run.progress[-1]
        logger.debug("base %s points %d→%d: %.4f over %.2f s", run.kind, run.first + 1,
                     run.last + 1, run.progress[-1], t[-1] - t[0])
    return pieces


class BasePath:
    """The platform reference over time: pose, twist and wheel references."""

    def __init__(self, table: PiecewisePolynomial) -> None:
        if table.columns != len(BASE_COLUMNS):
            raise ValueError(f"a base table has {len(BASE_COLUMNS)} columns")
        self.table = table

    @classmethod
    def plan(cls, poses: FloatArray, times: FloatArray, geometry: BaseGeometry,
             degree: int = 7) -> BasePath:
        """Plan through key ``poses`` (n × 3: m, m, rad ccw) at ``times`` (s)."""
        return cls(tabulate([base_pieces(poses, times, geometry, degree=degree)], degree))

    @property
    def duration(self) -> float:
        """s from the first key pose to the last."""
        return self.table.t1 - self.table.t0

    def pose(self, t: float) -> tuple[float, float, float]:
        """``(x, y, θ)`` in m, m, rad at ``t`` s."""
        q, _, _ = self.table(t)
        return float(q[0]), float(q[1]), float(q[2])

    def twist(self, t: float) -> tuple[float, float]:
        """Forward speed (m/s) and yaw rate (rad/s, ccw) at ``t`` s."""
        q, v, _ = self.table(t)
        return float(v[0] * np.cos(q[2]) + v[1] * np.sin(q[2])), float(v[2])

    def wheels(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Wheel angles (rad), rates (rad/s) and accelerations (rad/s²), left then right."""
        q, v, a = self.table(t)
        return q[3:5], v[3:5], a[3:5]
