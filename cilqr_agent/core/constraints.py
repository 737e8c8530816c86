"""Constraints ``c(x, u) <= 0`` (feasible when non-positive), their gradients, and the barrier.

Each constraint is scaled to a comparable size so that one pair of barrier parameters serves all:

* control bounds: ``(u_i - u_max_i) / r_i`` and ``(u_min_i - u_i) / r_i`` with ``r_i`` half the range;
* road edges, in metres: the ego's four corners stay between the edges ``d_right < d_left`` given as
  lateral offsets from the reference curve, at each arc length (a road profile). A corner's offset is
  ``d + sigma L sin(e) +- W cos(e)`` with ``e = theta - theta_r``, ``L, W`` half the ego's length and width
  and ``sigma = +-1`` for the front and rear corners (the road is taken as straight across the car's
  length), and its edges are the profile's at its own arc length ``s + sigma L cos(e)``;
* the rates model's levels, scaled by their ranges: the applied acceleration and steering inside their
  bounds, and the bicycle's lateral acceleration ``v^2 sin(beta) / (L/2)`` inside its limit; its lateral
  jerk ``v^2 steering_rate / L`` inside its own (a constraint of state and control);
* the headway floor, in metres: ``gap >= min_gap + v min_time`` to the plan lane's leader;
* obstacles, unitless: ``c = 1 - q`` with ``q = (dl / a)^2 + (dt / b)^2`` for each circle that
  covers the ego (centre ``offset`` metres ahead of the ego's centre along its heading), where
  ``(dl, dt)`` is the circle centre in the obstacle's frame and ``a, b`` the ellipse's half axes,
  inflated by the circle's radius beforehand (see :mod:`cilqr_agent.core.geometry`).

The barrier is the paper's exponential ``b(c) = q1 exp(q2 c)``, continued as a quadratic in ``z = q2 c``
beyond ``z = Z_MAX`` so that deep violations (an infeasible start) cannot overflow; it stays C2.
Below ``z = Z_NEGLIGIBLE`` it is taken as exactly zero (it is below ``4e-18 q1`` there), which lets the
solver skip constraints that are far from active.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit, njit_inline
from .drivable import edges_at
from .dynamics import ACC_LEVEL, N_STATE, STEER_LEVEL, V

Z_MAX = 5.0
Z_NEGLIGIBLE = -40.0  # below this q2 c the barrier (q1 e^-40 ~ 4e-18 q1) is skipped altogether
N_ROAD = 4
N_LEVEL = 6           # the rates model's level constraints: acceleration, steering, lateral acceleration (+, -)
HEADWAY_SCALE = 1.0   # [m] the headway floor's constraint is its shortfall in metres, as the road edges'


@njit_inline
def barrier(c, q1, q2):
    """``(b, db/dc, d2b/dc2)`` of the exponential barrier, overflow-safe; exactly 0 where negligible."""
    z = q2 * c
    if z <= Z_NEGLIGIBLE:
        return 0.0, 0.0, 0.0
    if z <= Z_MAX:
        b = q1 * np.exp(z)
        return b, q2 * b, q2 * q2 * b
    e = q1 * np.exp(Z_MAX)
    dz = z - Z_MAX
    return e * (1.0 + dz + 0.5 * dz * dz), q2 * e * (1.0 + dz), q2 * q2 * e


@njit_inline
def road_constraints(x, s, d, theta_r, dth_px, dth_py, road_s0, road_h, road_right, road_left, half_length,
                     half_width, c, g):
    """The four corner-inside-edge constraints into ``c: (4,)`` and their gradients by x into ``g: (4, 4)``.

    ``s, d, theta_r, dth_px, dth_py`` are the projection of ``x`` on the reference; the edges are the road profile
    ``road_*`` (see :class:`~cilqr_agent.core.drivable.RoadProfile`), read at each corner's own arc length
    ``s + sigma L cos(e)``, so that the front corners meet a narrowing road before the rear ones.
    The arc length moves with the position by ``ds/dp = t / (1 - kappa d)``, ``t`` the reference's tangent;
    ``kappa / (1 - kappa d)`` is ``dtheta_r/dp . t``, so ``1 / (1 - kappa d) = 1 + d dtheta_r/dp . t``."""
    e = x[3] - theta_r
    se, ce = np.sin(e), np.cos(e)
    ct, st = np.cos(theta_r), np.sin(theta_r)
    dd = (-st, ct, 0.0, 0.0)
    de = (-dth_px, -dth_py, 0.0, 1.0)
    stretch = 1.0 + d * (dth_px * ct + dth_py * st)
    ds = (ct * stretch, st * stretch, 0.0, 0.0)
    i = 0
    for sigma in (1.0, -1.0):
        along = sigma * half_length * se
        d_along = sigma * half_length * ce
        d_right, d_left, slope_right, slope_left = edges_at(road_s0, road_h, road_right, road_left,
                                                            s + sigma * half_length * ce)
        # the corner's arc length s + sigma L cos(e) moves by ds - sigma L sin(e) de
        s_along = -sigma * half_length * se
        # left edge: d + along + W cos e <= d_left
        c[i] = d + along + half_width * ce - d_left
        for j in range(N_STATE):
            g[i, j] = dd[j] + (d_along - half_width * se) * de[j] - slope_left * (ds[j] + s_along * de[j])
        # right edge: d + along - W cos e >= d_right
        c[i + 1] = d_right - (d + along - half_width * ce)
        for j in range(N_STATE):
            g[i + 1, j] = slope_right * (ds[j] + s_along * de[j]) - (dd[j] + (d_along + half_width * se) * de[j])
        i += 2


@njit_inline
def ellipse_value(x, ct, st, offset, ox, oy, cos_h, sin_h, a, b):
    """``1 - q`` alone, for the ego circle ``offset`` metres ahead (``ct, st``: cos and sin of the ego heading)."""
    dx = x[0] + offset * ct - ox
    dy = x[1] + offset * st - oy
    dl = (cos_h * dx + sin_h * dy) / a
    dt = (-sin_h * dx + cos_h * dy) / b
    return 1.0 - (dl * dl + dt * dt)


@njit_inline
def ellipse_constraint(x, offset, ox, oy, cos_h, sin_h, a, b, g):
    """``1 - q`` for the ego circle ``offset`` metres ahead of the centre; its gradient by x into ``g: (4,)``."""
    return ellipse_gradient(x, np.cos(x[3]), np.sin(x[3]), offset, ox, oy, cos_h, sin_h, a, b, g)


@njit_inline
def ellipse_gradient(x, ct, st, offset, ox, oy, cos_h, sin_h, a, b, g):
    """:func:`ellipse_constraint` given the cos and sin of the ego heading ``ct, st`` (the solver has them: each
    stage meets several circles and obstacles)."""
    dx = x[0] + offset * ct - ox
    dy = x[1] + offset * st - oy
    dl = cos_h * dx + sin_h * dy
    dt = -sin_h * dx + cos_h * dy
    ia2 = 1.0 / (a * a)
    ib2 = 1.0 / (b * b)
    c = 1.0 - (dl * dl * ia2 + dt * dt * ib2)
    gx = -2.0 * (dl * ia2 * cos_h - dt * ib2 * sin_h)
    gy = -2.0 * (dl * ia2 * sin_h + dt * ib2 * cos_h)
    g[0] = gx
    g[1] = gy
    g[2] = 0.0
    g[3] = offset * (-st * gx + ct * gy)
    return c


@njit_inline
def control_bound(u, i, u_min, u_max, upper):
    """Scaled bound on control ``i``: ``(c, dc/du_i)``; ``(-inf, 0)`` for an infinite bound (none)."""
    bound = u_max[i] if upper else u_min[i]
    if not np.isfinite(bound):
        return -np.inf, 0.0
    r = 0.5 * (u_max[i] - u_min[i])
    if not np.isfinite(r):
        r = 1.0  # one-sided bound: metres or radians as they are
    if upper:
        return (u[i] - u_max[i]) / r, 1.0 / r
    return (u_min[i] - u[i]) / r, -1.0 / r


@njit_inline
def lateral_acceleration(v, steer, half_length):
    """highway-env's bicycle: ``a_lat = v * yaw rate = v^2 sin(beta) / (L/2)``, ``beta = atan(tan(delta) / 2)``;
    returns ``(a_lat, d a_lat / d v, d a_lat / d delta)``."""
    tan_d = np.tan(steer)
    beta = np.arctan(0.5 * tan_d)
    dbeta = 0.5 * (1.0 + tan_d * tan_d) / (1.0 + 0.25 * tan_d * tan_d)
    sb = np.sin(beta)
    return v * v * sb / half_length, 2.0 * v * sb / half_length, v * v * np.cos(beta) * dbeta / half_length


@njit_inline
def level_constraints(x, a_lo, a_hi, a_scale, steer_lo, steer_hi, steer_scale, lat_max, lat_scale, half_length,
                      c, g):
    """The rates model's limits on its applied levels, at state ``x: (6,)``, into ``c: (6,)`` and their
    gradients ``g: (6, 6)``: ``a <= a_hi``, ``a >= a_lo`` (scaled by ``a_scale``), the same for the steering,
    and ``|a_lat| <= lat_max`` (scaled by ``lat_scale``)."""
    g[:, :] = 0.0
    a, d = x[ACC_LEVEL], x[STEER_LEVEL]
    c[0], g[0, ACC_LEVEL] = (a - a_hi) / a_scale, 1.0 / a_scale
    c[1], g[1, ACC_LEVEL] = (a_lo - a) / a_scale, -1.0 / a_scale
    c[2], g[2, STEER_LEVEL] = (d - steer_hi) / steer_scale, 1.0 / steer_scale
    c[3], g[3, STEER_LEVEL] = (steer_lo - d) / steer_scale, -1.0 / steer_scale
    lat, dv, dd = lateral_acceleration(x[V], d, half_length)
    c[4], g[4, V], g[4, STEER_LEVEL] = (lat - lat_max) / lat_scale, dv / lat_scale, dd / lat_scale
    c[5], g[5, V], g[5, STEER_LEVEL] = (-lat - lat_max) / lat_scale, -dv / lat_scale, -dd / lat_scale


@njit_inline
def lateral_jerk_constraints(v, steer_rate, limit, half_length, upper):
    """``|v^2 steering_rate / L| <= limit`` (the lateral jerk of a steering change at small angles), one side:
    returns ``(c, dc/dv, dc/d steering_rate)``, scaled by ``limit``."""
    if not np.isfinite(limit):
        return -np.inf, 0.0, 0.0  # no limit
    sign = 1.0 if upper else -1.0
    L = 2.0 * half_length
    return ((sign * v * v * steer_rate / L - limit) / limit, sign * 2.0 * v * steer_rate / (L * limit),
            sign * v * v / (L * limit))


@njit_inline
def headway_floor(x, s, theta_r, gap_s, min_gap, min_time):
    """``gap >= min_gap + v min_time`` to the lane's leader (``min_gap`` per step: it gives way where a short
    gap is to recover), ``gap = gap_s - s`` (see
    :func:`~cilqr_agent.core.costs.headway_cost`): returns ``(c, dc/dpx, dc/dpy, dc/dv)`` in metres
    (``HEADWAY_SCALE``); ``c = -inf`` without a leader."""
    if not np.isfinite(gap_s):
        return -np.inf, 0.0, 0.0, 0.0
    c = (min_gap + x[V] * min_time - (gap_s - s)) / HEADWAY_SCALE
    return c, np.cos(theta_r) / HEADWAY_SCALE, np.sin(theta_r) / HEADWAY_SCALE, min_time / HEADWAY_SCALE
