"""The CILQR solver: the LQR solution of a linear-quadratic problem, and its behaviour on driving
problems (overtaking, infeasible start, warm start, determinism, time budget, history), plus the
shape checks of the problem it is given."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from cilqr_agent.core import geometry
from cilqr_agent.core._jit import drop_stale_caches
from cilqr_agent.config import PlannerConfig, SolverOptions
from cilqr_agent.core.constraints import barrier, control_bound, ellipse_constraint, road_constraints
from cilqr_agent.core.costs import (N_WEIGHTS, V_DES, W_ACC, W_DACC, W_DSTEER, W_OFF, W_POINT, W_STEER, W_TERMINAL,
                               W_VEL, control_cost, tracking_cost)
from cilqr_agent.core.dynamics import V, VehicleModel
from cilqr_agent.errors import ProblemError
from cilqr_agent.core.problem import Obstacles, Problem
from cilqr_agent.core.reference import ReferenceCurve, project
from cilqr_agent.core import solver as solver_module
from cilqr_agent.core.solver import CILQRSolver, KernelProblem, Status, kernel_problem

# --- linear-quadratic problem: CILQR = LQR -------------------------------------------------------
from finite_differences import cost_gradient


def lq_reference_solution(A, B, N, x0, w, u_prev, points=None):
    """Dense least squares over ``U`` with ``X = Phi x0 + G U``: the objective of cilqr_agent.core.costs
    on a straight reference along +x (``d = py``, ``theta_r = 0``) with ``theta`` kept at 0, so that
    ``v cos(theta - theta_r) - v_des = v - v_des`` and every residual is linear in ``U``; with
    ``points`` ``(N+1, 2)`` also the time-indexed point term ``w_point |p_k - r_k|^2``."""
    n, m = 4, 2
    powers = [np.linalg.matrix_power(A, k) for k in range(N + 1)]
    Phi = np.vstack(powers)
    G = np.zeros(((N + 1) * n, N * m))
    for k in range(1, N + 1):
        for j in range(k):
            G[k * n:(k + 1) * n, j * m:(j + 1) * m] = powers[k - 1 - j] @ B
    rows, rhs = [], []

    def residual(coef, const, weight):  # weight * (coef . U + const)^2
        rows.append(np.sqrt(weight) * coef)
        rhs.append(-np.sqrt(weight) * const)

    for k in range(N + 1):
        scale = w[W_TERMINAL] if k == N else 1.0
        residual(G[k * n + 1], Phi[k * n + 1] @ x0, scale * w[W_OFF])              # d = py
        residual(G[k * n + 2], Phi[k * n + 2] @ x0 - w[V_DES], scale * w[W_VEL])   # v - v_des
        if points is not None:
            for i in range(2):                                                       # p - r_k
                residual(G[k * n + i], Phi[k * n + i] @ x0 - points[k, i], scale * w[W_POINT])
    for k in range(N):
        for i, wi in ((0, w[W_ACC]), (1, w[W_STEER])):
            e = np.zeros(N * m)
            e[k * m + i] = 1.0
            residual(e, 0.0, wi)
    for i, wi in ((0, w[W_DACC]), (1, w[W_DSTEER])):  # rate terms against u_prev, first stage
        e = np.zeros(N * m)
        e[i] = 1.0
        residual(e, -u_prev[i], wi)
    M, r = np.array(rows), np.array(rhs)
    U = np.linalg.lstsq(M, r, rcond=None)[0]
    X = (Phi @ x0 + G @ U).reshape(N + 1, n)
    return X, U.reshape(N, m), float(np.sum((M @ U - r) ** 2))


def _lq_matrices(kind, dt, rng):
    A = np.eye(4)
    B = np.zeros((4, 2))
    if kind == "integrator":  # px' = px + v dt, py' = py + u2 dt, v' = v + a dt, theta' = theta
        A[0, 2] = dt
        B[1, 1] = dt
        B[2, 0] = dt
    else:  # coupled: any A, B that leave theta at exactly 0 (row 3 of A = e_3, row 3 of B = 0)
        A[:3, :3] += dt * rng.normal(size=(3, 3))
        A[:3, 3] = rng.normal(size=3)
        B[:3] = dt * rng.normal(size=(3, 2))
    return A, B


def _lq_problem(kind, seed):
    rng = np.random.default_rng(seed)
    dt, N = 0.1, 25
    A, B = _lq_matrices(kind, dt, rng)
    w = np.zeros(N_WEIGHTS)
    w[[W_ACC, W_STEER, W_OFF, W_VEL, W_DACC, W_DSTEER]] = rng.uniform(0.2, 4.0, 6)
    w[V_DES] = 20.0
    w[W_TERMINAL] = 3.0
    u_prev = rng.uniform(-1, 1, 2)
    x0 = np.array([0.0, rng.uniform(-2, 2), rng.uniform(10, 25), 0.0])
    problem = Problem(model=VehicleModel("linear", dt=dt, A=A, B=B), x0=x0, horizon=N,
                      reference=ReferenceCurve.fit([[-100.0, 0.0], [1000.0, 0.0]]), weights=w,
                      u_min=np.full(2, -np.inf), u_max=np.full(2, np.inf), road=(-np.inf, np.inf),
                      obstacles=Obstacles.none(N), circle_offsets=np.zeros(0), ego_half_size=(2.5, 1.0),
                      q1=1.0, q2=20.0, u_prev=u_prev)
    return problem, lq_reference_solution(A, B, N, x0, w, u_prev)


@pytest.mark.parametrize("kind,seed", [("integrator", 0), ("integrator", 1), ("coupled", 2), ("coupled", 3)])
def test_unconstrained_cilqr_equals_lqr(kind, seed):
    problem, (X_ref, U_ref, J_ref) = _lq_problem(kind, seed)
    assert np.all(np.abs(X_ref[:, 0]) < 900)  # stays on the fitted reference
    # Default options: the Levenberg-Marquardt mu_init = 1e-6 biases the step by O(mu) only.
    result = CILQRSolver().solve(problem)
    assert result.status is Status.CONVERGED
    np.testing.assert_allclose(result.controls, U_ref, rtol=0, atol=1e-6 * np.abs(U_ref).max())
    np.testing.assert_allclose(result.states, X_ref, rtol=0, atol=1e-6 * np.abs(X_ref).max())
    assert result.objective == pytest.approx(J_ref, rel=1e-9)
    assert result.cost == result.objective  # no constraint: no barrier term
    assert result.feasible
    # Without regularisation the one Newton step is the LQR solution to rounding.
    exact = CILQRSolver(SolverOptions(mu_init=1e-12, mu_min=1e-12)).solve(problem)
    np.testing.assert_allclose(exact.controls, U_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(exact.states, X_ref, rtol=0, atol=1e-9)
    assert exact.objective == pytest.approx(J_ref, rel=1e-12)


@pytest.mark.parametrize("n", [3, 4, 5, 6, 7])
def test_the_riccati_pass_gives_the_textbook_gains_at_every_state_size(n):
    """The backward pass (compiled apart for the models' state sizes 4 and 6, generic for the others) against the
    textbook recursion written with numpy: the same gains, expected decrease and value function."""
    rng = np.random.default_rng(n)
    N, mu = 7, 1e-3
    A = np.eye(n) + 0.3 * rng.normal(size=(N, n, n))
    B = rng.normal(size=(N, n, 2))
    lx, lu = rng.normal(size=(N + 1, n)), rng.normal(size=(N, 2))
    M = rng.normal(size=(N + 1, n, n))
    lxx = M @ M.transpose(0, 2, 1) + np.eye(n)
    R = rng.normal(size=(N, 2, 2))
    luu = R @ R.transpose(0, 2, 1) + np.eye(2)
    lux = 0.1 * rng.normal(size=(N, 2, n))
    K, kff, dV = np.zeros((N, 2, n)), np.zeros((N, 2)), np.zeros(2)
    assert solver_module._backward(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV)
    Vx, Vxx, dV_ref = lx[N], lxx[N], np.zeros(2)
    for k in range(N - 1, -1, -1):
        Qx, Qu = lx[k] + A[k].T @ Vx, lu[k] + B[k].T @ Vx
        Qxx = lxx[k] + A[k].T @ Vxx @ A[k]
        Quu = luu[k] + B[k].T @ Vxx @ B[k] + mu * np.eye(2)
        Qux = lux[k] + B[k].T @ Vxx @ A[k]
        gain, ff = -np.linalg.solve(Quu, Qux), -np.linalg.solve(Quu, Qu)
        np.testing.assert_allclose(K[k], gain, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(kff[k], ff, rtol=1e-9, atol=1e-12)
        dV_ref += ff @ Qu, 0.5 * ff @ Quu @ ff
        Vx = Qx + gain.T @ Quu @ ff + gain.T @ Qu + Qux.T @ ff
        Vxx = Qxx + gain.T @ Quu @ gain + gain.T @ Qux + Qux.T @ gain
        Vxx = 0.5 * (Vxx + Vxx.T)
    np.testing.assert_allclose(dV, dV_ref, rtol=1e-9)


def test_lq_solution_sees_the_rate_and_terminal_terms():
    """The reference solution is not blind to ``u_prev`` and ``w_terminal``: changing them moves the
    optimum, and the solver follows."""
    problem, (_, U_ref, _) = _lq_problem("integrator", 4)
    w = problem.weights.copy()
    w[W_TERMINAL] = 1.0
    other = dataclasses.replace(problem, weights=w, u_prev=problem.u_prev + 1.0)
    X2, U2, J2 = lq_reference_solution(np.array(other.model.A), np.array(other.model.B), other.horizon,
                                       other.x0, w, other.u_prev)
    assert np.abs(U2 - U_ref).max() > 1e-2
    result = CILQRSolver(SolverOptions(mu_init=1e-12, mu_min=1e-12)).solve(other)
    np.testing.assert_allclose(result.controls, U2, atol=1e-9)
    assert result.objective == pytest.approx(J2, rel=1e-12)


def test_time_indexed_reference_points_are_the_lq_solution():
    """The paper's eq. 23 term (points advancing along the road) on the LQ problem: CILQR = LQR, and
    the points pull the car along the road (it ends nearer the last point than without them)."""
    problem, (_, U_free, _) = _lq_problem("integrator", 5)
    N, dt = problem.horizon, problem.model.dt
    w = problem.weights.copy()
    w[W_POINT] = 2.0
    t = dt * np.arange(N + 1)
    points = np.column_stack([problem.x0[0] + 30.0 * t, 1.0 + 0.0 * t])  # faster than v_des, 1 m to the side
    pulled = dataclasses.replace(problem, weights=w, reference_points=points)
    X2, U2, J2 = lq_reference_solution(np.array(pulled.model.A), np.array(pulled.model.B), N, pulled.x0, w,
                                       pulled.u_prev, points)
    result = CILQRSolver(SolverOptions(mu_init=1e-12, mu_min=1e-12)).solve(pulled)
    np.testing.assert_allclose(result.controls, U2, atol=1e-9)
    assert result.objective == pytest.approx(J2, rel=1e-12)
    free = CILQRSolver().solve(problem)
    assert np.linalg.norm(result.states[-1, :2] - points[-1]) < np.linalg.norm(free.states[-1, :2] - points[-1])
    with pytest.raises(ProblemError, match="reference_points has shape"):
        dataclasses.replace(problem, reference_points=np.zeros((N, 2)))


# --- driving problems ----------------------------------------------------------------------------

CFG = PlannerConfig(model="bicycle")  # the level model; the rates model: tests/test_rates_model.py
SHARPENED = CFG.replace(barrier=dataclasses.replace(CFG.barrier, q2_final=320.0))  # the collision constraints ridden
LANES = (0.0, 4.0, 8.0)          # lane centres [m]
EDGES = (-2.0, 10.0)             # road edges [m]
EGO = np.array([0.0, 4.0, 25.0, 0.0])
CAR_L, CAR_W = 5.0, 2.0


def obstacles(cars, cfg=CFG, t0=0.0):
    """Constant-velocity predictions of cars ``(x, y, speed)`` driving along +x."""
    N = cfg.horizon
    t = t0 + np.arange(N + 1) * cfg.dt
    centers = np.stack([np.column_stack([x + v * t, np.full(N + 1, y)]) for x, y, v in cars], axis=1)
    _, radius = geometry.ego_circles(cfg.ego_length, cfg.ego_width, cfg.safety.ego_circles)
    s = cfg.safety
    return Obstacles.from_predictions(centers, np.zeros((N + 1, len(cars))), np.full(len(cars), CAR_L),
                                      np.full(len(cars), CAR_W), np.array([c[2] for c in cars], float),
                                      ego_radius=radius, t_safe=s.t_safe, s_safe=s.s_safe,
                                      lateral_factor=s.lateral_factor)


def lane_problem(target_lane, cars, cfg=CFG, x0=EGO, t0=0.0, u_prev=None, edges=EDGES):
    y = LANES[target_lane]
    ref = ReferenceCurve.fit([[-100.0, y], [1000.0, y]])
    return Problem.build(x0, ref, cfg, desired_speed=25.0, road=(edges[0] - y, edges[1] - y),
                         obstacles=obstacles(cars, cfg, t0), u_prev=u_prev)


def assert_true_footprints_clear(problem, result, edges=EDGES):
    """No overlap of the ego's rectangle with any obstacle's at its predicted pose, at every step,
    and every ego corner between the road edges."""
    obs = problem.obstacles
    for k in range(problem.horizon + 1):
        x, y, _, heading = result.states[k][:4]
        ego = geometry.footprint(x, y, heading, CFG.ego_length, CFG.ego_width)
        for j in range(obs.count):
            other = geometry.footprint(obs.centers[k, j, 0], obs.centers[k, j, 1], obs.headings[k, j], CAR_L, CAR_W)
            assert not geometry.rectangles_overlap(ego, other), f"overlap with obstacle {j} at step {k}"
        assert edges[0] <= ego[:, 1].min() and ego[:, 1].max() <= edges[1], f"off road at step {k}"


PASSING = [(20.0, 4.0, 15.0), (-5.0, 0.0, 22.0)]  # a slow car ahead, a car in the right lane


@pytest.mark.parametrize("model", ["bicycle", "paper"])
def test_overtakes_a_slower_car(model):
    cfg = CFG.replace(model=model)
    problem = lane_problem(2, PASSING, cfg)
    result = CILQRSolver(cfg.solver, cfg.barrier).solve(problem)
    assert result.status is Status.CONVERGED
    assert result.feasible and result.violations["obstacle"] == 0.0
    assert_true_footprints_clear(problem, result)
    # It did pass: in the target lane and ahead of the slow car at the end of the horizon.
    assert abs(result.states[-1, 1] - LANES[2]) < 0.3
    assert result.states[-1, 0] > problem.obstacles.centers[-1, 0, 0] + CAR_L
    # The states are the model's rollout of the controls, inside their bounds.
    np.testing.assert_array_equal(result.states, problem.model.rollout(problem.x0, result.controls))
    assert np.all(result.controls >= problem.u_min) and np.all(result.controls <= problem.u_max)
    assert np.all(np.isfinite(result.states)) and np.isfinite(result.cost)


def test_follows_a_slower_car_on_a_single_lane_road():
    """No room to pass: the barrier makes the ego brake behind the slow car."""
    edges = (2.0, 6.0)
    problem = lane_problem(1, [(60.0, 4.0, 15.0)], edges=edges)
    result = CILQRSolver(CFG.solver, CFG.barrier).solve(problem)
    assert result.feasible
    assert_true_footprints_clear(problem, result, edges)
    assert result.states[:, 2].min() < 23.0
    assert np.all(result.states[:, 0] < problem.obstacles.centers[:, 0, 0] - CAR_L)


def brute_force_cost(problem, U, q2_collision=None):
    """The barrier-augmented cost of ``U`` summed term by term from the public kernels: every
    constraint of every stage (no broad phase), the start state's constraints excepted; the road's and the
    obstacles' barrier at ``q2_collision`` (the problem's q2 if None), the control bounds' at the problem's."""
    X = problem.model.rollout(problem.x0, U)
    ref, obs, w, N = problem.reference, problem.obstacles, problem.weights, problem.horizon
    q1, q2 = problem.q1, problem.q2
    q2_collision = q2 if q2_collision is None else q2_collision
    objective = barrier_sum = 0.0
    worst = -np.inf
    for k in range(N + 1):
        s, d, th, gx, gy = project(ref.s0, ref.h, ref.coef, X[k, 0], X[k, 1], np.nan)
        scale = w[W_TERMINAL] if k == N else 1.0
        objective += tracking_cost(X[k], d, th, gx, gy, w, scale, np.zeros(4), np.zeros((4, 4)), with_derivatives=False)
        if k < N:
            objective += control_cost(U[k], problem.u_prev, w, k == 0, np.zeros(2), np.zeros((2, 2)),
                                      with_derivatives=False)
            for i in range(2):
                for upper in (True, False):
                    c, _ = control_bound(U[k], i, problem.u_min, problem.u_max, upper)
                    barrier_sum += barrier(c, q1, q2)[0]
                    worst = max(worst, c)
        if k == 0:
            continue
        c = np.empty(4)
        profile = problem.road_profile
        road_constraints(X[k], s, d, th, gx, gy, profile.s0, profile.h, profile.right, profile.left,
                         *problem.ego_half_size, c, np.empty((4, 4)))
        cs = list(c)
        for j in range(obs.count):
            for off in problem.circle_offsets:
                cs.append(ellipse_constraint(X[k], off, obs.centers[k, j, 0], obs.centers[k, j, 1],
                                             np.cos(obs.headings[k, j]), np.sin(obs.headings[k, j]),
                                             obs.half_axes[k, j, 0], obs.half_axes[k, j, 1], np.empty(4)))
        for c in cs:
            barrier_sum += barrier(c, q1, q2_collision)[0]
            worst = max(worst, c)
    return objective + barrier_sum, objective, worst


def test_evaluate_sums_every_term():
    """The solver's cost of a trajectory (with its broad phase that skips far obstacles) is the sum
    of every cost and barrier term, for trajectories near, inside and far from the obstacles."""
    cars = PASSING + [(60.0, 8.0, 20.0), (300.0, 0.0, 20.0), (-80.0, 8.0, 30.0)]
    problem = lane_problem(2, cars)
    solver = CILQRSolver(CFG.solver, CFG.barrier)
    rng = np.random.default_rng(31)
    for trial in range(6):
        U = np.column_stack([rng.uniform(-5, 3, problem.horizon), rng.uniform(-0.05, 0.05, problem.horizon)])
        if trial == 0:
            U[:] = 0.0  # straight into the slow car
        res = solver.evaluate(problem, U)
        cost, objective, worst = brute_force_cost(problem, U)
        assert res.cost == pytest.approx(cost, rel=1e-12)
        assert res.objective == pytest.approx(objective, rel=1e-12)
        assert res.max_violation == pytest.approx(max(0.0, worst), abs=1e-12)
        np.testing.assert_array_equal(res.states, problem.model.rollout(problem.x0, U))
    # and a solved plan's reported cost is its true cost, at the barrier it ended at (steepened; sharpened too)
    for barrier in (CFG.barrier, SHARPENED.barrier):
        result = CILQRSolver(CFG.solver, barrier).solve(problem)
        assert result.q2 == barrier.q2_final or barrier.q2_final is None
        assert result.cost == pytest.approx(
            solver.evaluate(problem, result.controls, q1=result.q1, q2=result.q2).cost, rel=1e-12)
        at_final_q1 = dataclasses.replace(problem, q1=result.q1)
        assert result.cost == pytest.approx(brute_force_cost(at_final_q1, result.controls, result.q2)[0], rel=1e-12)


def _no_overflow_solve(solver, problem, U0=None, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return solver.solve(problem, U0, **kw)


def test_infeasible_start_returns_a_finite_result_and_a_status():
    """The ego starts 2 m behind a car at its own speed, deep inside its ellipse."""
    problem = lane_problem(1, [(2.0, 4.0, 25.0)])
    solver = CILQRSolver(CFG.solver, CFG.barrier)
    result = _no_overflow_solve(solver, problem)
    assert isinstance(result.status, Status)
    assert np.all(np.isfinite(result.states)) and np.all(np.isfinite(result.controls))
    assert np.isfinite(result.cost) and np.isfinite(result.objective)
    assert result.violations["obstacle"] > 0 and not result.feasible
    assert result.max_violation == max(result.violations.values())
    for record in result.history:
        assert np.isfinite(record.cost)
    # Even deeper: the ego centred on the car, with a steep barrier.
    deep = dataclasses.replace(lane_problem(1, [(0.0, 4.0, 25.0)]), q1=1e3, q2=50.0)
    result = _no_overflow_solve(solver, deep)
    assert np.all(np.isfinite(result.states)) and np.all(np.isfinite(result.controls))
    assert np.isfinite(result.cost)


@pytest.mark.parametrize("model", ["bicycle", "bicycle_rates"])
def test_a_start_beyond_the_road_edge_is_given_the_way_back(model):
    """The ego's left corners start 0.5 m beyond the left edge (y = 10): the corners may be beyond the edges by
    that much (plus a slack) at first, by nothing after 2 s, and a plan exists that comes back in that time.
    Without the relief every plan violates the road, and the fallback's braking would keep the car off it."""
    cfg = PlannerConfig(model=model)
    margin = cfg.safety.road_margin
    x0 = np.array([0.0, 9.5 - margin, 20.0, 0.0])  # its left corners at y = 10.5 - margin: 0.5 m past the edge
    problem = lane_problem(2, [(-80.0, 0.0, 20.0)], cfg=cfg, x0=x0)  # (a car far behind in the right lane)
    relief = problem.road_relief
    assert relief[0] == pytest.approx(0.5 + 0.1)
    t = cfg.dt * np.arange(cfg.horizon + 1)
    np.testing.assert_allclose(relief, 0.6 * np.clip(1.0 - t / 2.0, 0.0, 1.0))
    result = CILQRSolver(cfg.solver, cfg.barrier).solve(problem)
    assert result.feasible
    after = t >= 2.0
    corners = [geometry.footprint(x, y, h, cfg.ego_length, cfg.ego_width) for x, y, _, h in result.states[after, :4]]
    assert max(c[:, 1].max() for c in corners) <= EDGES[1] - margin + 1e-3
    strict = dataclasses.replace(problem, road_relief=np.zeros(cfg.horizon + 1))
    assert not CILQRSolver(cfg.solver, cfg.barrier).solve(strict).feasible
    # Inside the edges there is nothing to relieve.
    assert not lane_problem(2, [(-80.0, 0.0, 20.0)], cfg=cfg).road_relief.any()


def test_warm_start_converges_in_fewer_iterations():
    solver = CILQRSolver(CFG.solver, CFG.barrier)
    first = solver.solve(lane_problem(2, PASSING))
    # One planning step later: the ego has moved along its plan, the cars along their predictions.
    nxt = lane_problem(2, PASSING, x0=first.states[1], t0=CFG.dt, u_prev=first.controls[0])
    U_warm = np.vstack([first.controls[1:], first.controls[-1:]])
    cold = solver.solve(nxt)
    warm = solver.solve(nxt, U_warm)
    assert warm.status is Status.CONVERGED and cold.status is Status.CONVERGED
    assert warm.iterations < cold.iterations
    assert warm.feasible
    assert warm.cost <= cold.cost * (1 + 1e-3)


def test_kernel_problem_holds_the_problem_as_documented():
    """The kernels' bundle: every field named in its docstring, the arrays shared with the problem."""
    problem = lane_problem(2, PASSING)
    data = kernel_problem(problem)
    for name in KernelProblem._fields:
        assert f"{name}:" in KernelProblem.__doc__ or f"{name}," in KernelProblem.__doc__, name
    N, J = problem.horizon, problem.obstacles.count
    assert data.model_id == problem.model.model_id
    np.testing.assert_array_equal(data.model_params, problem.model.params)
    assert data.weights is problem.weights and data.obstacle_centers is problem.obstacles.centers
    assert data.road_right is problem.road_profile.right and data.road_left is problem.road_profile.left
    assert problem.road_profile.at(0.0) == problem.road  # no profile given: the road's edges everywhere
    assert (data.half_length, data.half_width) == problem.ego_half_size
    assert data.obstacle_cos_sin.shape == (N + 1, J, 2)
    np.testing.assert_array_equal(data.obstacle_cos_sin[..., 0], np.cos(problem.obstacles.headings))
    assert data.circle_reach == np.max(np.abs(problem.circle_offsets))


def test_solves_are_deterministic():
    problem = lane_problem(2, PASSING)
    solver = CILQRSolver(CFG.solver, CFG.barrier)
    a = solver.solve(problem)
    b = solver.solve(problem)          # same solver, reused workspace
    c = CILQRSolver(CFG.solver, CFG.barrier).solve(problem)  # fresh solver
    for other in (b, c):
        np.testing.assert_array_equal(a.states, other.states)
        np.testing.assert_array_equal(a.controls, other.controls)
        assert a.cost == other.cost and a.iterations == other.iterations and a.status == other.status
        assert [r.cost for r in a.history] == [r.cost for r in other.history]
    # The returned arrays are copies: a later solve does not change them.
    before = a.states.copy()
    solver.solve(lane_problem(0, PASSING))
    np.testing.assert_array_equal(a.states, before)


def test_tiny_time_budget_returns_the_best_so_far():
    problem = lane_problem(2, PASSING)
    solver = CILQRSolver(CFG.solver, CFG.barrier)
    U0 = np.tile([0.5, 0.01], (problem.horizon, 1))
    result = solver.solve(problem, U0, time_budget_s=1e-9)
    assert result.status is Status.TIME_BUDGET
    assert np.all(np.isfinite(result.states)) and np.all(np.isfinite(result.controls))
    assert np.isfinite(result.cost)
    # No iteration ran: the start is the best of the warm start and the cold manoeuvres.
    assert result.iterations == 0 and result.cost <= solver.evaluate(problem, U0).cost
    np.testing.assert_array_equal(result.states, problem.model.rollout(problem.x0, result.controls))
    # The options' budget is used when the call gives none.
    budgeted = CILQRSolver(dataclasses.replace(CFG.solver, time_budget_s=1e-9), CFG.barrier)
    assert budgeted.solve(problem).status is Status.TIME_BUDGET
    # and an ample budget changes nothing
    assert solver.solve(problem, time_budget_s=60.0).status is Status.CONVERGED


@pytest.mark.parametrize("scenario", ["overtake", "infeasible"])
def test_history_cost_is_non_increasing_within_a_barrier_scale(scenario):
    problem = lane_problem(2, PASSING) if scenario == "overtake" else lane_problem(1, [(2.0, 4.0, 25.0)])
    result = CILQRSolver(CFG.solver, CFG.barrier).solve(problem)
    history = result.history
    assert len(history) == result.iterations >= 2
    assert [r.iteration for r in history] == list(range(1, len(history) + 1))
    for prev, cur in zip(history, history[1:]):
        assert cur.q1 >= prev.q1
        if cur.q1 == prev.q1:
            assert cur.cost <= prev.cost
        else:
            assert cur.q1 == pytest.approx(prev.q1 * CFG.barrier.growth)
        assert 0 < cur.alpha <= 1 and cur.expected_reduction > 0
    if scenario == "infeasible":
        assert history[-1].q1 > history[0].q1  # the barrier was steepened


@pytest.mark.parametrize("scenario", ["overtake", "follow"])
def test_converged_plan_is_a_stationary_point_of_the_true_cost(scenario):
    """First-order optimality, by central differences of the solver's own cost of a trajectory: the
    derivatives the iterations used (dynamics, costs, every active barrier) were the right ones."""
    # The lateral-acceleration weight only scales the steering weight (by v0^4 / L^2, ~1e4 at 25 m/s),
    # which leaves the absolute gradient bound below out of scale; the relative bound holds with it too.
    cfg = CFG.replace(weights=dataclasses.replace(CFG.weights, lateral_acceleration=0.0))
    if scenario == "overtake":
        problem = lane_problem(2, PASSING, cfg)
    else:
        problem = lane_problem(1, [(60.0, 4.0, 15.0)], cfg, edges=(2.0, 6.0))
    solver = CILQRSolver(dataclasses.replace(CFG.solver, tolerance=1e-12, max_iterations=500), CFG.barrier)
    result = solver.solve(problem)
    assert result.status is Status.CONVERGED and result.feasible
    final = dict(q1=result.q1, q2=result.q2)  # the barrier it ended at (steepened, sharpened)

    g_start = np.abs(cost_gradient(solver, problem, np.zeros_like(result.controls), **final)).max()
    g_end = np.abs(cost_gradient(solver, problem, result.controls, **final)).max()
    assert g_end < 1e-4 and g_end < 1e-7 * g_start
    # With the default weights (lateral-acceleration term on), the relative bound.
    problem = dataclasses.replace(problem, weights=lane_problem(2, PASSING).weights)
    result = solver.solve(problem)
    final = dict(q1=result.q1, q2=result.q2)
    assert result.status is Status.CONVERGED and result.feasible
    g_start = np.abs(cost_gradient(solver, problem, np.zeros_like(result.controls), **final)).max()
    assert np.abs(cost_gradient(solver, problem, result.controls, **final)).max() < 1e-7 * g_start


def test_indefinite_problem_becomes_a_status():
    """A negative control weight no regularisation up to mu_max can fix: a status, not an exception."""
    problem, _ = _lq_problem("integrator", 5)
    w = problem.weights.copy()
    w[W_ACC] = -1e9
    result = CILQRSolver().solve(dataclasses.replace(problem, weights=w))
    assert result.status is Status.NOT_POSITIVE_DEFINITE
    assert result.iterations == 0 and np.all(np.isfinite(result.states))


def test_non_finite_start_becomes_a_status():
    problem = lane_problem(2, PASSING)
    U0 = np.zeros((problem.horizon, 2))
    U0[3, 0] = np.nan
    result = CILQRSolver().solve(problem, U0)
    assert result.status is Status.NON_FINITE and result.iterations == 0
    assert not result.feasible and result.max_violation == np.inf  # never mistaken for a usable plan


@pytest.mark.parametrize("model", ["bicycle", "paper"])
def test_problem_build_maps_the_config(model):
    cfg = PlannerConfig.from_dict({"model": model, "dt": 0.1, "substeps": 2, "horizon": 12,
                                   "weights": {"acceleration": 1.5, "steering": 7.0, "offset": 0.25,
                                               "velocity": 3.0, "terminal": 4.0, "acceleration_change": 0.7,
                                               "steering_change": 9.0, "lateral_acceleration": 0.5},
                                   "safety": {"road_margin": 0.3, "ego_circles": 2},
                                   "barrier": {"q1": 0.5, "q2": 12.0}})
    ref = ReferenceCurve.fit([[0.0, 0.0], [100.0, 0.0]])
    p = Problem.build(EGO, ref, cfg, desired_speed=22.0, road=(-2.0, 6.0), u_prev=[0.1, 0.02])
    # a_lat ~ v0^2 delta / L (bicycle) or v0 omega (paper): its weight joins the steering weight.
    lateral_gain = EGO[2] ** 2 / cfg.ego_length if model == "bicycle" else EGO[2]
    expected = {W_ACC: 1.5, W_STEER: 7.0 + 0.5 * lateral_gain**2, W_OFF: 0.25, W_VEL: 3.0, V_DES: 22.0,
                W_TERMINAL: 4.0, W_DACC: 0.7, W_DSTEER: 9.0}
    assert {i: p.weights[i] for i in expected} == expected
    assert p.road == pytest.approx((-1.7, 5.7))  # the margin shrinks the drivable band
    second = cfg.bounds.steering if model == "bicycle" else cfg.bounds.yaw_rate
    np.testing.assert_array_equal(p.u_min, [cfg.bounds.acceleration[0], second[0]])
    np.testing.assert_array_equal(p.u_max, [cfg.bounds.acceleration[1], second[1]])
    assert p.horizon == 12 and p.model.kind == model and p.model.dt == 0.1 and p.model.substeps == 2
    assert (p.model.v_min, p.model.v_max) == cfg.bounds.speed
    np.testing.assert_allclose(p.circle_offsets, [-1.25, 1.25])
    assert p.ego_half_size == (2.5, 1.0) and (p.q1, p.q2) == (0.5, 12.0)
    np.testing.assert_array_equal(p.u_prev, [0.1, 0.02])
    assert p.obstacles.count == 0 and p.obstacles.centers.shape == (13, 0, 2)


# --- bad problems --------------------------------------------------------------------------------

def test_wrong_shapes_raise_problem_error_naming_the_array():
    problem = lane_problem(2, PASSING)
    N = problem.horizon
    with pytest.raises(ProblemError, match=rf"U0.*\({N - 1}, 2\)"):
        CILQRSolver().solve(problem, np.zeros((N - 1, 2)))
    with pytest.raises(ProblemError, match=r"U0.*\(2, 30\)"):
        CILQRSolver().solve(problem, np.zeros((2, N)))
    ref = problem.reference
    with pytest.raises(ProblemError, match=r"x0.*\(3,\)"):
        Problem.build([0.0, 4.0, 25.0], ref, CFG, desired_speed=25.0)
    with pytest.raises(ProblemError, match=r"x0"):
        Problem.build([0.0, np.nan, 25.0, 0.0], ref, CFG, desired_speed=25.0)
    with pytest.raises(ProblemError, match=r"weights.*\(7,\)"):
        dataclasses.replace(problem, weights=np.zeros(7))
    with pytest.raises(ProblemError, match=r"u_prev.*\(3,\)"):
        dataclasses.replace(problem, u_prev=np.zeros(3))
    # obstacle arrays that do not match each other or the horizon
    kw = dict(ego_radius=1.3, t_safe=0.5, s_safe=0.3, lateral_factor=1.25)
    centers = np.zeros((N + 1, 2, 2))
    with pytest.raises(ProblemError, match=r"headings.*\(31, 3\)"):
        Obstacles.from_predictions(centers, np.zeros((N + 1, 3)), [5, 5], [2, 2], [1, 1], **kw)
    with pytest.raises(ProblemError, match=r"centers.*\(31, 2\)"):
        Obstacles.from_predictions(np.zeros((N + 1, 2)), np.zeros((N + 1, 2)), [5, 5], [2, 2], [1, 1], **kw)
    with pytest.raises(ProblemError, match=r"lengths.*\(2,\).*\(3,\)"):
        Obstacles.from_predictions(centers, np.zeros((N + 1, 2)), [5, 5, 5], [2, 2, 2], [1, 1, 1], **kw)
    with pytest.raises(ProblemError, match=r"obstacles\.centers.*\(11, 0, 2\)"):
        Problem.build(EGO, ref, CFG, desired_speed=25.0, obstacles=Obstacles.none(10))
    short = Obstacles.from_predictions(centers[:11], np.zeros((11, 2)), [5, 5], [2, 2], [1, 1], **kw)
    with pytest.raises(ProblemError, match=r"obstacles\.centers.*\(11, 2, 2\).*\(31, 2, 2\)"):
        Problem.build(EGO, ref, CFG, desired_speed=25.0, obstacles=short)
    with pytest.raises(ProblemError, match="desired_speed"):
        Problem.build(EGO, ref, CFG, desired_speed=np.inf)


def test_non_finite_obstacle_headings_are_rejected():
    problem = lane_problem(2, PASSING)
    headings = problem.obstacles.headings.copy()
    headings[:, 0] = np.nan  # e.g. highway-env's static obstacles observe heading = nan
    with pytest.raises(ProblemError, match="heading"):
        dataclasses.replace(problem, obstacles=dataclasses.replace(problem.obstacles, headings=headings))


def _closest_ellipse(problem, result):
    """The largest ellipse constraint value of the plan (negative: the margin it keeps from the nearest)."""
    return max(_ellipse_values(problem, result.states))


def _ellipse_values(problem, X):
    obs = problem.obstacles
    return [ellipse_constraint(X[k], off, obs.centers[k, j, 0], obs.centers[k, j, 1], np.cos(obs.headings[k, j]),
                               np.sin(obs.headings[k, j]), obs.half_axes[k, j, 0], obs.half_axes[k, j, 1], np.empty(4))
            for k in range(1, problem.horizon + 1) for j in range(obs.count) for off in problem.circle_offsets]


def test_sharpened_barrier_rides_closer_at_lower_cost_and_stays_clear():
    """q2_final: once a plan converges feasible, the collision constraints' barrier sharpens; the
    plan keeps every true footprint clear, comes closer to the car it passes and costs less than with the
    sharpness left at q2; the control bounds keep their margin. configs/precise.toml goes further (q1 = 1, up to
    640)."""
    off = PlannerConfig.from_dict({"model": "bicycle"})
    sharp_cfg = PlannerConfig.from_dict({"model": "bicycle", "barrier": {"q2_final": 320.0}})
    precise = PlannerConfig.from_dict({"model": "bicycle",
                                       "barrier": {"q1": 1.0, "q2": 20.0, "max_updates": 2, "q2_final": 640.0}})
    cars = [(20.0, 4.0, 15.0), (10.0, 8.0, 24.0)]  # a slow car ahead, a faster one in the lane to pass in
    soft = CILQRSolver(off.solver, off.barrier).solve(lane_problem(2, cars, off))
    problem = lane_problem(2, cars, sharp_cfg)
    sharp = CILQRSolver(sharp_cfg.solver, sharp_cfg.barrier).solve(problem)
    assert soft.q2 == 10.0 and sharp.q2 == 320.0
    for result, cfg in ((sharp, sharp_cfg), (CILQRSolver(precise.solver, precise.barrier).solve(
            lane_problem(2, cars, precise)), precise)):
        assert result.status is Status.CONVERGED and result.feasible
        assert_true_footprints_clear(lane_problem(2, cars, cfg), result)
        for prev, cur in zip(result.history, result.history[1:]):
            assert cur.q2 >= prev.q2
            if (cur.q1, cur.q2) == (prev.q1, prev.q2):
                assert cur.cost <= prev.cost
    assert sharp.objective < 0.8 * soft.objective  # 432 against 569
    assert -0.05 < _closest_ellipse(problem, sharp) < 0.0 and _closest_ellipse(problem, soft) < -0.3
    # the control bounds keep the margin of q2 = 10, as in the soft plan
    assert np.abs(sharp.controls[:, 1]).max() < 0.9 * problem.u_max[1]


def test_a_warm_start_pushed_into_an_ellipse_starts_from_the_soft_barrier():
    """A receding-horizon warm start passes the sharpness it ended at; where the rollout of its controls now comes
    into an ellipse (the car ahead braked), the solve starts from the problem's own q2, and comes out feasible."""
    problem = lane_problem(2, PASSING)
    solver = CILQRSolver(CFG.solver, SHARPENED.barrier)
    first = solver.solve(problem)
    assert first.q2 == 320.0
    warm = solver.solve(problem, first.controls, q1=first.q1, q2=first.q2)
    assert warm.q2 == 320.0 and warm.feasible and all(r.q2 == 320.0 for r in warm.history)  # clear: it stays sharp
    braked = lane_problem(2, [(x - 3.0 if abs(y - 4.0) < 1.0 else x, y, v) for x, y, v in PASSING])
    assert max(_ellipse_values(braked, braked.model.rollout(braked.x0, first.controls))) > 0.0
    pushed = solver.solve(braked, first.controls, q1=first.q1, q2=first.q2)
    assert pushed.history[0].q2 == 10.0 and pushed.feasible and pushed.q2 == 320.0


def test_kernel_caches_are_dropped_when_any_source_of_the_folder_changes(tmp_path):
    """numba checks a cached kernel against its own file only; a change to a kernel it calls in another file
    must drop the caches too."""
    (tmp_path / "costs.py").write_text("x = 1\n")
    (tmp_path / "solver.py").write_text("y = 2\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    (cache / "solver.f-1.py311.nbi").write_text("old")
    (cache / "solver.cpython-311.pyc").write_text("bytecode")
    assert drop_stale_caches(tmp_path)  # no stamp yet: the caches may be of any sources
    assert not (cache / "solver.f-1.py311.nbi").exists() and (cache / "solver.cpython-311.pyc").exists()
    (cache / "solver.f-1.py311.nbi").write_text("new")
    assert not drop_stale_caches(tmp_path)  # the same sources: kept
    assert (cache / "solver.f-1.py311.nbi").exists()
    (tmp_path / "costs.py").write_text("x = 3\n")  # only the other file changed
    assert drop_stale_caches(tmp_path)
    assert not (cache / "solver.f-1.py311.nbi").exists()


# --- shortcuts of the kernels: each leaves the numbers as they were -----------------------------

FAR_CARS = [(400.0, 0.0, 25.0), (-300.0, 8.0, 20.0), (60.0, 8.0, 30.0)]  # two never near, one maybe


def _kernel_terms(problem, X, U, q1=1.0, q2=10.0):
    """``(cost, objective, viol, lx, lxx)`` of ``(X, U)`` from the solver's kernels."""
    from cilqr_agent.core.solver import _Workspace, _evaluate, _project_start, _quadratize
    data = kernel_problem(problem)
    ws = _Workspace(problem.horizon, problem.n_state)
    _project_start(data.ref_s0, data.ref_h, data.ref_coef, problem.x0, ws.proj)
    cost, objective = _evaluate(data, X, U, ws.proj, q1, q2, ws.viol, np.inf)
    _quadratize(data, X, U, ws.proj, q1, q2, ws.A, ws.B, ws.lx, ws.lu, ws.lxx, ws.luu, ws.lux)
    return cost, objective, ws.viol.copy(), ws.lx.copy(), ws.lxx.copy(), ws.lu.copy(), ws.luu.copy()


@pytest.mark.parametrize("q2", [10.0, 160.0])
def test_culled_obstacles_contribute_nothing(q2):
    """Obstacles whose box over the horizon is far from the trajectory's are left out before the stage loops
    (_near_obstacles); the cost, the constraint values and the derivatives equal those of the problem
    without them, and every obstacle left out is one _far skips at every stage."""
    from cilqr_agent.core.solver import _far, _near_obstacles
    near_cars = PASSING
    full = lane_problem(1, near_cars + FAR_CARS)
    without = lane_problem(1, near_cars + [FAR_CARS[2]])
    result = CILQRSolver().solve(full)
    X, U = result.states, result.controls
    data = kernel_problem(full)
    kept = list(_near_obstacles(data, X, q2))
    assert 0 in kept and 1 in kept and 2 not in kept and 3 not in kept
    for j in set(range(full.obstacles.count)) - set(kept):
        c, a = full.obstacles.centers[:, j], full.obstacles.half_axes[:, j]
        assert all(_far(X[k, 0], X[k, 1], c[k, 0], c[k, 1], a[k, 0], a[k, 1], data.circle_reach, q2)
                   for k in range(1, full.horizon + 1))
    terms_full = _kernel_terms(full, X, U, q2=q2)
    terms_without = _kernel_terms(without, X, U, q2=q2)
    for a, b in zip(terms_full, terms_without):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0.0)


def test_evaluation_stops_once_past_the_cutoff():
    """_evaluate's cutoff: a total above it is reported as inf (every term is non-negative, so the full
    cost is above it too); at or above the full cost the cost is the full one."""
    from cilqr_agent.core.solver import VIOLATION_KINDS, _evaluate, _project_start
    problem = lane_problem(1, PASSING)
    U = np.zeros((problem.horizon, 2))
    X = CILQRSolver().evaluate(problem, U).states
    data = kernel_problem(problem)
    proj, viol = np.empty((problem.horizon + 1, 5)), np.empty(len(VIOLATION_KINDS))
    _project_start(data.ref_s0, data.ref_h, data.ref_coef, problem.x0, proj)
    cost, objective = _evaluate(data, X, U, proj, problem.q1, problem.q2, viol, np.inf)
    assert np.isfinite(cost) and cost > 0
    assert _evaluate(data, X, U, proj, problem.q1, problem.q2, viol, cost) == (cost, objective)
    assert _evaluate(data, X, U, proj, problem.q1, problem.q2, viol, 0.5 * cost) == (np.inf, np.inf)
    assert CILQRSolver().evaluate(problem, U).cost == cost


# Four lanes (centres 0, 4, 8, 12 m) in the bench's traffic: a slower car 21 m ahead in the ego's lane, a faster one
# coming up 40 m behind in the lane to its left, and eight more (x relative to the ego, y, speed).
BOXED_IN = [(21.0, 3.8, 16.4), (108.5, 0.0, 24.1), (74.8, 0.2, 20.4), (57.9, 12.2, 16.8), (-16.8, -0.2, 19.2),
            (-40.4, 8.1, 21.7), (70.9, 8.1, 21.5), (38.3, 12.0, 18.4), (106.6, 11.9, 22.9), (-69.0, 11.8, 18.4)]


def test_a_solve_that_ends_infeasible_is_tried_again_from_the_next_starts():
    """The cold start that looks cheapest (braking hard for the car ahead) stops the ego in the way of the cars
    coming up behind, and no descent gets it out; from the next starts (gentler braking) the solver finds a
    collision-free plan. Without retries the cold solve ends infeasible."""
    cfg = PlannerConfig(model="bicycle", horizon=50)
    ref = ReferenceCurve.fit([[-100.0, 4.0], [1000.0, 4.0]])
    problem = Problem.build([0.0, 4.57, 25.15, 0.07], ref, cfg, desired_speed=25.0, road=(-6.0, 10.0),
                            obstacles=obstacles(BOXED_IN, cfg))
    once = CILQRSolver(dataclasses.replace(cfg.solver, cold_start_retries=0), cfg.barrier).solve(problem)
    assert not once.feasible and once.attempts == 1 and once.total_iterations == once.iterations
    retried = CILQRSolver(cfg.solver, cfg.barrier).solve(problem)
    assert cfg.solver.cold_start_retries == 2
    assert retried.feasible and retried.status is Status.CONVERGED
    assert retried.attempts == 3 and retried.total_iterations > retried.iterations == len(retried.history)
    assert retried.objective < 0.01 * once.objective  # it keeps its speed instead of stopping
    assert retried.states[-1, V] > 15.0 > once.states[-1, V]
    assert_true_footprints_clear(problem, retried, edges=(-2.0, 14.0))
    # a feasible first solve is not retried, nor one from a warm start (a planner has its own fallbacks)
    easy = CILQRSolver(cfg.solver, cfg.barrier).solve(lane_problem(2, PASSING, cfg))
    assert easy.feasible and easy.attempts == 1
    warm = CILQRSolver(cfg.solver, cfg.barrier).solve(problem, once.controls)
    assert not warm.feasible and warm.attempts == 1
