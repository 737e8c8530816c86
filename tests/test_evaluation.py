"""Evaluation over seeds: the drivers, identical results for 1 and 2 workers (and Ray), the CSV / JSON
schema, failure capture and replaying a saved snapshot."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

import cilqr_agent as ca
from cilqr_agent.planning.modes import Mode
from cilqr_agent.cli import main as cli_main
from cilqr_agent.evaluation.drivers import ConstantDriver, IDMDriver, make_driver
from cilqr_agent.errors import ConfigError, SnapshotError
from cilqr_agent.evaluation.report import ID_COLUMNS, SPREAD_METRICS, TIMING_COLUMNS, summarise_policy
from cilqr_agent.evaluation.runner import EpisodeRecord, parse_seeds
from cilqr_agent.evaluation.failures import COLLISION, FALLBACK, FailureCapture, write_events
from cilqr_agent.evaluation.replay import replay

FAST = "highway-fast-v0"
LIGHT = {"vehicles_count": 5, "duration": 2}  # [s]: 10 steps at 5 Hz


def _deterministic(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


# --- seeds and arguments ---------------------------------------------------------------------------


def test_parse_seeds():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("0,3,5-7") == [0, 3, 5, 6, 7]
    assert parse_seeds(4) == [4]
    assert parse_seeds([2, 1]) == [2, 1]
    for bad, fragment in (("0-x", "'0-x' is not a seed"), ("5-2", "runs backwards"), ("1,1", "repeat"), ("", "not a seed")):
        with pytest.raises(ConfigError, match=fragment):
            parse_seeds(bad)


def test_bad_evaluate_arguments_name_the_value():
    with pytest.raises(ConfigError, match="unknown policy 'mpc'.*cilqr, idm, constant"):
        ca.evaluate(FAST, [0], policies=["mpc"])
    with pytest.raises(ConfigError, match="workers=0"):
        ca.evaluate(FAST, [0], workers=0)
    with pytest.raises(ConfigError, match="backend='dask'"):
        ca.evaluate(FAST, [0], backend="dask")
    with pytest.raises(ConfigError, match=r"plot_seeds \[9\] are not among the evaluated seeds 0-1"):
        ca.evaluate(FAST, "0-1", plot_seeds=[9])
    with pytest.raises(ca.EnvError, match="not registered"):
        ca.evaluate("nowhere-v0", [0])


# --- drivers ---------------------------------------------------------------------------------------


@pytest.mark.sim
def test_idm_driver_takes_the_egos_place_and_ignores_the_action():
    from highway_env.vehicle.behavior import IDMVehicle

    env = ca.make_env(FAST, LIGHT)
    env.reset(seed=0)
    old = env.unwrapped.vehicle
    driver = make_driver("idm", env)
    assert isinstance(driver, IDMDriver)
    driver.start(env)
    ego = env.unwrapped.vehicle
    assert isinstance(ego, IDMVehicle) and ego in env.unwrapped.road.vehicles and old not in env.unwrapped.road.vehicles
    assert np.allclose(ego.position, old.position) and ego.speed == old.speed
    assert ego.target_speed == pytest.approx(30.0)  # the CILQR agent's desired speed: the lane's speed limit
    x0 = ego.position[0]
    env.step(np.array([-1.0, 1.0], dtype=np.float32))  # full braking and steering: ignored
    assert ego.position[0] - x0 > 0.2 * 20 and abs(ego.heading) < 0.2
    env.close()


@pytest.mark.sim
def test_idm_driver_drives_the_route_to_the_agents_destination():
    """At a junction env the IDM ego drives where the agent is sent (the left turn of intersection-v1 to o1), not
    a random way: its route ends at the destination, and it leaves the junction by that exit."""
    env = ca.make_env("intersection-v1", {"initial_vehicle_count": 0, "spawn_probability": 0.0})
    env.reset(seed=0)
    driver = make_driver("idm", env)
    driver.start(env)
    ego = env.unwrapped.vehicle
    assert ego.route[-1][1] == "o1"
    for _ in range(40):
        _, _, terminated, truncated, _ = env.step(driver.act(None))
        if terminated or truncated:
            break
    assert ego.lane_index[0] == "il1"  # the exit of the left turn
    env.close()


@pytest.mark.sim
def test_idm_driver_changes_lanes_by_mobil():
    """The reward patch for continuous actions must not undo the IDM ego's own lane choice."""
    result = ca.run_episode(FAST, 1, env_config={"vehicles_count": 30, "duration": 20}, policy="idm")
    assert result.summary["lane_changes"] >= 1 and not result.summary["crashed"]


@pytest.mark.sim
def test_constant_driver_sends_the_mapped_controls():
    env = ca.make_env(FAST, LIGHT)
    driver = make_driver("constant", env, constant_controls=(1.0, 0.0))
    assert isinstance(driver, ConstantDriver)
    action = driver.act(None)
    assert env.action_space.contains(action)
    assert np.allclose(driver.applied_controls(env, action), [1.0, 0.0], atol=1e-6)
    with pytest.raises(ConfigError, match="unknown policy"):
        make_driver("mpc", env)
    env.close()


# --- evaluate: workers, schema, outputs ------------------------------------------------------------


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """One light evaluation through the command line (1 worker), with its output folder."""
    out = tmp_path_factory.mktemp("eval")
    code = cli_main(["evaluate", "--env", FAST, "--seeds", "0-1", "--policy", "cilqr", "--policy", "constant",
                     "--env-config", json.dumps(LIGHT), "--out", str(out), "--no-progress"])
    assert code == 0
    return out


@pytest.mark.sim
def test_two_workers_give_the_same_results_as_one(evaluated):
    with open(evaluated / "episodes.csv") as fh:
        one = list(csv.DictReader(fh))
    two = ca.evaluate(FAST, "0-1", policies=["cilqr", "constant"], env_config=LIGHT, workers=2, progress=False)
    assert len(two.rows) == len(one) == 4
    text_rows = [{k: _cell(v) for k, v in row.items()} for row in two.rows]
    assert _deterministic(text_rows) == _deterministic(one)
    assert [(r["policy"], r["seed"]) for r in two.rows] == [("cilqr", 0), ("cilqr", 1), ("constant", 0), ("constant", 1)]


def _cell(value):
    from cilqr_agent.evaluation.report import _cell as cell

    return cell(value)


@pytest.mark.sim
def test_csv_and_summary_schema(evaluated):
    with open(evaluated / "episodes.csv") as fh:
        rows = list(csv.DictReader(fh))
    columns = set(rows[0])
    required = set(ID_COLUMNS) | {"collision", "at_fault_collision", "off_road", "survived_time_s", "distance_m",
                                  "mean_speed_mps", "lane_changes", "a_lon_max_abs_mps2", "a_lat_max_abs_mps2",
                                  "jerk_lon_max_abs_mps3", "jerk_lon_rms_mps3", "share_comfort_all", "min_ttc_s",
                                  "min_gap_m", "planning_ms_p50", "planning_ms_p95", "planning_ms_max",
                                  "iterations_mean", "fallbacks", "modes", "statuses", "wall_time_s"}
    assert required <= columns, required - columns
    cilqr = [r for r in rows if r["policy"] == "cilqr"]
    constant = [r for r in rows if r["policy"] == "constant"]
    assert all(r["package_version"] == ca.__version__ and r["env_id"] == FAST for r in rows)
    assert all(float(r["planning_ms_p50"]) > 0 and int(r["fallbacks"]) >= 0 for r in cilqr)
    assert all(r["planning_ms_p50"] == "" and r["fallbacks"] == "" for r in constant)  # no planner: empty
    # the simulator's own step, for every driver (the planning step is spent beside it)
    assert all(0 < float(r["env_step_ms_p50"]) <= float(r["env_step_ms_p95"]) for r in rows)
    assert all(float(r["mean_speed_mps"]) == 25.0 for r in constant)  # holds the initial 25 m/s
    assert sum(json.loads(r["modes"])[Mode.PLANNED] for r in cilqr) <= 20

    summary = json.loads((evaluated / "summary.json").read_text())
    meta = summary["meta"]
    assert meta["package_version"] == ca.__version__ and meta["env_id"] == FAST and meta["seeds"] == [0, 1]
    assert meta["policies"] == ["cilqr", "constant"] and meta["command"][:2] == ["cilqr-agent", "evaluate"]
    assert ca.PlannerConfig.from_dict(meta["planner_config"]) == ca.PlannerConfig()
    assert meta["env_config"]["vehicles_count"] == 5 and meta["env_config"]["action"]["type"] == "ContinuousAction"
    for name in ("cilqr", "constant"):
        s = summary["policies"][name]
        assert s["episodes"] == 2
        assert s["collision"]["count"] == 0 and s["collision"]["ci95"][0] == 0.0 and 0.5 < s["collision"]["ci95"][1] < 1
        assert {"mean", "std", "median", "min", "max"} <= set(s["mean_speed_mps"])
        assert {"off_road", "at_fault_collision", "distance_m", "share_comfort_all", "min_ttc_s", "timing"} <= set(s)
    assert summary["policies"]["cilqr"]["timing"]["planning_ms"]["p50"] > 0
    assert summary["policies"]["cilqr"]["planner"]["steps"] == 20
    assert "planner" not in summary["policies"]["constant"]
    assert summary["timing"]["workers"] == 1 and summary["timing"]["episodes"] == 4

    for name in ("cilqr", "constant"):
        env_ms = summary["policies"][name]["timing"]["env_step_ms"]
        assert 0 < env_ms["p50"] <= env_ms["p95"] <= env_ms["p100"]
    table = (evaluated / "table.md").read_text()
    assert table.startswith("| policy |") and "| cilqr | 2 |" in table and "| constant | 2 |" in table
    run_line = next(line for line in table.splitlines() if line.startswith("run: "))
    assert "env.step (the simulator) p50 / p95 [ms]: cilqr " in run_line and ", constant " in run_line
    for name in ("distributions.png", "timeseries-seed0.png", "trajectories-seed0.png"):
        assert (evaluated / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


@pytest.mark.sim
def test_ray_backend_gives_the_same_results(evaluated, ray_address):
    """On a running Ray instance reached by its address (tests/conftest.py)."""
    with open(evaluated / "episodes.csv") as fh:
        one = list(csv.DictReader(fh))
    on_ray = ca.evaluate(FAST, "0-1", policies=["cilqr", "constant"], env_config=LIGHT, backend="ray",
                         ray_address=ray_address, progress=False)
    assert _deterministic([{k: _cell(v) for k, v in row.items()} for row in on_ray.rows]) == _deterministic(one)
    assert on_ray.summary["timing"]["backend"] == "ray"


def test_jsonable_gives_plain_json_types():
    from cilqr_agent.evaluation.report import jsonable

    value = {1: (np.float64(2.5), np.int64(3), np.array([1.0, np.inf])), "nan": float("nan"), "ok": [True, None, "a"]}
    assert jsonable(value) == {"1": [2.5, 3, [1.0, None]], "nan": None, "ok": [True, None, "a"]}
    assert type(jsonable(np.int64(3))) is int and type(jsonable(np.float32(0.5))) is float
    json.dumps(jsonable(value), allow_nan=False)


def test_machine_facts_name_the_machine_and_the_versions():
    from cilqr_agent.evaluation.machine import machine_facts

    facts = machine_facts(("numpy", "no-such-distribution"))
    assert {"platform", "node", "cpu_count", "python", "load_average", "source_revision"} <= set(facts)
    assert facts["numpy"] == np.__version__ and facts["no-such-distribution"] is None
    assert facts["cilqr_agent"] == ca.__version__
    json.dumps(facts, allow_nan=False)


def test_summarise_policy_rates_and_spread():
    def record(seed, collision, speed):
        row = {"collision": collision, "at_fault_collision": collision, "off_road": False, "mean_speed_mps": speed,
               "distance_m": 40 * speed, "survived_time_s": 40.0, "lane_changes": 1, "share_comfort_all": 0.9,
               "a_lon_max_abs_mps2": 1.0, "a_lon_rms_mps2": 0.5, "a_lat_max_abs_mps2": 2.0, "a_lat_rms_mps2": 0.5,
               "jerk_lon_max_abs_mps3": 3.0, "jerk_lon_rms_mps3": 1.0, "yaw_rate_max_abs_radps": 0.1,
               "min_ttc_s": None, "min_gap_m": 10.0, "fallbacks": None, "wall_time_s": 1.0, "steps": 200,
               "nuplan_comfortable": seed != 3, "lane_changes_per_km": 1.25, "min_headway_s": 1.2,
               "share_headway_below_1s": 0.01 * seed, "emergencies": None, "stalled": seed == 2,
               "success": None if seed == 0 else seed != 1,
               **{key: 1.0 for key in SPREAD_METRICS if key.startswith("nuplan_")}}
        return EpisodeRecord("idm", seed, row, {}, [], [])

    s = summarise_policy([record(0, True, 20.0), record(1, False, 22.0), record(2, False, 24.0), record(3, False, 26.0)])
    assert s["episodes"] == 4 and s["collision"]["count"] == 1 and s["collision"]["rate"] == 0.25
    lo, hi = s["collision"]["ci95"]
    assert lo == pytest.approx(0.0456, abs=1e-3) and hi == pytest.approx(0.6994, abs=1e-3)  # Wilson, n = 4
    assert s["mean_speed_mps"]["mean"] == 23.0 and s["mean_speed_mps"]["std"] == pytest.approx(np.std([20, 22, 24, 26], ddof=1))
    assert s["min_ttc_s"]["n"] == 0 and s["min_ttc_s"]["mean"] is None
    assert "planner" not in s and s["timing"]["planning_ms"]["p50"] is None
    assert s["nuplan_comfortable"]["count"] == 3 and s["lane_changes_per_km"]["mean"] == 1.25
    assert s["headway_below_1s_share_of_steps"] == pytest.approx((0 + 1 + 2 + 3) * 0.01 * 200 / 800)
    assert s["emergency_steps"] == 0
    assert s["stalled"]["count"] == 1
    assert (s["success"]["count"], s["success"]["n"]) == (2, 3)  # over the episodes where the env defines one


# --- failure capture and replay --------------------------------------------------------------------


class _FakePolicy:
    """Just what FailureCapture reads: what the last step kept, and snapshots made from that."""

    def __init__(self):
        self.last_mode = Mode.PLANNED
        self.step = -1
        self.last_plan = "a plan"

    @property
    def last_scene(self):
        return self.step  # stands for the scene of that step

    def snapshot_of(self, scene, plan, mode, **meta):
        return {"step_seen": scene, "meta": meta}


def test_failure_capture_keeps_the_steps_before_each_event():
    policy, capture = _FakePolicy(), FailureCapture(steps_before=2, max_events=2, seed=7)
    modes = [Mode.PLANNED] * 4 + [Mode.FALLBACK_SHIFTED, Mode.FALLBACK_BRAKE, Mode.PLANNED, Mode.FALLBACK_BRAKE,
                                  Mode.PLANNED, Mode.PLANNED]
    for k, mode in enumerate(modes):
        policy.step, policy.last_mode = k, mode
        capture.after_step(k, 0.2 * (k + 1), policy, crashed=k >= 8)
    # a fallback run counts once (steps 4-5), then step 7, then the collision at step 8 (over max_events)
    assert capture.event_count == 3
    assert [(e["kind"], e["step"]) for e in capture.events] == [(FALLBACK, 4), (FALLBACK, 7)]
    assert sorted(capture.events[0]["snapshots"]) == [2, 3, 4]
    assert [s["step_seen"] for s in capture.events[0]["snapshots"].values()] == [2, 3, 4]
    assert capture.events[0]["snapshots"][4]["meta"]["seed"] == 7

    collision = FailureCapture(steps_before=1)
    for k in range(3):
        policy.step, policy.last_mode = k, Mode.PLANNED
        collision.after_step(k, 0.2, policy, crashed=k == 2)
    assert [(e["kind"], e["step"], sorted(e["snapshots"])) for e in collision.events] == [(COLLISION, 2, [1, 2])]
    with pytest.raises(ValueError, match="steps_before=-1"):
        FailureCapture(steps_before=-1)


@pytest.mark.sim
def test_replaying_a_saved_snapshot_reproduces_its_plan(tmp_path):
    env = ca.make_env(FAST, {"vehicles_count": 10, "duration": 3})
    policy = ca.CILQRPolicy(env)
    obs, _ = env.reset(seed=1)
    snapshots = []
    for k in range(6):  # a few steps, so that the solves are warm-started
        action = policy(obs)
        snapshots.append((policy.last_snapshot(step=k), policy.last_plan))
        obs, *_ = env.step(action)
    env.close()
    events = [{"kind": FALLBACK, "step": 5, "time": 1.2, "mode": Mode.PLANNED,
               "snapshots": {k: snap for k, (snap, _) in enumerate(snapshots)}}]
    files = write_events(events, tmp_path)
    assert len(files) == 6
    recorded_plan = snapshots[-1][1]
    result = replay(files[-1])
    assert result.reproduces
    assert result.snapshot["warm_starts"] and result.snapshot["candidate_lanes"]
    replayed = {c.lane: c.result for c in result.plan.candidates}
    for c in recorded_plan.candidates:
        np.testing.assert_array_equal(replayed[c.lane].controls, c.result.controls)
        assert replayed[c.lane].cost == c.result.cost
    # without its warm starts the same scene is solved from cold: a different solve
    cold = dict(result.snapshot)
    cold.pop("warm_starts")
    assert not replay(cold).reproduces

    png = tmp_path / "replay.png"
    assert cli_main(["replay", str(files[-1]), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.sim
def test_a_kept_commanded_lane_replays_too():
    """Once a lane-change command holds its lane, the planner solves that lane alone: the snapshot says so."""
    env = ca.make_env("cilqr-lane-change-v0")
    policy = ca.CILQRPolicy(env, {"behaviour": {"target_lane": 1}})
    obs, _ = env.reset(seed=0)
    for _ in range(80):  # the courteous lane change is over by 16 s
        obs, *_ = env.step(policy(obs))
    policy(obs)
    env.close()
    snap = json.loads(json.dumps(policy.last_snapshot()))
    assert [lane["id"] for lane in snap["lanes"]] == [1]
    assert replay(snap).reproduces


def test_snapshot_warm_starts_are_validated():
    base = {"ego": {"x": 0.0, "y": 0.0, "heading": 0.0, "speed": 20.0},
            "lanes": [{"id": 0, "center": [[-50, 0], [500, 0]], "width": 4.0}], "ego_lane": 0, "desired_speed": 25.0}
    good = ca.parse_snapshot({**base, "warm_starts": [{"lane": 0, "controls": [[0.0, 0.0]] * 30, "q1": 100.0}],
                              "candidate_lanes": [0]})
    assert good.warm_starts[0].controls.shape == (30, 2) and good.warm_starts[0].q2 is None
    assert ca.parse_snapshot(ca.to_snapshot(good)).warm_starts[0].q1 == 100.0
    for bad, fragment in (
            ({"warm_starts": [{"lane": 3, "controls": [[0.0, 0.0]]}]}, "lane=3 is not a lane id"),
            ({"warm_starts": [{"lane": 0, "controls": [0.0, 0.0]}]}, "expected \\(horizon, 2\\)"),
            ({"warm_starts": [{"lane": 0, "controls": [[0.0, 0.0]], "q1": -1.0}]}, "must be positive"),
            ({"warm_starts": [{"lane": 0}]}, "needs 'lane' and 'controls'"),
            ({"candidate_lanes": [0, 4]}, "candidate_lanes \\[4\\] are not lane ids"),
            ({"candidate_lanes": []}, "non-empty list")):
        with pytest.raises(SnapshotError, match=fragment):
            ca.parse_snapshot({**base, **bad})


def test_planner_metrics_are_none_for_a_driver_that_does_not_plan():
    from cilqr_agent.evaluation.episode import Trace
    from cilqr_agent.evaluation.metrics import episode_metrics

    trace = Trace(t=[0.0, 0.2], ego=[np.array([0.0, 0.0, 20.0, 0.0]), np.array([4.0, 0.0, 20.0, 0.0])],
                  others=[np.zeros((0, 3))] * 2, on_road=[True, True], lane=[("a", "b", 0)] * 2)
    m = episode_metrics(trace, dt=0.2)
    assert m["fallbacks"] is None and m["planning_ms_p50"] is None and m["iterations_mean"] is None
    assert m["modes"] == {} and m["distance_m"] == 4.0 and not math.isnan(m["mean_speed_mps"])


@pytest.mark.sim
@pytest.mark.parametrize("env_id, defined", [("exit-v0", True), ("intersection-v1", True), ("highway-fast-v0", False)])
def test_the_envs_own_success_is_read_where_it_defines_one(env_id, defined):
    from cilqr_agent.evaluation.episode import env_success

    env = ca.make_env(env_id)
    env.reset(seed=0)
    success = env_success(env.unwrapped)
    assert (success is not None) == defined
    if defined:
        assert success is False  # at the start nobody has taken the exit or arrived
    env.close()
