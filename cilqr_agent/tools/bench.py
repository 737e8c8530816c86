"""Solve-time benchmark of the CILQR solver, with IPOPT on the identical problem (``cilqr-agent bench``).

Scenario (:func:`make_scenario`): a straight road along +x with ``4`` lanes of ``4`` m (lane ``i`` centred
at ``y = 4 i`` [m]); the ego starts in lane 1 at ``x = 0`` with 25 m/s, its reference is that lane's
centre (or ``target_lane``'s). The obstacles are 5 m x 2 m cars at 15-25 m/s driving straight at
constant velocity (that is also their prediction), drawn from a seeded generator: obstacle 0 is a
slower car ahead in the ego's lane, the others go anywhere on the road except behind the ego in its
own lane (a constant-velocity car there would drive into an ego that brakes), never overlapping the
ego or each other at the start. Each drives up to ``LATERAL_JITTER`` off its lane centre: an ego exactly
behind a car is a symmetric saddle of the problem, and which way (if at all) a solver leaves it would
otherwise be decided by rounding.

One benchmark cell = one horizon ``N`` x one obstacle count, along one receding-horizon run of
``steps`` planning steps:

* step 0 builds the problem at the start; steps ``s >= 1`` apply the first control of the previous
  step's *chain* plan (below) through ``problem.model.step``, advance the obstacles by ``dt`` and
  rebuild the problem at the new state (``u_prev`` = the applied control);
* **cold**: every step's problem solved with ``U0 = None`` (the solver's cold start; it picks the best
  of a few open-loop manoeuvres: constant accelerations, a lane change to either side), IPOPT from zero
  controls: ``steps + 1`` samples;
* **warm**: steps ``1..steps`` solved from the previous chain plan shifted by one step (the last
  control repeated) and, unless ``barrier_warm=False``, from its final barrier ``q1`` and ``q2`` (as
  the closed loop does): ``steps`` samples. The chain plan is step 0's cold plan, then each step's warm
  plan, except that an infeasible warm plan (``SolveResult.feasible``) while that step's cold plan is feasible is
  replaced by the cold plan (a planner's fallback to a cold start; counted as ``reseeds``), so that
  one poor start does not poison the rest of the run;
* **IPOPT** solves the *same* problems (along the CILQR run's states): cold from zero controls and
  their rollout, warm from its own previous chain solution shifted by one step (multipliers too with
  ``warm_start_init_point``, unless ``ipopt_warm_duals=False``; the chain falls back to the cold
  solution when the warm solve fails and the cold one succeeds);
* **polish** (untimed diagnostics): IPOPT started at each feasible CILQR plan. When it stays in CILQR's
  basin, ``CILQR / polish`` is the cost of the barrier's margin (and of CILQR's stopping rule) alone,
  while ``CILQR / IPOPT`` also contains different local optima; a polish far below CILQR means the
  CILQR plan was no constrained local optimum (e.g. a saddle, such as following right behind a car).

One :class:`~cilqr_agent.core.solver.CILQRSolver` is reused throughout (it keeps its workspace), and each
cell starts with one untimed solve of each solver. The very first CILQR solve of the run (numba
compilation or on-disk cache load included) is timed on its own and reported as ``first_call_s``.

Costs and violations of both solvers are evaluated by the same function, :func:`evaluate_plan`: the
controls are rolled out through the model and the package's own kernels (``costs.tracking_cost``,
``costs.control_cost``, ``constraints.control_bound / road_constraints / ellipse_constraint``) give the
objective without barrier terms and ``max(0, c)`` per constraint kind, exactly as the solver's
``SolveResult.objective`` and ``SolveResult.violations`` define them.

Example:
    >>> from cilqr_agent.tools.bench import run_bench
    >>> results = run_bench(horizons=(10,), obstacle_counts=(1,), steps=2, ipopt=False)
    >>> sorted(results["cells"][0])
    ['cold', 'horizon', 'ipopt_build_s', 'obstacles', 'reseeds', 'samples', 'wall_time_s', 'warm']
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from . import ipopt_baseline
from .step_breakdown import format_breakdown, step_breakdown
from ..config import PlannerConfig
from ..core.constraints import control_bound, ellipse_constraint, road_constraints
from ..core.costs import W_TERMINAL, control_cost, tracking_cost
from ..core.geometry import footprint, rectangles_overlap
from ..core.problem import Obstacles, Problem
from ..core.reference import ReferenceCurve, project
from ..core.solver import CILQRSolver
from ..evaluation.machine import load_average, machine_facts
from ..evaluation.report import jsonable
from ..planning.behaviour import shift_controls

N_LANES = 4
LANE_WIDTH = 4.0            # [m]
EGO_LANE = 1
EGO_SPEED = 25.0            # [m/s]
OBSTACLE_SPEEDS = (15.0, 25.0)    # [m/s]
OBSTACLE_SIZE = (5.0, 2.0)        # length, width [m]
OBSTACLE_X_RANGE = (-50.0, 150.0)  # initial x of the obstacles, relative to the ego [m]
LEAD_X_RANGE = (45.0, 70.0)        # initial x of obstacle 0, the slower car ahead in the ego's lane [m]
LEAD_SPEEDS = (15.0, 20.0)         # [m/s]
MIN_AHEAD_IN_EGO_LANE = 45.0       # other obstacles in the ego's lane start at least this far ahead [m]
MIN_GAP = 15.0                     # centre distance between two obstacles in one lane at the start [m]
LATERAL_JITTER = 0.25              # obstacles drive up to this far off their lane centre [m]
MODES = ("cold", "warm")
KINDS = ("control", "road", "obstacle")
MIN_OBJECTIVE = 1e-6       # cost ratios only where the IPOPT objective exceeds this
PACKAGES = ("numpy", "numba", "scipy", "casadi")  # whose versions the machine facts record


# ---------------------------------------------------------------------------------------------
# Scenario


@dataclass(frozen=True)
class Scenario:
    """A straight multi-lane road along +x with obstacles at constant velocity.

    Attributes:
        lane_y: ``(L,)`` lane centres [m], in order across the road (lane 0 lowest ``y``).
        lane_width: [m].
        ego: ``(4,)`` start state ``[px, py, v, theta]``.
        target_lane: index of the lane whose centre is the reference.
        desired_speed: ``v_des`` [m/s].
        obstacle_xy: ``(J, 2)`` obstacle centres at ``t = 0`` [m].
        obstacle_velocity: ``(J, 2)`` obstacle velocities [m/s].
        obstacle_size: ``(J, 2)`` obstacle lengths and widths [m].
    """

    lane_y: np.ndarray
    lane_width: float
    ego: np.ndarray
    target_lane: int
    desired_speed: float
    obstacle_xy: np.ndarray
    obstacle_velocity: np.ndarray
    obstacle_size: np.ndarray

    @property
    def edges(self) -> tuple[float, float]:
        """``y`` of the right (low) and left (high) road edges [m]."""
        return float(self.lane_y[0] - self.lane_width / 2), float(self.lane_y[-1] + self.lane_width / 2)

    def to_dict(self) -> dict:
        """A JSON-able description."""
        return {"lane_y": self.lane_y.tolist(), "lane_width": self.lane_width, "ego": self.ego.tolist(),
                "target_lane": self.target_lane, "desired_speed": self.desired_speed,
                "obstacle_xy": self.obstacle_xy.tolist(),
                "obstacle_velocity": self.obstacle_velocity.tolist(),
                "obstacle_size": self.obstacle_size.tolist()}


def make_scenario(n_obstacles: int, seed: int = 0, *, ego_speed: float = EGO_SPEED,
                  desired_speed: float | None = None, target_lane: int | None = None,
                  ego_length: float = 5.0, ego_width: float = 2.0, max_draws: int = 100_000) -> Scenario:
    """The benchmark road with ``n_obstacles`` cars placed by a generator seeded with ``seed``.

    Args:
        n_obstacles: number of obstacles ``J >= 0``.
        seed: seed of ``numpy.random.default_rng``; equal seeds give equal scenarios.
        ego_speed: ego's start speed [m/s].
        desired_speed: ``v_des`` [m/s]; the ego's start speed if None.
        target_lane: lane of the reference; the ego's lane (1) if None.
        ego_length, ego_width: ego size [m] (for the no-overlap check).
        max_draws: give up after this many rejected draws.

    Raises:
        ValueError: if the obstacles cannot be placed (too many for the road) or a lane is unknown.
    """
    lane_y = LANE_WIDTH * np.arange(N_LANES, dtype=float)
    target = EGO_LANE if target_lane is None else int(target_lane)
    if not 0 <= target < N_LANES:
        raise ValueError(f"target_lane={target_lane!r} is not a lane; allowed: 0..{N_LANES - 1}")
    ego = np.array([0.0, lane_y[EGO_LANE], float(ego_speed), 0.0])
    ego_box = footprint(ego[0], ego[1], 0.0, ego_length, ego_width)
    rng = np.random.default_rng(seed)
    lanes: list[int] = []
    xs: list[float] = []
    ys: list[float] = []
    speeds: list[float] = []
    draws = 0
    while len(xs) < n_obstacles:
        draws += 1
        if draws > max_draws:
            raise ValueError(f"could not place {n_obstacles} obstacles on the {N_LANES}-lane road after "
                             f"{max_draws} draws; use fewer obstacles")
        if not xs:  # the lead car: slower, ahead in the ego's lane
            lane, x, v = EGO_LANE, rng.uniform(*LEAD_X_RANGE), rng.uniform(*LEAD_SPEEDS)
        else:
            lane, x, v = int(rng.integers(N_LANES)), rng.uniform(*OBSTACLE_X_RANGE), rng.uniform(*OBSTACLE_SPEEDS)
        y = lane_y[lane] + rng.uniform(-LATERAL_JITTER, LATERAL_JITTER)
        if lane == EGO_LANE and x < MIN_AHEAD_IN_EGO_LANE:
            continue
        if any(l == lane and abs(x - xo) < MIN_GAP for l, xo in zip(lanes, xs)):
            continue
        if rectangles_overlap(ego_box, footprint(x, y, 0.0, *OBSTACLE_SIZE)):
            continue
        lanes.append(lane)
        xs.append(float(x))
        ys.append(float(y))
        speeds.append(float(v))
    J = n_obstacles
    return Scenario(
        lane_y=lane_y, lane_width=LANE_WIDTH, ego=ego, target_lane=target,
        desired_speed=float(ego_speed if desired_speed is None else desired_speed),
        obstacle_xy=np.column_stack([xs, ys]) if J else np.zeros((0, 2)),
        obstacle_velocity=np.column_stack([speeds, np.zeros(J)]) if J else np.zeros((0, 2)),
        obstacle_size=np.tile(OBSTACLE_SIZE, (J, 1)).astype(float))


def predict_obstacles(scenario: Scenario, t: float, config: PlannerConfig) -> Obstacles:
    """Constant-velocity ellipses at times ``t + k dt``, ``k = 0..N`` (``t`` [s] since the start)."""
    N, dt = config.horizon, config.dt
    times = t + dt * np.arange(N + 1)
    centers = scenario.obstacle_xy[None, :, :] + times[:, None, None] * scenario.obstacle_velocity[None, :, :]
    heading = np.arctan2(scenario.obstacle_velocity[:, 1], scenario.obstacle_velocity[:, 0])
    headings = np.broadcast_to(heading, (N + 1, len(heading))).copy()
    return Obstacles.for_config(centers, headings, scenario.obstacle_size[:, 0], scenario.obstacle_size[:, 1],
                                np.hypot(*scenario.obstacle_velocity.T), config)


def build_problem(scenario: Scenario, config: PlannerConfig, x0: np.ndarray, t: float,
                  u_prev: np.ndarray) -> Problem:
    """The planning problem at ego state ``x0: (4,)`` and time ``t`` [s], after control ``u_prev: (2,)``.

    The reference is the target lane's centre, fitted over the stretch the horizon can reach.
    """
    y_ref = float(scenario.lane_y[scenario.target_lane])
    reach = config.horizon * config.dt * config.bounds.speed[1] + 50.0  # the farthest the horizon can go [m]
    line = [[float(x0[0]) - 30.0, y_ref], [float(x0[0]) + reach, y_ref]]
    reference = ReferenceCurve.fit(line, spacing=config.reference_spacing)
    right, left = scenario.edges
    return Problem.build(x0, reference, config, desired_speed=scenario.desired_speed,
                         road=(right - y_ref, left - y_ref), obstacles=predict_obstacles(scenario, t, config),
                         u_prev=u_prev)


# ---------------------------------------------------------------------------------------------
# Evaluation (the same for both solvers)


@dataclass(frozen=True)
class PlanEvaluation:
    """Objective and constraint violations of a control sequence, on its rollout.

    Attributes:
        objective: tracking and control terms without barrier terms (``SolveResult.objective``'s definition).
        max_violation: ``max(0, c)`` over every constraint (scaled as in :mod:`cilqr_agent.core.constraints`).
        violations: the same per kind: ``control``, ``road``, ``obstacle``.
        closest: the largest ``c`` per kind, signed: negative is the margin kept to the nearest
            constraint (``-inf`` when there is none of that kind).
        states: ``(N+1, 4)`` the rollout.
    """

    objective: float
    max_violation: float
    violations: dict[str, float]
    closest: dict[str, float]
    states: np.ndarray


def evaluate_plan(problem: Problem, U: np.ndarray) -> PlanEvaluation:
    """Roll ``U: (N, 2)`` out through the problem's model and evaluate it with the package's kernels.

    Constraints are counted as the solver counts them: control bounds at ``k = 0..N-1``, road corners
    and ellipses (every ego circle, every obstacle) at ``k = 1..N``.
    """
    U = np.ascontiguousarray(U, dtype=np.float64)
    N = problem.horizon
    X = problem.model.rollout(problem.x0, U)
    ref, w = problem.reference, problem.weights
    obs = problem.obstacles
    cos_h, sin_h = np.cos(obs.headings), np.sin(obs.headings)
    profile = problem.road_profile
    has_road = profile.bounded
    half_length, half_width = problem.ego_half_size
    lx, lxx, lu, luu = np.zeros(4), np.zeros((4, 4)), np.zeros(2), np.zeros((2, 2))
    c_road, g_road, g = np.empty(4), np.empty((4, 4)), np.empty(4)
    worst = {"control": -np.inf, "road": -np.inf, "obstacle": -np.inf}
    objective = 0.0
    s_guess = np.nan
    for k in range(N + 1):
        x = X[k]
        s_guess, d, th_r, dth_px, dth_py = project(ref.s0, ref.h, ref.coef, x[0], x[1], s_guess)
        scale = w[W_TERMINAL] if k == N else 1.0
        objective += tracking_cost(x, d, th_r, dth_px, dth_py, w, scale, lx, lxx, with_derivatives=False)
        if k < N:
            objective += control_cost(U[k], problem.u_prev, w, k == 0, lu, luu, with_derivatives=False)
            for i in range(2):
                for upper in (True, False):
                    c, _ = control_bound(U[k], i, problem.u_min, problem.u_max, upper)
                    worst["control"] = max(worst["control"], float(c))
        if k == 0:
            continue  # the start state is given
        if has_road:
            road_constraints(x, s_guess, d, th_r, dth_px, dth_py, profile.s0, profile.h, profile.right, profile.left,
                             half_length, half_width, c_road, g_road)
            worst["road"] = max(worst["road"], float(c_road.max()) - problem.road_relief[k])
        for j in range(obs.count):
            for offset in problem.circle_offsets:
                c = ellipse_constraint(x, offset, obs.centers[k, j, 0], obs.centers[k, j, 1], cos_h[k, j],
                                       sin_h[k, j], obs.half_axes[k, j, 0], obs.half_axes[k, j, 1], g)
                worst["obstacle"] = max(worst["obstacle"], float(c))
    violations = {kind: max(0.0, c) for kind, c in worst.items()}
    return PlanEvaluation(float(objective), max(violations.values()), violations, worst, X)


# ---------------------------------------------------------------------------------------------
# One cell


@dataclass(frozen=True)
class IpoptSettings:
    """How the IPOPT baseline runs.

    Attributes:
        enabled: solve with IPOPT at all.
        tol: IPOPT's ``tol``; max_iter: its ``max_iter``.
        warm_duals: warm solves also start from the shifted multipliers, with IPOPT's
            ``warm_start_init_point`` (and small bound pushes, ``mu_init = 1e-4``); primal only if False.
        polish: also run IPOPT started at each feasible CILQR plan (untimed comparison), which
            separates the barrier's margin from a different local optimum.
        options: extra CasADi ``nlpsol`` options for every IPOPT solve, e.g. ``(("ipopt.mu_strategy", "adaptive"),)``.
    """

    enabled: bool = True
    tol: float = 1e-6
    max_iter: int = 500
    warm_duals: bool = True
    polish: bool = True
    options: tuple[tuple[str, object], ...] = ()

    def cold_options(self) -> dict:
        return {"ipopt.tol": self.tol, "ipopt.max_iter": self.max_iter, **dict(self.options)}

    def warm_options(self) -> dict:
        opts = self.cold_options()
        if self.warm_duals:
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                         "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.mu_init": 1e-4})
        return opts

    def to_dict(self) -> dict:
        return {"enabled": self.enabled, "tol": self.tol, "max_iter": self.max_iter, "warm_duals": self.warm_duals,
                "polish": self.polish, "options": dict(self.options),
                "cold_options": self.cold_options(), "warm_options": self.warm_options()}


def _evaluation_dict(problem: Problem, U: np.ndarray) -> tuple[dict, np.ndarray]:
    """The JSON-able part of :func:`evaluate_plan` (``closest``: None where a kind is absent), and the rollout."""
    ev = evaluate_plan(problem, U)
    closest = {kind: (float(c) if np.isfinite(c) else None) for kind, c in ev.closest.items()}
    return {"objective": ev.objective, "max_violation": ev.max_violation, "violations": ev.violations,
            "closest": closest}, ev.states


def _cilqr_sample(solver: CILQRSolver, problem: Problem, U0: np.ndarray | None, barrier=(None, None)):
    """Solve once from ``U0`` and the barrier's ``(q1, q2)`` (None: the problem's); ``(result, sample dict)``
    with the wall time measured around the call."""
    q1, q2 = barrier
    t0 = time.perf_counter()
    result = solver.solve(problem, U0, q1=q1, q2=q2)
    elapsed = time.perf_counter() - t0
    sample, _ = _evaluation_dict(problem, result.controls)
    # Every attempt's iterations (a cold solve that ended infeasible tried other starts): the work the time paid for.
    sample.update(time_ms=1e3 * elapsed, iterations=result.total_iterations, attempts=result.attempts,
                  status=result.status.value, feasible=result.feasible, solver_objective=result.objective,
                  solver_max_violation=result.max_violation, q1_start=problem.q1 if q1 is None else q1,
                  q1_final=result.q1, q1_grown=bool(result.q1 > problem.q1),
                  q2_start=problem.q2 if q2 is None else q2, q2_final=result.q2)
    return result, sample


def _ipopt_sample(baseline, problem: Problem, guess):
    """Solve once with IPOPT; ``(result, sample dict)``, evaluated on the rollout of its controls."""
    result = baseline.solve(problem, guess)
    sample, X = _evaluation_dict(problem, result.controls)
    sample.update(time_ms=1e3 * result.solve_time_s, iterations=result.iterations, status=result.status,
                  success=result.success, ipopt_objective=result.objective,
                  dynamics_defect=float(np.max(np.abs(X - result.states))))
    return result, sample


def run_cell(scenario: Scenario, config: PlannerConfig, solver: CILQRSolver, steps: int,
             ipopt: IpoptSettings | None = None, barrier_warm: bool = True) -> dict:
    """One receding-horizon run of ``steps`` steps: per-step samples of both solvers, cold and warm.

    Returns a dict with ``horizon``, ``obstacles``, ``ipopt_build_s``, ``reseeds`` (how often each warm
    chain fell back to the cold plan) and ``samples``: a list, one entry per step, with keys ``step``,
    ``state`` and sample dicts ``cilqr_cold``, ``cilqr_warm``, ``ipopt_cold``, ``ipopt_warm``,
    ``polish_cold``, ``polish_warm`` (IPOPT started at the CILQR plan of that mode). Warm samples are
    missing at step 0, IPOPT samples when IPOPT is off, polish samples where the CILQR plan is infeasible.
    ``barrier_warm``: warm CILQR solves start from the previous chain plan's final barrier ``q1`` and ``q2``.
    """
    ipopt = ipopt or IpoptSettings(enabled=False)
    x, t, u_prev = scenario.ego.copy(), 0.0, np.zeros(2)
    problem = build_problem(scenario, config, x, t, u_prev)
    solver.solve(problem)  # untimed warm-up: workspace of this horizon, caches
    baselines = _ipopt_baselines(problem, ipopt) if ipopt.enabled else None
    samples = []
    reseeds = {"cilqr": 0, "ipopt": 0}
    chain = ipopt_chain = None
    for step in range(steps + 1):
        if step > 0:
            problem = build_problem(scenario, config, x, t, u_prev)
        entry: dict = {"step": step, "state": x.tolist()}
        plans, chain = _cilqr_step(solver, problem, chain, entry, reseeds, barrier_warm)
        if baselines is not None:
            ipopt_chain = _ipopt_step(baselines, ipopt, problem, ipopt_chain, plans, entry, reseeds)
        samples.append(entry)
        u_prev = chain.controls[0].copy()
        x = problem.model.step(x, u_prev)
        t += config.dt
    build_s = None if baselines is None else sum({id(b): b.build_time_s for b in baselines}.values())
    return {"horizon": config.horizon, "obstacles": int(scenario.obstacle_xy.shape[0]),
            "ipopt_build_s": build_s, "reseeds": reseeds, "samples": samples}


def _ipopt_baselines(problem: Problem, ipopt: IpoptSettings):
    """The cold and the warm IPOPT solvers of one cell (one object when both use the same options)."""
    cold = ipopt_baseline.IpoptBaseline(problem, ipopt.cold_options())
    warm = ipopt_baseline.IpoptBaseline(problem, ipopt.warm_options()) if ipopt.warm_duals else cold
    for baseline in {id(cold): cold, id(warm): warm}.values():
        baseline.solve(problem)  # untimed warm-up
    return cold, warm


def _cilqr_step(solver: CILQRSolver, problem: Problem, chain, entry: dict, reseeds: dict, barrier_warm: bool):
    """CILQR's cold and warm solves of one step into ``entry``; returns ``(plans by mode, chain plan)``.

    ``chain`` is the previous step's chain plan (None at step 0, where there is no warm solve); the warm
    solve starts from its shifted controls and, with ``barrier_warm``, from its final ``q1`` and ``q2``.
    """
    plans = {}
    plans["cold"], entry["cilqr_cold"] = _cilqr_sample(solver, problem, None)
    if chain is None:
        return plans, plans["cold"]
    barrier = (chain.q1, chain.q2) if barrier_warm else (None, None)
    plans["warm"], entry["cilqr_warm"] = _cilqr_sample(solver, problem, shift_controls(chain.controls), barrier)
    if not plans["warm"].feasible and plans["cold"].feasible:
        reseeds["cilqr"] += 1  # a poor warm plan: the next warm start comes from the cold one
        return plans, plans["cold"]
    return plans, plans["warm"]


def _ipopt_step(baselines, ipopt: IpoptSettings, problem: Problem, chain, plans: dict, entry: dict,
                reseeds: dict):
    """IPOPT's cold, warm and polish solves of one step into ``entry``; returns its chain solution."""
    cold_ipopt, warm_ipopt = baselines
    cold, entry["ipopt_cold"] = _ipopt_sample(cold_ipopt, problem, None)
    new_chain = cold
    if chain is not None:
        guess = warm_ipopt.shifted_guess(chain, problem.model, with_multipliers=ipopt.warm_duals)
        warm, entry["ipopt_warm"] = _ipopt_sample(warm_ipopt, problem, guess)
        new_chain = warm
        if not warm.success and cold.success:
            reseeds["ipopt"] += 1
            new_chain = cold
    if ipopt.polish:
        for mode, plan in plans.items():
            if plan.feasible:  # polishing an infeasible plan says nothing
                guess = ipopt_baseline.IpoptGuess(plan.controls, plan.states)
                entry[f"polish_{mode}"] = _ipopt_sample(cold_ipopt, problem, guess)[1]
    return new_chain


# ---------------------------------------------------------------------------------------------
# Summaries


def time_stats(times_ms: list[float]) -> dict:
    """Median, 95th percentile, mean, min and max of solve times [ms]."""
    a = np.asarray(times_ms, dtype=float)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "mean_ms": float(a.mean()),
            "min_ms": float(a.min()), "max_ms": float(a.max())}


def _closest(samples: list[dict], kind: str) -> float | None:
    values = [s["closest"][kind] for s in samples if s["closest"][kind] is not None]
    return max(values) if values else None


def _solver_summary(samples: list[dict]) -> dict:
    """Times, iterations, statuses, objectives and worst violations of one solver in one mode."""
    out = time_stats([s["time_ms"] for s in samples])
    out["samples"] = len(samples)
    out["mean_iterations"] = float(np.mean([s["iterations"] for s in samples]))
    out["median_us_per_iteration"] = float(np.median([1e3 * s["time_ms"] / max(s["iterations"], 1) for s in samples]))
    out["status_counts"] = dict(Counter(s["status"] for s in samples))
    out["mean_objective"] = float(np.mean([s["objective"] for s in samples]))
    out["max_violation"] = max(s["max_violation"] for s in samples)
    out["max_violation_by_kind"] = {kind: max(s["violations"][kind] for s in samples) for kind in KINDS}
    out["closest_by_kind"] = {kind: _closest(samples, kind) for kind in KINDS}
    out["violating_samples"] = sum(s["max_violation"] > 0.0 for s in samples)
    if "q1_grown" in samples[0]:  # CILQR: infeasible plans (beyond its tolerance), barrier growth
        out["infeasible_samples"] = sum(not s["feasible"] for s in samples)
        out["q1_grown_samples"] = sum(s["q1_grown"] for s in samples)
        out["retried_samples"] = sum(s.get("attempts", 1) > 1 for s in samples)
        out["mean_q1_final"] = float(np.mean([s["q1_final"] for s in samples]))
    if "success" in samples[0]:  # IPOPT: also the margins of its successful solves alone
        out["successes"] = sum(s["success"] for s in samples)
        ok = [s for s in samples if s["success"]]
        out["closest_by_kind_successful"] = {kind: _closest(ok, kind) for kind in KINDS}
        out["max_dynamics_defect"] = max(s["dynamics_defect"] for s in samples)
    return out


def _ratios(entries: list[dict], mode: str, other: str, prefix: str) -> dict:
    """CILQR / ``other`` objective per step, over the steps where ``other`` (an IPOPT run) succeeded.

    Problems whose optimum is (nearly) zero, i.e. nothing to do, are left out: their ratio says nothing.
    """
    pairs = []
    for e in entries:
        c, o = e.get(f"cilqr_{mode}"), e.get(f"{other}_{mode}")
        if c is not None and o is not None and o["success"] and o["objective"] > MIN_OBJECTIVE:
            pairs.append((c["objective"], o["objective"]))
    out = {f"{prefix}compared": len(pairs)}
    if pairs:
        c, o = np.array(pairs).T
        r = c / o
        out.update({f"{prefix}cost_ratio": float(c.sum() / o.sum()),
                    f"{prefix}cost_ratio_median": float(np.median(r)), f"{prefix}cost_ratio_min": float(r.min()),
                    f"{prefix}cost_ratio_max": float(r.max())})
    return out


def summarise_cell(cell: dict) -> dict:
    """Adds per mode (``cold``, ``warm``) the summaries ``cilqr``, ``ipopt``, ``polish`` and ``comparison``.

    ``comparison``: ``time_ratio`` = IPOPT median time / CILQR median time; ``cost_ratio`` = the sum of
    CILQR's objectives over the sum of IPOPT's (over the problems IPOPT solved), and ``cost_ratio_median /
    min / max`` the spread of the per-problem ratios; ``local_cost_ratio*`` the same against IPOPT started
    at the CILQR plan.
    """
    for mode in MODES:
        picked = {solver: [s[f"{solver}_{mode}"] for s in cell["samples"] if f"{solver}_{mode}" in s]
                  for solver in ("cilqr", "ipopt", "polish")}
        cell[mode] = {solver: _solver_summary(samples) for solver, samples in picked.items() if samples}
        if picked["ipopt"]:
            cmp_ = {"time_ratio": cell[mode]["ipopt"]["median_ms"] / cell[mode]["cilqr"]["median_ms"]}
            cmp_.update(_ratios(cell["samples"], mode, "ipopt", ""))
            cmp_.update(_ratios(cell["samples"], mode, "polish", "local_"))
            cell[mode]["comparison"] = cmp_
    return cell


# ---------------------------------------------------------------------------------------------
# Tables


def _fmt(value, spec: str, width: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}{spec}}"


def _rows(results: dict):
    for cell in results["cells"]:
        for mode in MODES:
            part = cell[mode]
            yield cell, mode, part["cilqr"], part.get("ipopt"), part.get("polish"), part.get("comparison", {})


def format_table(results: dict) -> str:
    """The main table: one row per horizon x obstacles x mode (times, iterations, ratios, violations)."""
    head = (f"{'N':>4} {'obst':>4} {'mode':>4} | {'cilqr ms':>8} {'p95 ms':>7} {'iters':>5} {'us/it':>6} | "
            f"{'ipopt ms':>8} {'p95 ms':>8} {'iters':>5} {'ok':>5} | {'t ratio':>7} {'cost r':>6} | "
            f"{'cilqr viol':>10} {'ipopt viol':>10}")
    lines = [head, "-" * len(head)]
    for cell, mode, c, i, _, cmp_ in _rows(results):
        ok = None if i is None else f"{i['successes']}/{i['samples']}"
        lines.append(
            f"{cell['horizon']:>4} {cell['obstacles']:>4} {mode:>4} | {c['median_ms']:8.3f} {c['p95_ms']:7.3f} "
            f"{c['mean_iterations']:5.1f} {c['median_us_per_iteration']:6.1f} | {_fmt(i and i['median_ms'], '.2f', 8)} {_fmt(i and i['p95_ms'], '.2f', 8)} "
            f"{_fmt(i and i['mean_iterations'], '.1f', 5)} {ok or '-':>5} | {_fmt(cmp_.get('time_ratio'), '.1f', 7)} "
            f"{_fmt(cmp_.get('cost_ratio'), '.4f', 6)} | "
            f"{c['max_violation']:10.2e} {_fmt(i and i['max_violation'], '.2e', 10)}")
    return "\n".join(lines)


def format_diagnostics(results: dict) -> str:
    """Where the costs differ: per-problem ratio spread, IPOPT from CILQR's plan, margins, barrier growth."""
    head = (f"{'N':>4} {'obst':>4} {'mode':>4} | {'r med':>6} {'r min':>6} {'r max':>6} | {'local r':>7} "
            f"{'max':>6} | {'cilqr obst c':>12} {'ipopt obst c':>12} | {'viol n':>6} {'infeas':>6} {'q1 up':>5} "
            f"{'retry':>5} | "
            f"ipopt failures")
    lines = [head, "-" * len(head)]
    for cell, mode, c, i, _, cmp_ in _rows(results):
        fails = "-" if i is None else ", ".join(f"{s} x{n}" for s, n in i["status_counts"].items()
                                                 if s not in ipopt_baseline.SUCCESS_STATUSES) or "none"
        ok_closest = {} if i is None else i["closest_by_kind_successful"]
        lines.append(
            f"{cell['horizon']:>4} {cell['obstacles']:>4} {mode:>4} | {_fmt(cmp_.get('cost_ratio_median'), '.3f', 6)} "
            f"{_fmt(cmp_.get('cost_ratio_min'), '.3f', 6)} {_fmt(cmp_.get('cost_ratio_max'), '.3f', 6)} | "
            f"{_fmt(cmp_.get('local_cost_ratio'), '.4f', 7)} {_fmt(cmp_.get('local_cost_ratio_max'), '.3f', 6)} | "
            f"{_fmt(c['closest_by_kind']['obstacle'], '.4f', 12)} {_fmt(ok_closest.get('obstacle'), '.1e', 12)} | "
            f"{c['violating_samples']:>6} {c['infeasible_samples']:>6} {c['q1_grown_samples']:>5} "
            f"{c.get('retried_samples', 0):>5} | {fails}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Entry points


SETTINGS_NOTES = {
    "timing": "wall clock around each solve call (time.perf_counter); IPOPT graphs built once per cell, untimed",
    "warm": "the solver's previous chain solution shifted by one step, last step repeated (CILQR: and its final "
            "q1, q2 when barrier_warm; IPOPT: primal and, with warm_duals, multipliers); IPOPT solves the problems along "
            "the CILQR run's states; a chain falls back to that step's cold solution when the warm one is "
            "infeasible/failed and the cold one not",
    "cold": "CILQR: U0=None (the solver's own cold start); IPOPT: zero controls and their rollout as states",
    "cost": "objective without barrier terms, by bench.evaluate_plan on the rollout of each solver's controls; "
            "cost_ratio = sum of CILQR / sum of IPOPT objectives over the problems IPOPT solved (objective "
            "> MIN_OBJECTIVE = 1e-6); cost_ratio_median/min/max = spread of the per-problem ratios",
    "local cost ratio": "the same against IPOPT started at each feasible CILQR plan: equal to cost_ratio when "
                        "the gap is the barrier's margin; lower when IPOPT leaves CILQR's basin (saddle)",
    "violation": "max(0, c) over control bounds, road corners and ellipses (scaled as in "
                 "cilqr_agent.core.constraints), on the rollout; closest = the largest signed c",
}


def run_bench(horizons=(25, 50, 100), obstacle_counts=(1, 5, 20), *, steps: int = 30, seed: int = 0,
              config: PlannerConfig | None = None, dt: float | None = None, ipopt: bool = True,
              ipopt_tol: float = 1e-6, ipopt_max_iter: int = 500, ipopt_warm_duals: bool = True,
              ipopt_polish: bool = True, ipopt_options: dict | None = None, barrier_warm: bool = True,
              ego_speed: float = EGO_SPEED,
              desired_speed: float | None = None, target_lane: int | None = None,
              progress: Callable[[str], None] | None = None) -> dict:
    """Run the benchmark grid; returns a JSON-able dict (see the module docstring).

    Args:
        horizons: planner horizons ``N``.
        obstacle_counts: obstacle counts ``J``.
        steps: receding-horizon steps per cell (cold samples: ``steps + 1``, warm: ``steps``).
        seed: scenario seed.
        config: planner config (defaults if None); ``horizon`` is replaced per cell, ``dt`` by ``dt``.
        dt: planner step [s], overriding the config's.
        ipopt: also solve with IPOPT (skipped with a note when casadi is missing).
        ipopt_tol, ipopt_max_iter: IPOPT's ``tol`` and ``max_iter``.
        ipopt_warm_duals: warm IPOPT from the shifted multipliers too (see :class:`IpoptSettings`).
        ipopt_polish: also run IPOPT from each CILQR plan (untimed diagnostics).
        ipopt_options: extra CasADi ``nlpsol`` options, e.g. ``{"ipopt.mu_strategy": "adaptive"}``.
        barrier_warm: warm CILQR solves also start from the previous plan's final barrier ``q1`` and ``q2``
            (``solve(q1=, q2=)``, as the closed loop does).
        ego_speed: ego's start speed [m/s]; desired_speed: ``v_des`` [m/s] (the start speed if None).
        target_lane: lane of the reference (the ego's lane if None).
        progress: called with a line of text after each cell (e.g. ``print``).

    Returns:
        ``{"machine", "config", "scenario", "settings", "ipopt", "first_call_s", "cells", "wall_time_s"}``;
        each cell has ``horizon``, ``obstacles``, ``ipopt_build_s``, ``samples`` and per mode
        (``cold``, ``warm``) the summaries of :func:`summarise_cell`.
    """
    t_start = time.perf_counter()
    machine = machine_facts(PACKAGES)  # at the start: the source revision imported, the load before the run
    base = config or PlannerConfig()
    if base.model == "bicycle_rates":
        # The IPOPT baseline writes the car with its controls as levels: both solvers plan on that model.
        base = base.replace(model="bicycle")
    if dt is not None:
        base = base.replace(dt=float(dt))
    if steps < 1:
        raise ValueError(f"steps={steps!r} must be at least 1 (warm samples need a previous step)")
    if not horizons or not obstacle_counts:
        raise ValueError(f"need at least one horizon and one obstacle count; got {horizons!r}, {obstacle_counts!r}")
    note = None
    if ipopt and not ipopt_baseline.casadi_available():
        ipopt, note = False, "casadi is not installed: IPOPT skipped (pip install casadi)"
    elif not ipopt:
        note = "IPOPT not requested"
    settings = IpoptSettings(enabled=ipopt, tol=ipopt_tol, max_iter=ipopt_max_iter, warm_duals=ipopt_warm_duals,
                             polish=ipopt_polish, options=tuple(sorted((ipopt_options or {}).items())))
    scenarios = {J: make_scenario(J, seed, ego_speed=ego_speed, desired_speed=desired_speed,
                                  target_lane=target_lane, ego_length=base.ego_length, ego_width=base.ego_width)
                 for J in obstacle_counts}
    solver = CILQRSolver(base.solver, base.barrier)
    first_call_s = _first_call(solver, scenarios[obstacle_counts[0]], base.replace(horizon=int(horizons[0])))
    cells = []
    for N in horizons:
        cfg = base.replace(horizon=int(N))
        for J in obstacle_counts:
            t_cell = time.perf_counter()
            cell = summarise_cell(run_cell(scenarios[J], cfg, solver, steps, settings, barrier_warm))
            cell["wall_time_s"] = time.perf_counter() - t_cell
            cells.append(cell)
            if progress is not None:
                progress(f"  done N={N} obstacles={J} in {cell['wall_time_s']:.1f} s "
                         f"({time.perf_counter() - t_start:.1f} s elapsed)")
    machine["load_average_at_end"] = load_average()
    return {
        "machine": machine,
        "config": base.to_dict(),
        "scenario": {"seed": seed, "steps": steps, "barrier_warm": barrier_warm, "horizons": [int(n) for n in horizons],
                     "obstacle_counts": [int(j) for j in obstacle_counts],
                     "start": {str(J): s.to_dict() for J, s in scenarios.items()}},
        "settings": SETTINGS_NOTES,
        "ipopt": {**settings.to_dict(), "note": note},
        "first_call_s": first_call_s,
        "cells": cells,
        "wall_time_s": time.perf_counter() - t_start,
    }


def _first_call(solver: CILQRSolver, scenario: Scenario, config: PlannerConfig) -> float:
    """Time of one cold solve [s]; the first in the process includes numba compilation or cache load."""
    problem = build_problem(scenario, config, scenario.ego, 0.0, np.zeros(2))
    t0 = time.perf_counter()
    solver.solve(problem)
    return time.perf_counter() - t0


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 25,50,100; got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected at least one integer; got {text!r}")
    return values


def _option(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` -> ``("ipopt.KEY", value)``, the value as int or float when it reads as one."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE like mu_strategy=adaptive; got {text!r}")
    key = key.strip()
    if "." not in key:
        key = f"ipopt.{key}"
    for cast in (int, float):
        try:
            return key, cast(value)
        except ValueError:
            pass
    return key, value.strip()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bench`` sub-command's options."""
    parser.add_argument("--horizons", type=_int_list, default=(25, 50, 100), help="horizons N (default 25,50,100)")
    parser.add_argument("--obstacles", type=_int_list, default=(1, 5, 20), help="obstacle counts (default 1,5,20)")
    parser.add_argument("--steps", type=int, default=30, help="receding-horizon steps per cell (default 30)")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed (default 0)")
    parser.add_argument("--dt", type=float, default=None, help="planner step [s] (default: the config's, 0.2)")
    parser.add_argument("--config", type=Path, default=None, help="planner config TOML file")
    parser.add_argument("--no-ipopt", action="store_true", help="skip the IPOPT baseline")
    parser.add_argument("--ipopt-tol", type=float, default=1e-6, help="IPOPT tol (default 1e-6)")
    parser.add_argument("--ipopt-max-iter", type=int, default=500, help="IPOPT max_iter (default 500)")
    parser.add_argument("--ipopt-primal-warm", action="store_true",
                        help="warm IPOPT from the shifted primal solution only (default: multipliers too)")
    parser.add_argument("--no-polish", action="store_true",
                        help="skip the untimed IPOPT runs started at each CILQR plan")
    parser.add_argument("--ipopt-option", type=_option, action="append", default=[], metavar="KEY=VALUE",
                        help="extra IPOPT option, repeatable (e.g. mu_strategy=adaptive)")
    parser.add_argument("--no-barrier-warm", action="store_true",
                        help="warm CILQR solves start from the config's q1, q2, not the previous final ones")
    parser.add_argument("--ego-speed", type=float, default=EGO_SPEED, help="ego start speed [m/s] (default 25)")
    parser.add_argument("--desired-speed", type=float, default=None, help="v_des [m/s] (default: ego speed)")
    parser.add_argument("--target-lane", type=int, default=None, help="reference lane 0..3 (default: ego's, 1)")
    parser.add_argument("--breakdown-env", default="highway-v0",
                        help="env of the closed-loop step breakdown (default highway-v0)")
    parser.add_argument("--breakdown-steps", type=int, default=60, help="policy steps it times (default 60)")
    parser.add_argument("--no-breakdown", action="store_true", help="skip the step and iteration breakdowns")
    parser.add_argument("--iteration-cell", type=_int_list, default=(50, 10),
                        help="N,J of the iteration breakdown's problem (default 50,10)")
    parser.add_argument("--out", type=Path, default=Path("results/bench.json"), help="JSON output file")


def run(args: argparse.Namespace) -> int:
    """``cilqr-agent bench``: run the grid, print the tables, write the JSON."""
    from .iteration_breakdown import format_iteration_breakdown, iteration_breakdown  # (it builds on this module)
    config = PlannerConfig.from_toml(args.config) if args.config is not None else None
    want_ipopt = not args.no_ipopt
    if want_ipopt and not ipopt_baseline.casadi_available():
        print("note: casadi is not installed; IPOPT baseline skipped (pip install casadi)")
    results = run_bench(args.horizons, args.obstacles, steps=args.steps, seed=args.seed, config=config, dt=args.dt,
                        ipopt=want_ipopt, ipopt_tol=args.ipopt_tol, ipopt_max_iter=args.ipopt_max_iter,
                        ipopt_warm_duals=not args.ipopt_primal_warm, ipopt_polish=not args.no_polish,
                        ipopt_options=dict(args.ipopt_option), barrier_warm=not args.no_barrier_warm, ego_speed=args.ego_speed,
                        desired_speed=args.desired_speed, target_lane=args.target_lane,
                        progress=lambda line: print(line, file=sys.stderr, flush=True))
    print(format_report(results))
    if not args.no_breakdown:
        if len(args.iteration_cell) != 2:
            raise SystemExit(f"--iteration-cell {args.iteration_cell!r}: give N,J (e.g. 50,10)")
        results["iteration_breakdown"] = iteration_breakdown(*args.iteration_cell, seed=args.seed, config=config)
        print()
        print(format_iteration_breakdown(results["iteration_breakdown"]))
        results["step_breakdown"] = step_breakdown(args.breakdown_env, args.breakdown_steps, seed=args.seed,
                                                   config=config)
        print()
        print(format_breakdown(results["step_breakdown"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(jsonable(results), fh, indent=1, allow_nan=False)
    print(f"wrote {args.out}")
    return 0


def format_report(results: dict) -> str:
    """The printed report: header lines, the main table, the diagnostics table, the wall time."""
    m, cfg, ip = results["machine"], results["config"], results["ipopt"]
    sc = results["scenario"]
    warm = "primal + multipliers" if ip["warm_duals"] else "primal only"
    model = f"bicycle ({cfg['substeps']} substeps)" if cfg["model"] == "bicycle" else cfg["model"]
    loads = [m.get("load_average"), m.get("load_average_at_end")]
    load = "/".join(f"{x[0]:.2f}" for x in loads if x)
    detail = f"tol {ip['tol']}, max_iter {ip['max_iter']}, warm start {warm}, extra options {ip['options'] or 'none'}"
    lines = [
        f"cilqr-agent bench: {m['cpu_model'] or m['processor']} ({m['cpu_count']} CPUs), numpy {m['numpy']}, "
        f"numba {m['numba']}, casadi {m['casadi']}"
        + (f", 1-min load average {load} (start/end; other processes share the CPUs)" if load else ""),
        f"dt {cfg['dt']} s, model {model}, barrier q1 {cfg['barrier']['q1']} q2 {cfg['barrier']['q2']} "
        f"(growth {cfg['barrier']['growth']}, max {cfg['barrier']['max_updates']} updates, q2_final "
        f"{cfg['barrier'].get('q2_final')}), {sc['steps']} steps per cell, seed {sc['seed']}",
        f"IPOPT: {'on' if ip['enabled'] else 'off'} ({ip['note'] or detail}); CILQR warm barrier: "
        f"{'previous final q1, q2' if sc['barrier_warm'] else 'config q1, q2'}; source {m['source_revision']}",
        f"first CILQR solve in this process (JIT compile or cache load included): "
        f"{1e3 * results['first_call_s']:.1f} ms",
        "",
        format_table(results),
        "  medians over the run; us/it = CILQR's time per iteration (solve time / iterations, the cold start "
        "included); ok = IPOPT successes; t ratio = IPOPT / CILQR median time; "
        "cost r = sum of CILQR / sum of IPOPT objectives (problems IPOPT solved); viol = max over the run of "
        "max(0, c)",
    ]
    if ip["enabled"]:
        lines += ["", format_diagnostics(results),
                  "  r med/min/max: per-problem CILQR / IPOPT objective; local r: CILQR / IPOPT started at the CILQR "
                  "plan (sums);",
                  "  obst c: largest ellipse c over the run (unitless, negative = margin kept; IPOPT: successful "
                  "solves); viol n: CILQR plans with any c > 0; infeas: beyond the solver's violation_tolerance;",
                  "  q1 up: CILQR solves ending above the config's q1; retry: cold solves that ended infeasible "
                  "and were solved again from other starts (solver.cold_start_retries)"]
    lines.append(f"wall time {results['wall_time_s']:.1f} s")
    return "\n".join(lines)
