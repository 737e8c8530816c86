"""The traffic of one lane as the ego sees it: its leader over the horizon, its follower, and whether a lane
change into it is courteous to that follower.

Positions along a lane are Frenet coordinates on its centre polyline: ``s`` the arc length [m] and ``d`` the
signed offset to the left [m]. A vehicle is *in* a lane when its centre lies within half the lane's width
(plus ``LEADER_MARGIN``, for one drifting in) of the centre line.

Courtesy follows MOBIL's safety criterion, with the follower modelled as the IDM driver highway-env's traffic
is: at the first planned step at which the ego is in the follower's lane, the follower's IDM acceleration
behind the ego must stay above ``-max_deceleration`` and its time gap to the ego above the headway floor.
From then on the follower reacts to the ego, so later steps are not judged against a follower that would
drive on blind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.reference import frenet_on_polyline

# highway-env's IDM driver (its IDMVehicle's constants), used to tell how hard a follower would brake.
IDM_COMFORT_ACCELERATION = 3.0    # [m/s^2] a
IDM_COMFORT_DECELERATION = 5.0    # [m/s^2] b
IDM_DISTANCE_WANTED = 10.0        # [m] jam distance, centre to centre (5 m plus a car length)
IDM_TIME_WANTED = 1.5             # [s] desired time gap
IN_LANE_MARGIN = 1.0              # [m] the follower reacts to the ego once its centre is this close to the lane
DEPARTURE_TIME = 1.0              # [s] a vehicle predicted to leave the lane leads it this long still
ALONG_TOLERANCE = 5.0             # [m] a vehicle's arc length along the lane may drift from its path by this ...
ALONG_FRACTION = 0.2              # ... plus this fraction of the path
LEADER_MARGIN = 0.75              # [m] a vehicle drifting this far beyond the lane's half width still leads it



@dataclass(frozen=True)
class LaneTraffic:
    """The vehicles of one lane around the ego.

    Attributes:
        leader: ``(N+1,)`` index into the obstacles of the vehicle ahead in the lane at each step, -1 where
            none; only vehicles whose centre is ahead of the ego's at the start qualify.
        follower: index of the nearest vehicle behind the ego in the lane at the start, or None.
        s: ``(N+1, J)`` the obstacles' arc lengths along the lane [m]; d: ``(N+1, J)`` their offsets [m].
        s_ego: the ego's arc length at the start [m].
    """

    leader: np.ndarray
    follower: int | None
    s: np.ndarray
    d: np.ndarray
    s_ego: float


def lane_traffic(center: np.ndarray, width: float, ego_xy, obstacle_centers: np.ndarray, dt: float) -> LaneTraffic:
    """The leader at each step and the follower of the lane with centre ``center`` and ``width`` [m].

    Args:
        ego_xy: ``(2,)`` the ego's position at the start [m].
        obstacle_centers: ``(N+1, J, 2)`` the obstacles' predicted centres [m].
        dt: the step between predictions [s].
    """
    centers = np.asarray(obstacle_centers, dtype=np.float64)
    steps, J = centers.shape[:2]
    (s_ego,), _ = frenet_on_polyline(center, np.asarray(ego_xy, dtype=np.float64)[None])
    if J == 0:
        empty = np.zeros((steps, 0))
        return LaneTraffic(np.full(steps, -1), None, empty, empty, float(s_ego))
    s, d = frenet_on_polyline(center, centers)
    inside = np.abs(d) < width / 2 + LEADER_MARGIN
    # A vehicle in the lane now still leads it for DEPARTURE_TIME while it is predicted to leave: it has not
    # left yet, and a lane change of its own may be called off.
    departing = np.arange(steps) < max(1, int(round(DEPARTURE_TIME / dt)))
    inside |= departing[:, None] & inside[0][None, :]
    ahead_at_start = s[0] > s_ego
    # A prediction whose arc length along the lane jumps (it projects onto another part of a winding lane,
    # e.g. across a racetrack's infield) is not a vehicle moving along the lane.
    driven = np.concatenate([np.zeros((1, J)), np.cumsum(np.hypot(*np.diff(centers, axis=0).transpose(2, 0, 1)), axis=0)])
    along = np.abs((s - s[0][None, :]) - driven) <= ALONG_TOLERANCE + ALONG_FRACTION * driven
    candidates = np.where(inside & along & ahead_at_start[None, :] & (s > s_ego), s, np.inf)
    leader = np.where(np.isfinite(candidates).any(axis=1), np.argmin(candidates, axis=1), -1)
    behind = inside[0] & ~ahead_at_start
    follower = int(np.argmax(np.where(behind, s[0], -np.inf))) if behind.any() else None
    return LaneTraffic(leader, follower, s, d, float(s_ego))


def idm_acceleration(speed: float, gap: float, closing_speed: float) -> float:
    """The interaction term of highway-env's IDM [m/s^2]: how a driver at ``speed`` [m/s] reacts to a vehicle
    ``gap`` metres ahead (centre to centre) that it closes in on at ``closing_speed`` [m/s]. Its free-road term
    is left out: a follower cruising at its own desired speed has none."""
    ab = IDM_COMFORT_ACCELERATION * IDM_COMFORT_DECELERATION
    desired = IDM_DISTANCE_WANTED + speed * IDM_TIME_WANTED + speed * closing_speed / (2.0 * np.sqrt(ab))
    return -IDM_COMFORT_ACCELERATION * (max(desired, 0.0) / max(gap, 1e-3)) ** 2


@dataclass(frozen=True)
class Courtesy:
    """Whether a plan that enters a lane leaves its follower a safe gap."""

    courteous: bool
    follower_deceleration: float   # the braking the follower needs when the ego moves in [m/s^2] (0: none)
    follower_headway: float        # its time gap to the ego then, bumper to bumper [s] (inf: no follower)
    reason: str = ""               # why not, in words


def courtesy(center: np.ndarray, width: float, plan_xy: np.ndarray, plan_speed: np.ndarray,
             traffic: LaneTraffic, follower_speed: float, *, ego_length: float, follower_length: float,
             max_deceleration: float, min_headway: float) -> Courtesy:
    """MOBIL's safety criterion along a plan into the lane (``center``, ``width``).

    Args:
        plan_xy: ``(N+1, 2)`` the ego's planned positions [m]; plan_speed: ``(N+1,)`` its speeds [m/s].
        traffic: :func:`lane_traffic` of the lane; follower_speed: the follower's speed [m/s].
        max_deceleration: the courtesy limit on the follower's braking [m/s^2] (MOBIL's ``b_safe``).
        min_headway: the follower's smallest acceptable time gap to the ego [s].
    """
    if traffic.follower is None:
        return Courtesy(True, 0.0, np.inf)
    s_ego, d_ego = frenet_on_polyline(center, plan_xy)
    entered = np.flatnonzero(np.abs(d_ego) < width / 2 + IN_LANE_MARGIN)
    if not entered.size:
        return Courtesy(True, 0.0, np.inf)
    if entered[0] == 0:
        return Courtesy(True, 0.0, np.inf)  # already in the lane: its follower is reacting to the ego
    # As MOBIL judges it, at the moment of the change: the follower then reacts (it is not predicted on).
    k, j = entered[0], traffic.follower
    gap = s_ego[k] - traffic.s[k, j]                              # centre to centre
    bumper_gap = gap - 0.5 * (ego_length + follower_length)
    headway = float(bumper_gap / follower_speed) if follower_speed > 0.1 else np.inf
    braking = max(0.0, -idm_acceleration(follower_speed, gap, follower_speed - float(plan_speed[k])))
    if bumper_gap <= 0.0:
        return Courtesy(False, braking, 0.0, "lane change deferred: the follower is alongside")
    if braking > max_deceleration:
        return Courtesy(False, braking, headway,
                        f"lane change deferred: gap (the follower would brake {braking:.1f} m/s^2)")
    if headway < min_headway:
        return Courtesy(False, braking, headway,
                        f"lane change deferred: gap (the follower's headway would be {headway:.2f} s)")
    return Courtesy(True, braking, headway)


GAP_ALIGN_TIME = 3.0  # [s] a merging ego closes its distance to the chosen gap over about this long
GAP_SPEED_MARGIN = 3.0  # [m/s] ... driving at most this much slower or faster than the gap moves


def gap_speed(center: np.ndarray, width: float, ego_xy, ego_speed: float, vehicles, *, ego_length: float,
              min_headway: float, standstill_gap: float) -> float | None:
    """The speed [m/s] that brings the ego level with the nearest gap of the lane (``center``, ``width``) into
    which a lane change would leave both the new leader and the new follower their time gap; None when the
    ego is level with one already (or the lane is empty).

    Args:
        vehicles: the obstacles (``x, y, speed, length``) to look among; those in the lane now make its gaps.
        min_headway: the time gap [s] to keep to both, plus ``standstill_gap`` [m].
    """
    if not vehicles:
        return None
    xy = np.array([[v.x, v.y] for v in vehicles], dtype=float)
    s, d = frenet_on_polyline(center, xy)
    inside = np.abs(d) < width / 2 + LEADER_MARGIN
    if not inside.any():
        return None
    (s_ego,), _ = frenet_on_polyline(center, np.asarray(ego_xy, dtype=float)[None])
    order = np.argsort(s[inside])
    s_in = s[inside][order]
    speeds = np.array([v.speed for v in vehicles])[inside][order]
    halves = 0.5 * np.array([v.length for v in vehicles])[inside][order]
    # Where the ego's centre may be in each gap: behind the vehicle ahead by its time gap, ahead of the one
    # behind by that one's; the open ends of the queue are gaps too.
    best = None
    for k in range(len(s_in) + 1):
        front = (s_in[k] - halves[k] - ego_length / 2 - standstill_gap - min_headway * ego_speed
                 if k < len(s_in) else np.inf)
        rear = (s_in[k - 1] + halves[k - 1] + ego_length / 2 + standstill_gap + min_headway * speeds[k - 1]
                if k > 0 else -np.inf)
        if front < rear:
            continue  # too short
        target = min(max(s_ego, rear), front)
        if best is None or abs(target - s_ego) < abs(best[0] - s_ego):
            gap_speed_now = speeds[k - 1] if k > 0 else speeds[k]
            best = (target, gap_speed_now)
    if best is None or abs(best[0] - s_ego) < 1e-9:
        return None
    target, speed = best
    return float(max(0.0, speed + np.clip((target - s_ego) / GAP_ALIGN_TIME, -GAP_SPEED_MARGIN, GAP_SPEED_MARGIN)))

