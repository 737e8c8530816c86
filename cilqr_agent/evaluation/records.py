"""An episode's record: what a worker sends back, how an output folder keeps it, and reading it back.

A finished episode is kept as files first, then as its run-log entry (:mod:`cilqr_agent.evaluation.runlog`):

* ``traces/<policy>-seed<S>.json.gz``: its series for the plots (speed, accelerations, jerk, positions,
  modes, the other vehicles every half second), gzip-compressed JSON written byte for byte the same by
  every run of the episode;
* ``failures/<policy>-seed<S>/``: its captured planning snapshots (:mod:`cilqr_agent.evaluation.failures`);
* ``errors/<policy>-seed<S>.txt``: for a failed episode, the traceback;
* the entry (:func:`keep`): the policy, seed, status (``"ok"`` or ``"failed"``), the CSV row's metrics, the
  error's type and message, the files above, the step and solve times, the attempts and when it finished.

A file written before its entry is a leftover only while the entry is missing: a resumed run runs that
episode again and overwrites it.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RunLogError
from .failures import write_events
from .report import jsonable

OK, FAILED = "ok", "failed"
WORKER_DIED = "WorkerDied"  # the error type of an episode whose worker process died on every attempt
TRACE_ARRAYS = ("t", "speed", "a_lon", "a_lat", "jerk_lon")  # the series that are plain 1-d float arrays


@dataclass
class EpisodeRecord:
    """One episode's outcome: the CSV row's metrics, series for plots, step times and captured failures;
    for a failed episode ``error`` (``type``, ``message``, ``traceback``) and nothing else."""

    policy: str
    seed: int
    row: dict[str, Any]
    series: dict[str, Any]
    step_times_s: list[float]
    solve_times_s: list[float]
    failures: list[dict] = field(default_factory=list)
    env_step_times_s: list[float] = field(default_factory=list)  # (empty in a run log written before they were kept)
    error: dict[str, str] | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def failed_record(policy: str, seed: int, error_type: str, message: str, traceback: str) -> EpisodeRecord:
    return EpisodeRecord(policy, seed, row={}, series={}, step_times_s=[], solve_times_s=[],
                         error={"type": error_type, "message": message, "traceback": traceback})


def episode_name(policy: str, seed: int) -> str:
    return f"{policy}-seed{seed}"


def keep(record: EpisodeRecord, folder: Path, session: int, attempts: int | None) -> dict[str, Any]:
    """Write ``record``'s files into ``folder`` and return its run-log entry (the caller appends it)."""
    name = episode_name(record.policy, record.seed)
    entry: dict[str, Any] = {"policy": record.policy, "seed": record.seed, "status": OK if record.ok else FAILED}
    if record.ok:
        entry["row"] = jsonable(record.row)
        entry["trace"] = f"traces/{name}.json.gz"
        write_trace(record.series, folder / entry["trace"])
        if record.failures:
            entry["failure_snapshots"] = f"failures/{name}"
            shutil.rmtree(folder / entry["failure_snapshots"], ignore_errors=True)  # an attempt killed mid-write
            write_events(record.failures, folder / entry["failure_snapshots"])
    else:
        entry["error"] = {"type": record.error["type"], "message": record.error["message"],
                          "traceback": f"errors/{name}.txt"}
        _write_durably(folder / entry["error"]["traceback"], record.error["traceback"].encode())
    entry.update(step_times_s=jsonable(record.step_times_s), solve_times_s=jsonable(record.solve_times_s),
                 env_step_times_s=jsonable(record.env_step_times_s), session=session, attempts=attempts,
                 finished_at=time.time())
    return entry


def from_entry(entry: dict[str, Any], folder: Path) -> EpisodeRecord:
    """The record of a run-log entry (its series read from its trace file; captured failures stay on disk)."""
    if entry["status"] != OK:
        error = entry["error"]
        path = folder / error["traceback"]
        return failed_record(entry["policy"], entry["seed"], error["type"], error["message"],
                             path.read_text() if path.exists() else "")
    try:
        series = read_trace(folder / entry["trace"])
    except (OSError, EOFError, ValueError) as exc:
        raise RunLogError(f"{folder / entry['trace']}, the trace of {entry['policy']} seed {entry['seed']} in the run "
                          f"log, cannot be read ({exc}); delete that episode's line from {folder / 'run.jsonl'} and "
                          "resume to run it again") from None
    return EpisodeRecord(entry["policy"], entry["seed"], row=dict(entry["row"]), series=series,
                         step_times_s=list(entry["step_times_s"]), solve_times_s=list(entry["solve_times_s"]),
                         env_step_times_s=list(entry.get("env_step_times_s", [])))


def write_trace(series: dict[str, Any], path: Path) -> None:
    """``series`` as gzip-compressed JSON; the same series give the same bytes (no time stamp in the header)."""
    text = json.dumps(jsonable(series), allow_nan=False, separators=(",", ":"))
    _write_durably(path, gzip.compress(text.encode(), mtime=0))


def _write_durably(path: Path, data: bytes) -> None:
    # fsynced before the episode's log line, which points at it, is written: the line never outlives the file
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def read_trace(path: Path) -> dict[str, Any]:
    """The series of :func:`write_trace` as the arrays the plots take (None back to NaN)."""
    with gzip.open(path, "rb") as fh:
        data = json.loads(fh.read())
    series = {key: np.asarray(data[key], dtype=float) for key in TRACE_ARRAYS}
    series["xy"] = np.asarray(data["xy"], dtype=float).reshape(-1, 2)
    series["modes"] = list(data["modes"])
    series["sampled"] = list(data["sampled"])
    series["others"] = [np.asarray(others, dtype=float).reshape(-1, 3) for others in data["others"]]
    return series
