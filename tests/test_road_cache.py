"""The road caches of road.py (LaneSampler): what a warm cache returns is what a cold one computes, bit for bit;
a reset or another env gets a cache of its own; nothing carries over from one episode to the next."""

from __future__ import annotations

import gc

import numpy as np
import pytest
from highway_env.road.lane import CircularLane
from highway_env.road.road import RoadNetwork

import cilqr_agent as ca
from cilqr_agent.agent.road import SAMPLE_SPACING, LaneSampler, follow_lane, follow_lanes, lane_geometry


def _cold(network) -> None:
    """Forget the network's cached sampler: the next call computes everything again."""
    LaneSampler._by_network.pop(network, None)


def _windowed_poses(sampler, index, s, r):
    """The definition LaneSampler.poses keeps to: interpolate the unwrapped headings of the samples around ``s``."""
    knots, pts, hdg = sampler.samples(index, s.min() - SAMPLE_SPACING, s.max() + SAMPLE_SPACING)
    heading = np.interp(s, knots, np.unwrap(hdg))
    x, y = np.interp(s, knots, pts[:, 0]), np.interp(s, knots, pts[:, 1])
    return np.column_stack([x - r * np.sin(heading), y + r * np.cos(heading)]), heading


class WrappedCircularLane(CircularLane):
    """A circular lane whose headings are wrapped to [-pi, pi): np.unwrap has jumps to remove."""

    def heading_at(self, longitudinal: float) -> float:
        return float((super().heading_at(longitudinal) + np.pi) % (2 * np.pi) - np.pi)


@pytest.mark.parametrize("env_id", ["highway-v0", "racetrack-v0", "merge-v0", "roundabout-v0"])
def test_warm_cache_equals_cold_computation(env_id):
    env = ca.make_env(env_id)
    env.reset(seed=0)
    network = env.unwrapped.road.network
    rng = np.random.default_rng(0)
    queries = []
    for index in network.lanes_dict():
        lane = network.get_lane(index)
        for s0 in rng.uniform(-5.0, lane.length + 5.0, 3):
            queries.append((index, lane.position(float(s0), 0.3), lane.heading_at(float(s0)) + 0.05))

    def compute(order):
        out = {}
        for i in order:
            index, xy, heading = queries[i]
            geo = lane_geometry(network, index, xy, behind=30.0, ahead=120.0)
            out[i] = [geo.center, geo.ends, geo.length_ahead, *follow_lane(network, index, xy, heading, 20.0, 30, 0.2,
                                                                            1.0)]
        return out

    forward = list(range(len(queries)))
    _cold(network)
    cold = compute(forward)
    warm = compute(forward)            # every lane sampled already
    _cold(network)
    backward = compute(forward[::-1])  # a new sampler that samples the lanes in another order
    env.close()
    for i in forward:
        for a, b, c in zip(cold[i], warm[i], backward[i]):
            assert np.array_equal(a, b) and np.array_equal(a, c)


@pytest.mark.parametrize("lane_class", [CircularLane, WrappedCircularLane])
def test_poses_interpolate_as_the_window_of_samples_would(lane_class):
    network = RoadNetwork()
    network.add_lane("a", "b", lane_class([0.0, 0.0], 30.0, -0.5, 2 * np.pi - 0.5, clockwise=True))
    sampler = LaneSampler(network)
    lane = network.get_lane(("a", "b", 0))
    rng = np.random.default_rng(1)
    for _ in range(30):
        s = np.sort(rng.uniform(-3.0, lane.length + 3.0, 2))
        s = np.linspace(s[0], s[1], 31)
        r = rng.uniform(-1.0, 1.0, 31)
        expected = _windowed_poses(LaneSampler(network), ("a", "b", 0), s, r)
        got = sampler.poses(("a", "b", 0), s, r)
        assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
    assert sampler._lanes[("a", "b", 0)].heading_jumps == (lane_class is WrappedCircularLane)


def test_reset_or_another_env_gets_its_own_sampler_and_old_ones_go():
    env = ca.make_env("highway-v0")
    env.reset(seed=0)
    first = env.unwrapped.road.network
    sampler = LaneSampler.of(first)
    assert LaneSampler.of(first) is sampler
    env.reset(seed=1)
    assert env.unwrapped.road.network is not first
    assert LaneSampler.of(env.unwrapped.road.network) is not sampler
    other = ca.make_env("merge-v0")
    other.reset(seed=0)
    assert LaneSampler.of(other.unwrapped.road.network) is not sampler
    del first, sampler
    for seed in range(2, 8):
        env.reset(seed=seed)
        LaneSampler.of(env.unwrapped.road.network)
    gc.collect()
    alive = [network for network in LaneSampler._by_network.keys()]
    # Only the networks still in use keep a sampler (a sampler refers to its network weakly).
    assert set(map(id, alive)) <= {id(env.unwrapped.road.network), id(other.unwrapped.road.network)}
    env.close()
    other.close()


def _run(policy, env, seed, steps=12):
    obs, _ = env.reset(seed=seed)
    policy.reset()
    trace = []
    for _ in range(steps):
        action = policy(obs)
        scene = policy.last_scene
        trace.append((action, [lane.center for lane in scene.lanes],
                      [ob.trajectory for ob in scene.obstacles if ob.trajectory is not None]))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return trace


def test_a_seed_drives_the_same_whatever_ran_before():
    """A policy that drove other episodes (and another env) before gives the same scenes and actions on a seed
    as a fresh policy in a fresh env: the caches carry nothing from road to road."""
    fresh_env = ca.make_env("highway-fast-v0")
    fresh = _run(ca.CILQRPolicy(fresh_env), fresh_env, seed=4)
    fresh_env.close()
    env = ca.make_env("highway-fast-v0")
    policy = ca.CILQRPolicy(env)
    _run(policy, env, seed=5, steps=6)
    merge = ca.make_env("merge-v0")
    _run(ca.CILQRPolicy(merge), merge, seed=0, steps=6)
    merge.close()
    used = _run(policy, env, seed=4)
    env.close()
    assert len(used) == len(fresh)
    for (a, lanes_a, traj_a), (b, lanes_b, traj_b) in zip(fresh, used):
        assert np.array_equal(a, b)
        assert all(np.array_equal(x, y) for x, y in zip(lanes_a, lanes_b)) and len(lanes_a) == len(lanes_b)
        assert all(np.array_equal(x, y) for x, y in zip(traj_a, traj_b)) and len(traj_a) == len(traj_b)


@pytest.mark.parametrize("env_id", ["highway-v0", "racetrack-v0", "roundabout-v0"])
def test_predictions_together_equal_each_alone(env_id):
    """follow_lanes (all vehicles, one interpolation per lane) gives each vehicle what follow_lane gives it alone,
    bit for bit, also for vehicles that drive on into successor lanes or past the road's end."""
    env = ca.make_env(env_id)
    env.reset(seed=0)
    network = env.unwrapped.road.network
    rng = np.random.default_rng(2)
    indices, positions, headings, speeds = [], [], [], []
    for index in list(network.lanes_dict()) * 3:
        lane = network.get_lane(index)
        s0 = float(rng.uniform(-3.0, lane.length + 3.0))
        indices.append(index)
        positions.append(lane.position(s0, float(rng.uniform(-1.5, 1.5))))
        headings.append(lane.heading_at(s0) + float(rng.uniform(-0.2, 0.2)))
        speeds.append(float(rng.uniform(0.5, 40.0)))
    _cold(network)
    together = follow_lanes(network, indices, positions, headings, speeds, 30, 0.2, 1.0)
    _cold(network)
    for j in range(len(indices)):
        centers, heading = follow_lane(network, indices[j], positions[j], headings[j], speeds[j], 30, 0.2, 1.0)
        assert np.array_equal(together[j, :, :2], centers) and np.array_equal(together[j, :, 2], heading)
    env.close()


@pytest.mark.parametrize("env_id", ["highway-v0", "merge-v0", "roundabout-v0", "roundabout-generic-v0",
                                    "intersection-v1", "racetrack-v0", "u-turn-v0", "lane-keeping-v0"])
def test_closest_lanes_equal_highway_env_s_own(env_id):
    """LaneSampler.closest_lanes (straight, sinusoidal and circular lanes for all points at once) picks, for each
    point and heading, the lane highway-env's RoadNetwork.get_closest_lane_index picks: near the vehicles, on and
    beside every lane (its ends included) with headings near the lane's, far off the road, at any heading."""
    env = ca.make_env(env_id)
    env.reset(seed=1)
    network = env.unwrapped.road.network
    rng = np.random.default_rng(3)
    near = np.array([v.position for v in env.unwrapped.road.vehicles])
    on, on_headings = [], []
    for _from, to_dict in network.graph.items():
        for _to, road in to_dict.items():
            for lane in road:
                for s in np.concatenate([[0.0, lane.length], rng.uniform(-5.0, lane.length + 5.0, 8)]):
                    on.append(lane.position(s, rng.uniform(-3.0, 3.0)))
                    on_headings.append(lane.heading_at(s) + rng.normal(0.0, 0.3))
    points = np.concatenate([near + rng.normal(0.0, 3.0, near.shape), np.array(on),
                             rng.uniform(near.min(axis=0) - 50.0, near.max(axis=0) + 50.0, (200, 2))])
    headings = np.concatenate([rng.uniform(-4.0, 4.0, len(near)), on_headings, rng.uniform(-4.0, 4.0, 200)])
    got = LaneSampler.of(network).closest_lanes(points, headings)
    assert got == [network.get_closest_lane_index(p, h) for p, h in zip(points, headings)]
    assert LaneSampler.of(network).closest_lanes(np.empty((0, 2)), []) == []
    env.close()
