"""Constraints ``c(x, u) <= 0`` (feasible when non-positive), their gradients, and the barrier.

Each constraint is scaled to a comparable size so that one pair of barrier parameters serves all:

* control bounds: ``(u_i - u_max_i) / r_i`` and ``(u_min_i - u_i) / r_i`` with ``r_i`` half the range;
* road edges, in metres: the ego's four corners stay between the edges ``d_right < d_left`` given as
  lateral offsets from the reference curve. A corner's offset is ``d + sigma L sin(e) +- W cos(e)``
  with ``e = theta - theta_r``, ``L, W`` half the ego's length and width and ``sigma = +-1`` for the
  front and rear corners (the road is taken as straight across the car's length);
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

from ._jit import njit
from .dynamics import N_STATE

Z_MAX = 5.0
Z_NEGLIGIBLE = -40.0  # below this q2 c the barrier (q1 e^-40 ~ 4e-18 q1) is skipped altogether
N_ROAD = 4


@njit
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


@njit
def road_constraints(x, d, theta_r, dth_px, dth_py, d_right, d_left, half_length, half_width, c, g):
    """The four corner-inside-edge constraints into ``c: (4,)`` and their gradients by x into ``g: (4, 4)``."""
    e = x[3] - theta_r
    se, ce = np.sin(e), np.cos(e)
    dd = (-np.sin(theta_r), np.cos(theta_r), 0.0, 0.0)
    de = (-dth_px, -dth_py, 0.0, 1.0)
    i = 0
    for sigma in (1.0, -1.0):
        along = sigma * half_length * se
        d_along = sigma * half_length * ce
        # left edge: d + along + W cos e <= d_left
        c[i] = d + along + half_width * ce - d_left
        for j in range(N_STATE):
            g[i, j] = dd[j] + (d_along - half_width * se) * de[j]
        # right edge: d + along - W cos e >= d_right
        c[i + 1] = d_right - (d + along - half_width * ce)
        for j in range(N_STATE):
            g[i + 1, j] = -(dd[j] + (d_along + half_width * se) * de[j])
        i += 2


@njit
def ellipse_value(x, ct, st, offset, ox, oy, cos_h, sin_h, a, b):
    """``1 - q`` alone, for the ego circle ``offset`` metres ahead (``ct, st``: cos and sin of the ego heading)."""
    dx = x[0] + offset * ct - ox
    dy = x[1] + offset * st - oy
    dl = (cos_h * dx + sin_h * dy) / a
    dt = (-sin_h * dx + cos_h * dy) / b
    return 1.0 - (dl * dl + dt * dt)


@njit
def ellipse_constraint(x, offset, ox, oy, cos_h, sin_h, a, b, g):
    """``1 - q`` for the ego circle ``offset`` metres ahead of the centre; its gradient by x into ``g: (4,)``."""
    ct, st = np.cos(x[3]), np.sin(x[3])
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


@njit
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
