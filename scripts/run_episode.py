"""Drive one closed-loop episode with the CILQR planner and print its summary.

    python scripts/run_episode.py --env highway-v0 --seed 3

The same job as `cilqr-agent run` (which also records a trace and can plot and film it), written
out as a user would in their own gymnasium code.
"""

import argparse

import numpy as np

import cilqr_agent as ca


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="highway-fast-v0")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default=None, help="planner config TOML, e.g. configs/default.toml")
    args = parser.parse_args()

    # The env with the settings the agent needs: continuous actions, absolute SI observations, 5 Hz policy.
    env = ca.make_env(args.env)
    policy = ca.CILQRPolicy(env, args.config)

    obs, info = env.reset(seed=args.seed)
    start_x = env.unwrapped.vehicle.position[0]
    speeds, done = [], False
    while not done:
        action = policy(obs)  # float32 [acceleration, steering] in [-1, 1]
        obs, reward, terminated, truncated, info = env.step(action)
        speeds.append(info["speed"])
        done = terminated or truncated

    step_ms = 1e3 * np.array(policy.diagnostics.step_times_s)
    print(f"{args.env} seed {args.seed}: {'CRASHED' if info['crashed'] else 'no collision'}, "
          f"{len(speeds)} steps, mean speed {np.mean(speeds):.2f} m/s, "
          f"progress along x {env.unwrapped.vehicle.position[0] - start_x:.0f} m")
    print(f"planning step p50 {np.percentile(step_ms, 50):.2f} ms, p95 {np.percentile(step_ms, 95):.2f} ms; "
          f"fallbacks {policy.diagnostics.fallbacks}; modes {dict(policy.diagnostics.modes)}")


if __name__ == "__main__":
    main()
