"""Where a closed-loop planning step's time goes (part of ``cilqr-agent bench``).

:func:`step_breakdown` drives :class:`~cilqr_agent.agent.policy.CILQRPolicy` on a highway-env env for a number of
policy steps and times each call by stage (:mod:`cilqr_agent.planning.timing`): the scene from the observation,
the obstacles' prediction, the lanes' traffic (leaders, followers), the reference fits, the problems' assembly,
each candidate's solve, and the rest (reading the observation, the lane choice and the fallback ladder, the plan
and the action), beside the env's own ``step``. The first ``WARM_UP_STEPS`` calls (numba's cache loads) are
left out; an episode that ends is reset with the next seed.

:func:`snapshot_plan_time` times headless planning the same way: :func:`~cilqr_agent.plan_snapshot` on
:func:`overtaking_snapshot`, a 3-lane road with a slower car ahead of the ego and others around it, cold.
"""

from __future__ import annotations

import time

import numpy as np

from ..config import PlannerConfig
from ..planning.timing import STAGES

WARM_UP_STEPS = 3
REST = "rest"  # what no stage covers: the call's time less the stages'


def step_breakdown(env_id: str = "highway-v0", steps: int = 60, seed: int = 0,
                   config: PlannerConfig | None = None) -> dict:
    """Per-stage times of ``steps`` policy calls on ``env_id`` [ms]: ``{"env", "steps", "stages": {name: {"p50_ms",
    "p95_ms", "mean_ms", "share"}}, "solves_per_step", "solve_p50_ms", "call", "env_step"}``; ``share`` is the stage's
    part of the mean call."""
    from ..agent.environment import make_env
    from ..agent.policy import CILQRPolicy

    if steps < 1:
        raise ValueError(f"steps={steps!r} must be at least 1")
    env = make_env(env_id)
    policy = CILQRPolicy(env, config)
    obs, _ = env.reset(seed=seed)
    rows, env_ms, solves = [], [], []
    for k in range(WARM_UP_STEPS + steps):
        t0 = time.perf_counter()
        action = policy(obs)
        call = time.perf_counter() - t0
        t1 = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(action)
        step = time.perf_counter() - t1
        if k >= WARM_UP_STEPS:
            times = policy.stage_times
            row = {stage: times.seconds.get(stage, 0.0) for stage in STAGES}
            row[REST] = max(call - sum(row.values()), 0.0)
            row["call"] = call
            rows.append(row)
            env_ms.append(1e3 * step)
            solves.append([seconds for _, _, seconds in times.solves])
        if terminated or truncated:
            seed += 1
            obs, _ = env.reset(seed=seed)
            policy.reset()
    env.close()
    ms = {name: 1e3 * np.array([row[name] for row in rows]) for name in (*STAGES, REST, "call")}
    mean_call = float(ms["call"].mean())
    each_solve = [1e3 * s for step_solves in solves for s in step_solves]
    return {
        "env": env_id, "steps": len(rows),
        "stages": {name: _stats(ms[name], mean_call) for name in (*STAGES, REST)},
        "call": _stats(ms["call"], mean_call),
        "solves_per_step": float(np.mean([len(s) for s in solves])),
        "solve_p50_ms": float(np.median(each_solve)) if each_solve else None,
        "env_step": _stats(np.array(env_ms), mean_call),
    }


def overtaking_snapshot(horizon: int = 50, dt: float = 0.1, obstacles: int = 5) -> dict:
    """A straight 3-lane road (4 m lanes), the ego in the middle one at 25 m/s behind a car at 20 m/s, the other
    ``obstacles - 1`` cars in the side lanes around it: the snapshot format of :mod:`cilqr_agent.planning.snapshot`."""
    if not 1 <= obstacles <= 9:
        raise ValueError(f"obstacles={obstacles!r}: 1 to 9 (one ahead, the others in the side lanes)")
    lanes = [{"id": i, "center": [[-100.0, 4.0 * i], [800.0, 4.0 * i]], "width": 4.0} for i in range(3)]
    cars = [{"x": 30.0, "y": 4.0, "vx": 20.0, "vy": 0.0}]
    for j in range(obstacles - 1):  # alternately left and right, spread along the road
        cars.append({"x": -20.0 + 25.0 * (j // 2) + 7.0 * (j % 2), "y": 0.0 if j % 2 == 0 else 8.0,
                     "vx": 22.0 + (j % 3), "vy": 0.0})
    return {"ego": {"x": 0.0, "y": 4.0, "heading": 0.0, "speed": 25.0}, "obstacles": cars, "lanes": lanes,
            "ego_lane": 1, "desired_speed": 30.0, "dt": dt, "horizon": horizon}


def snapshot_plan_time(repeats: int = 30, **snapshot) -> dict:
    """Wall time of ``plan_snapshot`` (all candidate lanes, cold) on :func:`overtaking_snapshot` [ms]: ``p50_ms``,
    ``p95_ms``, ``min_ms``, the ``lanes`` solved and the plan's ``lane``."""
    from ..planning.planner import plan_snapshot

    snap = overtaking_snapshot(**snapshot)
    plan_snapshot(snap)  # numba's caches
    times, plan = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        plan = plan_snapshot(snap)
        times.append(1e3 * (time.perf_counter() - t0))
    a = np.array(times)
    return {"p50_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "min_ms": float(a.min()),
            "lanes": len(plan.candidates), "lane": plan.lane,
            "snapshot": {"horizon": snap["horizon"], "dt": snap["dt"], "obstacles": len(snap["obstacles"])}}


def _stats(values_ms: np.ndarray, mean_call_ms: float) -> dict:
    return {"p50_ms": float(np.median(values_ms)), "p95_ms": float(np.percentile(values_ms, 95)),
            "mean_ms": float(values_ms.mean()), "share": float(values_ms.mean() / mean_call_ms)}


def format_breakdown(result: dict) -> str:
    """The breakdown as a table: one row per stage, then the whole call and the env's step."""
    head = f"{'stage':<24} {'p50 ms':>7} {'p95 ms':>7} {'mean ms':>8} {'share':>6}"
    lines = [f"one policy call on {result['env']}, {result['steps']} steps (medians, p95, means; share of the "
             "mean call):", head, "-" * len(head)]

    def row(name, stats):
        lines.append(f"{name:<24} {stats['p50_ms']:7.3f} {stats['p95_ms']:7.3f} {stats['mean_ms']:8.3f} "
                     f"{100 * stats['share']:5.1f}%")

    for name, stats in result["stages"].items():
        label = name
        if name == "solves" and result["solve_p50_ms"] is not None:
            label = f"solves ({result['solves_per_step']:.1f} x {result['solve_p50_ms']:.2f})"
        elif name == REST:
            label = "rest (choice, plan, act)"
        row(label, stats)
    lines.append("-" * len(head))
    row("policy call", result["call"])
    row("env.step (simulator)", result["env_step"])
    return "\n".join(lines)


__all__ = ["format_breakdown", "overtaking_snapshot", "snapshot_plan_time", "step_breakdown"]
