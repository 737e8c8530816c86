"""Where the ego is going: its destination on the env's road network, the route of roads there, and how many
lane changes each lane still needs to stay on it.

Under continuous actions highway-env's ego is a plain ``Vehicle`` without a route (the envs' calls of
``plan_route_to`` fail quietly), so the agent plans one itself from the destination each junction env
defines:

* intersection (every version): ``config["destination"]``; when it is None the env draws one that it does
  not keep, and the agent goes straight on (its arrival counts any exit);
* roundabout and roundabout-generic: the northern exit ``"nxs"``;
* u-turn: ``"d"``, the end of the U;
* exit: the exit road's end ``"exit"``.

Other envs (highways, merges, racetracks, two-way) have no destination: the agent follows the road.

A route is a sequence of nodes; a road is a pair of consecutive nodes. Along a route, a lane continues onto
the route's next road when its end is the nearest of its road's lane ends to a lane of that road
(:func:`route_successor`): on exit-v0 only the added rightmost lane leads into the exit, on a roundabout only
the outer ring lane leads out.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

LaneIndex = tuple[str, str, int]

# [lane widths] A lane's end may lie this far from the start of the route's next lane (highway-env's roundabout
# leaves gaps of 5.6 m between its ring, entries and exits, which its vehicles cross as if they were joined).
ROUTE_JOIN_WIDTHS = 2.0
MERGE_MISFIT = 1.0       # [m] a road runs on into the next without a break when it meets it this well (see _merges)
LOCATE_HYSTERESIS = 1.0  # [m] the ego stays located on its lane of the route until another fits this much better
STRAIGHT_ON = {"o0": "o2", "o1": "o3", "o2": "o0", "o3": "o1"}  # an intersection's exit across from each entry


@dataclass(frozen=True)
class Route:
    """The nodes from the start of the ego's road to its destination (the first road: ``nodes[0] -> nodes[1]``)."""

    nodes: tuple[str, ...]

    def _position(self, road: tuple[str, str]) -> int | None:
        """Which of the route's roads ``road`` (a node pair) is, or None: it is not on the route."""
        for k in range(len(self.nodes) - 1):
            if (self.nodes[k], self.nodes[k + 1]) == tuple(road):
                return k
        return None

    def next_node(self, road: tuple[str, str]) -> str | None:
        """The node the route goes to after ``road``, or None: ``road`` is its last or not on it."""
        k = self._position(road)
        return self.nodes[k + 2] if k is not None and k + 2 < len(self.nodes) else None

    def previous_node(self, road: tuple[str, str]) -> str | None:
        """The node the route comes from before ``road``, or None: ``road`` is its first or not on it."""
        k = self._position(road)
        return self.nodes[k - 1] if k is not None and k > 0 else None

    def contains(self, road: tuple[str, str]) -> bool:
        return self._position(road) is not None

    def roads_from(self, road: tuple[str, str]) -> list[tuple[str, str]]:
        """The route's roads from ``road`` on (empty when ``road`` is not on it)."""
        k = self._position(road)
        return [] if k is None else [(self.nodes[i], self.nodes[i + 1]) for i in range(k, len(self.nodes) - 1)]


def destination(env) -> str | None:
    """The node the (unwrapped) ``env`` sends its ego to, or None where it has no destination."""
    from highway_env.envs.exit_env import ExitEnv
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv
    from highway_env.envs.u_turn_env import UTurnEnv

    if isinstance(env, IntersectionEnv):
        chosen = env.config.get("destination")
        if chosen:
            return str(chosen)
        entry = env.vehicle.lane_index[0] if env.vehicle is not None else None
        return STRAIGHT_ON.get(entry)
    if isinstance(env, RoundaboutEnv) or type(env).__name__.startswith("RoundaboutGeneric"):
        return "nxs"
    if isinstance(env, UTurnEnv):
        return "d"
    if isinstance(env, ExitEnv):
        return "exit"
    return None


def plan_route(network, lane_index: LaneIndex, goal: str | None) -> Route | None:
    """The shortest route from the ego's road ``lane_index[:2]`` to node ``goal``; None without a goal or where
    none leads there (the ego took another way: the road is followed)."""
    if goal is None:
        return None
    start, to = str(lane_index[0]), str(lane_index[1])
    if to == goal:
        return Route((start, to))
    path = network.shortest_path(to, goal)
    if not path:
        return None
    return Route((start, *path))


def route_successor(network, index: LaneIndex, next_node: str) -> LaneIndex | None:
    """The lane of road ``(index[1], next_node)`` that lane ``index`` continues into along a route, or None when it
    does not: another lane of its road ends nearer that road's lanes (the ego must change lanes to follow the
    route), or none is within ``ROUTE_JOIN_WIDTHS`` lane widths."""
    _from, to, _id = index
    targets = network.graph.get(to, {}).get(next_node)
    if not targets:
        return None
    siblings = network.graph[_from][to]
    starts = np.array([lane.position(0.0, 0.0) for lane in targets])
    ends = np.array([lane.position(lane.length, 0.0) for lane in siblings])
    # gap[i, j]: from the end of sibling lane i to the start of target lane j
    gap = np.linalg.norm(ends[:, None, :] - starts[None, :, :], axis=2)
    j = int(np.argmin(gap[_id]))
    lane = siblings[_id]
    if gap[_id, j] > ROUTE_JOIN_WIDTHS * lane.width_at(lane.length):
        return None
    if len(siblings) == len(targets):
        return (to, next_node, _id) if gap[_id, _id] <= gap[_id, j] + 1e-6 else None
    # Fewer or more lanes ahead: only the lanes whose ends are nearest to some lane ahead continue.
    if gap[_id, j] > gap[:, j].min() + 1e-6:
        return None
    return (to, next_node, j)


def lane_changes_needed(network, route: Route | None, index: LaneIndex) -> tuple[int, int]:
    """How many lane changes lane ``index`` still needs to follow ``route`` to its end, and to which side
    (``+1``: towards higher lane ids, ``-1``: lower, ``0``: none needed). ``(0, 0)`` without a route or off it
    (see :func:`lane_changes_table`, which :class:`Navigator` keeps for its route)."""
    if route is None:
        return 0, 0
    return lane_changes_table(network, route).get(tuple(index), (0, 0))


def lane_changes_table(network, route: Route) -> dict[LaneIndex, tuple[int, int]]:
    """:func:`lane_changes_needed` of every lane of every road of ``route`` (lanes it leaves out need none).

    A backward pass over the route's roads: on the last road every lane will do; on an earlier one a lane costs
    the changes across to a lane that continues onto the next road, plus what its successor there still needs;
    the side is that of the first of those changes, which are made as early as they can be. Where no lane of a
    road continues onto the next, the route cannot be followed lane by lane from that road or any before it:
    they need none (the road is followed).
    """
    roads = route.roads_from(route.nodes[:2])
    table: dict[LaneIndex, tuple[int, int]] = {}
    need: dict[int, int] | None = None  # lane id -> changes, on the road after the one being worked out
    for k in range(len(roads) - 1, -1, -1):
        _from, to = roads[k]
        count = len(network.graph[_from][to])
        if need is None:
            need, side = {i: 0 for i in range(count)}, {i: 0 for i in range(count)}
        else:
            next_node = roads[k + 1][1]
            through = {}  # lane id on this road -> changes its successor still needs
            for j in range(count):
                successor = route_successor(network, (_from, to, j), next_node)
                if successor is not None:
                    through[j] = need[successor[2]]
            if not through:
                break
            need_here, side = {}, {}
            for i in range(count):
                # Among the fewest changes, those made on this road first: the roads ahead may be short (exit-v0's
                # exit lane runs for 100 m only).
                j = min(through, key=lambda j: (abs(i - j) + through[j], through[j], abs(i - j)))
                need_here[i], side[i] = abs(i - j) + through[j], int(np.sign(j - i))
            need = need_here
        table.update({(_from, to, i): (need[i], side[i]) for i in range(count)})
    return table


class Navigator:
    """The ego's route over an episode: planned at its first step, and again when the ego leaves it or the env
    builds a new road (a reset)."""

    def __init__(self) -> None:
        self.route: Route | None = None
        self._network = None  # the network (weakly) whose route this is
        self._goal: str | None = None
        self._on: LaneIndex | None = None  # the route's lane the ego was last located on
        self._changes: dict[LaneIndex, tuple[int, int]] = {}   # lane_changes_table of the route
        self._yields: dict[LaneIndex, tuple] = {}              # first_yield of each lane asked about

    def reset(self) -> None:
        self.route, self._network, self._goal, self._on = None, None, None, None
        self._changes, self._yields = {}, {}

    def locate(self, network, position, lane_index: LaneIndex) -> LaneIndex:
        """The lane of the route that ``position`` lies on (or in a gap the route crosses after or before it), where
        the closest lane ``lane_index`` is not on the route: in a junction the branches overlap, and the closest one
        may be a turn the route does not take or the ring beside a roundabout's entry. Else ``lane_index``."""
        route = self.route
        if route is None or route.contains(tuple(lane_index[:2])):
            self._on = tuple(lane_index) if route is not None else None
            return lane_index
        best, best_miss = lane_index, np.inf
        for _from, to in route.roads_from(route.nodes[:2]):
            for i, lane in enumerate(network.graph[_from][to]):
                s, r = lane.local_coordinates(np.asarray(position, dtype=float))
                width = lane.width_at(min(max(s, 0.0), lane.length))
                # How far the point lies outside the lane, counting the gaps the route crosses between lanes.
                beyond = max(0.0, -s, s - lane.length)
                miss = max(abs(r) - width / 2, 0.0) + beyond
                if (_from, to, i) == self._on:
                    miss -= LOCATE_HYSTERESIS  # the lane it was on, until another fits clearly better
                if beyond <= ROUTE_JOIN_WIDTHS * width and abs(r) <= width and miss < best_miss:
                    best, best_miss = (_from, to, i), miss
        self._on = best if route.contains(best[:2]) else None
        return best

    def route_for(self, env, lane_index: LaneIndex) -> Route | None:
        """The route of the (unwrapped) ``env``'s ego, now on lane ``lane_index``; None where it has none."""
        network = env.road.network
        if self._network is None or self._network() is not network:
            self._network, self._goal = weakref.ref(network), destination(env)
            self.route = None
        if self._goal is None:
            return None
        if self.route is None or not self.route.contains(tuple(lane_index[:2])):
            self.route = plan_route(network, lane_index, self._goal)
            self._changes = lane_changes_table(network, self.route) if self.route is not None else {}
            self._yields = {}
        return self.route

    def lane_changes(self, index: LaneIndex) -> tuple[int, int]:
        """:func:`lane_changes_needed` of lane ``index`` on the route (worked out once per route)."""
        return self._changes.get(tuple(index), (0, 0))

    def yield_line(self, network, lane_index: LaneIndex, within: float) -> YieldLine | None:
        """:func:`yield_line` on the route (its geometry worked out once per lane and route)."""
        if self.route is None:
            return None
        key = tuple(lane_index)
        if key not in self._yields:
            self._yields[key] = first_yield(network, self.route, key)
        return _within(*self._yields[key], within)


@dataclass(frozen=True)
class YieldLine:
    """Where the ego's route enters a junction in which it has no priority.

    Attributes:
        point: ``(2,)`` the end of the ego's approach lane, the line its front stops before [m].
        approach: the lane index that ends at the line.
    """

    point: np.ndarray
    approach: LaneIndex


def yield_line(network, route: Route | None, lane_index: LaneIndex, within: float) -> YieldLine | None:
    """The first yield line along ``route`` from lane ``lane_index``, on this road or the next, if the road it ends
    starts within ``within`` metres of the lane's start; else None. The ego yields where its route

    * merges onto a road that another road runs on into without a break (a roundabout's entry onto its ring:
      the ring's lane continues, the entry's joins across a gap), or
    * enters a regulated junction (highway-env's intersection gives its lanes priorities) from an approach
      with less priority than another approach of the network.
    """
    if route is None:
        return None
    return _within(*first_yield(network, route, tuple(lane_index)), within)


def _within(line: YieldLine | None, distance: float, within: float) -> YieldLine | None:
    """``line`` where the lane that ends at it starts within ``within`` metres (``distance``), else None."""
    return line if line is not None and distance <= within else None


def first_yield(network, route: Route, lane_index: LaneIndex) -> tuple[YieldLine | None, float]:
    """The first yield line along ``route`` from lane ``lane_index`` (this road or the next) and how far the start
    of the lane that ends at it lies from the start of ``lane_index`` [m]; ``(None, inf)`` where there is none."""
    roads = route.roads_from(tuple(lane_index[:2]))
    index, travelled = tuple(lane_index), 0.0
    for k in range(min(2, len(roads) - 1)):
        if k > 0:
            index = route_successor(network, index, roads[k][1]) or (roads[k][0], roads[k][1], 0)
        lane = network.get_lane(index)
        nxt = route_successor(network, index, roads[k + 1][1])
        if nxt is not None and (_merges(network, index, nxt) or _regulated_entry(network, index)):
            return YieldLine(np.asarray(lane.position(lane.length, 0.0), dtype=float), index), travelled
        travelled += lane.length
    return None, np.inf


def _merges(network, index: LaneIndex, nxt: LaneIndex) -> bool:
    """Whether lane ``index`` joins lane ``nxt`` as a minor road: another road's lane runs on into ``nxt``, ending at
    its start and heading the way it does there, more nearly than ``index`` does (a roundabout's ring, against its
    entry, which meets it at an angle, or across a gap)."""
    target = network.get_lane(nxt)
    start, heading = target.position(0.0, 0.0), target.heading_at(0.0)

    def misfit(lane) -> float:  # distance [m] plus heading difference [rad, as metres of a 4 m lane] at the joint
        turn = abs(np.angle(np.exp(1j * (lane.heading_at(lane.length) - heading))))
        return float(np.hypot(*(lane.position(lane.length, 0.0) - start)) + 4.0 * turn)

    own = misfit(network.get_lane(index))
    for _from, roads in network.graph.items():
        if _from == index[0] or nxt[0] not in roads:
            continue
        if any(misfit(lane) < min(own, MERGE_MISFIT) - 1e-6 for lane in roads[nxt[0]]):
            return True
    return False


def _regulated_entry(network, index: LaneIndex) -> bool:
    """Whether lane ``index`` enters a junction with several ways on whose network sets priorities, with less
    priority than another approach (a lane that ends at a node with several ways on)."""
    ways = network.graph.get(index[1], {})
    if len(ways) < 2:
        return False
    approaches = [lane for _from, d in network.graph.items() for to, lanes in d.items()
                  if len(network.graph.get(to, {})) >= 2 for lane in lanes]
    priorities = {getattr(lane, "priority", 0) for _from, d in network.graph.items() for lanes in d.values()
                  for lane in lanes}
    if len(priorities) < 2:
        return False
    return getattr(network.get_lane(index), "priority", 0) < max(getattr(lane, "priority", 0) for lane in approaches)

