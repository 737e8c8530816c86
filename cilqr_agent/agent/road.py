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
from functools import cached_property

import numpy as np

from ..core.reference import locate_on_polyline
from .per_network import PerNetwork
from .route import route_successor

LaneIndex = tuple[str, str, int]

SAMPLE_SPACING = 2.0  # [m] lanes are sampled at this arc-length spacing
CHUNK = 128           # samples computed at once, on demand


@dataclass
class _LaneSamples:
    """What is computed so far of one lane: the knots ``s`` at ``SAMPLE_SPACING * i`` with their centre
    ``points`` and ``headings``, and once the lane is sampled to its end, its end point and heading (also
    the arrays' last knot where it is more than 1e-6 m past the last sample)."""

    s: np.ndarray
    points: np.ndarray
    headings: np.ndarray
    end: tuple[np.ndarray, float] | None = None
    heading_jumps: bool = False  # np.unwrap would change some of the headings: interpolate a window's instead


CLOSEST_TIE_TOLERANCE = 1e-9  # [-] relative: lanes this close to the nearest are measured again by highway-env


@dataclass(frozen=True)
class _LaneTable:
    """Every lane of a network in its order, with the geometry of its straight, sinusoidal and circular lanes (most of
    every road) as arrays (``closest_lanes``)."""

    indices: list
    lanes: list
    straight: np.ndarray   # the columns of the straight lanes and of the sinusoidal ones (a straight lane with a
                           # sine offset),
    start: np.ndarray      # (S, 2) their start points,
    direction: np.ndarray  # (S, 2) unit directions,
    lateral: np.ndarray    # (S, 2) unit lateral directions,
    length: np.ndarray     # (S,) lengths [m],
    heading: np.ndarray    # (S,) headings [rad],
    sine_columns: np.ndarray  # which of those are sinusoidal, and their
    sine: np.ndarray          # (K, 3) amplitudes [m], pulsations [rad/m] and phases [rad]
    circular: np.ndarray   # the columns of the circular lanes,
    circle: np.ndarray     # (C, 6) centre x, y, radius, start phase, direction (+-1), length
    other: list            # the columns of the others (highway-env measures them)


def _wrap_to_pi(x):
    """highway-env's ``utils.wrap_to_pi``, elementwise."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


def _weighted_distance(s, r, lane_heading, headings, length):
    """``AbstractLane.distance_with_heading`` for local coordinates ``s, r`` and lane headings ``(V, L)``, vehicle
    headings ``(V,)`` and lane lengths ``(L,)``: ``|r| + max(s - length, 0) + max(-s, 0) + |heading difference|``."""
    angle = np.abs(_wrap_to_pi(headings[:, None] - lane_heading))
    return np.abs(r) + np.maximum(s - length, 0.0) + np.maximum(-s, 0.0) + angle


class LaneSampler(PerNetwork):
    """Centre points and headings of a road network's lanes at ``SAMPLE_SPACING``, computed lazily in
    chunks and kept for the network's life, so that a planning step reads arrays instead of calling
    ``lane.position`` hundreds of times; also each lane's successor and predecessor.

    One sampler per network object (:meth:`of`); it refers to its network weakly.
    """

    def __init__(self, network) -> None:
        self._network = weakref.ref(network)
        self._lanes: dict[tuple, _LaneSamples] = {}
        self._next: dict[tuple, LaneIndex | None] = {}
        self._previous: dict[tuple, LaneIndex | None] = {}
        self._successors: dict[LaneIndex, list[LaneIndex]] = {}

    @property
    def network(self):
        return self._network()

    def closest_lanes(self, positions, headings) -> list[LaneIndex]:
        """highway-env's ``RoadNetwork.get_closest_lane_index(position, heading)`` for each of ``positions: (V, 2)``
        with ``headings: (V,)``, at once: the same weighted distance (lateral offset, distance beyond the ends and
        heading difference) to every lane in the network's order, the first smallest winning. Straight, sinusoidal
        and circular lanes are measured for all vehicles in one pass each, in highway-env's formulas; any other lane,
        and lanes within rounding of the nearest, by highway-env itself."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        headings = np.asarray(headings, dtype=float).reshape(-1)
        table = self._lane_table
        distances = np.empty((len(positions), len(table.indices)))
        if table.straight.size:
            delta = positions[:, None, :] - table.start[None]
            s = delta[..., 0] * table.direction[:, 0] + delta[..., 1] * table.direction[:, 1]
            r = delta[..., 0] * table.lateral[:, 0] + delta[..., 1] * table.lateral[:, 1]
            heading = table.heading
            if table.sine_columns.size:  # SineLane: the offset and heading of its sine on the straight lane's
                heading = np.repeat(heading[None], len(positions), axis=0)
                k = table.sine_columns
                amplitude, pulsation, phase = table.sine.T
                wave = pulsation * s[:, k] + phase
                r[:, k] -= amplitude * np.sin(wave)
                heading[:, k] += np.arctan(amplitude * pulsation * np.cos(wave))
            distances[:, table.straight] = _weighted_distance(s, r, heading, headings, table.length)
        if table.circular.size:  # CircularLane.local_coordinates and heading_at
            cx, cy, radius, start_phase, direction, length = table.circle.T
            dx, dy = positions[:, 0, None] - cx, positions[:, 1, None] - cy
            phi = start_phase + _wrap_to_pi(np.arctan2(dy, dx) - start_phase)
            s = direction * (phi - start_phase) * radius
            r = direction * (radius - np.sqrt(dx * dx + dy * dy))
            heading = (direction * s / radius + start_phase) + np.pi / 2 * direction
            distances[:, table.circular] = _weighted_distance(s, r, heading, headings, length)
        for column in table.other:
            lane = table.lanes[column]
            distances[:, column] = [lane.distance_with_heading(p, h) for p, h in zip(positions, headings)]
        if not len(table.indices):
            return []
        choice = np.argmin(distances, axis=1)
        # The arrays round in other places than highway-env's scalar code (its np.dot, its norm): where two lanes are
        # within rounding of each other (a vehicle where two lanes meet), highway-env measures those lanes itself.
        best = distances.min(axis=1)
        close = distances <= (best + CLOSEST_TIE_TOLERANCE * np.maximum(np.abs(best), 1.0))[:, None]
        for v in np.flatnonzero(np.count_nonzero(close, axis=1) > 1):
            columns = np.flatnonzero(close[v])
            exact = [table.lanes[c].distance_with_heading(positions[v], headings[v]) for c in columns]
            choice[v] = columns[int(np.argmin(exact))]
        return [table.indices[i] for i in choice]

    @cached_property
    def _lane_table(self) -> "_LaneTable":
        from highway_env.road.lane import CircularLane, SineLane, StraightLane

        indices, lanes = [], []
        for _from, to_dict in self.network.graph.items():
            for _to, road in to_dict.items():
                for i, lane in enumerate(road):
                    indices.append((_from, _to, i))
                    lanes.append(lane)
        straight = np.array([i for i, lane in enumerate(lanes) if type(lane) in (StraightLane, SineLane)], dtype=int)
        circular = np.array([i for i, lane in enumerate(lanes) if type(lane) is CircularLane], dtype=int)
        chosen = [lanes[i] for i in straight]
        circles = [lanes[i] for i in circular]
        return _LaneTable(
            indices=indices, lanes=lanes, straight=straight,
            start=np.array([lane.start for lane in chosen], dtype=float).reshape(-1, 2),
            direction=np.array([lane.direction for lane in chosen], dtype=float).reshape(-1, 2),
            lateral=np.array([lane.direction_lateral for lane in chosen], dtype=float).reshape(-1, 2),
            length=np.array([lane.length for lane in chosen], dtype=float),
            heading=np.array([lane.heading for lane in chosen], dtype=float),
            sine_columns=np.array([k for k, lane in enumerate(chosen) if type(lane) is SineLane], dtype=int),
            sine=np.array([(lane.amplitude, lane.pulsation, lane.phase) for lane in chosen if type(lane) is SineLane],
                          dtype=float).reshape(-1, 3),
            circular=circular,
            circle=np.array([(*lane.center, lane.radius, lane.start_phase, lane.direction, lane.length)
                             for lane in circles], dtype=float).reshape(-1, 6),
            other=[i for i, lane in enumerate(lanes) if type(lane) not in (StraightLane, SineLane, CircularLane)])

    def next_lane(self, index: LaneIndex, route=None) -> LaneIndex | None:
        """The lane that continues ``index``: along ``route`` (a :class:`~cilqr_agent.agent.route.Route`) where it
        goes on from the lane's road and the lane leads onto its next road, else the road's own continuation."""
        index = tuple(index)
        towards = route.next_node(index[:2]) if route is not None else None
        key = index if towards is None else (index, towards)
        if key not in self._next:
            successor = route_successor(self.network, index, towards) if towards is not None else None
            self._next[key] = successor if successor is not None else next_lane_index(self.network, index)
        return self._next[key]

    def successors(self, index: LaneIndex) -> list[LaneIndex]:
        """Every lane that continues ``index`` (one per road on from its end that it joins, as :func:`next_lane_index`
        judges a join), the road's own continuation first: the ways a vehicle can go at a junction."""
        index = tuple(index)
        if index not in self._successors:
            first = self.next_lane(index)
            others = [lane for lane in continuations(self.network, index) if lane != first]
            self._successors[index] = ([first] if first is not None else []) + others
        return self._successors[index]

    def previous_lane(self, index: LaneIndex, route=None) -> LaneIndex | None:
        """The lane that ``index`` continues: along ``route`` the lane of its previous road that leads into it (a
        roundabout's entry, not the ring behind), else the lane whose end meets its start."""
        index = tuple(index)
        before = route.previous_node(index[:2]) if route is not None else None
        key = index if before is None else (index, before)
        if key not in self._previous:
            lanes = self.network.graph.get(before, {}).get(index[0], []) if before is not None else []
            into = [(before, index[0], i) for i in range(len(lanes))
                    if self.next_lane((before, index[0], i), route) == index]
            self._previous[key] = into[0] if into else previous_lane_index(self.network, index)
        return self._previous[key]

    def samples(self, index: LaneIndex, s_from: float, s_to: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(s, points, headings)`` of the samples of lane ``index`` with ``s_from <= s <= s_to`` (clipped
        to the lane), plus the lane's end point when ``s_to`` reaches it."""
        index = tuple(index)
        lo, hi, with_end = self._sample_range(index, s_from, s_to)
        done = self._sampled(index, s_to)
        s, pts, hdg = done.s[lo:hi + 1], done.points[lo:hi + 1], done.headings[lo:hi + 1]
        if with_end:
            end_point, end_heading = done.end
            s = np.append(s, self.network.get_lane(index).length)
            pts = np.vstack([pts, end_point])
            hdg = np.append(hdg, end_heading)
        return s, pts, hdg

    def poses(self, index: LaneIndex, s: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(K, 2)`` at arc lengths ``s`` and lateral offsets ``r`` on lane ``index`` (linear
        interpolation of the samples; a few cm on the sharpest bends), and the lane headings ``(K,)``."""
        return self.poses_many(index, [(s, r)])[0]

    def poses_many(self, index: LaneIndex, queries) -> list[tuple[np.ndarray, np.ndarray]]:
        """:meth:`poses` of each ``(s, r)`` of ``queries`` on lane ``index``; those that the lane's samples answer
        as they stand are interpolated together, in one call per coordinate."""
        index = tuple(index)
        results: list = [None] * len(queries)
        together = []
        for n, (s, r) in enumerate(queries):
            s = np.asarray(s, dtype=float)
            s_from, s_to = float(s.min()) - SAMPLE_SPACING, float(s.max()) + SAMPLE_SPACING
            lo, hi, with_end = self._sample_range(index, s_from, s_to)
            if max(hi + 1 - lo, 0) + with_end < 2:  # too few samples there: the lane's own formulas
                lane = self.network.get_lane(index)
                results[n] = (np.array([lane.position(si, ri) for si, ri in zip(s, r)]),
                              np.array([lane.heading_at(si) for si in s]))
            elif self._sampled(index, s_to).heading_jumps:
                knots, pts, hdg = self.samples(index, s_from, s_to)
                results[n] = _interpolate(knots, pts, np.unwrap(hdg), s, r)
            else:
                together.append(n)
        if together:
            # The samples so far cover every window [s_from, s_to] above, and interpolate as each window of them
            # would: np.interp uses the same two knots, and np.unwrap leaves headings without jumps as they are.
            done = self._lanes[index]
            s = np.concatenate([np.asarray(queries[n][0], dtype=float) for n in together])
            r = np.concatenate([np.asarray(queries[n][1], dtype=float) for n in together])
            xy, heading = _interpolate(done.s, done.points, done.headings, s, r)
            start = 0
            for n in together:
                stop = start + len(queries[n][0])
                results[n] = (xy[start:stop], heading[start:stop])
                start = stop
        return results

    def _sample_range(self, index: tuple, s_from: float, s_to: float) -> tuple[int, int, bool]:
        """``(lo, hi, with_end)``: the samples ``lo..hi`` with ``s_from <= s <= s_to`` (clipped to the lane), and
        whether the lane's end point follows them (``s_to`` reaches it and it is not the last sample)."""
        length = self.network.get_lane(index).length
        lo = max(0, int(np.floor(max(s_from, 0.0) / SAMPLE_SPACING)))
        hi = int(np.floor(min(s_to, length) / SAMPLE_SPACING))
        with_end = s_to >= length and (hi < lo or length - SAMPLE_SPACING * hi > 1e-6)
        return lo, hi, bool(with_end)

    def _sampled(self, index: tuple, s_to: float) -> _LaneSamples:
        """Lane ``index``'s samples, computed (a chunk at a time) at least up to ``s_to``, and to its end when
        ``s_to`` reaches that."""
        done = self._lanes.get(index)
        if done is None:
            done = self._lanes[index] = _LaneSamples(np.zeros(0), np.zeros((0, 2)), np.zeros(0))
        lane = self.network.get_lane(index)
        length = lane.length
        count = len(done.s)
        if done.end is not None or count * SAMPLE_SPACING > min(s_to, length):
            return done
        knots, points, headings = [done.s], [done.points], [done.headings]
        while count * SAMPLE_SPACING <= min(s_to, length):
            s = SAMPLE_SPACING * np.arange(count, count + CHUNK)
            s = s[s <= length]
            knots.append(s)
            points.append(np.array([lane.position(si, 0.0) for si in s]).reshape(-1, 2))
            headings.append(np.array([lane.heading_at(si) for si in s]))
            count += len(s)
        if count * SAMPLE_SPACING > length:  # sampled to the end
            done.end = (np.asarray(lane.position(length, 0.0), dtype=float), float(lane.heading_at(length)))
            if length - knots[-1][-1] > 1e-6:
                knots.append(np.array([length]))
                points.append(done.end[0][None, :])
                headings.append(np.array([done.end[1]]))
        done.s, done.points, done.headings = np.concatenate(knots), np.concatenate(points), np.concatenate(headings)
        # np.unwrap changes nothing unless neighbours are at least pi apart (its default discont)
        done.heading_jumps = bool(len(done.headings) > 1 and np.any(np.abs(np.diff(done.headings)) >= np.pi))
        return done


def _interpolate(knots, points, headings, s, r) -> tuple[np.ndarray, np.ndarray]:
    """Points at arc lengths ``s`` and offsets ``r`` by linear interpolation of samples, and the headings there."""
    heading = np.interp(s, knots, headings)
    x = np.interp(s, knots, points[:, 0])
    y = np.interp(s, knots, points[:, 1])
    return np.column_stack([x - r * np.sin(heading), y + r * np.cos(heading)]), heading


JOIN_FRACTION = 0.75  # a successor must start within this fraction of a lane width of the lane's end ...
AHEAD_JOIN_WIDTHS = 2.0     # ... or within this many lane widths of it, and
AHEAD_JOIN_FRACTION = 0.5   # ... ahead of it: this fraction of the gap along the lane's heading there
PREDECESSOR_GAP = 0.5  # [m] a predecessor must end this close to the lane's start (highway-env joins them exactly)


def next_lane_index(network, index: LaneIndex) -> LaneIndex | None:
    """The lane that continues ``index``, or None where it ends.

    highway-env links a lane that ends (merge-v0's acceleration lane) to the closest lane of the next
    road, one lane across: that is a lane change, not a continuation, so it counts as the end. Joints
    of a few tenths of a metre to 2.6 m occur between the racetrack's segments and do continue, and so do
    the roundabouts' gaps of 5.6 m between entries and ring, which lie ahead of the entry's end.
    """
    lane = network.get_lane(index)
    end = lane.position(lane.length, 0.0)
    nxt = tuple(network.next_lane(index, position=end))
    if nxt == tuple(index):
        return None
    return nxt if _joins(network, index, nxt) else None


def continuations(network, index: LaneIndex) -> list[LaneIndex]:
    """The lanes of every road on from the end of lane ``index`` that it joins (each road's lane as highway-env
    would pick it: the same id where the lane count is the same, else the closest)."""
    lane = network.get_lane(index)
    end = lane.position(lane.length, 0.0)
    out = []
    for next_to in network.graph.get(index[1], {}):
        next_id, _ = network.next_lane_given_next_road(*index, next_to, None, end)
        candidate = (index[1], next_to, next_id)
        if candidate != tuple(index) and _joins(network, index, candidate):
            out.append(candidate)
    return out


def _joins(network, index: LaneIndex, nxt: LaneIndex) -> bool:
    """Whether lane ``nxt`` continues lane ``index``: it starts close to its end, or not much further on ahead."""
    lane, following = network.get_lane(index), network.get_lane(nxt)
    end, heading = lane.position(lane.length, 0.0), lane.heading_at(lane.length)
    gap = following.position(0.0, 0.0) - end
    width = lane.width_at(lane.length)
    if abs(np.angle(np.exp(1j * (following.heading_at(0.0) - heading)))) > np.pi / 2:
        return False  # it turns back (two-way-v0's other direction at the road's end): no continuation
    if np.hypot(*gap) <= JOIN_FRACTION * width:
        return True
    # A wider gap that lies ahead (a roundabout's entry onto its ring) is crossed; one beside the lane's end is not.
    along = gap[0] * np.cos(heading) + gap[1] * np.sin(heading)
    return bool(np.hypot(*gap) <= AHEAD_JOIN_WIDTHS * width and along >= AHEAD_JOIN_FRACTION * np.hypot(*gap))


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
        anchor: ``(2,)`` the point on the lane's centre the window is anchored at [m].
        ends: whether the road ends within the window.
        bridged: whether lanes that do not meet (across a gap, or at an angle) are joined by a curve in the window:
            there the lane's strip around its centre is not the road.
    """

    index: LaneIndex
    center: np.ndarray
    width: float
    speed_limit: float | None
    anchor: np.ndarray
    ends: bool
    bridged: bool = False

    # Computed on first use (a scene needs them only where the road ends); cached_property writes the
    # instance's __dict__, which a frozen dataclass allows.
    @cached_property
    def s_anchor(self) -> float:
        """Arc length of the anchor along ``center`` [m]."""
        return locate_on_polyline(self.center, self.anchor)[0]

    @cached_property
    def length_ahead(self) -> float:
        """How far the lane goes on ahead of the anchor before the road ends (or the window's end) [m]."""
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(self.center, axis=0).T))])
        return float(arc[-1] - self.s_anchor)


def lane_geometry(network, index: LaneIndex, position, behind: float, ahead: float, route=None) -> LaneGeometry:
    """Centre polyline of lane ``index`` from ``behind`` metres before ``position``'s projection to
    ``ahead`` metres after it, through its predecessor and successors (along ``route`` where it has one)."""
    sampler = LaneSampler.of(network)
    index = tuple(index)
    lane = network.get_lane(index)
    s0, _ = lane.local_coordinates(np.asarray(position, dtype=float))
    s0 = min(max(float(s0), 0.0), float(lane.length))
    pieces = []
    if s0 - behind < 0.0:
        prev = sampler.previous_lane(index, route)
        if prev is not None:
            prev_length = network.get_lane(prev).length
            pieces.append(sampler.samples(prev, prev_length + s0 - behind, prev_length)[1])
    pieces.append(sampler.samples(index, s0 - behind, s0 + ahead)[1])
    # Ahead: through the successors until the window is covered or the road ends.
    remaining = s0 + ahead - lane.length
    current, ends = index, False
    while remaining > 0.0:
        nxt = sampler.next_lane(current, route)
        if nxt is None:
            ends = True
            break
        current = nxt
        pieces.append(sampler.samples(current, 0.0, remaining)[1])
        remaining -= network.get_lane(current).length
    center, bridged = _join(pieces)
    return LaneGeometry(index=index, center=center, width=float(lane.width_at(s0)),
                        speed_limit=getattr(lane, "speed_limit", None), anchor=lane.position(s0, 0.0), ends=ends,
                        bridged=bridged)


def follow_lane(network, index: LaneIndex, position, heading: float, speed: float, horizon: int, dt: float,
                lateral_time: float) -> tuple[np.ndarray, np.ndarray]:
    """Lane-following prediction: advance along the lane (and its successors) at constant speed.

    The lateral offset from the lane centre drifts with the vehicle's current lateral speed for
    ``lateral_time`` seconds (a lane change in progress goes on), then stays. The predicted heading
    is the lane's: a lane change shows as the ellipse's centre moving across, not as a long
    speed-grown ellipse swung round into the neighbouring lanes.
    Returns centres ``(N+1, 2)`` [m] and headings ``(N+1,)`` [rad].
    """
    (trajectory,) = follow_lanes(network, [index], [position], [heading], [speed], horizon, dt, lateral_time)
    return trajectory[:, :2].copy(), trajectory[:, 2].copy()


def follow_lanes(network, indices, positions, headings, speeds, horizon: int, dt: float,
                 lateral_time: float) -> np.ndarray:
    """:func:`follow_lane` of several vehicles at once (vehicle ``j`` on lane ``indices[j]`` at ``positions[j]``,
    with ``headings[j]`` and ``speeds[j]``): trajectories ``(J, N+1, 3)`` of ``[x, y, heading]``. The arc lengths
    and offsets are computed for all vehicles and steps together, and the poses with one interpolation per lane."""
    trajectories, _ = follow_lanes_branching(network, indices, positions, headings, speeds, horizon, dt, lateral_time,
                                             branches=1)
    return trajectories


def follow_lanes_branching(network, indices, positions, headings, speeds, horizon: int, dt: float,
                           lateral_time: float, branches: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`follow_lanes` with up to ``branches`` hypotheses per vehicle: where its lane ends at a junction
    with several ways on (an intersection's turns, a roundabout's exits), one trajectory along each (the road's own
    continuation first). Returns the trajectories ``(K, N+1, 3)`` and the vehicle ``(K,)`` each belongs to; with
    ``branches=1``, or on roads that do not branch, one per vehicle in their order."""
    sampler = LaneSampler.of(network)
    J = len(indices)
    if J == 0:
        return np.empty((0, horizon + 1, 3)), np.zeros(0, dtype=int)
    s0, r0, relative = np.empty(J), np.empty(J), np.empty(J)
    for j, (index, position, heading) in enumerate(zip(indices, positions, headings)):
        lane = network.get_lane(index)
        s0[j], r0[j] = lane.local_coordinates(np.asarray(position, dtype=float))
        relative[j] = heading - lane.heading_at(s0[j])
    speeds = np.asarray(speeds, dtype=float)
    t = dt * np.arange(horizon + 1)
    s = s0[:, None] + (speeds * np.cos(relative))[:, None] * t[None, :]
    r = r0[:, None] + (speeds * np.sin(relative))[:, None] * np.minimum(t, lateral_time)[None, :]
    # Each hypothesis's steps on each lane it drives along: all remaining where the road ends, else those before
    # the lane's end. Then every lane's pieces at once.
    pieces: dict[tuple, list] = {}
    owners: list[int] = []
    for j in range(J):
        for chain in _lane_chains(sampler, network, tuple(indices[j]), s[j], horizon, branches):
            row = len(owners)
            owners.append(j)
            for current, k, stop, offset in chain:
                pieces.setdefault(current, []).append((row, j, k, stop, offset))
    trajectories = np.empty((len(owners), horizon + 1, 3))
    for lane_index, on_lane in pieces.items():
        poses = sampler.poses_many(lane_index, [(s[j, k:stop] - offset, r[j, k:stop])
                                                for _, j, k, stop, offset in on_lane])
        for (row, _, k, stop, _), (xy, heading) in zip(on_lane, poses):
            trajectories[row, k:stop, :2], trajectories[row, k:stop, 2] = xy, heading
    return trajectories, np.asarray(owners, dtype=int)


def _lane_chains(sampler, network, index: tuple, s: np.ndarray, horizon: int, branches: int) -> list[list[tuple]]:
    """The lanes a vehicle at arc lengths ``s`` (``(N+1,)``, along lane ``index``) drives along: up to ``branches``
    chains of ``(lane, k, stop, offset)`` (steps ``k:stop`` on ``lane``, whose start is ``offset`` along ``s``)."""
    done, open_ = [], [([], index, 0.0, 0)]
    while open_:
        chain, current, offset, k = open_.pop(0)
        length = network.get_lane(current).length
        ways = sampler.successors(current) if branches > 1 else [sampler.next_lane(current)]
        ways = [w for w in ways if w is not None] if s[-1] - offset > length else []
        stop = horizon + 1 if not ways else k + int(np.searchsorted(s[k:] - offset, length, side="right"))
        if stop > k:
            chain = chain + [(current, k, stop, offset)]
        if not ways or stop > horizon:
            done.append(chain)
            continue
        room = max(branches - len(done) - len(open_), 1)
        for way in ways[:room]:
            open_.append((chain, way, offset + length, stop))
    return done


BRIDGE_MIN_GAP = 3.0   # [m] successive lanes further apart than this (a route's junction: highway-env's roundabout
                       # leaves 5.6 m between its entries, ring and exits) are joined by a smooth curve ...
BRIDGE_SETBACK = 3.0   # [m] ... that leaves each of them this far from the gap (further, and the curve swings
                       # wide of the roundabout's ring; nearer, and it bends sharper than the car can follow)
BRIDGE_MIN_TURN = 0.35       # [rad] lanes that meet at a sharper angle are joined by such a curve too, ...
CORNER_SETBACK_PER_RAD = 4.0  # [m/rad] ... leaving each this far per radian of the turn (the car's tightest
                              # circle is about 6.4 m)


def _bridge(before: np.ndarray, after: np.ndarray, setback: float) -> np.ndarray:
    """``before`` and ``after`` joined by a cubic Hermite curve from ``setback`` metres before the end of ``before``
    to as far into ``after``, tangent to both."""
    def arc(P):
        return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(P, axis=0).T))])

    a_before, a_after = arc(before), arc(after)
    head = before[a_before <= max(a_before[-1] - setback, 0.0)]
    tail = after[a_after >= min(setback, a_after[-1])]
    head = head if len(head) >= 2 else before[:2]
    tail = tail if len(tail) >= 2 else after[-2:]
    p0, p1 = head[-1], tail[0]
    t0, t1 = head[-1] - head[-2], tail[1] - tail[0]
    chord = float(np.hypot(*(p1 - p0)))
    t0, t1 = chord * t0 / max(np.hypot(*t0), 1e-9), chord * t1 / max(np.hypot(*t1), 1e-9)
    u = np.linspace(0.0, 1.0, max(2, int(np.ceil(chord / SAMPLE_SPACING)) + 1))[1:-1, None]
    curve = ((2 * u**3 - 3 * u**2 + 1) * p0 + (u**3 - 2 * u**2 + u) * t0 + (-2 * u**3 + 3 * u**2) * p1
             + (u**3 - u**2) * t1)
    return np.concatenate([head, curve, tail])


def _join(pieces: list[np.ndarray]) -> tuple[np.ndarray, bool]:
    """Concatenate lane pieces into one polyline that always moves on; and whether two of them had to be bridged.

    Successive lanes of highway-env do not always meet exactly (up to 2.6 m apart on the racetrack):
    the first points of a piece that are closer than half a sample to the last kept point, or behind
    it along the direction of travel, are dropped, so that the fitted spline does not zig-zag.
    """
    kept = [np.asarray(pieces[0], dtype=float).reshape(-1, 2)]
    bridged = False
    for piece in pieces[1:]:
        joined = np.concatenate(kept)
        piece = np.asarray(piece, dtype=float).reshape(-1, 2)
        if len(joined) >= 2 and len(piece) >= 2:
            turn = abs(np.angle(np.exp(1j * (np.arctan2(*(piece[1] - piece[0])[::-1])
                                            - np.arctan2(*(joined[-1] - joined[-2])[::-1])))))
            if np.hypot(*(piece[0] - joined[-1])) > BRIDGE_MIN_GAP:
                kept, bridged = [_bridge(joined, piece, BRIDGE_SETBACK)], True
                continue
            if turn > BRIDGE_MIN_TURN:  # lanes that meet at an angle (roundabout-generic's entries and exits)
                kept, bridged = [_bridge(joined, piece, max(BRIDGE_SETBACK, CORNER_SETBACK_PER_RAD * turn))], True
                continue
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
    return P[keep], bridged
