"""Evaluation over seeds: several policies on the same seeds in one run, in parallel, with reports.

    >>> import cilqr_agent as ca
    >>> ev = ca.evaluate("highway-fast-v0", seeds=[0, 1], policies=["cilqr", "idm"],
    ...                  env_config={"vehicles_count": 5, "duration": 3}, progress=False)
    >>> sorted(ev.summary["policies"])
    ['cilqr', 'idm']

Every (policy, seed) episode is a task; tasks run in a local process pool (``backend="process"``) or on
Ray (``backend="ray"``, the optional extra ``cilqr-agent[ray]``), and the rows come back in the order
of ``policies`` then ``seeds`` whatever the number of workers. An episode depends only on its env id,
env config, seed, policy and planner config (the planner has no wall-clock budget by default), so all
numbers except the timings (:data:`~cilqr_agent.evaluation.report.TIMING_COLUMNS`) are the same for any
worker count or backend.

The statistics, the table and the files are :mod:`cilqr_agent.evaluation.report`'s. Outputs in ``out``
(see :func:`~cilqr_agent.evaluation.report.write_outputs`): ``episodes.csv`` (a row per episode), ``summary.json``
(run metadata, per-policy aggregates, timings), ``table.md`` (the printed comparison), ``plots/`` and
``failures/`` (planning snapshots before every collision and fallback, for ``cilqr-agent replay``).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import metrics
from .._version import __version__
from ..config import PlannerConfig, as_config
from .drivers import POLICIES
from .machine import machine_facts
from ..planning.modes import Mode
from ..errors import ConfigError
from .report import default_plot_seeds, format_table, jsonable, seed_text, summarise_policy, write_outputs

BACKENDS = ("process", "ray")
SOFTWARE = ("numpy", "numba", "gymnasium", "highway-env")  # whose versions summary.json records
SERIES_STRIDE_S = 0.5  # [s] sampling of the positions kept for trajectory plots


# --------------------------------------------------------------------------------------------------
# Tasks (what a worker runs)


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to run: everything it depends on, as plain picklable data."""

    env_id: str
    seed: int
    policy: str
    config: dict[str, Any]
    env_config: dict[str, Any] | None = None
    constant_controls: tuple[float, float] = (0.0, 0.0)
    max_duration: float | None = None
    capture_steps_before: int | None = 3


@dataclass
class EpisodeRecord:
    """What a worker sends back: the CSV row, series for plots, step times and captured failures."""

    policy: str
    seed: int
    row: dict[str, Any]
    series: dict[str, Any]
    step_times_s: list[float]
    solve_times_s: list[float]
    failures: list[dict] = field(default_factory=list)


def run_task(task: EpisodeTask) -> EpisodeRecord:
    """Run one episode (in whatever process) and reduce it to an :class:`EpisodeRecord`."""
    from .episode import run_episode

    result = run_episode(task.env_id, task.seed, config=task.config, env_config=task.env_config,
                         policy=task.policy, constant_controls=task.constant_controls,
                         max_duration=task.max_duration, capture_steps_before=task.capture_steps_before)
    trace, summary = result.trace, result.summary
    row = {key: value for key, value in result.metrics.items()}
    row.update(wall_time_s=summary["wall_time_s"], terminated=summary["terminated"],
               truncated=summary["truncated"], caught_errors=(summary["modes"] or {}).get(Mode.ERROR_BRAKE, 0),
               failure_events=summary.get("failure_events"))
    return EpisodeRecord(policy=task.policy, seed=task.seed, row=row, series=_series(trace, result.dt),
                         step_times_s=list(trace.step_time_s), solve_times_s=list(trace.solve_time_s),
                         failures=result.failures)


def _series(trace, dt: float) -> dict[str, Any]:
    """Per-time series for the plots: speed, accelerations, jerk; positions sampled every SERIES_STRIDE_S."""
    ego = np.asarray(trace.ego, dtype=float).reshape(-1, 4)
    stride = max(1, int(round(SERIES_STRIDE_S / dt)))
    return {
        "t": np.asarray(trace.t, dtype=float),
        "speed": ego[:, 2],
        "a_lon": metrics.longitudinal_acceleration(ego[:, 2], dt),
        "a_lat": metrics.lateral_acceleration(ego[:, 2], ego[:, 3], dt),
        "jerk_lon": metrics.longitudinal_jerk(ego[:, 2], dt),
        "xy": ego[:, :2],
        "modes": [str(mode) for mode in trace.mode],  # per step; empty for drivers that do not plan
        "sampled": list(range(0, len(ego), stride)),
        "others": [np.asarray(trace.others[k]) for k in range(0, len(ego), stride)],
    }


# --------------------------------------------------------------------------------------------------
# Running


@dataclass
class Evaluation:
    """The outcome of :func:`evaluate`: the rows (policy order, then seed order), the summary, the records."""

    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    records: list[EpisodeRecord]
    out: Path | None = None

    def table(self) -> str:
        return format_table(self.summary)


def parse_seeds(text: str | int | Sequence[int]) -> list[int]:
    """Seeds from ``"0-49"``, ``"0,3,5-7"``, an int or a sequence of ints (order kept, duplicates refused)."""
    if isinstance(text, (int, np.integer)) and not isinstance(text, bool):
        seeds = [int(text)]
    elif isinstance(text, str):
        seeds = []
        for part in text.replace(" ", "").split(","):
            lo, dash, hi = part.partition("-")
            try:
                lo_i, hi_i = int(lo), int(hi) if dash else int(lo)
            except ValueError:
                raise ConfigError(f"seeds {text!r}: {part!r} is not a seed or a range; write e.g. '0-49' or "
                                  "'0,3,5-7' (non-negative integers)") from None
            if hi_i < lo_i:
                raise ConfigError(f"seeds {text!r}: the range {part!r} runs backwards; write it as '{hi_i}-{lo_i}'")
            seeds.extend(range(lo_i, hi_i + 1))
    else:
        try:
            seeds = [int(s) for s in text]
        except (TypeError, ValueError):
            raise ConfigError(f"seeds must be a string like '0-49', an int or a list of ints; got {text!r:.80}") from None
    if not seeds:
        raise ConfigError(f"seeds {text!r} name no seed")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds {text!r} repeat a seed; each (policy, seed) episode runs once")
    return seeds


def evaluate(env_id: str, seeds: str | Sequence[int] = "0-9", policies: Sequence[str] = POLICIES,
             config: PlannerConfig | dict | str | None = None, env_config: dict | None = None, *,
             workers: int = 1, backend: str = "process", out: str | Path | None = None, progress: bool = True,
             constant_controls: tuple[float, float] = (0.0, 0.0), max_duration: float | None = None,
             capture_steps_before: int | None = 3, plot_seeds: Sequence[int] | None = None,
             ray_address: str | None = None, argv: Sequence[str] | None = None) -> Evaluation:
    """Run every policy on every seed of ``env_id`` and summarise.

    Args:
        env_id: gymnasium env id (made with :func:`cilqr_agent.make_env`).
        seeds: reset seeds (see :func:`parse_seeds`).
        policies: any of ``"cilqr"``, ``"idm"``, ``"constant"`` (see :mod:`cilqr_agent.evaluation.drivers`).
        config: the CILQR planner config (object, dict, TOML path or None); also gives the IDM driver's
            desired speed.
        env_config: highway-env config on top of the agent's settings.
        workers: parallel episodes (``1``: in this process).
        backend: ``"process"`` (a local process pool) or ``"ray"`` (the Ray cluster at ``ray_address``, or
            the one ``ray.init`` was already called for, else a local one with ``workers`` CPUs; on a
            cluster every task asks for one CPU, and ``workers`` does not cap them).
        out: folder for the CSV, JSON, table, plots and failure snapshots; None: nothing is written.
        progress: show a progress bar (tqdm) on stderr.
        constant_controls: the ``constant`` policy's ``[a, delta]`` [m/s^2, rad].
        max_duration: cap on simulated time per episode [s] (default: the env's ``duration``).
        capture_steps_before: planning steps kept before each collision / fallback (None: no capture).
        plot_seeds: seeds whose time series and trajectories are plotted (default: the first seed and
            up to two seeds where the CILQR agent collided or left the road).
        ray_address: a Ray cluster to join (e.g. ``"ray://head:10001"`` or ``"auto"``) with ``backend="ray"``.
        argv: the command line, recorded in the summary.
    """
    policies, seeds, cfg, effective_env_config = _check_inputs(env_id, seeds, policies, config, env_config, workers,
                                                               backend, plot_seeds)
    tasks = [EpisodeTask(env_id, seed, name, cfg.to_dict(), env_config, tuple(map(float, constant_controls)),
                         max_duration, capture_steps_before) for seed in seeds for name in policies]
    records, wall = _run_episodes(tasks, policies, seeds, workers, backend, progress, env_id, ray_address)
    meta = {
        "package_version": __version__, "env_id": env_id, "seeds": seeds, "policies": policies,
        "planner_config": cfg.to_dict(), "planner_config_sha": config_digest(cfg), "env_config_given": env_config,
        "env_config": effective_env_config, "constant_controls": list(map(float, constant_controls)),
        "max_duration_s": max_duration, "capture_steps_before": capture_steps_before,
        "command": list(argv) if argv is not None else None, **_software_and_machine(),
    }
    evaluation = Evaluation(rows=_rows(records, meta), summary=_summary(meta, records, wall, workers, backend),
                            records=records, out=Path(out) if out else None)
    if out is not None:
        chosen = list(plot_seeds) if plot_seeds is not None else default_plot_seeds(records, seeds)
        write_outputs(evaluation, Path(out), chosen)
    return evaluation


def _check_inputs(env_id, seeds, policies, config, env_config, workers, backend, plot_seeds):
    """The arguments of :func:`evaluate` checked before any episode runs: ``(policies, seeds, planner config,
    effective env config)``; a bad one raises :class:`ConfigError` (or :class:`EnvError`) naming it."""
    policies = list(policies)
    for name in policies:
        if name not in POLICIES:
            raise ConfigError(f"unknown policy {name!r}; allowed: {', '.join(POLICIES)}")
    if len(set(policies)) != len(policies):
        raise ConfigError(f"policies {policies} repeat a name")
    if backend not in BACKENDS:
        raise ConfigError(f"backend={backend!r}; allowed: {', '.join(BACKENDS)}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"workers={workers!r} must be an integer >= 1")
    seeds = parse_seeds(seeds)
    unknown = sorted(set(plot_seeds or []) - set(seeds))
    if unknown:
        raise ConfigError(f"plot_seeds {unknown} are not among the evaluated seeds {seed_text(seeds)}")
    cfg = as_config(config)
    from ..agent.environment import make_env  # checks the env id and config before any worker starts

    probe = make_env(env_id, env_config)
    effective_env_config = jsonable(dict(probe.unwrapped.config))
    probe.close()
    return policies, seeds, cfg, effective_env_config


def _rows(records: list[EpisodeRecord], meta: dict[str, Any]) -> list[dict[str, Any]]:
    """The CSV rows: the ids (:data:`~cilqr_agent.evaluation.report.ID_COLUMNS`), then each record's row."""
    return [{"env_id": meta["env_id"], "policy": r.policy, "seed": r.seed,
             "package_version": meta["package_version"], "config_sha": meta["planner_config_sha"], **r.row}
            for r in records]


def _summary(meta: dict[str, Any], records: list[EpisodeRecord], wall: float, workers: int,
             backend: str) -> dict[str, Any]:
    """``summary.json``: the run's ``meta``, each policy's aggregates and the run's timing."""
    return {"meta": meta, "policies": {name: summarise_policy([r for r in records if r.policy == name])
                                       for name in meta["policies"]},
            "timing": {"wall_time_s": wall, "workers": workers, "backend": backend, "episodes": len(records),
                       "episodes_per_minute": 60.0 * len(records) / wall if wall > 0 else None,
                       "sim_seconds_per_wall_second": _sim_per_wall(records, wall)}}


def _run_episodes(tasks: list[EpisodeTask], policies: list[str], seeds: list[int], workers: int, backend: str,
                  progress: bool, desc: str, ray_address: str | None = None) -> tuple[list[EpisodeRecord], float]:
    """Run every task; their records in the order of ``policies`` then ``seeds``, and the wall time [s]."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(total=len(tasks), desc=desc, unit="episode", disable=not progress, file=sys.stderr)
    try:
        if backend == "ray":
            records = _run_ray(tasks, workers, bar, ray_address)
        elif workers == 1:
            records = []
            for task in tasks:
                records.append(run_task(task))
                bar.update()
        else:
            records = _run_pool(tasks, workers, bar)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    order = {(name, seed): i for i, (name, seed) in enumerate((n, s) for n in policies for s in seeds)}
    records.sort(key=lambda r: order[(r.policy, r.seed)])
    return records, wall


def _run_pool(tasks, workers, bar) -> list[EpisodeRecord]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # One thread per worker process: the episodes are the parallelism. The workers inherit the environment
    # when they start (before they import numpy); the caller's own is restored afterwards.
    saved = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    records = []
    try:
        # "spawn": a fresh interpreter per worker, safe beside tqdm's thread and numba's state.
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(run_task, task) for task in tasks]
            for future in as_completed(futures):
                records.append(future.result())
                bar.update()
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return records


def _run_ray(tasks, workers, bar, address: str | None) -> list[EpisodeRecord]:
    try:
        import ray
    except ImportError:
        raise ConfigError("backend='ray' needs Ray: pip install 'cilqr-agent[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        runtime_env = {"env_vars": {"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}}
        if address is not None:
            ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env)
    try:
        remote = ray.remote(num_cpus=1)(run_task)
        pending = [remote.remote(task) for task in tasks]
        records = []
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            records.extend(ray.get(done))
            bar.update(len(done))
        return records
    finally:
        if started_here:
            ray.shutdown()


# --------------------------------------------------------------------------------------------------
# What the summary records besides the episodes


def _sim_per_wall(records: list[EpisodeRecord], wall: float) -> float | None:
    simulated = sum(r.row["duration_s"] for r in records)
    return simulated / wall if wall > 0 else None


def config_digest(cfg: PlannerConfig) -> str:
    """A short hash of the full planner config (names a config in rows, plots and tables)."""
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:12]


def _software_and_machine() -> dict[str, dict[str, Any]]:
    """``summary.json``'s ``software`` (Python, :data:`SOFTWARE`) and ``machine`` entries, from
    :func:`~cilqr_agent.evaluation.machine.machine_facts`."""
    facts = machine_facts(SOFTWARE)
    return {"software": {"python": facts["python"], **{name: facts[name] for name in SOFTWARE}},
            "machine": {"node": facts["node"], "processor": facts["processor"] or facts["machine"],
                        "cpus": facts["cpu_count"], "system": facts["platform"]}}
