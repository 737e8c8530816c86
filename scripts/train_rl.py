"""DQN on the CILQR planner's meta actions against DQN on highway-env's own DiscreteMetaAction.

Both are trained with highway-env's documented DQN recipe for highway-fast (Stable-Baselines3, MlpPolicy
[256, 256], lr 5e-4, buffer 15000, learning_starts 200, batch 32, gamma 0.8, train_freq 1, gradient_steps 1,
target_update_interval 50), the same budget of policy steps and the same seed, on the env's default
observation (Kinematics, normalised, relative) and policy frequency (1 Hz); then both are evaluated greedily on
held-out reset seeds: collisions, off-road steps, mean speed, episode reward, training wall time.

    pip install -e '.[rl]'
    nice -n 10 python scripts/train_rl.py --steps 10000 --seed 0 --eval-seeds 1000-1019 --out results/rl

* ``planner``: ``PlannerActions(gym.make(ENV))``: each meta action sets the planner's target lane and speed;
  the planner (at 5 Hz inside the 1 s policy step) changes lanes only into a safe gap.
* ``meta``: ``gym.make(ENV)`` as it comes: DiscreteMetaAction drives highway-env's proportional controller.

Writes ``OUT/<variant>.zip`` (the model), ``OUT/<variant>-eval.json`` (per-episode rows and the summary) and
``OUT/table.md``; ``--evaluate-only`` re-evaluates saved models.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

VARIANTS = ("planner", "meta")
RECIPE = dict(policy_kwargs=dict(net_arch=[256, 256]), learning_rate=5e-4, buffer_size=15000, learning_starts=200,
              batch_size=32, gamma=0.8, train_freq=1, gradient_steps=1, target_update_interval=50)


def make(variant: str, env_id: str) -> gym.Env:
    import highway_env  # noqa: F401  (registers the ids)

    env = gym.make(env_id)
    return _planner_actions(env) if variant == "planner" else env


def _planner_actions(env: gym.Env) -> gym.Env:
    from cilqr_agent.wrappers import PlannerActions

    return PlannerActions(env)


def train(variant: str, args) -> float:
    from stable_baselines3 import DQN

    env = make(variant, args.env)
    model = DQN("MlpPolicy", env, seed=args.seed, verbose=0, device="cpu", **{**RECIPE, "gamma": args.gamma})
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    wall = time.perf_counter() - t0
    model.save(args.out / f"{variant}.zip")
    (args.out / f"{variant}-train.json").write_text(json.dumps({"steps": args.steps, "seed": args.seed,
                                                                 "gamma": args.gamma, "wall_time_s": wall,
                                                                 "env": args.env}))
    env.close()
    return wall


def evaluate(variant: str, args) -> dict:
    import highway_env  # noqa: F401
    from stable_baselines3 import DQN

    from wrapper_targets import SimulatorSteps  # (this folder's: counts collisions and off-road beneath the wrapper)

    counter = SimulatorSteps(gym.make(args.env))
    env = counter if variant == "meta" else _planner_actions(counter)
    model = DQN.load(args.out / f"{variant}.zip", device="cpu")
    rows = []
    for seed in args.eval_seeds:
        obs, _ = env.reset(seed=seed)
        base = env.unwrapped
        speeds, reward, steps, path = [], 0.0, 0, 0.0
        position = np.array(base.vehicle.position, dtype=float)
        terminated = truncated = False
        while not (terminated or truncated):
            action, _ = model.predict(obs, deterministic=True)
            obs, r, terminated, truncated, info = env.step(action)
            reward += float(r)
            speeds.append(float(base.vehicle.speed))
            path += float(np.hypot(*(base.vehicle.position - position)))  # per policy step, chord of its path
            position = np.array(base.vehicle.position, dtype=float)
            steps += 1
        rows.append({"seed": seed, "crashed": counter.crashed, "off_road_steps": counter.off_road, "steps": steps,
                     "mean_speed": float(np.mean(speeds)), "reward": reward, "distance_m": path})
        print(f"  {variant} seed {seed}: {'CRASHED' if counter.crashed else 'ok'} speed {rows[-1]['mean_speed']:.2f} "
              f"reward {reward:.2f}", flush=True)
    env.close()
    train_info = json.loads((args.out / f"{variant}-train.json").read_text())
    summary = {"variant": variant, "episodes": len(rows), "collisions": sum(r["crashed"] for r in rows),
               "off_road_episodes": sum(r["off_road_steps"] > 0 for r in rows),
               "mean_speed": float(np.mean([r["mean_speed"] for r in rows])),
               "mean_reward": float(np.mean([r["reward"] for r in rows])),
               "train_steps": train_info["steps"], "gamma": train_info.get("gamma", RECIPE["gamma"]),
               "train_wall_time_s": train_info["wall_time_s"]}
    (args.out / f"{variant}-eval.json").write_text(json.dumps({"summary": summary, "episodes": rows}, indent=1))
    return summary


def table(summaries: list[dict]) -> str:
    lines = ["| actions | gamma | training steps | training wall time | collisions | off-road episodes "
             "| mean speed [m/s] | mean episode reward |", "|---|---|---|---|---|---|---|---|"]
    names = {"planner": "PlannerActions (CILQR beneath)", "meta": "DiscreteMetaAction (highway-env)"}
    for s in summaries:
        lines.append(f"| {names[s['variant']]} | {s['gamma']:g} | {s['train_steps']} | {s['train_wall_time_s'] / 60:.1f} min | "
                     f"{s['collisions']} / {s['episodes']} | {s['off_road_episodes']} | {s['mean_speed']:.2f} | "
                     f"{s['mean_reward']:.2f} |")
    return "\n".join(lines)


def parse_seeds(text: str) -> list[int]:
    from cilqr_agent.evaluation.runner import parse_seeds as parse

    return parse(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="highway-fast-v0")
    p.add_argument("--steps", type=int, default=10000, help="training policy steps of each variant")
    p.add_argument("--seed", type=int, default=0, help="training seed (SB3's and the env's first reset)")
    p.add_argument("--gamma", type=float, default=RECIPE["gamma"], help="DQN's discount, for both variants "
                   "(the recipe's 0.8 looks about 5 policy steps ahead)")
    p.add_argument("--eval-seeds", type=parse_seeds, default=parse_seeds("1000-1019"))
    p.add_argument("--variant", action="append", choices=VARIANTS, help="repeat for several (default: both)")
    p.add_argument("--out", type=Path, default=Path("results/rl"))
    p.add_argument("--evaluate-only", action="store_true", help="evaluate the saved models")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    summaries = []
    for variant in args.variant or VARIANTS:
        if not args.evaluate_only:
            print(f"training {variant}: {args.steps} steps on {args.env}", flush=True)
            print(f"  {train(variant, args) / 60:.1f} min", flush=True)
        summaries.append(evaluate(variant, args))
    text = table(summaries)
    (args.out / "table.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
