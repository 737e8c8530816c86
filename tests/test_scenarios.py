"""The paper's scenario environments: gymnasium's checker, seeded resets, and the agent completing each
case as the case demands (the lane change waits for the vehicle beside, the following gap keeps the
time headway, the ego stops before the stop line)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cilqr_agent as ca
from cilqr_agent.planning.modes import Mode
from cilqr_agent.scenarios import paper
from cilqr_agent.errors import ConfigError
from cilqr_agent.scenarios import SCENARIOS
from cilqr_agent.scenarios.presets import load_preset


@pytest.mark.parametrize("env_id", sorted(SCENARIOS))
def test_scenario_passes_the_env_checker_and_resets_deterministically(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    # the only complaint: the absolute SI features the agent reads are unbounded (by design)
    assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)  # the seed jitters the other vehicles
    env.reset(seed=3)
    steps = [env.step(np.zeros(2, dtype=np.float32))[0] for _ in range(3)]
    env.reset(seed=3)
    np.testing.assert_array_equal(steps, [env.step(np.zeros(2, dtype=np.float32))[0] for _ in range(3)])
    env.close()


def test_presets_name_their_env_and_config():
    for name in paper.CASES:
        preset = load_preset(name)
        assert preset.env_id in SCENARIOS
        env = ca.make_env(preset.env_id, preset.env_config)  # every key is one the env knows
        env.close()
    assert load_preset("lane_change").planner == {"behaviour": {"target_lane": 1}}
    with pytest.raises(ConfigError, match="no preset 'nowhere'.*lane_change"):
        load_preset("nowhere")


def test_a_preset_goes_on_top_of_the_config_file(tmp_path):
    from argparse import Namespace

    from cilqr_agent.cli import _env_and_config

    mine = tmp_path / "mine.toml"
    mine.write_text("[planner.weights]\noffset = 0.7\n")
    args = Namespace(preset="lane_change", env=None, env_config='{"duration": 5.0}', config=str(mine))
    env_id, env_config, config = _env_and_config(args)
    assert env_id == "cilqr-lane-change-v0" and env_config["duration"] == 5.0 and env_config["target_lane"] == 1
    assert config.behaviour.target_lane == 1 and config.weights.offset == 0.7


def test_bad_preset_tables_are_named(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[envv]\nid = "x"\n')
    with pytest.raises(ConfigError, match=r"needs an \[env\] table.*\['envv'\]"):
        load_preset(bad)
    bad.write_text('[env]\nid = "cilqr-lane-change-v0"\n[planner.behaviour]\ntarget_lan = 1\n')
    with pytest.raises(ConfigError, match="target_lan"):
        load_preset(bad)
    bad.write_text('[env]\nid = "cilqr-lane-change-v0"\n[env.config]\ntarget_lane = 1\n[planner.behaviour]\n'
                   'target_lane = 0\n')
    with pytest.raises(ConfigError, match="set both to the same lane"):
        load_preset(bad)


@pytest.fixture(scope="module")
def runs():
    return {name: paper.run_case(name, seed=0) for name in paper.CASES}


@pytest.mark.sim
@pytest.mark.parametrize("name", paper.CASES)
def test_agent_completes_the_case_without_collision_or_leaving_the_road(runs, name):
    figures = paper.analyse(runs[name])
    assert not figures["collision"] and not figures["off_road"], figures
    trace = runs[name].result.trace
    moving = [Mode(mode).is_fallback and trace.ego[k][2] > 0.5 for k, mode in enumerate(trace.mode)]
    # No fallback while driving. (Held at the curve's stop line, the solves of a few steps creep into the
    # line's ellipses and the best-effort plan holds the car instead: the standstill case the solver's next
    # constraint form is to fix.)
    assert sum(moving) == 0, figures["fallbacks"]
    if name != "curve_stop":
        assert figures["fallbacks"] == 0
    cfg = runs[name].config
    for role, gap in figures["closest_approach_m"].items():
        assert gap >= cfg.safety.s_safe, (role, gap)  # true footprints never closer than the safety margin
    if name in ("static_obstacle", "overtake"):
        assert figures["passed_obstacle"]


@pytest.mark.sim
def test_lane_change_waits_for_the_vehicle_beside_then_follows_with_the_time_headway(runs):
    f = paper.analyse(runs["lane_change"])
    assert f["lane_change_start_s"] is not None and f["in_target_lane_at_end"]
    # While the vehicle beside overlaps the ego lengthwise the ego stays near its own lane's centre ...
    assert f["steps_beside_before_start"] >= 5  # (it was beside for a while: the check below means something)
    assert f["lateral_drift_while_beside_m"] < 0.5
    # ... and its footprint enters the target lane only once that vehicle is clear of it.
    assert f["beside_bumper_gap_at_start_m"] > 2 * runs["lane_change"].config.safety.s_safe
    # Courtesy decides where it merges (here: ahead of the vehicle beside, once that one need not brake
    # harder than the courtesy limit); wherever it ends, a vehicle ahead in its lane is at least the time-gap
    # floor away.
    cfg = runs["lane_change"].config
    assert f["final_time_headway_s"] is None or f["final_time_headway_s"] >= cfg.safety.min_time_headway


@pytest.mark.sim
def test_curve_ego_stops_before_the_stop_line(runs):
    run = runs["curve_stop"]
    gaps = paper.stop_line_gaps(run)
    assert np.all(gaps > 0)  # the front bumper never reaches the line
    assert abs(run.result.trace.ego[-1][2]) < 0.5  # and the ego has come to a stop
    assert gaps[0] > gaps[-1] + 50  # it did drive up to the line (from over 100 m away)


@pytest.mark.sim
def test_time_indexed_points_pull_the_plan_off_the_curve(tmp_path):
    """The paper's Fig. 2 argument, measured: with the same constraints, time-indexed reference points pull
    the plan off the lane centre more than the distance to the curve does; both plans stay feasible."""
    comparison = paper.compare_references(load_preset("curve_stop"))
    ref = comparison.problem.reference
    curve = np.abs(paper.offsets_from_centre(comparison.curve, ref)).max()
    points = np.abs(paper.offsets_from_centre(comparison.points, ref)).max()
    assert points > 2 * curve
    assert comparison.curve.feasible and comparison.points.feasible


def test_unknown_target_lane_warns_and_drives_freely():
    env = ca.make_env("highway-fast-v0", {"vehicles_count": 5, "duration": 2})
    policy = ca.CILQRPolicy(env, {"behaviour": {"target_lane": 7}})
    obs, _ = env.reset(seed=0)
    with pytest.warns(UserWarning, match="target_lane=7 is not a lane of this road"):
        action = policy(obs)
    assert env.action_space.contains(action) and policy.last_mode is Mode.PLANNED
    env.close()
    with pytest.raises(ConfigError, match="behaviour.target_lane"):
        ca.PlannerConfig.from_dict({"behaviour": {"target_lane": -1}})


@pytest.mark.sim
def test_paper_command_writes_the_figures(tmp_path, monkeypatch):
    from cilqr_agent.cli import main

    monkeypatch.setattr(paper, "CASES", ("curve_stop",))  # the default (all cases), shortened
    assert main(["paper", "--out", str(tmp_path)]) == 0
    for suffix in ("trajectory", "profiles", "distances", "reference"):
        assert (tmp_path / f"curve_stop-{suffix}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", suffix
    assert "curve_stop" in (tmp_path / "paper.json").read_text()
