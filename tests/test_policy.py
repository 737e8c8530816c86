"""The closed loop: the action map against highway-env's own, CILQRPolicy on short highway-fast
episodes (actions, plans, wrappers, the SB3 protocol, determinism, errors inside planning, timing
from the env), and run_episode's summary and plot."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from cilqr_agent import CILQRPolicy, EnvError, Plan, make_env, run_episode
from cilqr_agent.errors import ObservationError
from cilqr_agent.agent.actions import ActionMap
from cilqr_agent.planning.modes import Mode

FAST = "highway-fast-v0"
LIGHT = {"vehicles_count": 5, "duration": 3}


@pytest.fixture
def env():
    e = make_env(FAST, LIGHT)
    yield e
    e.close()


def drive(env, policy, steps, seed=0):
    """Reset with ``seed`` and drive ``steps`` steps (fewer if the episode ends); the actions sent."""
    obs, _ = env.reset(seed=seed)
    actions = []
    for _ in range(steps):
        action = policy(obs)
        actions.append(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return actions


# --- the action map ---------------------------------------------------------------------------


@pytest.mark.parametrize("action_config", [
    {},
    {"acceleration_range": [-3.0, 2.0], "steering_range": [-0.3, 0.5]},  # asymmetric ranges
])
def test_action_map_round_trip_against_highway_env(action_config):
    env = make_env(FAST, {**LIGHT, "action": action_config})
    action_type = env.unwrapped.action_type
    amap = ActionMap.from_env(env)
    assert amap.acc == tuple(action_type.acceleration_range)
    assert amap.steer == tuple(action_type.steering_range)
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = rng.uniform(*action_type.acceleration_range)
        delta = rng.uniform(*action_type.steering_range)
        action = amap.to_action(a, delta)
        assert action.dtype == np.float32 and action.shape == (2,)
        applied = action_type.get_action(action)
        assert applied["acceleration"] == pytest.approx(a, abs=1e-6)
        assert applied["steering"] == pytest.approx(delta, abs=1e-6)
        np.testing.assert_allclose(amap.to_controls(action), [applied["acceleration"], applied["steering"]],
                                   atol=1e-6)  # highway-env computes in float32
    env.close()


@pytest.mark.parametrize("controls", [(100.0, 0.0), (-100.0, 3.0), (0.0, -3.0), (np.nan, 0.1),
                                      (1.0, np.nan), (np.inf, -np.inf), (np.nan, np.nan)])
def test_action_map_out_of_range_and_nan_controls_are_clipped_and_finite(env, controls):
    amap = ActionMap.from_env(env)
    action = amap.to_action(*controls)
    assert action.dtype == np.float32 and action.shape == (2,)
    assert np.all(np.isfinite(action))
    assert np.all(np.abs(action) <= 1.0)
    assert env.action_space.contains(action)
    for value, bounds, u in zip(controls, (amap.acc, amap.steer), action):
        if np.isfinite(value) and value > bounds[1]:
            assert u == 1.0
        if np.isfinite(value) and value < bounds[0]:
            assert u == -1.0


def test_non_finite_control_maps_to_zero_control_even_with_asymmetric_ranges():
    amap = ActionMap((-3.0, 2.0), (-0.5, 0.25))
    np.testing.assert_allclose(amap.to_controls(amap.to_action(float("nan"), float("inf"))), [0.0, 0.0], atol=1e-6)


def test_action_map_rejects_a_non_continuous_env():
    import highway_env  # noqa: F401

    discrete = gym.make(FAST)  # DiscreteMetaAction
    with pytest.raises(EnvError, match="ContinuousAction"):
        ActionMap.from_env(discrete)
    with pytest.raises(EnvError):
        CILQRPolicy(discrete)
    discrete.close()


# --- the policy --------------------------------------------------------------------------------


@pytest.mark.sim
def test_short_episode_gives_valid_actions_and_plans(env):
    policy = CILQRPolicy(env)
    N = policy.config.horizon
    obs, _ = env.reset(seed=0)
    for _ in range(12):
        action = policy(obs)
        assert isinstance(action, np.ndarray) and action.dtype == np.float32 and action.shape == (2,)
        assert np.all(np.isfinite(action))
        assert env.action_space.contains(action)
        plan = policy.last_plan
        assert isinstance(plan, Plan)
        assert policy.last_mode != Mode.ERROR_BRAKE
        shapes = {"t": (N + 1,), "xy": (N + 1, 2), "heading": (N + 1,), "speed": (N + 1,),
                  "acceleration": (N,), "steering": (N,), "yaw_rate": (N,), "controls": (N, 2)}
        for name, shape in shapes.items():
            value = getattr(plan, name)
            assert value.shape == shape, name
            assert np.all(np.isfinite(value)), name
        np.testing.assert_allclose(plan.t, policy.config.dt * np.arange(N + 1))
        # the plan starts at the ego, and the action is the plan's first control
        ego = env.unwrapped.vehicle
        np.testing.assert_allclose(plan.xy[0], ego.position, atol=1e-6)
        # The plan's first levels, inside the action's ranges (the barrier may leave a level a hair outside).
        am = policy.action_map
        expected = [np.clip(plan.acceleration[0], *am.acc), np.clip(plan.steering[0], *am.steer)]
        np.testing.assert_allclose(am.to_controls(action), expected, atol=1e-5)
        obs, reward, terminated, truncated, _ = env.step(action)
        assert np.isfinite(reward)
        if terminated or truncated:
            break
    diag = policy.diagnostics
    assert diag.steps == 12 and sum(diag.modes.values()) == 12
    assert diag.errors == [] and Mode.ERROR_BRAKE not in diag.modes
    assert not env.unwrapped.vehicle.crashed


@pytest.mark.sim
def test_policy_works_through_wrappers():
    from gymnasium.wrappers import RecordEpisodeStatistics, TimeLimit

    wrapped = RecordEpisodeStatistics(TimeLimit(make_env(FAST, {"vehicles_count": 5, "duration": 10}),
                                                max_episode_steps=5))
    policy = CILQRPolicy(wrapped)
    assert policy.config.dt == pytest.approx(0.2)
    obs, _ = wrapped.reset(seed=1)
    truncated = terminated = False
    steps = 0
    while not (terminated or truncated):
        action = policy(obs)
        assert wrapped.action_space.contains(action)
        assert isinstance(policy.last_plan, Plan)
        obs, reward, terminated, truncated, info = wrapped.step(action)
        steps += 1
    assert steps == 5 and truncated
    assert "episode" in info
    assert Mode.ERROR_BRAKE not in policy.diagnostics.modes
    # a second episode after a reset (new road objects) still plans
    obs, _ = wrapped.reset(seed=2)
    policy.reset()
    policy(obs)
    assert policy.last_mode != Mode.ERROR_BRAKE
    wrapped.close()


@pytest.mark.sim
def test_predict_protocol_and_episode_start_reset(env):
    policy = CILQRPolicy(env)
    obs, _ = env.reset(seed=0)
    state = object()
    action, returned = policy.predict(obs, state=state)
    assert returned is state
    assert env.action_space.contains(action)
    action2, state2 = policy.predict(obs, None, None, True)  # positional, as SB3's callers do
    assert state2 is None and env.action_space.contains(action2)
    assert policy.diagnostics.steps == 2
    obs, *_ = env.step(action)
    policy.predict(obs, episode_start=[False])
    assert policy.diagnostics.steps == 3
    assert policy.last_plan is not None
    action, state = policy.predict(obs, episode_start=np.array([True]))
    assert state is None
    assert policy.diagnostics.steps == 1  # reset, then one call
    assert env.action_space.contains(action)
    # A vectorised env with one env passes a batch of one observation.
    batched, _ = policy.predict(obs[None], episode_start=[False])
    assert batched.shape == (1, 2) and policy.last_mode != Mode.ERROR_BRAKE
    with pytest.raises(ObservationError, match="batch of 2"):
        policy.predict(np.stack([obs, obs]))


@pytest.mark.sim
def test_same_seed_gives_identical_actions(env):
    first = drive(env, CILQRPolicy(env), 8)
    other = make_env(FAST, LIGHT)
    second = drive(other, CILQRPolicy(other), 8)
    other.close()
    assert len(first) == len(second) == 8
    np.testing.assert_array_equal(np.array(first), np.array(second))
    # a policy reused after reset() drives the same again
    policy = CILQRPolicy(env)
    drive(env, policy, 3, seed=5)
    policy.reset()
    np.testing.assert_array_equal(np.array(drive(env, policy, 8)), np.array(first))


def _boom(scene):
    raise RuntimeError("injected planning failure")


def test_exception_inside_planning_brakes_and_is_counted(env, monkeypatch):
    policy = CILQRPolicy(env)
    monkeypatch.setattr(policy.behaviour, "step", _boom)
    obs, _ = env.reset(seed=0)
    action = policy(obs)
    assert action.dtype == np.float32 and np.all(np.isfinite(action))
    assert env.action_space.contains(action)
    a, delta = policy.action_map.to_controls(action)
    assert a == pytest.approx(-policy.config.behaviour.fallback_deceleration, abs=1e-6)
    assert delta == pytest.approx(0.0, abs=1e-6)
    assert policy.last_mode == Mode.ERROR_BRAKE and policy.last_plan is None
    diag = policy.diagnostics
    assert diag.modes[Mode.ERROR_BRAKE] == 1 and diag.fallbacks == 1
    assert len(diag.errors) == 1 and "injected planning failure" in diag.errors[0]
    policy(obs)
    assert diag.modes[Mode.ERROR_BRAKE] == 2 and len(diag.errors) == 2


def test_unreadable_observation_brakes(env):
    policy = CILQRPolicy(env)
    obs, _ = env.reset(seed=0)
    bad = obs.copy()
    bad[0, 1] = np.nan  # the ego's x
    action = policy(bad)
    assert np.all(np.isfinite(action)) and env.action_space.contains(action)
    assert policy.last_mode == Mode.ERROR_BRAKE
    assert "ObservationError" in policy.diagnostics.errors[0]


def test_an_observation_of_the_wrong_shape_or_features_raises_outside_strict_mode(env):
    policy = CILQRPolicy(env)  # not strict
    obs, _ = env.reset(seed=0)
    with pytest.raises(ObservationError, match=r"shape \(\d+, 3\); expected \(vehicles, 7\)"):
        policy(obs[:, :3])
    assert policy.diagnostics.steps == 0 and not policy.diagnostics.modes  # not counted as a planning step
    # the agent's action, but highway-env's own default observation: normalised, relative, without cos_h / sin_h
    from cilqr_agent.agent.environment import AGENT_ACTION, REQUIRED_FEATURES

    plain = gym.make(FAST, config={"action": AGENT_ACTION, "policy_frequency": 5})
    with pytest.raises(ObservationError, match=r"lack \['cos_h', 'sin_h'\].*cilqr_agent.make_env"):
        CILQRPolicy(plain)(plain.reset(seed=0)[0])
    plain.close()
    scaled = gym.make(FAST, config={"action": AGENT_ACTION, "policy_frequency": 5,
                                    "observation": {"type": "Kinematics", "features": list(REQUIRED_FEATURES)}})
    with pytest.raises(ObservationError, match=r"normalize=True, absolute=False.*cilqr_agent.make_env"):
        CILQRPolicy(scaled)(scaled.reset(seed=0)[0])
    scaled.close()


def test_strict_config_raises(env, monkeypatch):
    policy = CILQRPolicy(env, {"behaviour": {"strict": True}})
    assert policy.config.behaviour.strict is True
    monkeypatch.setattr(policy.behaviour, "step", _boom)
    obs, _ = env.reset(seed=0)
    with pytest.raises(RuntimeError, match="injected planning failure"):
        policy(obs)


def test_config_timing_comes_from_the_env(env):
    policy = CILQRPolicy(env, {"dt": 0.1, "substeps": 7})  # overridden by the env's frequencies
    assert env.unwrapped.config["simulation_frequency"] == 5
    assert env.unwrapped.config["policy_frequency"] == 5
    assert policy.config.dt == pytest.approx(0.2)
    assert policy.config.substeps == 1
    assert policy.config.bounds.speed == (0.0, 40.0)  # the action's speed_range
    lo, hi = policy.config.bounds.steering
    assert -math.pi / 4 <= lo < hi <= math.pi / 4


@pytest.mark.parametrize("env_config, dt, substeps", [
    ({}, 0.2, 3),                                                   # sim 15 Hz, policy 5 Hz
    ({"policy_frequency": 15}, 1 / 15, 1),
    ({"simulation_frequency": 20, "policy_frequency": 10}, 0.1, 2),
])
def test_config_timing_on_highway_v0_without_stepping(env_config, dt, substeps):
    env = make_env("highway-v0", {"vehicles_count": 3, **env_config})
    policy = CILQRPolicy(env)
    assert policy.config.dt == pytest.approx(dt)
    assert policy.config.substeps == substeps
    env.close()


def test_policy_respects_narrow_env_ranges():
    env = make_env(FAST, {**LIGHT, "action": {"acceleration_range": [-2.0, 1.0], "steering_range": [-0.2, 0.2],
                                              "speed_range": [0.0, 30.0]}})
    policy = CILQRPolicy(env)
    b = policy.config.bounds
    assert b.acceleration[0] >= -2.0 and b.acceleration[1] <= 1.0
    assert b.steering[0] >= -0.2 and b.steering[1] <= 0.2
    assert b.speed == (0.0, 30.0)
    obs, _ = env.reset(seed=0)
    action = policy(obs)
    assert env.action_space.contains(action) and policy.last_mode != Mode.ERROR_BRAKE
    env.close()


# --- run_episode ------------------------------------------------------------------------------


@pytest.mark.sim
def test_run_episode_summary_and_plot(tmp_path):
    path = tmp_path / "p.png"
    result = run_episode(FAST, seed=0, env_config={"vehicles_count": 5, "duration": 4}, plot=path)
    s = result.summary
    keys = {"crashed", "steps", "duration_s", "distance_m", "mean_speed", "off_road_steps", "lane_changes",
            "planning_ms_p50", "planning_ms_p95", "solve_ms_p50", "solve_ms_p95", "fallbacks", "modes",
            "errors", "wall_time_s", "env_id", "seed", "terminated", "truncated"}
    assert keys <= set(s)
    for key in ("duration_s", "distance_m", "mean_speed", "planning_ms_p50", "planning_ms_p95",
                "solve_ms_p50", "solve_ms_p95", "wall_time_s"):
        assert isinstance(s[key], float) and math.isfinite(s[key]), key
    assert s["crashed"] is False
    assert s["steps"] == 20  # 4 s at 5 Hz
    assert s["duration_s"] == pytest.approx(4.0)
    assert 50.0 < s["distance_m"] < 4.0 * 40.0
    assert 10.0 < s["mean_speed"] <= 40.0
    assert s["distance_m"] == pytest.approx(s["mean_speed"] * s["duration_s"], rel=0.15)
    assert 0.0 < s["planning_ms_p50"] <= s["planning_ms_p95"]
    assert isinstance(s["fallbacks"], int) and 0 <= s["fallbacks"] <= s["steps"]
    assert sum(s["modes"].values()) == s["steps"]
    assert s["errors"] == []
    assert s["env_id"] == FAST and s["seed"] == 0
    assert len(result.trace.action) == s["steps"] and len(result.trace.t) == s["steps"] + 1
    assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
