"""The RL wrappers on short highway-fast episodes: PlannerActions (spaces, the user's observation kept, meta
actions as commands, a lane change deferred for a gap, time limits, rewards, bad input), SafetyShield (an
unsafe proposal replaced, the planner's own action kept, non-finite proposals), the env checkers, and the plan
drawing through highway-env's shared viewer hook."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cilqr_agent as ca
from cilqr_agent.errors import ConfigError, EnvError
from cilqr_agent.wrappers import META_ACTIONS, PlannerActions, SafetyShield

FAST = "highway-fast-v0"
LIGHT = {"vehicles_count": 5, "duration": 4}
pytestmark = pytest.mark.sim


def highway(config=None, **kwargs):
    import highway_env  # noqa: F401  (registers the ids)

    return gym.make(FAST, config={**LIGHT, **(config or {})}, **kwargs)


def _lane_of(base):
    return int(base.vehicle.lane_index[2])


def _place_beside(base, side: int) -> None:
    """Fill the lane ``side`` across (-1 left, +1 right) beside the ego with a platoon at its speed (bumper
    gaps of 7 m, one car right beside it) and move the others far away: a lane change that way has no gap."""
    ego = base.vehicle
    _from, _to, lane_id = ego.lane_index
    index = (_from, _to, lane_id + side)
    lane = base.road.network.get_lane(index)
    s, _ = lane.local_coordinates(ego.position)
    others = [v for v in base.road.vehicles if v is not ego]
    assert len(others) >= 4
    for i, other in enumerate(others):
        if i < 4:
            at = s + 12.0 * (i - 2)
            other.position = lane.position(at, 0.0)
            other.heading = lane.heading_at(at)
            other.speed = other.target_speed = ego.speed
            other.lane_index = other.target_lane_index = index
        else:
            other.position = np.array([ego.position[0] + 300.0 + 30.0 * i, other.position[1]])


# --- PlannerActions -------------------------------------------------------------------------


def test_planner_actions_discrete_keeps_the_users_observation_and_reports_what_it_did():
    env = PlannerActions(highway())
    assert env.action_space == gym.spaces.Discrete(5)
    assert env.observation_space == highway().observation_space  # the env's own (normalised Kinematics)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["planner"]["target_lane"] == _lane_of(env.unwrapped)
    assert env.repeat == 5  # highway-fast's 1 Hz policy, the planner at 5 Hz inside it
    for action in (3, 1, 4):
        obs, reward, terminated, truncated, info = env.step(action)
        assert env.observation_space.contains(obs)
        assert np.isfinite(reward)
        planner = info["planner"]
        assert planner["asked"] == META_ACTIONS[action]
        assert set(planner) >= {"target_lane", "desired_speed", "done", "mode", "modes", "lane_change", "deferred"}
        assert sum(planner["modes"].values()) == 5
        assert "error_brake" not in planner["modes"]
        assert not info["crashed"]
    assert info["planner"]["desired_speed"] == 25.0  # 25 -> FASTER 30 -> IDLE -> SLOWER 25
    env.close()


def test_planner_actions_reads_its_own_observer_whatever_the_user_observes():
    env = PlannerActions(highway({"observation": {"type": "OccupancyGrid"}}))
    obs, _ = env.reset(seed=1)
    assert obs.shape == env.env.observation_space.shape and obs.ndim == 3
    obs, _, _, _, info = env.step(1)
    assert env.observation_space.contains(obs)
    assert info["planner"]["mode"] in ("planned", "emergency")
    env.close()


def test_lane_change_into_an_occupied_lane_is_deferred():
    env = PlannerActions(highway({"policy_frequency": 5}))  # one planner step per wrapper step
    assert env.repeat == 1
    env.reset(seed=2)
    base = env.unwrapped
    lane = _lane_of(base)
    side, action = (-1, 0) if lane > 0 else (1, 2)
    _place_beside(base, side)
    _, _, _, _, info = env.step(action)
    planner = info["planner"]
    assert planner["target_lane"] == lane + side
    assert planner["deferred"] and planner["done"].startswith("lane change deferred"), planner["done"]
    assert _lane_of(base) == lane and not base.vehicle.crashed
    env.close()


def test_lane_change_at_the_road_edge_is_clipped_and_said():
    env = PlannerActions(highway())
    env.reset(seed=0)
    count = len(env.unwrapped.road.network.graph[env.unwrapped.vehicle.lane_index[0]][env.unwrapped.vehicle.lane_index[1]])
    env.target_lane = count - 1
    _, _, _, _, info = env.step(2)  # LANE_RIGHT from the rightmost lane
    assert info["planner"]["target_lane"] == count - 1
    assert "no lane to the right" in info["planner"]["done"]
    env.close()


def test_planner_actions_continuous_takes_a_lane_offset_and_a_speed_set_point():
    env = PlannerActions(highway(), actions="continuous", speed_range=(0.0, 30.0))
    assert isinstance(env.action_space, gym.spaces.Box)
    np.testing.assert_allclose(env.action_space.low, [-1.0, 0.0])
    np.testing.assert_allclose(env.action_space.high, [1.0, 30.0])
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0, 22.0], dtype=np.float32))
    assert info["planner"]["desired_speed"] == pytest.approx(22.0)
    assert info["planner"]["asked"] == {"lane_offset": 0.0, "desired_speed": 22.0}
    _, _, _, _, info = env.step(np.array([np.nan, 5.0]))
    assert "non-finite action ignored" in info["planner"]["done"]
    assert info["planner"]["desired_speed"] == pytest.approx(22.0)
    env.close()


def test_a_time_limit_counts_the_wrappers_policy_steps_and_the_spec_makes_the_same_env():
    env = PlannerActions(highway({"duration": 100}, max_episode_steps=2))
    assert env.spec.max_episode_steps == 2  # the user's count, not the scaled one inside
    again = gym.make(env.spec)  # gymnasium's way of making the env once more (its checker does)
    for wrapped in (env, again):
        wrapped.reset(seed=0)
        _, _, _, truncated, _ = wrapped.step(1)
        assert not truncated
        _, _, _, truncated, _ = wrapped.step(1)
        assert truncated
        wrapped.close()


def test_a_crash_inside_a_policy_step_is_rewarded_as_the_env_rewards_it():
    """The reward is the mean over the planner's steps, but a terminal step's counts whole: a crash costs the
    same at whichever of them it happens."""
    env = PlannerActions(highway())
    env.reset(seed=0)
    rewards = iter([0.9, 0.8, 0.05])
    inner_step = env.env.step

    def step(action):
        obs, _, _, truncated, info = inner_step(action)
        reward = next(rewards)
        return obs, reward, reward < 0.1, truncated, info  # the third planner step "crashes"

    env.env.step = step
    _, reward, terminated, _, _ = env.step(1)
    assert terminated and reward == pytest.approx(0.05)
    env.close()


def test_planner_actions_refuse_to_step_before_reset_and_a_reset_that_changes_the_frequencies():
    env = PlannerActions(highway())
    with pytest.raises(EnvError, match=r"before reset\(\)"):
        env.step(1)
    with pytest.raises(ConfigError, match="policy_frequency"):
        env.reset(seed=0, options={"config": {"policy_frequency": 2}})
    env.reset(seed=0, options={"config": {"vehicles_count": 3}})  # other keys go through
    assert env.unwrapped.config["vehicles_count"] == 3
    env.close()


def test_rewards_that_read_the_discrete_action_still_work_under_the_planner():
    import highway_env  # noqa: F401

    env = PlannerActions(gym.make("merge-v0"))  # merge's reward tests action in [0, 2]
    env.reset(seed=0)
    for action in (1, 0):
        _, reward, _, _, info = env.step(action)
        assert np.isfinite(reward) and "rewards" in info
    env.close()


def test_an_env_of_make_env_is_not_patched_twice():
    from cilqr_agent.agent.environment import continuous_reward_class

    env = ca.make_env("merge-v0")
    patched = type(env.unwrapped)
    wrapped = PlannerActions(env)
    assert type(wrapped.unwrapped) is patched and continuous_reward_class(patched) is patched
    assert wrapped.repeat == 1  # make_env's 5 Hz already
    wrapped.close()


@pytest.mark.parametrize("kwargs, error, words", [
    ({"actions": "meta"}, ConfigError, ["actions='meta'", "'discrete'", "'continuous'"]),
    ({"target_speeds": [30, 20]}, ConfigError, ["target_speeds=[30, 20]", "ascending"]),
    ({"actions": "continuous", "speed_range": (10, 5)}, ConfigError, ["speed_range=(10, 5)", "low < high"]),
    ({"config": {"horizonn": 30}}, ConfigError, ["'horizonn'", "allowed"]),
])
def test_bad_wrapper_arguments_are_named_with_what_is_allowed(kwargs, error, words):
    with pytest.raises(error) as info:
        PlannerActions(highway(), **kwargs)
    for word in words:
        assert word in str(info.value)


def test_a_bad_meta_action_and_an_env_that_is_not_highway_envs_are_named():
    env = PlannerActions(highway())
    env.reset(seed=0)
    with pytest.raises(EnvError, match=r"action 7 is not a meta action; allowed: 0 LANE_LEFT"):
        env.step(7)
    env.close()
    with pytest.raises(EnvError, match="not a highway-env environment"):
        PlannerActions(gym.make("CartPole-v1"))


# --- SafetyShield ---------------------------------------------------------------------------


@pytest.fixture
def shielded():
    env = SafetyShield(ca.make_env(FAST, LIGHT))
    yield env
    env.close()


def test_the_shield_replaces_a_swerve_into_the_car_alongside(shielded):
    shielded.reset(seed=2)
    base = shielded.unwrapped
    side = -1 if _lane_of(base) > 0 else 1
    _place_beside(base, side)
    proposal = np.array([0.0, 0.3 * side], dtype=np.float32)  # steering 0.24 rad towards it, within the bound
    _, _, _, _, info = shielded.step(proposal)
    shield = info["shield"]
    assert shield["intervened"] and shield["reason"].startswith("unsafe"), shield["reason"]
    assert shield["violations"]["obstacle"] > 0
    np.testing.assert_array_equal(shield["proposed"], proposal)
    sent = shield["sent"]
    assert sent.dtype == np.float32 and np.all(np.isfinite(sent)) and np.all(np.abs(sent) <= 1.0)
    assert side * sent[1] < side * proposal[1]  # steers less towards the car
    assert shielded.intervention_rate == 1.0
    assert not base.vehicle.crashed


@pytest.mark.parametrize("seed", [0, 1])
def test_the_shield_lets_the_planners_own_actions_through(shielded, seed):
    """Proposals from the CILQR agent pass, but at the steps at which that agent itself had no acceptable
    plan (its fallbacks), which the shield's own plans may improve on."""
    obs, _ = shielded.reset(seed=seed)
    proposer = ca.CILQRPolicy(shielded)
    for _ in range(10):
        obs, _, terminated, truncated, info = shielded.step(proposer(obs))
        proposer.applied(info["shield"]["sent"])
        if info["shield"]["intervened"]:
            assert proposer.last_mode.is_fallback, info["shield"]["reason"]
        if terminated or truncated:
            break
    assert not shielded.unwrapped.vehicle.crashed


def test_the_shield_keeps_random_actions_safe_and_answers_non_finite_ones(shielded):
    shielded.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(6):
        _, _, _, _, info = shielded.step(rng.uniform(-1, 1, 2))
        assert np.all(np.isfinite(info["shield"]["sent"]))
    assert shielded.interventions > 0  # random steering beyond the planner's bound is replaced
    _, _, _, _, info = shielded.step(np.array([np.nan, 0.0]))
    assert info["shield"]["intervened"] and "non-finite" in info["shield"]["reason"]
    assert np.all(np.isfinite(info["shield"]["sent"]))
    assert not shielded.unwrapped.vehicle.crashed
    assert 0.0 < shielded.intervention_rate <= 1.0


def test_the_shield_needs_continuous_actions():
    with pytest.raises(EnvError, match="SafetyShield needs the env's ContinuousAction"):
        SafetyShield(highway())  # DiscreteMetaAction
    with pytest.raises(EnvError, match="the env has DiscreteAction"):  # (a ContinuousAction subclass)
        SafetyShield(highway({"action": {"type": "DiscreteAction"}}))
    with pytest.raises(EnvError, match="dynamical"):
        SafetyShield(highway({"action": {"type": "ContinuousAction", "dynamical": True}}))
    with pytest.raises(ConfigError, match="tracking_weight"):
        SafetyShield(ca.make_env(FAST, LIGHT), tracking_weight=-1.0)


# --- the env checkers -----------------------------------------------------------------------


@pytest.mark.parametrize("make", [lambda: PlannerActions(highway()),
                                  lambda: PlannerActions(highway(), actions="continuous"),
                                  lambda: SafetyShield(ca.make_env(FAST, LIGHT))],
                         ids=["planner-discrete", "planner-continuous", "shield"])
def test_gymnasiums_env_checker_passes(make):
    from gymnasium.utils.env_checker import check_env

    env = make()
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("make", [lambda: PlannerActions(highway()),
                                  lambda: SafetyShield(ca.make_env(FAST, LIGHT))], ids=["planner", "shield"])
def test_stable_baselines3_env_checker_passes(make):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = make()
    sb3_checker.check_env(env, warn=True)
    env.close()


# --- the plan drawing -----------------------------------------------------------------------


@pytest.fixture
def offscreen(monkeypatch):
    # highway-env's viewer draws nothing under SDL's 'dummy' driver; 'offscreen' renders headless.
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")


@pytest.fixture(autouse=True)
def viewer_hook_restored():
    """highway-env's viewer hook is a class attribute: a failing drawing test must not leave it to the others."""
    from highway_env.envs.common.graphics import EnvViewer

    before = EnvViewer.agent_display
    yield
    EnvViewer.agent_display = before


def _frame(draw: bool, seed: int = 0):
    env = PlannerActions(highway(render_mode="rgb_array"), draw_plans=draw)
    env.reset(seed=seed)
    env.step(1)
    image = env.render()
    return env, image


def test_plans_are_drawn_on_rgb_frames_and_the_viewer_hook_is_restored(offscreen):
    from highway_env.envs.common.graphics import EnvViewer

    before = EnvViewer.agent_display
    plain, undrawn = _frame(draw=False)
    drawn_env, drawn = _frame(draw=True)
    assert EnvViewer.agent_display is not before  # installed while a drawing is open
    assert drawn.shape == undrawn.shape
    assert np.any(drawn != undrawn)  # the plan and the ellipses
    # The hook is shared by every viewer: the env without a drawing still renders its own frame.
    plain.reset(seed=0)
    plain.step(1)
    np.testing.assert_array_equal(plain.render(), undrawn)
    drawn_env.close()
    plain.close()
    assert EnvViewer.agent_display is before


def test_nothing_is_installed_when_nothing_renders():
    from highway_env.envs.common.graphics import EnvViewer

    before = EnvViewer.agent_display
    env = PlannerActions(highway())
    env.reset(seed=0)
    env.step(1)
    assert EnvViewer.agent_display is before and env._drawing is None
    env.close()


def test_a_window_shows_the_agent_panel_and_windows_opened_before_keep_working(offscreen):
    from highway_env.envs.common.graphics import EnvViewer

    before = EnvViewer.agent_display
    other = highway(render_mode="human")  # a window of another env, opened before any drawing
    other.reset(seed=0)
    env = PlannerActions(highway(render_mode="human"))
    env.reset(seed=0)
    env.step(1)
    viewer = env.unwrapped.viewer
    assert viewer.agent_surface is not None
    assert viewer.screen.get_size()[1] == 2 * env.unwrapped.config["screen_height"]  # the status panel below
    other.step(1)  # renders under the installed hook without highway-env's agent-surface assertion
    other.close()
    env.close()
    assert EnvViewer.agent_display is before
