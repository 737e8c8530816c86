"""Reference curves: geometry of the fitted spline, and the projection's derivatives
(``dd/dp = n`` and the returned ``dtheta_r/dp``) against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from cilqr_agent.errors import ProblemError
from cilqr_agent.core.reference import ReferenceCurve, points_on_polyline, project

R_ARC = 50.0
CENTRE = np.array([0.0, R_ARC])


def straight_polyline():
    return np.array([[-20.0, -5.0], [180.0, 45.0]])  # heading atan2(50, 200)


def arc_polyline():
    """Counter-clockwise half circle of radius 50 m from the origin, heading 0 at the start."""
    t = np.linspace(0.0, np.pi, 181)
    return np.column_stack([R_ARC * np.sin(t), R_ARC - R_ARC * np.cos(t)])


def sine_polyline():
    x = np.linspace(0.0, 200.0, 101)
    return np.column_stack([x, 3.0 * np.sin(2 * np.pi * x / 100.0)])


POLYLINES = {"straight": straight_polyline, "arc": arc_polyline, "sine": sine_polyline}


def _proj(curve, p, s_guess=np.nan):
    return project(curve.s0, curve.h, curve.coef, float(p[0]), float(p[1]), float(s_guess))


def _points_near(curve, rng, n, max_offset):
    """Points within ``max_offset`` of the curve, away from its two ends (where the curvature jumps
    to the straight extensions)."""
    pts = []
    for _ in range(n):
        s = rng.uniform(curve.s0 + 5.0, curve.s_end - 5.0)
        th = curve.heading(s)
        normal = np.array([-np.sin(th), np.cos(th)])
        pts.append(curve.position(s) + rng.uniform(-max_offset, max_offset) * normal)
    return pts


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.parametrize("name", sorted(POLYLINES))
def test_projection_derivatives_match_finite_differences(name):
    """``dd/dp`` is the unit normal ``(-sin theta_r, cos theta_r)`` and ``dtheta_r/dp`` is what
    :func:`project` returns, both by central differences of the projection itself."""
    curve = ReferenceCurve.fit(POLYLINES[name]())
    rng = np.random.default_rng(11)
    eps = 1e-5
    for p in _points_near(curve, rng, 40, 6.0):
        s, d, th, gx, gy = _proj(curve, p)
        normal = np.array([-np.sin(th), np.cos(th)])
        dd_fd = np.empty(2)
        dth_fd = np.empty(2)
        for j in range(2):
            e = np.zeros(2)
            e[j] = eps
            plus, minus = _proj(curve, p + e, s), _proj(curve, p - e, s)
            dd_fd[j] = (plus[1] - minus[1]) / (2 * eps)
            dth_fd[j] = _wrap(plus[2] - minus[2]) / (2 * eps)
        np.testing.assert_allclose(normal, dd_fd, rtol=1e-6, atol=1e-7)
        scale = max(np.abs(dth_fd).max(), 1e-3)  # curvature-sized quantities
        np.testing.assert_allclose([gx, gy], dth_fd, rtol=1e-6, atol=1e-6 * scale)
        if name == "straight":
            assert gx == 0.0 and gy == 0.0


@pytest.mark.parametrize("name", sorted(POLYLINES))
def test_projection_is_the_closest_point(name):
    """``s*`` is stationary: the offset vector is normal to the tangent, ``|d|`` is the distance to
    ``c(s*)`` and no point of the curve sampled around ``s*`` is closer; a warm guess finds the same point."""
    curve = ReferenceCurve.fit(POLYLINES[name]())
    rng = np.random.default_rng(12)
    for p in _points_near(curve, rng, 30, 6.0):
        s, d, th, _, _ = _proj(curve, p)
        c = curve.position(s)
        tangent = np.array([np.cos(th), np.sin(th)])
        assert abs((p - c) @ tangent) < 1e-8
        assert abs(d) == pytest.approx(np.hypot(*(p - c)), abs=1e-9)
        grid = np.linspace(s - 3.0, s + 3.0, 601)
        dist = [np.hypot(*(p - curve.position(g))) for g in grid]
        assert min(dist) >= abs(d) - 1e-9
        s2, d2, th2, _, _ = _proj(curve, p, s + rng.uniform(-1.5, 1.5))
        assert s2 == pytest.approx(s, abs=1e-7) and d2 == pytest.approx(d, abs=1e-9)


def test_straight_reference_is_exact():
    """On a two-point polyline: ``s`` is the arc length from its first point, ``d`` the signed
    distance (left positive), ``theta_r`` its heading, and the curve continues straight beyond the ends."""
    P = straight_polyline()
    direction = (P[1] - P[0]) / np.hypot(*(P[1] - P[0]))
    normal = np.array([-direction[1], direction[0]])
    curve = ReferenceCurve.fit(P)
    rng = np.random.default_rng(13)
    for _ in range(50):
        s_true = rng.uniform(-30.0, 236.0)  # includes both straight extensions (up to 30 m)
        d_true = rng.uniform(-10.0, 10.0)
        p = P[0] + s_true * direction + d_true * normal
        s, d, th = curve.project(p)
        assert s == pytest.approx(s_true, abs=1e-9)
        assert d == pytest.approx(d_true, abs=1e-9)
        assert th == pytest.approx(np.arctan2(direction[1], direction[0]), abs=1e-12)


def test_arc_length_far_beyond_the_end_of_the_curve():
    curve = ReferenceCurve.fit([[0.0, 0.0], [100.0, 0.0]])  # h = 2 m
    s, d, th = curve.project([150.0, 2.0])
    assert (d, th) == (pytest.approx(2.0), pytest.approx(0.0))
    assert s == pytest.approx(150.0)


def test_arc_reference_matches_the_circle():
    """The fitted spline of a sampled circle: offset ``R - |p - centre|``, tangent heading and its
    derivative ``dtheta_r/dp = (-(y - cy), x - cx) / |p - centre|^2`` of the true circle."""
    curve = ReferenceCurve.fit(arc_polyline())
    assert curve.s_end - curve.s0 == pytest.approx(np.pi * R_ARC, rel=1e-5)
    rng = np.random.default_rng(14)
    for _ in range(50):
        phi = rng.uniform(0.2, np.pi - 0.2)
        r = R_ARC + rng.uniform(-8.0, 8.0)
        p = CENTRE + r * np.array([np.sin(phi), -np.cos(phi)])
        s, d, th, gx, gy = _proj(curve, p)
        assert d == pytest.approx(R_ARC - r, abs=1e-4)
        assert s == pytest.approx(R_ARC * phi, abs=1e-3)
        assert _wrap(th - phi) == pytest.approx(0.0, abs=1e-5)
        q = p - CENTRE
        np.testing.assert_allclose([gx, gy], np.array([-q[1], q[0]]) / (q @ q), rtol=1e-3, atol=1e-6)


def test_window_and_spacing():
    """``s_from, s_to`` cut the fitted window, measured along the polyline; ``spacing`` sets the knots."""
    curve = ReferenceCurve.fit([[0.0, 0.0], [100.0, 0.0]], s_from=20.0, s_to=60.0, spacing=2.0)
    assert curve.s0 == pytest.approx(20.0) and curve.s_end == pytest.approx(60.0)
    assert curve.h == pytest.approx(2.0)
    np.testing.assert_allclose(curve.position(35.0), [35.0, 0.0], atol=1e-12)
    fine = ReferenceCurve.fit(sine_polyline(), spacing=0.5)
    assert fine.h == pytest.approx(0.5, rel=0.01)


def test_window_at_the_tip_of_a_hairpin():
    """A lane that turns back on itself over 100 km, cut to a short window at its tip: the fine grid that
    measures the spline's arc length has two equal samples there (no arc between them), and the window
    widens to one knot spacing instead of giving a zero knot spacing (found by test_robustness)."""
    P = np.array([[100000.0, 0.0], [0.0, 2.0], [100000.0, 0.0]])
    s_tip = float(np.hypot(100000.0, 2.0))
    curve = ReferenceCurve.fit(P, s_from=s_tip - 20.0, s_to=s_tip + 22.4, spacing=2.0)
    assert curve.h > 0 and np.all(np.isfinite(curve.coef))
    assert np.all(np.isfinite(curve.project([0.0, 0.0])))


def test_duplicate_points_are_ignored():
    P = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 1.0], [30.0, 3.0]])
    curve = ReferenceCurve.fit(P)
    assert np.all(np.isfinite(curve.coef))
    s, d, _ = curve.project([10.0, 0.0])
    assert abs(d) < 1e-2


@pytest.mark.parametrize("bad,pattern", [
    (np.zeros(3), r"polyline.*\(3,\)"),
    (np.zeros((1, 2)), r"polyline.*\(1, 2\)"),
    (np.zeros((4, 3)), r"polyline.*\(4, 3\)"),
    (np.array([[0.0, 0.0], [np.nan, 1.0], [2.0, 2.0]]), r"polyline.*non-finite"),
    (np.array([[1.0, 1.0], [1.0, 1.0]]), r"polyline.*distinct"),
])
def test_bad_polylines_raise_problem_error(bad, pattern):
    with pytest.raises(ProblemError, match=pattern):
        ReferenceCurve.fit(bad)


def test_points_on_polyline_walk_its_segments_and_go_on_straight_beyond_its_ends():
    P = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    xy, heading = points_on_polyline(P, [-1.0, 5.0, 10.0, 15.0, 25.0])
    np.testing.assert_allclose(xy, [[-1.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 5.0], [10.0, 15.0]])
    np.testing.assert_allclose(heading, [0.0, 0.0, np.pi / 2, np.pi / 2, np.pi / 2])


def _random_polylines(seed: int, count: int):
    """Arcs and straight lanes far from the origin (2 m samples, as road.py's) and random walks with repeated
    points, each with query points on, near and away from it."""
    rng = np.random.default_rng(seed)
    for trial in range(count):
        M = int(rng.integers(2, 300))
        if trial % 3 == 0:
            th = np.linspace(0, rng.uniform(0.1, 7), M)
            P = rng.uniform(5, 300) * np.column_stack([np.cos(th), np.sin(th)]) + rng.uniform(-5000, 5000, 2)
        elif trial % 3 == 1:
            P = np.column_stack([2.0 * np.arange(M), np.full(M, 4.0)]) + rng.uniform(-5000, 5000, 2)
        else:
            P = np.cumsum(rng.normal(size=(M, 2)), axis=0)
            P[rng.integers(0, M, 3)] = P[0]
        points = np.concatenate([P[rng.integers(0, M, 10)], P[rng.integers(0, M, 10)] + 3 * rng.normal(size=(10, 2)),
                                 rng.uniform(P.min(0) - 30, P.max(0) + 30, size=(10, 2))])
        yield P, points


def _nearest_by_numpy(P, p):
    """The nearest point of polyline ``P`` to ``p`` by whole-array numpy (the first of equally near segments)."""
    a, ab = P[:-1], np.diff(P, axis=0)
    length2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    foot = a + t[:, None] * ab
    i = int(np.argmin(np.einsum("ij,ij->i", p - foot, p - foot)))
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(length2))])
    seg = np.sqrt(length2[i])
    cross = (ab[i, 0] * (p[1] - a[i, 1]) - ab[i, 1] * (p[0] - a[i, 0])) / (seg if seg > 0 else 1.0)
    # frenet_on_polyline measures the arc length with np.hypot (project_on_polyline with sqrt: rounding apart)
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*ab.T))])[i] + t[i] * seg
    return float(cum[i] + t[i] * seg), float(cross), foot[i], along


def test_polyline_projections_equal_a_full_scan_bit_for_bit():
    """project_on_polyline (compiled) and frenet_on_polyline (which skips blocks of segments that are too far)
    give exactly what a scan of every segment gives."""
    from cilqr_agent.core.reference import frenet_on_polyline, project_on_polyline

    for P, points in _random_polylines(seed=3, count=300):
        s, d = frenet_on_polyline(P, points)
        for k, p in enumerate(points):
            expected = _nearest_by_numpy(P, p)
            got = project_on_polyline(P, p)
            assert got[0] == expected[0] and got[1] == expected[1] and np.array_equal(got[2], expected[2])
            assert s[k] == expected[3] and d[k] == expected[1]
    s, d = frenet_on_polyline(P, np.array([[np.nan, 0.0]]))
    assert (s[0], d[0]) == (0.0, 0.0)  # a non-finite point: the scan's start
    assert np.all(np.isnan(project_on_polyline(P, [np.nan, 0.0])[2]))


def test_max_curvature_equals_the_whole_array_formula_bit_for_bit():
    rng = np.random.default_rng(4)
    for P, _ in _random_polylines(seed=5, count=60):
        if len(P) < 3:
            continue
        ref = ReferenceCurve.fit(P, spacing=float(rng.uniform(0.5, 3.0)))
        for s_from, s_to in [sorted(rng.uniform(ref.s0 - 10, ref.s_end + 10, 2)) for _ in range(5)] + [(None, None)]:
            K = ref.coef.shape[0]
            i0 = 0 if s_from is None else int(np.clip((s_from - ref.s0) // ref.h, 0, K - 1))
            i1 = K if s_to is None else int(np.clip((s_to - ref.s0) // ref.h + 1, i0 + 1, K))
            c, t = ref.coef[i0:i1], np.linspace(0.0, ref.h, 5)[None, :]
            d1 = c[:, :, 1:2] + 2 * c[:, :, 2:3] * t + 3 * c[:, :, 3:4] * t**2
            d2 = 2 * c[:, :, 2:3] + 6 * c[:, :, 3:4] * t
            cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
            expected = np.max(np.abs(cross) / np.maximum(np.hypot(d1[:, 0], d1[:, 1]), 1e-9) ** 3)
            assert ref.max_curvature(s_from, s_to) == expected


@pytest.mark.parametrize("turn", [1.0, -1.0])
def test_curvature_is_signed_one_over_the_radius_on_an_arc(turn):
    theta = np.linspace(0.0, np.pi, 200)
    ref = ReferenceCurve.fit(np.column_stack([25.0 * np.sin(theta), turn * (25.0 - 25.0 * np.cos(theta))]))
    for s in (10.0, 40.0, 70.0):
        assert ref.curvature(s) == pytest.approx(turn / 25.0, rel=5e-3)  # (a spline through 200 points)
    assert ref.curvature(ref.s_end + 5.0) == 0.0  # the straight extension beyond the end


def test_points_on_polyline_equal_the_whole_array_formula_bit_for_bit():
    rng = np.random.default_rng(6)
    for P, _ in _random_polylines(seed=7, count=90):
        seg = np.diff(P, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        cum = np.concatenate([[0.0], np.cumsum(length)])
        s = np.concatenate([rng.uniform(-20.0, cum[-1] + 20.0, 20), [np.nan, 0.0, cum[-1]]])
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        u = (s - cum[i]) / np.where(length[i] > 0, length[i], 1.0)
        xy, heading = points_on_polyline(P, s)
        assert np.array_equal(xy, P[i] + u[:, None] * seg[i], equal_nan=True)
        assert np.array_equal(heading, np.arctan2(seg[i, 1], seg[i, 0]))
