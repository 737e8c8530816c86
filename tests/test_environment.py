"""make_env: the config checks, the settings the agent needs, the user's config on top, the reward
patch of merge / roundabout / two-way / u-turn under continuous actions, and env ids that are not
highway-env's own."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cilqr_agent
from cilqr_agent import EnvError, make_env
from cilqr_agent.agent.environment import REQUIRED_FEATURES

FAST = "highway-fast-v0"
LIGHT = {"vehicles_count": 5, "duration": 3}


# --- config checks (no env is built) -------------------------------------------------------------


@pytest.mark.parametrize("sim, pol", [(15, 4), (5, 10), (15, 2)])
def test_bad_frequency_pair_is_rejected_naming_both_values(sim, pol):
    with pytest.raises(EnvError) as err:
        make_env(FAST, {"simulation_frequency": sim, "policy_frequency": pol})
    message = str(err.value)
    assert f"simulation_frequency={sim}" in message
    assert f"policy_frequency={pol}" in message


@pytest.mark.parametrize("sim, pol", [(15, 5), (15, 15), (10, 5)])
def test_good_frequency_pair_is_accepted(sim, pol):
    env = make_env(FAST, {**LIGHT, "simulation_frequency": sim, "policy_frequency": pol})
    assert env.unwrapped.config["simulation_frequency"] == sim
    assert env.unwrapped.config["policy_frequency"] == pol
    env.close()


def test_unknown_top_level_key_is_rejected_naming_it():
    with pytest.raises(EnvError, match="vehicle_count"):
        make_env(FAST, {"vehicle_count": 5})  # sic: highway-env's key is vehicles_count


@pytest.mark.parametrize("obs_type", ["OccupancyGrid", "GrayscaleObservation", "TimeToCollision"])
def test_observation_type_other_than_kinematics_is_rejected(obs_type):
    with pytest.raises(EnvError, match="Kinematics"):
        make_env(FAST, {"observation": {"type": obs_type}})


def test_discrete_action_type_is_rejected():
    with pytest.raises(EnvError, match="ContinuousAction"):
        make_env(FAST, {"action": {"type": "DiscreteMetaAction"}})


@pytest.mark.parametrize("observation, word", [
    ({"features": ["presence", "x", "y", "vx", "vy"]}, "cos_h"),
    ({"normalize": True}, "normalize"),
    ({"absolute": False}, "absolute"),
])
def test_observation_settings_the_agent_cannot_read_are_rejected(observation, word):
    with pytest.raises(EnvError, match=word):
        make_env(FAST, {"observation": observation})


@pytest.mark.parametrize("config", [{"observation": None}, {"action": "ContinuousAction"}])
def test_non_dict_observation_or_action_table_is_rejected(config):
    with pytest.raises(EnvError, match="must be a dict"):
        make_env(FAST, config)


@pytest.mark.parametrize("config, key", [({"observation": {"see_behnd": False}}, "see_behnd"),
                                         ({"action": {"acceleration_rang": [-1, 1]}}, "acceleration_rang")])
def test_misspelt_key_inside_observation_or_action_is_rejected(config, key):
    with pytest.raises(EnvError, match=key):
        make_env(FAST, config)


def test_non_highway_env_id_is_rejected_clearly():
    with pytest.raises(EnvError, match="not a highway-env environment"):
        make_env("CartPole-v1")


def test_unregistered_id_is_rejected_clearly():
    with pytest.raises(EnvError, match="not registered"):
        make_env("NoSuchHighway-v0")


def test_a_module_qualified_id_imports_the_module_that_registers_it():
    """gymnasium's "module:env-id": how a worker process gets an env registered outside the package."""
    env = make_env("fault_env:cilqr-test-faulty-v0", {"vehicles_count": 3})
    assert type(env.unwrapped).__name__ == "FaultyHighway"
    env.close()
    with pytest.raises(EnvError, match="cannot import 'no_such_module'.*is it on the Python path"):
        make_env("no_such_module:Some-v0")


# --- the made env ----------------------------------------------------------------------------


def test_made_env_has_the_agents_action_and_observation():
    from highway_env.envs.common.action import ContinuousAction
    from highway_env.envs.common.observation import KinematicObservation

    env = make_env(FAST, LIGHT)
    base = env.unwrapped
    act = base.action_type
    assert isinstance(act, ContinuousAction)
    assert act.lateral and act.longitudinal
    assert env.action_space.shape == (2,)
    assert tuple(act.speed_range) == (0.0, 40.0)  # no reversing
    obs_type = base.observation_type
    assert isinstance(obs_type, KinematicObservation)
    assert obs_type.absolute is True
    assert obs_type.normalize is False
    assert obs_type.see_behind is True
    assert set(REQUIRED_FEATURES) <= set(obs_type.features)
    # policy frequency divides the simulation frequency
    sim, pol = base.config["simulation_frequency"], base.config["policy_frequency"]
    assert sim % pol == 0 and sim >= pol
    obs, _ = env.reset(seed=0)
    assert obs.shape == (obs_type.vehicles_count, len(obs_type.features))
    f = list(obs_type.features)
    ego = obs[0]
    assert ego[f.index("presence")] == 1.0
    assert ego[f.index("x")] == pytest.approx(base.vehicle.position[0])  # absolute, un-normalised SI
    assert ego[f.index("y")] == pytest.approx(base.vehicle.position[1])
    assert np.hypot(ego[f.index("vx")], ego[f.index("vy")]) == pytest.approx(base.vehicle.speed)
    env.close()


def test_user_config_is_merged_on_top():
    user = {"vehicles_count": 4, "duration": 2, "lanes_count": 2,
            "observation": {"vehicles_count": 7}, "action": {"steering_range": [-0.5, 0.5]}}
    before = {k: (dict(v) if isinstance(v, dict) else v) for k, v in user.items()}
    env = make_env(FAST, user)
    base = env.unwrapped
    assert base.config["vehicles_count"] == 4
    assert base.config["lanes_count"] == 2
    assert base.observation_type.vehicles_count == 7
    # the agent's other observation / action settings survive the merge
    assert base.observation_type.absolute is True and base.observation_type.normalize is False
    assert base.observation_type.see_behind is True
    assert tuple(base.action_type.steering_range) == (-0.5, 0.5)
    assert tuple(base.action_type.acceleration_range) == (-5.0, 5.0)
    assert base.action_type.lateral and base.action_type.longitudinal
    obs, _ = env.reset(seed=0)
    assert obs.shape[0] == 7
    assert len(base.road.network.lanes_list()) == 2
    assert user == before  # the caller's dict is not modified
    env.close()


# --- envs whose reward code assumes discrete actions --------------------------------------------


@pytest.mark.sim
def test_merge_resets_and_steps_with_continuous_actions():
    env = make_env("merge-v0")
    obs, _ = env.reset(seed=0)
    assert np.all(np.isfinite(obs))
    for action in ([0.3, 0.0], [0.0, 0.05], [-0.2, -0.05]):
        obs, reward, terminated, truncated, info = env.step(np.array(action, dtype=np.float32))
        assert np.isfinite(reward)
        assert np.all(np.isfinite(obs))
    env.close()


@pytest.mark.sim
@pytest.mark.parametrize("env_id", ["roundabout-v0", "two-way-v0", "u-turn-v0"])
def test_discrete_reward_envs_reset_and_step(env_id):
    env = make_env(env_id)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.array([0.1, 0.0], dtype=np.float32))
    assert np.isfinite(reward)
    assert np.all(np.isfinite(obs))
    env.close()


# --- env ids registered by others ------------------------------------------------------------


TEST_ID = "TestCilqrHighway-v0"


@pytest.mark.sim
def test_env_registered_by_the_user_works():
    if TEST_ID not in gym.registry:
        gym.register(id=TEST_ID, entry_point="highway_env.envs.highway_env:HighwayEnvFast")
    env = make_env(TEST_ID, {"vehicles_count": 3, "observation": {"vehicles_count": 6}})
    from highway_env.envs.common.action import ContinuousAction

    assert isinstance(env.unwrapped.action_type, ContinuousAction)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6, len(env.unwrapped.observation_type.features))
    obs, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert np.isfinite(reward)
    env.close()


def test_env_class_registered_as_callable_entry_point_works():
    from highway_env.envs.highway_env import HighwayEnvFast

    class MyHighway(HighwayEnvFast):
        pass

    env_id = "TestCilqrHighwayClass-v0"
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=MyHighway)
    env = make_env(env_id, LIGHT)
    assert isinstance(env.unwrapped, MyHighway)
    assert env.unwrapped.observation_type.see_behind is True
    env.close()


def test_env_error_is_a_cilqr_error():
    with pytest.raises(cilqr_agent.CilqrError):
        make_env("CartPole-v1")


# --- every road env runs (the smoke test of scripts/roads_smoke.py, light) ------------------------


def _drive_a_little(env_id, config=None, steps=5):
    env = make_env(env_id, config)
    policy = cilqr_agent.CILQRPolicy(env)
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        action = policy(obs)
        assert env.action_space.contains(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        assert np.isfinite(reward) and np.all(np.isfinite(obs))
        if terminated or truncated:
            break
    return env, policy


@pytest.mark.sim
@pytest.mark.parametrize("env_id", ["exit-v0", "intersection-v1", "roundabout-v0", "u-turn-v0",
                                    "racetrack-oval-v0", "racetrack-large-v1", "merge-generic-v0"])
def test_road_env_runs_the_policy(env_id):
    env, policy = _drive_a_little(env_id, steps=5)
    assert policy.diagnostics.steps >= 1
    env.close()


@pytest.mark.sim
def test_lane_keeping_takes_render_mode_and_steps_with_the_kinematic_ego():
    env = make_env("lane-keeping-v0", render_mode="rgb_array")
    assert env.unwrapped.render_mode == "rgb_array"
    env.close()
    env, policy = _drive_a_little("lane-keeping-v0", steps=5)
    assert len(env.unwrapped.trajectory) >= 5  # its store_data ran on every step
    # Its registered 200 steps at its own 10 Hz: 20 s, before its 500 m road ends (not 40 s of the default).
    assert env.unwrapped.config["duration"] == 20.0
    assert env.spec.max_episode_steps == 20 * env.unwrapped.config["policy_frequency"]
    env.close()


@pytest.mark.sim
def test_lane_keeping_observes_after_it_simulates():
    # LaneKeepingEnv.step observes before it simulates: each observation was a step old.
    env = make_env("lane-keeping-v0")
    env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.5, 0.1], dtype=np.float32))
        np.testing.assert_array_equal(obs, env.unwrapped.observation_type.observe())
    env.close()


@pytest.mark.sim
def test_two_way_lasts_the_default_duration_not_highway_envs_15_steps():
    from cilqr_agent.agent.environment import DEFAULT_EPISODE_DURATION_S

    env, _ = _drive_a_little("two-way-v0", steps=16)  # 3.2 s: past the registered 15 steps
    assert env.unwrapped.config["duration"] == DEFAULT_EPISODE_DURATION_S
    assert env.spec.max_episode_steps == round(DEFAULT_EPISODE_DURATION_S * env.unwrapped.config["policy_frequency"])
    env.close()
    env = make_env("two-way-v0", {"duration": 2})
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        *_, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated
        steps += 1
    assert steps == 2 * env.unwrapped.config["policy_frequency"]
    env.close()


def test_bad_duration_is_rejected():
    with pytest.raises(EnvError, match="duration"):
        make_env(FAST, {"duration": -1})


@pytest.mark.parametrize("env_id", ["parking-v0", "parking-parked-v0", "parking-ActionRepeat-v0"])
def test_parking_is_rejected_saying_why(env_id):
    with pytest.raises(EnvError) as err:
        make_env(env_id)
    message = str(err.value)
    assert env_id in message
    assert "goal-conditioned parking" in message and "no lanes to follow" in message
    assert "highway-v0" in message  # what to use instead


@pytest.mark.sim
def test_intersection_leaves_highway_envs_idm_class_alone():
    """highway-env's IntersectionEnv sets DISTANCE_WANTED / COMFORT_ACC_* on its other_vehicles_type class:
    with IDMVehicle itself, every env made later in the process drove with intersection drivers."""
    from highway_env.vehicle.behavior import IDMVehicle

    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    env = make_env("intersection-v0")
    env.reset(seed=0)
    others = [v for v in env.unwrapped.road.vehicles if v is not env.unwrapped.vehicle]
    assert others and all(isinstance(v, IDMVehicle) and v.DISTANCE_WANTED == 7 for v in others)
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == before
    env.close()
    with pytest.raises(EnvError, match="other_vehicles_type"):
        make_env("intersection-v0", {"other_vehicles_type": "no.such.Vehicle"})


def test_intersection_traffic_arrives_at_its_own_rate_whatever_the_policy_frequency():
    """The intersections try a new vehicle with spawn_probability at every policy step of their 1 Hz: at the
    agent's 5 Hz the chance per step is a fifth of it, a user's value too; an impossible value is an error."""
    from cilqr_agent.agent.environment import spawn_probability_per_step

    assert make_env("intersection-v1").unwrapped.config["spawn_probability"] == pytest.approx(0.6 / 5)
    assert make_env("intersection-v0", {"spawn_probability": 0.5}).unwrapped.config["spawn_probability"] == \
        pytest.approx(0.1)
    assert make_env("intersection-v0", {"policy_frequency": 1}).unwrapped.config["spawn_probability"] == 0.6
    assert spawn_probability_per_step(0.9, 5, 2) == 1.0  # a chance, capped
    with pytest.raises(EnvError, match=r"spawn_probability=1\.5"):
        make_env("intersection-v0", {"spawn_probability": 1.5})
    with pytest.raises(EnvError, match="spawn_probability='often'"):
        make_env("intersection-v0", {"spawn_probability": "often"})
