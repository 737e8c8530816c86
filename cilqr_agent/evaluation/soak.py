"""Soak test: many closed-loop episodes across env ids and seeds, counting what must never happen.

    cilqr-agent soak --env highway-fast-v0:200 --env highway-v0:20 [--seed-start 0] [--out FILE]

Per episode it records an exception escaping the control loop (must be 0), actions that are not
finite or not inside the action space (must be 0), exceptions the policy caught inside planning (each
ended in braking), fallbacks and collisions. A benchmark, not a test: it takes minutes.
"""

from __future__ import annotations

import argparse
import json
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from .._version import __version__
from ..config import as_config
from ..agent.environment import make_env
from ..agent.policy import CILQRPolicy
from .report import jsonable
from ..planning.modes import Mode


def soak_episode(env_id: str, seed: int, config=None) -> dict[str, Any]:
    """One episode; never raises: an escaping exception is recorded in the row."""
    row: dict[str, Any] = {"env_id": env_id, "seed": seed, "exception": None, "steps": 0, "bad_actions": 0,
                           "caught_errors": 0, "fallbacks": 0, "crashed": False}
    t0 = time.perf_counter()
    env = None
    try:
        env = make_env(env_id)
        policy = CILQRPolicy(env, config)
        obs, _ = env.reset(seed=seed)
        duration = env.unwrapped.config.get("duration") or 40.0
        dt = 1.0 / env.unwrapped.config["policy_frequency"]
        done, t = False, 0.0
        while not done and t < duration - 1e-9:
            action = policy(obs)
            if not (np.all(np.isfinite(action)) and env.action_space.contains(action)):
                row["bad_actions"] += 1
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            t += dt
            row["steps"] += 1
        diag = policy.diagnostics
        row.update(caught_errors=int(diag.modes.get(Mode.ERROR_BRAKE, 0)), fallbacks=int(diag.fallbacks),
                   crashed=bool(env.unwrapped.vehicle.crashed), modes=dict(diag.modes),
                   errors=list(diag.errors[:3]))
    except Exception as exc:  # noqa: BLE001 - counted, that is the point
        row["exception"] = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    finally:
        if env is not None:
            env.close()
    row["wall_s"] = time.perf_counter() - t0
    return row


def run_soak(plan: list[tuple[str, int]], seed_start: int = 0, config=None, progress: bool = True) -> dict:
    """``plan``: ``(env_id, episodes)`` pairs. Returns the rows and totals per env id."""
    cfg = as_config(config)
    rows = []
    total = sum(n for _, n in plan)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="episode")
    for env_id, episodes in plan:
        for seed in range(seed_start, seed_start + episodes):
            rows.append(soak_episode(env_id, seed, cfg))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(env=env_id, seed=seed)
    if bar is not None:
        bar.close()
    totals = {}
    for env_id, _ in plan:
        mine = [r for r in rows if r["env_id"] == env_id]
        totals[env_id] = {
            "episodes": len(mine), "exceptions": sum(r["exception"] is not None for r in mine),
            "bad_actions": sum(r["bad_actions"] for r in mine), "caught_errors": sum(r["caught_errors"] for r in mine),
            "fallbacks": sum(r["fallbacks"] for r in mine), "collisions": sum(r["crashed"] for r in mine),
            "steps": sum(r["steps"] for r in mine), "wall_s": sum(r["wall_s"] for r in mine)}
    return {"version": __version__, "config": cfg.to_dict(), "seed_start": seed_start, "totals": totals, "rows": rows}


def format_totals(result: dict) -> str:
    head = f"{'env':<18} {'episodes':>8} {'steps':>7} {'exceptions':>10} {'NaN/out actions':>15} " \
           f"{'caught errors':>13} {'fallbacks':>9} {'collisions':>10} {'wall s':>7}"
    lines = [head, "-" * len(head)]
    for env_id, t in result["totals"].items():
        lines.append(f"{env_id:<18} {t['episodes']:>8} {t['steps']:>7} {t['exceptions']:>10} {t['bad_actions']:>15} "
                     f"{t['caught_errors']:>13} {t['fallbacks']:>9} {t['collisions']:>10} {t['wall_s']:>7.0f}")
    return "\n".join(lines)


def _env_count(text: str) -> tuple[str, int]:
    env_id, _, count = text.rpartition(":")
    if not env_id or not count.isdigit() or int(count) < 1:
        raise argparse.ArgumentTypeError(f"--env {text!r}: expected ENV_ID:EPISODES, e.g. highway-fast-v0:200")
    return env_id, int(count)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``soak`` sub-command's own options (``--config`` is one the command line shares with others)."""
    parser.add_argument("--env", type=_env_count, action="append", required=True, metavar="ID:EPISODES",
                        help="env id and number of episodes (seeds seed-start, seed-start+1, ...); repeatable")
    parser.add_argument("--seed-start", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--out", type=Path, default=Path("results/soak.json"), help="JSON output file")


def run(args) -> int:
    result = run_soak(args.env, args.seed_start, args.config)
    print(format_totals(result))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(jsonable(result), indent=1, allow_nan=False))
    print(f"wrote {args.out}")
    bad = sum(t["exceptions"] + t["bad_actions"] for t in result["totals"].values())
    return 1 if bad else 0
