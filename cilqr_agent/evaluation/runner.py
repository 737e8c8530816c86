"""Evaluation over seeds: several policies on the same seeds in one run, in parallel, losing nothing.

    >>> import cilqr_agent as ca
    >>> ev = ca.evaluate("highway-fast-v0", seeds=[0, 1], policies=["cilqr", "idm"],
    ...                  env_config={"vehicles_count": 5, "duration": 3}, progress=False)
    >>> sorted(ev.summary["policies"])
    ['cilqr', 'idm']

Every (policy, seed) episode is a task; tasks run in this process (``workers=1``), in a local pool of
worker processes (:mod:`cilqr_agent.evaluation.pool`) or on Ray (``backend="ray"``, the optional extra
``cilqr-agent[ray]``). An episode depends only on its env id, env config, seed, policy and planner config
(the planner has no wall-clock budget by default), so every result but the timings
(:func:`~cilqr_agent.evaluation.report.results_of`) is the same for any worker count, backend or
interruption.

Nothing finished is lost:

* each episode, as it finishes, is kept in ``out`` (:mod:`cilqr_agent.evaluation.records`) and appended to
  the run log (:mod:`cilqr_agent.evaluation.runlog`, fsynced); the CSV, summary, table and plots are built
  from the log at the end (:func:`~cilqr_agent.evaluation.report.rebuild`, also ``cilqr-agent report DIR``);
* ``resume=True`` runs only the episodes missing from ``out``'s log, after checking that the log's run has
  the same identity (env id, env config, planner config, package and simulator versions, ...);
* an episode that raises is a failed row (its error type, message and traceback file), and the run goes
  on; a worker process that dies is replaced and its episode given once more, then recorded as failed
  (``WorkerDied``); Ray does the same with one retry of the task;
* Ctrl-C (``KeyboardInterrupt``) stops the workers, writes the outputs of what finished and raises
  :class:`EvaluationInterrupted`.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
import tempfile
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from . import metrics
from .._version import __version__
from ..config import PlannerConfig, as_config
from .drivers import POLICIES
from .machine import machine_facts
from ..planning.modes import Mode
from ..errors import ConfigError
from .pool import RETRIES, run_supervised
from .records import WORKER_DIED, EpisodeRecord, failed_record, keep
from .report import Evaluation, jsonable, load_evaluation, seed_text, write_outputs
from .runlog import RunLog

BACKENDS = ("process", "ray")
SOFTWARE = ("numpy", "numba", "gymnasium", "highway-env")  # whose versions summary.json records
SERIES_STRIDE_S = 0.5  # [s] sampling of the positions kept for trajectory plots

__all__ = ["BACKENDS", "EpisodeRecord", "EpisodeTask", "Evaluation", "EvaluationInterrupted", "evaluate",
           "parse_seeds", "run_task"]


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


def run_task(task: EpisodeTask) -> EpisodeRecord:
    """Run one episode (in whatever process) and reduce it to an :class:`EpisodeRecord`; an exception in the
    env, the driver or the reduction becomes a failed record (its type, message and traceback)."""
    from .episode import run_episode

    try:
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
                             failures=result.failures, env_step_times_s=list(trace.env_step_time_s))
    except Exception as exc:  # noqa: BLE001 - a failed episode is a result too; the run goes on
        return failed_record(task.policy, task.seed, type(exc).__name__, str(exc), traceback.format_exc())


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


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`evaluate`: the workers are stopped, the outputs of what finished are written
    (``evaluation``), and ``evaluate(..., resume=True)`` with the same arguments runs the rest."""

    def __init__(self, evaluation: Evaluation, done: int, total: int) -> None:
        super().__init__(f"interrupted: {done} of {total} episodes done")
        self.evaluation, self.done, self.total = evaluation, done, total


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
             ray_address: str | None = None, argv: Sequence[str] | None = None, resume: bool = False) -> Evaluation:
    """Run every policy on every seed of ``env_id`` and summarise.

    Args:
        env_id: gymnasium env id (made with :func:`cilqr_agent.make_env`; ``"module:env-id"`` imports the
            module that registers it first, in every worker too).
        seeds: reset seeds (see :func:`parse_seeds`).
        policies: any of ``"cilqr"``, ``"idm"``, ``"constant"`` (see :mod:`cilqr_agent.evaluation.drivers`).
        config: the CILQR planner config (object, dict, TOML path or None); also gives the IDM driver's
            desired speed.
        env_config: highway-env config on top of the agent's settings.
        workers: parallel episodes (``1``: in this process).
        backend: ``"process"`` (local worker processes) or ``"ray"`` (the Ray cluster at ``ray_address``, or
            the one ``ray.init`` was already called for, else a local one with ``workers`` CPUs; on a
            cluster every task asks for one CPU, and ``workers`` does not cap them).
        out: folder for the run log, the episodes' files, the CSV, JSON, table and plots; None: nothing is
            written (the run log lives in a temporary folder).
        progress: show a progress bar (tqdm) on stderr.
        constant_controls: the ``constant`` policy's ``[a, delta]`` [m/s^2, rad].
        max_duration: cap on simulated time per episode [s] (default: the env's ``duration``).
        capture_steps_before: planning steps kept before each collision / fallback (None: no capture).
        plot_seeds: seeds whose time series and trajectories are plotted (default: the first seed and
            up to two seeds where the CILQR agent collided or left the road).
        ray_address: a Ray cluster to join (e.g. ``"127.0.0.1:6379"``, ``"ray://head:10001"`` or ``"auto"``)
            with ``backend="ray"``.
        argv: the command line, recorded in the summary and the run log.
        resume: go on with the run in ``out``: the (policy, seed) episodes already in its log are not run
            again. Its identity must be this call's, else :class:`~cilqr_agent.errors.RunLogError`; a folder
            without a log starts the run.

    Raises:
        EvaluationInterrupted: on Ctrl-C, after writing the outputs of the episodes that finished.
    """
    policies, seeds, cfg, effective_env_config = _check_inputs(env_id, seeds, policies, config, env_config, workers,
                                                               backend, plot_seeds)
    if resume and out is None:
        raise ConfigError("resume=True needs out, the folder of the run to resume")
    meta = jsonable({
        "package_version": __version__, "env_id": env_id, "planner_config": cfg.to_dict(),
        "planner_config_sha": config_digest(cfg), "env_config_given": env_config, "env_config": effective_env_config,
        "constant_controls": list(map(float, constant_controls)), "max_duration_s": max_duration,
        "capture_steps_before": capture_steps_before, **_software_and_machine(),
    })
    session = jsonable({"command": list(argv) if argv is not None else None, "policies": policies, "seeds": seeds,
                        "plot_seeds": list(plot_seeds) if plot_seeds is not None else None, "workers": workers,
                        "backend": backend, "node": platform.node(), "started_at": time.time()})
    tasks = [EpisodeTask(env_id, seed, name, cfg.to_dict(), env_config, tuple(map(float, constant_controls)),
                         max_duration, capture_steps_before) for seed in seeds for name in policies]
    interrupted = False
    with _run_folder(out) as folder:
        log = RunLog.resume(folder, meta) if resume else RunLog.start(folder, meta)
        try:
            log.add_session(session)
            number = len(log.contents.sessions) - 1
            todo = [task for task in tasks if (task.policy, task.seed) not in log.contents.episodes]

            def finished(task: EpisodeTask, record: EpisodeRecord, attempts: int | None) -> None:
                log.add_episode(keep(record, folder, number, attempts))

            try:
                _run_episodes(todo, workers, backend, progress, env_id, ray_address, finished)
            except KeyboardInterrupt:
                interrupted = True  # the log has every finished episode: report them, then say so
        finally:
            log.close()
        evaluation = load_evaluation(folder)
        if out is not None:
            write_outputs(evaluation, folder, evaluation.plot_seeds)
        else:
            evaluation.out = None
    if interrupted:
        raise EvaluationInterrupted(evaluation, len(evaluation.records), len(tasks))
    return evaluation


@contextmanager
def _run_folder(out: str | Path | None):
    """``out`` as a Path, or a temporary folder for the run log when nothing is to be written."""
    if out is not None:
        yield Path(out)
        return
    with tempfile.TemporaryDirectory(prefix="cilqr-evaluate-") as tmp:
        yield Path(tmp)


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


Finished = Callable[[EpisodeTask, EpisodeRecord, "int | None"], None]  # (task, record, attempts)


def _run_episodes(tasks: list[EpisodeTask], workers: int, backend: str, progress: bool, desc: str,
                  ray_address: str | None, finished: Finished) -> None:
    """Run every task, calling ``finished`` in this process as each one ends (in the order they end)."""
    from tqdm import tqdm

    if not tasks:
        return  # (a resumed run that had finished: no worker, no Ray)

    bar = tqdm(total=len(tasks), desc=desc, unit="episode", disable=not progress, file=sys.stderr)

    def done(task: EpisodeTask, record: EpisodeRecord, attempts: int | None) -> None:
        finished(task, record, attempts)
        bar.update()

    def died(task: EpisodeTask, reason: str, attempts: int) -> None:
        message = f"{reason}; it was run {attempts} times, each in a new worker process"
        done(task, failed_record(task.policy, task.seed, WORKER_DIED, message, message + "\n"), attempts)

    try:
        if backend == "ray":
            _run_ray(tasks, workers, done, ray_address)
        elif workers == 1:
            for task in tasks:
                done(task, run_task(task), 1)
        else:
            run_supervised(run_task, tasks, workers, done, died)
    finally:
        bar.close()


def _run_ray(tasks: list[EpisodeTask], workers: int, done: Finished, address: str | None) -> None:
    try:
        import ray
        from ray.exceptions import RayError, RayTaskError
    except ImportError:
        raise ConfigError("backend='ray' needs Ray: pip install 'cilqr-agent[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        runtime_env = {"env_vars": {"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}}
        if address is not None:
            ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env)
    pending: list = []
    try:
        # Ray replaces a dead worker itself; max_retries gives its task once more, as the process pool does.
        remote = ray.remote(num_cpus=1, max_retries=RETRIES, retry_exceptions=False)(run_task)
        task_of = {remote.remote(task): task for task in tasks}
        pending = list(task_of)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                task = task_of[ref]
                try:
                    record = ray.get(ref)
                except RayTaskError as exc:  # raised outside the episode (e.g. unpickling the task)
                    cause = exc.cause or exc
                    record = failed_record(task.policy, task.seed, type(cause).__name__, str(cause), str(exc))
                except RayError as exc:  # the worker or its node died on every attempt
                    message = f"Ray lost the task's worker ({type(exc).__name__}); it was run {RETRIES + 1} times"
                    record = failed_record(task.policy, task.seed, WORKER_DIED, message, f"{message}\n{exc}\n")
                done(task, record, None)
    finally:
        for ref in pending:  # Ctrl-C or an error here: the unfinished tasks go
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()


# --------------------------------------------------------------------------------------------------
# What the summary records besides the episodes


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
