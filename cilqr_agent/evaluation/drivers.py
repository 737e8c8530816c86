"""What can drive the ego in an episode: the CILQR policy and the baselines it is compared with.

* ``cilqr``: :class:`~cilqr_agent.agent.policy.CILQRPolicy`, the planner of this package.
* ``idm``: highway-env's own IDM (longitudinal) + MOBIL (lane changes) driver, an ``IDMVehicle`` put in
  the ego's place after the reset (``IDMVehicle.create_from`` fails for the continuous ego); it aims for
  the same desired speed as the CILQR agent (the lane's speed limit by default) and, where the env gives the
  ego a destination, drives the route there, as the env's own ego would under its discrete actions (without
  one, highway-env's drivers take a random way at each junction, and an intersection's arrival counts any
  exit). The action passed to ``env.step`` is then ignored.
* ``constant``: a fixed physical control, by default zero acceleration and straight wheels.

Each driver gives the action to send and, after the step, the ``[acceleration, steering]`` the simulator
applied; only the CILQR driver has planner records (mode, status, timings).
"""

from __future__ import annotations

import numpy as np

from ..config import PlannerConfig, as_config
from ..errors import ConfigError
from ..agent.observation import desired_speed
from ..agent.actions import ActionMap
from ..agent.policy import CILQRPolicy
from ..agent.route import destination

POLICIES = ("cilqr", "idm", "constant")


class CILQRDriver:
    """The CILQR policy (it plans: mode, status and timings are recorded)."""

    name = "cilqr"
    plans = True

    def __init__(self, env, config: PlannerConfig | dict | str | None = None) -> None:
        self.policy = CILQRPolicy(env, config)
        self.config = self.policy.config

    def start(self, env) -> None:
        self.policy.reset()

    def act(self, obs) -> np.ndarray:
        return self.policy(obs)

    def applied_controls(self, env, action) -> np.ndarray:
        return self.policy.action_map.to_controls(action)


class IDMDriver:
    """highway-env's IDM/MOBIL driver in the ego's place."""

    name = "idm"
    plans = False

    def __init__(self, env, config: PlannerConfig | dict | str | None = None) -> None:
        self.config = as_config(config)
        self.action_map = ActionMap.from_env(env)

    def start(self, env) -> None:
        from highway_env.vehicle.behavior import IDMVehicle

        base = env.unwrapped
        ego = base.vehicle
        lane = ego.lane if ego.lane is not None else base.road.network.get_lane(ego.lane_index)
        idm = IDMVehicle(base.road, np.array(ego.position, dtype=float), ego.heading, ego.speed,
                         target_lane_index=ego.lane_index,
                         target_speed=desired_speed(self.config.behaviour, getattr(lane, "speed_limit", None)))
        goal = destination(base)
        if goal is not None:
            idm.plan_route_to(goal)  # the agent's destination (the env's ego gets it under discrete actions)
        vehicles = base.road.vehicles
        vehicles[vehicles.index(ego)] = idm
        base.controlled_vehicles = [idm]

    def act(self, obs) -> np.ndarray:
        return np.zeros(2, dtype=np.float32)  # ignored: the IDMVehicle decides inside env.step

    def applied_controls(self, env, action) -> np.ndarray:
        ego_action = env.unwrapped.vehicle.action
        return np.array([ego_action.get("acceleration", 0.0), ego_action.get("steering", 0.0)], dtype=float)


class ConstantDriver:
    """A fixed ``[acceleration, steering]`` [m/s^2, rad] (default: hold speed and heading)."""

    name = "constant"
    plans = False

    def __init__(self, env, config: PlannerConfig | dict | str | None = None,
                 controls: tuple[float, float] = (0.0, 0.0)) -> None:
        self.config = as_config(config)
        self.action_map = ActionMap.from_env(env)
        self.controls = tuple(float(c) for c in controls)
        self._action = self.action_map.to_action(*self.controls)

    def start(self, env) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        return self._action.copy()

    def applied_controls(self, env, action) -> np.ndarray:
        return self.action_map.to_controls(action)


def make_driver(name: str, env, config: PlannerConfig | dict | str | None = None,
                constant_controls: tuple[float, float] = (0.0, 0.0)):
    """The driver called ``name`` (one of :data:`POLICIES`) for ``env``."""
    if name == "cilqr":
        return CILQRDriver(env, config)
    if name == "idm":
        return IDMDriver(env, config)
    if name == "constant":
        return ConstantDriver(env, config, constant_controls)
    raise ConfigError(f"unknown policy {name!r}; allowed: {', '.join(POLICIES)}")
