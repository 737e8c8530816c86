"""The action mapping between physical controls and highway-env's ``ContinuousAction``.

``ContinuousAction`` takes ``[acceleration, steering]`` in ``[-1, 1]^2`` and maps each linearly onto its
``acceleration_range`` [m/s^2] and ``steering_range`` [rad] (highway-env's ``lmap``), after clipping to
``[-1, 1]`` when its ``clip`` is on. The ranges are read from the env, never assumed.
"""

from __future__ import annotations

import numpy as np

from ..errors import EnvError


class ActionMap:
    """Linear map between physical controls and ``ContinuousAction``'s ``[-1, 1]^2`` (highway-env's ``lmap``)."""

    def __init__(self, acceleration_range, steering_range) -> None:
        self.acc = tuple(map(float, acceleration_range))
        self.steer = tuple(map(float, steering_range))

    @classmethod
    def from_env(cls, env) -> "ActionMap":
        from highway_env.envs.common.action import ContinuousAction

        action_type = env.unwrapped.action_type
        if not isinstance(action_type, ContinuousAction) or not (action_type.lateral and action_type.longitudinal):
            raise EnvError(f"the env's action type is {type(action_type).__name__}; the agent needs a "
                           "ContinuousAction with longitudinal and lateral control (use cilqr_agent.make_env)")
        return cls(action_type.acceleration_range, action_type.steering_range)

    def to_action(self, acceleration: float, steering: float) -> np.ndarray:
        """``[a, delta]`` [m/s^2, rad] -> action in ``[-1, 1]^2`` (float32), clipped; a non-finite value
        becomes a zero control (or the nearest value of its range when 0 is outside it)."""
        physical = np.array([acceleration, steering], dtype=np.float64)
        physical = np.where(np.isfinite(physical), physical, 0.0)
        raw = np.array([_normalise(physical[0], self.acc), _normalise(physical[1], self.steer)])
        return np.clip(raw, -1.0, 1.0).astype(np.float32)

    def to_controls(self, action) -> np.ndarray:
        """Action in ``[-1, 1]^2`` -> ``[a, delta]`` as highway-env applies it (clipped first)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return np.array([_denormalise(a[0], self.acc), _denormalise(a[1], self.steer)])


def _normalise(value: float, bounds) -> float:
    lo, hi = bounds
    return 2.0 * (value - lo) / (hi - lo) - 1.0


def _denormalise(value: float, bounds) -> float:
    lo, hi = bounds
    return lo + (value + 1.0) * (hi - lo) / 2.0
