"""Smoke test of every highway-env road env: make_env + CILQRPolicy, one seeded episode of up to ``--seconds``.

For each id it records the exception (with traceback) if making, resetting or stepping fails, the policy's
diagnostics (modes, planning errors), whether the ego crashed or left the road (any footprint corner off every
lane, as the evaluation counts it), and the simulated seconds reached against the env's episode duration.

    PYTHONPATH=. python scripts/roads_smoke.py                  # all ids, JSON to results/roads_smoke.json
    PYTHONPATH=. python scripts/roads_smoke.py two-way-v0 --seconds 5
"""

from __future__ import annotations

import argparse
import json
import time
import traceback
from collections import Counter
from pathlib import Path

import numpy as np

ROAD_IDS = [
    "exit-v0", "exit-v1", "highway-fast-v0", "highway-v0", "intersection-v0", "intersection-v1", "intersection-v2",
    "lane-keeping-v0", "merge-generic-v0", "merge-generic-v1", "merge-v0", "merge-v1", "racetrack-large-v0",
    "racetrack-large-v1", "racetrack-oval-v0", "racetrack-oval-v1", "racetrack-v0", "racetrack-v1",
    "roundabout-generic-v0", "roundabout-generic-v1", "roundabout-v0", "roundabout-v1", "two-way-v0", "u-turn-v0",
    "u-turn-v1", "parking-v0", "parking-parked-v0", "parking-ActionRepeat-v0",
]


def smoke(env_id: str, seconds: float, seed: int = 0) -> dict:
    import cilqr_agent
    from cilqr_agent.evaluation.episode import footprint_on_road

    row: dict = {"env_id": env_id, "stage": "make_env"}
    env = policy = None
    wall0 = time.perf_counter()
    try:
        env = cilqr_agent.make_env(env_id)
        base = env.unwrapped
        row["duration_s"] = base.config.get("duration")
        row["time_limit_steps"] = getattr(env.spec, "max_episode_steps", None)
        row["stage"] = "policy"
        policy = cilqr_agent.CILQRPolicy(env)
        row["stage"] = "reset"
        obs, _ = env.reset(seed=seed)
        dt = 1.0 / base.config["policy_frequency"]
        row["dt"] = dt
        row["stage"] = "episode"
        t, terminated, truncated, off_road_steps, steps = 0.0, False, False, 0, 0
        while not (terminated or truncated) and t < seconds - 1e-9:
            action = policy(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            t += dt
            steps += 1
            off_road_steps += not footprint_on_road(base.road, base.vehicle)
        row.update(stage="done", steps=steps, simulated_s=round(t, 3), terminated=bool(terminated),
                   truncated=bool(truncated), crashed=bool(base.vehicle.crashed), off_road_steps=off_road_steps,
                   env_time_s=round(float(base.time), 3))
    except Exception as exc:  # noqa: BLE001 - a smoke test reports every failure
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc()
    if policy is not None:
        diag = policy.diagnostics
        row["modes"] = dict(diag.modes)
        row["planning_errors"] = len(diag.errors)
        row["planning_error_kinds"] = dict(Counter(e.split("\n")[0][:160] for e in diag.errors))
        row["fallbacks"] = diag.fallbacks
    row["wall_s"] = round(time.perf_counter() - wall0, 2)
    if env is not None:
        env.close()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ids", nargs="*", default=ROAD_IDS)
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per env (or the episode end)")
    parser.add_argument("--out", default="results/roads_smoke.json")
    args = parser.parse_args()
    rows = []
    for env_id in args.ids:
        row = smoke(env_id, args.seconds)
        rows.append(row)
        status = row.get("error") or (f"{row['simulated_s']:.1f}/{row['duration_s']} s crashed={row['crashed']} "
                                      f"off_road_steps={row['off_road_steps']} term={row['terminated']} "
                                      f"trunc={row['truncated']}")
        print(f"{env_id:24s} plan_err={row.get('planning_errors', '-')!s:3s} {status}  "
              f"modes={row.get('modes')}  [{row['wall_s']} s]", flush=True)
        for kind, n in row.get("planning_error_kinds", {}).items():
            print(f"    {n}x {kind}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1, default=str))
    print(f"wrote {out}")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
