"""Failure capture: the planning snapshots of the steps before every collision and every fallback.

An *event* is a collision (the simulator's ``crashed`` flag turns on after a step) or the first step of
a run of fallback steps (the policy's mode is not ``planned``). For each event the snapshots of the
``steps_before`` planning steps before it and of the event's own step are kept, each a plain dict in
the format of :mod:`cilqr_agent.planning.snapshot` with the step's warm starts, candidate lanes and full planner
config, so that ``cilqr-agent replay FILE`` re-solves it exactly. Steps whose planning failed before a
scene existed have no snapshot (``None``).
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any

from ..planning.modes import Mode

COLLISION = "collision"
FALLBACK = "fallback"


class FailureCapture:
    """Keeps a ring of recent planning snapshots and turns the failing steps into events.

    Args:
        steps_before: how many planning steps before an event to keep (``>= 0``).
        max_events: at most this many events are kept per episode; ``event_count`` counts all.
        meta: added to every snapshot's ``meta`` (e.g. ``env_id``, ``seed``).
    """

    def __init__(self, steps_before: int = 3, max_events: int = 20, **meta: Any) -> None:
        if int(steps_before) != steps_before or steps_before < 0:
            raise ValueError(f"steps_before={steps_before!r} must be an integer >= 0")
        self.steps_before = int(steps_before)
        self.max_events = int(max_events)
        self.meta = meta
        self.events: list[dict[str, Any]] = []
        self.event_count = 0
        self._ring: deque = deque(maxlen=self.steps_before + 1)
        self._previous_mode = Mode.PLANNED
        self._crashed = False

    def after_step(self, step: int, t: float, policy, *, crashed: bool) -> None:
        """Record planning step ``step`` (ended at time ``t`` [s]) of ``policy``; ``crashed``: the flag after it."""
        # What the step kept (immutable scene and plan); it becomes a snapshot dict only for an event.
        mode = policy.last_mode
        self._ring.append((policy.last_scene, policy.last_plan, mode, {"step": step, "time": t}))
        if crashed and not self._crashed:
            self._event(COLLISION, step, t, mode, policy)
        elif mode != Mode.PLANNED and self._previous_mode == Mode.PLANNED:
            self._event(FALLBACK, step, t, mode, policy)
        self._previous_mode, self._crashed = mode, crashed

    def _event(self, kind: str, step: int, t: float, mode: Mode, policy) -> None:
        self.event_count += 1
        if len(self.events) < self.max_events:
            first = step - len(self._ring) + 1
            snapshots = {first + i: policy.snapshot_of(scene, plan, kept_mode, **when, **self.meta)
                         for i, (scene, plan, kept_mode, when) in enumerate(self._ring)}
            self.events.append({"kind": kind, "step": step, "time": t, "mode": mode, "snapshots": snapshots})


def write_events(events: list[dict[str, Any]], folder: Path) -> list[Path]:
    """Write each event's snapshots as ``folder/step<k>-<kind>/step<j>.json``; returns the files written."""
    written = []
    for event in events:
        event_dir = Path(folder) / f"step{event['step']:04d}-{event['kind']}"
        event_dir.mkdir(parents=True, exist_ok=True)
        for step, snap in event["snapshots"].items():
            if snap is None:
                continue
            path = event_dir / f"step{step:04d}.json"
            path.write_text(json.dumps(snap))
            written.append(path)
    return written
