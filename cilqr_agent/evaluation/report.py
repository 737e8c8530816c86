"""The report of an evaluation: per-policy statistics, the comparison table and the files written.

* statistics (:func:`summarise_policy`): rates with Wilson 95 % intervals, means with spread
  (mean, standard deviation, median, range), the failed episodes counted apart;
* the comparison as a Markdown table (:func:`format_table`);
* the evaluation read back from an output folder's run log (:func:`load_evaluation`), its files written
  (:func:`write_outputs`): ``episodes.csv`` (a row per episode, columns :data:`ID_COLUMNS` and
  :data:`STATUS_COLUMNS` first), ``summary.json``, ``table.md`` and ``plots/``; :func:`rebuild` does both,
  from the log alone (``cilqr-agent report DIR``);
* what in a folder is a result and what is a timing (:func:`results_of`: the timings and how the run was
  carried out left out, two runs of the same episodes give equal results);
* :func:`jsonable`, the one conversion to plain JSON types (numpy values to python, non-finite floats to
  None) behind the evaluation's, the soak test's, the benchmark's and the paper's JSON (failure snapshots
  are plain JSON already and are written as they are), and :func:`format_number`.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from . import metrics
from ..errors import RunLogError

if TYPE_CHECKING:
    from .records import EpisodeRecord

ID_COLUMNS = ("env_id", "policy", "seed", "package_version", "config_sha")
STATUS_COLUMNS = ("status", "error_type", "error_message", "error_traceback")  # "ok" or "failed", and why

# Timings, and how a run was carried out rather than what it measured. Everything else in an output folder
# is a result: the same episodes give it equal for any workers, backend, interruptions and resumes.
TIMING_COLUMNS = ("planning_ms_p50", "planning_ms_p95", "planning_ms_max", "solve_ms_p50", "solve_ms_p95",
                  "env_step_ms_p50", "env_step_ms_p95", "wall_time_s")  # of episodes.csv (and of the run log's rows)
TIMING_ENTRY_KEYS = ("step_times_s", "solve_times_s", "env_step_times_s", "session", "attempts",
                     "finished_at")  # of run.jsonl's episodes
TIMING_SUMMARY_KEYS = ("timing", "sessions")  # of summary.json, with TIMING_META_KEYS and each policy's "timing"
TIMING_META_KEYS = ("command", "machine")     # of summary.json's meta
TIMING_TABLE_LINE = "run: "  # starts table.md's line on wall time and workers (its last column, planning times, too)


@dataclass
class Evaluation:
    """An evaluation's outcome: the rows (policy order, then seed order; failed episodes too), the summary,
    the records (with their series), the plotted seeds and the output folder."""

    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    records: list[EpisodeRecord]
    out: Path | None = None
    plot_seeds: list[int] = field(default_factory=list)

    def table(self) -> str:
        return format_table(self.summary)

    @property
    def failed(self) -> int:
        """How many episodes failed (raised, or lost their worker on every attempt)."""
        return sum(not r.ok for r in self.records)


# --------------------------------------------------------------------------------------------------
# Statistics


def summarise_policy(records: list[EpisodeRecord]) -> dict[str, Any]:
    """Aggregates over one policy's episodes: rates with Wilson 95 % intervals, means with spread.

    The statistics are over the episodes that ran to their end (``episodes``); those that failed are
    counted apart (``failed``, ``failed_by_type``). Timings (pooled over all steps of all episodes) are under
    ``"timing"``; everything else depends only on the episodes' inputs.
    """
    rows = [r.row for r in records if r.ok]
    failed = [r.error["type"] for r in records if not r.ok]
    n = len(rows)

    def rate(key: str) -> dict[str, Any]:
        return _rate([bool(row.get(key)) for row in rows])  # (.get: a log written before the metric: False)

    def spread(key: str) -> dict[str, Any]:
        values = np.array([row[key] for row in rows if row[key] is not None], dtype=float)
        if not values.size:
            return {"n": 0, "mean": None, "std": None, "median": None, "min": None, "max": None}
        return {"n": int(values.size), "mean": float(values.mean()), "std": float(values.std(ddof=1)) if values.size > 1 else 0.0,
                "median": float(np.median(values)), "min": float(values.min()), "max": float(values.max())}

    summary = {
        "episodes": n,
        "failed": len(failed),
        "failed_by_type": _add_counts({kind: 1} for kind in failed),
        "collision": rate("collision"),
        "at_fault_collision": rate("at_fault_collision"),
        "off_road": rate("off_road"),
        "nuplan_comfortable": rate("nuplan_comfortable"),  # an episode too short to filter does not pass
        "stalled": rate("stalled"),
        # over the episodes whose env defines a success (n of them; 0: this env defines none)
        "success": _rate([bool(row["success"]) for row in rows if row.get("success") is not None]),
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
    step_times = [t for r in records if r.ok for t in r.step_times_s]
    solve_times = [t for r in records if r.ok for t in r.solve_times_s]
    env_times = [t for r in records if r.ok for t in r.env_step_times_s]
    summary["timing"] = {
        "planning_ms": {f"p{q}": metrics.percentile_ms(step_times, q) for q in (50, 95, 100)},
        "solve_ms": {f"p{q}": metrics.percentile_ms(solve_times, q) for q in (50, 95, 100)},
        "env_step_ms": {f"p{q}": metrics.percentile_ms(env_times, q) for q in (50, 95, 100)},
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


def _rate(flags: list[bool]) -> dict[str, Any]:
    """How many of ``flags`` hold, out of ``n``: the rate (None when there are none) and its Wilson 95 % interval."""
    k, n = sum(flags), len(flags)
    lo, hi = metrics.wilson_interval(k, n)
    return {"count": k, "n": n, "rate": k / n if n else None, "ci95": [lo, hi]}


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
    header = ("| policy | episodes | failed | collisions (rate, 95% CI) | at fault | off-road | mean speed [m/s] | "
              "distance [m] | nuPlan comfortable | max a_lat [m/s^2] (median) | max jerk [m/s^3] (median) | "
              "headway < 1 s (steps) | min TTC [s] (median) | lane changes / km | success | stalled | "
              "emergency steps | planning step p50 / p95 [ms] |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for name, s in summary["policies"].items():
        c, f, o = s["collision"], s["at_fault_collision"], s["off_road"]
        timing = s["timing"]["planning_ms"]
        planning = "-" if timing["p50"] is None else f"{timing['p50']:.2f} / {timing['p95']:.2f}"
        emergencies = s["emergency_steps"] if s.get("planner") else "-"
        collisions = "-" if c["rate"] is None else (f"{c['count']} ({100 * c['rate']:.0f}%, {100 * c['ci95'][0]:.0f}-"
                                                      f"{100 * c['ci95'][1]:.0f}%)")
        lines.append(
            f"| {name} | {s['episodes']} | {s['failed']} | {collisions} | {f['count']} | {o['count']} | "
            f"{_mean_std(s['mean_speed_mps'])} | "
            f"{_mean_std(s['distance_m'], 0)} | {_percent(s['nuplan_comfortable']['rate'])} | "
            f"{format_number(s['a_lat_max_abs_mps2']['median'])} | {format_number(s['jerk_lon_max_abs_mps3']['median'])} | "
            f"{_percent(s['headway_below_1s_share_of_steps'])} | {format_number(s['min_ttc_s']['median'])} | "
            f"{format_number(s['lane_changes_per_km']['mean'])} | {_percent(s['success']['rate'])} | "
            f"{s['stalled']['count']} | {emergencies} | {planning} |")
    seeds, timing = meta["seeds"], summary["timing"]
    lines.append("")
    lines.append(f"{meta['env_id']}, seeds {seed_text(seeds)} ({len(seeds)} per policy), cilqr-agent "
                 f"{meta['package_version']}, planner config {meta['planner_config_sha']}.")
    episodes = summary["episodes"]
    if episodes["missing"]:
        lines.append(f"incomplete: {episodes['finished']} of {episodes['planned']} episodes finished.")
    env_steps = [f"{name} {s['timing']['env_step_ms']['p50']:.2f} / {s['timing']['env_step_ms']['p95']:.2f}"
                 for name, s in summary["policies"].items()
                 if s["timing"].get("env_step_ms", {}).get("p50") is not None]
    lines.append(f"{TIMING_TABLE_LINE}{timing['episodes']} episodes in {timing['wall_time_s']:.0f} s with "
                 f"{timing['workers']} worker(s) ({timing['backend']})"
                 + (f"; env.step (the simulator) p50 / p95 [ms]: {', '.join(env_steps)}." if env_steps else "."))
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
    failed = [r.seed for r in records if r.ok and r.policy == "cilqr" and (r.row["collision"] or r.row["off_road"])]
    chosen = [seeds[0]]
    for seed in failed:
        if seed not in chosen and len(chosen) < 3:
            chosen.append(seed)
    return chosen


def load_evaluation(folder: str | Path) -> Evaluation:
    """The evaluation in ``folder``'s run log: the episodes of its latest session's policies and seeds (in
    that order) that have finished, with the rows, the summary and the plotted seeds built from them.

    Raises:
        RunLogError: ``folder`` has no readable run log (the message says what was expected).
    """
    from .records import from_entry
    from .runlog import read_log

    folder = Path(folder)
    log = read_log(folder)
    if not log.sessions:
        raise RunLogError(f"{folder / 'run.jsonl'} has a header but no session (the run was killed as it "
                          "started); start it again")
    first, last = log.sessions[0], log.sessions[-1]
    policies, seeds = list(last["policies"]), list(last["seeds"])
    planned = [(name, seed) for name in policies for seed in seeds]
    entries = [log.episodes[key] for key in planned if key in log.episodes]
    records = [from_entry(entry, folder) for entry in entries]
    meta = {**log.header["meta"], "policies": policies, "seeds": seeds, "command": first.get("command")}
    sessions = _sessions(log)
    wall = sum(session["wall_time_s"] for session in sessions)
    simulated = sum(r.row["duration_s"] for r in records if r.ok)
    summary = {
        "meta": meta,
        "episodes": {"planned": len(planned), "finished": len(records), "failed": sum(not r.ok for r in records),
                     "missing": [list(key) for key in planned if key not in log.episodes]},
        "policies": {name: summarise_policy([r for r in records if r.policy == name]) for name in policies},
        "timing": {"wall_time_s": wall, "workers": last["workers"], "backend": last["backend"],
                   "episodes": len(records), "episodes_per_minute": 60.0 * len(records) / wall if wall > 0 else None,
                   "sim_seconds_per_wall_second": simulated / wall if wall > 0 else None},
        "sessions": sessions,
    }
    chosen = last.get("plot_seeds")
    return Evaluation(rows=[_csv_row(meta, entry) for entry in entries], summary=summary, records=records,
                      out=folder, plot_seeds=list(chosen) if chosen is not None else default_plot_seeds(records, seeds))


def rebuild(folder: str | Path) -> Evaluation:
    """Write ``folder``'s CSV, summary, table and plots again from its run log alone."""
    evaluation = load_evaluation(folder)
    write_outputs(evaluation, Path(folder), evaluation.plot_seeds)
    return evaluation


def _csv_row(meta: dict[str, Any], entry: dict[str, Any]) -> dict[str, Any]:
    error = entry.get("error") or {}
    return {"env_id": meta["env_id"], "policy": entry["policy"], "seed": entry["seed"],
            "package_version": meta["package_version"], "config_sha": meta["planner_config_sha"],
            "status": entry["status"], "error_type": error.get("type"), "error_message": error.get("message"),
            "error_traceback": error.get("traceback"), **entry.get("row", {})}


def _sessions(log) -> list[dict[str, Any]]:
    """Each session of the run: what ran it, how many episodes it finished, and its wall time (from its start
    to its last finished episode, so a session that was killed counts up to what it kept)."""
    sessions = []
    for k, session in enumerate(log.sessions):
        ends = [entry["finished_at"] for entry in log.episodes.values() if entry.get("session") == k]
        sessions.append({**{key: session.get(key) for key in ("command", "workers", "backend", "node", "started_at")},
                         "episodes": len(ends), "wall_time_s": max(ends) - session["started_at"] if ends else 0.0})
    return sessions


def results_of(folder: str | Path) -> dict[str, Any]:
    """Everything in an evaluation's output folder except its timings (:data:`TIMING_COLUMNS` and the other
    ``TIMING_*`` names): the CSV's rows, the summary, the table's lines and the run log's identity and
    episodes without them, and a SHA-256 of every other file (plots, traces, failure snapshots, tracebacks)
    by its path. Two runs of the same episodes give equal results, however they were run or interrupted."""
    from .runlog import read_log

    folder = Path(folder)
    with open(folder / "episodes.csv", newline="") as fh:
        rows = [_without(row, TIMING_COLUMNS) for row in csv.DictReader(fh)]
    summary = _without(json.loads((folder / "summary.json").read_text()), TIMING_SUMMARY_KEYS)
    summary["meta"] = _without(summary["meta"], TIMING_META_KEYS)
    summary["policies"] = {name: _without(s, ("timing",)) for name, s in summary["policies"].items()}
    table = [line.rsplit("|", 2)[0] if line.startswith("|") else line  # the last column: planning times
             for line in (folder / "table.md").read_text().splitlines() if not line.startswith(TIMING_TABLE_LINE)]
    log = read_log(folder)
    episodes = {f"{policy}-seed{seed}": {**_without(entry, TIMING_ENTRY_KEYS), "row": _without(entry.get("row", {}), TIMING_COLUMNS)}
                for (policy, seed), entry in sorted(log.episodes.items())}
    files = {str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
             for path in sorted(folder.rglob("*"))
             if path.is_file() and path.relative_to(folder).parts[0] in ("plots", "traces", "failures", "errors")}
    return {"episodes.csv": rows, "summary.json": summary, "table.md": table,
            "run.jsonl": {"identity": log.header["identity"], "episodes": episodes}, "files": files}


def _without(mapping: dict[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    return {k: v for k, v in mapping.items() if k not in keys}


def write_outputs(evaluation: Evaluation, out: Path, plot_seeds: Sequence[int]) -> None:
    """``episodes.csv``, ``summary.json``, ``table.md`` and ``plots/*.png`` into ``out`` (the episodes' own files,
    ``traces/``, ``failures/`` and ``errors/``, are there since each finished)."""
    from . import plots

    out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "plots", ignore_errors=True)  # plots of an earlier report must not mix in
    write_csv(evaluation.rows, out / "episodes.csv")
    (out / "summary.json").write_text(json.dumps(jsonable(evaluation.summary), indent=1, allow_nan=False))
    (out / "table.md").write_text(evaluation.table() + "\n")
    meta = evaluation.summary["meta"]
    caption = (f"{meta['env_id']} seeds {seed_text(meta['seeds'])}, cilqr-agent {meta['package_version']}, "
               f"config {meta['planner_config_sha']}")
    finished = [r for r in evaluation.records if r.ok]
    plots.plot_distributions(finished, meta["policies"], out / "plots" / "distributions.png", caption)
    for seed in plot_seeds:
        chosen = [r for r in finished if r.seed == seed]
        if chosen:
            plots.plot_time_series(chosen, out / "plots" / f"timeseries-seed{seed}.png", f"{caption}, seed {seed}")
            plots.plot_trajectories(chosen, meta["env_id"], meta["env_config_given"], seed,
                                    out / "plots" / f"trajectories-seed{seed}.png", f"{caption}, seed {seed}")


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """Rows as CSV: ids first, then the metrics in their order; dicts as JSON, None as an empty cell,
    floats with full precision (``repr``), so reading a file back gives the same numbers."""
    columns = list(ID_COLUMNS)
    for row in rows:  # every row's keys, in the order they first come (a failed episode's row has no metrics)
        columns += [k for k in row if k not in columns]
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
