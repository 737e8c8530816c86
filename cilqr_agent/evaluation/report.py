"""The report of an evaluation: per-policy statistics, the comparison table and the files written.

* statistics (:func:`summarise_policy`): rates with Wilson 95 % intervals, means with spread
  (mean, standard deviation, median, range);
* the comparison as a Markdown table (:func:`format_table`);
* the files of an output folder (:func:`write_outputs`): ``episodes.csv`` (a row per episode, columns
  :data:`ID_COLUMNS` first), ``summary.json``, ``table.md``, ``plots/`` and ``failures/``;
* :func:`jsonable`, the one conversion to plain JSON types (numpy values to python, non-finite floats to
  None) behind the evaluation's, the soak test's, the benchmark's and the paper's JSON (failure snapshots
  are plain JSON already and are written as they are), and :func:`format_number`.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from . import metrics

if TYPE_CHECKING:
    from .runner import EpisodeRecord, Evaluation

ID_COLUMNS = ("env_id", "policy", "seed", "package_version", "config_sha")
TIMING_COLUMNS = ("planning_ms_p50", "planning_ms_p95", "planning_ms_max", "solve_ms_p50", "solve_ms_p95",
                  "wall_time_s")


# --------------------------------------------------------------------------------------------------
# Statistics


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
        "nuplan_comfortable": rate("nuplan_comfortable"),  # an episode too short to filter does not pass
        **{key: spread(key) for key in SPREAD_METRICS},
        # pooled over every step of every episode, not a mean of episode shares
        "headway_below_1s_share_of_steps": _pooled_share(rows, "share_headway_below_1s"),
        "emergency_steps": sum(row.get("emergencies") or 0 for row in rows),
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


SPREAD_METRICS = (
    "mean_speed_mps", "distance_m", "survived_time_s", "lane_changes", "lane_changes_per_km",
    "share_comfort_all", "a_lon_max_abs_mps2", "a_lon_rms_mps2", "a_lat_max_abs_mps2", "a_lat_rms_mps2",
    "jerk_lon_max_abs_mps3", "jerk_lon_rms_mps3", "yaw_rate_max_abs_radps",
    *(f"nuplan_{name}_max_{unit}" for name, unit in metrics.NUPLAN_UNITS.items()),
    *(f"nuplan_{name}_p95_{unit}" for name, unit in metrics.NUPLAN_UNITS.items()),
    "min_ttc_s", "min_gap_m", "min_headway_s", "share_headway_below_1s",
)  # the metrics whose mean / std / median / min / max over episodes the summary gives


def _pooled_share(rows, key: str) -> float | None:
    """A per-episode share of steps, pooled over every step of every episode."""
    steps = sum(row["steps"] for row in rows if row.get(key) is not None)
    hits = sum(row[key] * row["steps"] for row in rows if row.get(key) is not None)
    return hits / steps if steps else None


def _add_counts(dicts) -> dict[str, int]:
    total: dict[str, int] = {}
    for d in dicts:
        for key, value in d.items():
            total[key] = total.get(key, 0) + int(value)
    return dict(sorted(total.items()))



# --------------------------------------------------------------------------------------------------
# The table


def format_table(summary: dict[str, Any]) -> str:
    """The comparison as a Markdown table: one row per policy."""
    meta = summary["meta"]
    header = ("| policy | episodes | collisions (rate, 95% CI) | at fault | off-road | mean speed [m/s] | "
              "distance [m] | nuPlan comfortable | max a_lat [m/s^2] (median) | max jerk [m/s^3] (median) | "
              "headway < 1 s (steps) | min TTC [s] (median) | lane changes / km | emergency steps | "
              "planning step p50 / p95 [ms] |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for name, s in summary["policies"].items():
        c, f, o = s["collision"], s["at_fault_collision"], s["off_road"]
        timing = s["timing"]["planning_ms"]
        planning = "-" if timing["p50"] is None else f"{timing['p50']:.2f} / {timing['p95']:.2f}"
        emergencies = s["emergency_steps"] if s.get("planner") else "-"
        lines.append(
            f"| {name} | {s['episodes']} | {c['count']} ({100 * c['rate']:.0f}%, {100 * c['ci95'][0]:.0f}-"
            f"{100 * c['ci95'][1]:.0f}%) | {f['count']} | {o['count']} | {_mean_std(s['mean_speed_mps'])} | "
            f"{_mean_std(s['distance_m'], 0)} | {_percent(s['nuplan_comfortable']['rate'])} | "
            f"{format_number(s['a_lat_max_abs_mps2']['median'])} | {format_number(s['jerk_lon_max_abs_mps3']['median'])} | "
            f"{_percent(s['headway_below_1s_share_of_steps'])} | {format_number(s['min_ttc_s']['median'])} | "
            f"{format_number(s['lane_changes_per_km']['mean'])} | {emergencies} | {planning} |")
    seeds = meta["seeds"]
    lines.append("")
    lines.append(f"{meta['env_id']}, seeds {seed_text(seeds)} ({len(seeds)} per policy), cilqr-agent "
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


def seed_text(seeds: list[int]) -> str:
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])
    return ",".join(map(str, seeds))



# --------------------------------------------------------------------------------------------------
# Outputs


def default_plot_seeds(records: list[EpisodeRecord], seeds: list[int]) -> list[int]:
    """The first seed, then up to two seeds where the CILQR agent collided or left the road."""
    failed = [r.seed for r in records if r.policy == "cilqr" and (r.row["collision"] or r.row["off_road"])]
    chosen = [seeds[0]]
    for seed in failed:
        if seed not in chosen and len(chosen) < 3:
            chosen.append(seed)
    return chosen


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
    caption = (f"{meta['env_id']} seeds {seed_text(meta['seeds'])}, cilqr-agent {meta['package_version']}, "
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
