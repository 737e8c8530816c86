"""Scene types: everything one planning step sees, world frame, SI units, angles in radians.

A :class:`Scene` is what the planner solves; :mod:`cilqr_agent.planning.snapshot` is its file format
(a plain JSON-able dict: :func:`~cilqr_agent.planning.snapshot.parse_snapshot` reads and validates one,
:func:`~cilqr_agent.planning.snapshot.to_snapshot` writes one) and :mod:`cilqr_agent.agent.observation`
builds scenes from the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.drivable import DrivableGrid
from ..errors import SnapshotError

DEFAULT_LENGTH = 5.0  # highway-env's Vehicle.LENGTH [m]
DEFAULT_WIDTH = 2.0   # highway-env's Vehicle.WIDTH [m]


@dataclass(frozen=True)
class EgoState:
    x: float        # [m]
    y: float        # [m]
    heading: float  # [rad]
    speed: float    # [m/s]
    length: float = DEFAULT_LENGTH  # [m]
    width: float = DEFAULT_WIDTH    # [m]

    @property
    def state(self) -> np.ndarray:
        """The solver's state ``[px, py, v, theta]``."""
        return np.array([self.x, self.y, self.speed, self.heading])


@dataclass(frozen=True)
class ObstacleState:
    x: float        # [m]
    y: float        # [m]
    vx: float       # [m/s]
    vy: float       # [m/s]
    heading: float  # [rad]
    length: float = DEFAULT_LENGTH  # [m]
    width: float = DEFAULT_WIDTH    # [m]
    trajectory: np.ndarray | None = None  # (N+1, 3) predicted [x, y, heading], or None

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)


@dataclass(frozen=True)
class Lane:
    id: int
    center: np.ndarray  # (M, 2) centre polyline [m]
    width: float        # [m]
    speed_limit: float | None = None  # [m/s]
    ends_after: float | None = None   # the lane ends this far ahead of the ego [m]; None: it goes on
    route_changes: int = 0            # lane changes the ego's route still needs from this lane (0: none, no route)
    route_side: int = 0               # the side of the next one: +1 towards higher lane ids, -1 lower, 0 not here


@dataclass(frozen=True)
class WarmStart:
    """What a lane's solve starts from: controls ``(N, 2)`` and the barrier's ``q1`` and ``q2`` (None: the config's)."""

    controls: np.ndarray
    q1: float | None = None
    q2: float | None = None


@dataclass(frozen=True)
class Scene:
    """One planning step's input: the ego, the obstacles, the lanes across the road and the targets."""

    ego: EgoState
    obstacles: tuple[ObstacleState, ...]
    lanes: tuple[Lane, ...]
    ego_lane: int
    desired_speed: float
    dt: float | None = None
    horizon: int | None = None
    previous_controls: np.ndarray | None = None
    previous_action: np.ndarray | None = None
    warm_starts: dict[int, WarmStart] = field(default_factory=dict)  # lane id -> its own start
    candidate_lanes: tuple[int, ...] | None = None                   # lane ids to solve; None: the planner's
    yield_point: np.ndarray | None = None  # (2,) where the ego's lane enters a junction without priority [m]
    stop_point: np.ndarray | None = None   # (2,) a stop line on the ego's lane [m]: its plans stop before it
    drivable: DrivableGrid | None = None   # the road's area around the ego; None: the lanes' strips are the road
    escape_lanes: tuple[Lane, ...] = ()    # lanes beside the road that are road only at the vehicle's limits (the
                                           # emergency tier's): two-way-v0's road back, no lane to overtake in
    extra: dict[str, Any] = field(default_factory=dict)

    def lane_position(self, lane_id: int) -> int:
        """Index of lane ``lane_id`` in ``lanes`` (the order across the road)."""
        for i, lane in enumerate(self.lanes):
            if lane.id == lane_id:
                return i
        raise SnapshotError(f"lane id {lane_id!r} is not among the scene's lanes {[l.id for l in self.lanes]}")
