"""Soak test: many closed-loop episodes across env ids, presets and seeds, counting what must never happen.

    cilqr-agent soak --env highway-fast-v0:200 --env highway-v0:20 --preset lane_change:20 \
        [--seed-start 0] [--duration 10] [--out FILE]

Per episode it records an exception escaping the control loop (must be 0), actions that are not finite
or not inside the action space (must be 0), exceptions the policy caught inside planning (each ended in
braking), fallback and emergency-tier steps and collisions. Each row is appended to ``FILE`` with the
suffix ``.jsonl`` as its episode ends (a soak killed after an hour keeps what it ran); the totals per
case go to ``FILE`` at the end. A benchmark, not a test: it takes minutes to hours.
"""

from __future__ import annotations

import argparse
import json
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._version import __version__
from ..config import PlannerConfig, as_config
from ..agent.environment import make_env
from ..agent.policy import CILQRPolicy
from .episode import DEFAULT_MAX_DURATION
from .report import jsonable
from .runlog import append_line
from ..planning.modes import Mode


@dataclass(frozen=True)
class SoakCase:
    """``episodes`` episodes of ``env_id`` (seeds ``seed_start`` on), under the name ``label`` in the totals;
    a preset brings its env config and its planner config (None: the soak's ``--config``)."""

    label: str
    env_id: str
    episodes: int
    env_config: dict | None = None
    config: PlannerConfig | None = None


def soak_episode(env_id: str, seed: int, config=None, env_config: dict | None = None,
                 max_duration: float | None = None) -> dict[str, Any]:
    """One episode; never raises: an escaping exception is recorded in the row."""
    row: dict[str, Any] = {"env_id": env_id, "seed": seed, "exception": None, "steps": 0, "non_finite_actions": 0,
                           "out_of_space_actions": 0, "caught_errors": 0, "fallbacks": 0, "emergencies": 0,
                           "crashed": False}
    t0 = time.perf_counter()
    env = None
    try:
        env = make_env(env_id, env_config)
        policy = CILQRPolicy(env, config)
        obs, _ = env.reset(seed=seed)
        duration = max_duration or env.unwrapped.config.get("duration") or DEFAULT_MAX_DURATION
        dt = 1.0 / env.unwrapped.config["policy_frequency"]
        done, t = False, 0.0
        while not done and t < duration - 1e-9:
            action = policy(obs)
            if not np.all(np.isfinite(action)):
                row["non_finite_actions"] += 1
            elif not env.action_space.contains(action):
                row["out_of_space_actions"] += 1
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            t += dt
            row["steps"] += 1
        diag = policy.diagnostics
        row.update(caught_errors=int(diag.modes.get(Mode.ERROR_BRAKE, 0)), fallbacks=int(diag.fallbacks),
                   emergencies=int(diag.modes.get(Mode.EMERGENCY, 0)), crashed=bool(env.unwrapped.vehicle.crashed),
                   modes=dict(diag.modes), errors=list(diag.errors[:3]))
    except Exception as exc:  # noqa: BLE001 - counted, that is the point
        row["exception"] = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    finally:
        if env is not None:
            env.close()
    row["wall_s"] = time.perf_counter() - t0
    return row


COUNTED = ("non_finite_actions", "out_of_space_actions", "caught_errors", "fallbacks", "emergencies", "steps",
           "wall_s")  # summed per case, besides the episodes, exceptions and collisions


def run_soak(cases: list[SoakCase], seed_start: int = 0, config=None, progress: bool = True,
             max_duration: float | None = None, rows_path: Path | None = None) -> dict:
    """Every case's episodes; the rows (each appended to ``rows_path`` as JSON lines as it ends) and the
    totals per case label."""
    cfg = as_config(config)
    rows = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(case.episodes for case in cases), unit="episode")
    sink = open(rows_path, "ab") if rows_path is not None else None
    try:
        for case in cases:
            for seed in range(seed_start, seed_start + case.episodes):
                row = {"case": case.label, **soak_episode(case.env_id, seed, case.config or cfg, case.env_config,
                                                          max_duration)}
                rows.append(row)
                if sink is not None:
                    append_line(sink, jsonable(row))
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(case=case.label, seed=seed)
    finally:
        if bar is not None:
            bar.close()
        if sink is not None:
            sink.close()
    totals = {}
    for case in cases:
        mine = [r for r in rows if r["case"] == case.label]
        totals[case.label] = {"episodes": len(mine), "exceptions": sum(r["exception"] is not None for r in mine),
                              "collisions": sum(r["crashed"] for r in mine),
                              **{key: sum(r[key] for r in mine) for key in COUNTED}}
    return {"version": __version__, "config": cfg.to_dict(), "seed_start": seed_start, "max_duration_s": max_duration,
            "cases": [{"label": c.label, "env_id": c.env_id, "episodes": c.episodes, "env_config": c.env_config}
                      for c in cases], "totals": totals, "rows": rows}


def format_totals(result: dict) -> str:
    head = (f"{'case':<24} {'episodes':>8} {'steps':>7} {'exceptions':>10} {'non-finite':>10} {'out of space':>12} "
            f"{'caught errors':>13} {'fallbacks':>9} {'emergencies':>11} {'collisions':>10} {'wall s':>7}")
    lines = [head, "-" * len(head)]
    for label, t in result["totals"].items():
        lines.append(f"{label:<24} {t['episodes']:>8} {t['steps']:>7} {t['exceptions']:>10} "
                     f"{t['non_finite_actions']:>10} {t['out_of_space_actions']:>12} {t['caught_errors']:>13} "
                     f"{t['fallbacks']:>9} {t['emergencies']:>11} {t['collisions']:>10} {t['wall_s']:>7.0f}")
    return "\n".join(lines)


def name_count(text: str) -> tuple[str, int]:
    """``"NAME:COUNT"`` (the name may hold colons itself, e.g. ``module:env-id:20``) as ``(NAME, COUNT)``."""
    name, _, count = text.rpartition(":")
    if not name or not count.isdigit() or int(count) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME:EPISODES, e.g. highway-fast-v0:200 or lane_change:20")
    return name, int(count)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``soak`` sub-command's own options (``--config`` is one the command line shares with others;
    the command line turns ``--preset`` into cases, the presets being a later layer's)."""
    parser.add_argument("--env", type=name_count, action="append", default=[], metavar="ID:EPISODES",
                        help="env id and number of episodes (seeds seed-start, seed-start+1, ...); repeatable")
    parser.add_argument("--preset", type=name_count, action="append", default=[], metavar="NAME:EPISODES",
                        help="a scenario preset of envs/ (its env, env config and planner settings) and a number of "
                             "episodes; repeatable")
    parser.add_argument("--seed-start", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop each episode after this many simulated seconds (default: the env's duration)")
    parser.add_argument("--out", type=Path, default=Path("results/soak.json"),
                        help="JSON output file of the totals and rows (the rows also go to its .jsonl as they end)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args, cases: list[SoakCase]) -> int:
    """The ``soak`` command on ``cases`` (``--env`` and ``--preset`` resolved): 1 when any episode raised or
    sent a bad action, else 0."""
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows_path = args.out.with_suffix(".jsonl")
    rows_path.unlink(missing_ok=True)
    result = run_soak(cases, args.seed_start, args.config, progress=not args.no_progress, max_duration=args.duration,
                      rows_path=rows_path)
    print(format_totals(result))
    args.out.write_text(json.dumps(jsonable(result), indent=1, allow_nan=False))
    print(f"wrote {args.out} (rows as they ran: {rows_path})")
    bad = sum(t["exceptions"] + t["non_finite_actions"] + t["out_of_space_actions"] for t in result["totals"].values())
    return 1 if bad else 0
