"""The snapshot format: a :class:`~cilqr_agent.planning.scene.Scene` as a plain JSON-able dict.

:func:`parse_snapshot` validates a dict and returns its scene; :func:`to_snapshot` writes a scene (and
what a step decided on it) back.

Format (world frame, SI units, angles in radians)::

    {"ego": {"x": 0.0, "y": 4.0, "heading": 0.0, "speed": 25.0, "length": 5.0, "width": 2.0},
     "obstacles": [{"x": 30.0, "y": 4.0, "vx": 20.0, "vy": 0.0, "heading": 0.0,
                    "length": 5.0, "width": 2.0}],
     "lanes": [{"id": 0, "center": [[-50, 0], [500, 0]], "width": 4.0},
               {"id": 1, "center": [[-50, 4], [500, 4]], "width": 4.0}],
     "ego_lane": 1, "desired_speed": 30.0, "dt": 0.2, "horizon": 30}

* ``lanes`` are listed in order across the road; ``center`` is a polyline with as many points as the
  geometry needs (straight or curved). Optional per lane: ``speed_limit`` [m/s] and ``ends_after``
  [m], how far ahead of the ego the lane ends (a merge lane; such a lane is no target); ``route_changes``,
  how many lane changes the ego's route still needs from this lane, and ``route_side``, the side of the next
  one (``1``: towards higher lane ids, ``-1``: lower, ``0``: none from this road).
* ``ego.length``, ``ego.width``, an obstacle's ``heading``, ``length`` and ``width`` are optional
  (highway-env's 5 m x 2 m; heading from the velocity). ``dt`` and ``horizon`` are optional (config).
* An obstacle may carry ``"trajectory": [[x, y, heading], ...]`` with ``horizon + 1`` rows, its
  predicted poses at ``k dt``; otherwise it is predicted at constant velocity.
* Optional ``"previous_controls"`` (``(horizon, 2)``, the model's controls: rates for the rates model)
  warm-starts the solver and ``"previous_action"`` (``[a, u2]``) is the levels applied last (the rates
  model starts from them).
* Optional ``"warm_starts"``: ``[{"lane": id, "controls": [[a, u2], ...], "q1": 100.0, "q2": 10.0}]``,
  one lane's own start (``horizon`` rows; ``q1``/``q2`` optional), in place of ``previous_controls``
  for that lane; and ``"candidate_lanes"``: the lane ids to solve, in that order (default: the ego's
  lane and its neighbours). A closed-loop step saved by
  :meth:`~cilqr_agent.agent.policy.CILQRPolicy.last_snapshot` carries both, so that replaying it
  reproduces the step's solves exactly. Optional ``"stop_point"``: ``[x, y]`` on the ego's lane, a yield
  line its plans stop before (as behind a stopped car, without the room to pull out around it).
* Optional ``"escape_lanes"``: lanes (as in ``lanes``, other ids) beside the road that plans may swerve into only
  at the vehicle's limits (the emergency tier), such as the lane of the road back beside a two-way road's.
* Optional ``"drivable"``: the road's area around the ego as a grid (``cell`` [m], ``origin`` [m], ``shape`` in
  tiles, ``tiles`` as ``[row, col, bits]``, see :meth:`~cilqr_agent.core.drivable.DrivableGrid.to_dict`), which
  narrows the road edges where the road is narrower than the lanes' strips; without it the strips are the road.
* Optional ``"config"`` (the planner config as a nested dict, which :func:`cilqr_agent.plan_snapshot`
  solves with), ``"time"`` and ``"meta"`` (what the step recorded) are kept as they are.
"""

from __future__ import annotations

import binascii
import math
import zlib
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from ..config import HORIZON_RANGE, MAX_DT
from ..core.drivable import DrivableGrid
from ..errors import SnapshotError
from .modes import Mode
from .scene import DEFAULT_LENGTH, DEFAULT_WIDTH, EgoState, Lane, ObstacleState, Scene, WarmStart

if TYPE_CHECKING:
    from ..config import PlannerConfig
    from .planner import Plan

MAX_COORDINATE = 1e6  # [m] positions beyond this are refused (absurd, and their windows unbounded)
MAX_SPEED = 100.0     # [m/s] likewise for speeds
MAX_SIZE = 100.0      # [m] lane widths and vehicle sizes
DEFAULT_LANE_WIDTH = 4.0  # [m] highway-env's AbstractLane.DEFAULT_WIDTH

_EGO_KEYS = {"x", "y", "heading", "speed", "length", "width"}
_OBSTACLE_KEYS = {"x", "y", "vx", "vy", "heading", "length", "width", "trajectory", "id"}
_LANE_KEYS = {"id", "center", "width", "speed_limit", "ends_after", "route_changes", "route_side"}
_WARM_KEYS = {"lane", "controls", "q1", "q2"}
_EXTRA_KEYS = ("config", "time", "meta")  # kept as they are (Scene.extra)
_TOP_KEYS = {"ego", "obstacles", "lanes", "ego_lane", "desired_speed", "dt", "horizon",
             "previous_controls", "previous_action", "warm_starts", "candidate_lanes", "stop_point", "drivable",
             "escape_lanes", *_EXTRA_KEYS}


def parse_snapshot(snapshot: dict[str, Any]) -> Scene:
    """Validate a snapshot dict and return a :class:`Scene`; malformed input raises :class:`SnapshotError`."""
    snapshot = _table(snapshot, "snapshot", _TOP_KEYS, required=("ego", "lanes", "ego_lane", "desired_speed"))
    ego = _ego(snapshot["ego"])
    horizon = snapshot.get("horizon")
    lo, hi = HORIZON_RANGE
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or not lo <= horizon <= hi):
        raise SnapshotError(f"snapshot horizon={horizon!r} must be an integer in {lo}..{hi} (planner steps)")
    dt = snapshot.get("dt")
    if dt is not None:
        dt = _bounded(snapshot, "dt", "snapshot", MAX_DT, positive=True)
    lanes = _lanes(snapshot["lanes"])
    ids = [lane.id for lane in lanes]
    ego_lane = _lane_id(snapshot["ego_lane"], "ego_lane")
    if ego_lane not in ids:
        raise SnapshotError(f"ego_lane={ego_lane!r} is not a lane id; lane ids: {ids}")
    obstacles = _obstacles(snapshot.get("obstacles", []), horizon)
    prev_u = snapshot.get("previous_controls")
    if prev_u is not None:
        prev_u = _controls(prev_u, "previous_controls")
    prev_a = snapshot.get("previous_action")
    if prev_a is not None:
        prev_a = _array(prev_a, "previous_action")
        if prev_a.shape != (2,):
            raise SnapshotError(f"previous_action has shape {prev_a.shape}; expected (2,) = [a, u2]")
    warm_starts = _warm_starts(snapshot.get("warm_starts", []), ids)
    candidate_lanes = _candidate_lanes(snapshot.get("candidate_lanes"), ids)
    stop_point = snapshot.get("stop_point")
    if stop_point is not None:
        stop_point = _array(stop_point, "stop_point")
        if stop_point.shape != (2,) or np.abs(stop_point).max() > MAX_COORDINATE:
            raise SnapshotError(f"stop_point has shape {stop_point.shape}; expected (2,) = [x, y] within "
                                f"{MAX_COORDINATE:g} m")
    escape_lanes = () if snapshot.get("escape_lanes") is None else _lanes(snapshot["escape_lanes"], "escape_lanes")
    shared = sorted({lane.id for lane in escape_lanes} & set(ids))
    if shared:
        raise SnapshotError(f"escape_lanes ids {shared} are lanes' ids too; lane ids: {ids}")
    drivable = snapshot.get("drivable")
    if drivable is not None:
        try:
            drivable = DrivableGrid.from_dict(drivable)
        except (KeyError, TypeError, ValueError, zlib.error, binascii.Error) as e:
            raise SnapshotError(f"drivable is not a drivable grid as to_snapshot writes one ({e!r}); leave it out to "
                                "take the lanes' strips as the road") from None
    return Scene(ego=ego, obstacles=obstacles, lanes=lanes, ego_lane=ego_lane,
                 desired_speed=_bounded(snapshot, "desired_speed", "snapshot", MAX_SPEED), dt=dt, horizon=horizon,
                 previous_controls=prev_u, previous_action=prev_a, warm_starts=warm_starts,
                 candidate_lanes=candidate_lanes, stop_point=stop_point, drivable=drivable, escape_lanes=escape_lanes,
                 extra={k: snapshot[k] for k in _EXTRA_KEYS if k in snapshot})


def _ego(raw: Any) -> EgoState:
    d = _table(raw, "ego", _EGO_KEYS)
    x, y = _position(d, "ego")
    return EgoState(x=x, y=y, heading=_bounded(d, "heading", "ego", MAX_COORDINATE),
                    speed=_bounded(d, "speed", "ego", MAX_SPEED), **_size(d, "ego"))


def _lanes(raw: Any, name: str = "lanes") -> tuple[Lane, ...]:
    entries = _tables(raw, name, _LANE_KEYS, ("id", "center"), non_empty=True)
    lanes = tuple(_lane(d, where) for where, d in entries)
    ids = [lane.id for lane in lanes]
    if len(set(ids)) != len(ids):
        raise SnapshotError(f"{name} ids must be unique; got {ids}")
    return lanes


def _lane(d: dict, where: str) -> Lane:
    center = _array(d["center"], f"{where}.center")
    if center.ndim != 2 or center.shape[1] != 2 or center.shape[0] < 2:
        raise SnapshotError(f"{where}.center has shape {center.shape}; expected (M >= 2, 2) [m]")
    if np.abs(center).max() > MAX_COORDINATE:
        raise SnapshotError(f"{where}.center has coordinates beyond {MAX_COORDINATE:g} m")
    if not np.any(np.hypot(*np.diff(center, axis=0).T) > 1e-6):
        raise SnapshotError(f"{where}.center has no two distinct points; a lane centre needs a length [m]")
    speed_limit, ends_after = d.get("speed_limit"), d.get("ends_after")
    return Lane(id=_lane_id(d["id"], f"{where}.id"), center=center,
                width=_bounded(d, "width", where, MAX_SIZE, DEFAULT_LANE_WIDTH, positive=True),
                speed_limit=None if speed_limit is None else _number(d, "speed_limit", where),
                ends_after=None if ends_after is None else _number(d, "ends_after", where),
                route_changes=_route_count(d, "route_changes", where, range(0, 100)),
                route_side=_route_count(d, "route_side", where, (-1, 0, 1)))


def _route_count(d: dict, key: str, where: str, allowed) -> int:
    value = d.get(key, 0)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) not in allowed:
        shown = f"{min(allowed)}..{max(allowed)}"
        raise SnapshotError(f"{where}.{key} is {value!r}; expected an integer in {shown}")
    return int(value)


def _obstacles(raw: Any, horizon: int | None) -> tuple[ObstacleState, ...]:
    return tuple(_obstacle(d, where, horizon) for where, d in _tables(raw, "obstacles", _OBSTACLE_KEYS))


def _obstacle(d: dict, where: str, horizon: int | None) -> ObstacleState:
    vx, vy = _bounded(d, "vx", where, MAX_SPEED, 0.0), _bounded(d, "vy", where, MAX_SPEED, 0.0)
    default_heading = math.atan2(vy, vx) if math.hypot(vx, vy) > 1e-6 else None
    if "heading" not in d and default_heading is None:
        raise SnapshotError(f"{where} has neither a heading nor a non-zero velocity to take it from")
    trajectory = None
    if "trajectory" in d:
        trajectory = _array(d["trajectory"], f"{where}.trajectory")
        if trajectory.ndim != 2 or trajectory.shape[1] != 3:
            raise SnapshotError(f"{where}.trajectory has shape {trajectory.shape}; expected (horizon+1, 3) "
                                "rows of [x, y, heading]")
        if horizon is not None and trajectory.shape[0] != horizon + 1:
            raise SnapshotError(f"{where}.trajectory has {trajectory.shape[0]} rows; expected horizon+1 = {horizon + 1}")
    x, y = _position(d, where)
    heading = _bounded(d, "heading", where, MAX_COORDINATE, default_heading)
    return ObstacleState(x=x, y=y, vx=vx, vy=vy, heading=heading, **_size(d, where), trajectory=trajectory)


def _warm_starts(raw: Any, lane_ids: list[int]) -> dict[int, WarmStart]:
    starts = {}
    for where, d in _tables(raw, "warm_starts", _WARM_KEYS, ("lane", "controls")):
        lane = _lane_id(d["lane"], f"{where}.lane")
        if lane not in lane_ids:
            raise SnapshotError(f"{where}.lane={lane} is not a lane id; lane ids: {lane_ids}")
        controls = _controls(d["controls"], f"{where}.controls")
        q1 = None if d.get("q1") is None else _number(d, "q1", where, positive=True)
        q2 = None if d.get("q2") is None else _number(d, "q2", where, positive=True)
        starts[lane] = WarmStart(controls, q1, q2)
    return starts


def _candidate_lanes(raw: Any, lane_ids: list[int]) -> tuple[int, ...] | None:
    if raw is None:
        return None
    if not isinstance(raw, list) or not raw:
        raise SnapshotError(f"candidate_lanes must be a non-empty list of lane ids; got {raw!r:.80}")
    lanes = tuple(_lane_id(v, f"candidate_lanes[{i}]") for i, v in enumerate(raw))
    unknown = [v for v in lanes if v not in lane_ids]
    if unknown:
        raise SnapshotError(f"candidate_lanes {unknown} are not lane ids; lane ids: {lane_ids}")
    return lanes


def to_snapshot(scene: Scene, config: PlannerConfig | None = None, plan: Plan | None = None,
                mode: Mode | None = None, **meta: Any) -> dict[str, Any]:
    """``scene`` as a snapshot dict (JSON-able), which :func:`parse_snapshot` reads back.

    Args:
        scene: the scene; its ``extra`` entries (``config``, ``time``, ``meta``) are written as they are.
        config: the planner config that solved the scene, written as ``config`` (in place of the scene's).
        plan, mode: what the step decided; ``meta`` then records the mode, the plan's lane, status and
            first control, and each candidate's lane, score, cost, status, worst violation and first control.
        meta: further ``meta`` entries (e.g. ``env_id``, ``seed``, ``step``).
    """
    snap: dict[str, Any] = {
        "ego": {k: float(getattr(scene.ego, k)) for k in ("x", "y", "heading", "speed", "length", "width")},
        "obstacles": [_obstacle_dict(ob) for ob in scene.obstacles],
        "lanes": [_lane_dict(lane) for lane in scene.lanes],
        "ego_lane": scene.ego_lane,
        "desired_speed": scene.desired_speed,
    }
    if scene.dt is not None:
        snap["dt"] = scene.dt
    if scene.horizon is not None:
        snap["horizon"] = scene.horizon
    if scene.previous_controls is not None:
        snap["previous_controls"] = scene.previous_controls.tolist()
    if scene.previous_action is not None:
        snap["previous_action"] = scene.previous_action.tolist()
    if scene.warm_starts:
        snap["warm_starts"] = [_warm_dict(lane, w) for lane, w in scene.warm_starts.items()]
    if scene.candidate_lanes is not None:
        snap["candidate_lanes"] = list(scene.candidate_lanes)
    if scene.stop_point is not None:
        snap["stop_point"] = np.asarray(scene.stop_point, dtype=float).tolist()
    if scene.drivable is not None:
        snap["drivable"] = scene.drivable.to_dict()
    if scene.escape_lanes:
        snap["escape_lanes"] = [_lane_dict(lane) for lane in scene.escape_lanes]
    snap.update(scene.extra)
    if config is not None:
        snap["config"] = config.to_dict()
    if plan is not None or meta:
        snap["meta"] = {**({} if plan is None else _plan_record(plan, mode)), **meta}
    return snap


def _plan_record(plan: Plan, mode: Mode | None) -> dict[str, Any]:
    """What a step decided, for a snapshot's ``meta`` (a replay compares its re-solves with it)."""
    return {
        "mode": None if mode is None else Mode(mode).value, "lane": plan.lane, "status": plan.status.value,
        "first_control": [float(plan.acceleration[0]), float(plan.steering[0])],
        "candidates": [{"lane": c.lane, "tier": c.tier, "score": float(c.score), "cost": float(c.result.cost),
                        "status": c.result.status.value, "max_violation": float(c.result.max_violation),
                        "first_control": c.result.controls[0].tolist(), **({"escape": True} if c.escape else {})}
                       for c in plan.candidates],
    }


def _obstacle_dict(ob: ObstacleState) -> dict[str, Any]:
    d: dict[str, Any] = {k: float(getattr(ob, k)) for k in ("x", "y", "vx", "vy", "heading", "length", "width")}
    if ob.trajectory is not None:
        d["trajectory"] = ob.trajectory.tolist()
    return d


def _warm_dict(lane: int, warm: WarmStart) -> dict[str, Any]:
    return {"lane": lane, "controls": np.asarray(warm.controls).tolist(), "q1": warm.q1, "q2": warm.q2}


def _lane_dict(lane: Lane) -> dict[str, Any]:
    d: dict[str, Any] = {"id": lane.id, "center": lane.center.tolist(), "width": lane.width}
    if lane.speed_limit is not None:
        d["speed_limit"] = lane.speed_limit
    if lane.ends_after is not None:
        d["ends_after"] = lane.ends_after
    if lane.route_changes or lane.route_side:
        d["route_changes"], d["route_side"] = lane.route_changes, lane.route_side
    return d


def _table(value: Any, where: str, allowed: set[str], required: tuple[str, ...] = ()) -> dict:
    """``value`` when it is a dict of ``allowed`` keys that has the ``required`` ones."""
    if not isinstance(value, dict):
        raise SnapshotError(f"{where} must be a dict; got {type(value).__name__}")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise SnapshotError(f"unknown key(s) {unknown} in {where}; allowed: {sorted(allowed)}")
    missing = [key for key in required if key not in value]
    if missing:
        raise SnapshotError(f"{where} is missing {_listing(missing)}; it needs {_listing(required)}")
    return value


def _listing(keys) -> str:
    """``'a'``, ``'a' and 'b'``, ``'a', 'b' and 'c'``."""
    names = [repr(k) for k in keys]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


def _tables(value: Any, name: str, allowed: set[str], required: tuple[str, ...] = (),
            non_empty: bool = False) -> Iterator[tuple[str, dict]]:
    """``(where, table)`` of each entry of the snapshot's list ``name`` (``value``), checked by :func:`_table`."""
    if not isinstance(value, list) or (non_empty and not value):
        raise SnapshotError(f"snapshot {name!r} must be a {'non-empty ' if non_empty else ''}list of dicts; "
                            f"got {value!r:.80}")
    for i, entry in enumerate(value):
        where = f"{name}[{i}]"
        yield where, _table(entry, where, allowed, required)


def _position(d: dict, where: str) -> tuple[float, float]:
    """A vehicle's ``x`` and ``y`` [m]."""
    return _bounded(d, "x", where, MAX_COORDINATE), _bounded(d, "y", where, MAX_COORDINATE)


def _size(d: dict, where: str) -> dict[str, float]:
    """A vehicle's ``length`` and ``width`` [m] (highway-env's by default)."""
    return {"length": _bounded(d, "length", where, MAX_SIZE, DEFAULT_LENGTH, positive=True),
            "width": _bounded(d, "width", where, MAX_SIZE, DEFAULT_WIDTH, positive=True)}


def _controls(value: Any, where: str) -> np.ndarray:
    """A control sequence ``(horizon, 2)``."""
    controls = _array(value, where)
    if controls.ndim != 2 or controls.shape[1] != 2:
        raise SnapshotError(f"{where} has shape {controls.shape}; expected (horizon, 2)")
    return controls


def _bounded(d: dict, key: str, where: str, limit: float, default: float | None = None,
             positive: bool = False) -> float:
    value = _number(d, key, where, default, positive)
    if abs(value) > limit:
        raise SnapshotError(f"{where}.{key}={value!r} is out of range; allowed: |{key}| <= {limit:g}")
    return value


def _number(d: dict, key: str, where: str, default: float | None = None, positive: bool = False) -> float:
    if key not in d or d[key] is None:
        if default is None:
            raise SnapshotError(f"{where} is missing the number {key!r}")
        return float(default)
    value = d[key]
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SnapshotError(f"{where}.{key} must be a number; got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise SnapshotError(f"{where}.{key}={value!r} must be finite")
    if positive and value <= 0:
        raise SnapshotError(f"{where}.{key}={value!r} must be positive")
    return value


def _array(value: Any, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SnapshotError(f"{where} must be a numeric array; got {value!r:.80}") from None
    if not np.all(np.isfinite(arr)):
        raise SnapshotError(f"{where} has non-finite values; all entries must be finite")
    return arr


def _lane_id(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SnapshotError(f"{where}={value!r} must be an integer lane id")
    return int(value)
