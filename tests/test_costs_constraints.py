"""Costs and constraints: gradients against finite differences, Gauss-Newton Hessians, the barrier's
branches, and the geometric promise of the obstacle ellipses."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cilqr_agent.core import geometry
from cilqr_agent.core.constraints import Z_MAX, Z_NEGLIGIBLE, barrier, control_bound, ellipse_constraint, road_constraints
from cilqr_agent.core.costs import (N_WEIGHTS, V_DES, W_ACC, W_DACC, W_DSTEER, W_OFF, W_STEER, W_TERMINAL,
                               W_VEL, control_cost, tracking_cost)
from cilqr_agent.core.drivable import RoadProfile
from cilqr_agent.core.reference import ReferenceCurve, project
from finite_differences import central_differences


def _curves():
    t = np.linspace(0.0, np.pi, 181)
    x = np.linspace(0.0, 200.0, 101)
    return {
        "straight": ReferenceCurve.fit([[-20.0, -5.0], [180.0, 45.0]]),
        "arc": ReferenceCurve.fit(np.column_stack([50 * np.sin(t), 50 - 50 * np.cos(t)])),
        "sine": ReferenceCurve.fit(np.column_stack([x, 3.0 * np.sin(2 * np.pi * x / 100.0)])),
    }


CURVES = _curves()


def _weights(rng):
    w = np.zeros(N_WEIGHTS)
    w[[W_ACC, W_STEER, W_OFF, W_VEL, W_DACC, W_DSTEER]] = rng.uniform(0.1, 3.0, 6)
    w[V_DES] = rng.uniform(5.0, 30.0)
    w[W_TERMINAL] = rng.uniform(1.0, 5.0)
    return w


def _states_near(curve, rng, n):
    """States whose position is within 5 m of the curve (away from its ends), any speed, heading
    within 0.6 rad of the tangent."""
    out = []
    for _ in range(n):
        s = rng.uniform(curve.s0 + 8.0, curve.s_end - 8.0)
        th = curve.heading(s)
        p = curve.position(s) + rng.uniform(-5, 5) * np.array([-np.sin(th), np.cos(th)])
        out.append(np.array([p[0], p[1], rng.uniform(0.0, 35.0), th + rng.uniform(-0.6, 0.6)]))
    return out


def _close(a, b, rtol=1e-6):
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(1.0, np.abs(b).max()))


# --- tracking and control costs -------------------------------------------------------------------

def _tracking(curve, x, w, scale):
    """Cost, gradient and (Gauss-Newton) Hessian, with the projection recomputed at ``x[:2]``."""
    _, d, th, gx, gy = project(curve.s0, curve.h, curve.coef, x[0], x[1], np.nan)
    lx = np.zeros(4)
    lxx = np.zeros((4, 4))
    cost = tracking_cost(x, d, th, gx, gy, w, scale, lx, lxx, with_derivatives=True)
    cost_only = tracking_cost(x, d, th, gx, gy, w, scale, np.zeros(4), np.zeros((4, 4)), with_derivatives=False)
    assert cost_only == cost
    return cost, lx, lxx


@pytest.mark.parametrize("name", sorted(CURVES))
def test_tracking_cost_value_gradient_and_gauss_newton_hessian(name):
    curve = CURVES[name]
    rng = np.random.default_rng(21)
    for x in _states_near(curve, rng, 25):
        w = _weights(rng)
        scale = rng.choice([1.0, w[W_TERMINAL]])
        cost, lx, lxx = _tracking(curve, x, w, scale)
        # The value is the documented one.
        _, d, th, _, _ = project(curve.s0, curve.h, curve.coef, x[0], x[1], np.nan)
        expected = scale * (w[W_OFF] * d**2 + w[W_VEL] * (x[2] * np.cos(x[3] - th) - w[V_DES]) ** 2)
        assert cost == pytest.approx(expected, rel=1e-12)
        # The gradient is exact.
        _close(lx, central_differences(lambda y: _tracking(curve, y, w, scale)[0], x))
        # The Gauss-Newton Hessian is symmetric positive semi-definite.
        np.testing.assert_allclose(lxx, lxx.T, rtol=0, atol=1e-12 * np.abs(lxx).max())
        assert np.linalg.eigvalsh(lxx).min() >= -1e-9 * np.abs(lxx).max()


def test_tracking_hessian_is_exact_where_the_residuals_are_linear():
    """On a straight reference ``d`` is linear in ``p``: the offset term's Gauss-Newton Hessian is
    its FD Hessian. The speed residual ``v cos(e) - v_des`` is not linear, but at ``e = 0`` and
    ``v = v_des`` (zero residual) the Gauss-Newton Hessian is exact too; elsewhere it is not."""
    curve = CURVES["straight"]
    rng = np.random.default_rng(22)
    for x in _states_near(curve, rng, 10):
        w = _weights(rng)
        w_off_only = w.copy()
        w_off_only[W_VEL] = 0.0
        _, _, lxx = _tracking(curve, x, w_off_only, 1.0)
        H_fd = central_differences(lambda y: _tracking(curve, y, w_off_only, 1.0)[1], x)
        _close(lxx, H_fd)
        # zero speed residual, heading on the tangent
        _, _, th, _, _ = project(curve.s0, curve.h, curve.coef, x[0], x[1], np.nan)
        y = np.array([x[0], x[1], w[V_DES], th])
        _, _, lyy = _tracking(curve, y, w, 2.0)
        _close(lyy, central_differences(lambda z: _tracking(curve, z, w, 2.0)[1], y))
    # A non-zero residual: Gauss-Newton drops 2 w r d2r, which is visible (the check can fail).
    y = np.array([10.0, 1.0, 25.0, np.arctan2(50, 200) + 0.3])
    w = _weights(np.random.default_rng(0))
    _, _, lyy = _tracking(curve, y, w, 1.0)
    H_fd = central_differences(lambda z: _tracking(curve, z, w, 1.0)[1], y)
    assert np.abs(lyy - H_fd).max() > 1e-2


@pytest.mark.parametrize("first", [False, True])
def test_control_cost_gradient_and_exact_hessian(first):
    rng = np.random.default_rng(23)
    for _ in range(20):
        w = _weights(rng)
        u, u_prev = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)

        def grads(v):
            lu = np.zeros(2)
            luu = np.zeros((2, 2))
            return control_cost(v, u_prev, w, first, lu, luu, with_derivatives=True), lu, luu

        cost, lu, luu = grads(u)
        expected = w[W_ACC] * u[0] ** 2 + w[W_STEER] * u[1] ** 2
        if first:
            expected += w[W_DACC] * (u[0] - u_prev[0]) ** 2 + w[W_DSTEER] * (u[1] - u_prev[1]) ** 2
        assert cost == pytest.approx(expected, rel=1e-12)
        _close(lu, central_differences(lambda v: grads(v)[0], u))
        _close(luu, central_differences(lambda v: grads(v)[1], u))
        assert control_cost(u, u_prev, w, first, np.zeros(2), np.zeros((2, 2)), with_derivatives=False) == cost


# --- constraints ---------------------------------------------------------------------------------

def _road(curve, x, d_right, d_left, half_length, half_width, profile=None):
    s, d, th, gx, gy = project(curve.s0, curve.h, curve.coef, x[0], x[1], np.nan)
    profile = profile or RoadProfile.constant(d_right, d_left)
    c = np.empty(4)
    g = np.empty((4, 4))
    road_constraints(x, s, d, th, gx, gy, profile.s0, profile.h, profile.right, profile.left, half_length,
                     half_width, c, g)
    return c, g


@pytest.mark.parametrize("name", sorted(CURVES))
def test_road_constraint_gradients(name):
    curve = CURVES[name]
    rng = np.random.default_rng(24)
    for x in _states_near(curve, rng, 25):
        args = (-rng.uniform(1, 6), rng.uniform(1, 6), 2.5, 1.0)
        c, g = _road(curve, x, *args)
        _close(g, central_differences(lambda y: _road(curve, y, *args)[0], x))


@pytest.mark.parametrize("name", sorted(CURVES))
def test_road_constraint_gradients_on_a_road_whose_edges_move(name):
    """Edges that change along the reference (a narrowing, a widening): each corner's edge moves with its own
    arc length, which moves with the position and the heading."""
    curve = CURVES[name]
    rng = np.random.default_rng(27)
    h = 1.5
    M = int((curve.s_end - curve.s0) / h) + 2
    profile = RoadProfile(curve.s0, h, -rng.uniform(1, 6, M), rng.uniform(1, 6, M))
    for x in _states_near(curve, rng, 25):
        c, g = _road(curve, x, 0.0, 0.0, 2.5, 1.0, profile)
        # (the arc length's gradient takes the fitted curve's speed |c'(s)| as 1, true to about 1e-5)
        _close(g, central_differences(lambda y: _road(curve, y, 0.0, 0.0, 2.5, 1.0, profile)[0], x), rtol=5e-5)


def test_road_constraints_are_the_corner_offsets_on_a_straight_road():
    """Along +x the lateral offset of a point is its y: each constraint is a true corner's margin."""
    curve = ReferenceCurve.fit([[-100.0, 0.0], [300.0, 0.0]])
    rng = np.random.default_rng(25)
    for _ in range(30):
        x = np.array([rng.uniform(0, 200), rng.uniform(-3, 3), 20.0, rng.uniform(-1.2, 1.2)])
        c, _ = _road(curve, x, -2.0, 6.0, 2.5, 1.0)
        fl, rl, rr, fr = geometry.footprint(x[0], x[1], x[3], 5.0, 2.0)
        np.testing.assert_allclose(c, [fl[1] - 6.0, -2.0 - fr[1], rl[1] - 6.0, -2.0 - rr[1]], atol=1e-12)


def test_each_corner_meets_the_edges_at_its_own_place_along_the_road():
    """A road whose left edge comes in from 6 to 2 m between x = 100 and 110: the front corners feel it first."""
    curve = ReferenceCurve.fit([[-100.0, 0.0], [300.0, 0.0]])  # arc length s = x + 100
    s = np.arange(0.0, 401.0, 1.0)
    left = np.interp(s - 100.0, [100.0, 110.0], [6.0, 2.0])
    profile = RoadProfile(0.0, 1.0, np.full(s.shape, -2.0), left)
    rng = np.random.default_rng(28)
    for _ in range(30):
        x = np.array([rng.uniform(95, 115), rng.uniform(-1, 1), 20.0, rng.uniform(-0.5, 0.5)])
        c, _ = _road(curve, x, 0.0, 0.0, 2.5, 1.0, profile)
        fl, rl, rr, fr = geometry.footprint(x[0], x[1], x[3], 5.0, 2.0)
        # a corner's edge is the profile's at the point of the reference beside the car's centre, moved by the
        # corner's distance along the reference (x + sigma L cos(theta))
        front, rear = x[0] + 2.5 * np.cos(x[3]), x[0] - 2.5 * np.cos(x[3])
        edge = lambda at: np.interp(at + 100.0, s, left)
        expected = [fl[1] - edge(front), -2.0 - fr[1], rl[1] - edge(rear), -2.0 - rr[1]]
        np.testing.assert_allclose(c, expected, atol=1e-9)


def test_ellipse_constraint_value_and_gradient():
    rng = np.random.default_rng(26)
    for _ in range(60):
        x = np.array([rng.uniform(-10, 10), rng.uniform(-5, 5), rng.uniform(0, 30), rng.uniform(-np.pi, np.pi)])
        offset = rng.uniform(-2.0, 2.0)
        ox, oy, h = rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)
        a, b = rng.uniform(3, 15), rng.uniform(1.5, 4)

        def f(y):
            g = np.empty(4)
            return ellipse_constraint(y, offset, ox, oy, np.cos(h), np.sin(h), a, b, g), g

        c, g = f(x)
        # 1 - q with q the squared ellipse norm of the circle centre in the obstacle's frame
        centre = x[:2] + offset * np.array([np.cos(x[3]), np.sin(x[3])]) - [ox, oy]
        rot = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])
        dl, dt = rot @ centre
        assert c == pytest.approx(1.0 - (dl / a) ** 2 - (dt / b) ** 2, rel=1e-12, abs=1e-12)
        _close(g, central_differences(lambda y: f(y)[0], x))


def test_control_bound_values_and_gradients():
    u_min, u_max = np.array([-5.0, -0.25]), np.array([3.0, 0.25])
    rng = np.random.default_rng(27)
    for _ in range(20):
        u = np.array([rng.uniform(-8, 6), rng.uniform(-0.5, 0.5)])
        for i in range(2):
            for upper in (True, False):
                c, dc = control_bound(u, i, u_min, u_max, upper)

                def f(v):
                    w = u.copy()
                    w[i] = v[0]
                    return control_bound(w, i, u_min, u_max, upper)[0]

                assert dc == pytest.approx(central_differences(f, np.array([u[i]]))[0], rel=1e-6)
                r = 0.5 * (u_max[i] - u_min[i])
                expected = (u[i] - u_max[i]) / r if upper else (u_min[i] - u[i]) / r
                assert c == pytest.approx(expected, rel=1e-12, abs=1e-15)
    # scaled: -1 at the middle of the range, 0 on the bound
    mid = 0.5 * (u_min + u_max)
    assert control_bound(mid, 0, u_min, u_max, True)[0] == pytest.approx(-1.0)
    assert control_bound(u_max, 1, u_min, u_max, True)[0] == pytest.approx(0.0, abs=1e-15)
    # no bound: c = -inf and no gradient; one-sided bound: unscaled
    inf = np.full(2, np.inf)
    assert control_bound(np.zeros(2), 0, -inf, inf, True) == (-np.inf, 0.0)
    assert control_bound(np.zeros(2), 1, -inf, inf, False) == (-np.inf, 0.0)
    c, dc = control_bound(np.array([1.5, 0.0]), 0, np.array([1.0, -1.0]), inf, False)
    assert (c, dc) == (pytest.approx(-0.5), -1.0)


# --- barrier -------------------------------------------------------------------------------------

@pytest.mark.parametrize("q1,q2", [(1.0, 20.0), (0.3, 5.0), (10.0, 1.0)])
@pytest.mark.parametrize("z", [-3.0, Z_MAX - 0.7, Z_MAX + 0.7, 40.0])
def test_barrier_derivatives_on_both_sides_of_the_switch(q1, q2, z):
    c = z / q2
    b, db, d2b = barrier(c, q1, q2)
    eps = 1e-6 * max(1.0, abs(c))
    bp, dbp, _ = barrier(c + eps, q1, q2)
    bm, dbm, _ = barrier(c - eps, q1, q2)
    assert db == pytest.approx((bp - bm) / (2 * eps), rel=1e-6)
    assert d2b == pytest.approx((dbp - dbm) / (2 * eps), rel=1e-6)
    if z <= Z_MAX:
        assert b == pytest.approx(q1 * np.exp(q2 * c), rel=1e-14)


@pytest.mark.parametrize("q1,q2", [(1.0, 20.0), (0.3, 5.0)])
def test_barrier_is_c2_at_the_switch(q1, q2):
    c = Z_MAX / q2
    below = barrier(c * (1 - 1e-13), q1, q2)
    above = barrier(c * (1 + 1e-13), q1, q2)
    at = barrier(c, q1, q2)
    for lo, hi, mid in zip(below, above, at):
        assert hi == pytest.approx(lo, rel=1e-9) and mid == pytest.approx(lo, rel=1e-9)


@pytest.mark.parametrize("c", [1e6, 1e3, 60.0])
def test_barrier_does_not_overflow_for_deep_violations(c):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="raise"):
            b, db, d2b = barrier(c, 1.0, 20.0)
            b100, _, _ = barrier(c, 100.0, 20.0)
    assert np.all(np.isfinite([b, db, d2b, b100]))
    assert b > barrier(Z_MAX / 20.0, 1.0, 20.0)[0] and db > 0 and d2b > 0


@settings(max_examples=200, deadline=None)
@given(c1=st.floats(-50.0, 1e5), c2=st.floats(-50.0, 1e5), q1=st.floats(1e-3, 1e3), q2=st.floats(0.1, 100.0))
def test_barrier_is_finite_increasing_and_convex(c1, c2, q1, q2):
    lo, hi = min(c1, c2), max(c1, c2)
    b_lo, db_lo, d2_lo = barrier(lo, q1, q2)
    b_hi, db_hi, d2_hi = barrier(hi, q1, q2)
    assert np.all(np.isfinite([b_lo, db_lo, d2_lo, b_hi, db_hi, d2_hi]))
    assert 0.0 <= b_lo <= b_hi
    assert 0.0 <= db_lo <= db_hi * (1 + 1e-12)
    assert d2_lo >= 0.0 and d2_hi >= 0.0


def test_barrier_of_an_absent_or_far_inactive_constraint_is_zero():
    assert barrier(-np.inf, 1.0, 20.0) == (0.0, 0.0, 0.0)
    q1, q2 = 2.0, 20.0
    assert barrier((Z_NEGLIGIBLE - 0.5) / q2, q1, q2) == (0.0, 0.0, 0.0)
    b, db, d2b = barrier((Z_NEGLIGIBLE + 0.5) / q2, q1, q2)
    assert b == pytest.approx(q1 * np.exp(Z_NEGLIGIBLE + 0.5), rel=1e-12) and b < 1e-15
    assert (db, d2b) == (pytest.approx(q2 * b), pytest.approx(q2 * q2 * b))


# --- geometry: the promise the ellipses make -----------------------------------------------------

@pytest.mark.parametrize("n_circles", [1, 2, 3, 5])
@pytest.mark.parametrize("k", [1.1, 1.25, 2.0])
def test_circles_outside_ellipses_mean_footprints_do_not_overlap(n_circles, k):
    """Ego poses whose covering-circle centres are all outside an obstacle's (inflated) ellipse have a
    true footprint that does not touch the obstacle's footprint."""
    L, W, l, w = 5.0, 2.0, 4.5, 1.8
    offsets, radius = geometry.ego_circles(L, W, n_circles)
    a, b = geometry.ellipse_half_axes(l, w, 0.0, ego_radius=radius, t_safe=0.0, s_safe=0.0, lateral_factor=k)
    a, b = float(a), float(b)
    rng = np.random.default_rng(28)
    obst_heading = 0.3
    obst = geometry.footprint(1.0, -2.0, obst_heading, l, w)
    feasible_close = 0
    g = np.empty(4)
    for _ in range(4000):
        phi = rng.uniform(0, 2 * np.pi)
        scale = rng.uniform(0.5, 1.2)
        rel = np.array([a * np.cos(phi), b * np.sin(phi)]) * scale
        centre = np.array([1.0, -2.0]) + np.array([[np.cos(obst_heading), -np.sin(obst_heading)],
                                                   [np.sin(obst_heading), np.cos(obst_heading)]]) @ rel
        x = np.array([centre[0], centre[1], 20.0, rng.uniform(-np.pi, np.pi)])
        cs = [ellipse_constraint(x, off, 1.0, -2.0, np.cos(obst_heading), np.sin(obst_heading), a, b, g)
              for off in offsets]
        if max(cs) <= 0.0:
            ego = geometry.footprint(x[0], x[1], x[3], L, W)
            assert not geometry.rectangles_overlap(ego, obst)
            # within 1 m: the ego grown by 1 m on every side touches the obstacle
            grown = geometry.footprint(x[0], x[1], x[3], L + 2.0, W + 2.0)
            feasible_close += geometry.rectangles_overlap(grown, obst)
    assert feasible_close >= 5  # the check ran close to the obstacle


def test_rectangles_overlap_and_footprint():
    fp = geometry.footprint(0.0, 0.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(fp, [[2, 1], [-2, 1], [-2, -1], [2, -1]])
    assert geometry.rectangles_overlap(fp, geometry.footprint(3.9, 0.0, 0.0, 4.0, 2.0))
    assert not geometry.rectangles_overlap(fp, geometry.footprint(4.1, 0.0, 0.0, 4.0, 2.0))
    # separated only along a rotated rectangle's own axis
    assert not geometry.rectangles_overlap(fp, geometry.footprint(3.2, 2.2, np.pi / 4, 2.0, 1.0))
    assert geometry.rectangles_overlap(fp, geometry.footprint(2.5, 1.5, np.pi / 4, 2.0, 1.0))
