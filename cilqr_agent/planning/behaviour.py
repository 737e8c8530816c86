"""Closed-loop behaviour around the planner: lane choice with commitment, warm starts, fallbacks.

Each step:

1. solve one CILQR per candidate lane (the ego's lane and its neighbours), each warm-started from
   that lane's previous solution shifted by one step (cold when there is none);
2. keep the acceptable plans (every scaled constraint satisfied: collision-free, at the comfort limits,
   keeping the time-gap floor to the lane's leader; and, into another lane, courteous to that lane's
   follower), then choose: a lane change in progress is kept while its plan stays acceptable
   (commitment); a new lane change needs its plan to beat staying by ``lane_change_cost`` plus the
   switch cost (its distance from the last plan over the whole horizon), to promise
   ``lane_change_gain`` metres more progress than staying, and may start only ``lane_hold_time``
   seconds after the last one ended. With a lane-change command
   (``behaviour.target_lane``) the candidates are the ego's lane and the next lane towards the
   commanded one, which is taken as soon as its plan is collision-free; once the ego's footprint is
   inside the commanded lane, that lane alone is the road (it follows its front vehicle);
3. when no comfortable plan is acceptable, the same lanes are solved again at the vehicle's physical
   limits (the emergency tier, ``Mode.EMERGENCY``); where none is acceptable either and the scene has escape
   lanes (the lane of the road back beside a two-way road's), once more with those as road too;
4. when no plan is acceptable at all, the fallback ladder: the previous plan shifted by one step if it is
   still collision-free; else the least violating plan of either tier if its violation stays below
   ``SOFT_VIOLATION`` (the margins of the ellipses still keep the footprints apart, or an emergency plan
   overshoots a limit of the vehicle's by a little: the planner's best effort); else braking in lane
   (``fallback_deceleration``, with a lane-keeping steering law).
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..config import PlannerConfig
from ..core.dynamics import N_STATE, bicycle_steering, rates_for_levels
from ..core.reference import frenet_on_polyline, project_on_polyline
from ..core.solver import SolveResult
from .modes import Mode
from .planner import Candidate, Plan, Planner, least_violating, plan_from_result, total_solve_time
from .scene import Lane, Scene, WarmStart
from .traffic import gap_speed

SOFT_VIOLATION = 0.2  # scaled: an ego circle at sqrt(0.8) = 89 % of an ellipse's size from its centre
RELAX_MARGIN = 0.05  # scaled constraint margin above which the warm-started barrier may relax
LANE_KEEPING_GAINS = (0.1, 0.8)  # steering per metre of offset [rad/m] and per radian of heading error


@dataclass(frozen=True)
class Decision:
    """What one behaviour step decided."""

    plan: Plan
    mode: Mode                   # PLANNED, EMERGENCY or one of the FALLBACK_* modes
    target_lane: int
    lane_change: bool            # the plan leaves the ego's lane
    lanes: tuple[int, ...] = ()  # the candidate lanes solved, in order
    notes: tuple[str, ...] = ()  # why lane changes were not taken (e.g. "lane change deferred: gap ...")
    warm_starts: dict[int, WarmStart] = field(default_factory=dict)  # what their solves started from
    scene: Scene | None = None   # the scene solved (a commanded lane being kept: that lane alone)


@dataclass
class _State:
    time: float = 0.0
    target_lane: int | None = None         # lane of a lane change in progress
    last_change_end: float = -np.inf       # when the last lane change ended [s]
    warm: dict[int, WarmStart] = field(default_factory=dict)  # lane id -> the next solve's start
    previous: Plan | None = None
    warned_target: bool = False            # behaviour.target_lane was not a lane of the road
    keeping_lane: bool = False             # the commanded lane is reached: its edges bound the plans
    yielding: bool = False                 # stopping at a yield line


class DrivingBehaviour:
    """Chooses the plan to drive at each step; keeps what a step needs from the one before."""

    def __init__(self, config: PlannerConfig) -> None:
        self.config = config
        self.planner = Planner(config)
        self._state = _State()

    def reset(self) -> None:
        self._state = _State()

    def command(self, *, target_lane: int | None, desired_speed: float | None) -> PlannerConfig:
        """A command for the next steps, as ``behaviour.target_lane`` and ``behaviour.desired_speed`` would give
        it (the lane to reach then keep, None: free choice; the speed to aim for [m/s], None: the lane's limit),
        changed between steps (a reinforcement-learning policy's meta actions). Returns the config in force."""
        beh = self.config.behaviour
        if (target_lane, desired_speed) != (beh.target_lane, beh.desired_speed):
            if target_lane != beh.target_lane:
                self._state.keeping_lane = self._state.warned_target = False  # a new lane to reach
            self.config = self.config.replace(behaviour=dataclasses.replace(
                beh, target_lane=target_lane, desired_speed=desired_speed))
            self.planner.config = self.config
        return self.config

    def step(self, scene: Scene) -> Decision:
        """The plan to drive on ``scene``. Where the ego's lane enters a junction without priority
        (``scene.yield_point``), a plan that would slow down past the line (waiting in the junction, across the path
        of traffic with priority), or would cross it without being comfortable (at the vehicle's limits, or a
        fallback), is not taken while the ego can still stop before it: the step is planned again
        with the line as a stop line (``scene.stop_point``). The free plan is looked at again at every step: once
        it crosses the junction without waiting in it (the gap has come), the stop line goes; while it would still
        wait there, a stop line once set stays, even where comfortable braking no longer stops before it."""
        st = self._state
        if scene.yield_point is None or scene.stop_point is not None:
            st.yielding = False
            return self._step(scene)
        line = dataclasses.replace(scene, stop_point=scene.yield_point)
        before = dataclasses.replace(st, warm=dict(st.warm))
        decision = self._step(scene)
        # Into the junction only on a comfortable plan: one at the vehicle's limits (or none) has no margin left for
        # the traffic with priority.
        unsure = decision.mode is not Mode.PLANNED and _past_line(decision.plan, scene).size > 0
        waits = unsure or _waits_past(decision.plan, scene)
        if not waits or not (before.yielding or _can_stop_before(scene, self.config)):
            self._state.yielding = False
            return decision
        self._state = before
        self._state.yielding = True
        return self._step(line)

    def _step(self, scene: Scene) -> Decision:
        st = self._state
        cfg = self.planner.scene_config(scene)
        if st.target_lane is not None and st.target_lane == scene.ego_lane:
            st.target_lane = None  # the lane change is done
            st.last_change_end = st.time
        command = self._commanded_lane(scene, cfg)
        if command is not None:
            if scene.ego_lane == command and _inside_lane(scene, command, cfg):
                # Arrived: keep the lane. Its edges become the road's, so the planner follows its front
                # vehicle (adaptive cruise) instead of passing it through another lane.
                scene = dataclasses.replace(scene, lanes=(scene.lanes[scene.lane_position(command)],))
                if not st.keeping_lane:
                    st.warm = {}  # plans that used the whole road are no start inside one lane: start cold
                st.keeping_lane = True
            lanes = self._lanes_towards(scene, command)
        elif (towards := route_lane(scene)) is not None:
            # The route needs a lane change: towards it as soon as a courteous plan does, at the speed of the lane
            # to enter (no hold time: an exit may be a few lane changes away).
            command = towards.id
            scene = _merging_into(scene, towards, cfg)
            lanes = [scene.lanes[scene.lane_position(scene.ego_lane)], towards]
        else:
            lanes = self.planner.candidate_lanes(scene)
            if st.time - st.last_change_end < cfg.behaviour.lane_hold_time:
                lanes = [lane for lane in lanes if lane.id in (scene.ego_lane, st.target_lane)]
            own = scene.lanes[scene.lane_position(scene.ego_lane)]
            lanes = [lane for lane in lanes if lane.route_changes <= own.route_changes]  # none away from the route
        warm_used = st.warm
        candidates = self.planner.solve_candidates(scene, lanes, warm_used)
        st.warm = self._warm_starts(candidates, cfg)
        chosen, mode = self._choose(candidates, scene, command), Mode.PLANNED
        notes = _deferrals(candidates, self.planner.screened)
        attempts = candidates  # every plan solved this step, for the fallback ladder
        if chosen is None and cfg.model == "bicycle_rates":
            # No comfortable plan: the same lanes at the vehicle's own limits, from the comfortable attempts.
            urgent_warm = st.warm
            urgent = self.planner.solve_candidates(scene, lanes, urgent_warm, tier="emergency")
            attempts = candidates + urgent
            chosen, mode = self._choose(urgent, scene, command), Mode.EMERGENCY
            if chosen is None and scene.escape_lanes and _cornered(urgent):
                # Still none, and no plan on the road keeps out of the ellipses even as far as the fallback's best
                # effort does: at the vehicle's limits with the lanes beside the road that are no lanes to drive in
                # (the road back's), for a swerve around a crash ahead that braking cannot stop short of. Short of
                # that, braking is the sturdier escape (a swerve planned past a car braking ahead at the last
                # moment meets it when it brakes harder than predicted).
                urgent = self.planner.solve_candidates(scene, lanes, urgent_warm, tier="emergency", escape=True)
                attempts = attempts + urgent
                chosen = self._choose(urgent, scene, command)
            if chosen is not None:
                candidates, warm_used = urgent, urgent_warm  # (what the step's snapshot replays)
                st.warm = self._warm_starts(urgent, cfg)
        if chosen is not None:
            plan = self.planner.make_plan(chosen, candidates, scene)
        else:
            plan, mode = self._fallback(scene, attempts, cfg)
        if plan.lane != scene.ego_lane and not mode.is_fallback:
            st.target_lane = plan.lane
        elif mode.is_fallback:
            st.target_lane = None
        st.previous = plan
        st.time += cfg.dt
        return Decision(plan=plan, mode=mode, target_lane=plan.lane, lane_change=plan.lane != scene.ego_lane,
                        lanes=tuple(c.lane for c in candidates), notes=notes,
                        warm_starts={c.lane: warm_used[c.lane] for c in candidates if c.lane in warm_used},
                        scene=scene)

    def _warm_starts(self, candidates: list[Candidate], cfg: PlannerConfig) -> dict[int, WarmStart]:
        return {c.lane: self._warm_start(c, cfg) for c in candidates if np.all(np.isfinite(c.result.controls))}

    @staticmethod
    def _warm_start(candidate: Candidate, cfg: PlannerConfig) -> WarmStart:
        """The shifted controls and the final barrier scale; the scale relaxes one level once the
        plan keeps a clear margin (``max c < -RELAX_MARGIN``), so it does not stay stiff for ever."""
        r = candidate.result
        q1 = r.q1
        if r.max_constraint < -RELAX_MARGIN:
            q1 = max(cfg.barrier.q1, q1 / cfg.barrier.growth)
        # The rates model holds its levels after the horizon (zero rates); the others repeat the last control.
        return WarmStart(shift_controls(r.controls, hold=cfg.model != "bicycle_rates"), q1, r.q2)

    def _choose(self, candidates: list[Candidate], scene: Scene, command: int | None) -> Candidate | None:
        feasible = {c.lane: c for c in candidates if c.acceptable}
        if not feasible:
            return None
        target = self._state.target_lane
        if target is not None and target in feasible:
            return feasible[target]  # commitment: finish the lane change
        if command is not None:
            towards = [c.lane for c in candidates if c.lane != scene.ego_lane and c.lane in feasible]
            if towards:
                return feasible[towards[0]]  # commanded: move over as soon as a collision-free plan does
        best = min(feasible.values(), key=lambda c: c.score + self._switch_cost(c))
        stay = feasible.get(scene.ego_lane)
        gain = self.config.behaviour.lane_change_gain
        if stay is not None and best.lane != stay.lane and not best.progress >= stay.progress + gain:
            return stay  # a new lane change needs a real gain in progress, not only a lower cost
        return best

    def _switch_cost(self, candidate: Candidate) -> float:
        """``switch_weight`` times the squared distance between the candidate's positions and the last plan's
        (shifted by the step), summed over the horizon: a plan that keeps to what was planned is preferred."""
        previous = self._state.previous
        xy = candidate.result.states[:, :2]
        if previous is None or previous.xy.shape != xy.shape:
            return 0.0
        return self.config.behaviour.switch_weight * float(np.sum((xy[:-1] - previous.xy[1:]) ** 2))

    def _commanded_lane(self, scene: Scene, cfg: PlannerConfig) -> int | None:
        """``behaviour.target_lane`` when the scene has that lane; a road without it gets free lane choice
        (warned once per episode, naming the lanes the road has)."""
        command = cfg.behaviour.target_lane
        if command is None:
            return None
        if command in [lane.id for lane in scene.lanes]:
            return command
        if not self._state.warned_target:
            warnings.warn(f"behaviour.target_lane={command} is not a lane of this road (lane ids "
                          f"{[lane.id for lane in scene.lanes]}); choosing lanes freely", stacklevel=3)
            self._state.warned_target = True
        return None

    def _lanes_towards(self, scene: Scene, command: int):
        """The ego's lane, and the next lane towards the commanded one (none once the ego is in it)."""
        here, there = scene.lane_position(scene.ego_lane), scene.lane_position(command)
        lanes = [scene.lanes[here]]
        if there != here:
            lanes.append(scene.lanes[here + (1 if there > here else -1)])
        return lanes

    def _fallback(self, scene: Scene, candidates: list[Candidate], cfg: PlannerConfig) -> tuple[Plan, Mode]:
        previous = self._state.previous
        if previous is not None and previous.controls.shape == (cfg.horizon, 2):
            try:
                lane = previous.lane if previous.lane in [l.id for l in scene.lanes] else scene.ego_lane
                shifted = self.planner.evaluate(scene, lane, shift_controls(previous.controls))
            except Exception:  # noqa: BLE001 - the ladder goes on to braking
                shifted = None
            if shifted is not None and shifted.result.feasible:
                return plan_from_result(shifted.result, shifted.lane, cfg, solve_time_s=total_solve_time(candidates),
                                        candidates=tuple(candidates)), Mode.FALLBACK_SHIFTED
        finite = [c for c in candidates if np.all(np.isfinite(c.result.controls))]
        least = min(finite, key=least_violating) if finite else None
        if least is not None and least.result.max_violation <= SOFT_VIOLATION:
            return self.planner.make_plan(least, candidates, scene), Mode.FALLBACK_BEST_EFFORT
        braking = self._braking(scene, candidates, cfg)
        if least is not None and _safer_than_braking(least.result, braking.result):
            # Braking would come closer still (a car coming up behind an ego stopping in a roundabout's ring, or
            # crossing its path where it would stop in an intersection): the least bad plan goes on.
            return self.planner.make_plan(least, candidates, scene), Mode.FALLBACK_BEST_EFFORT
        return plan_from_result(braking.result, braking.lane, cfg, solve_time_s=total_solve_time(candidates),
                                candidates=tuple(candidates)), Mode.FALLBACK_BRAKE

    def _braking(self, scene: Scene, candidates: list[Candidate], cfg: PlannerConfig) -> Candidate:
        """Full braking along the ego lane, evaluated: the steering that follows the lane's bend where the ego is,
        plus a proportional law back to its centre."""
        own = next((c for c in candidates if c.lane == scene.ego_lane), None)
        if own is None:
            own = self.planner.evaluate(scene, scene.ego_lane, np.zeros((cfg.horizon, 2)))
        reference = own.problem.reference
        s, offset, lane_heading = reference.project(scene.ego.state[:2])
        heading_error = np.arctan2(np.sin(scene.ego.heading - lane_heading), np.cos(scene.ego.heading - lane_heading))
        k_offset, k_heading = LANE_KEEPING_GAINS
        lo, hi = cfg.bounds.steering
        # Without the bend's own steering, braking through an exit's curve ran the car off the road.
        bend = float(np.clip(bicycle_steering(reference.curvature(s), 1.0, cfg.ego_length), lo, hi))
        levels = np.zeros((cfg.horizon, 2))
        levels[:, 0] = -cfg.behaviour.fallback_deceleration
        levels[:, 1] = bend
        levels[0, 1] = np.clip(bend - k_offset * offset - k_heading * heading_error, lo, hi)
        controls = levels_as_controls(levels, own.problem, cfg)
        return self.planner.evaluate(scene, own.lane, controls)


def _cornered(candidates: list[Candidate]) -> bool:
    """Whether every one of ``candidates`` comes into an ellipse deeper than ``SOFT_VIOLATION``."""
    return all(c.result.violations["obstacle"] > SOFT_VIOLATION for c in candidates)


def _safer_than_braking(plan: SolveResult, braking: SolveResult) -> bool:
    """Whether ``plan`` comes less close to the obstacles than ``braking`` does, and no further off the road (both
    violate, or no fallback would be asked for)."""
    v, b = plan.violations, braking.violations
    return v["obstacle"] < b["obstacle"] and v["road"] <= max(b["road"], plan.tolerance)


CLEAR_SPEED = 4.0  # [m/s] a plan past a yield line that slows below this (or below its speed there) is waiting in
                   # the junction, not driving through it (3 m/s let roundabout-v0's ego creep into the ring at
                   # 3.2 m/s behind one car and be hit by the next, seed 49, once the entry's narrowing slowed it)
SLOWING_TOLERANCE = 0.5  # [m/s]


def _along_ego_lane(scene: Scene, points) -> np.ndarray:
    """Arc lengths of ``points`` along the ego lane's centre [m]."""
    s, _ = frenet_on_polyline(scene.lanes[scene.lane_position(scene.ego_lane)].center, np.asarray(points, dtype=float))
    return s


def _past_line(plan: Plan, scene: Scene) -> np.ndarray:
    """The steps of ``plan`` at which the ego's front is past the yield line."""
    s = _along_ego_lane(scene, np.vstack([plan.xy, scene.yield_point]))
    return np.flatnonzero(s[:-1] + 0.5 * scene.ego.length > s[-1])


def _waits_past(plan: Plan, scene: Scene) -> bool:
    """Whether ``plan`` would wait in the junction, across the path of traffic with priority: it slows down to cross
    the yield line below ``CLEAR_SPEED`` (creeping in), or past the line below ``CLEAR_SPEED`` or its speed there
    (by more than ``SLOWING_TOLERANCE``). A plan that pulls away from the line through the junction does not."""
    past = _past_line(plan, scene)
    if not past.size:
        return False
    speed = np.asarray(plan.speed)
    at_line = speed[past[0]]
    creeping = at_line < CLEAR_SPEED and at_line < scene.ego.speed - SLOWING_TOLERANCE  # it slowed to cross
    return bool(creeping or speed[past].min() < min(at_line, CLEAR_SPEED) - SLOWING_TOLERANCE)


def _can_stop_before(scene: Scene, cfg: PlannerConfig) -> bool:
    """Whether braking at the comfort limit stops the ego's front the standstill gap before the yield line."""
    s_ego, s_line = _along_ego_lane(scene, np.vstack([[scene.ego.x, scene.ego.y], scene.yield_point]))
    room = s_line - s_ego - 0.5 * scene.ego.length - cfg.safety.standstill_gap
    speed = max(scene.ego.speed, 0.0)
    return bool(room >= 0.0 and speed**2 <= 2.0 * -cfg.comfort.acceleration[0] * room)


def route_lane(scene: Scene) -> Lane | None:
    """The lane next to the ego's that its route needs it to change into now, or None (none needed, or that lane
    is not in the scene)."""
    here = scene.lanes[scene.lane_position(scene.ego_lane)]
    if not here.route_side:
        return None
    return next((lane for lane in scene.lanes if lane.id == here.id + here.route_side), None)


def _merging_into(scene: Scene, lane: Lane, cfg: PlannerConfig) -> Scene:
    """The scene aiming at ``lane``'s speed limit where that is lower, and at the speed that brings the ego level
    with a gap of ``lane`` it may change into (:func:`~cilqr_agent.planning.traffic.gap_speed`): lower, to drop
    back, or higher, to catch up, no faster than its own lane allows. A commanded desired speed is kept."""
    beh, safety = cfg.behaviour, cfg.safety
    if beh.desired_speed is not None:
        return scene
    own = scene.desired_speed
    target = min(own, beh.speed_limit_factor * lane.speed_limit) if lane.speed_limit is not None else own
    aligning = gap_speed(lane.center, lane.width, (scene.ego.x, scene.ego.y), scene.ego.speed, scene.obstacles,
                         ego_length=scene.ego.length, min_headway=safety.min_time_headway,
                         standstill_gap=safety.standstill_gap)
    if aligning is None:
        desired = target
    elif aligning < scene.ego.speed:
        desired = min(target, aligning)
    else:
        desired = min(own, aligning)
    return dataclasses.replace(scene, desired_speed=float(desired))


def _deferrals(candidates: list[Candidate], screened: dict[int, float]) -> tuple[str, ...]:
    """Why lane changes were not taken: lanes whose leader is too close to solve for (``screened``: their braking
    shortfall [m]), the courtesy check's reasons, and plans that do not reach their lane."""
    notes = [f"lane change deferred: gap (lane {lane}'s leader is too close: braking at once would leave the gap "
             f"{short:.1f} m short of the headway floor)" for lane, short in screened.items()]
    for c in candidates:
        if c.courtesy is not None and not c.courtesy.courteous:
            notes.append(c.courtesy.reason)
        elif not c.arrives:
            notes.append(f"lane change to lane {c.lane} deferred: its plan does not reach the lane")
    return tuple(notes)


def levels_as_controls(levels: np.ndarray, problem, cfg: PlannerConfig) -> np.ndarray:
    """The model's controls ``(N, 2)`` that apply ``levels: (N, 2)`` ([a, delta] over each step): the levels
    themselves, or for the rates model the rates from the levels applied last (which may exceed its rate
    bounds: braking hard at once is what a fallback is for)."""
    if cfg.model != "bicycle_rates":
        return levels
    return rates_for_levels(levels, problem.x0[N_STATE:], cfg.dt)


def _inside_lane(scene: Scene, lane_id: int, cfg: PlannerConfig) -> bool:
    """Whether the ego's footprint lies inside lane ``lane_id`` (with the road margin), by its centre's
    offset from the lane centre plus the half extent of its rotated rectangle across the lane."""
    lane = scene.lanes[scene.lane_position(lane_id)]
    _, offset, foot = project_on_polyline(lane.center, scene.ego.state[:2])
    i = int(np.argmin(np.hypot(*(lane.center - foot).T)))
    j = min(i + 1, len(lane.center) - 1)
    a, b = lane.center[max(j - 1, 0)], lane.center[j]
    lane_heading = np.arctan2(b[1] - a[1], b[0] - a[0])
    e = scene.ego.heading - lane_heading
    half_across = 0.5 * (scene.ego.length * abs(np.sin(e)) + scene.ego.width * abs(np.cos(e)))
    return abs(offset) + half_across + cfg.safety.road_margin <= lane.width / 2


def shift_controls(U: np.ndarray, hold: bool = True) -> np.ndarray:
    """The receding-horizon warm start: ``U: (N, 2)`` shifted by one step (the first control dropped), the
    last control repeated (``hold``) or zero (rates: the levels then stay as they are)."""
    return np.concatenate([U[1:], U[-1:] if hold else np.zeros_like(U[-1:])], axis=0)
