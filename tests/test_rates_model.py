"""The rates model (state ``[px, py, v, theta, a, delta]``, controls ``[jerk, steering rate]``): Jacobians
against finite differences, the match with highway-env's ego, the gradients of its level, lateral-jerk and
headway terms, the optimality of its converged plans, and the comfort and emergency tiers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cilqr_agent import CILQRSolver, PlannerConfig, Problem, ReferenceCurve, Status
from cilqr_agent.core.constraints import (headway_floor, lateral_acceleration, lateral_jerk_constraints,
                                          level_constraints)
from cilqr_agent.core.costs import N_WEIGHTS, S_HEADWAY, T_HEADWAY, W_HEADWAY, W_LEVEL_ACC, W_LEVEL_STEER, \
    headway_cost, level_cost
from cilqr_agent.core.dynamics import VehicleModel, rates_for_levels
from cilqr_agent.core.problem import Obstacles

RATES = PlannerConfig()  # the default model
assert RATES.model == "bicycle_rates"


def _fd(f, x, eps=1e-6):
    """Central differences of ``f: (n,) -> (m,)`` (or scalar) at ``x``; the step relative to each entry."""
    cols = []
    for j in range(len(x)):
        h = eps * max(1.0, abs(x[j]))
        e = np.zeros(len(x))
        e[j] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def _random_state(rng):
    return np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(0.5, 38.0), rng.uniform(-3, 3),
                     rng.uniform(-5, 3), rng.uniform(-0.3, 0.3)])


@pytest.mark.parametrize("substeps", [1, 3])
def test_rates_jacobians_match_finite_differences(substeps):
    model = VehicleModel("bicycle_rates", dt=0.2, substeps=substeps)
    rng = np.random.default_rng(3)
    for _ in range(40):
        x, u = _random_state(rng), np.array([rng.uniform(-10, 10), rng.uniform(-1, 1)])
        A, B = model.jacobians(x, u)
        assert A.shape == (6, 6) and B.shape == (6, 2)
        A_fd = _fd(lambda z: model.step(z, u), x)
        B_fd = _fd(lambda z: model.step(x, z), u)
        np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(A_fd).max()))
        np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(B_fd).max()))


def test_rates_step_is_the_bicycle_step_with_the_new_levels():
    rates, levels = VehicleModel("bicycle_rates"), VehicleModel("bicycle")
    x = np.array([0.0, 4.0, 25.0, 0.1, 0.5, 0.01])
    u = np.array([2.0, -0.05])
    new = x[4:] + u * 0.2
    np.testing.assert_allclose(rates.step(x, u), np.concatenate([levels.step(x[:4], new), new]), rtol=0, atol=0)


def test_rates_rollout_reproduces_highway_env_when_sent_the_planned_levels():
    """The simulator's ego, sent the levels x_{k+1}[4:6] at every step, follows the rates model's plan."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    model = VehicleModel("bicycle_rates", dt=0.2, substeps=3)
    rng = np.random.default_rng(11)
    x0 = np.array([10.0, 4.0, 30.0, 0.05, 0.0, 0.0])
    U = np.column_stack([rng.uniform(-8, 8, 40), rng.uniform(-0.5, 0.5, 40)])
    X = model.rollout(x0, U)
    vehicle = Vehicle(Road(RoadNetwork.straight_road_network(3)), [x0[0], x0[1]], heading=x0[3], speed=x0[2])
    for k in range(40):
        vehicle.act({"acceleration": float(X[k + 1, 4]), "steering": float(X[k + 1, 5])})
        for _ in range(3):
            vehicle.step(0.2 / 3)
        state = np.array([*vehicle.position, vehicle.speed, vehicle.heading])
        np.testing.assert_allclose(X[k + 1, :4], state, rtol=0, atol=1e-9)


def test_rates_for_levels_inverts_the_rollout_of_the_levels():
    levels = np.array([[1.0, 0.0], [1.5, 0.02], [-3.0, 0.02], [-3.0, -0.01]])
    U = rates_for_levels(levels, [0.5, 0.0], 0.2)
    X = VehicleModel("bicycle_rates").rollout(np.array([0.0, 0.0, 20.0, 0.0, 0.5, 0.0]), U)
    np.testing.assert_allclose(X[1:, 4:], levels, atol=1e-12)


def test_lateral_acceleration_is_v_times_the_bicycle_yaw_rate_with_its_derivatives():
    from cilqr_agent.core.dynamics import bicycle_yaw_rate
    for v, d in [(25.0, 0.01), (10.0, -0.2), (3.0, 0.6)]:
        lat, dv, dd = lateral_acceleration(v, d, 2.5)
        assert lat == pytest.approx(v * bicycle_yaw_rate(v, d, 5.0), rel=1e-12)
        g = _fd(lambda z: np.array([lateral_acceleration(z[0], z[1], 2.5)[0]]), np.array([v, d]))[0]
        np.testing.assert_allclose([dv, dd], g, rtol=1e-6)


def test_level_constraints_values_and_gradients():
    rng = np.random.default_rng(5)
    c, g = np.empty(6), np.empty((6, 6))
    for _ in range(20):
        x = _random_state(rng)
        args = (-3.0, 2.0, 2.5, -0.25, 0.25, 0.25, 3.0, 3.0, 2.5)
        level_constraints(x, *args, c, g)
        lat = lateral_acceleration(x[2], x[5], 2.5)[0]
        np.testing.assert_allclose(c, [(x[4] - 2) / 2.5, (-3 - x[4]) / 2.5, (x[5] - 0.25) / 0.25,
                                       (-0.25 - x[5]) / 0.25, (lat - 3) / 3, (-lat - 3) / 3], rtol=1e-12)

        def values(z):
            out, gz = np.empty(6), np.empty((6, 6))
            level_constraints(z, *args, out, gz)
            return out
        np.testing.assert_allclose(g, _fd(values, x), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("upper", [True, False])
def test_lateral_jerk_constraint_gradients(upper):
    for v, rate in [(25.0, 0.02), (12.0, -0.3)]:
        c, dv, ds = lateral_jerk_constraints(v, rate, 4.0, 2.5, upper)
        sign = 1.0 if upper else -1.0
        assert c == pytest.approx((sign * v * v * rate / 5.0 - 4.0) / 4.0)
        g = _fd(lambda z: np.array([lateral_jerk_constraints(z[0], z[1], 4.0, 2.5, upper)[0]]), np.array([v, rate]))[0]
        np.testing.assert_allclose([dv, ds], g, rtol=1e-6)


def test_headway_cost_and_floor_gradients_along_a_curved_reference():
    t = np.linspace(0.0, np.pi / 2, 91)
    ref = ReferenceCurve.fit(np.column_stack([100 * np.sin(t), 100 - 100 * np.cos(t)]))
    w = np.zeros(N_WEIGHTS)
    w[W_HEADWAY], w[T_HEADWAY], w[S_HEADWAY] = 0.7, 1.5, 2.0

    def s_theta(x):
        s, _, th = ref.project(x[:2])
        return s, th

    x = np.array([*ref.position(40.0), 20.0, ref.heading(40.0), 0.0, 0.0])
    gap_s = 40.0 + 25.0  # 25 m of gap: the desired 2 + 1.5 * 20 = 32 m is not met
    lx, lxx = np.zeros(6), np.zeros((6, 6))
    s, th = s_theta(x)
    value = headway_cost(x, s, th, gap_s, w, lx, lxx, with_derivatives=True)
    assert value == pytest.approx(0.7 * (32.0 - 25.0) ** 2, rel=1e-6)
    cost = lambda z: headway_cost(z, *s_theta(z), gap_s, w, np.zeros(6), np.zeros((6, 6)), with_derivatives=False)
    np.testing.assert_allclose(lx, _fd(cost, x), rtol=1e-4, atol=1e-6)
    c, g0, g1, g2 = headway_floor(x, s, th, gap_s, 2.0, 1.0)
    assert c == pytest.approx(2.0 + 20.0 - 25.0, abs=1e-6)
    floor = lambda z: np.array([headway_floor(z, *s_theta(z), gap_s, 2.0, 1.0)[0]])
    np.testing.assert_allclose([g0, g1, 0.0, g2 if False else 0.0][:2], _fd(floor, x)[0][:2], rtol=1e-4, atol=1e-6)
    assert g2 == pytest.approx(1.0)
    assert headway_floor(x, s, th, np.nan, 2.0, 1.0)[0] == -np.inf


def test_level_cost_gradient_and_hessian():
    w = np.zeros(N_WEIGHTS)
    w[W_LEVEL_ACC], w[W_LEVEL_STEER] = 1.3, 250.0
    x = np.array([0.0, 0.0, 20.0, 0.0, -1.5, 0.03])
    lx, lxx = np.zeros(6), np.zeros((6, 6))
    assert level_cost(x, w, lx, lxx, with_derivatives=True) == pytest.approx(1.3 * 2.25 + 250.0 * 0.0009)
    np.testing.assert_allclose(lx[4:], [2 * 1.3 * -1.5, 2 * 250.0 * 0.03])
    np.testing.assert_allclose(np.diag(lxx)[4:], [2.6, 500.0])


# --- solves --------------------------------------------------------------------------------------

EGO = np.array([0.0, 4.0, 25.0, 0.0])


def _problem(cars, cfg=RATES, edges=(-2.0, 10.0), y_ref=4.0, tier="comfort", u_prev=None, leader=None):
    ref = ReferenceCurve.fit([[-100.0, y_ref], [1000.0, y_ref]])
    N, dt = cfg.horizon, cfg.dt
    t = dt * np.arange(N + 1)
    centers = np.stack([np.column_stack([x + v * t, np.full(N + 1, y)]) for x, y, v in cars], axis=1) \
        if cars else np.zeros((N + 1, 0, 2))
    obs = Obstacles.for_config(centers, np.zeros(centers.shape[:2]), [5.0] * len(cars), [2.0] * len(cars),
                               [v for _, _, v in cars], cfg)
    leader_s = None if leader is None else 100.0 + leader[0] + leader[1] * t  # the reference starts at x = -100
    return Problem.build(EGO, ref, cfg, desired_speed=25.0, road=(edges[0] - y_ref, edges[1] - y_ref),
                         obstacles=obs, u_prev=u_prev, tier=tier, leader_s=leader_s)


def _grad(solver, problem, U, h=1e-6):
    g = np.zeros_like(U)
    for k in range(U.shape[0]):
        for i in range(2):
            e = np.zeros_like(U)
            e[k, i] = h
            g[k, i] = (solver.evaluate(problem, U + e).cost - solver.evaluate(problem, U - e).cost) / (2 * h)
    return g


@pytest.mark.parametrize("case", ["overtake", "follow"])
def test_converged_rates_plan_is_a_stationary_point_of_the_true_cost(case):
    """Central differences of the solver's own cost: the derivatives the iterations used (the chained
    Jacobians, the level, lateral-jerk and headway terms, every active barrier) were the right ones."""
    if case == "overtake":
        problem = _problem([(40.0, 4.0, 15.0), (-30.0, 8.0, 25.0)], y_ref=8.0)
    else:  # a single lane behind a slower leader: the headway cost and floor are active
        problem = _problem([(45.0, 4.0, 18.0)], edges=(2.0, 6.0), leader=(45.0, 18.0))
    solver = CILQRSolver(dataclasses.replace(RATES.solver, tolerance=1e-12, max_iterations=500), RATES.barrier)
    result = solver.solve(problem)
    assert result.status is Status.CONVERGED and result.feasible
    final = dataclasses.replace(problem, q1=result.q1, q2=result.q2)
    g_start = np.abs(_grad(solver, final, np.zeros_like(result.controls))).max()
    g_end = np.abs(_grad(solver, final, result.controls)).max()
    assert g_end < 1e-6 * g_start


def test_comfortable_plan_keeps_every_comfort_limit():
    """A lane change past a slower car: the plan's levels stay inside the comfort tier and its rates inside
    the jerk and lateral-jerk limits."""
    problem = _problem([(40.0, 4.0, 15.0)], y_ref=8.0)
    result = CILQRSolver(RATES.solver, RATES.barrier).solve(problem)
    assert result.feasible
    X, U = result.states, result.controls
    c = RATES.comfort
    slack = 0.01  # the barrier's violation tolerance, scaled back to units
    assert X[1:, 4].min() >= c.acceleration[0] - slack and X[1:, 4].max() <= c.acceleration[1] + slack
    lat = np.array([lateral_acceleration(v, d, 2.5)[0] for v, d in X[1:, [2, 5]]])
    assert np.abs(lat).max() <= c.lateral_acceleration * (1 + 1e-3) and np.abs(lat).max() > 0.3  # it did turn
    assert np.abs(U[:, 0]).max() <= c.jerk * (1 + 1e-3)
    assert np.abs(X[:-1, 2] ** 2 * U[:, 1] / 5.0).max() <= c.lateral_jerk * (1 + 1e-3)
    assert abs(X[-1, 1] - 8.0) < 0.5  # and it reached the other lane


def test_a_hard_stop_needs_the_emergency_tier():
    """A stopped car ahead at 25 m/s on a one-lane road: 35 m is too close for any tier; at 100 m (about 91 m
    to stop in) the comfort tier's -3 m/s^2 is not enough and the emergency tier's -5 m/s^2 is."""
    comfort = _problem([(40.0, 4.0, 0.0)], edges=(2.0, 6.0))
    solver = CILQRSolver(RATES.solver, RATES.barrier)
    assert not solver.solve(comfort).feasible
    free = _problem([(100.0, 4.0, 0.0)], edges=(2.0, 6.0))
    easy = _problem([(100.0, 4.0, 0.0)], edges=(2.0, 6.0), tier="emergency")
    assert not solver.solve(free).feasible  # 25^2 / (2 * 3) = 104 m: too short for the comfort tier
    result = solver.solve(easy)          # 25^2 / (2 * 5) = 62.5 m (plus the jerk ramp): enough
    assert result.feasible and result.states[1:, 4].min() < -3.0


def test_levels_outside_the_comfort_limits_are_brought_back_at_comfort_rates():
    """After an emergency brake (a = -5 applied last), the comfort tier accepts the way back at its jerk."""
    problem = _problem([], edges=(2.0, 6.0), u_prev=[-5.0, 0.0])
    assert problem.level_bounds[0, 0] == -5.0 and problem.level_bounds[-1, 0] == -3.0  # back within 2.7 s
    result = CILQRSolver(RATES.solver, RATES.barrier).solve(problem)
    assert result.feasible and result.states[0, 4] == -5.0
