"""Interpolants of the open-door planner: Hermite cubic, SQUAD, rest-to-rest B-splines and the
piecewise-polynomial table, checked numerically."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wmmd.plan.splines import (
    PiecewisePolynomial,
    Squad,
    constant_piece,
    hermite_path,
    rest_to_rest,
    spline_piece,
    tabulate,
)

EPS = 1e-6
POINTS = np.array([[12.49, -536.72, 324.80], [31.20, -536.39, 287.45],
                   [49.90, -533.58, 259.47], [52.95, -533.58, 233.53],
                   [63.30, -533.58, 209.41]]) * 1e-3  # Table 1, m
EULER = np.array([[280.40, 151.16, 13.90], [284.50, 155.01, 16.25], [288.58, 157.87, 18.52],
                  [316.94, 149.67, 46.74], [331.59, 137.63, 61.25]])  # Table 1, deg


def _jump(f, x: float, nu: int) -> float:
    """|f^(nu)(x + ε) − f^(nu)(x − ε)| from evaluations just either side of ``x``."""
    return float(np.max(np.abs(f(x + EPS, nu) - f(x - EPS, nu))))


def _continuous(f, x: float, nu: int, span: tuple[float, float]) -> bool:
    """Whether f^(nu) is continuous at ``x``: its change across ±ε is no more than the next
    derivative's largest magnitude on ``span`` allows (2ε·max|f^(nu+1)|, with slack)."""
    bound = np.max(np.abs(f(np.linspace(*span, 2001), nu + 1)))
    return bool(_jump(f, x, nu) <= 2.5 * EPS * bound + 1e-10)


def test_hermite_hits_every_point_and_is_c1():
    h = hermite_path(POINTS)
    np.testing.assert_allclose(h(np.arange(len(POINTS))), POINTS, atol=1e-15)
    for k in range(1, len(POINTS) - 1):
        assert _continuous(h, k, 0, (0, 4)) and _continuous(h, k, 1, (0, 4))
        # the first derivative is the derivative: central difference of the values
        fd = (h(k + 1e-5) - h(k - 1e-5)) / 2e-5
        np.testing.assert_allclose(fd, h(k, 1), atol=1e-7)
    # cubic, C¹ only: the curvature does jump at an inner point (order stated is 1)
    assert not all(_continuous(h, k, 2, (0, 4)) for k in range(1, 4))


def test_hermite_tangents_are_neighbour_differences():
    h = hermite_path(POINTS)
    np.testing.assert_allclose(h(2, 1), 0.5 * (POINTS[3] - POINTS[1]), atol=1e-14)
    np.testing.assert_allclose(h(0, 1), POINTS[1] - POINTS[0], atol=1e-14)


@pytest.mark.parametrize("degree", [5, 7, 9])
def test_rest_to_rest_hits_points_rests_at_ends_and_is_smooth(degree):
    t = np.array([0.0, 1.5, 2.5, 4.0, 6.0])
    y = np.column_stack([np.array([0.0, 0.4, 0.5, 0.2, 0.9]), np.array([1.0, 2.0, 2.0, 2.5, 3.0])])
    b = rest_to_rest(t, y, degree)
    np.testing.assert_allclose(b(t), y, atol=1e-12)
    rest = (degree - 1) // 2
    for end in (t[0], t[-1]):
        for nu in range(1, rest + 1):
            np.testing.assert_allclose(b(end, nu), 0.0, atol=1e-9)
    for knot in t[1:-1]:
        for nu in range(degree):  # C^(k-1): value … (k−1)-th derivative continuous
            assert _continuous(b, knot, nu, (0, 6)), (knot, nu)
        assert not _continuous(b, knot, degree, (0, 6))  # and no further
    # velocity is the derivative of position (finite differences of values)
    tt = np.linspace(0.1, 5.9, 50)
    np.testing.assert_allclose((b(tt + 1e-6) - b(tt - 1e-6)) / 2e-6, b(tt, 1), atol=1e-6)


def test_rest_to_rest_of_two_points_is_the_septic_smoothstep():
    b = rest_to_rest(np.array([0.0, 4.0]), np.array([0.0, 1.0]))
    tau = np.linspace(0, 1, 11)
    smooth = 35 * tau**4 - 84 * tau**5 + 70 * tau**6 - 20 * tau**7
    np.testing.assert_allclose(b(4 * tau), smooth, atol=1e-12)
    assert b(2.0, 1) == pytest.approx(35 / 16 / 4)  # peak rate at the middle


def test_rest_to_rest_refuses_bad_input():
    with pytest.raises(ValueError, match="odd"):
        rest_to_rest(np.array([0.0, 1.0]), np.array([0.0, 1.0]), degree=6)
    with pytest.raises(ValueError, match="increasing"):
        rest_to_rest(np.array([0.0, 0.0]), np.array([0.0, 1.0]))


def _keys() -> Rotation:
    return Rotation.from_euler("ZYZ", EULER, degrees=True)


def test_squad_on_unit_sphere_and_through_keys():
    keys = _keys()
    s = Squad(keys)
    u = np.linspace(0, s.segments, 2001)
    q = s.quat(u)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    at_keys = Rotation.from_quat(s.quat(np.arange(len(keys), dtype=float)))
    np.testing.assert_allclose((at_keys.inv() * keys).magnitude(), 0.0, atol=1e-12)


def test_squad_is_c1_at_inner_keys():
    s = Squad(_keys())
    h = 1e-5

    def omega(u: float):  # angular rate (rad per unit u) by finite differences
        r0, r1 = Rotation.from_quat(s.quat(u - h / 2)), Rotation.from_quat(s.quat(u + h / 2))
        return (r0.inv() * r1).as_rotvec() / h

    for k in range(1, s.segments):
        left, right = omega(k - 2 * h), omega(k + 2 * h)
        assert np.linalg.norm(left - right) < 1e-3 * max(float(np.linalg.norm(left)), 1e-3), k
    # the orientation does turn at the keys (the test is not vacuous)
    assert np.linalg.norm(omega(2.0)) > 0.05


def test_squad_scalar_matrix_matches_vectorised_curve():
    s = Squad(_keys())
    for u in np.linspace(0, s.segments, 37):
        np.testing.assert_allclose(s.matrix(float(u)), s(u).as_matrix(), atol=1e-12)


def test_table_reproduces_its_pieces():
    a = rest_to_rest(np.array([1.0, 2.0, 4.0]), np.array([[0.0, 1.0], [0.5, 0.0], [1.0, 2.0]]))
    pieces = [constant_piece(0.0, 1.0, np.array([0.0, 1.0])), spline_piece(a),
              constant_piece(4.0, 5.0, np.array([1.0, 2.0]))]
    b = rest_to_rest(np.array([0.0, 5.0]), np.array([0.0, 3.0]))
    other = [spline_piece(b, np.array([1.0]), np.array([2.0]))]
    table = tabulate([pieces, other], degree=7)
    assert isinstance(table, PiecewisePolynomial) and table.columns == 3
    for t in np.linspace(0.0, 5.0, 41):
        q, v, acc = table(float(t))
        if 1.0 <= t <= 4.0:
            np.testing.assert_allclose(q[:2], a(t), atol=1e-10)
            np.testing.assert_allclose(v[:2], a(t, 1), atol=1e-9)
            np.testing.assert_allclose(acc[:2], a(t, 2), atol=1e-8)
        np.testing.assert_allclose(q[2], 1.0 + 2.0 * b(t), atol=1e-10)
        np.testing.assert_allclose(acc[2], 2.0 * b(t, 2), atol=1e-8)
    ts = np.linspace(0.0, 5.0, 9)
    np.testing.assert_allclose(table.evaluate(ts, 1), np.array([table(t)[1] for t in ts]),
                               atol=1e-12)
    q_end, v_end, _ = table(7.0)  # clamped beyond the end: holds, at rest
    np.testing.assert_allclose(q_end, [1.0, 2.0, 7.0], atol=1e-10)
    np.testing.assert_allclose(v_end, 0.0, atol=1e-10)


def test_affine_map_of_a_table():
    b = rest_to_rest(np.array([0.0, 1.0, 3.0]), np.array([[0.0, 1.0], [0.4, 0.0], [1.0, 2.0]]))
    table = tabulate([[spline_piece(b)]], degree=7)
    matrix, offset = np.array([[0.0, -1.0], [1.0, 0.0]]), np.array([5.0, 6.0])
    moved = table.transformed(matrix, offset)
    for t in (0.0, 0.7, 2.2, 3.0):
        (q, v, a), (q2, v2, a2) = table(t), moved(t)
        np.testing.assert_allclose(q2, matrix @ q + offset, atol=1e-12)
        np.testing.assert_allclose(v2, matrix @ v, atol=1e-12)
        np.testing.assert_allclose(a2, matrix @ a, atol=1e-12)
