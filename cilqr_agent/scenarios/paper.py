"""The paper's case studies run end to end, measured, and drawn in the paper's spirit.

    cilqr-agent paper --out results/paper          # or: python scripts/reproduce_paper.py --out results/paper

For each case (a preset of ``envs/``) one closed-loop episode of the CILQR agent, then:

* ``<case>-trajectory.png``: top-down paths; at a few times the footprints, the planned horizon and the
  obstacle ellipses the plan was solved against;
* ``<case>-profiles.png``: speed, acceleration, yaw rate and steering over time;
* ``<case>-distances.png``: the gap between the ego's footprint and each vehicle of the case (and the
  stop line) over time;
* ``curve_stop-reference.png``: the paper's Fig. 2 situation (the curve and its stop line alone) planned
  twice, with the paper's distance-to-curve offset and with time-indexed reference points (eq. 23),
  showing the pull of the latter;
* ``paper.json``: the measured figures of every case (:func:`analyse`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import PlannerConfig, as_config
from ..core.costs import V_DES, W_OFF, W_POINT
from ..evaluation.episode import EpisodeResult, run_episode
from ..evaluation.report import format_number, jsonable
from ..core.geometry import footprint, footprint_distance
from .envs import STOP_LINE_DEPTH
from .presets import Preset, load_preset

CASES = ("static_obstacle", "overtake", "lane_change", "curve_stop")
TITLES = {
    "static_obstacle": "static obstacle avoidance",
    "overtake": "overtaking a slow vehicle",
    "lane_change": "Case 2: lane change and car following",
    "curve_stop": "curve with a slower vehicle and a stop line (Fig. 2)",
}


@dataclass
class CaseRun:
    """One case's episode, with what the reports need from its env."""

    preset: Preset
    seed: int
    result: EpisodeResult
    road: Any                       # highway-env Road of the episode (for drawing and lane coordinates)
    rows: dict[str, int]            # role -> row of trace.others
    stop_line: np.ndarray | None    # (lanes, 2) stop line centres, or None
    stop_line_segments: np.ndarray | None  # (lanes, 2, 2) its ends across each lane, or None
    config: PlannerConfig


def run_case(name: str, seed: int = 0) -> CaseRun:
    """Run the preset ``name`` (see :data:`CASES`) once with the CILQR agent."""
    from ..agent.environment import make_env

    preset = load_preset(name)
    config = as_config(preset.planner)
    result = run_episode(preset.env_id, seed, config=config, env_config=preset.env_config)
    probe = make_env(preset.env_id, preset.env_config)
    probe.reset(seed=seed)  # the same road and vehicles as the episode had at its start
    base = probe.unwrapped
    others = [v for v in base.road.vehicles if v is not base.vehicle]
    rows = {role: others.index(v) for role, v in base.named_vehicles().items()}
    curve = hasattr(base, "stop_line_position")
    stop_line = base.stop_line_position if curve else None
    segments = base.stop_line_segments if curve else None
    probe.close()
    return CaseRun(preset=preset, seed=seed, result=result, road=base.road, rows=rows, stop_line=stop_line,
                   stop_line_segments=segments, config=result.config)


# --------------------------------------------------------------------------------------------------
# Measurements


def footprint_gaps(run: CaseRun) -> dict[str, np.ndarray]:
    """Per role, the distance between the ego's and that vehicle's footprints at every recorded time [m]."""
    ego = np.asarray(run.result.trace.ego)
    L, W = run.config.ego_length, run.config.ego_width
    gaps = {}
    for role, j in run.rows.items():
        gaps[role] = np.array([footprint_distance(footprint(e[0], e[1], e[3], L, W),
                                                  footprint(o[j, 0], o[j, 1], o[j, 2], 5.0, 2.0))
                               for e, o in zip(ego, run.result.trace.others)])
    return gaps


def stop_line_gaps(run: CaseRun) -> np.ndarray:
    """Per recorded time, how far the ego's front bumper is before the stop line along its lane [m]
    (negative once past it); the lane is the ego's at that time (its centre's nearest)."""
    ego = np.asarray(run.result.trace.ego)
    gaps = []
    for e in ego:
        index = run.road.network.get_closest_lane_index(e[:2], e[3])
        lane = run.road.network.get_lane(index)
        s_ego, _ = lane.local_coordinates(e[:2])
        arc = run.road.network.get_lane(("b", "c", index[2]))
        s_arc = arc.local_coordinates(run.stop_line[index[2]])[0]  # the line on this lane, along the arc
        s_line = {("a", "b"): lane.length + s_arc, ("b", "c"): s_arc}.get(index[:2], s_arc - arc.length)
        gaps.append(s_line - STOP_LINE_DEPTH / 2 - (s_ego + run.config.ego_length / 2))
    return np.array(gaps)


def lane_change_start(run: CaseRun, target_lane: int) -> int | None:
    """The first recorded time at which a corner of the ego's footprint lies in ``target_lane``."""
    ego = np.asarray(run.result.trace.ego)
    lane = run.road.network.get_lane(("0", "1", target_lane))
    for k, e in enumerate(ego):
        corners = footprint(e[0], e[1], e[3], run.config.ego_length, run.config.ego_width)
        if any(lane.on_lane(c) for c in corners):
            return k
    return None


def analyse(run: CaseRun) -> dict[str, Any]:
    """The case's figures: outcome, closest approach to each vehicle, and what the case is about."""
    m = run.result.metrics
    trace = run.result.trace
    ego = np.asarray(trace.ego)
    out: dict[str, Any] = {
        "env_id": run.preset.env_id, "seed": run.seed, "collision": m["collision"], "off_road": m["off_road"],
        "duration_s": m["duration_s"], "mean_speed_mps": m["mean_speed_mps"], "lane_changes": m["lane_changes"],
        "fallbacks": m["fallbacks"], "share_comfort_all": m["share_comfort_all"],
        "a_lat_max_abs_mps2": m["a_lat_max_abs_mps2"],
        "closest_approach_m": {role: float(np.min(g)) for role, g in footprint_gaps(run).items()},
    }
    name = run.preset.name
    if name in ("static_obstacle", "overtake"):
        j = run.rows["obstacle"]
        out["passed_obstacle"] = bool(ego[-1, 0] - trace.others[-1][j, 0] > run.config.ego_length)
    if name == "lane_change":
        out.update(_lane_change_figures(run))
    if name == "curve_stop":
        gaps = stop_line_gaps(run)
        out["stop_line_gap_final_m"] = float(gaps[-1])
        out["stop_line_gap_min_m"] = float(np.min(gaps))
        out["final_speed_mps"] = float(ego[-1, 2])
    return out


def _lane_change_figures(run: CaseRun) -> dict[str, Any]:
    """When the lane change began and how far the vehicle beside was then; the final following gap."""
    trace, cfg = run.result.trace, run.config
    ego = np.asarray(trace.ego)
    target = run.preset.env_config.get("target_lane", 1)
    lane = run.road.network.get_lane(("0", "1", target))
    k = lane_change_start(run, target)
    out: dict[str, Any] = {"lane_change_start_s": None if k is None else float(trace.t[k])}
    beside = trace.others[k][run.rows["beside"]] if k is not None else None
    if k is not None:
        s_ego = lane.local_coordinates(ego[k, :2])[0]
        s_beside = lane.local_coordinates(beside[:2])[0]
        out["beside_bumper_gap_at_start_m"] = float(abs(s_ego - s_beside) - cfg.ego_length)
        out["ego_ahead_of_beside_at_start"] = bool(s_ego > s_beside)
        # while the vehicle beside overlapped the ego lengthwise, how far the ego moved towards the target
        overlap = [i for i in range(k) if abs(lane.local_coordinates(ego[i, :2])[0]
                                               - lane.local_coordinates(trace.others[i][run.rows["beside"], :2])[0])
                   < cfg.ego_length]
        start_lane = run.road.network.get_lane(("0", "1", run.preset.env_config.get("ego_lane", 0)))
        drift = [abs(start_lane.local_coordinates(ego[i, :2])[1]) for i in overlap]
        out["lateral_drift_while_beside_m"] = float(max(drift)) if drift else 0.0
        out["steps_beside_before_start"] = len(overlap)
    # the final following gap to the nearest vehicle ahead in the target lane
    s_ego = lane.local_coordinates(ego[-1, :2])[0]
    ahead = [lane.local_coordinates(row[:2])[0] - s_ego for row in trace.others[-1]
             if lane.on_lane(row[:2]) and lane.local_coordinates(row[:2])[0] > s_ego]
    gap = (min(ahead) - cfg.ego_length) if ahead else None
    out["final_gap_m"] = None if gap is None else float(gap)
    out["final_speed_mps"] = float(ego[-1, 2])
    out["final_time_headway_s"] = None if gap is None or ego[-1, 2] <= 0 else float(gap / ego[-1, 2])
    out["t_safe_s"] = cfg.safety.t_safe
    out["in_target_lane_at_end"] = bool(lane.on_lane(ego[-1, :2]))
    return out


# --------------------------------------------------------------------------------------------------
# The paper's Fig. 2: time-indexed reference points against the distance to the curve


@dataclass
class ReferenceComparison:
    curve: Any                 # SolveResult with the distance-to-curve offset (the agent's)
    points: Any                # SolveResult with time-indexed reference points instead
    reference_points: np.ndarray  # (N+1, 2) the r_k [m]
    problem: Any               # the agent's problem (distance to the curve)
    road: Any                  # highway-env Road, for drawing
    stop_line_segments: np.ndarray


def compare_references(preset: Preset, seed: int = 0, ego_position: float = 50.0) -> ReferenceComparison:
    """The paper's Fig. 2: the ego on the curve's lead-in (``ego_position`` [m], no slower vehicle) must stop
    before the stop line. Its first planning step is solved twice from cold, as the agent does
    (``w_off d^2``) and with the paper's eq. 23 instead: points ``r_k`` on the lane centre advancing at the
    desired speed (``w_point |p_k - r_k|^2`` with the same weight, ``w_off = 0``); the same obstacles
    (the stop line) and road edges in both."""
    from ..agent.environment import make_env
    from ..agent.policy import CILQRPolicy
    from ..core.solver import CILQRSolver

    env = make_env(preset.env_id, {**preset.env_config, "slow_vehicle": False, "ego_position": ego_position})
    policy = CILQRPolicy(env, preset.planner)
    obs, _ = env.reset(seed=seed)
    policy(obs)
    road, segments = env.unwrapped.road, env.unwrapped.stop_line_segments
    env.close()
    plan = policy.last_plan
    if plan is None or not plan.candidates:
        raise RuntimeError(f"the curve's first planning step did not plan (mode {policy.last_mode}, errors "
                           f"{policy.diagnostics.errors}); nothing to compare")
    problem = next(c.problem for c in plan.candidates if c.lane == plan.lane)
    ref = problem.reference
    s0, _, _ = ref.project(problem.x0[:2])
    step = problem.weights[V_DES] * problem.model.dt
    points = np.array([ref.position(min(s0 + step * i, ref.s_end)) for i in range(problem.horizon + 1)])
    weights = problem.weights.copy()
    weights[W_POINT], weights[W_OFF] = weights[W_OFF], 0.0
    with_points = dataclasses.replace(problem, weights=weights, reference_points=points)
    solver = CILQRSolver(policy.config.solver, policy.config.barrier)
    return ReferenceComparison(curve=solver.solve(problem), points=solver.solve(with_points),
                               reference_points=points, problem=problem, road=road, stop_line_segments=segments)


def offsets_from_centre(result, reference) -> np.ndarray:
    """``(N+1,)`` signed distance of a plan's positions from the reference curve [m]."""
    return np.array([reference.project(x[:2])[1] for x in result.states])


# --------------------------------------------------------------------------------------------------
# Running all cases


def reproduce(out: str | Path, seed: int = 0, cases=CASES, progress: bool = True) -> dict[str, Any]:
    """Run every case, write the figures and ``paper.json`` into ``out``; returns the figures."""
    from ..evaluation import plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {}
    for name in cases:
        run = run_case(name, seed)
        figures = analyse(run)
        title = f"{TITLES.get(name, name)} ({run.preset.env_id}, seed {seed})"
        plots.plot_case_trajectory(run, out / f"{name}-trajectory.png", title)
        plots.plot_case_profiles(run, out / f"{name}-profiles.png", title)
        plots.plot_case_distances(run, footprint_gaps(run), stop_line_gaps(run) if run.stop_line is not None else None,
                                  out / f"{name}-distances.png", title)
        if name == "curve_stop":
            comparison = compare_references(run.preset, seed)
            curve_off = offsets_from_centre(comparison.curve, comparison.problem.reference)
            point_off = offsets_from_centre(comparison.points, comparison.problem.reference)
            figures["reference_comparison"] = {
                "max_offset_curve_m": float(np.max(np.abs(curve_off))),
                "max_offset_points_m": float(np.max(np.abs(point_off))),
                "peak_speed_curve_mps": float(np.max(comparison.curve.states[:, 2])),
                "peak_speed_points_mps": float(np.max(comparison.points.states[:, 2])),
                "max_violation_curve": comparison.curve.max_violation,
                "max_violation_points": comparison.points.max_violation}
            plots.plot_reference_comparison(comparison, curve_off, point_off, out / f"{name}-reference.png")
        report[name] = figures
        (out / "paper.json").write_text(json.dumps(jsonable(report), indent=1, allow_nan=False))  # kept case by case
        if progress:
            print(format_case(name, figures), flush=True)
    return report


def format_case(name: str, f: dict[str, Any]) -> str:
    line = (f"{name:16s} {'COLLISION' if f['collision'] else 'no collision'}, "
            f"{'off-road' if f['off_road'] else 'on the road'}, mean {f['mean_speed_mps']:.1f} m/s, "
            f"closest approach " + ", ".join(f"{role} {gap:.2f} m" for role, gap in f["closest_approach_m"].items()))
    if "passed_obstacle" in f:
        line += f"; passed the obstacle: {f['passed_obstacle']}"
    if "lane_change_start_s" in f:
        if f["lane_change_start_s"] is None:
            line += "; NO lane change"
        else:
            line += (f"; lane change began at {f['lane_change_start_s']:.1f} s with the vehicle beside "
                     f"{f['beside_bumper_gap_at_start_m']:.1f} m "
                     f"{'behind' if f['ego_ahead_of_beside_at_start'] else 'ahead'}")
        line += (f"; final gap {format_number(f['final_gap_m'], 1)} m at {f['final_speed_mps']:.1f} m/s "
                 f"(headway {format_number(f['final_time_headway_s'], 2)} s, t_safe {f['t_safe_s']:.2f} s)")
    if "stop_line_gap_final_m" in f:
        line += f"; stopped {f['stop_line_gap_final_m']:.1f} m before the stop line (final speed {f['final_speed_mps']:.2f} m/s)"
    if "reference_comparison" in f:
        r = f["reference_comparison"]
        line += (f"; Fig. 2 step: largest offset from the lane centre {r['max_offset_curve_m']:.2f} m with the "
                 f"distance to the curve vs {r['max_offset_points_m']:.2f} m with time-indexed points")
    return line
