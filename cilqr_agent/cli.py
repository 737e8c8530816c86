"""The ``cilqr-agent`` command line: one entry point with sub-commands, each with ``--help``.

    cilqr-agent run --env highway-fast-v0 --seed 0 [--config FILE] [--video PATH] [--plot PATH]
    cilqr-agent plan SNAPSHOT.json [--config FILE]
    cilqr-agent bench [--horizons 25,50,100] [--obstacles 1,5,20]
    cilqr-agent soak --env highway-fast-v0:200 --env highway-v0:20
"""

from __future__ import annotations

import argparse
import json
import sys


def _run(args) -> int:
    from .episode import format_summary, run_episode

    env_config = json.loads(args.env_config) if args.env_config else None
    result = run_episode(args.env, args.seed, config=args.config, env_config=env_config, video=args.video,
                         plot=args.plot, max_duration=args.duration, progress=args.progress)
    print(format_summary(result.summary))
    if args.json:
        print(json.dumps(result.summary, default=str))
    if args.plot:
        print(f"trajectory plot: {args.plot}")
    if args.video:
        print(f"video: {args.video}/{args.env}-seed{args.seed}-episode-0.mp4")
    return 0


def _plan(args) -> int:
    from .planner import plan_snapshot

    with open(args.snapshot) as fh:
        snapshot = json.load(fh)
    plan = plan_snapshot(snapshot, args.config)
    print(f"lane {plan.lane}  status {plan.status.value}  feasible {plan.feasible}  cost {plan.cost:.3f}  "
          f"iterations {plan.iterations}  solve {1e3 * plan.solve_time_s:.2f} ms")
    print(f"first control: acceleration {plan.acceleration[0]:+.3f} m/s^2, steering {plan.steering[0]:+.4f} rad")
    for c in plan.candidates:
        r = c.result
        print(f"  candidate lane {c.lane}: score {c.score:.3f} status {r.status.value} "
              f"max violation {r.max_violation:.4f} iterations {r.iterations}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cilqr-agent", description="A CILQR planner driving highway-env's ego car.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="one closed-loop episode with a printed summary")
    p.add_argument("--env", default="highway-fast-v0", help="gymnasium env id (default: highway-fast-v0)")
    p.add_argument("--seed", type=int, default=0, help="reset seed (default: 0)")
    p.add_argument("--config", default=None, help="planner config TOML (default: built-in defaults)")
    p.add_argument("--env-config", default=None, help='highway-env config as JSON, e.g. \'{"vehicles_count": 20}\'')
    p.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds")
    p.add_argument("--video", default=None, metavar="DIR", help="write an MP4 of the episode into this folder "
                   "(needs moviepy: pip install 'cilqr-agent[video]')")
    p.add_argument("--plot", default=None, help="write a trajectory plot (PNG) to this path")
    p.add_argument("--progress", action="store_true", help="print a line per simulated second")
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    p.set_defaults(func=_run)

    p = sub.add_parser("plan", help="one headless planning step on a snapshot JSON file")
    p.add_argument("snapshot", help="snapshot JSON (format: cilqr_agent.snapshot)")
    p.add_argument("--config", default=None, help="planner config TOML")
    p.set_defaults(func=_plan)

    from . import bench, soak

    p = sub.add_parser("soak", help="many episodes across env ids and seeds: exceptions, NaN actions, fallbacks")
    soak.add_arguments(p)
    p.set_defaults(func=soak.run)

    p = sub.add_parser("bench", help="solve-time table of the CILQR solver (and IPOPT, with casadi)")
    bench.add_arguments(p)
    p.set_defaults(func=bench.run)

    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
