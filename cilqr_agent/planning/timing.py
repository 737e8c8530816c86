"""Where a planning step's time goes: wall time summed per named stage, for the benchmark's breakdown.

    >>> times = StageTimes()
    >>> with times.stage("prediction"):
    ...     ...
    >>> times.seconds["prediction"]

The planner and the policy time their stages into one :class:`StageTimes` (``Planner.times``), cleared at the
start of each policy call; ``cilqr-agent bench --step-breakdown`` reads it after every step. A stage entered
several times in a step (the reference fit of each candidate lane) adds up; the solves are also kept one by
one, as ``(lane, tier, seconds)`` (the last ``KEPT_SOLVES``). :meth:`Planner.plan` clears it too (one headless
step); a planner used otherwise only adds to the per-stage sums.
"""

from __future__ import annotations

import time
from collections import defaultdict, deque

STAGES = ("scene", "prediction", "traffic", "references", "problem", "solves")  # in the data's order
KEPT_SOLVES = 256  # the last solves kept one by one (a planner nobody clears must not grow for ever)


class StageTimes:
    """Wall time per stage [s] since the last :meth:`clear`, and each solve's."""

    def __init__(self) -> None:
        self.seconds: defaultdict[str, float] = defaultdict(float)
        self.solves: deque[tuple[int, str, float]] = deque(maxlen=KEPT_SOLVES)

    def clear(self) -> None:
        self.seconds.clear()
        self.solves.clear()

    def stage(self, name: str) -> "_Stage":
        """A context that adds its wall time to ``seconds[name]``."""
        return _Stage(self.seconds, name)

    def solve(self, lane: int, tier: str, seconds: float) -> None:
        self.solves.append((lane, tier, seconds))
        self.seconds["solves"] += seconds


class _Stage:
    """(a class, not contextlib's generator: a few of these run per candidate lane on the hot path)"""

    __slots__ = ("seconds", "name", "t0")

    def __init__(self, seconds: defaultdict, name: str) -> None:
        self.seconds, self.name = seconds, name

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.seconds[self.name] += time.perf_counter() - self.t0


__all__ = ["STAGES", "StageTimes"]
