"""Replay a saved planning snapshot offline: re-solve it, compare with what was recorded, plot it.

    cilqr-agent replay results/eval/failures/cilqr-seed3/step0120-fallback/step0118.json [--plot out.png]

A snapshot saved by the closed loop (:meth:`CILQRPolicy.last_snapshot`, the evaluation's failure
capture) carries the step's warm starts, candidate lanes and planner config, so the re-solve repeats
the recorded solves exactly; its ``meta`` holds what the step recorded (mode, lane, each candidate's
cost and first control). The choice among candidates in the closed loop also used the behaviour's
memory (lane-change commitment, fallbacks), which a snapshot does not hold: the replay reports the
planner's own choice beside the recorded one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SnapshotError
from ..planning.modes import Mode
from ..planning.planner import Plan, Planner
from ..planning.snapshot import parse_snapshot


@dataclass(frozen=True)
class Replay:
    """A re-solved snapshot: the plan, the recorded meta, and per lane the largest control difference."""

    plan: Plan
    snapshot: dict[str, Any]
    recorded: dict[str, Any]
    control_difference: dict[int, float]   # lane -> max |first control replayed - recorded|, where recorded

    @property
    def reproduces(self) -> bool:
        """Every recorded candidate of the replayed tier was solved again to the same first control (1e-9)."""
        tier = "emergency" if self.plan.candidates and self.plan.candidates[0].tier == "emergency" else "comfort"
        recorded = [c for c in self.recorded.get("candidates", []) if c.get("tier", "comfort") == tier]
        return bool(recorded) and len(self.control_difference) == len(recorded) and \
            all(d <= 1e-9 for d in self.control_difference.values())


def load_snapshot(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise SnapshotError(f"no snapshot file {str(path)!r}") from None
    except json.JSONDecodeError as exc:
        raise SnapshotError(f"{str(path)!r} is not JSON ({exc}); a snapshot is a JSON object") from None


def replay(snapshot: dict[str, Any] | str | Path, config=None) -> Replay:
    """Re-solve a snapshot (a dict or a JSON file) with its own config (or ``config``)."""
    snap = snapshot if isinstance(snapshot, dict) else load_snapshot(snapshot)
    scene = parse_snapshot(snap)
    recorded = dict(snap.get("meta") or {})
    # The tier the step's plan came from: a step that went on to the emergency tier replays that tier.
    tiers = {entry.get("tier", "comfort") for entry in recorded.get("candidates", [])}
    tier = "emergency" if recorded.get("mode") == Mode.EMERGENCY or tiers == {"emergency"} else "comfort"
    # ... and with the escape lanes as road where its solves had them (see DrivingBehaviour.step)
    escape = any(entry.get("escape", False) for entry in recorded.get("candidates", []) if entry.get("tier") == tier)
    plan = Planner(config if config is not None else snap.get("config")).plan(scene, tier=tier, escape=escape)
    replayed = {c.lane: c.result.controls[0] for c in plan.candidates}
    difference = {}
    for entry in recorded.get("candidates", []):
        if entry["lane"] in replayed and entry.get("tier", "comfort") == tier:
            difference[entry["lane"]] = float(np.max(np.abs(replayed[entry["lane"]] - np.asarray(entry["first_control"]))))
    return Replay(plan=plan, snapshot=snap, recorded=recorded, control_difference=difference)


def format_replay(r: Replay) -> str:
    rec = r.recorded
    lines = []
    if rec:
        where = " ".join(f"{k} {rec[k]}" for k in ("env_id", "seed", "step", "time") if k in rec)
        lines.append(f"recorded: {where}  mode {rec.get('mode')}  lane {rec.get('lane')}  status {rec.get('status')}")
    plan = r.plan
    lines.append(f"replayed: planner's choice lane {plan.lane}  status {plan.status.value}  feasible {plan.feasible}  "
                 f"solve {1e3 * plan.solve_time_s:.2f} ms")
    recorded = {c["lane"]: c for c in rec.get("candidates", [])}
    for c in plan.candidates:
        line = (f"  lane {c.lane}: cost {c.result.cost:.4f}  max violation {c.result.max_violation:.4f}  "
                f"status {c.result.status.value}  first control {np.array2string(c.result.controls[0], precision=4)}")
        if c.lane in recorded:
            line += f"  (recorded cost {recorded[c.lane]['cost']:.4f}, |du0| {r.control_difference[c.lane]:.1e})"
        lines.append(line)
    if recorded:
        lines.append("reproduces the recorded solves" if r.reproduces else
                     "does NOT reproduce the recorded solves (another config, or a solve cut by a time budget)")
    return "\n".join(lines)
