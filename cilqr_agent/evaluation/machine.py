"""What a run was measured on: the machine, its load, and the software (recorded beside every timing).

:func:`machine_facts` is the one place these are collected: the evaluation's ``summary.json`` and the
solver benchmark's JSON both take theirs from it.
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Sequence

from .._version import __version__

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # the cilqr_agent folder


def machine_facts(packages: Sequence[str] = ("numpy", "numba")) -> dict[str, Any]:
    """Platform, CPU, load, Python, the versions of ``packages`` and the package's own version and revision.

    Keys: ``source_revision`` (:func:`source_revision`), ``load_average`` (:func:`load_average`),
    ``platform``, ``node``, ``machine``, ``processor`` (``platform.processor()``, often empty on Linux),
    ``cpu_model`` (``/proc/cpuinfo``'s ``model name``, or None), ``cpu_count``, ``cpu_affinity`` (the CPUs
    this process may run on, or None), ``python``, one key per name of ``packages`` (the installed
    distribution's version, None when it is not installed) and ``cilqr_agent``.
    """
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {"source_revision": source_revision(), "load_average": load_average(), "platform": platform.platform(),
            "node": platform.node(), "machine": platform.machine(), "processor": platform.processor(),
            "cpu_model": _cpu_model(), "cpu_count": os.cpu_count(), "cpu_affinity": affinity,
            "python": platform.python_version(), **{name: _installed_version(name) for name in packages},
            "cilqr_agent": __version__}


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, or None where the system has none."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def source_revision() -> str | None:
    """The git commit of the package's source tree (``+dirty`` with local changes to it), or None."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=PACKAGE_DIR, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=PACKAGE_DIR, capture_output=True,
                               text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{rev}+dirty" if dirty else rev


def _cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo") as fh:
            return next((line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")), None)
    except OSError:
        return None


def _installed_version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None
