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
numbers except the timings (:data:`TIMING_COLUMNS`) are the same for any worker count or backend.

Outputs in ``out`` (see :func:`write_outputs`): ``episodes.csv`` (a row per episode), ``summary.json``
(run metadata, per-policy aggregates, timings), ``table.md`` (the printed comparison), ``plots/`` and
``failures/`` (planning snapshots before every collision and fallback, for ``cilqr-agent replay``).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import platform
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import metrics
from ..config import PlannerConfig, as_config
from .drivers import POLICIES
from ..planning.modes import Mode
from ..errors import ConfigError

BACKENDS = ("process", "ray")
ID_COLUMNS = ("env_id", "policy", "seed", "package_version", "config_sha")
TIMING_COLUMNS = ("planning_ms_p50", "planning_ms_p95", "planning_ms_max", "solve_ms_p50", "solve_ms_p95",
                  "wall_time_s")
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
        raise ConfigError(f"plot_seeds {unknown} are not among the evaluated seeds {_seed_text(seeds)}")
    cfg = as_config(config)
    from ..agent.environment import make_env  # checks the env id and config before any worker starts

    probe = make_env(env_id, env_config)
    effective_env_config = jsonable(dict(probe.unwrapped.config))
    probe.close()

    tasks = [EpisodeTask(env_id, seed, name, cfg.to_dict(), env_config, tuple(map(float, constant_controls)),
                         max_duration, capture_steps_before) for seed in seeds for name in policies]
    t0 = time.perf_counter()
    records = _run_tasks(tasks, workers, backend, progress, desc=env_id, ray_address=ray_address)
    wall = time.perf_counter() - t0
    order = {(name, seed): i for i, (name, seed) in enumerate((n, s) for n in policies for s in seeds)}
    records.sort(key=lambda r: order[(r.policy, r.seed)])

    version = _package_version()
    config_sha = config_digest(cfg)
    rows = [{"env_id": env_id, "policy": r.policy, "seed": r.seed, "package_version": version,
             "config_sha": config_sha, **r.row} for r in records]
    meta = {
        "package_version": version, "env_id": env_id, "seeds": seeds, "policies": policies,
        "planner_config": cfg.to_dict(), "planner_config_sha": config_sha, "env_config_given": env_config,
        "env_config": effective_env_config, "constant_controls": list(map(float, constant_controls)),
        "max_duration_s": max_duration, "capture_steps_before": capture_steps_before,
        "command": list(argv) if argv is not None else None, "software": _software(), "machine": _machine(),
    }
    summary = {"meta": meta, "policies": {name: summarise_policy([r for r in records if r.policy == name])
                                          for name in policies},
               "timing": {"wall_time_s": wall, "workers": workers, "backend": backend, "episodes": len(records),
                          "episodes_per_minute": 60.0 * len(records) / wall if wall > 0 else None,
                          "sim_seconds_per_wall_second": _sim_per_wall(records, wall)}}
    evaluation = Evaluation(rows=rows, summary=summary, records=records, out=Path(out) if out else None)
    if out is not None:
        chosen = list(plot_seeds) if plot_seeds is not None else default_plot_seeds(records, seeds)
        write_outputs(evaluation, Path(out), chosen)
    return evaluation


def _run_tasks(tasks: list[EpisodeTask], workers: int, backend: str, progress: bool, desc: str,
               ray_address: str | None = None) -> list[EpisodeRecord]:
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc=desc, unit="episode", disable=not progress, file=sys.stderr)
    try:
        if backend == "ray":
            return _run_ray(tasks, workers, bar, ray_address)
        if workers == 1:
            records = []
            for task in tasks:
                records.append(run_task(task))
                bar.update()
            return records
        return _run_pool(tasks, workers, bar)
    finally:
        bar.close()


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
# Summaries


def summarise_policy(records: list[EpisodeRecord]) -> dict[str, Any]:
    """Aggregates over one policy's episodes: rates with Wilson 95 % intervals, means with spread.

    Timings (pooled over all steps of all episodes) are under ``"timing"``; everything else depends only
    on the episodes' inputs.
    """
    rows = [r.row for r in records]
    n = len(rows)

    def rate(key: str) -> dict[str, Any]:
        k = sum(bool(row[key]) for row in rows)
        lo, hi = metrics.wilson_interval(k, n)
        return {"count": k, "rate": k / n if n else None, "ci95": [lo, hi]}

    def spread(key: str) -> dict[str, Any]:
        values = np.array([row[key] for row in rows if row[key] is not None], dtype=float)
        if not values.size:
            return {"n": 0, "mean": None, "std": None, "median": None, "min": None, "max": None}
        return {"n": int(values.size), "mean": float(values.mean()), "std": float(values.std(ddof=1)) if values.size > 1 else 0.0,
                "median": float(np.median(values)), "min": float(values.min()), "max": float(values.max())}

    summary = {
        "episodes": n,
        "collision": rate("collision"),
        "at_fault_collision": rate("at_fault_collision"),
        "off_road": rate("off_road"),
        **{key: spread(key) for key in ("mean_speed_mps", "distance_m", "survived_time_s", "lane_changes",
                                        "share_comfort_all", "a_lon_max_abs_mps2", "a_lon_rms_mps2",
                                        "a_lat_max_abs_mps2", "a_lat_rms_mps2", "jerk_lon_max_abs_mps3",
                                        "jerk_lon_rms_mps3", "yaw_rate_max_abs_radps", "min_ttc_s", "min_gap_m")},
    }
    plans = [row for row in rows if row["fallbacks"] is not None]
    if plans:
        steps = sum(row["steps"] for row in plans)
        fallbacks = sum(row["fallbacks"] for row in plans)
        summary["planner"] = {
            "steps": steps, "fallback_steps": fallbacks, "fallback_share": fallbacks / steps if steps else None,
            "iterations_mean": spread("iterations_mean")["mean"],
            "modes": _add_counts(row["modes"] for row in plans),
            "statuses": _add_counts(row["statuses"] for row in plans),
            "caught_errors": sum(row["caught_errors"] for row in plans),
            "failure_events": sum(row["failure_events"] or 0 for row in plans),
        }
    step_times = [t for r in records for t in r.step_times_s]
    solve_times = [t for r in records for t in r.solve_times_s]
    summary["timing"] = {
        "planning_ms": {f"p{q}": metrics.percentile_ms(step_times, q) for q in (50, 95, 100)},
        "solve_ms": {f"p{q}": metrics.percentile_ms(solve_times, q) for q in (50, 95, 100)},
        "episode_wall_time_s": spread("wall_time_s"),
    }
    return summary


def _add_counts(dicts) -> dict[str, int]:
    total: dict[str, int] = {}
    for d in dicts:
        for key, value in d.items():
            total[key] = total.get(key, 0) + int(value)
    return dict(sorted(total.items()))


def default_plot_seeds(records: list[EpisodeRecord], seeds: list[int]) -> list[int]:
    """The first seed, then up to two seeds where the CILQR agent collided or left the road."""
    failed = [r.seed for r in records if r.policy == "cilqr" and (r.row["collision"] or r.row["off_road"])]
    chosen = [seeds[0]]
    for seed in failed:
        if seed not in chosen and len(chosen) < 3:
            chosen.append(seed)
    return chosen


def format_table(summary: dict[str, Any]) -> str:
    """The comparison as a Markdown table: one row per policy."""
    meta = summary["meta"]
    header = ("| policy | episodes | collisions (rate, 95% CI) | at fault | off-road | mean speed [m/s] | "
              "distance [m] | steps inside comfort limits | max a_lat [m/s^2] (median) | "
              "max jerk [m/s^3] (median) | min TTC [s] (median) | planning step p50 / p95 [ms] |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for name, s in summary["policies"].items():
        c, f, o = s["collision"], s["at_fault_collision"], s["off_road"]
        timing = s["timing"]["planning_ms"]
        planning = "-" if timing["p50"] is None else f"{timing['p50']:.2f} / {timing['p95']:.2f}"
        lines.append(
            f"| {name} | {s['episodes']} | {c['count']} ({100 * c['rate']:.0f}%, {100 * c['ci95'][0]:.0f}-"
            f"{100 * c['ci95'][1]:.0f}%) | {f['count']} | {o['count']} | {_mean_std(s['mean_speed_mps'])} | "
            f"{_mean_std(s['distance_m'], 0)} | {_percent(s['share_comfort_all']['mean'])} | "
            f"{format_number(s['a_lat_max_abs_mps2']['median'])} | {format_number(s['jerk_lon_max_abs_mps3']['median'])} | "
            f"{format_number(s['min_ttc_s']['median'])} | {planning} |")
    seeds = meta["seeds"]
    lines.append("")
    lines.append(f"{meta['env_id']}, seeds {_seed_text(seeds)} ({len(seeds)} per policy), cilqr-agent "
                 f"{meta['package_version']}, planner config {meta['planner_config_sha']}; "
                 f"{summary['timing']['episodes']} episodes in {summary['timing']['wall_time_s']:.0f} s with "
                 f"{summary['timing']['workers']} worker(s) ({summary['timing']['backend']}).")
    return "\n".join(lines)


def _mean_std(spread: dict, digits: int = 2) -> str:
    if spread["mean"] is None:
        return "-"
    return f"{spread['mean']:.{digits}f} ± {spread['std']:.{digits}f}"


def format_number(value, digits: int = 2) -> str:
    """``value`` with ``digits`` decimals, ``"-"`` when it is undefined (None)."""
    return "-" if value is None else f"{value:.{digits}f}"


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def _seed_text(seeds: list[int]) -> str:
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])
    return ",".join(map(str, seeds))


def _sim_per_wall(records: list[EpisodeRecord], wall: float) -> float | None:
    simulated = sum(r.row["duration_s"] for r in records)
    return simulated / wall if wall > 0 else None


# --------------------------------------------------------------------------------------------------
# Outputs


def write_outputs(evaluation: Evaluation, out: Path, plot_seeds: Sequence[int]) -> None:
    """``episodes.csv``, ``summary.json``, ``table.md``, ``plots/*.png`` and ``failures/`` into ``out``."""
    from .failures import write_events
    from . import plots

    out.mkdir(parents=True, exist_ok=True)
    for stale in ("failures", "plots"):  # a folder reused for another run must not mix in the old files
        shutil.rmtree(out / stale, ignore_errors=True)
    write_csv(evaluation.rows, out / "episodes.csv")
    (out / "summary.json").write_text(json.dumps(jsonable(evaluation.summary), indent=1, allow_nan=False))
    (out / "table.md").write_text(evaluation.table() + "\n")
    for record in evaluation.records:
        if record.failures:
            write_events(record.failures, out / "failures" / f"{record.policy}-seed{record.seed}")
    meta = evaluation.summary["meta"]
    caption = (f"{meta['env_id']} seeds {_seed_text(meta['seeds'])}, cilqr-agent {meta['package_version']}, "
               f"config {meta['planner_config_sha']}")
    plots.plot_distributions(evaluation.records, meta["policies"], out / "plots" / "distributions.png", caption)
    for seed in plot_seeds:
        chosen = [r for r in evaluation.records if r.seed == seed]
        if chosen:
            plots.plot_time_series(chosen, out / "plots" / f"timeseries-seed{seed}.png", f"{caption}, seed {seed}")
            plots.plot_trajectories(chosen, meta["env_id"], meta["env_config_given"], seed,
                                    out / "plots" / f"trajectories-seed{seed}.png", f"{caption}, seed {seed}")


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """Rows as CSV: ids first, then the metrics in their order; dicts as JSON, None as an empty cell,
    floats with full precision (``repr``), so reading a file back gives the same numbers."""
    columns = list(ID_COLUMNS) + [k for k in rows[0] if k not in ID_COLUMNS] if rows else list(ID_COLUMNS)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _cell(row.get(k)) for k in columns})


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def config_digest(cfg: PlannerConfig) -> str:
    """A short hash of the full planner config (names a config in rows, plots and tables)."""
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:12]


def jsonable(value: Any) -> Any:
    """Plain JSON types (tuples to lists, numpy scalars to python, non-finite floats to None)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    return repr(value)


def _package_version() -> str:
    from .._version import __version__

    return __version__


def _software() -> dict[str, str]:
    from importlib.metadata import version

    return {"python": platform.python_version(),
            **{name: version(name) for name in ("numpy", "numba", "gymnasium", "highway-env")}}


def _machine() -> dict[str, Any]:
    return {"node": platform.node(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "system": platform.platform()}
