"""Compare policies over seeds: the CILQR agent, highway-env's IDM/MOBIL driver and a constant action.

    python scripts/evaluate.py --env highway-v0 --seeds 0-49 --workers 2 --out results/eval-highway-v0

The same job as ``cilqr-agent evaluate``, written out with the library's API: run every policy on
every seed, then read the per-episode rows and the per-policy summary.
"""

import argparse

import cilqr_agent as ca
from cilqr_agent.evaluation.drivers import POLICIES


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="highway-fast-v0")
    parser.add_argument("--seeds", default="0-9", help="e.g. 0-49 or 0,3,5-7")
    parser.add_argument("--policies", default=",".join(POLICIES), help="comma-separated")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--config", default=None, help="planner config TOML")
    parser.add_argument("--out", default=None, help="folder for run.jsonl, episodes.csv, summary.json, plots, failures")
    args = parser.parse_args()

    evaluation = ca.evaluate(args.env, args.seeds, policies=args.policies.split(","), config=args.config,
                             workers=args.workers, out=args.out)

    # One row per (policy, seed) episode, in policy order then seed order; a failed one says why.
    for row in evaluation.rows:
        if row["status"] != "ok":
            print(f"{row['policy']:8s} seed {row['seed']:3d}  FAILED    {row['error_type']}: {row['error_message']}")
            continue
        print(f"{row['policy']:8s} seed {row['seed']:3d}  {'COLLISION' if row['collision'] else 'ok       '}  "
              f"{row['mean_speed_mps']:5.2f} m/s  {row['distance_m']:6.0f} m  lane changes {row['lane_changes']:2d}  "
              f"comfort {100 * (row['share_comfort_all'] or 0):5.1f} %")

    # Per policy: rates with their Wilson 95 % interval, means with spread.
    print()
    for name, s in evaluation.summary["policies"].items():
        lo, hi = s["collision"]["ci95"]
        print(f"{name}: {s['collision']['count']}/{s['episodes']} collisions (95 % CI {100 * lo:.0f}-{100 * hi:.0f} %), "
              f"mean speed {s['mean_speed_mps']['mean']:.2f} ± {s['mean_speed_mps']['std']:.2f} m/s")
    print()
    print(evaluation.table())


if __name__ == "__main__":
    main()
