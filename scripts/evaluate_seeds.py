"""Closed-loop episodes of the CILQR agent over a range of seeds: one line per episode, then totals.

    python scripts/evaluate_seeds.py --env highway-v0 --seeds 0-19 [--config FILE] [--out results/x.json]

A plain loop over `cilqr_agent.run_episode`; the JSON holds every episode's summary.
"""

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import cilqr_agent as ca
from cilqr_agent.metrics import episode_metrics


def parse_seeds(text: str) -> list[int]:
    seeds = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi or lo) + 1))
    return seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="highway-fast-v0")
    parser.add_argument("--seeds", default="0-9", help="e.g. 0-19 or 0,3,5-7")
    parser.add_argument("--config", default=None, help="planner config TOML")
    parser.add_argument("--out", default=None, help="write the summaries as JSON here")
    args = parser.parse_args()

    rows, t0 = [], time.perf_counter()
    for seed in parse_seeds(args.seeds):
        result = ca.run_episode(args.env, seed, config=args.config)
        s = result.summary
        m = episode_metrics(result.trace, dt=result.config.dt, crashed=s["crashed"])
        s.update(comfort_share=m["share_comfort_all"], a_lat_max=m["a_lat_max_abs_mps2"],
                 jerk_lon_max=m["jerk_lon_max_abs_mps3"], min_ttc_s=m["min_ttc_s"])
        rows.append(s)
        print(f"seed {seed:3d}  {'CRASH' if s['crashed'] else 'ok   '}  {s['duration_s']:5.1f} s  "
              f"{s['mean_speed']:5.2f} m/s  {s['distance_m']:6.0f} m  lane changes {s['lane_changes']:2d}  "
              f"off-road steps {s['off_road_steps']}  fallbacks {s['fallbacks']:3d}  "
              f"step p50 {s['planning_ms_p50']:5.2f} ms  solve p50 {s['solve_ms_p50']:5.2f} ms  "
              f"comfort {100 * (s['comfort_share'] or 0):5.1f} %  max |a_lat| {s['a_lat_max'] or 0:5.1f} m/s^2",
              flush=True)
    crashes = sum(s["crashed"] for s in rows)
    off_road = sum(s["off_road_steps"] > 0 for s in rows)
    print(f"\n{args.env}: {len(rows)} episodes, {crashes} collisions, {off_road} with off-road steps, "
          f"mean speed {np.mean([s['mean_speed'] for s in rows]):.2f} m/s, "
          f"mean distance {np.mean([s['distance_m'] for s in rows]):.0f} m, "
          f"fallbacks {sum(s['fallbacks'] for s in rows)}, "
          f"steps inside nuPlan's comfort limits {100 * np.mean([s['comfort_share'] or 0 for s in rows]):.1f} %, "
          f"median max |a_lat| {np.median([s['a_lat_max'] or 0 for s in rows]):.1f} m/s^2, "
          f"median step p50 {np.median([s['planning_ms_p50'] for s in rows]):.2f} ms, "
          f"median solve p50 {np.median([s['solve_ms_p50'] for s in rows]):.2f} ms "
          f"({time.perf_counter() - t0:.0f} s wall, {platform.node()}, {platform.processor() or platform.machine()})")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"env": args.env, "version": ca.__version__, "episodes": rows},
                                             indent=1, default=str))


if __name__ == "__main__":
    main()
