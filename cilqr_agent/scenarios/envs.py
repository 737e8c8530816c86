"""The paper's case studies as gymnasium environments, built from highway-env's road and vehicle classes.

    >>> import gymnasium as gym, cilqr_agent
    >>> env = gym.make("cilqr-lane-change-v0")          # or cilqr_agent.make_env(...) with a preset of envs/
    >>> obs, info = env.reset(seed=0)

* ``cilqr-static-obstacle-v0``: a straight multi-lane road with a stopped vehicle in the ego's lane and
  traffic in the next lane, through which the ego must find a gap (``obstacle_speed > 0`` turns the stopped
  vehicle into a slow one to overtake: the paper's "overtake the front vehicle safely").
* ``cilqr-lane-change-v0`` (the paper's Case 2): the ego is to change into the target lane, where a vehicle
  drives beside it (the dangerous case), and then follow the front vehicle of that lane (adaptive cruise).
  The lane change is a command to the driver: the planner's ``behaviour.target_lane``.
* ``cilqr-curve-stop-v0`` (the situation of the paper's Fig. 2): a two-lane curve of circular arcs with a
  slower vehicle ahead and a stop line on the curve that the ego must stop before. The stop line is a row of
  static objects across every lane (highway-env has no stop lines); the agent sees them as stopped objects.

Every scenario is seeded: the reset seed jitters the other vehicles' positions and speeds (``position_noise``,
``speed_noise``; zero noise gives the nominal layout). The defaults already give the agent's observation and
action (``Kinematics`` absolute SI features, ``ContinuousAction``), so ``gym.make(id)`` works alone;
:func:`cilqr_agent.make_env` works too. Other vehicles are highway-env ``IDMVehicle`` s that keep their lane.
"""

from __future__ import annotations

import copy
import math

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from ..agent.environment import AGENT_ACTION, AGENT_OBSERVATION, AGENT_POLICY_FREQUENCY

LANE_WIDTH = StraightLane.DEFAULT_WIDTH  # [m]
STOP_LINE_DEPTH = 0.5  # [m] along the lane: the objects that make the stop line are thin


class ScenarioEnv(AbstractEnv):
    """Common ground: the agent's spaces, a speed reward, termination on collision or leaving the road."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "observation": copy.deepcopy(AGENT_OBSERVATION),
            "action": copy.deepcopy(AGENT_ACTION),
            "simulation_frequency": 15,        # [Hz]
            "policy_frequency": AGENT_POLICY_FREQUENCY,  # [Hz]
            "duration": 20.0,                  # [s]
            "lanes_count": 2,
            "speed_limit": 25.0,               # [m/s] of every lane: the agent's desired speed by default
            "ego_speed": 20.0,                 # [m/s]
            "position_noise": 1.0,             # [m] std of the seeded jitter of other vehicles' positions
            "speed_noise": 0.5,                # [m/s] std of the seeded jitter of their speeds
            "reward_speed_range": [10.0, 30.0],  # [m/s] the speed reward's 0 and 1
            "offroad_terminal": True,
            "neighbour_vehicles_connected_lanes": True,  # IDM sees across road segments (the curve)
            "screen_width": 900,
            "screen_height": 300,
        })
        return config

    def _reward(self, action) -> float:
        if self.vehicle.crashed or not self.vehicle.on_road:
            return 0.0
        lo, hi = self.config["reward_speed_range"]
        return float(np.clip((self.vehicle.speed - lo) / (hi - lo), 0.0, 1.0))

    def _rewards(self, action) -> dict[str, float]:
        return {"speed": self._reward(action)}

    def named_vehicles(self) -> dict:
        """The scenario's vehicles by role (``{"beside": vehicle, ...}``), for reports and tests."""
        return {}

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or (self.config["offroad_terminal"] and not self.vehicle.on_road))

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"])

    # --- building blocks -------------------------------------------------------------------------

    def _new_road(self, network: RoadNetwork) -> None:
        self.road = Road(network=network, np_random=self.np_random, record_history=self.config["show_trajectories"],
                         neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"])

    def _straight_road_and_ego(self, start: float = 50.0) -> float:
        """A straight road of ``lanes_count`` lanes and ``road_length``, the ego ``start`` [m] along its
        ``ego_lane`` at ``ego_speed``; returns ``start``, where the other vehicles' positions count from."""
        c = self.config
        self._new_road(RoadNetwork.straight_road_network(c["lanes_count"], start=0.0, length=c["road_length"],
                                                         speed_limit=c["speed_limit"]))
        self._add_ego(("0", "1", c["ego_lane"]), start, c["ego_speed"])
        return start

    def _add_ego(self, lane_index, s: float, speed: float) -> Vehicle:
        lane = self.road.network.get_lane(lane_index)
        ego = self.action_type.vehicle_class(self.road, lane.position(s, 0.0), lane.heading_at(s), speed)
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)
        return ego

    def _add_idm(self, lane_index, s: float, speed: float, *, jitter: bool = True) -> IDMVehicle:
        """An IDM vehicle keeping its lane at ``speed`` (its target), jittered by the seed."""
        if jitter:
            s += self.config["position_noise"] * float(self.np_random.normal())
            speed = max(0.0, speed + self.config["speed_noise"] * float(self.np_random.normal()))
        lane = self.road.network.get_lane(lane_index)
        vehicle = IDMVehicle(self.road, lane.position(s, 0.0), lane.heading_at(s), speed, target_lane_index=lane_index,
                             target_speed=speed, enable_lane_change=False)
        self.road.vehicles.append(vehicle)
        return vehicle

    def _add_stopped(self, lane_index, s: float) -> Vehicle:
        """A stopped vehicle (it never moves: a plain ``Vehicle`` with no action)."""
        lane = self.road.network.get_lane(lane_index)
        vehicle = Vehicle(self.road, lane.position(s, 0.0), lane.heading_at(s), 0.0)
        self.road.vehicles.append(vehicle)
        return vehicle


class StaticObstacleEnv(ScenarioEnv):
    """A stopped vehicle in the ego's lane, traffic in the next lane (``traffic_lane``)."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "duration": 15.0,
            "lanes_count": 2,
            "ego_lane": 1,
            "ego_speed": 20.0,
            "obstacle_distance": 90.0,   # [m] ahead of the ego, in the ego's lane
            "obstacle_speed": 0.0,       # [m/s] 0: stopped
            "traffic_lane": 0,
            "traffic_positions": [-25.0, 20.0, 75.0],  # [m] along the road, relative to the ego
            "traffic_speed": 18.0,       # [m/s]
            "road_length": 1000.0,       # [m]
        })
        return config

    def _reset(self) -> None:
        c = self.config
        s0 = self._straight_road_and_ego()
        for offset in c["traffic_positions"]:
            self._add_idm(("0", "1", c["traffic_lane"]), s0 + offset, c["traffic_speed"])
        obstacle_lane = ("0", "1", c["ego_lane"])
        if c["obstacle_speed"] > 0:
            self.obstacle = self._add_idm(obstacle_lane, s0 + c["obstacle_distance"], c["obstacle_speed"], jitter=False)
        else:
            self.obstacle = self._add_stopped(obstacle_lane, s0 + c["obstacle_distance"])

    def named_vehicles(self) -> dict:
        return {"obstacle": self.obstacle}


class LaneChangeEnv(ScenarioEnv):
    """The paper's Case 2: change into ``target_lane`` past the vehicle beside, then follow its front vehicle."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "duration": 25.0,
            "lanes_count": 2,
            "ego_lane": 0,
            "target_lane": 1,            # the planner is told this through behaviour.target_lane
            "ego_speed": 20.0,
            "beside_offset": 0.0,        # [m] of the vehicle beside the ego in the target lane (0: level)
            "beside_speed": 20.0,        # [m/s]
            "front_distance": 80.0,      # [m] ahead of the ego, in the target lane
            "front_speed": 15.0,         # [m/s] slower: the ego ends up following
            "road_length": 1500.0,       # [m]
        })
        return config

    def _reset(self) -> None:
        c = self.config
        s0 = self._straight_road_and_ego()
        target = ("0", "1", c["target_lane"])
        self.beside = self._add_idm(target, s0 + c["beside_offset"], c["beside_speed"])
        self.front = self._add_idm(target, s0 + c["front_distance"], c["front_speed"])

    def named_vehicles(self) -> dict:
        return {"beside": self.beside, "front": self.front}


class CurveStopEnv(ScenarioEnv):
    """A two-lane curve of circular arcs (straight, arc, straight), a slower vehicle ahead, a stop line on the arc."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "duration": 20.0,
            "lanes_count": 2,
            "speed_limit": 15.0,
            "ego_lane": 0,
            "ego_speed": 12.0,
            "lead_in": 60.0,             # [m] straight before the arc
            "radius": 60.0,              # [m] of the outer lane's arc (lane 0); inner lanes 4 m less each
            "arc_angle": 90.0,           # [deg]
            "exit_length": 200.0,        # [m] straight after the arc
            "ego_position": 5.0,         # [m] along the straight lead-in
            "slow_vehicle": True,        # False: the curve and the stop line alone (the paper's Fig. 2)
            "slow_distance": 30.0,       # [m] ahead of the ego, in the ego's lane
            "slow_speed": 6.0,           # [m/s]
            "stop_line_angle": 55.0,     # [deg] into the arc, measured at its centre
        })
        return config

    def _reset(self) -> None:
        c = self.config
        self._new_road(self._curve_network())
        self._add_ego(("a", "b", c["ego_lane"]), c["ego_position"], c["ego_speed"])
        self.slow = None
        if c["slow_vehicle"]:
            self.slow = self._add_idm(("a", "b", c["ego_lane"]), c["ego_position"] + c["slow_distance"], c["slow_speed"])
        self.stop_line = []
        angle = math.radians(c["stop_line_angle"])
        for i in range(c["lanes_count"]):
            lane = self.road.network.get_lane(("b", "c", i))
            s = lane.radius * angle
            line = Obstacle(self.road, lane.position(s, 0.0), lane.heading_at(s))
            line.LENGTH, line.WIDTH = STOP_LINE_DEPTH, lane.width_at(s)
            line.diagonal = math.hypot(line.LENGTH, line.WIDTH)
            self.road.objects.append(line)
            self.stop_line.append(line)

    def named_vehicles(self) -> dict:
        return {"slow": self.slow} if self.slow is not None else {}

    @property
    def stop_line_segments(self) -> np.ndarray:
        """``(lanes, 2, 2)`` the stop line across each lane: its two ends [m]."""
        ends = []
        for line in self.stop_line:
            across = np.array([-math.sin(line.heading), math.cos(line.heading)]) * line.WIDTH / 2
            ends.append([line.position - across, line.position + across])
        return np.array(ends)

    @property
    def stop_line_position(self) -> np.ndarray:
        """``(lanes, 2)`` centres of the stop line's objects, one per lane [m]."""
        return np.array([o.position for o in self.stop_line])

    def _curve_network(self) -> RoadNetwork:
        c = self.config
        net = RoadNetwork()
        n, L0, R0 = c["lanes_count"], c["lead_in"], c["radius"]
        phi = math.radians(c["arc_angle"])
        center = np.array([L0, R0])  # the arc turns towards +y (clockwise in highway-env's drawing)
        for i in range(n):
            lines = (LineType.CONTINUOUS_LINE if i == 0 else LineType.NONE,
                     LineType.CONTINUOUS_LINE if i == n - 1 else LineType.STRIPED)
            y = i * LANE_WIDTH
            radius = R0 - y
            net.add_lane("a", "b", StraightLane([0.0, y], [L0, y], line_types=lines, speed_limit=c["speed_limit"]))
            net.add_lane("b", "c", CircularLane(center, radius, -math.pi / 2, -math.pi / 2 + phi, clockwise=True,
                                                line_types=lines, speed_limit=c["speed_limit"]))
            end = center + radius * np.array([math.cos(-math.pi / 2 + phi), math.sin(-math.pi / 2 + phi)])
            heading = phi
            exit_end = end + c["exit_length"] * np.array([math.cos(heading), math.sin(heading)])
            net.add_lane("c", "d", StraightLane(end, exit_end, line_types=lines, speed_limit=c["speed_limit"]))
        return net
