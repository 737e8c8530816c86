"""The drivable area (agent/drivable.py) and the road edges it gives along a reference (core/drivable.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cilqr_agent as ca
from cilqr_agent.agent.drivable import DrivableArea
from cilqr_agent.core.drivable import RoadProfile, centred_reference, road_profile
from cilqr_agent.core.reference import ReferenceCurve
from cilqr_agent.evaluation.episode import footprint_on_road


def _network(env_id, seed=0):
    env = ca.make_env(env_id)
    env.reset(seed=seed)
    return env.unwrapped


@pytest.mark.parametrize("env_id", ["roundabout-v0", "intersection-v1", "racetrack-v0", "u-turn-v0"])
def test_a_cell_is_drivable_where_its_centre_is_on_a_lane(env_id):
    base = _network(env_id)
    network = base.road.network
    area = DrivableArea(network)
    centre = base.vehicle.position
    grid = area.around([centre[None]], margin=60.0)
    rng = np.random.default_rng(3)
    # cell centres (the grid's own definition), at random around the ego
    cells = np.floor((centre + rng.uniform(-55.0, 55.0, (2000, 2))) / area.cell)
    points = (cells + 0.5) * area.cell
    lanes = network.lanes_list()
    truth = np.array([any(lane.on_lane(p) for lane in lanes) for p in points])
    assert 0.05 < truth.mean() < 0.9  # (both kinds of cell are tried)
    np.testing.assert_array_equal(grid.drivable(points), truth)


def test_edges_of_a_straight_road_are_the_outer_lanes_edges_within_a_cell():
    """highway-v0's four 4 m lanes along +x (lane i centred at y = 4 i; the left normal points to higher ids)."""
    network = _network("highway-v0").road.network
    area = DrivableArea(network)
    reference = ReferenceCurve.fit([[100.0, 4.0], [300.0, 4.0]])  # lane 1's centre
    grid = area.around([[[90.0, 4.0], [310.0, 4.0]]])
    # lanes 0-3 span y in [-2, 14]: 6 m to the right of lane 1's centre, 10 m to its left
    found = road_profile(grid, reference, lanes=(-10.0, 20.0))  # lanes said to reach beyond the road
    assert np.all(found.right >= -6.0) and np.all(found.right <= -6.0 + 2 * area.cell)
    assert np.all(found.left <= 10.0) and np.all(found.left >= 10.0 - 2 * area.cell)
    # lanes that do reach the road's edges are kept to the bit (the grid is only as accurate as its cells) ...
    kept = road_profile(grid, reference, lanes=(-6.0, 10.0))
    assert np.all(kept.right == -6.0) and np.all(kept.left == 10.0)
    # ... and lanes inside the road too: the road beyond them is not a lane to plan in
    inside = road_profile(grid, reference, lanes=(-2.0, 2.0), widen=5.0)
    assert np.all(inside.right == -2.0) and np.all(inside.left == 2.0)


def test_a_junction_is_road_but_the_profile_keeps_to_the_lanes_beside_the_ego():
    """Straight across intersection-v1 (south to north at x = 2): the whole junction is drivable, the profile
    is the ego's lane (nowhere is the road narrower than it)."""
    network = _network("intersection-v1").road.network
    grid = DrivableArea(network).around([[[2.0, 40.0], [2.0, -40.0]]])
    reference = ReferenceCurve.fit([[2.0, 40.0], [2.0, -40.0]])
    assert grid.drivable([[12.0, 0.0], [-12.0, 0.0]]).all()  # (the junction's area, beside the lane)
    for widen in (1.0, 30.0):
        profile = road_profile(grid, reference, lanes=(-2.0, 2.0), widen=widen)
        assert np.all(profile.right == -2.0) and np.all(profile.left == 2.0)


def test_where_the_reference_leaves_the_road_the_lanes_edges_hold():
    network = _network("highway-v0").road.network
    grid = DrivableArea(network).around([[[90.0, 4.0], [310.0, 4.0]]])
    reference = ReferenceCurve.fit([[100.0, 40.0], [300.0, 40.0]])  # 26 m beside the road
    profile = road_profile(grid, reference, lanes=(-2.0, 2.0))
    assert np.all(profile.right == -2.0) and np.all(profile.left == 2.0)


def test_a_profile_is_linear_between_its_samples_and_held_beyond():
    profile = RoadProfile(10.0, 2.0, np.array([-1.0, -3.0, -3.0]), np.array([1.0, 1.0, 5.0]))
    assert profile.at(11.0) == (-2.0, 1.0)
    assert profile.at(13.0) == (-3.0, 3.0)
    assert profile.at(0.0) == (-1.0, 1.0) and profile.at(99.0) == (-3.0, 5.0)
    assert RoadProfile.constant(-2.0, np.inf).at(5.0) == (-2.0, np.inf)


def test_a_problem_rejects_a_profile_whose_edges_cross():
    from cilqr_agent.errors import ProblemError

    reference = ReferenceCurve.fit([[0.0, 0.0], [300.0, 0.0]])
    crossed = RoadProfile(0.0, 10.0, np.array([-2.0, 1.0]), np.array([2.0, 0.5]))
    with pytest.raises(ProblemError, match="right < left"):
        ca.Problem.build([0.0, 0.0, 20.0, 0.0], reference, desired_speed=20.0, road=(-2.0, 2.0),
                         road_profile=crossed)


@pytest.mark.sim
def test_the_ego_enters_the_roundabout_with_every_corner_on_the_road():
    """roundabout-v0's entry joins the ring at its outer edge; with the road taken as the entry lane's strip
    around the reference the ego's outer rear corner left the road there (seed 1, by up to 0.6 m)."""
    env = ca.make_env("roundabout-v0")
    policy = ca.CILQRPolicy(env)
    obs, _ = env.reset(seed=1)
    base = env.unwrapped
    entered = False
    for _ in range(35):  # 7 s
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        assert footprint_on_road(base.road, base.vehicle), base.vehicle.position
        entered = entered or base.vehicle.lane_index[:2] in {("sx", "se"), ("se", "ex")}
        if terminated or truncated:
            break
    assert entered


def test_a_reference_too_close_to_the_road_edge_moves_into_the_road_just_there():
    """A straight road whose left edge comes within 0.5 m of the lane's centre for 10 m (where a joining lane's
    curve runs along the road's edge): the reference moves right there, eased in and out, and nowhere else."""
    reference = ReferenceCurve.fit([[0.0, 0.0], [200.0, 0.0]])
    s = np.arange(0.0, 201.0, 2.0)
    left = np.where((s >= 80.0) & (s <= 90.0), 0.5, 2.0)
    profile = RoadProfile(0.0, 2.0, np.full(s.shape, -6.0), left)
    assert centred_reference(reference, RoadProfile(0.0, 2.0, np.full(s.shape, -2.0), np.full(s.shape, 2.0)),
                             1.1, 2.5) is None  # room enough: unchanged
    moved, shifted = centred_reference(reference, profile, half_width=1.1, half_length=2.5)
    at = lambda x: moved.project([x, 0.0])[1]  # the old centre's offset from the moved curve (+: it moved right)
    assert at(85.0) == pytest.approx(1.1 + 0.3 - 0.5, abs=0.05)   # just far enough from the edge
    assert abs(at(20.0)) < 1e-6 and abs(at(150.0)) < 1e-6       # away from it, the lane's centre
    # the profile follows: the edge the car on the moved curve meets is its half width and the clearance away
    s85 = moved.project([85.0, -0.9])[0]
    assert shifted.at(s85)[1] == pytest.approx(1.4, abs=0.05) and shifted.at(s85)[0] == pytest.approx(-5.1, abs=0.05)


def test_a_snapshot_carries_the_drivable_area_and_checks_it():
    import json

    from cilqr_agent.errors import SnapshotError
    from cilqr_agent.planning.snapshot import parse_snapshot, to_snapshot

    base = _network("roundabout-v0")
    grid = DrivableArea(base.road.network).around([base.vehicle.position[None]], margin=40.0)
    snap = {
        "ego": {"x": 0.0, "y": 0.0, "heading": 0.0, "speed": 5.0},
        "lanes": [{"id": 0, "center": [[-50.0, 0.0], [50.0, 0.0]], "width": 4.0}], "ego_lane": 0, "desired_speed": 5.0}
    scene = dataclasses.replace(parse_snapshot(snap), drivable=grid)
    written = json.loads(json.dumps(to_snapshot(scene)))
    back = parse_snapshot(written).drivable
    np.testing.assert_array_equal(back.index >= 0, grid.index >= 0)
    rng = np.random.default_rng(5)
    points = base.vehicle.position + rng.uniform(-40.0, 40.0, (3000, 2))
    np.testing.assert_array_equal(back.drivable(points), grid.drivable(points))
    written["drivable"]["tiles"][0][2] = "not a tile"
    with pytest.raises(SnapshotError, match="drivable"):
        parse_snapshot(written)


@pytest.mark.sim
def test_the_drivable_area_is_read_only_where_lanes_are_bridged_or_end():
    """A highway's lanes are the road: no grid (and no cost). At roundabout-v0's entry the route's lane is joined to
    the ring across a gap: there the scene carries one."""
    from cilqr_agent.agent.observation import scene_from_observation
    from cilqr_agent.agent.route import Navigator
    from cilqr_agent.config import PlannerConfig

    def scene(env_id):
        env = ca.make_env(env_id)
        obs, _ = env.reset(seed=0)
        return scene_from_observation(obs, env.unwrapped, PlannerConfig(), navigator=Navigator())[0]

    assert scene("highway-fast-v0").drivable is None
    assert scene("roundabout-v0").drivable is not None
