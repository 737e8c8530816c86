"""The run log of an evaluation: every finished episode is on disk the moment it is done.

``DIR/run.jsonl`` holds one JSON object per line:

* the first line, ``{"type": "run", "format": 1, "identity": ..., "meta": ...}``: what every episode of the
  run depends on (:data:`IDENTITY_KEYS`), and the run's metadata (``summary.json``'s ``meta``);
* ``{"type": "session", ...}``: each start or resume of the run (its command, policies, seeds, plot seeds,
  workers, backend and start time);
* ``{"type": "episode", "policy": ..., "seed": ..., ...}``: one per finished episode, ran to its end or
  failed (the entries of :mod:`cilqr_agent.evaluation.records`).

A line is written whole, flushed and fsynced before its episode counts as done, so a process killed at
any moment (SIGKILL, a lost machine) leaves every finished episode readable and at most a torn last
line, which :func:`read_log` drops (and :meth:`RunLog.resume` cuts off before appending). A resumed run
goes on only when its identity is the log's: the episodes it adds must be comparable with those there.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import RunLogError

LOG_NAME = "run.jsonl"
FORMAT = 1
# What an episode's results depend on besides its policy and seed: a resumed run must match all of them.
IDENTITY_KEYS = ("env_id", "env_config", "planner_config_sha", "package_version", "software",
                 "constant_controls", "max_duration_s", "capture_steps_before")
# An output folder's files and folders of one run, cleared when a new run starts there.
RUN_FILES = (LOG_NAME, "episodes.csv", "summary.json", "table.md")
RUN_FOLDERS = ("traces", "failures", "errors", "plots")


@dataclass
class LogContents:
    """What a run log holds: its header, its sessions in order and its episodes by ``(policy, seed)``
    (a later entry of the same episode replaces an earlier one)."""

    header: dict[str, Any]
    sessions: list[dict[str, Any]] = field(default_factory=list)
    episodes: dict[tuple[str, int], dict[str, Any]] = field(default_factory=dict)
    torn_bytes: int = 0  # the length of a torn last line (a writer killed mid-line), dropped


def read_log(folder: str | Path) -> LogContents:
    """Read ``folder``'s run log, dropping a torn last line.

    Raises:
        RunLogError: the folder or its log is missing, or a complete line is not a log entry.
    """
    folder = Path(folder)
    path = folder / LOG_NAME
    if not path.is_file():
        if not folder.is_dir():
            raise RunLogError(f"{str(folder)!r} is not a folder; expected the --out folder of a cilqr-agent evaluate run")
        hint = (" (it has an episodes.csv from a version without run logs: run the evaluation again)"
                if (folder / "episodes.csv").exists() else "")
        raise RunLogError(f"{str(folder)!r} has no {LOG_NAME}; expected the --out folder of a cilqr-agent evaluate "
                          f"run{hint}")
    data = path.read_bytes()
    complete, _, torn = data.rpartition(b"\n")  # what follows the last newline was never finished
    lines = complete.split(b"\n") if complete else []
    contents: LogContents | None = None
    for number, line in enumerate(lines, start=1):
        try:
            entry = json.loads(line)
            kind = entry["type"]
        except (ValueError, TypeError, KeyError):
            raise RunLogError(f"{path}: line {number} is not a run-log entry ({line[:80]!r}...); the file was "
                              "changed by hand or by another program") from None
        if number == 1:
            if kind != "run" or entry.get("format") != FORMAT:
                raise RunLogError(f"{path}: line 1 is not a run header of format {FORMAT} ({line[:80]!r})")
            contents = LogContents(header=entry)
        elif kind == "session":
            contents.sessions.append(entry)
        elif kind == "episode":
            contents.episodes[(entry["policy"], int(entry["seed"]))] = entry
        else:
            raise RunLogError(f"{path}: line {number} has an unknown type {kind!r}; allowed: run, session, episode")
    if contents is None:
        raise RunLogError(f"{path} has no complete header line (the run was killed as it started); start it again "
                          "without --resume")
    contents.torn_bytes = len(torn)
    return contents


def identity_of(meta: dict[str, Any]) -> dict[str, Any]:
    """The entries of a run's ``meta`` that its episodes depend on (:data:`IDENTITY_KEYS`), as JSON gives
    them back (tuples as lists), so that a header read from disk compares equal."""
    return json.loads(json.dumps({key: meta[key] for key in IDENTITY_KEYS}))


class RunLog:
    """An open run log to append entries to (:meth:`start` or :meth:`resume` it; :meth:`close` at the end)."""

    def __init__(self, folder: Path, contents: LogContents) -> None:
        self.folder = folder
        self.path = folder / LOG_NAME
        self.contents = contents
        self._file = open(self.path, "ab")

    @classmethod
    def start(cls, folder: str | Path, meta: dict[str, Any]) -> RunLog:
        """A new run in ``folder``: the files of any earlier run there are removed first."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            (folder / name).unlink(missing_ok=True)
        for name in RUN_FOLDERS:
            shutil.rmtree(folder / name, ignore_errors=True)
        header = {"type": "run", "format": FORMAT, "identity": identity_of(meta), "meta": meta}
        log = cls(folder, LogContents(header=json.loads(json.dumps(header))))
        log._append(header)
        _fsync_folder(folder)  # the new file's name is durable too
        return log

    @classmethod
    def resume(cls, folder: str | Path, meta: dict[str, Any]) -> RunLog:
        """The run in ``folder`` continued, after checking that ``meta`` has its identity; a folder
        without a log starts a new run.

        Raises:
            RunLogError: the log's identity differs from ``meta``'s (the message names each difference).
        """
        folder = Path(folder)
        if not (folder / LOG_NAME).exists():
            return cls.start(folder, meta)
        contents = read_log(folder)
        theirs, ours = contents.header["identity"], identity_of(meta)
        differences = [line for key in IDENTITY_KEYS for line in _differences(key, theirs.get(key), ours[key])]
        if differences:
            commands = [s.get("command") for s in contents.sessions if s.get("command")]
            started = f" (it was started by: {shlex.join(commands[0])})" if commands else ""
            raise RunLogError(f"cannot resume the run in {str(folder)!r}{started}: its episodes were run with other "
                              "settings, so the new ones would not be comparable:\n  " + "\n  ".join(differences) +
                              "\nresume it with the run's own settings, or start a new run in another --out folder "
                              "(or here without --resume, which replaces it)")
        if contents.torn_bytes:  # cut the torn line off, or the next entry would be glued to it
            with open(folder / LOG_NAME, "r+b") as fh:
                fh.truncate(fh.seek(0, os.SEEK_END) - contents.torn_bytes)
        return cls(folder, contents)

    def add_session(self, session: dict[str, Any]) -> None:
        entry = {"type": "session", **session}
        self._append(entry)
        self.contents.sessions.append(json.loads(json.dumps(entry)))

    def add_episode(self, entry: dict[str, Any]) -> None:
        entry = {"type": "episode", **entry}
        self._append(entry)
        self.contents.episodes[(entry["policy"], int(entry["seed"]))] = entry

    def close(self) -> None:
        self._file.close()

    def _append(self, entry: dict[str, Any]) -> None:
        append_line(self._file, entry)


def append_line(file, entry: dict[str, Any]) -> None:
    """``entry`` as one JSON line at the end of ``file`` (opened ``"ab"``): one write of the whole line, then
    flush and fsync, so that once this returns the entry survives a kill of the process or the machine."""
    file.write(json.dumps(entry, allow_nan=False).encode() + b"\n")
    file.flush()
    os.fsync(file.fileno())


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # (a platform whose folders cannot be opened: the file's own fsync is what there is)
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _differences(name: str, theirs: Any, ours: Any) -> list[str]:
    """``name: the log has X, this run Y`` for each differing leaf (dicts key by key, e.g. ``env_config.duration``)."""
    if isinstance(theirs, dict) and isinstance(ours, dict):
        return [line for key in sorted(set(theirs) | set(ours), key=str)
                for line in _differences(f"{name}.{key}", theirs.get(key, "<absent>"), ours.get(key, "<absent>"))]
    if theirs == ours:
        return []
    return [f"{name}: the log has {_short(theirs)}, this run {_short(ours)}"]


def _short(value: Any) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 120 else text[:120] + "..."
