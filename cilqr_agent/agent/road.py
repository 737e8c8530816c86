"""Reading highway-env's road network: lane centre polylines along lane successions, and the
lane-following prediction of other vehicles.

Lanes are highway-env's ``StraightLane``, ``CircularLane``, ``SineLane`` and ``PolyLane``; they all
offer ``position(s, r)``, ``local_coordinates(xy)``, ``heading_at(s)``, ``width_at(s)``, ``length``
and ``speed_limit``. A lane's successor is the one highway-env's own ``RoadNetwork.next_lane`` picks
without a route (the closest continuation; the same lane id where the lane count does not change).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from ..core.reference import locate_on_polyline

LaneIndex = tuple[str, str, int]

SAMPLE_SPACING = 2.0  # [m] lanes are sampled at this arc-length spacing
CHUNK = 128           # samples computed at once, on demand


class LaneSampler:
    """Centre points and headings of a road network's lanes at ``SAMPLE_SPACING``, computed lazily in
    chunks and kept for the network's life (highway-env builds a new network at every reset), so
    that a planning step reads arrays instead of calling ``lane.position`` hundreds of times."""

    _by_network: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()

    def __init__(self, network) -> None:
        self.network = network
        self._lanes: dict[tuple, tuple[list, list]] = {}
        self._next: dict[tuple, LaneIndex | None] = {}

    @classmethod
    def of(cls, network) -> "LaneSampler":
        try:
            return cls._by_network[network]
        except KeyError:
            sampler = cls._by_network[network] = cls(network)
            return sampler
        except TypeError:  # not weak-referenceable: no cache
            return cls(network)

    def next_lane(self, index: LaneIndex) -> LaneIndex | None:
        index = tuple(index)
        if index not in self._next:
            self._next[index] = next_lane_index(self.network, index)
        return self._next[index]

    def samples(self, index: LaneIndex, s_from: float, s_to: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(s, points, headings)`` of the samples of lane ``index`` with ``s_from <= s <= s_to`` (clipped
        to the lane), plus the lane's end point when ``s_to`` reaches it."""
        index = tuple(index)
        lane = self.network.get_lane(index)
        length = lane.length
        lo = max(0, int(np.floor(max(s_from, 0.0) / SAMPLE_SPACING)))
        hi = int(np.floor(min(s_to, length) / SAMPLE_SPACING))
        points, headings = self._lanes.setdefault(index, ([], []))
        while len(points) * CHUNK * SAMPLE_SPACING <= min(s_to, length):
            start = len(points) * CHUNK
            s = SAMPLE_SPACING * np.arange(start, start + CHUNK)
            s = s[s <= length]
            points.append(np.array([lane.position(si, 0.0) for si in s]).reshape(-1, 2))
            headings.append(np.array([lane.heading_at(si) for si in s]))
        s_all = SAMPLE_SPACING * np.arange(lo, hi + 1)
        pts = np.concatenate(points)[lo:hi + 1] if points else np.zeros((0, 2))
        hdg = np.concatenate(headings)[lo:hi + 1] if headings else np.zeros(0)
        if s_to >= length and (len(s_all) == 0 or length - s_all[-1] > 1e-6):
            s_all = np.append(s_all, length)
            pts = np.vstack([pts, lane.position(length, 0.0)])
            hdg = np.append(hdg, lane.heading_at(length))
        return s_all, pts, hdg

    def poses(self, index: LaneIndex, s: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(K, 2)`` at arc lengths ``s`` and lateral offsets ``r`` on lane ``index`` (linear
        interpolation of the samples; a few cm on the sharpest bends), and the lane headings ``(K,)``."""
        s = np.asarray(s, dtype=float)
        knots, pts, hdg = self.samples(index, float(s.min()) - SAMPLE_SPACING, float(s.max()) + SAMPLE_SPACING)
        if len(knots) < 2:
            lane = self.network.get_lane(tuple(index))
            return (np.array([lane.position(si, ri) for si, ri in zip(s, r)]),
                    np.array([lane.heading_at(si) for si in s]))
        heading = np.interp(s, knots, np.unwrap(hdg))
        x = np.interp(s, knots, pts[:, 0])
        y = np.interp(s, knots, pts[:, 1])
        return np.column_stack([x - r * np.sin(heading), y + r * np.cos(heading)]), heading


JOIN_FRACTION = 0.75  # a successor must start within this fraction of a lane width of the lane's end
PREDECESSOR_GAP = 0.5  # [m] a predecessor must end this close to the lane's start (highway-env joins them exactly)


def next_lane_index(network, index: LaneIndex) -> LaneIndex | None:
    """The lane that continues ``index``, or None where it ends.

    highway-env links a lane that ends (merge-v0's acceleration lane) to the closest lane of the next
    road, one lane across: that is a lane change, not a continuation, so it counts as the end. Joints
    of a few tenths of a metre to 2.6 m occur between the racetrack's segments and do continue.
    """
    lane = network.get_lane(index)
    end = lane.position(lane.length, 0.0)
    nxt = tuple(network.next_lane(index, position=end))
    if nxt == tuple(index):
        return None
    if np.linalg.norm(network.get_lane(nxt).position(0.0, 0.0) - end) > JOIN_FRACTION * lane.width_at(lane.length):
        return None
    return nxt


def previous_lane_index(network, index: LaneIndex) -> LaneIndex | None:
    """The lane that ``index`` continues (its end is at this lane's start), or None."""
    start = network.get_lane(index).position(0.0, 0.0)
    best, best_dist = None, PREDECESSOR_GAP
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


def lane_geometry(network, index: LaneIndex, position, behind: float, ahead: float) -> LaneGeometry:
    """Centre polyline of lane ``index`` from ``behind`` metres before ``position``'s projection to
    ``ahead`` metres after it, through its predecessor and successors."""
    sampler = LaneSampler.of(network)
    index = tuple(index)
    lane = network.get_lane(index)
    s0, _ = lane.local_coordinates(np.asarray(position, dtype=float))
    s0 = float(np.clip(s0, 0.0, lane.length))
    pieces = []
    if s0 - behind < 0.0:
        prev = previous_lane_index(network, index)
        if prev is not None:
            prev_length = network.get_lane(prev).length
            pieces.append(sampler.samples(prev, prev_length + s0 - behind, prev_length)[1])
    pieces.append(sampler.samples(index, s0 - behind, s0 + ahead)[1])
    # Ahead: through the successors until the window is covered or the road ends.
    remaining = s0 + ahead - lane.length
    current, ends = index, False
    while remaining > 0.0:
        nxt = sampler.next_lane(current)
        if nxt is None:
            ends = True
            break
        current = nxt
        pieces.append(sampler.samples(current, 0.0, remaining)[1])
        remaining -= network.get_lane(current).length
    center = _join(pieces)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(center, axis=0).T))])
    s_anchor, _ = locate_on_polyline(center, lane.position(s0, 0.0))
    return LaneGeometry(index=index, center=center, width=float(lane.width_at(s0)),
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
    sampler = LaneSampler.of(network)
    lane = network.get_lane(index)
    s0, r0 = lane.local_coordinates(np.asarray(position, dtype=float))
    relative = heading - lane.heading_at(s0)
    t = dt * np.arange(horizon + 1)
    s = s0 + speed * np.cos(relative) * t
    r = r0 + speed * np.sin(relative) * np.minimum(t, lateral_time)
    centers = np.empty((horizon + 1, 2))
    headings = np.empty(horizon + 1)
    current, offset, k = tuple(index), 0.0, 0
    while k <= horizon:
        length = network.get_lane(current).length
        nxt = sampler.next_lane(current) if s[-1] - offset > length else None
        # The steps on this lane: all remaining where the road ends, else those before its end.
        stop = horizon + 1 if nxt is None else k + int(np.searchsorted(s[k:] - offset, length, side="right"))
        if stop > k:
            centers[k:stop], headings[k:stop] = sampler.poses(current, s[k:stop] - offset, r[k:stop])
        k = stop
        if nxt is not None:
            offset += length
            current = nxt
    return centers, headings


def _join(pieces: list[np.ndarray]) -> np.ndarray:
    """Concatenate lane pieces into one polyline that always moves on.

    Successive lanes of highway-env do not always meet exactly (up to 2.6 m apart on the racetrack):
    the first points of a piece that are closer than half a sample to the last kept point, or behind
    it along the direction of travel, are dropped, so that the fitted spline does not zig-zag.
    """
    kept = [np.asarray(pieces[0], dtype=float).reshape(-1, 2)]
    for piece in pieces[1:]:
        joined = np.concatenate(kept)
        start = 0
        if len(joined) >= 2:
            last, direction = joined[-1], joined[-1] - joined[-2]
            while start < len(piece):
                step = piece[start] - last
                if np.dot(step, direction) > 0.0 and np.hypot(*step) >= 0.5 * SAMPLE_SPACING:
                    break
                start += 1
        kept.append(np.asarray(piece[start:], dtype=float).reshape(-1, 2))
    P = np.concatenate(kept)
    keep = np.concatenate([[True], np.hypot(*np.diff(P, axis=0).T) > 1e-6]) if len(P) > 1 else np.ones(len(P), bool)
    return P[keep]
