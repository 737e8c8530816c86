"""The ``cilqr-agent`` command line: one entry point with sub-commands, each with ``--help``.

    cilqr-agent run --env highway-fast-v0 --seed 0 [--config FILE] [--video PATH [--no-draw-plans]] [--plot PATH]
    cilqr-agent plan SNAPSHOT.json [--config FILE]
    cilqr-agent bench [--horizons 25,50,100] [--obstacles 1,5,20]
    cilqr-agent soak --env highway-fast-v0:200 --env highway-v0:20 --preset lane_change:20 [--duration 10]
    cilqr-agent evaluate --env highway-v0 --seeds 0-49 --policy cilqr --policy idm --policy constant \
        --workers 2 --out results/eval-highway [--config FILE] [--resume]
    cilqr-agent report results/eval-highway         # CSV, summary, table, plots again from the run log
    cilqr-agent replay SNAPSHOT.json [--plot PATH]
    cilqr-agent run --preset lane_change            # a scenario preset of envs/
    cilqr-agent paper --out results/paper           # the paper's cases: figures
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

DEFAULT_ENV = "highway-fast-v0"  # of run and evaluate without --env or --preset
# Exit statuses besides 0 (all went well) and 1 (an unexpected exception, with its traceback):
EXIT_BAD_INPUT = 2          # a bad argument or input file (argparse's usage errors too): the message says what
EXIT_EPISODES_FAILED = 3    # evaluate / report: the run finished, but some episodes failed (rows with status failed)
EXIT_INTERRUPTED = 130      # evaluate: Ctrl-C; what finished is written, and the message says how to resume


def _run(args) -> int:
    from .evaluation.episode import format_summary, run_episode
    from .evaluation.report import jsonable

    env, env_config, config = _env_and_config(args)
    result = run_episode(env, args.seed, config=config, env_config=env_config, video=args.video,
                         plot=args.plot, max_duration=args.duration, progress=args.progress,
                         draw_plans=not args.no_draw_plans)
    print(format_summary(result.summary))
    if args.json:
        print(json.dumps(jsonable(result.summary), allow_nan=False))
    if args.plot:
        print(f"trajectory plot: {args.plot}")
    if args.video:
        print(f"video: {args.video}/{env}-seed{args.seed}-episode-0.mp4")
    return 0


def _plan(args) -> int:
    from .planning.planner import plan_snapshot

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


def _evaluate(args) -> int:
    from .evaluation.drivers import POLICIES
    from .evaluation.runner import EvaluationInterrupted, evaluate

    env, env_config, config = _env_and_config(args)
    out = args.out or f"results/eval-{args.preset and Path(args.preset).stem or env}"
    try:
        evaluation = evaluate(env, args.seeds, policies=args.policy or POLICIES,
                              config=config, env_config=env_config, workers=args.workers, backend=args.backend,
                              out=out, progress=not args.no_progress, constant_controls=tuple(args.constant_controls),
                              max_duration=args.duration,
                              capture_steps_before=None if args.capture_steps < 0 else args.capture_steps,
                              plot_seeds=args.plot_seeds, ray_address=args.ray_address, argv=args.command_line,
                              resume=args.resume)
    except EvaluationInterrupted as stop:
        print(stop.evaluation.table())
        print(f"\ninterrupted: {stop.done} of {stop.total} episodes done (written to {out}); resume with:\n"
              f"  {_resume_command(args.command_line, out)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(evaluation.table())
    timing = evaluation.summary["timing"]
    per_minute = timing["episodes_per_minute"]
    print(f"\n{timing['episodes']} episodes in {timing['wall_time_s']:.1f} s "
          f"({'-' if per_minute is None else f'{per_minute:.1f}'} per minute, {timing['workers']} worker(s), "
          f"{timing['backend']})")
    print(f"written: {out}/run.jsonl, episodes.csv, summary.json, table.md, plots/, traces/, failures/")
    return _failed_status(evaluation, out)


def _report(args) -> int:
    from .evaluation.report import rebuild

    evaluation = rebuild(args.folder)
    print(evaluation.table())
    episodes = evaluation.summary["episodes"]
    if episodes["missing"]:
        print(f"\nincomplete: {episodes['finished']} of {episodes['planned']} episodes are in the log; the run's "
              f"own command with --resume runs the rest", file=sys.stderr)
    print(f"\nwritten from {args.folder}/run.jsonl: episodes.csv, summary.json, table.md, plots/")
    return _failed_status(evaluation, args.folder)


def _failed_status(evaluation, out) -> int:
    """:data:`EXIT_EPISODES_FAILED` (with a line naming them) when any episode of ``evaluation`` failed, else 0."""
    if not evaluation.failed:
        return 0
    failed = [r for r in evaluation.records if not r.ok]
    names = ", ".join(f"{r.policy} seed {r.seed} ({r.error['type']})" for r in failed[:5])
    more = f" and {len(failed) - 5} more" if len(failed) > 5 else ""
    print(f"failed: {len(failed)} episode(s): {names}{more}; tracebacks in {out}/errors/", file=sys.stderr)
    return EXIT_EPISODES_FAILED


def _resume_command(command_line: list[str], out: str) -> str:
    """The command that was run, with ``--out`` spelt out and ``--resume``: it runs the missing episodes."""
    words = list(command_line)
    if "--out" not in words and not any(w.startswith("--out=") for w in words):
        words += ["--out", str(out)]
    if "--resume" not in words:
        words.append("--resume")
    return shlex.join(words)


def _env_and_config(args):
    """The env id, env config and planner config of ``run`` / ``evaluate``: a ``--preset`` of ``envs/`` gives
    all three; ``--env`` and ``--env-config`` given with it take precedence, ``--config`` is the base its
    ``[planner]`` settings go on top of. Without a preset or ``--env``, the env is :data:`DEFAULT_ENV`."""
    env_config = json.loads(args.env_config) if args.env_config else None
    if not args.preset:
        return args.env or DEFAULT_ENV, env_config, args.config
    from .scenarios.presets import load_preset

    preset = load_preset(args.preset)
    merged = {**preset.env_config, **(env_config or {})}
    return args.env or preset.env_id, merged, _preset_planner(preset, args.config)


def _preset_planner(preset, config):
    """The preset's [planner] settings (what the case needs, e.g. its lane-change command) on top of ``config``."""
    from .config import PlannerConfig, as_config

    return PlannerConfig.from_dict(_deep_update(as_config(config).to_dict(), preset.planner))


def _deep_update(base: dict, changes: dict) -> dict:
    for key, value in changes.items():
        base[key] = _deep_update(base.get(key, {}), value) if isinstance(value, dict) else value
    return base


def _soak(args) -> int:
    from .errors import ConfigError
    from .evaluation import soak
    from .scenarios.presets import load_preset

    if not args.env and not args.preset:
        raise ConfigError("soak needs at least one --env ID:EPISODES or --preset NAME:EPISODES, e.g. "
                          "--env highway-fast-v0:200")
    cases = [soak.SoakCase(env_id, env_id, count) for env_id, count in args.env]
    for name, count in args.preset:
        preset = load_preset(name)
        cases.append(soak.SoakCase(f"preset:{preset.name}", preset.env_id, count, preset.env_config,
                                   _preset_planner(preset, args.config)))
    return soak.run(args, cases)


def _paper(args) -> int:
    from .scenarios.paper import CASES, reproduce

    reproduce(args.out, seed=args.seed, cases=args.case or CASES)
    print(f"figures and paper.json: {args.out}")
    return 0


def _replay(args) -> int:
    from .evaluation.plots import plot_replay
    from .evaluation.replay import format_replay, replay

    result = replay(args.snapshot, args.config)
    print(format_replay(result))
    path = args.plot or str(Path(args.snapshot).with_suffix(".png"))
    plot_replay(result, Path(path))
    print(f"plot: {path}")
    return 0


def _seed_list(text: str) -> list[int]:
    from .evaluation.runner import parse_seeds

    return parse_seeds(text)


def _pair(text: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r}: give two numbers 'a,delta' [m/s^2, rad], e.g. '0,0'")
    try:
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give two numbers 'a,delta' [m/s^2, rad], e.g. '0,0'") from None


def _shared_options() -> tuple[argparse.ArgumentParser, ...]:
    """The options several sub-commands take, each declared once: argparse parent parsers for the planner
    config (``--config``), the scenario (``--env``, ``--preset``, ``--env-config``, ``--duration``) and the
    reset seed (``--seed``)."""
    planner = argparse.ArgumentParser(add_help=False)
    planner.add_argument("--config", default=None, help="planner config TOML (default: built-in defaults)")

    scenario = argparse.ArgumentParser(add_help=False)
    scenario.add_argument("--env", default=None, help=f"gymnasium env id (default: the preset's, else {DEFAULT_ENV})")
    scenario.add_argument("--preset", default=None,
                          help="a scenario preset of envs/ (a path or a name, e.g. lane_change); its [planner] "
                               "settings go on top of --config")
    scenario.add_argument("--env-config", default=None,
                          help='highway-env config as JSON, e.g. \'{"vehicles_count": 20}\' (on top of a preset\'s)')
    scenario.add_argument("--duration", type=float, default=None,
                          help="stop each episode after this many simulated seconds (default: the env's "
                               "duration, else 40 s)")

    seed = argparse.ArgumentParser(add_help=False)
    seed.add_argument("--seed", type=int, default=0, help="reset seed (default: 0)")
    return planner, scenario, seed


def build_parser() -> argparse.ArgumentParser:
    """The ``cilqr-agent`` parser: one sub-parser per command, its handler as ``func``."""
    from .evaluation import soak
    from .evaluation.drivers import POLICIES
    from .evaluation.runner import BACKENDS
    from .scenarios.paper import CASES
    from .tools import bench

    parser = argparse.ArgumentParser(prog="cilqr-agent", description="A CILQR planner driving highway-env's ego car.")
    sub = parser.add_subparsers(dest="command", required=True)
    planner, scenario, seed = _shared_options()

    p = sub.add_parser("run", parents=[scenario, seed, planner], help="one closed-loop episode with a printed summary")
    p.add_argument("--video", default=None, metavar="DIR", help="write an MP4 of the episode into this folder "
                   "(needs moviepy: pip install 'cilqr-agent[video]')")
    p.add_argument("--no-draw-plans", action="store_true", help="a --video without the plans, candidates and "
                   "obstacle ellipses drawn on its frames")
    p.add_argument("--plot", default=None, help="write a trajectory plot (PNG) to this path")
    p.add_argument("--progress", action="store_true", help="print a line per simulated second")
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    p.set_defaults(func=_run)

    p = sub.add_parser("plan", parents=[planner], help="one headless planning step on a snapshot JSON file")
    p.add_argument("snapshot", help="snapshot JSON (format: cilqr_agent.planning.snapshot)")
    p.set_defaults(func=_plan)

    p = sub.add_parser("evaluate", parents=[scenario, planner],
                       help="several policies over the same seeds: metrics, CSV/JSON, table, plots")
    p.add_argument("--seeds", default="0-9", help="e.g. 0-49 or 0,3,5-7 (default: 0-9)")
    p.add_argument("--policy", action="append", choices=POLICIES, help="repeat for several (default: all)")
    p.add_argument("--workers", type=int, default=1, help="parallel episodes (default: 1)")
    p.add_argument("--backend", default="process", choices=BACKENDS,
                   help="local process pool, or Ray (pip install 'cilqr-agent[ray]')")
    p.add_argument("--ray-address", default=None, help="with --backend ray: the cluster to join (e.g. auto, "
                   "ray://head:10001); default: a local Ray instance with --workers CPUs")
    p.add_argument("--out", default=None, help="output folder (default: results/eval-ENV)")
    p.add_argument("--constant-controls", type=_pair, default=(0.0, 0.0), metavar="A,DELTA",
                   help="the constant policy's acceleration [m/s^2] and steering [rad] (default: 0,0)")
    p.add_argument("--capture-steps", type=int, default=3,
                   help="planning snapshots kept before each collision / fallback (default: 3; -1: none)")
    p.add_argument("--plot-seeds", type=_seed_list, default=None,
                   help="seeds to plot over time (default: the first and up to two failing ones)")
    p.add_argument("--resume", action="store_true",
                   help="go on with the run in --out: the (policy, seed) episodes already in its run.jsonl are not run "
                        "again (refused when the log was written with another env, env config, planner config or "
                        "version)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("report", help="rebuild an evaluation's CSV, summary, table and plots from its run log")
    p.add_argument("folder", help="the --out folder of a cilqr-agent evaluate run (with its run.jsonl)")
    p.set_defaults(func=_report)

    p = sub.add_parser("paper", parents=[seed],
                       help="the paper's cases as scenario episodes: figures and measured figures")
    p.add_argument("--out", default="results/paper", help="folder for the PNGs and paper.json (default: results/paper)")
    p.add_argument("--case", action="append", choices=CASES, help="repeat for several (default: all)")
    p.set_defaults(func=_paper)

    p = sub.add_parser("replay", help="re-solve a saved planning snapshot offline and plot it")
    p.add_argument("snapshot", help="snapshot JSON (e.g. from an evaluation's failures/ folder)")
    p.add_argument("--config", default=None, help="planner config TOML (default: the snapshot's own)")
    p.add_argument("--plot", default=None, help="PNG path (default: the snapshot's path with .png)")
    p.set_defaults(func=_replay)

    p = sub.add_parser("soak", parents=[planner],
                       help="many episodes across env ids and seeds: exceptions, NaN actions, fallbacks")
    soak.add_arguments(p)
    p.set_defaults(func=_soak)

    p = sub.add_parser("bench", help="solve-time table of the CILQR solver (and IPOPT, with casadi)")
    bench.add_arguments(p)
    p.set_defaults(func=bench.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .errors import CilqrError

    args = build_parser().parse_args(argv)
    args.command_line = ["cilqr-agent", *(sys.argv[1:] if argv is None else argv)]
    try:
        return int(args.func(args) or 0)
    except CilqrError as exc:  # bad input: its message says what is wrong and what to do, a traceback would not
        print(f"cilqr-agent {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
