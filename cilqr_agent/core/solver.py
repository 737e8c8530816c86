"""Constrained iterative LQR (Chen, Zhan, Tomizuka, ITSC 2017), compiled with numba.

One iteration from controls ``U: (N, 2)`` and their rollout ``X: (N+1, n)`` (``n`` the model's state size):

1. linearise the dynamics (``A_k, B_k``) and quadratise the cost (Gauss-Newton);
2. linearise every constraint and shape it by the barrier ``b = q1 exp(q2 c)``:
   ``grad_b = b'(c) grad_c``, ``hess_b = b''(c) grad_c grad_c^T``;
3. Riccati backward pass with Levenberg-Marquardt ``mu I`` on ``Q_uu`` (not positive definite: raise
   ``mu`` and redo the pass);
4. forward pass ``u = u_bar + alpha k + K (x - x_bar)`` through the true nonlinear model, with a
   backtracking line search accepted on sufficient decrease of the *true barrier-augmented cost of the
   new trajectory*;
5. stop on a small relative decrease, the iteration budget or the time budget.

A plan that converges while a constraint is still violated gets a steeper barrier (``q1 *= growth``, at
most ``max_updates`` times) and the iterations go on; a feasible one, with ``q2_final`` set, gets a
sharper barrier (``q2`` times ``Q2_SHARPENING``, up to ``q2_final``), so that it may ride as close to the
obstacles and the road's edges as the hard-constrained optimum does (:func:`_iteration_loop`). Only those, the
collision constraints, are sharpened: the control bounds, the comfort limits and the headway floor keep the
problem's own ``q2`` and its margin, which leaves a comfortable plan room to answer the traffic's next move (plans
that rode their comfort limits cost collisions at junctions). A receding-horizon warm start passes the sharpness it
ended at; where the traffic's moves have pushed it into a constraint it starts from the problem's own instead, from
which Newton's steps recover far faster (about ``1/q2`` of a scaled violation per iteration).

A cold solve starts from the cheapest of a few open-loop manoeuvres; where it ends infeasible it is solved again
from the next cheapest, up to ``cold_start_retries`` times (:meth:`CILQRSolver._retry`).

The numerical kernels are nopython numba functions, the iteration loop too (each call from Python type-checks
every argument, the problem's fields included); with a time budget, the loop is called one iteration at a time,
so that the clock can be read between iterations (an anytime answer: the accepted iterate is always the best
found so far).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ._jit import njit, njit_inline
from ..config import BarrierConfig, SolverOptions
from .constraints import (N_LEVEL, N_ROAD, Z_NEGLIGIBLE, barrier, control_bound, ellipse_gradient, ellipse_value,
                          headway_floor, lateral_jerk_constraints, level_constraints, road_constraints)
from .costs import W_TERMINAL, control_cost, headway_cost, level_cost, point_cost, tracking_cost
from .dynamics import (MODEL_RATES, N_CONTROL, N_RATES_STATE, N_STATE, STEER, STEER_LEVEL, V, jacobians,
                       rates_for_levels, rollout, step)
from ..errors import ProblemError
from .problem import Problem
from .reference import project


COLD_START_ACCELERATIONS = (0.0, -1.0, -3.0, -5.0, 1.0)  # [m/s^2] constant accelerations tried for a cold start
COLD_START_LANE_OFFSET = 4.0        # [m] sideways shift of the lane-change guesses (one lane)
COLD_START_LANE_CHANGE_TIME = 3.0   # [s] their duration
COLD_START_MIN_LANE_CHANGE_SPEED = 5.0  # [m/s] slower than this, the lane-change guesses gather speed first:
COLD_START_SLOW_ACCELERATION = 1.5  # [m/s^2] ... they accelerate at this ...
COLD_START_PULL_OUT_STEERING = 0.5  # [rad] ... and steer this much (pulling out from behind a stopped car)
COLD_START_LOOKAHEAD = 8.0         # [m] the pull-away guess (from standstill) aims this far ahead
COLD_START_LATERAL_FRACTION = 0.7  # [-] ... and gathers speed while its bend asks less than this of the limit
COLD_START_RATE_MARGIN = 0.8        # [-] the rates model's guesses steer at this fraction of the lateral-jerk limit

MU_FLOOR = 1e-6             # [cost / control^2, as Q_uu] a raised mu is at least this (a raise from mu_min jumps here)
NO_DESCENT_FRACTION = 1e-3  # [-] converged when the expected decrease is below this times tolerance max(|cost|, 1)
Q2_SHARPENING = 4.0         # [-] factor of q2 per sharpening step once feasible (up to q2_final): 10, 40, 160,
                            # 320 takes 35 iterations a cold solve on the bench where doubling took 42, at one cost
Q1_MAX_SLACK = 1e-12        # [-] relative: q1 grown to its ceiling by repeated products may round just above it
LINE_SEARCH_SHRINK = 0.5    # [-] alpha = 1, 1/2, 1/4, ...
VIOLATION_KINDS = ("control", "road", "obstacle", "comfort", "headway")  # the groups of constraints reported
VIOL_CONTROL, VIOL_ROAD, VIOL_OBSTACLE, VIOL_COMFORT, VIOL_HEADWAY = range(len(VIOLATION_KINDS))  # their places in ``viol``
MOTION_KINDS = ("control", "comfort")  # the limits on the ego's own motion (``BarrierConfig.motion_tolerance``)


class Status(enum.Enum):
    """Why a solve ended."""

    CONVERGED = "converged"                      # relative decrease below tolerance
    MAX_ITERATIONS = "max_iterations"            # iteration budget spent
    TIME_BUDGET = "time_budget"                  # wall-clock budget spent (best iterate returned)
    LINE_SEARCH_FAILED = "line_search_failed"    # no step decreased the cost even at mu_max
    NOT_POSITIVE_DEFINITE = "not_positive_definite"  # Q_uu stayed indefinite up to mu_max
    NON_FINITE = "non_finite"                    # the initial rollout or its cost is not finite
    EVALUATED = "evaluated"                      # evaluate(): the given controls, not optimised


@dataclass(frozen=True)
class IterationRecord:
    """One accepted (or final, failed) iteration."""

    iteration: int
    cost: float                 # barrier-augmented cost after the iteration
    alpha: float                # accepted step (0 when none was)
    mu: float                   # regularisation used by the backward pass
    expected_reduction: float   # -(alpha dV1 + alpha^2 dV2) of the accepted step
    max_violation: float        # largest scaled constraint value (<= 0 is feasible)
    q1: float                   # barrier scale in force
    q2: float = 10.0            # barrier sharpness in force


@dataclass(frozen=True)
class SolveResult:
    """What :meth:`CILQRSolver.solve` returns.

    Attributes:
        states: ``(N+1, n)``; controls: ``(N, 2)``.
        cost: barrier-augmented cost at the end (with the final ``q1``).
        objective: the objective alone (the paper's four terms and ours), without barrier terms.
        max_violation: ``max(0, c)`` over every scaled constraint of the horizon (0: all satisfied);
            ``violations`` splits it by ``VIOLATION_KINDS``: ``control``, ``road``, ``obstacle``, ``comfort``
            (the rates model's level and lateral-jerk limits) and ``headway`` (the time-gap floor, in metres).
        iterations: accepted iterations; status: why it stopped; history: per-iteration records.
        solve_time_s: wall-clock time of the solve [s].
        tolerance: largest violation still called feasible; ``motion_tolerance`` that of ``MOTION_KINDS`` (None:
            ``tolerance``).
        max_constraint: the largest scaled constraint value itself (negative: the margin left).
        q1, q2: the barrier scale and sharpness at the end (after any continuation steps).
        attempts: solves from different starts (1, or more where a cold solve ended infeasible and others were
            tried: see ``SolverOptions.cold_start_retries``); ``iterations`` and ``history`` are those of the one
            returned, ``total_iterations`` those of every attempt.
    """

    states: np.ndarray
    controls: np.ndarray
    cost: float
    objective: float
    max_violation: float
    violations: dict[str, float]
    iterations: int
    status: Status
    history: tuple[IterationRecord, ...]
    solve_time_s: float
    tolerance: float = 0.0
    motion_tolerance: float | None = None
    max_constraint: float = -np.inf
    q1: float = 1.0
    q2: float = 10.0
    attempts: int = 1
    total_iterations: int | None = None

    def __post_init__(self) -> None:
        if self.total_iterations is None:
            object.__setattr__(self, "total_iterations", self.iterations)

    @property
    def feasible(self) -> bool:
        """Every constraint holds to within ``tolerance`` (the barrier's ``violation_tolerance``; its
        ``motion_tolerance`` for ``MOTION_KINDS``)."""
        if self.motion_tolerance is None:
            return bool(self.max_violation <= self.tolerance)
        return all(v <= (self.motion_tolerance if kind in MOTION_KINDS else self.tolerance)
                   for kind, v in self.violations.items())


# ----------------------------------------------------------------------------------------------
# Kernels. Those that read the problem take it as one KernelProblem (built once per solve by
# kernel_problem), and the barrier's q1, q2 as arguments of their own, since those change during a solve.

KernelProblem = collections.namedtuple("KernelProblem", (
    "model_id", "model_params", "ref_s0", "ref_h", "ref_coef", "reference_points", "weights",
    "u_prev", "u_min", "u_max", "road_s0", "road_h", "road_right", "road_left", "road_bounded", "road_relief",
    "half_length", "half_width", "obstacle_centers", "obstacle_cos_sin", "obstacle_half_axes", "obstacle_boxes",
    "circle_offsets", "circle_reach",
    "level_bounds", "level_scales", "steer_bounds", "lateral_jerk", "level_sharpness", "leader_gap_s", "floor_gap",
    "floor_time", "q2_soft"))
KernelProblem.__doc__ = """A :class:`~cilqr_agent.core.problem.Problem` as the numba kernels read it (float64 arrays).

``N`` is the horizon, ``J`` the number of obstacles, ``C`` that of the ego's covering circles, ``K`` the
reference's spline segments.

Fields:
    model_id: int, the vehicle model (``dynamics.MODEL_IDS``); model_params: ``(N_MODEL_PARAMS,)``
        its parameter vector (``VehicleModel.params``).
    ref_s0, ref_h: float, the reference's first knot and knot spacing [m]; ref_coef: ``(K, 2, 4)`` its
        spline coefficients (see :class:`~cilqr_agent.core.reference.ReferenceCurve`).
    reference_points: ``(N+1, 2)`` time-indexed reference points of the ``W_POINT`` term [m].
    weights: ``(N_WEIGHTS,)`` in the layout of :mod:`cilqr_agent.core.costs`.
    u_prev, u_min, u_max: ``(N_CONTROL,)`` the previous step's control and the control bounds.
    road_s0, road_h, road_right, road_left: the road's edges as offsets from the reference [m] at arc lengths
        ``road_s0 + i road_h`` (:class:`~cilqr_agent.core.drivable.RoadProfile`; ``-inf, inf``: none);
        road_bounded: bool, whether any of them is finite (the kernels skip the road constraints otherwise);
        road_relief: ``(N+1,)`` how far beyond them the corners may be at each step [m].
    half_length, half_width: float, half the ego's size [m], for the road-edge corners.
    obstacle_centers: ``(N+1, J, 2)`` predicted ellipse centres [m].
    obstacle_cos_sin: ``(N+1, J, 2)`` cos and sin of the predicted headings.
    obstacle_half_axes: ``(N+1, J, 2)`` the ellipses' half axes ``(a, b)`` [m].
    obstacle_boxes: ``(J, 5)`` each obstacle's centres' bounding box over the horizon ``[x_min, x_max, y_min,
        y_max]`` and its largest half axis [m], for the broad phase of :func:`_near_obstacles`.
    circle_offsets: ``(C,)`` centres of the ego's covering circles along its heading [m];
    circle_reach: float, the largest of their distances from the ego's centre [m] (0 without circles).
    level_bounds: ``(N+1, 3)`` the rates model's per-step ``[a_min, a_max, a_lat_max]`` [m/s^2];
        level_scales: ``(3,)`` their constraints' scales; steer_bounds: ``(2,)`` the steering's [rad];
        lateral_jerk: float, the lateral-jerk limit [m/s^3] (the rates model only).
    level_sharpness: float, the barrier's ``q2`` on those level limits is this times ``q2``.
    leader_gap_s: ``(N+1,)`` where the gap to the lane's leader closes, in the reference's arc length [m]
        (NaN: no leader); floor_gap: ``(N+1,)`` and floor_time: float, the headway floor
        ``gap >= floor_gap + v floor_time`` [m], [s].
    q2_soft: float, the barrier's ``q2`` on every constraint but the collision ones (control bounds, comfort limits,
        headway floor): the problem's own, whatever the continuation does to the ``q2`` of the obstacles and the road.
"""


def kernel_problem(problem: Problem) -> KernelProblem:
    """The kernels' view of ``problem`` (the arrays are shared with it, not copied)."""
    ref, obs, profile = problem.reference, problem.obstacles, problem.road_profile
    cos_sin = np.ascontiguousarray(np.stack([np.cos(obs.headings), np.sin(obs.headings)], axis=-1))
    offsets = problem.circle_offsets
    return KernelProblem(
        model_id=problem.model.model_id, model_params=problem.model.params,
        ref_s0=ref.s0, ref_h=ref.h, ref_coef=ref.coef, reference_points=problem.reference_points,
        weights=problem.weights, u_prev=problem.u_prev, u_min=problem.u_min, u_max=problem.u_max,
        road_s0=float(profile.s0), road_h=float(profile.h), road_right=profile.right, road_left=profile.left,
        road_bounded=profile.bounded,
        road_relief=problem.road_relief,
        half_length=float(problem.ego_half_size[0]), half_width=float(problem.ego_half_size[1]),
        obstacle_centers=obs.centers, obstacle_cos_sin=cos_sin, obstacle_half_axes=obs.half_axes,
        obstacle_boxes=_obstacle_boxes(obs.centers, obs.half_axes),
        circle_offsets=offsets, circle_reach=float(np.max(np.abs(offsets))) if offsets.shape[0] else 0.0,
        level_bounds=problem.level_bounds, level_scales=problem.level_scales, steer_bounds=problem.steer_bounds,
        lateral_jerk=float(problem.lateral_jerk), level_sharpness=float(problem.level_sharpness),
        leader_gap_s=problem.leader_gap_s,
        floor_gap=problem.floor_gap, floor_time=float(problem.floor_time), q2_soft=float(problem.q2))


@njit
def _obstacle_boxes(centers, half_axes):
    """``(J, 5)``: each obstacle's centres' bounding box over the horizon and its largest half axis."""
    J = centers.shape[1]
    boxes = np.empty((J, 5))
    for j in range(J):
        boxes[j, 0] = boxes[j, 2] = np.inf
        boxes[j, 1] = boxes[j, 3] = boxes[j, 4] = -np.inf
        for k in range(centers.shape[0]):
            boxes[j, 0] = min(boxes[j, 0], centers[k, j, 0])
            boxes[j, 1] = max(boxes[j, 1], centers[k, j, 0])
            boxes[j, 2] = min(boxes[j, 2], centers[k, j, 1])
            boxes[j, 3] = max(boxes[j, 3], centers[k, j, 1])
            boxes[j, 4] = max(boxes[j, 4], half_axes[k, j, 0], half_axes[k, j, 1])
    return boxes


CULL_MARGIN = 1e-6  # [-] relative: an obstacle is culled only this clearly beyond the broad phase's radius


@njit
def _near_obstacles(prob, X, q2):
    """The obstacles that may matter to the trajectory ``X`` (its stages after the start), in order: all
    but those whose bounding box over the horizon is, in x or in y, farther from the box of the ego's
    centres than :func:`_far`'s largest radius -- those are far at every stage, and their terms vanish."""
    boxes = prob.obstacle_boxes
    x_lo, x_hi, y_lo, y_hi = np.inf, -np.inf, np.inf, -np.inf
    for k in range(1, X.shape[0]):
        x_lo, x_hi = min(x_lo, X[k, 0]), max(x_hi, X[k, 0])
        y_lo, y_hi = min(y_lo, X[k, 1]), max(y_hi, X[k, 1])
    near = np.empty(boxes.shape[0], np.int64)
    count = 0
    for j in range(boxes.shape[0]):
        r = (_negligible_radius(q2) * boxes[j, 4] + prob.circle_reach) * (1.0 + CULL_MARGIN)
        gap = max(boxes[j, 0] - x_hi, x_lo - boxes[j, 1], boxes[j, 2] - y_hi, y_lo - boxes[j, 3])
        if not gap > r:  # (a NaN trajectory keeps every obstacle)
            near[count] = j
            count += 1
    return near[:count]


@njit
def _project_start(ref_s0, ref_h, ref_coef, x0, proj):
    """Project the start state: a global search along the reference (every trajectory of a solve starts
    there, so this is done once per solve, into the first row of each ``proj`` buffer). The reference's
    fields, not the whole kernel problem: a call from Python costs a type check of every argument."""
    s, d, th, gx, gy = project(ref_s0, ref_h, ref_coef, x0[0], x0[1], np.nan)
    proj[0, 0], proj[0, 1], proj[0, 2], proj[0, 3], proj[0, 4] = s, d, th, gx, gy


@njit
def _project_rest(prob, X, proj):
    """Project the states after the start on the reference; each stage starts from the previous s*
    (``proj[0]`` is the start's, from :func:`_project_start`)."""
    s0, h, coef = prob.ref_s0, prob.ref_h, prob.ref_coef
    s_guess = proj[0, 0]
    for k in range(1, X.shape[0]):
        s, d, th, gx, gy = project(s0, h, coef, X[k, 0], X[k, 1], s_guess)
        proj[k, 0], proj[k, 1], proj[k, 2], proj[k, 3], proj[k, 4] = s, d, th, gx, gy
        s_guess = s


@njit
def _evaluate(prob, X, U, proj, q1, q2, viol, cutoff):
    """Barrier-augmented cost and objective of ``(X, U)``; fills ``proj`` (its first row, the start's, must
    be there already) and ``viol`` (the largest constraint value of each of ``VIOLATION_KINDS``).

    Every term is non-negative, so once the running total exceeds ``cutoff`` the cost can only be larger:
    the evaluation stops there and returns ``(inf, inf)`` (``proj`` and ``viol`` then partly filled)."""
    N = U.shape[0]
    n = X.shape[1]
    # The problem's fields, read once: inside the loop every read of an array field costs a reference count.
    w, points, offsets = prob.weights, prob.reference_points, prob.circle_offsets
    ocent, ohead, oaxes = prob.obstacle_centers, prob.obstacle_cos_sin, prob.obstacle_half_axes
    u_prev, u_min, u_max = prob.u_prev, prob.u_min, prob.u_max
    leader_gap_s, floor_gap, floor_time = prob.leader_gap_s, prob.floor_gap, prob.floor_time
    road_s0, road_h, road_right, road_left = prob.road_s0, prob.road_h, prob.road_right, prob.road_left
    half_length, half_width = prob.half_length, prob.half_width
    lateral_jerk, reach = prob.lateral_jerk, prob.circle_reach
    level_bounds, level_scales, steer_bounds = prob.level_bounds, prob.level_scales, prob.steer_bounds
    rates = prob.model_id == MODEL_RATES
    road = prob.road_bounded
    # The continuation sharpens the collision constraints only (see the module's docstring).
    q2s = prob.q2_soft
    q2_levels = q2s * prob.level_sharpness
    _project_rest(prob, X, proj)
    near = _near_obstacles(prob, X, q2)
    dummy4 = np.empty(n)
    dummy44 = np.empty((n, n))
    dummy2 = np.empty(N_CONTROL)
    dummy22 = np.empty((N_CONTROL, N_CONTROL))
    croad = np.empty(N_ROAD)
    groad = np.empty((N_ROAD, N_STATE))
    clevel = np.empty(N_LEVEL)
    glevel = np.empty((N_LEVEL, n))
    objective = 0.0
    bar = 0.0
    viol[:] = -np.inf
    for k in range(N + 1):
        if objective + bar > cutoff:
            return np.inf, np.inf
        x = X[k]
        scale = w[W_TERMINAL] if k == N else 1.0
        objective += tracking_cost(x, proj[k, 1], proj[k, 2], proj[k, 3], proj[k, 4], w, scale,
                                   dummy4, dummy44, with_derivatives=False)
        objective += point_cost(x, points[k, 0], points[k, 1], w, scale, dummy4, dummy44, with_derivatives=False)
        if k < N:
            u = U[k]
            objective += control_cost(u, u_prev, w, k == 0, dummy2, dummy22, with_derivatives=False)
            for i in range(N_CONTROL):
                for upper in (True, False):
                    c, _ = control_bound(u, i, u_min, u_max, upper)
                    bar += barrier(c, q1, q2s)[0]
                    viol[VIOL_CONTROL] = max(viol[VIOL_CONTROL], c)
            if rates:
                for upper in (True, False):
                    c, _, _ = lateral_jerk_constraints(x[V], u[STEER], lateral_jerk, half_length, upper)
                    bar += barrier(c, q1, q2s)[0]
                    viol[VIOL_COMFORT] = max(viol[VIOL_COMFORT], c)
        if k == 0:
            continue  # the start state is given: its constraints cannot be acted on
        if rates:
            objective += level_cost(x, w, dummy4, dummy44, with_derivatives=False)
            _level_constraints(level_bounds[k], level_scales, steer_bounds, half_length, x, clevel, glevel)
            for i in range(N_LEVEL):
                bar += barrier(clevel[i], q1, q2_levels)[0]
                viol[VIOL_COMFORT] = max(viol[VIOL_COMFORT], clevel[i])
        gap_s = leader_gap_s[k]
        if np.isfinite(gap_s):
            objective += headway_cost(x, proj[k, 0], proj[k, 2], gap_s, w, dummy4, dummy44, with_derivatives=False)
            c, _, _, _ = headway_floor(x, proj[k, 0], proj[k, 2], gap_s, floor_gap[k], floor_time)
            bar += barrier(c, q1, q2s)[0]
            viol[VIOL_HEADWAY] = max(viol[VIOL_HEADWAY], c)
        if road:
            road_constraints(x, proj[k, 0], proj[k, 1], proj[k, 2], proj[k, 3], proj[k, 4], road_s0, road_h,
                             road_right, road_left, half_length, half_width, croad, groad)
            for i in range(N_ROAD):
                croad[i] -= prob.road_relief[k]
                bar += barrier(croad[i], q1, q2)[0]
                viol[VIOL_ROAD] = max(viol[VIOL_ROAD], croad[i])
        ct, st = np.cos(x[3]), np.sin(x[3])
        for j in near:
            if _far(x[0], x[1], ocent[k, j, 0], ocent[k, j, 1], oaxes[k, j, 0], oaxes[k, j, 1], reach, q2):
                continue
            for m in range(offsets.shape[0]):
                c = ellipse_value(x, ct, st, offsets[m], ocent[k, j, 0], ocent[k, j, 1], ohead[k, j, 0],
                                  ohead[k, j, 1], oaxes[k, j, 0], oaxes[k, j, 1])
                viol[VIOL_OBSTACLE] = max(viol[VIOL_OBSTACLE], c)
                if q2 * c > Z_NEGLIGIBLE:
                    bar += barrier(c, q1, q2)[0]
    return objective + bar, objective


@njit
def _quadratize(prob, X, U, proj, q1, q2, A, B, lx, lu, lxx, luu, lux):
    """Dynamics Jacobians and the barrier-augmented cost's gradient and Hessian along ``(X, U)``."""
    N = U.shape[0]
    n = X.shape[1]
    # The problem's fields, read once (see _evaluate).
    model_id, model_params = prob.model_id, prob.model_params
    w, points, offsets = prob.weights, prob.reference_points, prob.circle_offsets
    ocent, ohead, oaxes = prob.obstacle_centers, prob.obstacle_cos_sin, prob.obstacle_half_axes
    u_prev, u_min, u_max = prob.u_prev, prob.u_min, prob.u_max
    leader_gap_s, floor_gap, floor_time = prob.leader_gap_s, prob.floor_gap, prob.floor_time
    road_s0, road_h, road_right, road_left = prob.road_s0, prob.road_h, prob.road_right, prob.road_left
    half_length, half_width = prob.half_length, prob.half_width
    lateral_jerk, reach = prob.lateral_jerk, prob.circle_reach
    level_bounds, level_scales, steer_bounds = prob.level_bounds, prob.level_scales, prob.steer_bounds
    rates = model_id == MODEL_RATES
    road = prob.road_bounded
    # The continuation sharpens the collision constraints only (see the module's docstring).
    q2s = prob.q2_soft
    q2_levels = q2s * prob.level_sharpness
    near = _near_obstacles(prob, X, q2)
    croad = np.empty(N_ROAD)
    groad = np.empty((N_ROAD, N_STATE))  # road_constraints writes every entry: its gradients are the motion state's
    clevel = np.empty(N_LEVEL)
    glevel = np.empty((N_LEVEL, n))
    g = np.zeros(N_STATE)  # the gradient of a constraint of the motion state (an ellipse, the headway floor)
    lx[:] = 0.0
    lu[:] = 0.0
    lxx[:] = 0.0
    luu[:] = 0.0
    lux[:] = 0.0
    for k in range(N + 1):
        x, lx_k, lxx_k = X[k], lx[k], lxx[k]
        scale = w[W_TERMINAL] if k == N else 1.0
        tracking_cost(x, proj[k, 1], proj[k, 2], proj[k, 3], proj[k, 4], w, scale, lx_k, lxx_k,
                      with_derivatives=True)
        point_cost(x, points[k, 0], points[k, 1], w, scale, lx_k, lxx_k, with_derivatives=True)
        if k < N:
            u, lu_k, luu_k, lux_k = U[k], lu[k], luu[k], lux[k]
            jacobians(model_id, model_params, x, u, A[k], B[k])
            control_cost(u, u_prev, w, k == 0, lu_k, luu_k, with_derivatives=True)
            for i in range(N_CONTROL):
                for upper in (True, False):
                    c, dc = control_bound(u, i, u_min, u_max, upper)
                    _, db, d2b = barrier(c, q1, q2s)
                    lu_k[i] += db * dc
                    luu_k[i, i] += d2b * dc * dc
            if rates:
                for upper in (True, False):
                    c, gv, gs = lateral_jerk_constraints(x[V], u[STEER], lateral_jerk, half_length, upper)
                    _, db, d2b = barrier(c, q1, q2s)
                    lx_k[V] += db * gv
                    lxx_k[V, V] += d2b * gv * gv
                    lu_k[STEER] += db * gs
                    luu_k[STEER, STEER] += d2b * gs * gs
                    lux_k[STEER, V] += d2b * gs * gv
        if k == 0:
            continue
        if rates:
            level_cost(x, w, lx_k, lxx_k, with_derivatives=True)
            _level_constraints(level_bounds[k], level_scales, steer_bounds, half_length, x, clevel, glevel)
            for i in range(N_LEVEL):
                _, db, d2b = barrier(clevel[i], q1, q2_levels)
                _add_outer(lx_k, lxx_k, glevel[i], db, d2b, N_RATES_STATE)  # the rates model: n == N_RATES_STATE
        gap_s = leader_gap_s[k]
        if np.isfinite(gap_s):
            headway_cost(x, proj[k, 0], proj[k, 2], gap_s, w, lx_k, lxx_k, with_derivatives=True)
            c, g0, g1, g2 = headway_floor(x, proj[k, 0], proj[k, 2], gap_s, floor_gap[k], floor_time)
            _, db, d2b = barrier(c, q1, q2s)
            g[:] = 0.0
            g[0], g[1], g[V] = g0, g1, g2
            _add_outer(lx_k, lxx_k, g, db, d2b, N_STATE)
        if road:
            road_constraints(x, proj[k, 0], proj[k, 1], proj[k, 2], proj[k, 3], proj[k, 4], road_s0, road_h,
                             road_right, road_left, half_length, half_width, croad, groad)
            for i in range(N_ROAD):
                _, db, d2b = barrier(croad[i] - prob.road_relief[k], q1, q2)
                _add_outer(lx_k, lxx_k, groad[i], db, d2b, N_STATE)
        ct, st = np.cos(x[3]), np.sin(x[3])
        for j in near:
            if _far(x[0], x[1], ocent[k, j, 0], ocent[k, j, 1], oaxes[k, j, 0], oaxes[k, j, 1], reach, q2):
                continue
            for m in range(offsets.shape[0]):
                c = ellipse_value(x, ct, st, offsets[m], ocent[k, j, 0], ocent[k, j, 1], ohead[k, j, 0],
                                  ohead[k, j, 1], oaxes[k, j, 0], oaxes[k, j, 1])
                if q2 * c <= Z_NEGLIGIBLE:
                    continue  # far outside: the barrier and its derivatives vanish
                ellipse_gradient(x, ct, st, offsets[m], ocent[k, j, 0], ocent[k, j, 1], ohead[k, j, 0],
                                 ohead[k, j, 1], oaxes[k, j, 0], oaxes[k, j, 1], g)
                _, db, d2b = barrier(c, q1, q2)
                _add_outer(lx_k, lxx_k, g, db, d2b, N_STATE)


@njit_inline
def _far(px, py, cx, cy, a, b, reach, q2):
    """Broad phase: every ego circle (within ``reach`` of the ego's centre ``(px, py)``) is so far outside
    the ellipse (centre ``(cx, cy)``, half axes ``a, b``) that its barrier is negligible: outside the circle
    of radius ``_negligible_radius(q2) max(a, b)``.
    Scalars, not rows of the arrays: a row is a view, and each costs reference counting in the loops."""
    dx = px - cx
    dy = py - cy
    r = _negligible_radius(q2) * max(a, b) + reach
    return dx * dx + dy * dy > r * r


@njit_inline
def _negligible_radius(q2):
    """``sqrt(q)`` beyond which an ellipse's barrier is negligible (``q >= 1 + 40/q2``, i.e. ``q2 c <= -40``),
    in half axes: the broad phases' radius per unit of the larger half axis."""
    return np.sqrt(1.0 - Z_NEGLIGIBLE / q2)


@njit_inline
def _level_constraints(bounds, scales, steer_bounds, half_length, x, c, g):
    """The rates model's level constraints at one step, of its ``bounds`` row (see :func:`level_constraints`)."""
    level_constraints(x, bounds[0], bounds[1], scales[0], steer_bounds[0], steer_bounds[1], scales[1], bounds[2],
                      scales[2], half_length, c, g)


@njit_inline
def _add_outer(lx, lxx, g, db, d2b, size):
    """``l_x += db g``, ``l_xx += d2b g g^T`` over the first ``size`` entries of ``g``: ``N_STATE`` for a constraint
    of the motion state only (the ellipses, the road's edges, the headway floor), ``N_RATES_STATE`` for the rates
    model's level limits; constants, so that the loops compile to straight-line code."""
    for i in range(size):
        if g[i] == 0.0:
            continue
        lx[i] += db * g[i]
        for j in range(size):
            lxx[i, j] += d2b * g[i] * g[j]


@njit
def _backward(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV):
    """Riccati pass; gains into ``K: (N, 2, n)`` and ``kff: (N, 2)``. False if ``Q_uu`` is not PD.

    The models' two state sizes reach :func:`_riccati` as constants: its loops over the state then have a length
    known when they are compiled and become straight-line code, twice as fast (the same operations in the same
    order, so the same gains to the bit)."""
    n = A.shape[1]
    if n == N_STATE:
        return _riccati(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV, N_STATE)
    if n == N_RATES_STATE:
        return _riccati(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV, N_RATES_STATE)
    return _riccati(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV, n)


@njit_inline
def _riccati(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV, n):
    """:func:`_backward` for states of size ``n``."""
    N = A.shape[0]
    Vx = lx[N].copy()
    Vxx = lxx[N].copy()
    Qx = np.empty(n)
    Qu = np.empty(N_CONTROL)
    Qxx = np.empty((n, n))
    Quu = np.empty((N_CONTROL, N_CONTROL))
    Qux = np.empty((N_CONTROL, n))
    VA = np.empty((n, n))
    VB = np.empty((n, N_CONTROL))
    dV[0] = 0.0
    dV[1] = 0.0
    for k in range(N - 1, -1, -1):
        Ak, Bk = A[k], B[k]
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += Vxx[i, m] * Ak[m, j]
                VA[i, j] = acc
            for j in range(N_CONTROL):
                acc = 0.0
                for m in range(n):
                    acc += Vxx[i, m] * Bk[m, j]
                VB[i, j] = acc
        for i in range(n):
            acc = lx[k, i]
            for m in range(n):
                acc += Ak[m, i] * Vx[m]
            Qx[i] = acc
            for j in range(n):
                acc = lxx[k, i, j]
                for m in range(n):
                    acc += Ak[m, i] * VA[m, j]
                Qxx[i, j] = acc
        for i in range(N_CONTROL):
            acc = lu[k, i]
            for m in range(n):
                acc += Bk[m, i] * Vx[m]
            Qu[i] = acc
            for j in range(N_CONTROL):
                acc = luu[k, i, j]
                for m in range(n):
                    acc += Bk[m, i] * VB[m, j]
                Quu[i, j] = acc
            Quu[i, i] += mu
            for j in range(n):
                acc = lux[k, i, j]
                for m in range(n):
                    acc += Bk[m, i] * VA[m, j]
                Qux[i, j] = acc
        # Q_uu is inverted in closed form, as the 2 x 2 matrix it is (N_CONTROL = 2).
        q01 = 0.5 * (Quu[0, 1] + Quu[1, 0])
        det = Quu[0, 0] * Quu[1, 1] - q01 * q01
        if not (Quu[0, 0] > 0.0 and det > 0.0 and np.isfinite(det)):
            return False
        i00, i11, i01 = Quu[1, 1] / det, Quu[0, 0] / det, -q01 / det
        kff[k, 0] = -(i00 * Qu[0] + i01 * Qu[1])
        kff[k, 1] = -(i01 * Qu[0] + i11 * Qu[1])
        for j in range(n):
            K[k, 0, j] = -(i00 * Qux[0, j] + i01 * Qux[1, j])
            K[k, 1, j] = -(i01 * Qux[0, j] + i11 * Qux[1, j])
        k0, k1 = kff[k, 0], kff[k, 1]
        dV[0] += k0 * Qu[0] + k1 * Qu[1]
        dV[1] += 0.5 * (k0 * (Quu[0, 0] * k0 + q01 * k1) + k1 * (q01 * k0 + Quu[1, 1] * k1))
        # V_x = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k;  V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K
        Quu_k0 = Quu[0, 0] * k0 + q01 * k1
        Quu_k1 = q01 * k0 + Quu[1, 1] * k1
        for i in range(n):
            Ki0, Ki1 = K[k, 0, i], K[k, 1, i]
            Vx[i] = (Qx[i] + Ki0 * Quu_k0 + Ki1 * Quu_k1 + Ki0 * Qu[0] + Ki1 * Qu[1]
                     + Qux[0, i] * k0 + Qux[1, i] * k1)
            for j in range(n):
                Kj0, Kj1 = K[k, 0, j], K[k, 1, j]
                QuuK0 = Quu[0, 0] * Kj0 + q01 * Kj1
                QuuK1 = q01 * Kj0 + Quu[1, 1] * Kj1
                Vxx[i, j] = (Qxx[i, j] + Ki0 * QuuK0 + Ki1 * QuuK1 + Ki0 * Qux[0, j] + Ki1 * Qux[1, j]
                             + Qux[0, i] * Kj0 + Qux[1, i] * Kj1)
        for i in range(n):
            for j in range(i + 1, n):
                sym = 0.5 * (Vxx[i, j] + Vxx[j, i])
                Vxx[i, j] = sym
                Vxx[j, i] = sym
    return True


@njit
def _forward(prob, X, U, K, kff, alpha, Xn, Un):
    """``u_k = u_bar_k + alpha k_k + K_k (x_k - x_bar_k)`` rolled through the nonlinear model."""
    Xn[0, :] = X[0]
    for k in range(U.shape[0]):
        for i in range(N_CONTROL):
            acc = U[k, i] + alpha * kff[k, i]
            for j in range(X.shape[1]):
                acc += K[k, i, j] * (Xn[k, j] - X[k, j])
            Un[k, i] = acc
        step(prob.model_id, prob.model_params, Xn[k], Un[k], Xn[k + 1])


@njit
def _line_search(prob, X, U, K, kff, dV1, dV2, cost, armijo, steps, q1, q2, Xn, Un, proj_n, viol_n):
    """Backtracking on ``alpha = 1, 1/2, ...`` (``LINE_SEARCH_SHRINK``): the first step whose true
    barrier-augmented cost of the new trajectory decreases by ``armijo`` times the expected reduction.
    Returns ``(accepted, alpha, cost, objective, expected)``; the new trajectory is left in ``Xn, Un``."""
    alpha = 1.0
    for _ in range(steps):
        _forward(prob, X, U, K, kff, alpha, Xn, Un)
        # A trial costlier than the current plan is rejected whatever its exact cost: stop evaluating there.
        new_cost, new_obj = _evaluate(prob, Xn, Un, proj_n, q1, q2, viol_n, cost)
        expected = -(alpha * dV1 + alpha * alpha * dV2)
        if np.isfinite(new_cost) and cost - new_cost > armijo * expected:
            return True, alpha, new_cost, new_obj, expected
        alpha *= LINE_SEARCH_SHRINK
    return False, 0.0, cost, 0.0, 0.0


# What one iteration's kernel found (_iteration_kernel's first return value).
STEP_ACCEPTED, STEP_NOT_PD, STEP_NO_DESCENT, STEP_REJECTED = range(4)


@njit
def _iteration_kernel(prob, X, U, proj, q1, q2, cost, mu, mu_max, mu_factor, tolerance, armijo, steps,
                      A, B, lx, lu, lxx, luu, lux, K, kff, dV, Xn, Un, proj_n, viol_n):
    """One iteration in one call from Python (each call type-checks the kernel problem anew): quadratise along
    ``(X, U)``, backward pass with ``mu`` raised until ``Q_uu`` is positive definite, line search. Returns
    ``(outcome, mu, alpha, cost, objective, expected)``: ``STEP_ACCEPTED`` (the new trajectory in ``Xn, Un``),
    ``STEP_NOT_PD`` (``mu`` passed ``mu_max``), ``STEP_NO_DESCENT`` (the expected decrease is below
    ``tolerance`` times ``NO_DESCENT_FRACTION`` of the cost) or ``STEP_REJECTED`` (no step size decreased it)."""
    _quadratize(prob, X, U, proj, q1, q2, A, B, lx, lu, lxx, luu, lux)
    while mu <= mu_max and not _backward(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV):
        mu = max(mu * mu_factor, MU_FLOOR)
    if mu > mu_max:
        return STEP_NOT_PD, mu, 0.0, cost, 0.0, 0.0
    dV1, dV2 = dV[0], dV[1]
    if -(dV1 + dV2) <= tolerance * NO_DESCENT_FRACTION * max(abs(cost), 1.0):
        return STEP_NO_DESCENT, mu, 0.0, cost, 0.0, 0.0
    accepted, alpha, new_cost, new_obj, expected = _line_search(prob, X, U, K, kff, dV1, dV2, cost, armijo, steps,
                                                                q1, q2, Xn, Un, proj_n, viol_n)
    if not accepted:
        return STEP_REJECTED, mu, 0.0, cost, 0.0, 0.0
    return STEP_ACCEPTED, mu, alpha, new_cost, new_obj, expected


# How the iteration loop's kernel stopped (_iteration_loop's first return value), and the field places of the
# arrays it reads and writes: the solve's scalars (``state``) and one row of ``history`` per accepted iteration.
LOOP_GOING, LOOP_CONVERGED, LOOP_NOT_PD, LOOP_LINE_SEARCH_FAILED = range(4)
(S_Q1, S_Q2, S_Q1_MAX, S_Q2_MAX, S_COST, S_OBJECTIVE, S_MU, S_ITERATIONS) = range(8)
N_SOLVE_STATE = 8
(H_COST, H_ALPHA, H_MU, H_EXPECTED, H_VIOLATION, H_Q1, H_Q2) = range(7)
N_HISTORY = 7


@njit
def _exceeds(viol, tolerances):
    """Whether some kind's largest constraint value ``viol[i]`` exceeds its tolerance ``tolerances[i]``."""
    for i in range(viol.shape[0]):
        if viol[i] > tolerances[i]:
            return True
    return False


@njit
def _iteration_loop(prob, X, U, proj, viol, state, history, passes, mu_min, mu_max, mu_factor, mu_init, tolerance,
                    armijo, steps, tolerances, growth, A, B, lx, lu, lxx, luu, lux, K, kff, dV, Xn, Un,
                    proj_n, viol_n):
    """Up to ``passes`` iterations (:func:`_iteration_kernel`) from the iterate ``X, U`` (its ``proj, viol``) and the
    scalars ``state`` (``S_*``), in one call from Python. Once they converge at a barrier that is not the last, the
    barrier continues: a plan still inside a constraint gets a steeper barrier (``q1 *= growth``, up to ``q1_max``), a
    feasible one a sharper barrier (``q2`` doubled, up to ``q2_max``), so that it may ride closer to the constraints;
    the cost is evaluated anew and ``mu`` restarts. An accepted step is copied into ``X, U, proj, viol`` and its
    record into the next row of ``history`` (``H_*``). Returns ``(outcome, passes used)``:
    ``LOOP_GOING`` (the passes ran out), ``LOOP_CONVERGED``, ``LOOP_NOT_PD`` or ``LOOP_LINE_SEARCH_FAILED``."""
    q1, q2, q1_max, q2_max = state[S_Q1], state[S_Q2], state[S_Q1_MAX], state[S_Q2_MAX]
    cost, objective, mu, iterations = state[S_COST], state[S_OBJECTIVE], state[S_MU], int(state[S_ITERATIONS])
    outcome = LOOP_GOING
    used = 0
    while used < passes:
        used += 1
        step, mu, alpha, new_cost, new_obj, expected = _iteration_kernel(
            prob, X, U, proj, q1, q2, cost, mu, mu_max, mu_factor, tolerance, armijo, steps, A, B, lx, lu, lxx, luu,
            lux, K, kff, dV, Xn, Un, proj_n, viol_n)
        if step == STEP_NOT_PD:
            outcome = LOOP_NOT_PD
            break
        if step == STEP_REJECTED:
            mu = max(mu * mu_factor, MU_FLOOR)
            if mu > mu_max:
                outcome = LOOP_LINE_SEARCH_FAILED
                break
            continue
        converged = step == STEP_NO_DESCENT  # no descent left to find
        if step == STEP_ACCEPTED:
            relative = (cost - new_cost) / max(abs(cost), 1e-12)
            X[:] = Xn
            U[:] = Un
            proj[:] = proj_n
            viol[:] = viol_n
            cost, objective = new_cost, new_obj
            row = history[iterations]
            row[H_COST], row[H_ALPHA], row[H_MU], row[H_EXPECTED] = cost, alpha, mu, expected
            row[H_VIOLATION], row[H_Q1], row[H_Q2] = viol.max(), q1, q2
            iterations += 1
            mu = max(mu / mu_factor, mu_min)
            converged = relative < tolerance
        if not converged:
            continue
        # Converged at this barrier: continue it, or stop.
        violated = _exceeds(viol, tolerances)
        if violated and q1 * growth <= q1_max * (1 + Q1_MAX_SLACK):
            q1 *= growth
        elif q2 < q2_max and not violated:
            q2 = min(Q2_SHARPENING * q2, q2_max)
        else:
            outcome = LOOP_CONVERGED
            break
        cost, objective = _evaluate(prob, X, U, proj, q1, q2, viol, np.inf)
        mu = mu_init
    state[S_Q1], state[S_Q2], state[S_COST], state[S_OBJECTIVE] = q1, q2, cost, objective
    state[S_MU], state[S_ITERATIONS] = mu, iterations
    return outcome, used


@njit
def _best_rollout(prob, x0, guesses, q1, q2, X, proj, viol, Xn, proj_n, viol_n):
    """The guess ``guesses[i]: (N, 2)`` of lowest cost, in one call from Python: returns ``(i, cost, objective)``
    (``i = -1`` when none has a finite cost) with its rollout, projections and constraint values in ``X, proj,
    viol``; each guess is evaluated in ``Xn, proj_n, viol_n`` only until its running cost passes the best's
    (both ``proj`` buffers must hold the start's projection in their first row)."""
    best, best_cost, best_objective = -1, np.inf, np.nan
    for i in range(guesses.shape[0]):
        cost, objective = _rollout_cost(prob, x0, guesses[i], Xn, proj_n, viol_n, q1, q2, best_cost)
        if cost < best_cost:
            best, best_cost, best_objective = i, cost, objective
            X[:] = Xn
            proj[:] = proj_n
            viol[:] = viol_n
    return best, best_cost, best_objective


_LOOP_STATUS = {LOOP_CONVERGED: Status.CONVERGED, LOOP_NOT_PD: Status.NOT_POSITIVE_DEFINITE,
                LOOP_LINE_SEARCH_FAILED: Status.LINE_SEARCH_FAILED}


# ----------------------------------------------------------------------------------------------


class _Workspace:
    """Arrays of one horizon length, reused across solves."""

    def __init__(self, N: int, n: int) -> None:
        self.N, self.n = N, n
        self.X = np.empty((N + 1, n))
        self.Xn = np.empty((N + 1, n))
        self.Un = np.empty((N, N_CONTROL))
        self.proj = np.empty((N + 1, 5))
        self.proj_n = np.empty((N + 1, 5))
        self.A = np.empty((N, n, n))
        self.B = np.empty((N, n, N_CONTROL))
        self.lx = np.empty((N + 1, n))
        self.lu = np.empty((N, N_CONTROL))
        self.lxx = np.empty((N + 1, n, n))
        self.luu = np.empty((N, N_CONTROL, N_CONTROL))
        self.lux = np.empty((N, N_CONTROL, n))
        self.K = np.empty((N, N_CONTROL, n))
        self.kff = np.empty((N, N_CONTROL))
        self.dV = np.empty(2)
        self.viol = np.empty(len(VIOLATION_KINDS))
        self.viol_n = np.empty(len(VIOLATION_KINDS))


@dataclass
class _SolveState:
    """Where a solve stands: the current iterate and its cost, the barrier in force (and how far the
    continuation may take it), the regularisation and the accepted iterations so far."""

    q1: float                       # barrier scale in force
    q2: float                       # barrier sharpness in force
    q1_max: float = np.inf          # how far the continuation may raise them
    q2_max: float = np.inf
    X: np.ndarray | None = None     # (N+1, n) states, the rollout of U
    U: np.ndarray | None = None     # (N, N_CONTROL) controls
    cost: float = np.nan            # barrier-augmented cost of (X, U) at (q1, q2)
    objective: float = np.nan       # the objective alone
    mu: float = np.nan              # Levenberg-Marquardt regularisation of the next backward pass
    iterations: int = 0
    history: list[IterationRecord] = field(default_factory=list)


class CILQRSolver:
    """The CILQR solver: options and a reusable workspace; :meth:`solve` is the one entry point.

    Example:
        >>> from cilqr_agent import PlannerConfig, Problem, ReferenceCurve, CILQRSolver
        >>> cfg = PlannerConfig()
        >>> ref = ReferenceCurve.fit([[0.0, 0.0], [400.0, 0.0]])
        >>> problem = Problem.build([0.0, 0.5, 20.0, 0.0], ref, cfg, desired_speed=25.0, road=(-2.0, 6.0))
        >>> result = CILQRSolver(cfg.solver, cfg.barrier).solve(problem)
        >>> result.status.value, result.feasible
        ('converged', True)
    """

    def __init__(self, options: SolverOptions | None = None, barrier: BarrierConfig | None = None) -> None:
        self.options = options or SolverOptions()
        self.barrier = barrier or BarrierConfig()
        self._ws: _Workspace | None = None
        # Each of VIOLATION_KINDS' tolerance, as the kernels read it.
        self._tolerances = np.full(len(VIOLATION_KINDS), self.barrier.violation_tolerance)
        if self.barrier.motion_tolerance is not None:
            self._tolerances[[VIOLATION_KINDS.index(kind) for kind in MOTION_KINDS]] = self.barrier.motion_tolerance

    def solve(self, problem: Problem, U0: np.ndarray | None = None, *,
              time_budget_s: float | None = None, q1: float | None = None, q2: float | None = None) -> SolveResult:
        """Solve ``problem`` from the initial controls ``U0: (N, 2)`` (kept unless one of the cold manoeuvres
        starts better; a non-finite ``U0`` is reported as ``NON_FINITE``); None is a cold start from the best of
        a few open-loop manoeuvres (constant accelerations, a lane change to either side).

        ``time_budget_s`` overrides the options' budget for this call. ``q1`` starts the barrier at
        another scale than the problem's (a receding-horizon warm start passes the previous solve's
        final ``q1``, so that it need not climb the barrier continuation again); ``q2`` likewise starts
        the sharpness within ``[problem.q2, q2_final]``, where the rollout of ``U0`` keeps every constraint (else
        at the problem's own).
        """
        t_start = time.perf_counter()
        budget = self.options.time_budget_s if time_budget_s is None else time_budget_s
        N = problem.horizon
        U = None if U0 is None else _checked_controls(U0, N, "U0")
        ws = self._workspace(N, problem.n_state)
        data = kernel_problem(problem)
        state = self._initial_state(problem, q1, q2)
        _project_start(data.ref_s0, data.ref_h, data.ref_coef, problem.x0, ws.proj)
        ws.proj_n[0] = ws.proj[0]
        if U is not None and state.q2 > problem.q2 and self._violated(problem, data, U, state):
            state = self._initial_state(problem, q1, None)  # a sharpened start pushed into a constraint: soft again
        # A non-finite warm start is reported (NON_FINITE below), not silently replaced.
        guesses, tried = None, []
        if U is None or bool(np.all(np.isfinite(U))):
            guesses = self._guesses(problem, U)
            state.U, state.cost, state.objective = self._start_from_best(problem, data, state, guesses, tried)
        else:
            state.U = U
            state.cost, state.objective = _rollout_cost(data, problem.x0, U, ws.X, ws.proj, ws.viol, state.q1,
                                                        state.q2)
        state.X = ws.X
        if not np.isfinite(state.cost):
            return self._result(state, ws.viol, Status.NON_FINITE, t_start)
        status = self._iterate(data, state, t_start, budget)
        result = self._result(state, ws.viol, status, t_start)
        if U0 is not None:
            return result  # a warm start's solve is the receding horizon's: a planner has its own fallbacks
        return self._retry(problem, data, result, guesses, tried, q1, q2, t_start, budget)

    def _violated(self, problem: Problem, data: KernelProblem, U: np.ndarray, state: _SolveState) -> bool:
        """Whether the rollout of the finite controls ``U`` violates some constraint beyond its kind's tolerance."""
        if not bool(np.all(np.isfinite(U))):
            return False  # (reported as NON_FINITE by the solve)
        ws = self._ws
        _rollout_cost(data, problem.x0, U, ws.X, ws.proj, ws.viol, state.q1, state.q2)
        return bool(_exceeds(ws.viol, self._tolerances))

    def _retry(self, problem: Problem, data: KernelProblem, result: SolveResult, guesses: np.ndarray,
               tried: list[int], q1: float | None, q2: float | None, t_start: float,
               budget: float | None) -> SolveResult:
        """Where a cold solve (no warm start) from the best start ended infeasible, solve again from the next best
        of the other ``guesses`` (up to ``cold_start_retries`` times, within the time budget); the first that ends
        feasible is returned, else the first solve's result. The start that looks best at the outset can lead
        into the wrong basin: braking hard to let a car ahead go, the ego stands in the way of one coming from
        behind, and no descent from there gets it out."""
        ws = self._ws
        total, attempts = result.iterations, 1
        while not result.feasible and attempts <= self.options.cold_start_retries and len(tried) < len(guesses):
            if budget is not None and time.perf_counter() - t_start > budget:
                break
            state = self._initial_state(problem, q1, q2)
            state.U, state.cost, state.objective = self._start_from_best(problem, data, state, guesses, tried)
            state.X = ws.X
            if not np.isfinite(state.cost):
                break
            attempt = self._result(state, ws.viol, self._iterate(data, state, t_start, budget), t_start)
            total, attempts = total + attempt.iterations, attempts + 1
            if attempt.feasible:
                result = attempt
        if attempts == 1:
            return result
        return dataclasses.replace(result, attempts=attempts, total_iterations=total,
                                   solve_time_s=time.perf_counter() - t_start)

    def _workspace(self, N: int, n: int) -> _Workspace:
        """The workspace for horizon ``N`` and state size ``n``: the last one if it fits, else a new one."""
        if self._ws is None or (self._ws.N, self._ws.n) != (N, n):
            self._ws = _Workspace(N, n)
        return self._ws

    def _initial_state(self, problem: Problem, q1: float | None, q2: float | None) -> _SolveState:
        """A solve's state before its first iterate: the barrier it starts from (the problem's, or the
        ``q1, q2`` given, kept within the range the continuation may reach), that range's upper ends
        and the first regularisation."""
        bar = self.barrier
        # The barrier scale stays within [q1, q1 growth^max_updates] of the problem, warm start or not.
        q1_max = problem.q1 * bar.growth ** bar.max_updates
        q1 = problem.q1 if q1 is None else float(np.clip(q1, problem.q1, q1_max))
        q2_max = problem.q2 if bar.q2_final is None else max(problem.q2, bar.q2_final)
        q2 = problem.q2 if q2 is None else float(np.clip(q2, problem.q2, q2_max))
        return _SolveState(q1, q2, q1_max=q1_max, q2_max=q2_max, mu=self.options.mu_init)

    def _iterate(self, data: KernelProblem, state: _SolveState, t_start: float, budget: float | None) -> Status:
        """Iterate from ``state`` (updated in place) until convergence at the final barrier, a failure or a budget
        runs out; returns why it stopped. Without a time budget the whole loop is one kernel call; with one, each
        iteration is, the clock read before it."""
        opt, bar, ws = self.options, self.barrier, self._ws
        scalars = np.zeros(N_SOLVE_STATE)
        scalars[[S_Q1, S_Q2, S_Q1_MAX, S_Q2_MAX, S_COST, S_OBJECTIVE, S_MU]] = (
            state.q1, state.q2, state.q1_max, state.q2_max, state.cost, state.objective, state.mu)
        history = np.empty((opt.max_iterations, N_HISTORY))
        left, outcome, status = opt.max_iterations, LOOP_GOING, Status.MAX_ITERATIONS
        while left > 0:
            if budget is not None and time.perf_counter() - t_start > budget:
                status = Status.TIME_BUDGET
                break
            outcome, used = _iteration_loop(
                data, state.X, state.U, ws.proj, ws.viol, scalars, history, left if budget is None else 1,
                opt.mu_min, opt.mu_max, opt.mu_factor, opt.mu_init, opt.tolerance, opt.armijo, opt.line_search_steps,
                self._tolerances, bar.growth, ws.A, ws.B, ws.lx, ws.lu, ws.lxx, ws.luu, ws.lux, ws.K, ws.kff,
                ws.dV, ws.Xn, ws.Un, ws.proj_n, ws.viol_n)
            left -= used
            if outcome != LOOP_GOING:
                status = _LOOP_STATUS[outcome]
                break
        state.q1, state.q2 = float(scalars[S_Q1]), float(scalars[S_Q2])
        state.cost, state.objective, state.mu = (float(scalars[S_COST]), float(scalars[S_OBJECTIVE]),
                                                 float(scalars[S_MU]))
        state.iterations = int(scalars[S_ITERATIONS])
        state.history = [IterationRecord(i + 1, float(row[H_COST]), float(row[H_ALPHA]), float(row[H_MU]),
                                         float(row[H_EXPECTED]), float(row[H_VIOLATION]), float(row[H_Q1]),
                                         float(row[H_Q2])) for i, row in enumerate(history[:state.iterations])]
        return status

    def _guesses(self, problem: Problem, warm: np.ndarray | None = None) -> np.ndarray:
        """The starts a solve chooses from ``(G, N, 2)``: a few open-loop manoeuvres (constant accelerations:
        coasting, gentle and firm braking, mild acceleration; and a lane change to either side), so that a cold
        start neither begins by driving through a slower car ahead nor only ever finds the basin of following
        it. A warm start ``warm`` is one more, first, kept unless a manoeuvre is better: a warm start that has
        become poor (the traffic moved, or it is stuck in front of a stopped car) gives way."""
        guesses = self._cold_start_guesses(problem)
        return guesses if warm is None else np.concatenate([warm[None], guesses])

    def _start_from_best(self, problem: Problem, data: KernelProblem, state: _SolveState, guesses: np.ndarray,
                         tried: list[int]) -> tuple[np.ndarray, float, float]:
        """The lowest-cost of ``guesses`` not yet in ``tried`` (which it joins) at the barrier of ``state``.

        Returns ``(U, cost, objective)`` (zero controls if none has a finite cost), with its rollout, projections
        and constraint values left in the workspace's ``X, proj, viol``."""
        ws = self._ws
        q1, q2 = state.q1, state.q2
        # (the first start of a solve, from all of them, builds no index: it is every solve's)
        left = np.array([i for i in range(len(guesses)) if i not in tried], dtype=np.int64) if tried else None
        # All guesses in one kernel call (a call from Python type-checks the kernel problem anew).
        i, best_cost, best_objective = _best_rollout(data, problem.x0, guesses if left is None else guesses[left],
                                                     q1, q2, ws.X, ws.proj, ws.viol, ws.Xn, ws.proj_n, ws.viol_n)
        if i < 0:
            tried[:] = range(len(guesses))  # none left has a finite cost: nothing is left to try
            best = np.zeros((problem.horizon, N_CONTROL))
            best_cost, best_objective = _rollout_cost(data, problem.x0, best, ws.X, ws.proj, ws.viol, q1, q2)
            return best, best_cost, best_objective
        chosen = i if left is None else int(left[i])
        tried.append(chosen)
        return guesses[chosen], best_cost, best_objective

    @staticmethod
    def _cold_start_guesses(problem: Problem) -> np.ndarray:
        """Open-loop guesses ``(G, N, 2)``, written as the levels ``[a, u2]`` held over each step; the rates model
        drives each towards its levels as fast as its rate bounds allow (all guesses in one call)."""
        N, dt = problem.horizon, problem.model.dt
        rates = problem.model.kind == "bicycle_rates"
        speed = problem.x0[V]
        if rates:  # the levels' own bounds
            lo = (problem.level_bounds[0, 0], problem.steer_bounds[0])
            hi = (problem.level_bounds[0, 1], problem.steer_bounds[1])
        else:
            lo, hi = problem.u_min, problem.u_max
        lo, hi = [float(b) for b in lo], [float(b) for b in hi]  # (Python floats: numpy's scalars are slow)

        def clip(value, i):
            return min(max(value, lo[i]), hi[i]) if math.isfinite(lo[i]) and math.isfinite(hi[i]) else value

        # The rates model steers no faster than the lateral-jerk limit allows at the start speed (with a margin).
        rate = COLD_START_RATE_MARGIN * problem.lateral_jerk * problem.model.length / max(speed, 1.0) ** 2
        guesses = []
        for acc in COLD_START_ACCELERATIONS:
            levels = np.zeros((N, N_CONTROL))
            levels[:, 0] = clip(acc, 0)
            guesses.append(levels)
        if problem.model.kind != "linear":
            if speed < COLD_START_MIN_LANE_CHANGE_SPEED and problem.model.kind != "paper":
                # From (near) standstill on a bend (waiting at a roundabout's entry) neither straight guess stays on
                # the road, and steering does nothing until the car moves: one that pulls away along the reference.
                steer_rate = min(problem.u_max[1], -problem.u_min[1], rate) if rates else np.inf
                guesses.append(_pull_away(problem, lambda d: clip(d, 1), clip(COLD_START_SLOW_ACCELERATION, 0),
                                          steer_rate))
            guesses.extend(_lane_change_guesses(problem, clip))
        levels = np.array(guesses)
        if not rates:
            return levels
        rate_lo = np.array([problem.u_min[0], max(problem.u_min[1], -rate)])
        rate_hi = np.array([problem.u_max[0], min(problem.u_max[1], rate)])
        return rates_for_levels(levels, problem.x0[N_STATE:], dt, rate_lo, rate_hi)

    def evaluate(self, problem: Problem, U: np.ndarray, *, q1: float | None = None,
                 q2: float | None = None) -> SolveResult:
        """Roll out ``U: (N, 2)`` and report its cost and constraint violations, without optimising; the barrier
        at the problem's ``q1, q2``, or at those given (a solve's final ones: ``q2`` is then the collision
        constraints' sharpness, the others keeping the problem's, as in the solve)."""
        t_start = time.perf_counter()
        q1 = problem.q1 if q1 is None else float(q1)
        q2 = problem.q2 if q2 is None else float(q2)
        N = problem.horizon
        U = _checked_controls(U, N, "U")
        X = np.empty((N + 1, problem.n_state))
        rollout(problem.model.model_id, problem.model.params, problem.x0, U, X)
        proj, viol = np.empty((N + 1, 5)), np.empty(len(VIOLATION_KINDS))
        data = kernel_problem(problem)
        _project_start(data.ref_s0, data.ref_h, data.ref_coef, problem.x0, proj)
        cost, objective = _evaluate(data, X, U, proj, q1, q2, viol, np.inf)
        status = Status.EVALUATED if np.isfinite(cost) else Status.NON_FINITE
        state = _SolveState(q1, q2, X=X, U=U, cost=cost, objective=objective)
        return self._result(state, viol, status, t_start)

    def _result(self, state: _SolveState, viol: np.ndarray, status: Status, t_start: float) -> SolveResult:
        """Pack ``state`` and its constraint values ``viol`` (one per ``VIOLATION_KINDS``) into a result."""
        # A violation is how far a scaled constraint exceeds zero; 0 where every one holds; infinite
        # where it could not be evaluated (a non-finite trajectory is never feasible).
        v = {name: (max(0.0, float(viol[i])) if not np.isnan(viol[i]) else np.inf)
             for i, name in enumerate(VIOLATION_KINDS)}
        return SolveResult(
            states=state.X.copy(), controls=state.U.copy(), cost=float(state.cost), objective=float(state.objective),
            max_violation=float(max(v.values())), violations=v, iterations=state.iterations, status=status,
            history=tuple(state.history), solve_time_s=time.perf_counter() - t_start,
            tolerance=self.barrier.violation_tolerance, motion_tolerance=self.barrier.motion_tolerance,
            max_constraint=float(np.max(viol)), q1=float(state.q1),
            q2=float(state.q2))


def _lane_change_guesses(problem: Problem, clip) -> list[np.ndarray]:
    """Levels ``(N, 2)`` of a lane change to either side, ``clip``-ped to the bounds (none for the paper's model from
    (near) standstill).

    A steering (or yaw-rate) doublet over T moves the car sideways by y = v w0 T^2 / 4, with w0 the peak yaw rate;
    the bicycle needs delta0 = 2 (L/2) w0 / v for it (small angles). From (near) standstill, behind a stopped car,
    the car instead pulls out at a firm steering angle while it gathers speed, and straightens up over the same
    distance."""
    N, dt, speed = problem.horizon, problem.model.dt, problem.x0[V]
    slow = speed < COLD_START_MIN_LANE_CHANGE_SPEED
    guesses = []
    for side in (1.0, -1.0):
        levels = np.zeros((N, N_CONTROL))
        if slow and problem.model.kind == "paper":
            continue
        if slow:
            quarter = max(1, N // 4)
            levels[:, 0] = clip(COLD_START_SLOW_ACCELERATION, 0)
            levels[:quarter, 1] = clip(side * COLD_START_PULL_OUT_STEERING, 1)
            levels[quarter:2 * quarter, 1] = clip(-side * COLD_START_PULL_OUT_STEERING, 1)
        else:
            steps = max(2, min(N, int(round(COLD_START_LANE_CHANGE_TIME / dt))))
            T = steps * dt
            yaw_rate = 4.0 * side * COLD_START_LANE_OFFSET / (speed * T * T)
            u2 = yaw_rate if problem.model.kind == "paper" else 2.0 * (problem.model.length / 2) * yaw_rate / speed
            levels[: steps // 2, 1] = clip(u2, 1)
            levels[steps // 2: steps, 1] = clip(-u2, 1)
        guesses.append(levels)
    return guesses


def _pull_away(problem: Problem, clip, acceleration: float, max_rate: float) -> np.ndarray:
    """Levels ``(N, 2)`` ``[a, steering]`` that pull away along the reference on highway-env's kinematic bicycle:
    steering by pure pursuit (a point ``COLD_START_LOOKAHEAD`` ahead), ``clip``-ped to the bounds and changing by
    at most ``max_rate`` [rad/s] (from the start state's steering, for the rates model); ``acceleration`` [m/s^2]
    until the reference's bend asks ``COLD_START_LATERAL_FRACTION`` of the lateral-acceleration limit."""
    N, dt, half = problem.horizon, problem.model.dt, problem.model.length / 2
    ref = problem.reference
    px, py, v, th = (float(x) for x in problem.x0[:4])
    previous = float(problem.x0[STEER_LEVEL]) if problem.model.kind == "bicycle_rates" else 0.0
    lateral_limit = float(problem.level_bounds[0, 2])
    levels = np.empty((N, N_CONTROL))
    s = np.nan
    for k in range(N):
        s, _, _ = ref.project((px, py), s)
        ahead = min(s + COLD_START_LOOKAHEAD, ref.s_end)
        tx, ty = ref.position(ahead)
        # The car's centre moves along th + beta (beta = atan(tan(delta) / 2), its slip angle) on a circle of
        # curvature sin(beta) / half; pure pursuit asks for the circle through the target point.
        alpha = np.arctan2(ty - py, tx - px) - (th + np.arctan(np.tan(previous) / 2.0))
        beta = np.arcsin(np.clip(2.0 * half * np.sin(alpha) / COLD_START_LOOKAHEAD, -0.9, 0.9))
        delta = clip(float(np.arctan(2.0 * np.tan(beta))))
        if np.isfinite(max_rate):
            delta = min(max(delta, previous - max_rate * dt), previous + max_rate * dt)
        turn = np.angle(np.exp(1j * (ref.heading(ahead) - ref.heading(s))))
        bend = abs(turn) / max(ahead - s, 1e-6)  # the reference's mean curvature ahead [1/m]
        acc = acceleration if (v + acceleration * dt) ** 2 * bend < COLD_START_LATERAL_FRACTION * lateral_limit else 0.0
        levels[k] = acc, delta
        previous = delta
        beta = np.arctan(np.tan(delta) / 2.0)
        px, py = px + v * np.cos(th + beta) * dt, py + v * np.sin(th + beta) * dt
        th += v * np.sin(beta) / half * dt
        v = max(v + acc * dt, 0.0)
    return levels


@njit
def _rollout_cost(prob, x0, U, X, proj, viol, q1, q2, cutoff=np.inf):
    """Roll ``U`` out from ``x0`` into ``X`` and evaluate it (see :func:`_evaluate`: ``proj[0]`` must hold the
    start's projection; ``inf`` past ``cutoff``); ``(nan, nan)`` and NaN ``viol`` for a non-finite rollout."""
    rollout(prob.model_id, prob.model_params, x0, U, X)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        viol[:] = np.nan
        return np.nan, np.nan
    return _evaluate(prob, X, U, proj, q1, q2, viol, cutoff)


def _checked_controls(U, N: int, name: str) -> np.ndarray:
    """``U`` as a float64 copy, checked to be ``(N, N_CONTROL)``."""
    U = np.array(U, dtype=np.float64)
    if U.shape != (N, N_CONTROL):
        raise ProblemError(f"{name} has shape {U.shape}; expected ({N}, {N_CONTROL}) for horizon N={N}")
    return U

