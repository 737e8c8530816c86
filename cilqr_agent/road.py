"""Reading highway-env's road network: lane centre polylines along lane successions, and the
lane-following prediction of other vehicles.

Lanes are highway-env's ``StraightLane``, ``CircularLane``, ``SineLane`` and ``PolyLane``; they all
offer ``position(s, r)``, ``local_coordinates(xy)``, ``heading_at(s)``, ``width_at(s)``, ``length``
and ``speed_limit``. A lane's successor is the one highway-env's own ``RoadNetwork.next_lane`` picks
without a route (the closest continuation; the same lane id where the lane count does not change).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .reference import locate_on_polyline

LaneIndex = tuple[str, str, int]


def next_lane_index(network, index: LaneIndex) -> LaneIndex | None:
    """The lane that continues ``index``, or None where the road ends."""
    lane = network.get_lane(index)
    nxt = network.next_lane(index, position=lane.position(lane.length, 0.0))
    return None if tuple(nxt) == tuple(index) else tuple(nxt)


def previous_lane_index(network, index: LaneIndex) -> LaneIndex | None:
    """The lane that ``index`` continues (its end is at this lane's start), or None."""
    start = network.get_lane(index).position(0.0, 0.0)
    best, best_dist = None, 0.5  # [m] lanes that join are exactly continuous in highway-env
    for _from, to_dict in network.graph.items():
        lanes = to_dict.get(index[0])
        if not lanes:
            continue
        for i, lane in enumerate(lanes):
            dist = float(np.linalg.norm(lane.position(lane.length, 0.0) - start))
            if dist < best_dist:
                best, best_dist = (_from, index[0], i), dist
    return best


@dataclass(frozen=True)
class LaneGeometry:
    """A lane's centre over a window, following successors.

    Attributes:
        index: highway-env lane index of the lane the window is anchored on.
        center: ``(M, 2)`` centre polyline [m].
        width: lane width at the anchor [m]; speed_limit: [m/s] or None.
        s_anchor: arc length of the anchor position along ``center`` [m].
        length_ahead: how far the lane goes on ahead of the anchor before the road ends (or the
            window's end) [m].
        ends: whether the road ends within the window.
    """

    index: LaneIndex
    center: np.ndarray
    width: float
    speed_limit: float | None
    s_anchor: float
    length_ahead: float
    ends: bool


def lane_geometry(network, index: LaneIndex, position, behind: float, ahead: float,
                  spacing: float = 2.0) -> LaneGeometry:
    """Centre polyline of lane ``index`` from ``behind`` metres before ``position``'s projection to
    ``ahead`` metres after it, through predecessors and successors."""
    lane = network.get_lane(index)
    s0, _ = lane.local_coordinates(np.asarray(position, dtype=float))
    s0 = float(np.clip(s0, 0.0, lane.length))
    points = []
    # Behind: back along this lane, then (once) into its predecessor.
    s_back = s0 - behind
    if s_back < 0.0:
        prev = previous_lane_index(network, index)
        if prev is not None:
            prev_lane = network.get_lane(prev)
            for s in np.arange(max(0.0, prev_lane.length + s_back), prev_lane.length, spacing):
                points.append(prev_lane.position(s, 0.0))
        s_back = 0.0
    for s in np.arange(s_back, s0, spacing):
        points.append(lane.position(s, 0.0))
    # Ahead: along this lane and its successors.
    current_index, current, s, travelled, ends = tuple(index), lane, s0, 0.0, False
    while True:
        points.append(current.position(s, 0.0))
        if travelled >= ahead - 1e-9:
            break
        step = min(spacing, ahead - travelled)
        s_next = s + step
        while s_next > current.length:
            nxt = next_lane_index(network, current_index)
            if nxt is None:
                ends = True
                break
            s_next -= current.length
            current_index, current = nxt, network.get_lane(nxt)
        if ends:  # the road ends: finish at the last lane's end
            points.append(current.position(current.length, 0.0))
            break
        s, travelled = s_next, travelled + step
    center = _dedupe(np.asarray(points, dtype=float))
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(center, axis=0).T))])
    s_anchor, _ = locate_on_polyline(center, lane.position(s0, 0.0))
    return LaneGeometry(index=tuple(index), center=center, width=float(lane.width_at(s0)),
                        speed_limit=getattr(lane, "speed_limit", None), s_anchor=s_anchor,
                        length_ahead=float(cum[-1] - s_anchor), ends=ends)


def follow_lane(network, index: LaneIndex, position, heading: float, speed: float, horizon: int, dt: float,
                lateral_time: float) -> tuple[np.ndarray, np.ndarray]:
    """Lane-following prediction: advance along the lane (and its successors) at constant speed.

    The lateral offset from the lane centre drifts with the vehicle's current lateral speed for
    ``lateral_time`` seconds (a lane change in progress goes on), then stays. The predicted heading
    is the lane's: a lane change shows as the ellipse's centre moving across, not as a long
    speed-grown ellipse swung round into the neighbouring lanes.
    Returns centres ``(N+1, 2)`` [m] and headings ``(N+1,)`` [rad].
    """
    lane = network.get_lane(index)
    s, r = lane.local_coordinates(np.asarray(position, dtype=float))
    relative = heading - lane.heading_at(s)
    lateral_speed = speed * np.sin(relative)
    longitudinal_speed = speed * np.cos(relative)
    centers = np.empty((horizon + 1, 2))
    headings = np.empty(horizon + 1)
    current_index, current = tuple(index), lane
    t_prev = 0.0
    for k in range(horizon + 1):
        t = k * dt
        s += longitudinal_speed * (t - t_prev)
        t_prev = t
        while s > current.length:
            nxt = next_lane_index(network, current_index)
            if nxt is None:
                break  # the road ends: extrapolate along the last lane
            s -= current.length
            current_index, current = nxt, network.get_lane(nxt)
        r_k = r + lateral_speed * min(t, lateral_time)
        centers[k] = current.position(s, r_k)
        headings[k] = current.heading_at(s)
    return centers, headings


def _dedupe(P: np.ndarray) -> np.ndarray:
    if len(P) < 2:
        return P
    keep = np.concatenate([[True], np.hypot(*np.diff(P, axis=0).T) > 1e-6])
    return P[keep]
