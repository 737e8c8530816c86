"""Predicting the other vehicles over the horizon.

Obstacle ``j`` at step ``k`` sits at its predicted pose at time ``k dt``. An obstacle's own ``trajectory``
(a snapshot's, or the agent's lane-following prediction) wins; otherwise the obstacle is predicted at
constant velocity (the paper's baseline).
"""

from __future__ import annotations

import numpy as np

from ..errors import SnapshotError
from .scene import ObstacleState


def constant_velocity(obstacle: ObstacleState, horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(N+1, 2)`` [m] and headings ``(N+1,)`` [rad] at constant velocity."""
    t = dt * np.arange(horizon + 1)
    centers = np.column_stack([obstacle.x + obstacle.vx * t, obstacle.y + obstacle.vy * t])
    return centers, np.full(horizon + 1, obstacle.heading)


def predict_obstacles(obstacles, horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(N+1, J, 2)`` and headings ``(N+1, J)`` of every obstacle."""
    J = len(obstacles)
    centers = np.zeros((horizon + 1, J, 2))
    headings = np.zeros((horizon + 1, J))
    for j, ob in enumerate(obstacles):
        if ob.trajectory is not None:
            traj = ob.trajectory
            if traj.shape[0] != horizon + 1:
                raise SnapshotError(f"obstacles[{j}] has a trajectory of {traj.shape[0]} rows; the horizon needs "
                                 f"{horizon + 1}")
            centers[:, j], headings[:, j] = traj[:, :2], traj[:, 2]
        else:
            centers[:, j], headings[:, j] = constant_velocity(ob, horizon, dt)
    return centers, headings
