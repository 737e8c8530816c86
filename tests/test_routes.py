"""Routes through junctions (agent/route.py and the road and planning code that follows them): the destination each
junction env gives, the lane changes a route needs, successors along it, locating the ego in a junction, followers
that brake for the ego, the speed that aligns a merge with a gap, and pulling away from standstill on a bend."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cilqr_agent as ca
from cilqr_agent.agent.road import follow_lanes, follow_lanes_branching, lane_geometry, next_lane_index
from cilqr_agent.agent.route import Navigator, Route, destination, lane_changes_needed, plan_route, route_successor
from cilqr_agent.config import PlannerConfig
from cilqr_agent.core.reference import frenet_on_polyline
from cilqr_agent.planning.behaviour import DrivingBehaviour, route_lane
from cilqr_agent.planning.modes import Mode
from cilqr_agent.planning.planner import Planner, followers_behind, lane_anchors
from cilqr_agent.planning.scene import EgoState, Lane, ObstacleState, Scene
from cilqr_agent.planning.snapshot import SnapshotError, parse_snapshot, to_snapshot
from cilqr_agent.planning.traffic import GAP_ALIGN_TIME, GAP_SPEED_MARGIN, gap_speed


def _base(env_id, seed=0, config=None):
    env = ca.make_env(env_id, config)
    env.reset(seed=seed)
    return env.unwrapped


def test_junction_envs_give_their_destinations():
    assert destination(_base("exit-v0")) == "exit"
    assert destination(_base("roundabout-v0")) == "nxs"
    assert destination(_base("u-turn-v0")) == "d"
    assert destination(_base("intersection-v1")) == "o1"  # the env's own default
    # No destination kept by the env: straight across from the ego's entry.
    assert destination(_base("intersection-v1", config={"destination": None})) == "o2"
    assert destination(_base("highway-fast-v0")) is None


def test_exit_route_needs_every_lane_change_to_the_exit_lane_made_early():
    base = _base("exit-v0")
    net = base.road.network
    route = plan_route(net, ("0", "1", 0), "exit")
    assert route == Route(("0", "1", "2", "exit"))
    # On the first road lane i is 6 - i changes from the exit; the first of them now, to the right (higher ids),
    # but for lane 5, whose last change must wait for the exit lane of the next road.
    assert [lane_changes_needed(net, route, ("0", "1", i)) for i in range(6)] == \
        [(6, 1), (5, 1), (4, 1), (3, 1), (2, 1), (1, 0)]
    assert lane_changes_needed(net, route, ("1", "2", 5)) == (1, 1)
    assert lane_changes_needed(net, route, ("1", "2", 6)) == (0, 0)
    assert lane_changes_needed(net, None, ("0", "1", 0)) == (0, 0)
    assert lane_changes_needed(net, route, ("2", "3", 0)) == (0, 0)  # off the route: none


def test_roundabout_route_enters_on_the_outer_ring_lane_and_leaves_only_from_it():
    net = _base("roundabout-v0").road.network
    assert route_successor(net, ("ses", "se", 0), "ex") == ("se", "ex", 1)
    assert route_successor(net, ("ee", "nx", 1), "nxs") == ("nx", "nxs", 0)
    assert route_successor(net, ("ee", "nx", 0), "nxs") is None  # the inner lane must change out first
    assert route_successor(net, ("se", "ex", 0), "ee") == ("ex", "ee", 0)
    route = plan_route(net, ("ser", "ses", 0), "nxs")
    assert route.nodes == ("ser", "ses", "se", "ex", "ee", "nx", "nxs")
    assert lane_changes_needed(net, route, ("ee", "nx", 0)) == (1, 1)
    # Without a route the entry still runs on into the ring: the gap lies ahead of its end.
    assert next_lane_index(net, ("ses", "se", 0)) is not None


def test_merge_lane_still_ends_where_its_successor_lies_beside_it():
    net = _base("merge-v0").road.network
    assert next_lane_index(net, ("b", "c", 2)) is None  # the acceleration lane: its successor starts 4 m beside it
    assert next_lane_index(net, ("j", "k", 0)) == ("k", "b", 0)


def test_lane_geometry_follows_the_route_through_the_intersection():
    base = _base("intersection-v1")  # destination o1: a left turn from o0
    net = base.road.network
    route = plan_route(net, ("o0", "ir0", 0), "o1")
    assert route.nodes == ("o0", "ir0", "il1", "o1")
    ego = base.vehicle.position
    geo = lane_geometry(net, ("o0", "ir0", 0), ego, behind=10.0, ahead=150.0, route=route)
    road = lane_geometry(net, ("o0", "ir0", 0), ego, behind=10.0, ahead=150.0)
    assert geo.center[-1, 0] < -20.0          # out to the west, towards o1
    assert not np.allclose(geo.center[-1], road.center[-1])


def test_navigator_locates_the_ego_on_its_route_where_the_branches_overlap():
    base = _base("intersection-v1")
    net = base.road.network
    nav = Navigator()
    route = nav.route_for(base, ("o0", "ir0", 0))
    assert route.contains(("ir0", "il1"))
    turn = net.get_lane(("ir0", "il1", 0))
    inside = turn.position(1.0, 0.0)  # just into the left turn, where the straight branch is as close
    assert nav.locate(net, inside, ("ir0", "il2", 0)) == ("ir0", "il1", 0)
    assert nav.locate(net, inside, ("ir0", "il1", 0)) == ("ir0", "il1", 0)
    # A new road (a reset) plans again.
    base2 = _base("intersection-v1", seed=1)
    assert nav.route_for(base2, ("o0", "ir0", 0)) is not None and nav._network() is base2.road.network


def _straight_scene(ego_speed, obstacles, lanes=1, ego_lane=0, **lane_fields):
    centers = [np.array([[-100.0, 4.0 * i], [400.0, 4.0 * i]]) for i in range(lanes)]
    lane_list = tuple(Lane(id=i, center=centers[i], width=4.0, speed_limit=30.0,
                           **(lane_fields if i == ego_lane else {})) for i in range(lanes))
    return Scene(ego=EgoState(x=0.0, y=4.0 * ego_lane, heading=0.0, speed=ego_speed), obstacles=tuple(obstacles),
                 lanes=lane_list, ego_lane=ego_lane, desired_speed=25.0, dt=0.2, horizon=30)


def test_a_follower_is_predicted_to_stop_behind_a_waiting_ego():
    follower = ObstacleState(x=-30.0, y=0.0, vx=10.0, vy=0.0, heading=0.0)
    scene = _straight_scene(0.0, [follower])
    centers = np.zeros((31, 1, 2))
    centers[:, 0, 0] = -30.0 + 10.0 * 0.2 * np.arange(31)     # at constant speed it would drive through the ego
    path = np.zeros((31, 2))                                     # the ego stands
    kept = followers_behind(scene, centers, path, [5.0], standstill_gap=2.0)
    assert np.all(kept[:, 0, 0] <= -(5.0 + 2.0) + 1e-9)          # half of both lengths and the gap behind
    np.testing.assert_allclose(kept[:8, 0, 0], centers[:8, 0, 0])  # unchanged until it gets that close
    # A vehicle ahead, or one in another lane, is left as predicted.
    ahead = centers + np.array([60.0, 0.0])
    assert np.array_equal(followers_behind(scene, ahead, path, [5.0], 2.0), ahead)


def test_gap_speed_aligns_with_the_nearest_gap_that_keeps_both_time_gaps():
    center = np.array([[-200.0, 4.0], [400.0, 4.0]])
    # Two cars 60 m apart at 20 m/s, the ego 3 m ahead of the rear one: the gap between them starts 2.5 + 2.5 + 2 +
    # 20 m ahead of that car and ends as far behind the other, so the ego must gain 24 m (dropping behind the rear
    # car would take 30 m).
    cars = [ObstacleState(x=0.0, y=4.0, vx=20.0, vy=0.0, heading=0.0),
            ObstacleState(x=60.0, y=4.0, vx=20.0, vy=0.0, heading=0.0)]
    v = gap_speed(center, 4.0, (3.0, 0.0), 20.0, cars, ego_length=5.0, min_headway=1.0, standstill_gap=2.0)
    assert v == pytest.approx(20.0 + min(24.0 / GAP_ALIGN_TIME, GAP_SPEED_MARGIN))
    # Just behind the rear car it drops back, at most GAP_SPEED_MARGIN slower than the gap moves.
    v = gap_speed(center, 4.0, (-3.0, 0.0), 20.0, cars, ego_length=5.0, min_headway=1.0, standstill_gap=2.0)
    assert v == pytest.approx(20.0 - min(24.0 / GAP_ALIGN_TIME, GAP_SPEED_MARGIN))
    # Level with a gap already: nothing to align.
    assert gap_speed(center, 4.0, (30.0, 0.0), 20.0, cars, ego_length=5.0, min_headway=1.0,
                     standstill_gap=2.0) is None
    assert gap_speed(center, 4.0, (0.0, 0.0), 20.0, [], ego_length=5.0, min_headway=1.0, standstill_gap=2.0) is None


def test_a_route_lane_change_is_commanded_and_taken_into_a_free_lane():
    scene = _straight_scene(20.0, [], lanes=2, ego_lane=0, route_changes=1, route_side=1)
    assert route_lane(scene).id == 1
    decision = DrivingBehaviour(PlannerConfig()).step(scene)
    assert decision.lanes == (0, 1) and decision.target_lane == 1 and decision.lane_change
    # No route: the lane is kept (nothing to gain on an empty road).
    free = DrivingBehaviour(PlannerConfig()).step(_straight_scene(20.0, [], lanes=2, ego_lane=0))
    assert free.target_lane == 0


def test_a_lane_whose_leader_is_too_close_for_any_plan_is_not_solved_and_the_deferral_says_why():
    """A route asks for the left lane, where a car drives 8 m ahead of the ego at 20 m/s (the ego at 25): braking at
    once cannot keep the headway floor behind it, so that lane is not solved (only the ego's is) and the decision
    says so. 60 m ahead, it is solved and taken."""
    close = ObstacleState(x=13.0, y=4.0, vx=20.0, vy=0.0, heading=0.0)
    scene = _straight_scene(25.0, [close], lanes=2, ego_lane=0, route_changes=1, route_side=1)
    behaviour = DrivingBehaviour(PlannerConfig())
    decision = behaviour.step(scene)
    assert behaviour.planner.screened.keys() == {1} and behaviour.planner.screened[1] > 2.0
    assert decision.lanes == (0,) and not decision.lane_change
    assert any(note.startswith("lane change deferred: gap (lane 1's leader is too close") for note in decision.notes)
    # Solved anyway, that lane's plan keeps no headway floor (what the screen spares).
    problem = behaviour.planner.problem(scene, scene.lanes[1], PlannerConfig(), behaviour.planner._obstacles(
        scene, PlannerConfig()), lane_anchors(scene), traffic=None)
    assert problem.braking_shortfall == behaviour.planner.screened[1]
    assert behaviour.planner.solver.solve(problem).violations["headway"] > 1.0
    far = dataclasses.replace(close, x=65.0)
    behaviour = DrivingBehaviour(PlannerConfig())
    decision = behaviour.step(_straight_scene(25.0, [far], lanes=2, ego_lane=0, route_changes=1, route_side=1))
    assert behaviour.planner.screened == {} and decision.lanes == (0, 1) and decision.target_lane == 1


def test_snapshot_carries_the_route_fields_and_checks_them():
    scene = _straight_scene(20.0, [], lanes=2, ego_lane=0, route_changes=2, route_side=1)
    snap = to_snapshot(scene)
    back = parse_snapshot(snap)
    assert (back.lanes[0].route_changes, back.lanes[0].route_side) == (2, 1)
    assert "route_changes" not in snap["lanes"][1]
    snap["lanes"][0]["route_side"] = 2
    with pytest.raises(SnapshotError, match=r"route_side is 2; expected an integer in -1\.\.1"):
        parse_snapshot(snap)


def test_pulls_away_from_standstill_on_a_tight_bend():
    # A 25 m radius bend starting 5 m ahead, the ego standing at its start: straight guesses leave the lane.
    theta = np.linspace(0.0, np.pi / 2, 60)
    bend = np.column_stack([5.0 + 25.0 * np.sin(theta), 25.0 - 25.0 * np.cos(theta)])
    center = np.vstack([np.column_stack([np.linspace(-40.0, 4.0, 23), np.zeros(23)]), bend])
    scene = Scene(ego=EgoState(x=0.0, y=0.0, heading=0.0, speed=0.0), obstacles=(),
                  lanes=(Lane(id=0, center=center, width=4.0, speed_limit=20.0),), ego_lane=0, desired_speed=20.0,
                  dt=0.2, horizon=30, previous_action=np.zeros(2))
    plan = Planner(PlannerConfig()).plan(scene)
    assert plan.max_violation <= 1e-3
    assert plan.speed[-1] > 3.0 and plan.xy[-1, 1] > 2.0  # it moves, round the bend


@pytest.mark.parametrize("warm", [False, True])
def test_pulls_away_after_braking_to_a_stop_on_a_tight_bend(warm):
    # As highway-env leaves a car braked to a stop: its speed a little below the floor of 0 m/s, the brake still
    # asked for (which the speed clip swallows), and a warm start that keeps braking. Before the plan started from
    # the level the simulator holds, and was charged for the part of a level the clip does not hold, every such
    # plan stood still: the clip took the speed's gradient away.
    theta = np.linspace(0.0, np.pi / 2, 60)
    bend = np.column_stack([5.0 + 25.0 * np.sin(theta), 25.0 - 25.0 * np.cos(theta)])
    center = np.vstack([np.column_stack([np.linspace(-40.0, 4.0, 23), np.zeros(23)]), bend])
    braking = np.zeros((30, 2))
    braking[:5, 0] = -3.0  # [m/s^3] back to a braking level within the first second, then held
    scene = Scene(ego=EgoState(x=0.0, y=0.0, heading=0.0, speed=-0.03), obstacles=(),
                  lanes=(Lane(id=0, center=center, width=4.0, speed_limit=20.0),), ego_lane=0, desired_speed=20.0,
                  dt=0.2, horizon=30, previous_action=np.array([-3.0, 0.0]),
                  previous_controls=braking if warm else None)
    plan = Planner(PlannerConfig()).plan(scene)
    assert plan.max_violation <= 1e-3
    assert plan.speed[-1] > 3.0 and plan.xy[-1, 1] > 2.0  # it moves, round the bend


def test_braking_fallback_steers_with_the_bend():
    # On a 25 m circle, as a car going round it: the fallback's braking keeps the steering that follows the circle
    # (highway-env's bicycle: sin(beta) = kappa L / 2, delta = atan(2 tan(beta)), the car's heading beta short of
    # its path's) instead of going straight on.
    theta = np.linspace(-0.5, 2.0, 120)
    center = np.column_stack([25.0 * np.sin(theta), 25.0 - 25.0 * np.cos(theta)])
    beta = np.arcsin(2.5 / 25.0)
    scene = Scene(ego=EgoState(x=0.0, y=0.0, heading=-beta, speed=10.0), obstacles=(),
                  lanes=(Lane(id=0, center=center, width=4.0, speed_limit=20.0),), ego_lane=0, desired_speed=10.0,
                  dt=0.2, horizon=30, previous_action=np.array([0.0, 0.198]))
    behaviour = DrivingBehaviour(PlannerConfig())
    X = behaviour._braking(scene, [], behaviour.config).result.states  # [x, y, v, heading, a, steering]
    expected = np.arctan(2.0 * np.tan(beta))
    assert X[2, 5] == pytest.approx(expected, abs=1e-3)
    assert X[-1, 4] < 0.0
    _, offsets = frenet_on_polyline(center, X[:, :2])
    assert np.abs(offsets).max() < 0.2  # it brakes round the bend, not off it


def _violating(result, obstacle, road):
    violations = dict(result.violations, obstacle=obstacle, road=road)
    return dataclasses.replace(result, violations=violations, max_violation=max(violations.values()))


@pytest.mark.parametrize("braking, least_bad, mode", [
    ((0.9, 0.0), (0.5, 0.0), Mode.FALLBACK_BEST_EFFORT),  # braking comes closer to a car: the least bad plan goes on
    ((0.3, 0.0), (0.5, 0.0), Mode.FALLBACK_BRAKE),        # it does not: braking
    ((0.9, 0.0), (0.5, 0.4), Mode.FALLBACK_BRAKE),        # the least bad plan would leave the road: braking
])
def test_the_fallback_brakes_only_where_braking_comes_no_closer_to_the_obstacles(monkeypatch, braking, least_bad, mode):
    # No plan is acceptable (a car coming up behind an ego that would stop in a roundabout's ring makes braking the
    # closer of the two to a collision): the violations of obstacles and road, as (obstacle, road).
    scene = _straight_scene(15.0, [ObstacleState(x=40.0, y=0.0, vx=15.0, vy=0.0, heading=0.0)])
    behaviour = DrivingBehaviour(PlannerConfig())
    cfg = behaviour.planner.scene_config(scene)
    candidate = behaviour.planner.solve_candidates(scene, list(scene.lanes), {})[0]
    bad = dataclasses.replace(candidate, result=_violating(candidate.result, *least_bad))
    real = DrivingBehaviour._braking
    monkeypatch.setattr(DrivingBehaviour, "_braking", lambda self, *args: dataclasses.replace(
        real(self, *args), result=_violating(real(self, *args).result, *braking)))
    plan, got = behaviour._fallback(scene, [bad], cfg)
    assert got is mode
    if mode is Mode.FALLBACK_BEST_EFFORT:
        assert plan.max_violation == bad.result.max_violation
    else:
        assert plan.acceleration[0] < 0.0


def test_a_vehicle_approaching_a_junction_is_predicted_along_each_way_on():
    net = _base("intersection-v1").road.network
    lane = net.get_lane(("o2", "ir2", 0))  # from the north, 20 m before the junction, at 10 m/s
    start = lane.position(lane.length - 20.0, 0.0)
    paths, owners = follow_lanes_branching(net, [("o2", "ir2", 0)], [start], [lane.heading_at(lane.length - 20.0)],
                                           [10.0], 30, 0.2, 1.0, branches=3)
    assert owners.tolist() == [0, 0, 0]
    ends = paths[:, -1, :2]
    # Right turn to the west (il1), straight on to the south (il0), left turn to the east (il3): three ends apart.
    assert min(np.hypot(*(ends[a] - ends[b])) for a in range(3) for b in range(a + 1, 3)) > 20.0
    # The first is the road's own continuation, which the single prediction follows.
    single = follow_lanes(net, [("o2", "ir2", 0)], [start], [lane.heading_at(lane.length - 20.0)], [10.0], 30, 0.2,
                          1.0)
    np.testing.assert_array_equal(paths[0], single[0])
    # One way on: one prediction, whatever the limit.
    _, owners = follow_lanes_branching(net, [("o2", "ir2", 0)], [lane.position(5.0, 0.0)], [lane.heading_at(5.0)],
                                       [1.0], 30, 0.2, 1.0, branches=3)
    assert owners.tolist() == [0]


def test_highway_predictions_are_one_per_vehicle():
    base = _base("highway-fast-v0")
    net = base.road.network
    others = [v for v in base.road.vehicles if v is not base.vehicle][:5]
    _, owners = follow_lanes_branching(net, [v.lane_index for v in others], [v.position for v in others],
                                       [v.heading for v in others], [v.speed for v in others], 30, 0.2, 1.0,
                                       branches=3)
    assert owners.tolist() == list(range(len(others)))


def test_ring_lane_window_reaches_back_onto_the_route_entry_and_bridges_the_gap():
    net = _base("roundabout-v0").road.network
    route = plan_route(net, ("ser", "ses", 0), "nxs")
    ring = net.get_lane(("se", "ex", 1))
    geo = lane_geometry(net, ("se", "ex", 1), ring.position(1.0, 0.0), behind=20.0, ahead=20.0, route=route)
    entry = net.get_lane(("ses", "se", 0))
    s, r = entry.local_coordinates(geo.center[0])
    assert 0.0 <= s < entry.length and abs(r) < 0.1  # it starts on the entry, not on the ring behind
    steps = np.hypot(*np.diff(geo.center, axis=0).T)
    assert steps.max() < 2.5                            # no jump across the 5.6 m gap
    headings = np.unwrap(np.arctan2(*np.diff(geo.center, axis=0).T[::-1]))
    assert np.abs(np.diff(headings)).max() < 0.35       # and no kink
    without = lane_geometry(net, ("se", "ex", 1), ring.position(1.0, 0.0), behind=20.0, ahead=20.0)
    assert not np.allclose(without.center[0], geo.center[0])


def test_yield_lines_where_the_route_enters_a_junction_without_priority():
    from cilqr_agent.agent.route import yield_line
    net = _base("roundabout-v0").road.network
    route = plan_route(net, ("ser", "ses", 0), "nxs")
    line = yield_line(net, route, ("ser", "ses", 0), within=500.0)
    assert line.approach == ("ses", "se", 0)              # the entry, where it meets the ring
    np.testing.assert_allclose(line.point, net.get_lane(("ses", "se", 0)).position(17.0, 0.0), atol=1e-6)
    assert yield_line(net, route, ("se", "ex", 1), within=500.0) is None   # in the ring: priority
    net = _base("intersection-v1").road.network
    line = yield_line(net, plan_route(net, ("o0", "ir0", 0), "o1"), ("o0", "ir0", 0), within=500.0)
    assert line.approach == ("o0", "ir0", 0)              # the vertical approach yields to the horizontal one
    for env_id, start in (("exit-v0", ("0", "1", 0)), ("u-turn-v0", ("a", "b", 0))):
        net = _base(env_id).road.network
        base = _base(env_id)
        assert yield_line(net, plan_route(net, start, destination(base)), start, within=500.0) is None


def _yield_scene(speed, x=0.0):
    scene = _straight_scene(speed, [])
    return dataclasses.replace(scene, ego=EgoState(x=x, y=0.0, heading=0.0, speed=speed),
                               yield_point=np.array([30.0, 0.0]))


def test_a_stop_line_is_kept_to_and_only_where_comfortable_braking_can():
    from cilqr_agent.planning.behaviour import _can_stop_before
    cfg = PlannerConfig()
    # 30 m to the line: the front stops 2 m before it, 25.5 m from now; 12 m/s needs 24 m at 3 m/s^2.
    assert _can_stop_before(_yield_scene(12.0), cfg)
    assert not _can_stop_before(_yield_scene(13.0), cfg)
    assert not _can_stop_before(_yield_scene(1.0, x=29.0), cfg)  # at the line already
    plan = Planner(cfg).plan(dataclasses.replace(_yield_scene(10.0), stop_point=np.array([30.0, 0.0])))
    assert plan.max_violation <= 1e-3
    assert plan.xy[:, 0].max() + 2.5 <= 30.0 - 2.0 + 0.1 and plan.speed[-1] < 0.5


def test_a_plan_that_would_wait_past_the_line_is_not_taken():
    from cilqr_agent.planning.behaviour import _waits_past
    scene = _yield_scene(8.0)
    t = 0.2 * np.arange(31)

    class P:  # a plan's path and speeds along the x axis
        def __init__(self, speed, x0=0.0):
            self.speed = np.asarray(speed, dtype=float)
            self.xy = np.column_stack([x0 + np.concatenate([[0.0], np.cumsum(self.speed[:-1] * 0.2)]), np.zeros(31)])

    assert not _waits_past(P(np.full(31, 8.0)), scene)                   # drives through at speed
    assert _waits_past(P(np.maximum(8.0 - 1.5 * t, 1.0), 10.0), _yield_scene(8.0, x=10.0))  # creeps in below 3 m/s
    # slows to 3.5 m/s to cross (behind a car in the ring, the next one due): roundabout-v0's seed 49 was hit so
    assert _waits_past(P(np.maximum(8.0 - 1.5 * t, 3.5), 10.0), _yield_scene(8.0, x=10.0))
    stop_in = np.where(t < 4.0, 8.0, np.maximum(8.0 - 4.0 * (t - 4.0), 0.0))
    assert _waits_past(P(stop_in), scene)                                # crosses at 8, then stops inside
    assert not _waits_past(P(np.maximum(8.0 - 3.0 * t, 0.0)), scene)     # stops before the line
    standing = _yield_scene(0.0, x=24.0)
    assert not _waits_past(P(np.minimum(1.5 * t, 8.0), 24.0), standing)  # pulls away from the line


def test_snapshot_carries_the_stop_and_yield_points():
    scene = dataclasses.replace(_yield_scene(8.0), stop_point=np.array([30.0, 0.0]))
    snap = to_snapshot(scene)
    back = parse_snapshot(snap)
    np.testing.assert_array_equal(back.stop_point, [30.0, 0.0])
    snap["stop_point"] = [1.0]
    with pytest.raises(SnapshotError, match="stop_point has shape"):
        parse_snapshot(snap)


def test_lanes_that_meet_at_an_angle_are_joined_by_a_curve_the_car_can_follow():
    base = _base("roundabout-generic-v0")  # its entries meet the ring at 1.1 rad, without a gap
    net = base.road.network
    route = plan_route(net, ("ser", "ses", 0), "nxs")
    entry = net.get_lane(("ses", "se", 0))
    geo = lane_geometry(net, ("ses", "se", 0), entry.position(entry.length - 15.0, 0.0), behind=5.0, ahead=40.0,
                        route=route)
    d = np.diff(geo.center, axis=0)
    turn = np.abs(np.diff(np.unwrap(np.arctan2(d[:, 1], d[:, 0]))))
    curvature = turn / np.hypot(*d.T)[1:]
    assert curvature.max() < 1.0 / 6.4  # no tighter than the car's tightest circle
    # A lane whose successor turns back (two-way-v0's other direction, at the end of the road) has none.
    two_way = _base("two-way-v0").road.network
    assert next_lane_index(two_way, ("a", "b", 0)) is None


def test_two_way_passing_lane_is_left_to_the_oncoming_traffic():
    from cilqr_agent.agent.observation import scene_from_observation
    env = ca.make_env("two-way-v0")
    obs, _ = env.reset(seed=0)
    scene, info = scene_from_observation(obs, env.unwrapped, PlannerConfig())
    assert info.ego_lane_index == ("a", "b", 1)
    assert [lane.id for lane in scene.lanes] == [1]  # lane 0 of a -> b is the lane of b -> a
    assert [lane.id for lane in scene.escape_lanes] == [0]  # ... and there only at the vehicle's limits
    assert parse_snapshot(to_snapshot(scene)).escape_lanes[0].id == 0
    highway = ca.make_env("highway-fast-v0")
    obs, _ = highway.reset(seed=0)
    scene, _ = scene_from_observation(obs, highway.unwrapped, PlannerConfig())
    assert len(scene.lanes) == 3 and scene.escape_lanes == ()
    assert "escape_lanes" not in to_snapshot(scene)


def _observed_alone_at(env_id, lane_index, s, speed):
    """The scene of ``env_id``'s ego alone on the road, ``s`` metres along lane ``lane_index`` at ``speed``."""
    from cilqr_agent.agent.observation import scene_from_observation
    base = _base(env_id)
    lane = base.road.network.get_lane(lane_index)
    ego = base.vehicle
    ego.position, ego.heading, ego.speed = lane.position(s, 0.0), lane.heading_at(s), speed
    base.road.vehicles = [ego]
    scene, _ = scene_from_observation(base.observation_type.observe(), base, PlannerConfig())
    return scene


def test_the_end_of_the_road_is_a_stop_line_once_comfortable_braking_must_begin():
    """two-way-v0's road stops at 800 m: at 20 m/s (about 87 m to stop comfortably, the margin included) it is no
    stop line 100 m before, and one 85 m before, where the plan stops short of it at the comfort limits; merge-v0's ramp, which ends beside
    lanes that go on, is a lane to leave, and no stop line."""
    far = _observed_alone_at("two-way-v0", ("a", "b", 1), 700.0, 20.0)
    assert far.stop_point is None
    near = _observed_alone_at("two-way-v0", ("a", "b", 1), 715.0, 20.0)
    np.testing.assert_allclose(near.stop_point, [800.0, 4.0])
    decision = DrivingBehaviour(PlannerConfig()).step(near)
    assert decision.mode is Mode.PLANNED
    assert decision.plan.xy[:, 0].max() + 2.5 <= 800.0  # its front stays on the road
    assert decision.plan.speed[-1] < 5.0  # braking from 20 m/s over the 6 s horizon, at most 3 m/s^2
    ramp = _observed_alone_at("merge-v0", ("b", "c", 2), 60.0, 20.0)  # 20 m before the ramp's end
    assert any(lane.ends_after is not None for lane in ramp.lanes) and ramp.stop_point is None
    # The probes beyond a lane's end lie inside the scene's drivable grid, which reaches this far past its lanes.
    from cilqr_agent.agent.drivable import WINDOW_MARGIN
    from cilqr_agent.agent.observation import DEAD_END_PROBES
    assert max(DEAD_END_PROBES) < WINDOW_MARGIN


def test_an_ego_in_the_lane_of_the_road_back_has_its_way_back_to_make():
    from cilqr_agent.agent.observation import _without_oncoming
    network = ca.make_env("two-way-v0").unwrapped.road.network
    lanes = [Lane(id=i, center=np.array([[0.0, 4.0 * i], [800.0, 4.0 * i]]), width=4.0) for i in (0, 1)]
    kept, escape = _without_oncoming(lanes, network, ("a", "b", 0))  # after a swerve
    assert [lane.id for lane in kept] == [0, 1] and escape == []
    assert (kept[0].route_changes, kept[0].route_side) == (1, 1) and kept[1].route_side == 0
    kept, escape = _without_oncoming(lanes, network, ("a", "b", 1))
    assert [lane.id for lane in kept] == [1] and [lane.id for lane in escape] == [0]


def test_escape_lanes_are_road_only_at_the_vehicles_limits():
    """A crash ahead, stopped 45 m in front of the ego at 25 m/s: braking at 5 m/s^2 takes 62 m. With the lane of the
    road back beside it as an escape lane, the emergency tier, once it finds no plan on the road, swerves into it
    and passes; the comfort tier's road, and the emergency tier's first, stay the ego's lane, and without the
    escape lane no plan keeps clear."""
    wreck = ObstacleState(x=45.0, y=4.0, vx=0.0, vy=0.0, heading=0.0)
    back = Lane(id=0, center=np.array([[-100.0, 0.0], [400.0, 0.0]]), width=4.0, speed_limit=30.0)
    scene = dataclasses.replace(_straight_scene(25.0, [wreck], lanes=2, ego_lane=1), escape_lanes=(back,))
    scene = dataclasses.replace(scene, lanes=scene.lanes[1:])
    with pytest.raises(SnapshotError, match="escape_lanes ids"):
        parse_snapshot({**to_snapshot(scene), "escape_lanes": to_snapshot(scene)["lanes"]})
    def driven(decision):  # the solve whose plan the step drives: one at the emergency tier
        (chosen,) = [c for c in decision.plan.candidates if np.array_equal(c.result.states[:, :2], decision.plan.xy)]
        assert chosen.tier == "emergency"
        return chosen.result

    decision = DrivingBehaviour(PlannerConfig()).step(scene)
    assert decision.mode in (Mode.EMERGENCY, Mode.FALLBACK_BEST_EFFORT)  # braking at the limit, a hair beyond
    swerve = driven(decision)
    assert swerve.violations["obstacle"] == 0.0 and swerve.violations["road"] == 0.0
    assert swerve.states[:, 1].min() < 2.0  # into the lane of the road back, no further than its edge
    assert swerve.states[:, 1].min() - 1.0 >= -2.0 - 0.1
    # The comfort tier's plan, then the emergency tier's on the road, stay in the ego's lane, and neither keeps clear.
    on_road = [Planner(PlannerConfig()).solve_candidates(scene, scene.lanes, tier=tier)[0]
               for tier in ("comfort", "emergency")]
    assert not any(c.acceptable for c in on_road)
    assert all(c.result.states[:, 1].min() - 1.0 >= 2.0 - 0.2 for c in on_road)
    cornered = DrivingBehaviour(PlannerConfig()).step(dataclasses.replace(scene, escape_lanes=()))
    assert driven(cornered).violations["obstacle"] > 0.0  # without the escape lane no plan keeps clear
    assert cornered.plan.xy[:, 1].min() - 1.0 >= 2.0 - 0.2


def test_a_lane_the_ego_is_partly_in_is_kept_at_a_seam():
    from cilqr_agent.agent.observation import _mind_the_seams
    def arc(r):  # the oval racetrack's bend, lanes of radius 20 and 25 m sampled every 2 m: they part by 0.025 m
        theta = np.arange(0.0, np.pi / 2, 2.0 / r)
        return np.column_stack([r * np.cos(theta), r * np.sin(theta)])
    lanes = [Lane(id=0, center=arc(20.0), width=5.0), Lane(id=1, center=arc(25.0), width=5.0)]
    assert [lane.id for lane in _mind_the_seams(lanes, 0, (20.0, 1.0))] == [0]        # in its lane: a seam
    assert [lane.id for lane in _mind_the_seams(lanes, 0, (21.8, 1.0))] == [0, 1]     # straddling: kept


def test_a_stop_line_goes_once_the_free_plan_crosses_and_stays_while_it_would_wait():
    """A car standing beyond the yield line: the free plan would stop in the junction, so the ego stops at the line;
    the car gone, the line goes at the next step while the ego still rolls (it does not first stand); the car back
    when the ego is too close to stop comfortably before the line, a line already set stays."""
    blocker = ObstacleState(x=45.0, y=0.0, vx=0.0, vy=0.0, heading=0.0)

    def at(x, speed, obstacles):
        return dataclasses.replace(_yield_scene(speed, x=x), obstacles=tuple(obstacles))

    behaviour = DrivingBehaviour(PlannerConfig())
    assert behaviour.step(at(0.0, 8.0, [blocker])).scene.stop_point is not None
    released = behaviour.step(at(1.6, 7.8, []))
    assert released.scene.stop_point is None and released.plan.speed[-1] > 7.8
    behaviour = DrivingBehaviour(PlannerConfig())
    behaviour.step(at(0.0, 8.0, [blocker]))
    assert behaviour.step(at(20.0, 8.0, [blocker])).scene.stop_point is not None  # 5.5 m left: it keeps to the line
    fresh = DrivingBehaviour(PlannerConfig())
    assert fresh.step(at(20.0, 8.0, [blocker])).scene.stop_point is None  # too late to set one: the free plan


def test_a_follower_closing_in_on_a_waiting_ego_leaves_it_a_plan():
    """The ego stands at a stop line with a car rolling up behind it: the follower is predicted to stop the standstill
    gap behind, and its ellipse (which reaches further than that gap) gives way there, so standing is a plan."""
    follower = ObstacleState(x=-14.0, y=0.0, vx=3.0, vy=0.0, heading=0.0)
    scene = dataclasses.replace(_straight_scene(0.0, [follower]), stop_point=np.array([3.0, 0.0]))
    plan = Planner(PlannerConfig()).plan(scene)
    assert plan.feasible and plan.max_violation <= 1e-3
    assert plan.xy[:, 0].max() < 3.0


def test_the_junction_is_entered_only_on_a_comfortable_plan():
    """A free plan that crosses the yield line at the vehicle's limits (the emergency tier) is replaced by stopping at
    the line while the ego can still stop comfortably before it."""
    from cilqr_agent.planning.behaviour import Decision

    behaviour = DrivingBehaviour(PlannerConfig())
    scene = _yield_scene(8.0)
    solved = []
    real_step = behaviour._step

    def step(s):
        decision = real_step(s)
        solved.append(s.stop_point)
        return decision if s.stop_point is not None else Decision(plan=decision.plan, mode=Mode.EMERGENCY,
                                                                  target_lane=0, lane_change=False, scene=s)

    behaviour._step = step
    decision = behaviour.step(scene)
    assert solved[0] is None and solved[1] is not None  # the free plan drove through the line, at the limits
    assert decision.scene.stop_point is not None and decision.mode is Mode.PLANNED
