"""Where one CILQR iteration's time goes (part of ``cilqr-agent bench``).

An iteration (``solver._iteration_kernel``) is: the dynamics' Jacobians and the cost's and the barriers' derivatives
along the iterate (``_quadratize``), the Riccati pass (``_backward``), and a line search, each trial of which is a
forward pass through the model (``_forward``) and the true cost of the new trajectory (``_evaluate``, its projections
on the reference included). :func:`iteration_breakdown` times each part on the bench's problem at the start of its
scenario, along the plan a cold solve converges to, for the level model (the one IPOPT is compared on) and the rates
model (the agent's), in compiled loops: no call from Python is counted.
"""

from __future__ import annotations

import time

import numba
import numpy as np

from ..config import PlannerConfig
from ..core import solver as S
from .bench import build_problem, make_scenario

MODELS = ("bicycle", "bicycle_rates")
PARTS = ("quadratize", "backward", "forward", "evaluate")
LOOP_CALLS = 10  # calls per timed loop: short loops, so that the best of them finds the machine undisturbed (a shared
                 # VM's speed swings by half from one second to the next)

# Not cached on disk: numba checks a cached function against its own file only, and these call the solver's kernels.
_loop = numba.njit(cache=False, nogil=True)


@_loop
def _quadratize_loop(n, prob, X, U, proj, q1, q2, A, B, lx, lu, lxx, luu, lux):
    for _ in range(n):
        S._quadratize(prob, X, U, proj, q1, q2, A, B, lx, lu, lxx, luu, lux)


@_loop
def _backward_loop(n, A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV):
    for _ in range(n):
        S._backward(A, B, lx, lu, lxx, luu, lux, mu, K, kff, dV)


@_loop
def _forward_loop(n, prob, X, U, K, kff, Xn, Un):
    for _ in range(n):
        S._forward(prob, X, U, K, kff, 0.5, Xn, Un)


@_loop
def _evaluate_loop(n, prob, X, U, proj, q1, q2, viol):
    total = 0.0
    for _ in range(n):
        total += S._evaluate(prob, X, U, proj, q1, q2, viol, np.inf)[0]
    return total


def iteration_breakdown(horizon: int = 50, obstacles: int = 10, seed: int = 0, repeats: int = 2000,
                        config: PlannerConfig | None = None) -> dict:
    """Per-part times of one iteration [us] on the bench's problem with ``obstacles`` cars at ``horizon`` steps:
    ``{"horizon", "obstacles", "repeats", "loops", "calls_per_loop", "models": {model: {"<part>_us": ...,
    "iteration_us", "near_obstacles", "solve_iterations", "solve_us_per_iteration"}}}``. ``iteration_us`` is the sum
    of the parts, one line-search trial; ``solve_us_per_iteration`` is the cold solve's time over its iterations, its
    start and the calls from Python included. Each part's time is the best of ``loops = repeats // calls_per_loop``
    loops of ``calls_per_loop = min(LOOP_CALLS, repeats // 5)`` calls each (the least disturbed by the machine's other
    work)."""
    if horizon < 1 or obstacles < 0 or repeats < 5:
        raise ValueError(f"horizon={horizon!r}, obstacles={obstacles!r}, repeats={repeats!r}: need N >= 1, J >= 0 "
                         "and at least 5 repeats")
    base = config or PlannerConfig()
    scenario = make_scenario(obstacles, seed)
    calls_per_loop = min(LOOP_CALLS, repeats // 5)
    loops = repeats // calls_per_loop
    out = {"horizon": int(horizon), "obstacles": int(obstacles), "repeats": int(repeats), "loops": loops,
           "calls_per_loop": calls_per_loop, "models": {}}
    for model in MODELS:
        cfg = base.replace(model=model, horizon=int(horizon))
        x0 = scenario.ego if model == "bicycle" else np.concatenate([scenario.ego, [0.0, 0.0]])
        problem = build_problem(scenario, cfg, x0, 0.0, np.zeros(2))
        solver = S.CILQRSolver(cfg.solver, cfg.barrier)
        solver.solve(problem)  # compiles, or loads the caches
        result = solver.solve(problem)
        ws, data = solver._ws, S.kernel_problem(problem)
        X, U = result.states.copy(), result.controls.copy()
        S._project_start(data.ref_s0, data.ref_h, data.ref_coef, problem.x0, ws.proj)
        q1, q2 = result.q1, result.q2
        S._evaluate(data, X, U, ws.proj, q1, q2, ws.viol, np.inf)
        S._quadratize(data, X, U, ws.proj, q1, q2, ws.A, ws.B, ws.lx, ws.lu, ws.lxx, ws.luu, ws.lux)
        S._backward(ws.A, ws.B, ws.lx, ws.lu, ws.lxx, ws.luu, ws.lux, 1e-6, ws.K, ws.kff, ws.dV)
        calls = {
            "quadratize": (_quadratize_loop, (data, X, U, ws.proj, q1, q2, ws.A, ws.B, ws.lx, ws.lu, ws.lxx,
                                              ws.luu, ws.lux)),
            # the gains of the pass above stay in K, kff (the forward pass reads them); the pass writes copies
            "backward": (_backward_loop, (ws.A, ws.B, ws.lx, ws.lu, ws.lxx, ws.luu, ws.lux, 1e-6, ws.K.copy(),
                                          ws.kff.copy(), ws.dV.copy())),
            "forward": (_forward_loop, (data, X, U, ws.K, ws.kff, ws.Xn, ws.Un)),
            "evaluate": (_evaluate_loop, (data, X, U, ws.proj.copy(), q1, q2, ws.viol.copy())),
        }
        times = {}
        for part, (loop, args) in calls.items():
            loop(1, *args)  # compiles
            best = np.inf
            for _ in range(loops):
                t0 = time.perf_counter()
                loop(calls_per_loop, *args)
                best = min(best, (time.perf_counter() - t0) / calls_per_loop)
            times[f"{part}_us"] = 1e6 * best
        times["iteration_us"] = sum(times[f"{part}_us"] for part in PARTS)
        times["near_obstacles"] = int(S._near_obstacles(data, X, q2).shape[0])
        times["solve_iterations"] = int(result.iterations)
        times["solve_us_per_iteration"] = 1e6 * result.solve_time_s / max(result.iterations, 1)
        out["models"][model] = times
    return out


def format_iteration_breakdown(result: dict) -> str:
    """The breakdown as a table, one row per model."""
    head = (f"{'model':<14} " + " ".join(f"{part + ' us':>13}" for part in PARTS)
            + f" {'one iteration':>14} {'cold solve: its, us/it':>23}")
    lines = [f"one CILQR iteration at N = {result['horizon']}, {result['obstacles']} obstacles (compiled loops, best of "
             f"{result['loops']} x {result['calls_per_loop']}; one line-search trial):", head, "-" * len(head)]
    for model, t in result["models"].items():
        lines.append(f"{model:<14} " + " ".join(f"{t[part + '_us']:13.1f}" for part in PARTS)
                     + f" {t['iteration_us']:14.1f} {t['solve_iterations']:>12d} {t['solve_us_per_iteration']:10.1f}")
    return "\n".join(lines)


__all__ = ["format_iteration_breakdown", "iteration_breakdown"]
