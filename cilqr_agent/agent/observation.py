"""From a highway-env observation (and the env's road network) to a planning :class:`Scene`.

Rows of the ``Kinematics`` observation (absolute, SI units) hold the ego (row 0) and the other
vehicles; columns follow ``env.unwrapped.observation_type.features``. Rows with ``presence = 0`` are
padding. Static obstacles have no heading (NaN) but finite ``cos_h`` / ``sin_h``.

Two kinds of bad input, treated apart:

* structural (the env is configured wrong): an observation that is not a ``(vehicles, features)`` numeric
  array, or an env whose observation lacks the features the agent reads or is normalised / relative. These
  raise :class:`ObservationError` (:func:`observation_features`, :func:`read_rows`), and the policy lets them
  through whatever ``behaviour.strict`` says: no step can be planned on such an env.
* data faults (one step's values): a row with a non-finite position or speed, or an absurd value, is left
  out and counted (``SceneInfo.dropped``); an unusable ego row raises :class:`ObservationError`, which the
  policy answers with its fallback (braking) unless strict.

Lanes come from the road network, not from the observation: the ego's road's lanes (in their id
order across the road), each as a centre polyline over the horizon's reach that follows lane
successions (racetrack segments, the merge ramp). Vehicle sizes are highway-env's defaults
(the observation has none).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..config import PlannerConfig
from ..core.reference import frenet_on_polyline
from ..errors import ObservationError
from ..planning.planner import REFERENCE_BEHIND, reference_reach
from ..planning.scene import DEFAULT_WIDTH, EgoState, Lane, ObstacleState, Scene
from ..planning.snapshot import MAX_COORDINATE, MAX_SPEED
from .environment import REQUIRED_FEATURES
from .drivable import DrivableArea
from .road import LaneSampler, follow_lanes_branching, lane_geometry
from .route import Navigator

# The lanes' centres are read over the planner's reference window (planner.reference_reach) and a bit more,
# so that the reference fitted on them lies inside what was read.
LANE_MARGIN_BEHIND = 10.0  # [m] before the reference's start (REFERENCE_BEHIND behind the ego)
LANE_MARGIN_AHEAD = 20.0   # [m] beyond the reference's reach
ONCOMING_TOLERANCE = 1.0   # [m] a lane whose ends are this close to the reverse road's lane's is that lane
SEAM_TOLERANCE = 0.01      # [m] adjacent lanes whose edges part by more than this leave a strip that is off the road
DEAD_END_PROBES = (6.0, 9.0)  # [m] beyond the ego lane's end: road at either point (another lane) and it goes on
                              # (highway-env has a car on a lane up to a car's length, 5 m, beyond its ends)
DEAD_END_MARGIN = 10.0        # [m] a dead end is a stop line once it is this much nearer than comfortable braking
DEAD_END_RAMP_TIME = 0.5      # [s] ... plus the ego's speed times this (the braking's jerk-limited build-up)
DEAD_END_ALONG = 5.0          # [m] lanes beside the ego's that end no more than this beyond its end end with it
DEAD_END_BRAKING = 0.7        # towards a dead end the desired speed is one this share of comfortable braking stops


@dataclass
class SceneInfo:
    """What building the scene saw besides the scene itself."""

    lane_indices: dict[int, tuple] = field(default_factory=dict)  # scene lane id -> highway-env lane index
    ego_lane_index: tuple | None = None
    route: object | None = None  # the ego's route (cilqr_agent.agent.route.Route), None: it follows the road
    dropped: int = 0            # rows left out for non-finite or absurd values
    out_of_range: int = 0       # rows beyond the perception range


def observation_features(env, observation_type=None) -> list[str]:
    """The features of the (unwrapped) ``env``'s ``Kinematics`` observation (or of ``observation_type``, an
    observer of the env's that the policy reads instead), in column order.

    Raises:
        ObservationError: they lack one the agent reads, or the observation is normalised or relative.
    """
    obs_type = env.observation_type if observation_type is None else observation_type
    features = list(getattr(obs_type, "features", None) or [])
    missing = [name for name in REQUIRED_FEATURES if name not in features]
    if missing:
        raise ObservationError(f"the env's observation features {features} lack {missing}; the agent reads "
                               f"{list(REQUIRED_FEATURES)}: make the env with cilqr_agent.make_env, or add them to "
                               "its observation.features")
    if getattr(obs_type, "normalize", False) or not getattr(obs_type, "absolute", True):
        raise ObservationError(f"the env's observation has normalize={getattr(obs_type, 'normalize', None)!r}, "
                               f"absolute={getattr(obs_type, 'absolute', None)!r}; the agent reads absolute SI values "
                               "(normalize=False, absolute=True): make the env with cilqr_agent.make_env")
    return features


def read_rows(obs, features) -> np.ndarray:
    """The observation as a float array ``(V, F)``, checked against the feature list (a structural
    :class:`ObservationError` otherwise)."""
    try:
        arr = np.asarray(obs, dtype=np.float64)
    except (TypeError, ValueError):
        raise ObservationError(f"observation of type {type(obs).__name__} is not a numeric array; expected "
                               f"(vehicles, {len(features)}) floats for features {list(features)}") from None
    if arr.ndim != 2 or arr.shape[1] != len(features) or arr.shape[0] < 1:
        raise ObservationError(f"observation has shape {arr.shape}; expected (vehicles, {len(features)}) for "
                               f"features {list(features)} (is the env made with cilqr_agent.make_env?)")
    return arr


def desired_speed(behaviour, speed_limit: float | None) -> float:
    """The speed the agent aims for [m/s]: ``behaviour.desired_speed`` when set, else
    ``speed_limit_factor`` times the ego lane's ``speed_limit`` (``default_speed_limit`` if it has none)."""
    if behaviour.desired_speed is not None:
        return float(behaviour.desired_speed)
    return float(behaviour.speed_limit_factor * (speed_limit if speed_limit else behaviour.default_speed_limit))


def scene_from_observation(obs, env, config: PlannerConfig, previous_action=None,
                           observation_type=None, navigator: Navigator | None = None) -> tuple[Scene, SceneInfo]:
    """Build the planning scene of one step.

    Args:
        obs: the ``Kinematics`` observation ``(V, F)``.
        env: the (unwrapped) highway-env environment, for its road network and features.
        config: planner config (horizon, dt, behaviour).
        previous_action: the ``[a, u2]`` control applied at the previous step, or None.
        observation_type: the observer of the env's that produced ``obs``; None: the env's own.
        navigator: keeps where the ego is going (:class:`~cilqr_agent.agent.route.Navigator`): the lanes follow
            its route through junctions and say how many lane changes it still needs; None: the road is followed.

    Raises:
        ObservationError: structural (see :func:`observation_features`, :func:`read_rows`), or the ego row
            is not present, not finite or absurd (a data fault).
    """
    features = observation_features(env, observation_type)
    rows = read_rows(obs, features)
    col = {name: features.index(name) for name in ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")}
    info = SceneInfo()
    ego_row = rows[0]
    ego_values = ego_row[[col["x"], col["y"], col["vx"], col["vy"], col["cos_h"], col["sin_h"]]]
    if ego_row[col["presence"]] < 0.5 or not np.all(np.isfinite(ego_values)) or not _sane(ego_row, col):
        raise ObservationError(f"the ego row {ego_row.tolist()} is absent, not finite or absurd")
    heading = float(np.arctan2(ego_row[col["sin_h"]], ego_row[col["cos_h"]]))
    # Signed speed: the velocity along the heading (highway-env's vx, vy ignore the slip angle).
    speed = float(ego_row[col["vx"]] * np.cos(heading) + ego_row[col["vy"]] * np.sin(heading))
    ego = EgoState(x=float(ego_row[col["x"]]), y=float(ego_row[col["y"]]), heading=heading, speed=speed)
    ego_xy = np.array([ego.x, ego.y])

    network = env.road.network
    sampler = LaneSampler.of(network)
    ego_index = tuple(sampler.closest_lanes([ego_xy], [heading])[0])
    route = None
    if navigator is not None:
        ego_index = tuple(navigator.locate(network, ego_xy, ego_index))
        route = info.route = navigator.route_for(env, ego_index)
    info.ego_lane_index = ego_index
    beh = config.behaviour
    lanes = []
    geometries = {}  # lane id -> its window
    speed_limit = None
    joined = False  # some lane in the window is bridged across lanes that do not meet, or ends
    reach = reference_reach(max(speed, 0.0), beh.desired_speed or 0.0, config) + LANE_MARGIN_AHEAD
    for index in network.all_side_lanes(ego_index):
        geo = lane_geometry(network, index, ego_xy, behind=REFERENCE_BEHIND + LANE_MARGIN_BEHIND, ahead=reach,
                            route=route)
        lane_id = int(index[2])
        changes, side = navigator.lane_changes(index) if route is not None else (0, 0)
        lanes.append(Lane(id=lane_id, center=geo.center, width=geo.width, speed_limit=geo.speed_limit,
                          ends_after=geo.length_ahead if geo.ends else None, route_changes=changes,
                          route_side=side))
        info.lane_indices[lane_id] = tuple(index)
        geometries[lane_id] = geo
        joined = joined or geo.bridged or geo.ends
        if tuple(index) == ego_index:
            speed_limit = geo.speed_limit
    desired = desired_speed(beh, speed_limit)
    lanes, escape_lanes = _without_oncoming(lanes, network, ego_index)
    lanes = _mind_the_seams(lanes, int(ego_index[2]), ego_xy)

    # The other rows' checks at once; the loop below visits only the vehicles kept.
    others = rows[1:]
    presence = others[:, col["presence"]]
    values = others[:, [col["x"], col["y"], col["vx"], col["vy"]]]
    listed = ~np.isfinite(presence) | (presence >= 0.5)   # a non-finite presence is a fault, not padding
    usable = np.isfinite(presence) & np.all(np.isfinite(values), axis=1) & _sane(others, col)
    in_range = np.hypot(values[:, 0] - ego_xy[0], values[:, 1] - ego_xy[1]) <= beh.perception_range
    info.dropped += int(np.count_nonzero(listed & ~usable))
    info.out_of_range += int(np.count_nonzero(listed & usable & ~in_range))
    kept = np.flatnonzero(listed & usable & in_range)
    ob_headings = [_heading(others[i], col) for i in kept]
    ob_speeds = np.hypot(values[kept, 2], values[kept, 3])
    # highway-env's drivers back up (its IDM, told to yield, overshoots a target speed of 0: down to -40 m/s), and
    # steer while they do: one predicted forwards along its lane drives away from what it backs into.
    backing = values[kept, 2] * np.cos(ob_headings) + values[kept, 3] * np.sin(ob_headings) < 0.0
    # Lane-following predictions for the vehicles moving forwards, all at once (the others keep constant velocity,
    # a vehicle backing up too). A vehicle that can go several ways at a junction is one obstacle per way
    # (beh.prediction_branches at most).
    predicted = [n for n in range(len(kept))
                 if beh.prediction == "lane_following" and ob_speeds[n] > 0.5 and not backing[n]]
    paths, owners = follow_lanes_branching(
        network, sampler.closest_lanes(values[kept[predicted], :2], [ob_headings[n] for n in predicted]),
        [values[kept[n], :2] for n in predicted], [ob_headings[n] for n in predicted], ob_speeds[predicted],
        config.horizon, config.dt, beh.lateral_prediction_time, branches=beh.prediction_branches)
    ways: dict[int, list] = {}
    for path, owner in zip(paths, owners):
        ways.setdefault(predicted[owner], []).append(path)
    obstacles = [ObstacleState(x=float(values[i, 0]), y=float(values[i, 1]), vx=float(values[i, 2]),
                               vy=float(values[i, 3]), heading=ob_headings[n], trajectory=trajectory)
                 for n, i in enumerate(kept) for trajectory in ways.get(n, [None])]
    scene = Scene(ego=ego, obstacles=tuple(obstacles), lanes=tuple(lanes), ego_lane=int(ego_index[2]),
                  desired_speed=float(desired), dt=config.dt, horizon=config.horizon,
                  previous_action=None if previous_action is None else np.asarray(previous_action, dtype=float),
                  # Only where some lane is bridged or ends can the road differ from the lanes' strips.
                  drivable=DrivableArea.of(network).around([lane.center for lane in lanes + escape_lanes])
                  if joined else None, escape_lanes=tuple(escape_lanes))
    if route is not None:
        line = navigator.yield_line(network, ego_index, within=reach)
        if line is not None:
            scene = dataclasses.replace(scene, yield_point=line.point)
    if scene.yield_point is None:
        end = _dead_end(scene.drivable, [geometries[lane.id] for lane in lanes], geometries[int(ego_index[2])])
        if end is not None:
            scene = _stopping_at(scene, *end, config)
    return scene, info


def _stopping_at(scene: Scene, end: np.ndarray, ahead: float, config: PlannerConfig) -> Scene:
    """The scene with a dead end ``ahead`` metres ahead of the ego's centre, at ``end``: its desired speed no more than
    braking at ``DEAD_END_BRAKING`` of the comfort limit stops it from (the horizon is shorter than a stop from
    highway speeds: the plan must not learn of it too late to brake comfortably), and the end a stop line
    (``Scene.stop_point``) once comfortable braking must begin."""
    comfort = -config.comfort.acceleration[0]
    room = max(ahead - 0.5 * scene.ego.length - config.safety.standstill_gap, 0.0)
    desired = min(scene.desired_speed, float(np.sqrt(2.0 * DEAD_END_BRAKING * comfort * room)))
    speed = max(scene.ego.speed, 0.0)
    braking = speed**2 / (2.0 * comfort) + DEAD_END_RAMP_TIME * speed + DEAD_END_MARGIN
    return dataclasses.replace(scene, desired_speed=desired, stop_point=end if ahead <= braking else None)


def _dead_end(drivable, geometries, ego_geometry) -> tuple[np.ndarray, float] | None:
    """Where the road ends ahead of the ego and how far ahead of its centre [m], or None. The road ends where every
    lane the ego may drive in ends with the ego's (``geometries``, the windows of the scene's lanes) and the road's
    area around them (``drivable``, the scene's grid) goes on nowhere beyond it (two-way-v0's road stops at 800 m);
    a lane that ends beside one going on (merge-v0's ramp) is a lane to leave, not a dead end."""
    if not ego_geometry.ends or drivable is None:  # (a lane that ends always gives the scene its grid)
        return None
    ahead = ego_geometry.length_ahead
    if not all(geo.ends and geo.length_ahead <= ahead + DEAD_END_ALONG for geo in geometries):
        return None
    center = ego_geometry.center
    end = center[-1]
    direction = end - center[-2]
    direction = direction / max(float(np.hypot(*direction)), 1e-9)
    probes = end[None, :] + np.asarray(DEAD_END_PROBES)[:, None] * direction[None, :]
    if drivable.drivable(probes).any():  # (the grid reaches drivable.WINDOW_MARGIN, 15 m, past the lanes' ends)
        return None
    return np.array(end, dtype=float), ahead


def _without_oncoming(lanes: list[Lane], network, ego_index) -> tuple[list[Lane], list[Lane]]:
    """The lanes without those beside the ego's that the oncoming traffic drives in, and those: two-way-v0's
    passing lane is also the lane of the road back, whose vehicles come head on at both speeds' sum. The ego does
    not pull out into it to overtake (highway-env's oncoming drivers do not give way); only a plan at the
    vehicle's limits may swerve into it (``Scene.escape_lanes``), around a crash ahead that braking cannot stop
    short of. An ego that is in such a lane has its way back as a lane change its route needs now."""
    _from, to, _ = ego_index
    back = network.graph.get(to, {}).get(_from, [])
    if not back:
        return lanes, []

    def oncoming(i: int) -> bool:
        lane = network.get_lane((_from, to, i))
        start, end = lane.position(0.0, 0.0), lane.position(lane.length, 0.0)
        return any(np.hypot(*(other.position(0.0, 0.0) - end)) < ONCOMING_TOLERANCE
                   and np.hypot(*(other.position(other.length, 0.0) - start)) < ONCOMING_TOLERANCE for other in back)

    ego_id = int(ego_index[2])
    against = {lane.id for lane in lanes if oncoming(lane.id)}
    kept = [lane for lane in lanes if lane.id == ego_id or lane.id not in against]
    if ego_id in against:
        way_back = [lane.id for lane in kept if lane.id not in against]
        if way_back:
            side = 1 if min(way_back, key=lambda i: abs(i - ego_id)) > ego_id else -1
            kept = [dataclasses.replace(lane, route_changes=max(lane.route_changes, 1), route_side=side)
                    if lane.id == ego_id else lane for lane in kept]
    return kept, [lane for lane in lanes if lane.id != ego_id and lane.id in against]


def _mind_the_seams(lanes: list[Lane], ego_lane: int, ego_xy) -> list[Lane]:
    """The lanes without those beside the ego's whose edges part from its own anywhere from the reference's
    start on: highway-env counts the strip between as off the road (and ends some episodes there), so near
    such a seam the ego keeps to its own lane, neither changing lanes nor cutting across the strip. A lane the ego
    is partly in stays (mid lane change, the polylines of concentric bends part by a few centimetres, which
    would otherwise leave it outside its only lane's edges, unable to plan)."""
    own = next((lane for lane in lanes if lane.id == ego_lane), None)
    if own is None:
        return lanes
    (s_ego,), _ = frenet_on_polyline(own.center, np.asarray(ego_xy, dtype=float)[None])
    kept = []
    for lane in lanes:
        (_,), (d_ego,) = frenet_on_polyline(lane.center, np.asarray(ego_xy, dtype=float)[None])
        straddled = abs(d_ego) < 0.5 * (lane.width + DEFAULT_WIDTH)  # the ego is partly in it: it stays road
        if lane.id != ego_lane and not straddled:
            s, d = frenet_on_polyline(own.center, lane.center)
            apart = np.abs(d) - 0.5 * (own.width + lane.width)
            beside = (s > s_ego - REFERENCE_BEHIND) & (np.abs(d) < own.width + lane.width)
            if np.any(beside & (apart > SEAM_TOLERANCE)):
                continue
        kept.append(lane)
    return kept


def _heading(row, col) -> float:
    c, s = row[col["cos_h"]], row[col["sin_h"]]
    if np.isfinite(c) and np.isfinite(s) and c * c + s * s > 1e-12:
        return float(np.arctan2(s, c))
    vx, vy = row[col["vx"]], row[col["vy"]]
    return float(np.arctan2(vy, vx)) if vx * vx + vy * vy > 1e-12 else 0.0


def _sane(rows, col):
    """Whether the values of a row ``(F,)`` (or of each of rows ``(V, F)``) lie in the snapshot format's ranges: a
    scene built here must be a valid snapshot too."""
    rows = np.asarray(rows)
    return ((np.abs(rows[..., col["x"]]) < MAX_COORDINATE) & (np.abs(rows[..., col["y"]]) < MAX_COORDINATE)
            & (np.hypot(rows[..., col["vx"]], rows[..., col["vy"]]) < MAX_SPEED))
