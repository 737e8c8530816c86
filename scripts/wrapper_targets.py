"""The wrappers' safety numbers, reproducibly: random policies on top of PlannerActions and SafetyShield, the
shield's intervention rate under the CILQR agent's own actions, and the cost of drawing the plans.

    python scripts/wrapper_targets.py planner-actions --env highway-fast-v0 --seeds 0-49
    python scripts/wrapper_targets.py planner-actions --env highway-v0 --seeds 0-19
    python scripts/wrapper_targets.py shield --proposals random --seeds 0-49
    python scripts/wrapper_targets.py shield --proposals cilqr --seeds 0-49
    python scripts/wrapper_targets.py drawing --seeds 0-2

Collisions are highway-env's ``vehicle.crashed``; off-road steps are simulator steps with a corner of the ego's
footprint off every lane (``cilqr_agent.evaluation.episode.footprint_on_road``), counted after every env step
beneath the wrapper. Random policies draw from ``numpy.random.default_rng(seed)``. Each run writes
``results/targets/<name>.json`` (episodes and summary) and prints the summary.

* ``planner-actions``: ``PlannerActions(gym.make(ENV))`` (the env's own observation, action and 1 Hz policy
  frequency) with uniformly random meta actions.
* ``shield``: ``SafetyShield(make_env(ENV))`` (5 Hz, ContinuousAction; the Kinematics observation that the
  CILQR proposer reads) with uniformly random actions in ``[-1, 1]^2``, or a ``CILQRPolicy``'s own actions as
  the proposals (told what was sent, as its next step starts from it).
* ``drawing``: what ``cilqr-agent run --video`` renders (``make_env(ENV, render_mode="rgb_array")``, a
  ``CILQRPolicy`` and ``draw_plans``): the wall time of the drawing callback against that of a rendered step
  (the policy, ``env.step`` and ``env.render``) and of ``env.render`` alone.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np


class SimulatorSteps(gym.Wrapper):
    """Counts, beneath a wrapper, every env step whose ego footprint leaves the road, and the collisions."""

    def reset(self, **kwargs):
        self.off_road = self.steps = 0
        self.crashed = False
        return self.env.reset(**kwargs)

    def step(self, action):
        from cilqr_agent.evaluation.episode import footprint_on_road

        out = self.env.step(action)
        base = self.env.unwrapped
        self.steps += 1
        self.off_road += not footprint_on_road(base.road, base.vehicle)
        self.crashed |= bool(base.vehicle.crashed)
        return out


def run_planner_actions(args) -> dict:
    import highway_env  # noqa: F401

    from cilqr_agent.wrappers import PlannerActions

    counter = SimulatorSteps(gym.make(args.env))
    env = PlannerActions(counter)
    rows = []
    for seed in args.seeds:
        counts = {"deferred_steps": 0, "lane_change_steps": 0, "fallback_planner_steps": 0}

        def record(info):
            planner = info["planner"]
            counts["deferred_steps"] += planner["deferred"]
            counts["lane_change_steps"] += planner["lane_change"]
            counts["fallback_planner_steps"] += sum(n for mode, n in planner["modes"].items()
                                                    if mode.startswith(("fallback", "error")))

        speeds = _episode(env, seed, lambda: lambda obs, rng: int(rng.integers(env.action_space.n)), record)
        rows.append(_row(seed, counter, speeds, **counts))
    env.close()
    return _summary(f"planner-actions-{args.env}", args, rows)


def run_shield(args) -> dict:
    import cilqr_agent as ca
    from cilqr_agent.wrappers import SafetyShield

    counter = SimulatorSteps(ca.make_env(args.env))
    env = SafetyShield(counter, None if args.model is None else {"model": args.model})
    rows = []
    for seed in args.seeds:
        proposer = None

        def start():
            nonlocal proposer
            if args.proposals == "random":
                return lambda obs, rng: rng.uniform(-1.0, 1.0, 2).astype(np.float32)
            proposer = ca.CILQRPolicy(env)
            return lambda obs, rng: proposer(obs)

        def record(info):
            if proposer is not None:
                proposer.applied(info["shield"]["sent"])  # its next step starts from what was sent

        speeds = _episode(env, seed, start, record)
        rows.append(_row(seed, counter, speeds, interventions=env.episode_interventions, shield_steps=env.episode_steps))
    env.close()
    model = "" if args.model is None else f"-{args.model}"
    summary = _summary(f"shield-{args.proposals}{model}-{args.env}", args, rows, write=False)
    summary["intervention_rate"] = sum(r["interventions"] for r in rows) / sum(r["shield_steps"] for r in rows)
    return _write(summary, rows, args)


def _episode(env, seed: int, start, record) -> list[float]:
    """Reset with ``seed`` and drive to the episode's end: ``start()`` (after the reset) gives ``act(obs, rng)``,
    ``record(info)`` sees each step's info. Returns the ego's speed after each step."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    act, speeds, done = start(), [], False
    while not done:
        obs, _, terminated, truncated, info = env.step(act(obs, rng))
        record(info)
        speeds.append(float(env.unwrapped.vehicle.speed))
        done = terminated or truncated
    return speeds


def run_drawing(args) -> dict:
    import cilqr_agent as ca
    from cilqr_agent.agent import drawing as drawing_module

    draw_times = []
    original = drawing_module.PlanDrawing.draw

    def timed(self, *a, **k):
        t0 = time.perf_counter()
        original(self, *a, **k)
        draw_times.append(time.perf_counter() - t0)

    drawing_module.PlanDrawing.draw = timed
    env = ca.make_env(args.env, render_mode="rgb_array")  # what `cilqr-agent run --video` renders
    policy = ca.CILQRPolicy(env)
    drawing = ca.draw_plans(env, policy)
    step_times, render_times = [], []
    for seed in args.seeds:
        obs, _ = env.reset(seed=seed)
        policy.reset()
        done = False
        while not done:
            t0 = time.perf_counter()
            obs, _, terminated, truncated, _ = env.step(policy(obs))
            t1 = time.perf_counter()
            env.render()
            step_times.append(t1 - t0)
            render_times.append(time.perf_counter() - t1)
            done = terminated or truncated
    drawing.close()
    env.close()
    drawing_module.PlanDrawing.draw = original
    draw, render = float(np.mean(draw_times)), float(np.mean(render_times))
    rendered_step = float(np.mean(np.add(step_times, render_times)))
    summary = {"name": f"drawing-{args.env}", "frames": len(render_times), "draw_ms": 1e3 * draw,
               "draw_ms_p95": 1e3 * float(np.percentile(draw_times, 95)), "render_ms": 1e3 * render,
               "rendered_step_ms": 1e3 * rendered_step, "draw_share_of_rendered_step": draw / rendered_step,
               "draw_share_of_render": draw / render, "seeds": args.seeds}
    return _write(summary, [], args)


def _row(seed, counter: SimulatorSteps, speeds, **extra) -> dict:
    row = {"seed": seed, "crashed": counter.crashed, "off_road_steps": counter.off_road,
           "simulator_steps": counter.steps, "mean_speed": float(np.mean(speeds)), **extra}
    print(json.dumps(row), flush=True)
    return row


def _summary(name: str, args, rows: list[dict], write: bool = True) -> dict:
    summary = {"name": name, "episodes": len(rows), "collisions": sum(r["crashed"] for r in rows),
               "off_road_episodes": sum(r["off_road_steps"] > 0 for r in rows),
               "off_road_steps": sum(r["off_road_steps"] for r in rows),
               "mean_speed": float(np.mean([r["mean_speed"] for r in rows])), "seeds": args.seeds}
    return _write(summary, rows, args) if write else summary


def _write(summary: dict, rows: list[dict], args) -> dict:
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{summary['name']}.json").write_text(json.dumps({"summary": summary, "episodes": rows}, indent=1))
    return summary


def main(argv=None) -> int:
    from cilqr_agent.evaluation.runner import parse_seeds

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("target", choices=("planner-actions", "shield", "drawing"))
    p.add_argument("--env", default="highway-fast-v0")
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("0-49"))
    p.add_argument("--proposals", choices=("random", "cilqr"), default="random", help="shield: who proposes")
    p.add_argument("--model", choices=("bicycle", "bicycle_rates"), help="shield: its planner's model (default: "
                   "the planner's default)")
    p.add_argument("--out", type=Path, default=Path("results/targets"))
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    summary = {"planner-actions": run_planner_actions, "shield": run_shield, "drawing": run_drawing}[args.target](args)
    summary = {k: v for k, v in summary.items() if k != "seeds"}
    print(json.dumps({**summary, "wall_time_s": round(time.perf_counter() - t0, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
