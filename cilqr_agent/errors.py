"""The package's exceptions: one hierarchy, so callers can catch ``CilqrError`` for all of them.

Every message names the field, the value given and what is allowed.
"""

from __future__ import annotations


class CilqrError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(CilqrError, ValueError):
    """A configuration key is unknown, or its value has the wrong type or range."""


class ProblemError(CilqrError, ValueError):
    """An optimal-control problem was built from arrays of the wrong shape or with bad values."""


class SnapshotError(CilqrError, ValueError):
    """A planning snapshot is malformed (missing key, wrong shape, non-finite value)."""


class ObservationError(CilqrError, ValueError):
    """An observation from the environment cannot be read as a scene."""


class EnvError(CilqrError, ValueError):
    """An environment id or environment configuration cannot be used by the agent."""


class RunLogError(CilqrError, ValueError):
    """An evaluation's run log is missing, unreadable, or belongs to another run than the one resumed."""
