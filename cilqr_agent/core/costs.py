"""The paper's objective, per stage, with gradients and Hessians (eq. 20-23 and Section III-C).

    l_k = w_acc u1^2 + w_steer u2^2                      on the controls: [a, steering angle or yaw rate],
                                                         or the rates model's [jerk, steering rate]
        + w_level_acc a^2 + w_level_steer delta^2        the rates model's applied levels (in its state)
        + w_beyond (excess of a, |a_lat|, |jerk|, |lateral jerk| over the comfort limits)^2
                                                         the rates model's emergency tier: it uses the
                                                         vehicle's extra room only as far as it must
        + w_headway max(0, s0 + v T - gap)^2             the time gap to the plan lane's leader
        + w_off d(p)^2                                   offset to the reference curve
        + w_vel (v cos(theta - theta_r) - v_des)^2       speed along the curve's tangent
    l_N = w_terminal (w_off d^2 + w_vel (v_t - v_des)^2)

and, off by default (``w_point = 0``), the paper's eq. 23, time-indexed reference points ``r_k``:
``w_point |p_k - r_k|^2`` (times ``w_terminal`` at ``k = N``, like the tracking terms). The paper argues
against it (Fig. 2: the points pull the car along the road); it is here to show that pull
(:func:`cilqr_agent.scenarios.paper.compare_references`), not to drive with.

plus, at the first stage only, ``w_dacc (a_0 - a_prev)^2 + w_dsteer (u2_0 - u2_prev)^2`` against the
control applied at the previous planning step (ours: it damps the closed loop's step-to-step jerk
without adding state).

Hessians are Gauss-Newton (``2 w J^T J`` for each squared residual with Jacobian ``J``): positive
semi-definite, which the Riccati pass needs, and equal to the exact Hessian on the control terms and
on straight references. Gradients are exact.

Every kernel returns the term's value; with ``with_derivatives`` it also adds the term's gradient and
Hessian into the arrays it is given (``lx, lxx`` or ``lu, luu``), which are left alone otherwise (the
cost of a trial trajectory needs the values only).
"""

from __future__ import annotations

import numpy as np

from ._jit import njit, njit_inline
from .constraints import lateral_acceleration
from .dynamics import ACC_LEVEL, N_STATE, PX, PY, STEER_LEVEL, V

# Layout of the float64 weight vector the kernels read. W_ACC and W_STEER weigh the controls, whatever they
# are (levels, or the rates model's jerk and steering rate); W_LEVEL_* weigh the rates model's applied
# levels in its state; the headway term reads its desired gap from S_HEADWAY + v T_HEADWAY. W_BEYOND weighs
# how far the emergency tier's levels and rates go past the comfort limits COMFORT_* (zero in the comfort
# tier); LATERAL_GAIN (v0^2 / L) turns a steering rate into a lateral jerk, and HALF_LENGTH is L / 2. W_UNHELD weighs
# the part of the acceleration level that the simulator's speed range [SPEED_LO, SPEED_HI] would not hold.
(W_ACC, W_STEER, W_OFF, W_VEL, V_DES, W_TERMINAL, W_DACC, W_DSTEER, W_POINT, W_LEVEL_ACC, W_LEVEL_STEER,
 W_HEADWAY, T_HEADWAY, S_HEADWAY, W_BEYOND, COMFORT_A_LO, COMFORT_A_HI, COMFORT_LAT, COMFORT_JERK,
 COMFORT_LAT_JERK, LATERAL_GAIN, HALF_LENGTH, W_UNHELD, SPEED_LO, SPEED_HI) = range(25)
N_WEIGHTS = 25


@njit_inline
def tracking_cost(x, d, theta_r, dth_px, dth_py, w, scale, lx, lxx, with_derivatives):
    """Offset and tangent-speed terms at state ``x: (n,)`` (its motion entries), times ``scale``; with ``with_derivatives``
    adds their gradient into ``lx: (n,)`` and Hessian into ``lxx: (n, n)``.

    ``d, theta_r, dth_px, dth_py`` come from :func:`cilqr_agent.core.reference.project` at ``x[:2]``.
    """
    v, th = x[2], x[3]
    e = th - theta_r
    ce, se = np.cos(e), np.sin(e)
    r_vel = v * ce - w[V_DES]
    cost = scale * (w[W_OFF] * d * d + w[W_VEL] * r_vel * r_vel)
    if with_derivatives:
        j_d0, j_d1 = -np.sin(theta_r), np.cos(theta_r)
        j_v = (v * se * dth_px, v * se * dth_py, ce, -v * se)
        go = 2.0 * scale * w[W_OFF]
        gv = 2.0 * scale * w[W_VEL]
        lx[0] += go * d * j_d0 + gv * r_vel * j_v[0]
        lx[1] += go * d * j_d1 + gv * r_vel * j_v[1]
        lx[2] += gv * r_vel * j_v[2]
        lx[3] += gv * r_vel * j_v[3]
        j_d = (j_d0, j_d1, 0.0, 0.0)
        for i in range(N_STATE):
            for j in range(N_STATE):
                lxx[i, j] += go * j_d[i] * j_d[j] + gv * j_v[i] * j_v[j]
    return cost


@njit_inline
def point_cost(x, rx, ry, w, scale, lx, lxx, with_derivatives):
    """``w_point |p - r|^2`` towards the time-indexed reference point ``r = (rx, ry)``, times ``scale``;
    with ``with_derivatives`` adds its gradient and Hessian into ``lx, lxx``."""
    if w[W_POINT] == 0.0:
        return 0.0
    ex, ey = x[0] - rx, x[1] - ry
    g = 2.0 * scale * w[W_POINT]
    if with_derivatives:
        lx[0] += g * ex
        lx[1] += g * ey
        lxx[0, 0] += g
        lxx[1, 1] += g
    return scale * w[W_POINT] * (ex * ex + ey * ey)


@njit_inline
def _beyond(value, gain, limit, weight, i, lu, luu, with_derivatives):
    """``weight max(0, |value| - limit)^2`` for control ``i`` (``value = gain u_i``), into ``lu, luu``."""
    over = abs(value) - limit
    if over <= 0.0:
        return 0.0
    if with_derivatives:
        j = gain if value > 0.0 else -gain
        lu[i] += 2.0 * weight * over * j
        luu[i, i] += 2.0 * weight * j * j
    return weight * over * over


@njit_inline
def control_cost(u, u_prev, w, first, lu, luu, with_derivatives):
    """Comfort terms of control ``u: (2,)``; rate terms against ``u_prev`` when ``first``; with
    ``with_derivatives`` adds their gradient into ``lu: (2,)`` and Hessian into ``luu: (2, 2)``."""
    cost = w[W_ACC] * u[0] * u[0] + w[W_STEER] * u[1] * u[1]
    if with_derivatives:
        lu[0] += 2.0 * w[W_ACC] * u[0]
        lu[1] += 2.0 * w[W_STEER] * u[1]
        luu[0, 0] += 2.0 * w[W_ACC]
        luu[1, 1] += 2.0 * w[W_STEER]
    if w[W_BEYOND] > 0.0:
        cost += _beyond(u[0], 1.0, w[COMFORT_JERK], w[W_BEYOND], 0, lu, luu, with_derivatives)
        cost += _beyond(u[1] * w[LATERAL_GAIN], w[LATERAL_GAIN], w[COMFORT_LAT_JERK], w[W_BEYOND], 1, lu, luu,
                        with_derivatives)
    if first:
        da = u[0] - u_prev[0]
        ds = u[1] - u_prev[1]
        cost += w[W_DACC] * da * da + w[W_DSTEER] * ds * ds
        if with_derivatives:
            lu[0] += 2.0 * w[W_DACC] * da
            lu[1] += 2.0 * w[W_DSTEER] * ds
            luu[0, 0] += 2.0 * w[W_DACC]
            luu[1, 1] += 2.0 * w[W_DSTEER]
    return cost


@njit_inline
def level_cost(x, w, lx, lxx, with_derivatives):
    """``w_level_acc a^2 + w_level_steer delta^2`` on the applied levels of the rates model's state ``x: (6,)``,
    ``w_unheld r^2`` on the part ``r`` of ``a`` the simulator would not hold at the speed ``v`` (outside its speed
    range it applies ``v_lo - v`` or ``v_hi - v`` instead of a level beyond it), and (``W_BEYOND > 0``) the squared
    excess of ``a`` and of the bicycle's ``|a_lat|`` over the comfort limits.

    The unheld term is what lets a plan pull away from a standstill: a braking level held at the speed floor is
    clipped away, so neither the speed nor any cost moved with it, and the solver saw no way out."""
    a, d = x[ACC_LEVEL], x[STEER_LEVEL]
    if with_derivatives:
        lx[ACC_LEVEL] += 2.0 * w[W_LEVEL_ACC] * a
        lx[STEER_LEVEL] += 2.0 * w[W_LEVEL_STEER] * d
        lxx[ACC_LEVEL, ACC_LEVEL] += 2.0 * w[W_LEVEL_ACC]
        lxx[STEER_LEVEL, STEER_LEVEL] += 2.0 * w[W_LEVEL_STEER]
    cost = w[W_LEVEL_ACC] * a * a + w[W_LEVEL_STEER] * d * d
    wu, v = w[W_UNHELD], x[V]
    if wu > 0.0 and (v < w[SPEED_LO] or v > w[SPEED_HI]):
        held = w[SPEED_LO] - v if v < w[SPEED_LO] else w[SPEED_HI] - v
        r = max(held - a, 0.0) if v < w[SPEED_LO] else min(held - a, 0.0)  # dr/dv = dr/da = -1 where r != 0
        if r != 0.0:
            cost += wu * r * r
            if with_derivatives:
                g, h = -2.0 * wu * r, 2.0 * wu
                lx[V] += g
                lx[ACC_LEVEL] += g
                lxx[V, V] += h
                lxx[V, ACC_LEVEL] += h
                lxx[ACC_LEVEL, V] += h
                lxx[ACC_LEVEL, ACC_LEVEL] += h
    wb = w[W_BEYOND]
    if wb > 0.0:
        over = max(a - w[COMFORT_A_HI], w[COMFORT_A_LO] - a, 0.0)  # the limits straddle 0: one side at most
        if over > 0.0:
            sign = 1.0 if a > w[COMFORT_A_HI] else -1.0
            cost += wb * over * over
            if with_derivatives:
                lx[ACC_LEVEL] += 2.0 * wb * over * sign
                lxx[ACC_LEVEL, ACC_LEVEL] += 2.0 * wb
        lat, dv, dd = lateral_acceleration(x[V], d, w[HALF_LENGTH])
        over = abs(lat) - w[COMFORT_LAT]
        if over > 0.0:
            sign = 1.0 if lat > 0.0 else -1.0
            jv, jd = sign * dv, sign * dd
            cost += wb * over * over
            if with_derivatives:
                g = 2.0 * wb
                lx[V] += g * over * jv
                lx[STEER_LEVEL] += g * over * jd
                lxx[V, V] += g * jv * jv
                lxx[V, STEER_LEVEL] += g * jv * jd
                lxx[STEER_LEVEL, V] += g * jv * jd
                lxx[STEER_LEVEL, STEER_LEVEL] += g * jd * jd
    return cost


@njit_inline
def headway_cost(x, s, theta_r, gap_s, w, lx, lxx, with_derivatives):
    """``w_headway r^2`` with ``r = max(0, s0 + v T - gap)`` the shortfall of the gap to the lane's leader.

    ``gap = gap_s - s``: ``s`` is the ego's arc length on the reference (from the projection) and
    ``gap_s`` where the gap closes (the leader's rear minus the ego's half length) [m]; NaN: no leader.
    The arc length moves with the position along the reference's tangent ``theta_r``.
    """
    if not np.isfinite(gap_s) or w[W_HEADWAY] == 0.0:
        return 0.0
    r = w[S_HEADWAY] + x[V] * w[T_HEADWAY] - (gap_s - s)
    if r <= 0.0:
        return 0.0
    if with_derivatives:
        g = 2.0 * w[W_HEADWAY]
        j0, j1, j2 = np.cos(theta_r), np.sin(theta_r), w[T_HEADWAY]
        lx[PX] += g * r * j0
        lx[PY] += g * r * j1
        lx[V] += g * r * j2
        jac = (j0, j1, j2)
        idx = (PX, PY, V)
        for a in range(3):
            for b in range(3):
                lxx[idx[a], idx[b]] += g * jac[a] * jac[b]
    return w[W_HEADWAY] * r * r
