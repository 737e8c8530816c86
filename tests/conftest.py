"""Shared test set-up.

* Hypothesis profiles: ``HYPOTHESIS_PROFILE=fuzz python -m pytest tests/test_robustness.py -k observation``
  runs the observation fuzz test with 10,000 examples (outside CI; CI keeps each test's short count).
* ``ray_address``: a Ray instance of the tests' own, started by ``ray start --head`` and reached by address.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("fuzz", max_examples=10_000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
# Ray keeps to the loopback (on Linux it would otherwise give its processes the machine's own address):
# set before any test imports ray, which reads it once.
LOOPBACK_RAY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
os.environ.update(LOOPBACK_RAY)
# What tests/fault_env.py does in the Ray instance's workers: seed 1 kills its worker once, seed 3 every time.
RAY_FAULTS = {"FAULT_ENV_DIE_ONCE_SEED": "1", "FAULT_ENV_DIE_SEED": "3"}


@pytest.fixture(scope="session")
def ray_address():
    """``host:port`` of a Ray head of 2 CPUs that the tests start (``ray start --head --block``) and stop (its
    own process group, ended by id). Its workers import this checkout and ``tests/`` (for ``fault_env``);
    skipped where Ray is not installed."""
    pytest.importorskip("ray")
    port = _free_port()
    temp = Path(tempfile.mkdtemp(prefix="ray-"))  # a short path: Ray's socket names must fit in 107 bytes
    marker = temp / "died-once"
    # Ray starts a cluster with token authentication (since 2.5x): the head and the tests' clients share a token
    # of their own, in the file RAY_AUTH_TOKEN_PATH names (a Ray without token authentication ignores it).
    token = temp / "auth_token"
    token.write_text(secrets.token_hex(32))
    env = {**os.environ, **RAY_FAULTS, "FAULT_ENV_DIE_ONCE": str(marker), "RAY_AUTH_TOKEN_PATH": str(token),
           "PYTHONPATH": os.pathsep.join([str(REPO), str(TESTS), os.environ.get("PYTHONPATH", "")])}
    output = temp / "head.log"  # a file, not a pipe: a pipe nobody reads would fill and block the head
    with open(output, "wb") as sink:
        head = subprocess.Popen([shutil.which("ray") or "ray", "start", "--head", "--block", f"--port={port}",
                                 "--node-ip-address=127.0.0.1", "--num-cpus=2", "--disable-usage-stats",
                                 "--include-dashboard=false", f"--temp-dir={temp}"],
                                env=env, stdout=sink, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_for_text(head, output, "Ray runtime started", timeout=120)
        with pytest.MonkeyPatch.context() as patch:
            patch.setenv("RAY_AUTH_TOKEN_PATH", str(token))  # for this process's ray.init (the evaluation's driver)
            yield f"127.0.0.1:{port}"
    finally:
        _end_group(head)
        shutil.rmtree(temp, ignore_errors=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_text(process: subprocess.Popen, output: Path, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in output.read_text(errors="replace"):
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"ray start did not start (exit {process.poll()}):\n{output.read_text(errors='replace')}")
        time.sleep(0.5)


def _end_group(process: subprocess.Popen) -> None:
    """SIGTERM to the head (``ray start --block`` drains and stops the Ray processes it started, in seconds),
    then SIGKILL to whatever is left of its process group."""
    process.terminate()
    try:
        process.wait(timeout=40)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait()
