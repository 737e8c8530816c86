"""The rates model (state ``[px, py, v, theta, a, delta]``, controls ``[jerk, steering rate]``): Jacobians
against finite differences, the match with highway-env's ego, the gradients of its level, lateral-jerk and
headway terms, the optimality of its converged plans, and the comfort and emergency tiers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cilqr_agent import CILQRSolver, PlannerConfig, Problem, ReferenceCurve, Status, plan_snapshot
from cilqr_agent.core.constraints import (ellipse_value, headway_floor, lateral_acceleration,
                                          lateral_jerk_constraints, level_constraints)
from cilqr_agent.core.costs import (COMFORT_A_HI, COMFORT_A_LO, COMFORT_JERK, COMFORT_LAT, COMFORT_LAT_JERK,
                                    HALF_LENGTH, LATERAL_GAIN, N_WEIGHTS, S_HEADWAY, SPEED_HI, SPEED_LO, T_HEADWAY,
                                    W_BEYOND, W_HEADWAY, W_LEVEL_ACC, W_LEVEL_STEER, W_UNHELD, control_cost,
                                    headway_cost, level_cost)
from cilqr_agent.core.dynamics import VehicleModel, rates_for_levels
from cilqr_agent.core.geometry import ego_circles
from cilqr_agent.core.problem import Obstacles, comfortable_braking
from cilqr_agent.errors import ProblemError
from cilqr_agent.tools.step_breakdown import overtaking_snapshot
from finite_differences import central_differences, cost_gradient

RATES = PlannerConfig()  # the default model
assert RATES.model == "bicycle_rates"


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
        A_fd = central_differences(lambda z: model.step(z, u), x)
        B_fd = central_differences(lambda z: model.step(x, z), u)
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
        g = central_differences(lambda z: np.array([lateral_acceleration(z[0], z[1], 2.5)[0]]), np.array([v, d]))[0]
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
        np.testing.assert_allclose(g, central_differences(values, x), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("upper", [True, False])
def test_lateral_jerk_constraint_gradients(upper):
    for v, rate in [(25.0, 0.02), (12.0, -0.3)]:
        c, dv, ds = lateral_jerk_constraints(v, rate, 4.0, 2.5, upper)
        sign = 1.0 if upper else -1.0
        assert c == pytest.approx((sign * v * v * rate / 5.0 - 4.0) / 4.0)
        g = central_differences(lambda z: np.array([lateral_jerk_constraints(z[0], z[1], 4.0, 2.5, upper)[0]]), np.array([v, rate]))[0]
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
    np.testing.assert_allclose(lx, central_differences(cost, x), rtol=1e-4, atol=1e-6)
    c, g0, g1, g2 = headway_floor(x, s, th, gap_s, 2.0, 1.0)
    assert c == pytest.approx(2.0 + 20.0 - 25.0, abs=1e-6)
    floor = lambda z: np.array([headway_floor(z, *s_theta(z), gap_s, 2.0, 1.0)[0]])
    np.testing.assert_allclose([g0, g1], central_differences(floor, x)[0][:2], rtol=1e-4, atol=1e-6)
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
    final = dict(q1=result.q1, q2=result.q2)  # the barrier it ended at (steepened, sharpened)
    g_start = np.abs(cost_gradient(solver, problem, np.zeros_like(result.controls), **final)).max()
    g_end = np.abs(cost_gradient(solver, problem, result.controls, **final)).max()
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
    assert abs(X[-1, 1] - 8.0) < 1.0  # and it reached the other lane (the footprint inside its 4 m)


def test_a_plan_round_a_bend_uses_its_lateral_comfort_limit():
    """On a ring of 30 m radius, wanting 25 m/s, a plan with the level limits' barrier 5 times sharper
    (``barrier.level_sharpness``) drives at the 3 m/s^2 comfort limit and within it, where the traffic's barrier
    sharpness (the default) keeps it more than 15 % clear."""
    radius = 30.0
    phase = np.linspace(-np.pi / 2, 1.5 * np.pi, 400)
    ring = ReferenceCurve.fit(np.column_stack([radius * np.cos(phase), radius * np.sin(phase) + radius]))
    half_length = RATES.ego_length / 2
    steering = np.arctan(2 * np.tan(np.arcsin(half_length / radius)))  # the bicycle's on this radius
    x0 = np.array([0.0, 0.0, 8.0, 0.0, 0.0, steering])

    def lateral(sharpness):
        cfg = RATES.replace(barrier=dataclasses.replace(RATES.barrier, level_sharpness=sharpness))
        problem = Problem.build(x0, ring, cfg, desired_speed=25.0, road=(-2.0, 2.0), obstacles=Obstacles.none(30))
        result = CILQRSolver(cfg.solver, cfg.barrier).solve(problem)
        assert result.feasible
        return np.abs([lateral_acceleration(v, d, half_length)[0] for v, d in result.states[1:, [2, 5]]])

    limit = RATES.comfort.lateral_acceleration
    assert RATES.barrier.level_sharpness == 1.0
    used = lateral(5.0)
    assert np.median(used) >= 0.9 * limit and used.max() <= limit * (1 + 1e-3)
    assert np.median(lateral(1.0)) < 0.85 * limit
    problem = Problem.build(x0, ring, RATES, desired_speed=25.0, road=(-2.0, 2.0), obstacles=Obstacles.none(30))
    with pytest.raises(ProblemError, match="level_sharpness=0.5 must be a number >= 1"):
        dataclasses.replace(problem, level_sharpness=0.5)


def test_the_motion_tolerance_spares_the_iterations_a_hair_past_a_motion_limit_and_no_collision_constraint():
    """Braking for the car ahead in the overtaking snapshot, the cold solve first converges with its jerk 1.1 % past
    the comfort limit; with ``barrier.motion_tolerance = 0.02`` that plan is accepted (its obstacles, road and
    headway floor kept to ``violation_tolerance``), where the default grows the barrier and iterates on."""
    snapshot = overtaking_snapshot()
    strict = plan_snapshot(snapshot).candidates[0].result
    loose = plan_snapshot(snapshot, config={"barrier": {"motion_tolerance": 0.02}}).candidates[0].result
    assert strict.feasible and strict.max_violation <= RATES.barrier.violation_tolerance
    assert loose.feasible and loose.iterations < strict.iterations
    assert RATES.barrier.violation_tolerance < loose.violations["control"] <= 0.02
    assert max(loose.violations[kind] for kind in ("road", "obstacle", "headway")) <= loose.tolerance
    # Past the collision constraints' own tolerance a plan is not feasible, whatever the motion tolerance.
    for kind, value, feasible in [("comfort", 0.015, True), ("control", 0.025, False), ("obstacle", 0.005, False),
                                  ("road", 0.005, False), ("headway", 0.005, False)]:
        bent = dataclasses.replace(loose, violations={**loose.violations, kind: value})
        assert bent.feasible is feasible, kind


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


# --- the emergency tier's cost beyond the comfort limits ------------------------------------------

def _beyond_weights(v0=25.0):
    w = np.zeros(N_WEIGHTS)
    w[W_BEYOND] = 20.0
    w[COMFORT_A_LO], w[COMFORT_A_HI], w[COMFORT_LAT], w[COMFORT_JERK], w[COMFORT_LAT_JERK] = -3.0, 2.0, 3.0, 3.0, 4.0
    w[LATERAL_GAIN], w[HALF_LENGTH] = v0 * v0 / 5.0, 2.5
    return w


@pytest.mark.parametrize("a, delta", [(-4.2, 0.05), (2.6, -0.04), (-1.0, 0.01), (-3.5, 0.0)])
def test_beyond_comfort_level_terms_values_and_gradients(a, delta):
    """The squared excess of a and |a_lat| over the comfort limits: its value by hand, its gradient against
    central differences, and a Gauss-Newton Hessian that is exact on a and positive semi-definite."""
    w = _beyond_weights()
    x = np.array([0.0, 0.0, 25.0, 0.0, a, delta])
    lat = lateral_acceleration(25.0, delta, 2.5)[0]
    over_a = max(a - 2.0, -3.0 - a, 0.0)
    expected = 20.0 * (over_a ** 2 + max(abs(lat) - 3.0, 0.0) ** 2)
    lx, lxx = np.zeros(6), np.zeros((6, 6))
    assert level_cost(x, w, lx, lxx, with_derivatives=True) == pytest.approx(expected, rel=1e-12)
    cost = lambda z: level_cost(z, w, np.zeros(6), np.zeros((6, 6)), with_derivatives=False)
    np.testing.assert_allclose(lx, central_differences(cost, x), rtol=1e-5, atol=1e-6)
    assert lxx[4, 4] == pytest.approx(40.0 if over_a > 0 else 0.0)
    assert np.linalg.eigvalsh(lxx).min() >= -1e-9


@pytest.mark.parametrize("v, a, unheld", [(-0.05, -2.0, 2.05), (-0.05, 0.01, 0.04), (-0.05, 0.3, 0.0),
                                          (0.2, -2.0, 0.0), (30.0 - 1e-3, 1.0, 0.0), (30.5, 1.0, -1.5), (30.5, -1.0, 0.0)])
def test_unheld_acceleration_term_values_and_gradients(v, a, unheld):
    """Outside the speed range [0, 30] the simulator holds ``v_lo - v`` (``v_hi - v``) where the level asks for
    less (more): the term is the squared difference, zero inside the range, with an exact gradient and a positive
    semi-definite Hessian."""
    w = np.zeros(N_WEIGHTS)
    w[W_UNHELD], w[SPEED_LO], w[SPEED_HI] = 10.0, 0.0, 30.0
    x = np.array([0.0, 0.0, v, 0.0, a, 0.0])
    lx, lxx = np.zeros(6), np.zeros((6, 6))
    assert level_cost(x, w, lx, lxx, with_derivatives=True) == pytest.approx(10.0 * unheld ** 2, rel=1e-12)
    cost = lambda z: level_cost(z, w, np.zeros(6), np.zeros((6, 6)), with_derivatives=False)
    np.testing.assert_allclose(lx, central_differences(cost, x, 1e-7), rtol=1e-5, atol=1e-6)
    assert np.linalg.eigvalsh(lxx).min() >= -1e-9


@pytest.mark.parametrize("u", [[-6.0, 0.05], [4.0, -0.04], [1.0, 0.01]])
def test_beyond_comfort_rate_terms_values_and_gradients(u):
    """The squared excess of |jerk| and of the lateral jerk ``v0^2 steering rate / L`` over the comfort limits."""
    w = _beyond_weights()
    u = np.array(u)
    expected = 20.0 * (max(abs(u[0]) - 3.0, 0.0) ** 2 + max(abs(125.0 * u[1]) - 4.0, 0.0) ** 2)
    lu, luu = np.zeros(2), np.zeros((2, 2))
    assert control_cost(u, np.zeros(2), w, False, lu, luu, with_derivatives=True) == pytest.approx(expected)
    cost = lambda z: control_cost(z, np.zeros(2), w, False, np.zeros(2), np.zeros((2, 2)), with_derivatives=False)
    np.testing.assert_allclose(lu, central_differences(cost, u), rtol=1e-5, atol=1e-6)


def test_the_comfort_tier_has_no_cost_beyond_comfort_and_the_emergency_tier_has():
    assert _problem([], tier="comfort").weights[W_BEYOND] == 0.0
    emergency = _problem([], tier="emergency").weights
    assert emergency[W_BEYOND] == RATES.weights.beyond_comfort > 0
    assert (emergency[COMFORT_A_LO], emergency[COMFORT_A_HI]) == RATES.comfort.acceleration


def test_an_emergency_plan_brakes_no_harder_than_it_must():
    """A stopped car 100 m ahead at 25 m/s: the emergency tier stops in time either way; the cost beyond the
    comfort limits brakes no harder and ramps the braking in at a fraction of the jerk the tier allows."""
    solver = CILQRSolver(RATES.solver, RATES.barrier)
    plain = RATES.replace(weights=dataclasses.replace(RATES.weights, beyond_comfort=0.0))
    gentle = solver.solve(_problem([(100.0, 4.0, 0.0)], edges=(2.0, 6.0), tier="emergency"))
    harsh = solver.solve(_problem([(100.0, 4.0, 0.0)], cfg=plain, edges=(2.0, 6.0), tier="emergency"))
    assert gentle.feasible and harsh.feasible
    assert gentle.states[:, 4].min() >= harsh.states[:, 4].min()
    assert np.abs(gentle.controls[:, 0]).max() < 0.5 * np.abs(harsh.controls[:, 0]).max()


# --- safety margins that give way to comfortable braking ----------------------------------------

def _braking_path(v0, a0=0.0, cfg=RATES, y=4.0):
    dist, speeds = comfortable_braking(v0, a0, cfg)
    return np.column_stack([EGO[0] + dist, np.full(len(dist), y)]), np.zeros(len(dist)), speeds


def test_comfortable_braking_ramps_in_at_the_comfort_jerk_and_stops():
    dist, speeds = comfortable_braking(25.0, 1.0, RATES)
    a = np.diff(speeds) / RATES.dt
    c = RATES.comfort
    assert dist[0] == 0.0 and speeds[0] == 25.0 and speeds[-1] >= 0.0
    assert a[0] == pytest.approx(1.0 - c.jerk * RATES.dt)  # from +1 m/s^2, down at the comfort jerk ...
    moving = speeds[1:] > 0
    assert a[moving].min() == pytest.approx(c.acceleration[0])  # ... to the comfort deceleration
    np.testing.assert_allclose(np.diff(dist), speeds[:-1] * RATES.dt)
    level = RATES.replace(model="bicycle")
    a_level = np.diff(comfortable_braking(25.0, 1.0, level)[1]) / level.dt
    assert a_level[0] == pytest.approx(level.bounds.acceleration[0])  # no jerk in the level models


def _ellipses(cars, cfg=RATES):
    t = cfg.dt * np.arange(cfg.horizon + 1)
    centers = np.stack([np.column_stack([x + v * t, np.full(len(t), y)]) for x, y, v in cars], axis=1)
    return Obstacles.for_config(centers, np.zeros(centers.shape[:2]), [5.0] * len(cars), [2.0] * len(cars),
                                [v for _, _, v in cars], cfg)


def test_the_ellipse_of_a_vehicle_cut_in_ahead_gives_way_to_comfortable_braking_and_no_further():
    """A car cut in 18 m ahead at 18 m/s (the ego at 25 m/s), one in the next lane, one that has stopped ahead
    further on: only the cut-in's ellipse shrinks, just enough that braking at the comfort limits keeps out of it
    with a margin, back to its size once that braking opens the gap, never below its rectangle grown by a circle."""
    full = _ellipses([(18.0, 4.0, 18.0), (10.0, 8.0, 25.0), (150.0, 4.0, 0.0)])
    path, heading, _ = _braking_path(25.0)
    offsets, radius = ego_circles(RATES.ego_length, RATES.ego_width, RATES.safety.ego_circles)
    q_full = full._ego_inside(path, heading, offsets)
    assert (q_full[:, 0] < 1.0).any() and (q_full[:, 0] >= 1.0).any()  # the path enters the cut-in's, then leaves it
    assert (q_full[:, 1] >= 1.0).all()
    shrunk = full.around(path, heading, RATES, [5.0] * 3, [2.0] * 3, moving=[True, True, False])
    q = shrunk._ego_inside(path, heading, offsets)
    floor = np.array([2.5 + radius, 1.0 + radius])
    at_floor = np.any(np.isclose(shrunk.half_axes[:, 0], floor), axis=-1)
    margin = np.minimum(q_full[:, 0], 1.0 / 0.95 ** 2)  # (where the path was just outside, the ellipse is unchanged)
    assert (~at_floor).sum() > 5 and (q[~at_floor, 0] >= margin[~at_floor] - 1e-9).all()  # kept out, with the margin
    assert (q[:, 0] >= 1.0).all()  # (where an axis is at its floor the margin is less, never negative here)
    assert (shrunk.half_axes[:, 0] >= floor - 1e-12).all()
    np.testing.assert_array_equal(shrunk.half_axes[q_full[:, 0] >= 1.0, 0], full.half_axes[q_full[:, 0] >= 1.0, 0])
    np.testing.assert_array_equal(shrunk.half_axes[:, 1:], full.half_axes[:, 1:])  # the others keep theirs


def test_an_ellipse_the_ego_starts_inside_of_behind_it_grows_back_and_a_stopped_ones_stays_shrunk():
    full = _ellipses([(-12.0, 4.0, 30.0), (7.0, 5.0, 0.0)])
    path, heading, _ = _braking_path(0.0)  # standing still: the path stays where the ego is
    shrunk = full.around(path, heading, RATES, [5.0] * 2, [2.0] * 2, moving=[True, False])
    offsets, _ = ego_circles(RATES.ego_length, RATES.ego_width, RATES.safety.ego_circles)
    q0 = shrunk._ego_inside(path[:1], heading[:1], offsets)[0]
    assert q0 == pytest.approx(np.full(2, 1 / 0.95 ** 2))  # each starts just outside the ego's circles
    steps = int(round(2.0 / RATES.dt))  # ELLIPSE_RECOVERY_TIME
    np.testing.assert_allclose(shrunk.half_axes[steps:, 0], full.half_axes[steps:, 0])  # the one behind grows back
    np.testing.assert_allclose(shrunk.half_axes[:, 1], np.broadcast_to(shrunk.half_axes[0, 1], (RATES.horizon + 1, 2)))


def test_ego_inside_is_the_constraint_kernel_q():
    ellipses = _ellipses([(12.0, 5.0, 20.0), (-8.0, 2.0, 30.0)])
    path, heading, _ = _braking_path(22.0)
    heading = np.linspace(0.0, 0.2, len(heading))
    offsets, _ = ego_circles(RATES.ego_length, RATES.ego_width, RATES.safety.ego_circles)
    q = ellipses._ego_inside(path, heading, offsets)
    for k in (0, 7, 30):
        for j in range(2):
            x = np.array([path[k, 0], path[k, 1], 0.0, heading[k]])
            c, h = ellipses.centers[k, j], ellipses.headings[k, j]
            values = [1.0 - ellipse_value(x, np.cos(heading[k]), np.sin(heading[k]), o, c[0], c[1], np.cos(h), np.sin(h),
                                          *ellipses.half_axes[k, j]) for o in offsets]
            assert q[k, j] == pytest.approx(min(values), rel=1e-12)


def test_the_headway_floor_gives_way_only_where_recovery_is_allowed():
    """A leader 20 m ahead at 20 m/s (the ego at 25): comfortable braking cannot keep 2 m + 1 s at first, so the
    floor gives way there; where recovery is not allowed it holds; where the leader is stopped it gives way only
    to braking at the vehicle's limits (less), the same in both tiers."""
    leader = (20.0 + 5.0, 20.0)  # centre to centre
    gives = _problem([], edges=(2.0, 6.0), leader=leader)
    assert gives.floor_gap[0] < RATES.safety.standstill_gap
    N = RATES.horizon
    ref = ReferenceCurve.fit([[-100.0, 4.0], [1000.0, 4.0]])
    leader_s = 100.0 + leader[0] + leader[1] * RATES.dt * np.arange(N + 1)
    held = Problem.build(EGO, ref, RATES, desired_speed=25.0, road=(-2.0, 2.0), leader_s=leader_s,
                         headway_recovery=np.arange(N + 1) >= 5)
    np.testing.assert_array_equal(held.floor_gap[:5], RATES.safety.standstill_gap)
    np.testing.assert_allclose(held.floor_gap[5:], gives.floor_gap[5:])
    for tier in ("comfort", "emergency"):
        behind_stopped = Problem.build(EGO, ref, RATES, desired_speed=25.0, road=(-2.0, 2.0), leader_s=leader_s,
                                       tier=tier, leader_stopped=np.ones(N + 1, bool))
        assert (behind_stopped.floor_gap >= gives.floor_gap).all()
        assert (behind_stopped.floor_gap[1:5] > gives.floor_gap[1:5]).all()  # harder braking opens the gap sooner
    with pytest.raises(ProblemError, match="headway_recovery has shape"):
        Problem.build(EGO, ref, RATES, desired_speed=25.0, leader_s=leader_s, headway_recovery=np.ones(3, bool))


@pytest.mark.parametrize("tier", ["comfort", "emergency"])
def test_braking_shortfall_says_when_no_plan_keeps_the_headway_floor(tier):
    """A lane to move into (no recovery) whose leader is 12 m ahead at 20 m/s, the ego at 25: the shortfall is
    what braking at once at the tier's limits leaves the gap short of 2 m + v 1 s, worked out step by step; the
    solver finds no plan inside the floor there, and one where the leader is 60 m ahead (shortfall < 0)."""
    from cilqr_agent.core.problem import braking, braking_shortfall

    N, dt = RATES.horizon, RATES.dt
    ref = ReferenceCurve.fit([[-100.0, 4.0], [1000.0, 4.0]])
    t = dt * np.arange(N + 1)
    results = {}
    for ahead in (12.0, 60.0):
        leader_s = 100.0 + ahead + 5.0 + 20.0 * t  # centre to centre: 5 m of car lengths
        problem = Problem.build(EGO, ref, RATES, desired_speed=25.0, road=(-2.0, 2.0), leader_s=leader_s, tier=tier,
                                headway_recovery=False)
        dist, speeds = braking(25.0, 0.0, RATES, tier)
        need = RATES.safety.standstill_gap + RATES.safety.min_time_headway * speeds
        gap = (ahead + 20.0 * t) - dist
        assert problem.braking_shortfall == pytest.approx(np.max((need - gap)[1:]), abs=1e-9)
        # the same without assembling the problem (how a planner screens a lane out)
        assert braking_shortfall(EGO, ref, RATES, leader_s=leader_s, tier=tier,
                                 headway_recovery=False) == problem.braking_shortfall
        results[ahead] = problem.braking_shortfall, CILQRSolver(RATES.solver, RATES.barrier).solve(problem)
    short, result = results[12.0]
    assert short > 2.0 and result.violations["headway"] > 0.5 * short
    short, result = results[60.0]
    assert short < 0.0 and result.feasible
    no_leader = Problem.build(EGO, ref, RATES, desired_speed=25.0, road=(-2.0, 2.0), tier=tier)
    assert no_leader.braking_shortfall == -np.inf
    with pytest.raises(ProblemError, match="tier='fast'"):
        braking_shortfall(EGO, ref, RATES, leader_s=None, tier="fast")


@pytest.mark.parametrize("model", ["bicycle_rates", "bicycle"])
@pytest.mark.parametrize("tier", ["comfort", "emergency"])
def test_braking_profile_equals_the_step_by_step_definition(model, tier):
    """The compiled braking profile is the plain loop: the acceleration falls at the tier's jerk to its floor (at
    once for the level models), the speed to a standstill."""
    from cilqr_agent.core.problem import braking

    cfg = PlannerConfig().replace(model=model)
    rng = np.random.default_rng(0)
    for speed, a0 in zip(rng.uniform(-2.0, 40.0, 50), rng.uniform(-8.0, 4.0, 50)):
        limits = getattr(cfg, tier)
        lowest, jerk, a = ((limits.acceleration[0], limits.jerk, a0) if model == "bicycle_rates"
                           else (cfg.bounds.acceleration[0], np.inf, 0.0))
        s, v, dist, speeds = 0.0, max(speed, 0.0), [], []
        for _ in range(cfg.horizon + 1):
            dist.append(s)
            speeds.append(v)
            a = max(a - jerk * cfg.dt, lowest)
            s += v * cfg.dt
            v = max(v + a * cfg.dt, 0.0)
        got = braking(speed, a0, cfg, tier)
        assert np.array_equal(got[0], dist) and np.array_equal(got[1], speeds)


def test_ego_inside_equals_the_whole_array_formula():
    """Obstacles._ego_inside (compiled) is the broadcast numpy formula bit for bit, NaN included."""
    rng = np.random.default_rng(1)
    for trial in range(200):
        N, J, C = int(rng.integers(1, 40)), int(rng.integers(1, 12)), int(rng.integers(1, 5))
        ob = Obstacles(rng.normal(size=(N + 1, J, 2)) * 30 + 1000, rng.uniform(-4, 4, (N + 1, J)),
                       rng.uniform(0.5, 8, (N + 1, J, 2)))
        if trial % 20 == 0:
            ob.centers[0, 0, 0] = np.nan
        xy, heading, offsets = rng.normal(size=(N + 1, 2)) * 30 + 1000, rng.uniform(-4, 4, N + 1), rng.uniform(-2, 2, C)
        along = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        d = (xy[:, None, :] + offsets[None, :, None] * along[:, None, :])[:, None] - ob.centers[:, :, None, :]
        ch, sh = np.cos(ob.headings)[..., None], np.sin(ob.headings)[..., None]
        dl = (ch * d[..., 0] + sh * d[..., 1]) / ob.half_axes[..., 0:1]
        dt = (-sh * d[..., 0] + ch * d[..., 1]) / ob.half_axes[..., 1:2]
        assert np.array_equal(ob._ego_inside(xy, heading, offsets), np.min(dl * dl + dt * dt, axis=-1), equal_nan=True)
