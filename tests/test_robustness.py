"""Bad input and numerical trouble: the documented exception, or a finite plan / a finite action
inside the action space; never a crash inside the control loop, never a NaN action."""

from __future__ import annotations

import json
import dataclasses
import os
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import cilqr_agent as ca
from cilqr_agent import CILQRPolicy, SnapshotError, make_env, plan_snapshot
from cilqr_agent.planning.modes import Mode
from cilqr_agent.core.geometry import footprint

LIGHT = {"vehicles_count": 5, "duration": 3}
LANES = [{"id": i, "center": [[-100.0, 4.0 * i], [600.0, 4.0 * i]], "width": 4.0} for i in range(3)]


@pytest.fixture(scope="module")
def env():
    env = make_env("highway-fast-v0", LIGHT)
    env.reset(seed=0)
    yield env
    env.close()


# --- observations --------------------------------------------------------------------------------

wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                 st.sampled_from([0.0, 1.0, -1.0, 1e9, -1e9, 1e300, np.nan, np.inf, -np.inf]))


def _observation_strategy(shape):
    rows, cols = shape
    good = hnp.arrays(np.float64, shape, elements=wild)
    other_shapes = hnp.arrays(np.float64, hnp.array_shapes(min_dims=0, max_dims=3, max_side=6), elements=wild)
    return st.one_of(good, other_shapes)


# A short run in CI; HYPOTHESIS_PROFILE=fuzz (tests/conftest.py) runs the profile's 10,000 examples.
OBSERVATION_EXAMPLES = settings.get_profile("fuzz").max_examples if os.environ.get("HYPOTHESIS_PROFILE") == "fuzz" else 60


@settings(max_examples=OBSERVATION_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_observation_gives_a_finite_action_inside_the_space_or_a_shape_error(env, data):
    policy = CILQRPolicy(env)
    base, _ = env.reset(seed=0)
    obs = data.draw(st.one_of(
        _observation_strategy(base.shape),
        # a real observation with some entries replaced by wild values
        hnp.arrays(np.bool_, base.shape).flatmap(
            lambda mask: hnp.arrays(np.float64, base.shape, elements=wild).map(lambda v: np.where(mask, v, base)))))
    readable = obs.ndim == 2 and obs.shape[0] >= 1 and obs.shape[1] == base.shape[1]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow or invalid-value warnings either
        if not readable:  # the wrong shape is the env's configuration: the documented error, in any mode
            with pytest.raises(ca.ObservationError, match="shape"):
                policy(obs)
            event("wrong shape: ObservationError")
            return
        action = policy(obs)  # any values in the right shape are data faults: the fallback answers them
    event(f"readable: mode {policy.last_mode.value}")
    assert action.dtype == np.float32 and action.shape == (2,)
    assert np.all(np.isfinite(action)) and env.action_space.contains(action)


def test_a_non_numeric_observation_is_an_observation_error_in_every_mode(env):
    for behaviour in ({"strict": True}, {"strict": False}):
        with pytest.raises(ca.ObservationError, match="not a numeric array"):
            CILQRPolicy(env, {"behaviour": behaviour})([["a", "b"]])


def test_bad_rows_are_left_out_and_counted(env):
    policy = CILQRPolicy(env)
    obs, _ = env.reset(seed=0)
    obs = obs.copy()
    obs[1, 1] = np.nan      # a vehicle with a NaN position
    obs[2, 3] = 1e12        # an absurd speed
    obs[3, 0] = np.nan      # a NaN presence
    action = policy(obs)
    assert env.action_space.contains(action)
    assert policy.diagnostics.dropped_rows == 3
    assert policy.last_mode == Mode.PLANNED


def test_injected_solver_exception_leads_to_the_fallback(env, monkeypatch):
    policy = CILQRPolicy(env)
    obs, _ = env.reset(seed=0)

    def broken(*args, **kwargs):
        raise FloatingPointError("injected")

    monkeypatch.setattr(policy.behaviour.planner.solver, "solve", broken)
    action = policy(obs)
    assert np.all(np.isfinite(action)) and env.action_space.contains(action)
    assert policy.diagnostics.modes[Mode.ERROR_BRAKE] == 1
    assert "injected" in policy.diagnostics.errors[-1]
    strict = CILQRPolicy(env, {"behaviour": {"strict": True}})
    monkeypatch.setattr(strict.behaviour.planner.solver, "solve", broken)
    with pytest.raises(FloatingPointError, match="injected"):
        strict(obs)


def test_a_tiny_step_budget_still_gives_a_finite_action(env):
    policy = CILQRPolicy(env, {"behaviour": {"step_time_budget_s": 1e-9}})
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        action = policy(obs)
        assert env.action_space.contains(action) and np.all(np.isfinite(action))
        obs, *_ = env.step(action)
    plan = policy.last_plan
    assert plan is not None and len(plan.candidates) == 1  # only the ego lane was reached
    assert plan.candidates[0].result.status is ca.Status.TIME_BUDGET


# --- snapshots -----------------------------------------------------------------------------------

plausible = st.floats(-60.0, 60.0)
coordinate = st.one_of(plausible, st.floats(-1e5, 1e5), st.sampled_from([0.0, 1e-300, 1e5, -1e5]))
speed = st.one_of(st.floats(-100.0, 100.0), st.sampled_from([0.0, 100.0, -100.0]))
corrupt = st.sampled_from([np.nan, np.inf, -np.inf, None, "x", [1.0, 2.0], True, 1e12])


@st.composite
def wild_snapshots(draw):
    """Well-formed snapshots whose numbers are anywhere inside the documented ranges."""
    n_lanes = draw(st.integers(1, 3))
    lanes = []
    for i in range(n_lanes):
        y = 4.0 * i
        center = draw(st.one_of(
            st.just([[-100.0, y], [600.0, y]]),
            st.lists(st.tuples(coordinate, coordinate), min_size=2, max_size=6, unique=True)
            .filter(lambda pts: np.max(np.hypot(*np.diff(np.array(pts), axis=0).T)) > 1.0)  # has a length
            .map(lambda pts: [list(p) for p in pts])))
        lanes.append({"id": i, "center": center, "width": draw(st.floats(0.5, 10.0))})
    obstacles = [{"x": draw(coordinate), "y": draw(coordinate), "vx": draw(speed), "vy": draw(speed),
                  "heading": draw(coordinate)} for _ in range(draw(st.integers(0, 4)))]
    return {"ego": {"x": draw(coordinate), "y": draw(coordinate), "heading": draw(coordinate), "speed": draw(speed)},
            "obstacles": obstacles, "lanes": lanes, "ego_lane": draw(st.integers(0, n_lanes - 1)),
            "desired_speed": draw(st.floats(0.0, 60.0)), "horizon": draw(st.integers(2, 20))}


@st.composite
def corrupted_snapshots(draw):
    """A well-formed snapshot with one field corrupted: a NaN, an infinity, a wrong type or shape, a
    value out of range, a missing key."""
    snap = draw(wild_snapshots())
    table = draw(st.sampled_from(["ego", "obstacle", "lane", "top"]))
    if table == "ego":
        snap["ego"][draw(st.sampled_from(sorted(snap["ego"])))] = draw(corrupt)
    elif table == "obstacle" and snap["obstacles"]:
        ob = snap["obstacles"][0]
        ob[draw(st.sampled_from(sorted(ob)))] = draw(corrupt)
    elif table == "lane":
        snap["lanes"][0][draw(st.sampled_from(["center", "width", "id"]))] = draw(st.one_of(
            corrupt, hnp.arrays(np.float64, hnp.array_shapes(max_dims=3, max_side=4), elements=wild)
            .map(lambda a: a.tolist())))
    else:
        key = draw(st.sampled_from(["ego_lane", "desired_speed", "horizon", "dt", "lanes", "obstacles"]))
        if draw(st.booleans()):
            snap.pop(key, None)
        else:
            snap[key] = draw(corrupt)
    return snap


def _assert_finite_plan(plan):
    for name in ("t", "xy", "heading", "speed", "acceleration", "steering", "yaw_rate"):
        assert np.all(np.isfinite(getattr(plan, name))), name


@settings(max_examples=100, deadline=None)
@given(wild_snapshots())
def test_any_well_formed_snapshot_gives_a_finite_plan(snapshot):
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow or invalid-value warnings
        _assert_finite_plan(plan_snapshot(snapshot))


@settings(max_examples=150, deadline=None)
@given(corrupted_snapshots())
def test_any_corrupted_snapshot_gives_a_finite_plan_or_a_snapshot_error(snapshot):
    try:
        plan = plan_snapshot(snapshot)
    except SnapshotError as exc:
        assert str(exc)  # the message names what is wrong
        return
    _assert_finite_plan(plan)  # (some corruptions are harmless: an obstacle's heading of 1e12 rad)


@settings(max_examples=50, deadline=None)
@given(wild_snapshots())
def test_a_scene_written_as_a_snapshot_parses_back_to_the_same_scene(snapshot):
    scene = ca.parse_snapshot(snapshot)
    written = ca.to_snapshot(scene)
    assert ca.to_snapshot(ca.parse_snapshot(json.loads(json.dumps(written)))) == written


def _snapshot(ego, obstacles=()):
    return {"ego": ego, "obstacles": list(obstacles), "lanes": LANES, "ego_lane": 1, "desired_speed": 25.0}


def _plan_quietly(snapshot):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow would warn
        plan = plan_snapshot(snapshot)
    for name in ("xy", "heading", "speed", "acceleration", "steering"):
        assert np.all(np.isfinite(getattr(plan, name))), name
    return plan


# --- infeasible starts ---------------------------------------------------------------------------


def test_start_inside_an_obstacle_ellipse_plans_and_gets_out():
    ego = {"x": 0.0, "y": 4.0, "heading": 0.0, "speed": 25.0}
    plan = _plan_quietly(_snapshot(ego, [{"x": 9.0, "y": 4.0, "vx": 22.0, "vy": 0.0}]))
    # By the end of the horizon the ego is out of the obstacle's ellipse and clear of its footprint.
    cand = next(c for c in plan.candidates if c.lane == plan.lane)
    obs = cand.problem.obstacles
    (ox, oy), (a, b) = obs.centers[-1, 0], obs.half_axes[-1, 0]
    assert ((plan.xy[-1, 0] - ox) / a) ** 2 + ((plan.xy[-1, 1] - oy) / b) ** 2 > 1.0


def test_start_off_the_road_comes_back():
    ego = {"x": 0.0, "y": 10.5, "heading": 0.0, "speed": 20.0}  # centre beyond the edge at y = 10
    plan = _plan_quietly(_snapshot(ego))
    corners = footprint(plan.xy[-1, 0], plan.xy[-1, 1], plan.heading[-1], 5.0, 2.0)
    assert corners[:, 1].max() < 10.0 and corners[:, 1].min() > -2.0


@pytest.mark.parametrize("speed", [0.0, -3.0])
def test_start_at_standstill_or_backwards_moves_forward(speed):
    plan = _plan_quietly(_snapshot({"x": 0.0, "y": 4.0, "heading": 0.0, "speed": speed}))
    assert plan.speed[-1] > 5.0
    assert plan.speed[1] > plan.speed[0]  # (backwards, the simulator's speed clip pulls it up at once)


def test_start_with_an_obstacle_right_on_top_of_the_ego_is_finite():
    ego = {"x": 0.0, "y": 4.0, "heading": 0.0, "speed": 25.0}
    plan = _plan_quietly(_snapshot(ego, [{"x": 0.0, "y": 4.0, "vx": 25.0, "vy": 0.0}]))
    assert not plan.feasible  # nothing can be feasible; the answer is still a finite plan


def test_fallback_ladder_brakes_when_nothing_is_acceptable(env):
    """Wedged between cars in every lane, 1 m behind one 5 m/s slower: the plan is a braking one and the action is
    finite. (Behind a car at its own speed the comfort tier finds a way to drop back: that is no wedge.)"""
    policy = CILQRPolicy(env)
    obs, _ = env.reset(seed=0)
    obs = obs.copy()
    ego_x, ego_y = obs[0, 1], obs[0, 2]
    for row, dy in zip(range(1, 5), (-4.0, 0.0, 4.0, 0.0)):
        obs[row, :] = [1.0, ego_x + (1.0 if dy else 6.0), ego_y + dy, 25.0 if dy else 20.0, 0.0, 1.0, 0.0]
    action = policy(obs)
    assert env.action_space.contains(action) and np.all(np.isfinite(action))
    assert policy.last_mode != Mode.PLANNED
    if policy.last_mode == Mode.FALLBACK_BRAKE:
        assert policy.action_map.to_controls(action)[0] < 0.0


def test_a_lane_change_candidate_is_acceptable_only_if_its_plan_ends_in_its_lane():
    """Behind a slower car the plan into each neighbour lane is judged by where it ends: a plan that only runs
    between the lanes (past the slow car on the far side of the ego's lane, say) is no lane change."""
    ego = {"x": 0.0, "y": 4.0, "heading": 0.0, "speed": 25.0}
    plan = _plan_quietly(_snapshot(ego, [{"x": 30.0, "y": 4.0, "vx": 15.0, "vy": 0.0}]))
    changes = [c for c in plan.candidates if c.lane != 1]
    assert changes
    for c in changes:
        _, d, _ = c.problem.reference.project(c.result.states[-1, :2])
        assert c.arrives == (abs(d) <= 2.0)  # the snapshot's lanes are 4 m wide
        assert not dataclasses.replace(c, arrives=False).acceptable
