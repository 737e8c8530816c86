"""Long evaluations that lose nothing: the run log (fsynced lines, a torn last line), resuming (a run killed
with SIGKILL and resumed gives the files of an uninterrupted one, timings aside; a mismatching log is
refused), failed episodes as rows, worker processes that die (pool and Ray), Ctrl-C, ``cilqr-agent report``.

The faults come from tests/fault_env.py, an env registered for these tests, named ``fault_env:...`` so that
every worker process imports it too; environment variables choose its faults.
"""

from __future__ import annotations

import csv
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import cilqr_agent as ca
from cilqr_agent.cli import EXIT_BAD_INPUT, EXIT_EPISODES_FAILED, EXIT_INTERRUPTED, main as cli_main
from cilqr_agent.errors import RunLogError
from cilqr_agent.evaluation import runner
from cilqr_agent.evaluation.report import TIMING_COLUMNS, results_of
from cilqr_agent.evaluation.runlog import LOG_NAME, RunLog, read_log
from fault_env import QUALIFIED_ID as FAULTY

TESTS = Path(__file__).resolve().parent
LIGHT = {"vehicles_count": 5, "duration": 2}  # [s]: 10 steps at 5 Hz
FAULT_VARIABLES = ("FAULT_ENV_RAISE_SEED", "FAULT_ENV_DIE_SEED", "FAULT_ENV_DIE_ONCE_SEED", "FAULT_ENV_DIE_ONCE",
                   "FAULT_ENV_HANG_SEED")


@pytest.fixture(autouse=True)
def no_faults(monkeypatch):
    for name in FAULT_VARIABLES:
        monkeypatch.delenv(name, raising=False)


def _evaluate_args(out, *extra, seeds="0-1", policies=("cilqr",)):
    words = ["evaluate", "--env", FAULTY, "--seeds", seeds, "--env-config", json.dumps(LIGHT), "--out", str(out),
             "--no-progress"]
    for name in policies:
        words += ["--policy", name]
    return words + list(extra)


def _episode_lines(folder: Path) -> int:
    path = folder / LOG_NAME
    return path.read_text().count('"type": "episode"') if path.exists() else 0


def _cli_process(words, env_extra, **kwargs):
    """``cilqr-agent WORDS`` in a process of its own, importing this checkout and tests/."""
    env = {**os.environ, **env_extra,
           "PYTHONPATH": os.pathsep.join([str(TESTS.parent), str(TESTS), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-m", "cilqr_agent.cli", *words], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint, **kwargs)


def _default_sigint() -> None:
    """Ctrl-C's default in the child: a shell without job control starts background commands (a CI script
    run with ``&``, say) with SIGINT ignored, their children inherit that, and Python then installs no
    KeyboardInterrupt handler: the Ctrl-C test would wait for ever."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for_episodes(folder: Path, count: int, process: subprocess.Popen, timeout: float = 600) -> None:
    """Until the log has ``count`` episodes (a bound for a cold numba cache on a loaded machine, not a target)."""
    deadline = time.monotonic() + timeout
    while _episode_lines(folder) < count:
        assert process.poll() is None, f"the run ended early: {process.communicate()}"
        assert time.monotonic() < deadline, "the run did not finish its episodes in time"
        time.sleep(0.1)


# --- the run log -----------------------------------------------------------------------------------


def _meta(**changes):
    meta = {"env_id": "e-v0", "env_config": {"duration": 2, "lanes": 3}, "planner_config_sha": "abc",
            "package_version": "0.1.0", "software": {"numpy": "2"}, "constant_controls": [0.0, 0.0],
            "max_duration_s": None, "capture_steps_before": 3}
    meta.update(changes)
    return meta


def test_the_log_keeps_whole_lines_and_drops_a_torn_last_one(tmp_path):
    log = RunLog.start(tmp_path, _meta())
    log.add_session({"policies": ["idm"], "seeds": [0, 1]})
    log.add_episode({"policy": "idm", "seed": 0, "status": "ok"})
    log.close()
    with open(tmp_path / LOG_NAME, "ab") as fh:
        fh.write(b'{"type": "episode", "policy": "idm", "se')  # a writer killed mid-line
    contents = read_log(tmp_path)
    assert list(contents.episodes) == [("idm", 0)] and contents.torn_bytes > 0 and len(contents.sessions) == 1
    resumed = RunLog.resume(tmp_path, _meta())  # cuts the torn line off before appending
    resumed.add_episode({"policy": "idm", "seed": 1, "status": "ok"})
    resumed.close()
    assert list(read_log(tmp_path).episodes) == [("idm", 0), ("idm", 1)] and read_log(tmp_path).torn_bytes == 0

    lines = (tmp_path / LOG_NAME).read_text().splitlines()
    (tmp_path / LOG_NAME).write_text("\n".join([lines[0], "not json", *lines[1:]]) + "\n")
    with pytest.raises(RunLogError, match="line 2 is not a run-log entry"):
        read_log(tmp_path)


def test_resuming_a_run_of_other_settings_is_refused_naming_each_difference(tmp_path):
    RunLog.start(tmp_path, _meta()).close()
    with pytest.raises(RunLogError) as refused:
        RunLog.resume(tmp_path, _meta(env_config={"duration": 3, "lanes": 3}, planner_config_sha="def"))
    message = str(refused.value)
    assert "env_config.duration: the log has 2, this run 3" in message
    assert 'planner_config_sha: the log has "abc", this run "def"' in message and "lanes" not in message
    assert "another --out folder" in message
    RunLog.resume(tmp_path, _meta()).close()  # the same settings go on


def test_a_folder_without_a_log_is_named_with_what_was_expected(tmp_path):
    with pytest.raises(RunLogError, match="'.*nowhere' is not a folder; expected the --out folder"):
        read_log(tmp_path / "nowhere")
    (tmp_path / "episodes.csv").write_text("env_id\n")
    with pytest.raises(RunLogError, match="has no run.jsonl.*from a version without run logs"):
        read_log(tmp_path)
    assert cli_main(["report", str(tmp_path / "nowhere")]) == EXIT_BAD_INPUT


# --- kill, resume, report --------------------------------------------------------------------------


@pytest.mark.sim
def test_a_run_killed_with_sigkill_and_resumed_gives_the_files_of_an_uninterrupted_run(tmp_path, capsys):
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    # seed 1's episode hangs at its reset: the run is killed with seed 0 in the log and seed 1 under way
    process = _cli_process(_evaluate_args(killed), {"FAULT_ENV_HANG_SEED": "1"})
    try:
        _wait_for_episodes(killed, 1, process)
        process.send_signal(signal.SIGKILL)
        process.communicate(timeout=30)
    finally:
        process.kill()
    assert _episode_lines(killed) == 1 and not (killed / "episodes.csv").exists()
    with open(killed / LOG_NAME, "ab") as fh:
        fh.write(b'{"type": "episode", "policy": "cil')  # and as if it had been killed mid-write

    assert cli_main(_evaluate_args(killed, "--resume")) == 0
    assert cli_main(_evaluate_args(whole)) == 0
    assert [len(read_log(folder).sessions) for folder in (killed, whole)] == [2, 1]
    resumed, uninterrupted = results_of(killed), results_of(whole)
    assert resumed == uninterrupted
    assert len(resumed["episodes.csv"]) == 2 and any(name.startswith("plots/") for name in resumed["files"])
    assert any(name.startswith("traces/") for name in resumed["files"])

    # the CSV, summary, table and plots again from the log alone: the same files
    csv_before = (killed / "episodes.csv").read_bytes()
    for name in ("episodes.csv", "summary.json", "table.md"):
        (killed / name).unlink()
    capsys.readouterr()
    assert cli_main(["report", str(killed)]) == 0
    assert "| cilqr | 2 | 0 |" in capsys.readouterr().out
    assert (killed / "episodes.csv").read_bytes() == csv_before and results_of(killed) == resumed

    # a resume with other settings is refused, naming the difference and the way out
    assert cli_main(_evaluate_args(killed, "--resume", "--duration", "1")) == EXIT_BAD_INPUT
    error = capsys.readouterr().err
    assert "cannot resume the run in" in error and "max_duration_s: the log has null, this run 1.0" in error


@pytest.mark.sim
def test_an_episode_that_raises_is_a_failed_row_and_the_run_goes_on(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("FAULT_ENV_RAISE_SEED", "1")
    code = cli_main(_evaluate_args(tmp_path, seeds="0-2", policies=("constant", "idm")))
    assert code == EXIT_EPISODES_FAILED
    assert "failed: 2 episode(s): constant seed 1 (RuntimeError), idm seed 1 (RuntimeError)" in capsys.readouterr().err
    with open(tmp_path / "episodes.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["policy"], r["seed"], r["status"]) for r in rows] == [
        ("constant", "0", "ok"), ("constant", "1", "failed"), ("constant", "2", "ok"),
        ("idm", "0", "ok"), ("idm", "1", "failed"), ("idm", "2", "ok")]  # policy order, then seed order
    failed = rows[1]
    assert failed["error_type"] == "RuntimeError" and failed["error_message"] == "injected fault at step 2 of seed 1"
    assert failed["mean_speed_mps"] == "" and rows[0]["mean_speed_mps"] != ""
    traceback = (tmp_path / failed["error_traceback"]).read_text()
    assert "Traceback" in traceback and "fault_env.py" in traceback and "injected fault" in traceback
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == {"planned": 6, "finished": 6, "failed": 2, "missing": []}
    constant = summary["policies"]["constant"]
    assert constant["episodes"] == 2 and constant["failed"] == 1 and constant["failed_by_type"] == {"RuntimeError": 1}
    assert "| constant | 2 | 1 |" in (tmp_path / "table.md").read_text()


@pytest.mark.sim
def test_a_dead_worker_is_replaced_and_its_episode_retried_once_then_recorded_as_failed(tmp_path, monkeypatch):
    monkeypatch.setenv("FAULT_ENV_DIE_ONCE_SEED", "1")      # dies on its first attempt only
    monkeypatch.setenv("FAULT_ENV_DIE_ONCE", str(tmp_path / "died-once"))
    monkeypatch.setenv("FAULT_ENV_DIE_SEED", "3")           # dies on every attempt
    evaluation = ca.evaluate(FAULTY, "0-3", policies=["constant"], env_config=LIGHT, workers=2, out=tmp_path / "out",
                             progress=False)
    assert [(r["seed"], r["status"]) for r in evaluation.rows] == [(0, "ok"), (1, "ok"), (2, "ok"), (3, "failed")]
    died = evaluation.rows[3]
    assert died["error_type"] == "WorkerDied" and "killed by signal SIGKILL" in died["error_message"]
    attempts = {seed: entry["attempts"] for (_, seed), entry in read_log(tmp_path / "out").episodes.items()}
    assert attempts == {0: 1, 1: 2, 2: 1, 3: 2}
    # the retried episode is the one an unbroken run gives
    alone = ca.evaluate(FAULTY, "1", policies=["constant"], env_config=LIGHT, progress=False)
    keep = [k for k in alone.rows[0] if k not in TIMING_COLUMNS]
    assert {k: evaluation.rows[1][k] for k in keep} == {k: alone.rows[0][k] for k in keep}


@pytest.mark.sim
def test_ctrl_c_stops_the_workers_writes_what_finished_and_says_how_to_resume(tmp_path):
    out = tmp_path / "out"
    words = _evaluate_args(out, "--workers", "2", seeds="0-2", policies=("constant",))
    process = _cli_process(words, {"FAULT_ENV_HANG_SEED": "2"})
    try:
        _wait_for_episodes(out, 2, process)
        process.send_signal(signal.SIGINT)  # what Ctrl-C sends (to the parent here; the workers ignore it)
        stdout, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == EXIT_INTERRUPTED, stderr
    assert "interrupted: 2 of 3 episodes done" in stderr
    command = stderr.strip().splitlines()[-1].strip()
    assert command.startswith("cilqr-agent evaluate") and command.endswith("--resume")
    assert "| constant | 2 | 0 |" in stdout and "incomplete: 2 of 3 episodes finished." in (out / "table.md").read_text()
    with open(out / "episodes.csv") as fh:
        assert [r["seed"] for r in csv.DictReader(fh)] == ["0", "1"]
    assert cli_main(shlex.split(command)[1:]) == 0  # the printed command runs the rest
    with open(out / "episodes.csv") as fh:
        assert [r["seed"] for r in csv.DictReader(fh)] == ["0", "1", "2"]


@pytest.mark.sim
def test_a_keyboard_interrupt_in_this_process_raises_evaluation_interrupted(tmp_path, monkeypatch):
    calls = []

    def interrupted_on_the_second(task):
        calls.append(task)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(task)

    real = runner.run_task
    monkeypatch.setattr(runner, "run_task", interrupted_on_the_second)
    with pytest.raises(runner.EvaluationInterrupted) as stop:
        ca.evaluate(FAULTY, "0-2", policies=["idm"], env_config=LIGHT, out=tmp_path, progress=False)
    assert (stop.value.done, stop.value.total) == (1, 3)
    assert [r["seed"] for r in stop.value.evaluation.rows] == [0]
    assert json.loads((tmp_path / "summary.json").read_text())["episodes"]["missing"] == [["idm", 1], ["idm", 2]]


# --- Ray, by address -------------------------------------------------------------------------------


@pytest.mark.sim
def test_ray_by_address_retries_a_killed_worker_once_then_records_it(ray_address, tmp_path):
    # The tests' Ray instance (tests/conftest.py) runs fault_env with seed 1 dying once and seed 3 always.
    evaluation = ca.evaluate(FAULTY, "0-3", policies=["constant"], env_config=LIGHT, backend="ray",
                             ray_address=ray_address, out=tmp_path, progress=False)
    assert [(r["seed"], r["status"]) for r in evaluation.rows] == [(0, "ok"), (1, "ok"), (2, "ok"), (3, "failed")]
    assert evaluation.rows[3]["error_type"] == "WorkerDied" and "Ray lost" in evaluation.rows[3]["error_message"]
    assert evaluation.summary["timing"]["backend"] == "ray"


# --- soak ------------------------------------------------------------------------------------------


@pytest.mark.sim
def test_soak_counts_per_case_and_writes_each_row_as_it_ends(tmp_path, monkeypatch):
    out = tmp_path / "soak.json"
    assert cli_main(["soak", "--env", "highway-fast-v0:1", "--preset", "lane_change:1", "--duration", "1",
                     "--out", str(out), "--no-progress"]) == 0
    totals = json.loads(out.read_text())["totals"]
    assert list(totals) == ["highway-fast-v0", "preset:lane_change"]
    assert all(t["episodes"] == 1 and t["steps"] == 5 and t["exceptions"] == 0 and t["non_finite_actions"] == 0
               and t["out_of_space_actions"] == 0 and "emergencies" in t for t in totals.values())
    assert len(out.with_suffix(".jsonl").read_text().splitlines()) == 2
    monkeypatch.setenv("FAULT_ENV_RAISE_SEED", "0")  # an exception escaping the loop: counted, exit status 1
    assert cli_main(["soak", "--env", f"{FAULTY}:1", "--out", str(out), "--no-progress"]) == 1
    assert json.loads(out.read_text())["totals"][FAULTY]["exceptions"] == 1
    assert cli_main(["soak", "--out", str(out)]) == EXIT_BAD_INPUT
