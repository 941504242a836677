"""Interpolants of the open-door task: Hermite cubic positions, SQUAD orientations, rest-to-rest
B-splines, and a piecewise-polynomial table that samples many of them cheaply.

Positions and orientations are interpolated over a path parameter ``u`` with one unit per
segment (key point ``k`` at ``u = k``); a rest-to-rest timing law maps time onto ``u``.
Quaternions are scalar-last ``(x, y, z, w)`` as in :mod:`scipy.spatial.transform`.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.interpolate import BSpline, CubicHermiteSpline, make_interp_spline
from scipy.spatial.transform import Rotation

from drivers.base import FloatArray

logger = logging.getLogger(__name__)


MATRIX_NDIM = 2
"""Dimensions of an array of row vectors (n × d): key points, key poses."""
MIN_KEYS = 2
"""Key points an interpolant needs at least: one segment."""
SMALL_ARC = 1e-12
"""rad: quaternion log and exp of arcs (half-angles) below this take their limit, scale 1."""
BREAK_TOL = 1e-12
"""s: break points of a table closer than this are one."""


def hermite_path(points: FloatArray) -> CubicHermiteSpline:
    """Hermite cubic through ``points`` (n × d) at ``u = 0 … n-1``, C¹.

    Tangents are finite differences of the neighbours (central inside, one-sided at the
    ends), the uniform Catmull-Rom choice."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != MATRIX_NDIM or points.shape[0] < MIN_KEYS:
        raise ValueError(f"need at least two points of shape (n, d), not {points.shape}")
    u = np.arange(points.shape[0], dtype=np.float64)
    return CubicHermiteSpline(u, points, np.gradient(points, axis=0))


def _qmul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product of scalar-last quaternions, broadcast over leading axes."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


_CONJ = np.array([-1.0, -1.0, -1.0, 1.0])
MIN_REST_DEGREE = 5
"""The lowest degree of a rest-to-rest spline: a quintic, at rest in velocity and
acceleration."""


def _qconj(q: FloatArray) -> FloatArray:
    return np.asarray(q * _CONJ, dtype=np.float64)


def _qlog(q: FloatArray) -> FloatArray:
    """Logarithm of unit quaternions: the vector ``θ/2 · axis`` (shortest arc)."""
    q = np.where(q[..., 3:] < 0.0, -q, q)
    vec = q[..., :3]
    s = np.linalg.norm(vec, axis=-1, keepdims=True)
    half = np.arctan2(s, q[..., 3:])
    scale = np.where(s > SMALL_ARC, half / np.maximum(s, 1e-300), 1.0)
    return np.asarray(vec * scale, dtype=np.float64)


def _qexp(v: FloatArray) -> FloatArray:
    """Exponential of pure quaternions ``v`` (the inverse of :func:`_qlog`)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    sinc = np.where(n > SMALL_ARC, np.sin(n) / np.maximum(n, 1e-300), 1.0)
    return np.concatenate([v * sinc, np.cos(n)], axis=-1)


def _slerp(a: FloatArray, b: FloatArray, h: FloatArray) -> FloatArray:
    """Spherical linear interpolation from ``a`` (h = 0) to ``b`` (h = 1)."""
    return _qmul(a, _qexp(h[..., None] * _qlog(_qmul(_qconj(a), b))))


class Squad:
    """Spherical spline quaternion interpolation (Shoemake) through key orientations.

    Key ``k`` sits at ``u = k``; the curve is C¹ in ``u`` (uniform spacing) and its inner
    control points are ``s_k = q_k·exp(−(log(q_k⁻¹q_{k+1}) + log(q_k⁻¹q_{k−1}))/4)``, with
    ``s = q`` at both ends."""

    def __init__(self, keys: Rotation) -> None:
        q = np.array(keys.as_quat(), dtype=np.float64).reshape(-1, 4)
        if q.shape[0] < MIN_KEYS:
            raise ValueError("SQUAD needs at least two key orientations")
        for k in range(1, q.shape[0]):  # one hemisphere: the shortest arc between keys
            if np.dot(q[k], q[k - 1]) < 0.0:
                q[k] = -q[k]
        s = q.copy()
        for k in range(1, q.shape[0] - 1):
            inv = _qconj(q[k])
            tangent = _qlog(_qmul(inv, q[k + 1])) + _qlog(_qmul(inv, q[k - 1]))
            s[k] = _qmul(q[k], _qexp(-0.25 * tangent))
        self.keys = q
        self._s = s
        # Arcs of the two inner slerps of every segment, as logarithms (precomputed).
        self._arc_q = _qlog(_qmul(_qconj(q[:-1]), q[1:]))
        self._arc_s = _qlog(_qmul(_qconj(s[:-1]), s[1:]))
        self._eigen = [(pin.Quaternion(a), pin.Quaternion(b)) for a, b in zip(q, s, strict=True)]

    @property
    def segments(self) -> int:
        """Number of segments (keys − 1)."""
        return int(self.keys.shape[0] - 1)

    def quat(self, u: float | FloatArray) -> FloatArray:
        """Unit quaternions at path parameter(s) ``u`` (clamped to ``[0, segments]``)."""
        u_arr = np.clip(np.asarray(u, dtype=np.float64), 0.0, float(self.segments))
        k = np.minimum(np.floor(u_arr).astype(np.intp), self.segments - 1)
        h = (u_arr - k)[..., None]
        inner_q = _qmul(self.keys[k], _qexp(h * self._arc_q[k]))
        inner_s = _qmul(self._s[k], _qexp(h * self._arc_s[k]))
        out = _slerp(inner_q, inner_s, 2.0 * h[..., 0] * (1.0 - h[..., 0]))
        return np.asarray(out / np.linalg.norm(out, axis=-1, keepdims=True), dtype=np.float64)

    def matrix(self, u: float) -> FloatArray:
        """Rotation matrix at one ``u``: the same curve by Eigen's slerp, a few µs."""
        u = min(max(u, 0.0), float(self.segments))
        k = min(int(u), self.segments - 1)
        h = u - k
        (q0, s0), (q1, s1) = self._eigen[k], self._eigen[k + 1]
        outer = q0.slerp(h, q1).slerp(2.0 * h * (1.0 - h), s0.slerp(h, s1))
        return np.asarray(outer.toRotationMatrix(), dtype=np.float64)

    def __call__(self, u: float | FloatArray) -> Rotation:
        """Orientation(s) at ``u``."""
        return Rotation.from_quat(self.quat(u))


def rest_to_rest(t: FloatArray, y: FloatArray, degree: int = 7) -> BSpline:
    """Interpolating B-spline through ``(t_i, y_i)`` that starts and ends at rest.

    Degree ``k`` (odd, ≥ 5) is C^(k−1) inside; derivatives 1 … (k−1)/2 are zero at both ends:
    velocity and acceleration for a quintic, also jerk for the default septic, so that the
    jerk stays continuous into a standstill before or after."""
    if degree < MIN_REST_DEGREE or degree % 2 == 0:
        raise ValueError(f"degree must be odd and at least 5, not {degree}")
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if t.ndim != 1 or t.size < MIN_KEYS or np.any(np.diff(t) <= 0.0):
        raise ValueError("times must be strictly increasing, at least two")
    zero = np.zeros(y.shape[1:])
    bc = [(order, zero) for order in range(1, (degree - 1) // 2 + 1)]
    return make_interp_spline(t, y, k=degree, bc_type=(bc, bc))


@dataclass(frozen=True, slots=True)
class Piece:
    """A function of time on ``[t0, t1]`` s: ``f(t, nu)`` is its ``nu``-th derivative, a
    vector of the table's columns (degree at most the table's)."""

    t0: float
    t1: float
    f: Callable[[float, int], FloatArray]
    breaks: tuple[float, ...] = ()
    """Interior points where the polynomial pieces of ``f`` change."""


def constant_piece(t0: float, t1: float, value: FloatArray) -> Piece:
    """``value`` held over ``[t0, t1]``."""
    value = np.asarray(value, dtype=np.float64).copy()
    zero = np.zeros_like(value)
    return Piece(t0, t1, lambda _t, nu: value if nu == 0 else zero)


def spline_piece(spline: BSpline, offset: FloatArray | None = None,
                 scale: FloatArray | None = None) -> Piece:
    """The B-spline ``offset + scale · spline(t)`` over its own knot span (``spline`` scalar
    when ``scale`` maps it onto columns, else vector-valued)."""
    knots = np.unique(spline.t)
    t0, t1 = float(knots[0]), float(knots[-1])
    if scale is None:
        def f(t: float, nu: int) -> FloatArray:
            return np.asarray(spline(t, nu), dtype=np.float64)
    else:
        sc = np.asarray(scale, dtype=np.float64)
        off = np.zeros_like(sc) if offset is None else np.asarray(offset, dtype=np.float64)

        def f(t: float, nu: int) -> FloatArray:
            return (off if nu == 0 else 0.0) + sc * float(spline(t, nu))
    return Piece(t0, t1, f, tuple(float(k) for k in knots[1:-1]))


class PiecewisePolynomial:
    """Position, velocity and acceleration of many columns from one table of local
    polynomials (ascending powers of ``t − breaks[j]``); one bisection and three small
    dot products per sample. Time is clamped to ``[breaks[0], breaks[-1]]``."""

    def __init__(self, breaks: FloatArray, coefficients: FloatArray) -> None:
        self.breaks = np.asarray(breaks, dtype=np.float64)
        c = np.asarray(coefficients, dtype=np.float64)  # (intervals, degree + 1, columns)
        degree = c.shape[1] - 1
        p = np.arange(degree + 1, dtype=np.float64)
        self._c = c
        self._d1 = c[:, 1:] * p[1:, None]
        self._d2 = c[:, 2:] * (p[2:] * p[1:-1])[:, None]
        self._d3 = c[:, 3:] * (p[3:] * p[2:-1] * p[1:-2])[:, None]
        self._exp = p
        self._starts = self.breaks[:-1].tolist()
        self.t0 = float(self.breaks[0])
        self.t1 = float(self.breaks[-1])

    def transformed(self, matrix: FloatArray, offset: FloatArray) -> PiecewisePolynomial:
        """The table of ``matrix @ columns + offset`` (an affine map of the columns)."""
        c = self._c @ np.asarray(matrix, dtype=np.float64).T
        c[:, 0] += offset
        return PiecewisePolynomial(self.breaks, c)

    @property
    def columns(self) -> int:
        """Number of columns (coordinates)."""
        return int(self._c.shape[2])

    def _locate(self, t: float) -> tuple[int, FloatArray]:
        t = min(max(t, self.t0), self.t1)
        j = max(bisect.bisect_right(self._starts, t) - 1, 0)
        return j, (t - self._starts[j]) ** self._exp

    def __call__(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Value, first and second time derivative of every column at ``t`` s."""
        j, pw = self._locate(t)
        return pw @ self._c[j], pw[:-1] @ self._d1[j], pw[:-2] @ self._d2[j]

    def evaluate(self, t: FloatArray, nu: int) -> FloatArray:
        """The ``nu``-th derivative (0 … 3) of every column at times ``t`` (len(t) × columns),
        vectorised, for checks and figures."""
        t = np.clip(np.asarray(t, dtype=np.float64), self.t0, self.t1)
        j = np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0, len(self._starts) - 1)
        table = (self._c, self._d1, self._d2, self._d3)[nu]
        pw = (t - self.breaks[j])[:, None] ** self._exp[None, : table.shape[1]]
        return np.asarray(np.einsum("np,npc->nc", pw, table[j]), dtype=np.float64)


def tabulate(groups: Sequence[Sequence[Piece]], degree: int) -> PiecewisePolynomial:
    """One table over the columns of every group, each group a contiguous sequence of pieces
    covering the same time span. Coefficients are the Taylor coefficients of each piece at
    the left end of each interval of the union of all break points."""
    spans = {(g[0].t0, g[-1].t1) for g in groups}
    if len(spans) != 1:
        raise ValueError(f"groups cover different spans: {sorted(spans)}")
    points = {p.t0 for g in groups for p in g} | {g[-1].t1 for g in groups}
    points |= {b for g in groups for p in g for b in p.breaks}
    breaks = np.array(sorted(points))
    breaks = breaks[np.concatenate([[True], np.diff(breaks) > BREAK_TOL])]
    factorial = np.array([math.factorial(m) for m in range(degree + 1)], dtype=np.float64)
    blocks = []
    for group in groups:
        ends = [p.t1 for p in group]
        rows = []
        for j in range(breaks.size - 1):
            mid = 0.5 * (breaks[j] + breaks[j + 1])
            piece = group[min(bisect.bisect_left(ends, mid), len(group) - 1)]
            rows.append([piece.f(float(breaks[j]), m) for m in range(degree + 1)])
        blocks.append(np.asarray(rows, dtype=np.float64) / factorial[None, :, None])
    return PiecewisePolynomial(breaks, np.concatenate(blocks, axis=2))
