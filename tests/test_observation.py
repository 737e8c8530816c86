"""From observations to scenes (against hand-built observation arrays), and the road-network reading
of road.py: lane centre polylines through lane successions, lane ends, lane-following prediction."""

from __future__ import annotations

import numpy as np
import pytest

from cilqr_agent import ObservationError, make_env
from cilqr_agent.config import PlannerConfig
from cilqr_agent.agent.observation import scene_from_observation
from cilqr_agent.agent.road import follow_lane, lane_geometry

EGO_HEADING = 0.03
EGO_SPEED = 25.0


@pytest.fixture(scope="module")
def highway():
    env = make_env("highway-fast-v0", {"vehicles_count": 5, "duration": 3})
    env.reset(seed=0)
    yield env.unwrapped
    env.close()


@pytest.fixture(scope="module")
def racetrack():
    env = make_env("racetrack-v0")
    env.reset(seed=0)
    yield env.unwrapped
    env.close()


def row(features, presence=1.0, x=0.0, y=0.0, vx=0.0, vy=0.0, heading=None, cos_h=None, sin_h=None):
    values = {"presence": presence, "x": x, "y": y, "vx": vx, "vy": vy,
              "cos_h": np.cos(heading) if cos_h is None else cos_h,
              "sin_h": np.sin(heading) if sin_h is None else sin_h}
    out = np.zeros(len(features))
    for i, name in enumerate(features):
        out[i] = values.get(name, 0.0)
    return out


def moving(features, x, y, speed, heading):
    return row(features, x=x, y=y, vx=speed * np.cos(heading), vy=speed * np.sin(heading), heading=heading)


def hand_built(features, ego_speed=EGO_SPEED, ego_heading=EGO_HEADING, rows=20):
    """Ego in lane 1 at x = 100, three vehicles, one static obstacle, a NaN row, an absurd row,
    a far-away row, then zero padding."""
    obs = np.zeros((rows, len(features)))
    obs[0] = moving(features, 100.0, 4.0, ego_speed, ego_heading)
    obs[1] = moving(features, 130.0, 4.0, 22.0, 0.0)
    obs[2] = moving(features, 90.0, 8.0, 24.0, 0.05)   # behind, drifting towards lane 2's outer side
    obs[3] = moving(features, 160.0, 0.0, 20.0, 0.0)
    obs[4] = row(features, x=140.0, y=8.0, heading=0.3)  # static obstacle: vx = vy = 0, heading from cos/sin
    obs[5] = moving(features, np.nan, 4.0, 20.0, 0.0)    # NaN position
    obs[6] = moving(features, 1e9, 4.0, 20.0, 0.0)       # absurd
    obs[7] = moving(features, 100.0 + 190.0, 4.0, 20.0, 0.0)  # beyond the perception range (150 m)
    return obs  # rows 8.. are zero padding (presence 0)


def features_of(env):
    return list(env.observation_type.features)


# --- scene parsing ------------------------------------------------------------------------------


def test_ego_state(highway):
    scene, info = scene_from_observation(hand_built(features_of(highway)), highway, PlannerConfig())
    assert scene.ego.x == pytest.approx(100.0)
    assert scene.ego.y == pytest.approx(4.0)
    assert scene.ego.heading == pytest.approx(EGO_HEADING, abs=1e-12)
    assert scene.ego.speed == pytest.approx(EGO_SPEED, abs=1e-9)
    assert scene.ego_lane == 1
    assert info.ego_lane_index == ("0", "1", 1)


def test_ego_speed_is_signed(highway):
    """Reversing: the velocity points against the heading."""
    obs = hand_built(features_of(highway), ego_speed=-3.0, ego_heading=0.0)
    scene, _ = scene_from_observation(obs, highway, PlannerConfig())
    assert scene.ego.speed == pytest.approx(-3.0)
    assert scene.ego.heading == pytest.approx(0.0)


def test_ego_heading_comes_from_cos_sin_beyond_pi(highway):
    f = features_of(highway)
    obs = hand_built(f)
    psi = 2 * np.pi + 0.02  # highway-env never wraps the heading
    obs[0] = moving(f, 100.0, 4.0, 20.0, psi)
    scene, _ = scene_from_observation(obs, highway, PlannerConfig())
    assert np.cos(scene.ego.heading) == pytest.approx(np.cos(psi))
    assert np.sin(scene.ego.heading) == pytest.approx(np.sin(psi))
    assert scene.ego.speed == pytest.approx(20.0)


def test_obstacles_padding_ignored_bad_rows_dropped(highway):
    scene, info = scene_from_observation(hand_built(features_of(highway)), highway, PlannerConfig())
    assert len(scene.obstacles) == 4  # 3 vehicles + the static obstacle
    assert info.dropped == 2          # the NaN row and the absurd row
    assert info.out_of_range == 1
    by_x = {round(o.x): o for o in scene.obstacles}
    assert set(by_x) == {130, 90, 160, 140}
    assert by_x[130].heading == pytest.approx(0.0)
    assert by_x[90].heading == pytest.approx(0.05)
    assert by_x[90].vx == pytest.approx(24.0 * np.cos(0.05))
    static = by_x[140]
    assert static.heading == pytest.approx(0.3)  # from cos_h / sin_h, not from the zero velocity
    assert static.vx == 0.0 and static.vy == 0.0
    for ob in scene.obstacles:
        assert np.isfinite([ob.x, ob.y, ob.vx, ob.vy, ob.heading]).all()


def test_lanes_from_the_road_network(highway):
    scene, info = scene_from_observation(hand_built(features_of(highway)), highway, PlannerConfig())
    n_lanes = highway.config["lanes_count"]
    assert n_lanes == 3
    assert len(scene.lanes) == n_lanes
    assert [lane.id for lane in scene.lanes] == [0, 1, 2]
    assert info.lane_indices == {i: ("0", "1", i) for i in range(n_lanes)}
    for lane in scene.lanes:
        assert lane.width == pytest.approx(4.0)
        assert lane.center.ndim == 2 and lane.center.shape[1] == 2
        np.testing.assert_allclose(lane.center[:, 1], 4.0 * lane.id, atol=1e-9)
        assert lane.center[0, 0] < scene.ego.x - 20.0      # reaches behind the ego
        assert lane.center[-1, 0] > scene.ego.x + 150.0    # and well over the horizon's reach ahead
        assert np.all(np.diff(lane.center[:, 0]) > 0)
        assert lane.speed_limit == pytest.approx(30.0)
        assert lane.ends_after is None


def test_desired_speed_from_speed_limit_or_config(highway):
    obs = hand_built(features_of(highway))
    scene, _ = scene_from_observation(obs, highway, PlannerConfig())
    assert scene.desired_speed == pytest.approx(30.0)
    cfg = PlannerConfig.from_dict({"behaviour": {"desired_speed": 22.0}})
    assert scene_from_observation(obs, highway, cfg)[0].desired_speed == pytest.approx(22.0)
    cfg = PlannerConfig.from_dict({"behaviour": {"speed_limit_factor": 0.9}})
    assert scene_from_observation(obs, highway, cfg)[0].desired_speed == pytest.approx(27.0)


def test_lane_following_prediction(highway):
    cfg = PlannerConfig.from_dict({"horizon": 12})
    scene, _ = scene_from_observation(hand_built(features_of(highway)), highway, cfg)
    by_x = {round(o.x): o for o in scene.obstacles}
    ahead = by_x[130]
    traj = ahead.trajectory
    assert traj is not None and traj.shape == (cfg.horizon + 1, 3)
    assert np.all(np.isfinite(traj))
    np.testing.assert_allclose(traj[0, :2], [130.0, 4.0], atol=1e-9)
    np.testing.assert_allclose(np.diff(traj[:, 0]), 22.0 * cfg.dt, atol=1e-9)  # along the lane at its speed
    np.testing.assert_allclose(traj[:, 1], 4.0, atol=1e-9)
    np.testing.assert_allclose(traj[:, 2], 0.0, atol=1e-12)
    # the drifting car: its lateral speed lasts lateral_prediction_time, then it keeps its offset
    drift = by_x[90].trajectory
    lat_time = cfg.behaviour.lateral_prediction_time
    k_end = int(round(lat_time / cfg.dt))
    np.testing.assert_allclose(drift[k_end, 1] - 8.0, 24.0 * np.sin(0.05) * lat_time, atol=1e-9)
    np.testing.assert_allclose(drift[k_end:, 1], drift[k_end, 1], atol=1e-9)
    assert by_x[140].trajectory is None  # a static obstacle is not predicted along a lane
    assert scene.horizon == cfg.horizon and scene.dt == cfg.dt


def test_a_vehicle_backing_up_is_predicted_at_constant_velocity(highway):
    """highway-env's drivers back up (its IDM overshoots a target speed of 0): one whose velocity points against its
    heading moves on as it moves now, not forwards along its lane."""
    features = features_of(highway)
    obs = hand_built(features)
    obs[1] = row(features, x=130.0, y=4.0, vx=-3.0, vy=0.0, heading=0.0)  # facing +x, moving -x
    scene, _ = scene_from_observation(obs, highway, PlannerConfig())
    backing = next(o for o in scene.obstacles if round(o.x) == 130)
    assert backing.trajectory is None and backing.vx == -3.0
    assert next(o for o in scene.obstacles if round(o.x) == 160).trajectory is not None  # forwards: along its lane


def test_constant_velocity_prediction_has_no_trajectories(highway):
    cfg = PlannerConfig.from_dict({"behaviour": {"prediction": "constant_velocity"}})
    scene, _ = scene_from_observation(hand_built(features_of(highway)), highway, cfg)
    assert len(scene.obstacles) == 4
    assert all(o.trajectory is None for o in scene.obstacles)


def test_real_observation_parses(highway):
    """The env's own reset observation: ego state equals the simulator's vehicle."""
    obs = highway.observation_type.observe()
    scene, info = scene_from_observation(obs, highway, PlannerConfig())
    ego = highway.vehicle
    assert scene.ego.x == pytest.approx(ego.position[0])
    assert scene.ego.y == pytest.approx(ego.position[1])
    assert scene.ego.speed == pytest.approx(ego.speed)
    assert info.ego_lane_index == tuple(ego.lane_index)
    assert info.dropped == 0
    n_present = int(np.sum(obs[1:, features_of(highway).index("presence")] > 0.5))
    assert len(scene.obstacles) + info.out_of_range == n_present


@pytest.mark.parametrize("column", ["x", "y", "vx", "cos_h"])
def test_nan_ego_row_raises(highway, column):
    f = features_of(highway)
    obs = hand_built(f)
    obs[0, f.index(column)] = np.nan
    with pytest.raises(ObservationError):
        scene_from_observation(obs, highway, PlannerConfig())


def test_absent_or_absurd_ego_raises(highway):
    f = features_of(highway)
    obs = hand_built(f)
    obs[0, f.index("presence")] = 0.0
    with pytest.raises(ObservationError):
        scene_from_observation(obs, highway, PlannerConfig())
    obs = hand_built(f)
    obs[0, f.index("x")] = 1e9
    with pytest.raises(ObservationError):
        scene_from_observation(obs, highway, PlannerConfig())


@pytest.mark.parametrize("shape", ["drop_column", "flat", "empty", "3d"])
def test_wrong_shaped_observation_raises(highway, shape):
    obs = hand_built(features_of(highway))
    bad = {"drop_column": obs[:, :-1], "flat": obs.ravel(), "empty": obs[:0], "3d": obs[None]}[shape]
    with pytest.raises(ObservationError, match="shape"):
        scene_from_observation(bad, highway, PlannerConfig())


# --- road.py -----------------------------------------------------------------------------------


def _distance_to_closest_lane_centre(network, point):
    return min(abs(lane.local_coordinates(point)[1]) for lane in network.lanes_list()
               if -1e-6 <= lane.local_coordinates(point)[0] <= lane.length + 1e-6)


@pytest.mark.parametrize("lane_id", [0, 1])
def test_lane_geometry_follows_racetrack_successions(racetrack, lane_id):
    network = racetrack.road.network
    index = ("a", "b", lane_id)
    lane = network.get_lane(index)
    anchor = lane.position(40.0, 0.0)  # 18 m before the straight ends in the first curve
    ahead, behind = 150.0, 30.0
    geo = lane_geometry(network, index, anchor, behind=behind, ahead=ahead)
    assert not geo.ends  # a closed track
    assert geo.width == pytest.approx(lane.width_at(40.0))
    assert geo.s_anchor == pytest.approx(behind, abs=0.5)
    assert geo.length_ahead == pytest.approx(ahead, rel=0.02)
    for p in geo.center:
        assert _distance_to_closest_lane_centre(network, p) < 0.05
    steps = np.hypot(*np.diff(geo.center, axis=0).T)
    assert steps.max() < 2.5  # no jumps (highway-env's racetrack lanes join within ~0.5 m)
    # it goes through the successors: b->c (curve), c->d, d->e (curve) on the same lane id
    roads = {tuple(network.get_closest_lane_index(p, None)[:2]) for p in geo.center}
    assert {("a", "b"), ("b", "c"), ("c", "d"), ("d", "e")} <= roads


def test_lane_geometry_straight_highway_lane_ends_at_window(highway):
    network = highway.road.network
    geo = lane_geometry(network, ("0", "1", 2), [100.0, 8.3], behind=20.0, ahead=100.0)
    assert not geo.ends
    np.testing.assert_allclose(geo.center[:, 1], 8.0)
    assert geo.center[0, 0] == pytest.approx(80.0)
    assert geo.center[-1, 0] == pytest.approx(200.0)
    assert geo.length_ahead == pytest.approx(100.0)


def test_lane_geometry_reports_the_end_of_the_road(highway):
    network = highway.road.network
    lane = network.get_lane(("0", "1", 0))
    geo = lane_geometry(network, ("0", "1", 0), lane.position(lane.length - 30.0, 0.0), behind=10.0, ahead=100.0)
    assert geo.ends
    assert geo.length_ahead == pytest.approx(30.0, abs=1e-6)


def test_lane_geometry_merge_lane_ends():
    env = make_env("merge-v0")
    env.reset(seed=0)
    network = env.unwrapped.road.network
    index = ("b", "c", 2)
    lane = network.get_lane(index)
    geo = lane_geometry(network, index, lane.position(10.0, 0.0), behind=30.0, ahead=200.0)
    assert geo.ends
    assert geo.length_ahead == pytest.approx(lane.length - 10.0, abs=0.5)
    np.testing.assert_allclose(geo.center[-1], lane.position(lane.length, 0.0), atol=1e-6)
    assert np.hypot(*np.diff(geo.center, axis=0).T).max() < 2.5  # no jump across into ('c', 'd', 1)
    # the main road's lanes go on
    assert not lane_geometry(network, ("b", "c", 1), [240.0, 4.0], behind=30.0, ahead=200.0).ends
    # in a scene: the merge lane carries how far ahead of the ego it ends, the others none
    base = env.unwrapped
    f = features_of(base)
    obs = np.zeros((5, len(f)))
    obs[0] = moving(f, 250.0, 4.0, 20.0, 0.0)  # ego on ('b', 'c', 1), 60 m before the merge lane ends at x = 310
    scene, info = scene_from_observation(obs, base, PlannerConfig())
    env.close()
    assert info.ego_lane_index == ("b", "c", 1)
    lanes = {lane.id: lane for lane in scene.lanes}
    assert set(lanes) == {0, 1, 2}
    assert lanes[2].ends_after == pytest.approx(60.0, abs=2.0)
    assert lanes[0].ends_after is None and lanes[1].ends_after is None


def test_follow_lane_advances_along_a_circular_lane(racetrack):
    from highway_env.road.lane import CircularLane

    network = racetrack.road.network
    index = ("b", "c", 0)
    lane = network.get_lane(index)
    assert isinstance(lane, CircularLane)
    speed, dt, horizon = 10.0, 0.1, 20  # 20 m, within the 31.8 m lane
    start = lane.position(2.0, 0.0)
    centers, headings = follow_lane(network, index, start, lane.heading_at(2.0), speed, horizon, dt, 1.0)
    assert centers.shape == (horizon + 1, 2) and headings.shape == (horizon + 1,)
    s = np.array([lane.local_coordinates(c)[0] for c in centers])
    r = np.array([lane.local_coordinates(c)[1] for c in centers])
    # arc length per step = v dt (the prediction interpolates 2 m lane samples: a few cm on a 20 m radius)
    np.testing.assert_allclose(np.diff(s), speed * dt, rtol=0.01)
    np.testing.assert_allclose(np.hypot(*np.diff(centers, axis=0).T), speed * dt, rtol=0.02)
    assert s[-1] - s[0] == pytest.approx(speed * dt * horizon, rel=1e-3)
    np.testing.assert_allclose(r, 0.0, atol=0.05)  # on the lane's centre
    lane_headings = np.array([lane.heading_at(si) for si in s])
    np.testing.assert_allclose(np.cos(headings), np.cos(lane_headings), atol=1e-3)
    np.testing.assert_allclose(np.sin(headings), np.sin(lane_headings), atol=1e-3)
    # the heading turns with the circle: v dt / R per step
    np.testing.assert_allclose(np.abs(np.diff(np.unwrap(headings))), speed * dt / lane.radius, rtol=0.02)


def test_follow_lane_lateral_drift_then_hold(racetrack):
    network = racetrack.road.network
    index = ("a", "b", 0)  # straight
    lane = network.get_lane(index)
    rel, speed, dt, lat_time = 0.1, 10.0, 0.2, 1.0
    centers, headings = follow_lane(network, index, lane.position(5.0, 0.5), lane.heading_at(5.0) + rel,
                                    speed, 10, dt, lat_time)
    r = np.array([lane.local_coordinates(c)[1] for c in centers])
    s = np.array([lane.local_coordinates(c)[0] for c in centers])
    k = int(round(lat_time / dt))
    np.testing.assert_allclose(r[:k + 1], 0.5 + speed * np.sin(rel) * dt * np.arange(k + 1), atol=1e-6)
    np.testing.assert_allclose(r[k:], r[k], atol=1e-6)
    np.testing.assert_allclose(np.diff(s), speed * np.cos(rel) * dt, atol=1e-6)
    np.testing.assert_allclose(headings, lane.heading_at(5.0), atol=1e-9)  # the lane's heading


def test_follow_lane_continues_into_the_successor(racetrack):
    network = racetrack.road.network
    index = ("b", "c", 0)
    lane = network.get_lane(index)
    centers, _ = follow_lane(network, index, lane.position(lane.length - 5.0, 0.0),
                             lane.heading_at(lane.length - 5.0), 10.0, 10, 0.2, 1.0)
    last = network.get_closest_lane_index(centers[-1], None)
    assert tuple(last[:2]) == ("d", "e")  # 15 m on: through c->d (10 m) into d->e
    assert _distance_to_closest_lane_centre(network, centers[-1]) < 0.05
