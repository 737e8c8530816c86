"""One planning step: a CILQR solve per candidate lane, and the best plan.

Candidates are the ego's lane and its neighbours across the road (where they exist). Each one's
centre is fitted as the reference curve over the horizon's reach; the road edges are the outermost
lanes' edges measured from that reference; obstacles are predicted over the horizon and turned into
ellipses. The plans whose true constraints all hold are kept, and the lowest cost wins, with a
``lane_change_cost`` added per lane a plan crosses. When none holds, the least violating
plan is returned and marked infeasible (the closed-loop layer decides what to do with it).

    >>> import cilqr_agent as ca
    >>> plan = ca.plan_snapshot({
    ...     "ego": {"x": 0.0, "y": 0.0, "heading": 0.0, "speed": 25.0},
    ...     "obstacles": [{"x": 30.0, "y": 0.0, "vx": 15.0, "vy": 0.0}],
    ...     "lanes": [{"id": 0, "center": [[-50, 0], [500, 0]], "width": 4.0},
    ...               {"id": 1, "center": [[-50, 4], [500, 4]], "width": 4.0}],
    ...     "ego_lane": 0, "desired_speed": 25.0})
    >>> plan.lane, plan.feasible
    (1, True)
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..config import PlannerConfig, as_config
from ..core.drivable import PROFILE_SPACING, RoadProfile, centred_reference, road_profile
from ..core.dynamics import ACC_LEVEL, STEER_LEVEL, THETA, V, bicycle_steering, bicycle_yaw_rate
from ..core.problem import Obstacles, Problem, braking_shortfall, comfortable_braking
from ..core.reference import ReferenceCurve, frenet_on_polyline, points_on_polyline, project_on_polyline
from ..core.solver import CILQRSolver, SolveResult, Status
from .prediction import predict_obstacles
from .scene import DEFAULT_LENGTH, Scene, WarmStart
from .traffic import Courtesy, LaneTraffic, courtesy, lane_traffic
from .snapshot import parse_snapshot
from .timing import StageTimes

LEAVING_TIME = 2.0  # [s] a plan into another lane keeps the time gap to its own lane's leader this long
LEAVING_MIN_SPEED = 2.0  # [m/s] ... when that leader moves at least this fast
STOPPED_LEADER_CLEARANCE = 8.0  # [m] added to the gap kept behind a leader slower than that (room to pull out)
# The reference curve's window along its lane (see reference_reach).
REFERENCE_BEHIND = 20.0  # [m] the reference starts this far behind the ego
PROFILE_BEHIND = 10.0    # [m] the road's edges are measured from this far behind the ego on (its rear corners, a margin)
REACH_MIN_SPEED = 5.0    # [m/s] the reach assumes at least this speed, so a slow ego still looks ahead
REACH_FACTOR = 1.2       # [-] the reach covers this multiple of the horizon's travel at that speed
REACH_MARGIN = 20.0      # [m] and this much beyond it
# A lane to move into is not solved where braking at once leaves the gap to its leader short of the headway floor by
# more than this: no plan could keep the floor (steering over gains a plan a few tenths of a metre of arc length at
# most), and such hopeless solves took half of a highway step's iterations.
SCREEN_SHORTFALL = 2.0   # [m]


@dataclass(frozen=True)
class Candidate:
    """The outcome of one candidate lane's solve."""

    lane: int
    score: float          # cost used to rank candidates (with the lane-change cost)
    result: SolveResult
    problem: Problem
    tier: str = "comfort"              # the limits it was solved at ("comfort" or "emergency")
    courtesy: Courtesy | None = None   # for a plan into another lane: what it asks of that lane's follower
    progress: float = np.nan           # the distance its plan drives over the horizon [m]
    arrives: bool = True               # for a plan into another lane: it ends inside that lane
    escape: bool = False               # solved with the scene's escape lanes as road too

    @property
    def acceptable(self) -> bool:
        """Collision-free within its tier's limits, and, into another lane, ends there and is courteous to the
        follower of that lane."""
        return self.result.feasible and self.arrives and (self.courtesy is None or self.courtesy.courteous)


@dataclass(frozen=True)
class Plan:
    """One planned trajectory, world frame, SI units.

    Attributes:
        t: ``(N+1,)`` times [s]; xy: ``(N+1, 2)`` [m]; heading: ``(N+1,)`` [rad]; speed: ``(N+1,)`` [m/s].
        acceleration, steering, yaw_rate: ``(N,)`` per step [m/s^2], [rad], [rad/s].
        controls: ``(N, 2)`` the solver's controls (``[jerk, steering rate]``, ``[a, delta]`` or ``[a, omega]``
            by model); acceleration and steering are always the levels to apply over each step.
        cost: the chosen solve's barrier-augmented cost; iterations: its iterations, from every start it tried
            (see ``SolveResult.attempts``); status; solve_time_s: the whole planning step's solve time (all
            candidates) [s]; lane: the target lane id.
        max_violation: ``max(0, c)`` over the plan's scaled constraints (0: all hold).
        candidates: every candidate's outcome.
        feasible: the violation is within the barrier's ``violation_tolerance``.
    """

    t: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    acceleration: np.ndarray
    steering: np.ndarray
    yaw_rate: np.ndarray
    controls: np.ndarray
    cost: float
    iterations: int
    status: Status
    solve_time_s: float
    lane: int
    max_violation: float
    model: str
    candidates: tuple[Candidate, ...] = ()

    feasible: bool = True


    @property
    def states(self) -> np.ndarray:
        """``(N+1, 4)`` states ``[px, py, v, theta]``."""
        return np.column_stack([self.xy, self.speed, self.heading])


@dataclass(frozen=True)
class LaneProblem:
    """The arguments of :meth:`Problem.build` for one candidate lane, gathered before the problem is assembled: a
    lane to move into whose leader is too close is screened out by its braking shortfall alone."""

    x0: np.ndarray
    reference: ReferenceCurve
    config: PlannerConfig
    desired_speed: float
    road: tuple[float, float]
    road_profile: RoadProfile | None
    obstacles: Obstacles
    u_prev: np.ndarray
    tier: str
    leader_s: np.ndarray | None     # (see Problem.build's arguments of these names)
    leader_length: float
    headway_recovery: bool | np.ndarray
    leader_stopped: np.ndarray | None

    def braking_shortfall(self) -> float:
        """The problem's :attr:`Problem.braking_shortfall`, without assembling it."""
        return braking_shortfall(self.x0, self.reference, self.config, leader_s=self.leader_s,
                                 leader_length=self.leader_length, headway_recovery=self.headway_recovery,
                                 leader_stopped=self.leader_stopped, tier=self.tier, u_prev=self.u_prev)

    def build(self, times: StageTimes) -> Problem:
        """The problem, its assembly timed as the ``problem`` stage of ``times``."""
        with times.stage("problem"):
            return Problem.build(self.x0, self.reference, self.config, desired_speed=self.desired_speed,
                                 road=self.road, road_profile=self.road_profile, obstacles=self.obstacles,
                                 u_prev=self.u_prev, tier=self.tier, leader_s=self.leader_s,
                                 leader_length=self.leader_length, headway_recovery=self.headway_recovery,
                                 leader_stopped=self.leader_stopped)


class Planner:
    """Plans on scenes; keeps one solver (and its workspace) across calls."""

    def __init__(self, config: PlannerConfig | dict | str | None = None) -> None:
        self.config = as_config(config)
        self.solver = CILQRSolver(self.config.solver, self.config.barrier)
        self.times = StageTimes()  # where the steps' time goes (cleared by whoever reads it)
        self.screened: dict[int, float] = {}  # lanes the last solve_candidates left out: their braking shortfall [m]

    def plan(self, scene: Scene, warm_starts: dict[int, WarmStart] | None = None, tier: str = "comfort",
             escape: bool = False) -> Plan:
        """Solve every candidate lane of ``scene`` and return the best plan (headless planning); with ``escape``,
        the scene's escape lanes are road too.

        ``warm_starts`` maps a lane id to a :class:`WarmStart` (default: the scene's own); the scene's
        ``previous_controls`` serve lanes without one; the rest start cold. The lanes solved are the
        scene's ``candidate_lanes`` when it lists them, else :meth:`candidate_lanes`.
        """
        if scene.candidate_lanes is not None:
            lanes = [scene.lanes[scene.lane_position(i)] for i in scene.candidate_lanes]
        else:
            lanes = self.candidate_lanes(scene)
        self.times.clear()
        candidates = self.solve_candidates(scene, lanes, scene.warm_starts if warm_starts is None else warm_starts,
                                           tier=tier, escape=escape)
        return self.make_plan(best_candidate(candidates), candidates, scene)

    def solve_candidates(self, scene: Scene, lanes, warm_starts: dict[int, WarmStart] | None = None,
                         tier: str = "comfort", u_prev: np.ndarray | None = None,
                         escape: bool = False) -> list[Candidate]:
        """One CILQR solve per lane in ``lanes`` (in that order) at the ``tier``'s limits; ranked by cost plus
        the lane-change cost. A plan into another lane is judged for courtesy to that lane's follower. With
        ``escape``, the road takes in the scene's escape lanes (a swerve around a crash ahead).
        ``u_prev`` replaces the scene's previous action in the problems' first-stage change terms only (a
        shield's tracking of a proposal); the scene's stays the ego's present acceleration.

        With ``behaviour.step_time_budget_s`` the solves share that budget: each gets what is left of
        it (anytime: a solve cut short returns its best iterate with ``Status.TIME_BUDGET``), and lanes
        not reached in time are not candidates. The first lane (the ego's) is always solved.

        A lane to move into whose leader is too close for any plan to keep the headway floor (braking at once at
        the tier's limits leaves the gap ``SCREEN_SHORTFALL`` short of it) is not solved either: ``screened``
        holds those lanes with their shortfall [m].
        """
        cfg = self.scene_config(scene)
        times = self.times
        with times.stage("prediction"):
            obstacles = self._obstacles(scene, cfg)
        anchors = lane_anchors(scene, scene.escape_lanes if escape else ())
        candidates = []
        own_lane = scene.lanes[scene.lane_position(scene.ego_lane)]
        with times.stage("traffic"):
            own_traffic = lane_traffic(own_lane.center, own_lane.width, scene.ego.state[:2], obstacles.centers,
                                       cfg.dt)
        budget = cfg.behaviour.step_time_budget_s
        deadline = None if budget is None else time.perf_counter() + budget
        self.screened = {}
        for lane in lanes:
            remaining = None if deadline is None else deadline - time.perf_counter()
            if remaining is not None and remaining <= 0.0 and candidates:
                break  # the step's budget is spent: the lanes solved so far are the candidates
            with times.stage("traffic"):
                traffic = own_traffic if lane.id == scene.ego_lane else \
                    lane_traffic(lane.center, lane.width, scene.ego.state[:2], obstacles.centers, cfg.dt)
            parts = self._lane_problem(scene, lane, cfg, obstacles, anchors, tier=tier, traffic=traffic,
                                       own=own_traffic, u_prev=u_prev, escape=escape)
            if lane.id != scene.ego_lane:
                with times.stage("problem"):
                    shortfall = parts.braking_shortfall()
                if shortfall > SCREEN_SHORTFALL:  # (screened before its problem is assembled)
                    self.screened[lane.id] = shortfall
                    continue
            problem = parts.build(times)
            warm = (warm_starts or {}).get(lane.id)
            U0, q1, q2 = (warm.controls, warm.q1, warm.q2) if warm is not None else (scene.previous_controls, None, None)
            if U0 is not None and np.shape(U0) != (cfg.horizon, 2):
                U0, q1, q2 = None, None, None  # a warm start of another horizon is no use: start cold
            own = cfg.solver.time_budget_s
            limit = own if remaining is None else (max(remaining, 0.0) if own is None else min(own, max(remaining, 0.0)))
            result = self.solver.solve(problem, U0, q1=q1, q2=q2, time_budget_s=limit)
            times.solve(lane.id, tier, result.solve_time_s)
            lanes_across = abs(scene.lane_position(lane.id) - scene.lane_position(scene.ego_lane))
            score = result.cost + cfg.lane_change_cost * lanes_across
            changing = lane.id != scene.ego_lane
            kindness = self._courtesy(scene, lane, traffic, result, cfg) if changing else None
            # A plan into another lane that ends elsewhere (between lanes, or past a slow car on the far side of
            # the ego's lane) is no lane change into that lane, however cheap.
            arrives = not changing or abs(problem.reference.project(result.states[-1, :2])[1]) <= lane.width / 2
            candidates.append(Candidate(lane.id, score, result, problem, tier, kindness,
                                        self._progress(scene, result), arrives, escape))
        return candidates

    @staticmethod
    def _courtesy(scene: Scene, lane, traffic: LaneTraffic, result: SolveResult, cfg: PlannerConfig) -> Courtesy:
        """MOBIL's safety criterion for the follower of ``lane`` along the plan ``result``."""
        j = traffic.follower
        follower = scene.obstacles[j] if j is not None else None
        return courtesy(lane.center, lane.width, result.states[:, :2], result.states[:, V], traffic,
                        follower.speed if follower else 0.0, ego_length=cfg.ego_length,
                        follower_length=follower.length if follower else 0.0,
                        max_deceleration=cfg.behaviour.courtesy_deceleration,
                        min_headway=cfg.safety.min_time_headway)

    @staticmethod
    def _progress(scene: Scene, result: SolveResult) -> float:
        """The distance the plan drives over the horizon [m] (its path length: measured along a lane, a plan
        into the inner lane of a bend would seem to gain what it only cuts)."""
        return float(np.sum(np.hypot(*np.diff(result.states[:, :2], axis=0).T)))

    def evaluate(self, scene: Scene, lane_id: int, controls: np.ndarray, tier: str = "comfort") -> Candidate:
        """The outcome of fixed ``controls`` on lane ``lane_id``'s problem at the ``tier``'s limits, without
        optimising."""
        cfg = self.scene_config(scene)
        lane = scene.lanes[scene.lane_position(lane_id)]
        problem = self.problem(scene, lane, cfg, self._obstacles(scene, cfg), lane_anchors(scene), tier=tier)
        result = self.solver.evaluate(problem, controls)
        return Candidate(lane_id, result.cost, result, problem, tier)

    def problem(self, scene: Scene, lane, cfg: PlannerConfig, obstacles: Obstacles, anchors: dict, *,
                tier: str = "comfort", traffic: LaneTraffic | None = None,
                own: LaneTraffic | None = None, u_prev: np.ndarray | None = None, escape: bool = False) -> Problem:
        """The CILQR problem of following ``lane``: its fitted centre, the road edges, the obstacles, and
        the time gap to the lane's leader.

        ``anchors`` are :func:`lane_anchors` of the scene (computed once per planning step); ``traffic`` and
        ``own`` are :func:`~cilqr_agent.planning.traffic.lane_traffic` of the lane and of the ego's lane (computed
        here when None). A plan into another lane keeps its time gap to the ego lane's leader too for the first
        ``LEAVING_TIME`` seconds, while it is still leaving the lane.
        """
        return self._lane_problem(scene, lane, cfg, obstacles, anchors, tier=tier, traffic=traffic, own=own,
                                  u_prev=u_prev, escape=escape).build(self.times)

    def _lane_problem(self, scene: Scene, lane, cfg: PlannerConfig, obstacles: Obstacles, anchors: dict, *,
                      tier: str, traffic: LaneTraffic | None, own: LaneTraffic | None, u_prev: np.ndarray | None,
                      escape: bool) -> LaneProblem:
        """What :meth:`problem` assembles its problem from (see there), gathered before it is assembled."""
        s_ego = anchors[lane.id][0]
        reach = reference_reach(scene.ego.speed, scene.desired_speed, cfg)
        with self.times.stage("references"):
            reference = ReferenceCurve.fit(lane.center, s_ego - REFERENCE_BEHIND, s_ego + reach,
                                           spacing=cfg.reference_spacing)
            escape_lanes = scene.escape_lanes if escape else ()
            road = road_edges(scene, reference, anchors, escape_lanes)
            profile = None
            if scene.drivable is not None:
                # Samples no closer than half the plan's step at the ego's speed (up to 4 m): finer than the stages
                # see the road, they only cost time.
                spacing = min(max(PROFILE_SPACING, 0.5 * scene.ego.speed * cfg.dt), 2 * PROFILE_SPACING)
                profile = road_profile(scene.drivable, reference, lanes=road, half_length=cfg.ego_length / 2,
                                       s_from=s_ego - PROFILE_BEHIND, spacing=spacing)
                # Where the road leaves a car on the lane's centre too little room (lanes that meet at an angle),
                # the reference moves into the road.
                moved = centred_reference(reference, profile, cfg.ego_width / 2 + cfg.safety.road_margin,
                                          cfg.ego_length / 2, spacing=cfg.reference_spacing)
                if moved is not None:
                    reference, profile = moved
                    road = road_edges(scene, reference, anchors, escape_lanes)
        if u_prev is None:
            u_prev = scene.previous_action if scene.previous_action is not None else np.zeros(2)
        with self.times.stage("problem"):
            leader_s, leader_length, recovery, stopped = self._leader(scene, lane, cfg, obstacles, reference,
                                                                      traffic, own)
        return LaneProblem(scene.ego.state, reference, cfg, scene.desired_speed, road, profile, obstacles, u_prev,
                           tier, leader_s, leader_length, recovery, stopped)

    @staticmethod
    def _leader(scene: Scene, lane, cfg: PlannerConfig, obstacles: Obstacles, reference: ReferenceCurve,
                traffic: LaneTraffic | None, own: LaneTraffic | None):
        """The leader the plan along ``lane`` keeps its time gap to: ``(leader_s, leader_length, recovery,
        stopped)``, its arc length on ``reference`` per step (None: no leader), its length [m], whether a short
        gap to it may take braking to reopen and where it stands still (:meth:`Problem.build`'s
        ``headway_recovery`` and ``leader_stopped``)."""
        x0 = scene.ego.state
        if traffic is None:
            traffic = lane_traffic(lane.center, lane.width, x0[:2], obstacles.centers, cfg.dt)
        leader_s, leader_length = leader_on_reference(scene, traffic, reference, cfg.safety.standstill_gap)
        # In the ego's own lane a short gap to the leader may take braking to reopen; not elsewhere.
        recovery, stopped = True, leader_stopped(scene, traffic)
        if scene.stop_point is not None:
            # A stop line: a car standing just beyond it, kept the standstill gap from (no room to pull out). Its
            # time gap gives way to comfortable braking (the behaviour sets the line only where that stops the ego
            # before it), not to braking at the vehicle's limits as behind a car that stands still.
            line = reference.project(scene.stop_point)[0] + 0.5 * DEFAULT_LENGTH
            line_s = np.full(cfg.horizon + 1, line)
            binds = ~(leader_s <= line_s) if leader_s is not None else np.ones(cfg.horizon + 1, dtype=bool)
            leader_s = line_s if leader_s is None else np.fmin(leader_s, line_s)
            stopped = np.where(binds, False, stopped)
            leader_length = max(leader_length, DEFAULT_LENGTH)
        if lane.id != scene.ego_lane:
            recovery = False  # no cutting in behind the new lane's leader
            if own is None:
                here = scene.lanes[scene.lane_position(scene.ego_lane)]
                own = lane_traffic(here.center, here.width, x0[:2], obstacles.centers, cfg.dt)
            ahead, ahead_length = leader_on_reference(scene, own, reference, cfg.safety.standstill_gap)
            if ahead is not None:
                # A stopped vehicle is steered around, its ellipse keeping the distance, not followed.
                stopped_ahead = leader_stopped(scene, own)
                leaving = (cfg.dt * np.arange(cfg.horizon + 1) < LEAVING_TIME) & ~stopped_ahead
                ahead = np.where(leaving, ahead, np.nan)
                # Where the ego lane's leader binds at the start, a short gap to it may recover as in that lane.
                own_leads = np.isfinite(ahead[0]) and (leader_s is None or not ahead[0] > leader_s[0])
                recovery = bool(own_leads)
                stopped = stopped_ahead if own_leads else stopped
                leader_s = ahead if leader_s is None else np.fmin(leader_s, ahead)
                leader_length = max(leader_length, ahead_length)
        return leader_s, leader_length, recovery, stopped

    def candidate_lanes(self, scene: Scene):
        """The ego's lane, then the lanes up to ``behaviour.lane_span`` across on either side that do
        not end soon (nearest first)."""
        i = scene.lane_position(scene.ego_lane)
        beh = self.config.behaviour
        order = [i]
        for offset in range(1, beh.lane_span + 1):
            for j in (i - offset, i + offset):
                lane = scene.lanes[j] if 0 <= j < len(scene.lanes) else None
                if lane is not None and (lane.ends_after is None or lane.ends_after >= beh.min_lane_length):
                    order.append(j)
        return [scene.lanes[j] for j in order]

    def scene_config(self, scene: Scene) -> PlannerConfig:
        """The config with the scene's own ``dt``, ``horizon`` and ego size."""
        changes = {}
        if scene.dt is not None and scene.dt != self.config.dt:
            changes["dt"] = scene.dt
        if scene.horizon is not None and scene.horizon != self.config.horizon:
            changes["horizon"] = scene.horizon
        if scene.ego.length != self.config.ego_length:
            changes["ego_length"] = scene.ego.length
        if scene.ego.width != self.config.ego_width:
            changes["ego_width"] = scene.ego.width
        return self.config.replace(**changes) if changes else self.config

    def make_plan(self, chosen: Candidate, candidates, scene: Scene) -> Plan:
        """The :class:`Plan` of a candidate, with the step's total solve time."""
        cfg = self.scene_config(scene)
        return plan_from_result(chosen.result, chosen.lane, cfg, solve_time_s=total_solve_time(candidates),
                                candidates=tuple(candidates))

    @staticmethod
    def _obstacles(scene: Scene, cfg: PlannerConfig) -> Obstacles:
        """The predicted ellipses; those the ego could not keep out of by braking comfortably are shrunk to what
        that braking keeps (:meth:`Obstacles.around`). Both tiers plan around these: the emergency tier, which
        may brake harder, then has room left where the comfort tier had too little."""
        centers, headings = predict_obstacles(scene.obstacles, cfg.horizon, cfg.dt)
        lengths, widths = [o.length for o in scene.obstacles], [o.width for o in scene.obstacles]
        path_xy, path_heading = braking_path(scene, cfg)
        kept = followers_behind(scene, centers, path_xy, lengths, cfg.safety.standstill_gap)
        held = np.any(kept != centers, axis=(0, 2))  # the followers predicted to stop behind the ego
        ellipses = Obstacles.for_config(kept, headings, lengths, widths, [o.speed for o in scene.obstacles], cfg)
        moving = [o.speed >= LEAVING_MIN_SPEED for o in scene.obstacles]
        return ellipses.around(path_xy, path_heading, cfg, lengths, widths, moving, held=held)


def braking_path(scene: Scene, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The ego's poses ``(N+1, 2)``, headings ``(N+1,)`` while it brakes at once, comfortably
    (:func:`~cilqr_agent.core.problem.comfortable_braking`), along its lane at its present offset from the
    centre."""
    a0 = float(scene.previous_action[0]) if scene.previous_action is not None else 0.0
    dist, _ = comfortable_braking(scene.ego.speed, a0, cfg)
    center = scene.lanes[scene.lane_position(scene.ego_lane)].center
    s0, offset, _ = project_on_polyline(center, scene.ego.state[:2])
    xy, heading = points_on_polyline(center, s0 + dist)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    return xy + offset * normal, heading


def followers_behind(scene: Scene, centers: np.ndarray, path_xy: np.ndarray, lengths,
                     standstill_gap: float) -> np.ndarray:
    """The predicted centres ``(N+1, J, 2)`` with the vehicles behind the ego in its lane kept behind its comfortable
    braking path ``path_xy`` (by half of both lengths and ``standstill_gap``): a follower brakes for the ego (as
    highway-env's IDM traffic does) instead of driving through it at its present speed, which no plan could
    escape once the ego waits at a junction. Each is moved back along its own predicted path."""
    if not len(scene.obstacles):
        return centers
    own = scene.lanes[scene.lane_position(scene.ego_lane)]
    s0, d0 = frenet_on_polyline(own.center, centers[0])           # (J,): where each is now
    s_path, _ = frenet_on_polyline(own.center, path_xy)           # (N+1,)
    behind = (np.abs(d0) < own.width / 2) & (s0 < s_path[0])
    if not behind.any():
        return centers
    out = centers.copy()
    for j in np.flatnonzero(behind):
        # How far it may drive along its own predicted path: up to where the ego's braking path is then (a path
        # that turns off the ego's lane is measured the same way, by the distance driven along it).
        driven = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(centers[:, j], axis=0).T))])
        room = s_path - 0.5 * (scene.ego.length + lengths[j]) - standstill_gap - s0[j]
        if np.all(driven <= room):
            continue  # it stays behind anyway
        along = np.minimum(driven, np.maximum(room, 0.0))
        out[:, j, 0] = np.interp(along, driven, centers[:, j, 0])
        out[:, j, 1] = np.interp(along, driven, centers[:, j, 1])
    return out


def leader_stopped(scene: Scene, traffic: LaneTraffic) -> np.ndarray:
    """``(N+1,)`` whether the lane's leader at each step moves slower than ``LEAVING_MIN_SPEED`` (False where
    there is none)."""
    speeds = np.array([ob.speed for ob in scene.obstacles] or [0.0])
    return (traffic.leader >= 0) & (speeds[np.maximum(traffic.leader, 0)] < LEAVING_MIN_SPEED)


def leader_on_reference(scene: Scene, traffic: LaneTraffic, reference: ReferenceCurve, standstill_gap: float = 0.0):
    """The lane's leader at each step as an arc length on ``reference`` ``(N+1,)`` (NaN where there is none)
    and the length of the nearest one [m]: the lane's own arc lengths, shifted to the reference's at the ego
    (the two measure the same curve)."""
    steps = traffic.leader.shape[0]
    has = traffic.leader >= 0
    if not has.any():
        return None, DEFAULT_LENGTH
    s_ref_ego, _, _ = reference.project(scene.ego.state[:2])
    j = np.maximum(traffic.leader, 0)  # the leader at each step (any obstacle where there is none: masked)
    leader_s = np.where(has, traffic.s[np.arange(steps), j] - traffic.s_ego + s_ref_ego, np.nan)
    # Behind a stopped vehicle the ego keeps room to pull out around it later (no more than it has now: it
    # cannot back away).
    stopped = np.array([ob.speed < LEAVING_MIN_SPEED for ob in scene.obstacles])[j]
    lengths = np.array([ob.length for ob in scene.obstacles])[j]
    room = traffic.s[0, j] - traffic.s_ego - 0.5 * (lengths + scene.ego.length) - standstill_gap
    clearance = np.clip(room, 0.0, STOPPED_LEADER_CLEARANCE)
    leader_s = np.where(has & stopped, leader_s - clearance, leader_s)
    first = int(traffic.leader[np.argmax(has)])
    return leader_s, scene.obstacles[first].length


def total_solve_time(candidates) -> float:
    """The planning step's solver time: all candidates' solves [s]."""
    return sum(c.result.solve_time_s for c in candidates)


def reference_reach(speed: float, desired_speed: float, cfg: PlannerConfig) -> float:
    """How far ahead of the ego the reference curve must reach [m]: the horizon's travel at the larger of
    ``speed`` and ``desired_speed`` [m/s] (at least ``REACH_MIN_SPEED``), times ``REACH_FACTOR``, plus
    ``REACH_MARGIN``."""
    return max(speed, desired_speed, REACH_MIN_SPEED) * cfg.horizon * cfg.dt * REACH_FACTOR + REACH_MARGIN


def best_candidate(candidates: list[Candidate]) -> Candidate:
    """The lowest score among the acceptable candidates; the least violating one when none is."""
    feasible = [c for c in candidates if c.acceptable]
    if feasible:
        return min(feasible, key=lambda c: c.score)
    return min(candidates, key=least_violating)


def least_violating(candidate: Candidate) -> tuple[float, float]:
    """The ranking of candidates none of which is acceptable: the smaller violation, then the lower score."""
    return candidate.result.max_violation, candidate.score


def lane_anchors(scene: Scene, extra: tuple = ()) -> dict[int, tuple[float, np.ndarray]]:
    """Per lane id, of the scene's lanes and the ``extra`` ones (escape lanes): the arc length along its centre of
    the point nearest the ego, and that point."""
    xy = scene.ego.state[:2]
    anchors = {}
    for lane in scene.lanes + tuple(extra):
        s, _, foot = project_on_polyline(lane.center, xy)
        anchors[lane.id] = (s, foot)
    return anchors


def road_edges(scene: Scene, reference: ReferenceCurve, anchors: dict, escape: tuple = ()) -> tuple[float, float]:
    """``(d_right, d_left)``: the outermost lanes' edges as offsets from ``reference`` beside the ego [m], of the
    scene's lanes and the ``escape`` lanes (some of ``scene.escape_lanes``, anchored in ``anchors`` too)."""
    lows, highs = [], []
    for lane in scene.lanes + tuple(escape):
        _, d, _ = reference.project(anchors[lane.id][1])
        lows.append(d - lane.width / 2)
        highs.append(d + lane.width / 2)
    return min(lows), max(highs)


def plan_snapshot(snapshot: dict, config: PlannerConfig | dict | str | None = None) -> Plan:
    """One headless planning step on a snapshot dict (see :mod:`cilqr_agent.planning.snapshot`)."""
    scene = parse_snapshot(snapshot)
    if config is None and "config" in snapshot:
        config = snapshot["config"]  # a snapshot saved by the agent carries its planner config
    return Planner(config).plan(scene)


def plan_from_result(r: SolveResult, lane: int, cfg: PlannerConfig, *, solve_time_s: float,
                     candidates: tuple[Candidate, ...] = ()) -> Plan:
    """A :class:`Plan` in world-frame quantities from a solver result: the levels the simulator is to apply
    over each step (for the rates model, those its state carries after the step)."""
    X, U = r.states, r.controls
    if cfg.model == "bicycle_rates":
        acceleration, steering = X[1:, ACC_LEVEL].copy(), X[1:, STEER_LEVEL].copy()
        yaw_rate = bicycle_yaw_rate(X[:-1, V], steering, cfg.ego_length)
    elif cfg.model == "bicycle":
        acceleration, steering = U[:, 0].copy(), U[:, 1].copy()
        yaw_rate = bicycle_yaw_rate(X[:-1, V], steering, cfg.ego_length)
    else:
        acceleration, yaw_rate = U[:, 0].copy(), U[:, 1].copy()
        speed = X[:-1, V]
        # Near standstill no steering gives a yaw rate: report straight wheels there.
        steering = bicycle_steering(yaw_rate, np.where(speed > 0.1, speed, np.inf), cfg.ego_length)
    return Plan(
        t=cfg.dt * np.arange(X.shape[0]), xy=X[:, :2].copy(), heading=X[:, THETA].copy(), speed=X[:, V].copy(),
        acceleration=acceleration, steering=steering, yaw_rate=yaw_rate, controls=U.copy(), cost=r.cost,
        iterations=r.total_iterations, status=r.status, solve_time_s=solve_time_s, lane=lane,
        max_violation=r.max_violation, model=cfg.model, candidates=candidates, feasible=r.feasible)
