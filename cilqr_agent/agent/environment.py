"""Making highway-env environments that the agent can drive: :func:`make_env`.

The agent needs, each against a default of highway-env's:

* a ``Kinematics`` observation with absolute, un-normalised SI features (``normalize`` would scale
  them and clip the ego's own x), heading as ``cos_h`` / ``sin_h`` (static obstacles report a NaN
  heading), ``see_behind`` (otherwise the vehicles more than 10 m behind are left out, which a lane
  change must see) and enough vehicles;
* ``ContinuousAction`` with both acceleration and steering, and a ``speed_range`` that forbids
  reversing (the simulator's speed limits are soft, +-40 m/s: full braking would drive backwards);
* a policy frequency that divides the simulation frequency (each ``env.step`` runs
  ``int(simulation // policy)`` sub-steps with the action held: a policy faster than the simulation
  silently runs none).

Several envs compute rewards that assume the discrete meta-actions and the ``MDPVehicle`` ego
(merge-v0 and roundabout-v0 test ``action in [0, 2]``; two-way-v0 and u-turn-v0 read
``vehicle.target_speeds``). :func:`make_env` makes the env from a subclass of its class so that the reward code sees the
discrete action equivalent to what the ego did (``1`` = IDLE, ``0`` / ``2`` when its lane changed to
the left / right) and the ego carries the attributes the code reads. Traffic and termination are not
touched.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import gymnasium as gym
import numpy as np

from ..config import EGO_SPEED_RANGE
from ..errors import EnvError

REQUIRED_FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")

AGENT_OBSERVATION = {
    "type": "Kinematics",
    "features": list(REQUIRED_FEATURES),
    "vehicles_count": 20,
    "absolute": True,
    "normalize": False,
    "clip": False,
    "see_behind": True,
    "order": "sorted",
}
AGENT_ACTION = {
    "type": "ContinuousAction",
    "acceleration_range": [-5.0, 5.0],       # [m/s^2] highway-env's default
    "steering_range": [-math.pi / 4, math.pi / 4],  # [rad] highway-env's default
    "speed_range": list(EGO_SPEED_RANGE),    # [m/s] no reversing
    "longitudinal": True,
    "lateral": True,
    "clip": True,
    "dynamical": False,
}
AGENT_POLICY_FREQUENCY = 5  # [Hz] the env keeps its own simulation frequency (15 Hz, or 5 Hz in *-fast)

# [s] The episode duration of envs whose config has no ``duration`` of their own (two-way, merge, merge-generic):
# long enough to overtake on two-way-v0. make_env enforces it with gymnasium's TimeLimit, in place of the step
# limits highway-env registers, which count steps at the env's default policy frequency and so end two-way-v0
# (15 steps at 1 Hz) after 3 s at the agent's 5 Hz. A registered limit of at least MIN_REGISTERED_DURATION_S at
# the env's own frequency is the env's duration instead: lane-keeping-v0's 200 steps at 10 Hz, 20 s, whose road
# ends after 500 m (in 40 s both drivers drove off its end). A user's ``duration`` [s] in the env config is
# accepted for every env and replaces both.
DEFAULT_EPISODE_DURATION_S = 40.0
MIN_REGISTERED_DURATION_S = 20.0  # [s] two-way-v0's 15 s are too short for an overtake; lane-keeping-v0's 20 s are not

# Goal-conditioned parking: no lanes to follow, the task is a pose on an open lot.
_GOAL_CONDITIONED_HINT = (
    "is goal-conditioned parking (a GoalEnv: reach a parking spot's pose on an open lot, with no lanes to follow), "
    "while the CILQR agent follows lane centre lines on a road network; drive a road env instead, e.g. "
    "'highway-v0', 'merge-v0', 'roundabout-v0', 'racetrack-v0', or use a goal-conditioned learner (e.g. "
    "Stable-Baselines3 HER) for parking")


def agent_env_config(user: dict[str, Any] | None = None) -> dict[str, Any]:
    """Our settings with the user's on top: the ``observation`` and ``action`` tables are merged key by key."""
    config: dict[str, Any] = {"observation": dict(AGENT_OBSERVATION), "action": dict(AGENT_ACTION),
                              "policy_frequency": AGENT_POLICY_FREQUENCY}
    for key, value in (user or {}).items():
        if key in ("observation", "action"):
            if not isinstance(value, dict):
                example = "{'vehicles_count': 15}" if key == "observation" else "{'speed_range': [0, 30]}"
                raise EnvError(f"env config {key}={value!r} must be a dict of {config[key]['type']} settings, "
                               f"e.g. {example}")
            if value.get("type", config[key]["type"]) != config[key]["type"]:
                raise EnvError(f"env config {key}.type={value['type']!r} cannot be driven by the agent; "
                               f"allowed: {config[key]['type']!r}")
            config[key].update(copy.deepcopy(value))
        else:
            config[key] = copy.deepcopy(value)
    return config


def validate_env_config(config: dict[str, Any], defaults: dict[str, Any], env_id: str) -> None:
    """Raise :class:`EnvError` for unknown keys, a bad frequency pair, or settings the agent cannot read.

    ``config`` is the merged config that goes on top of the env's ``defaults``.
    """
    unknown = sorted(set(config) - set(defaults) - {"duration"})
    if unknown:
        raise EnvError(f"unknown env config key(s) {unknown} for {env_id!r}; known keys: {sorted(defaults)}")
    sim = config.get("simulation_frequency", defaults.get("simulation_frequency"))
    pol = config.get("policy_frequency", defaults.get("policy_frequency"))
    for name, value in (("simulation_frequency", sim), ("policy_frequency", pol)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise EnvError(f"env config {name}={value!r} must be a positive number [Hz]")
    substeps_per_step(sim, pol)
    duration = config.get("duration", defaults.get("duration"))
    if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float))
                                 or not duration > 0):
        raise EnvError(f"env config duration={duration!r} must be a positive number [s]")
    _check_table_keys(config)
    obs = config["observation"]
    missing = [f for f in REQUIRED_FEATURES if f not in obs.get("features", [])]
    if missing:
        raise EnvError(f"env config observation.features lacks {missing}; the agent needs {list(REQUIRED_FEATURES)}")
    for key, needed in (("absolute", True), ("normalize", False)):
        if obs.get(key) != needed:
            raise EnvError(f"env config observation.{key}={obs.get(key)!r}; the agent needs {needed!r} (SI units, "
                           "world frame)")
    if not (isinstance(obs.get("vehicles_count"), int) and obs["vehicles_count"] >= 1):
        raise EnvError(f"env config observation.vehicles_count={obs.get('vehicles_count')!r} must be an integer >= 1")
    act = config["action"]
    if not (act.get("longitudinal", True) and act.get("lateral", True)):
        raise EnvError("env config action needs longitudinal=True and lateral=True: the agent sends "
                       "[acceleration, steering]")
    if act.get("dynamical", False):
        raise EnvError("env config action.dynamical=True is not supported: the planner's model is the "
                       "kinematic ego of highway-env (dynamical=False)")
    speed_range = act.get("speed_range")
    if speed_range is not None and not (len(speed_range) == 2 and speed_range[0] < speed_range[1]):
        raise EnvError(f"env config action.speed_range={speed_range!r} must be [low, high] with low < high [m/s]")


def _check_table_keys(config: dict[str, Any]) -> None:
    """Misspelt keys inside the observation / action tables: highway-env would drop them silently."""
    import inspect

    from highway_env.envs.common.action import ContinuousAction
    from highway_env.envs.common.observation import KinematicObservation

    for key, cls in (("observation", KinematicObservation), ("action", ContinuousAction)):
        params = set(inspect.signature(cls.__init__).parameters) - {"self", "env", "kwargs"}
        unknown = sorted(set(config[key]) - params - {"type"})
        if unknown:
            raise EnvError(f"unknown key(s) {unknown} in env config {key!r} ({cls.__name__}); allowed: "
                           f"{sorted(params | {'type'})}")


def make_env(env_id: str, config: dict[str, Any] | None = None, render_mode: str | None = None,
             **make_kwargs: Any) -> gym.Env:
    """``gymnasium.make(env_id)`` with the settings the agent needs, the user's ``config`` on top.

    Works for any highway-env id with lanes, including merge, roundabout, two-way and u-turn
    (whose reward code is patched for continuous actions) and lane-keeping (whose constructor takes no
    ``render_mode``), and for env ids others register with gymnasium, as long as the env takes
    highway-env's ``config`` dict. Goal-conditioned parking (parking-v0 and its variants) has no lanes
    and raises :class:`EnvError`.

    Episodes last the env's ``duration`` [s] (its own, or the user's); an env without one gets its registered
    step limit at its own policy frequency where that is at least :data:`MIN_REGISTERED_DURATION_S`
    (lane-keeping: 20 s), else :data:`DEFAULT_EPISODE_DURATION_S` (two-way, merge), enforced by a ``TimeLimit``
    in steps of the agent's policy period.

    Example:
        >>> env = make_env("highway-fast-v0", {"vehicles_count": 5})
        >>> obs, info = env.reset(seed=0)
    """
    import highway_env  # noqa: F401  (registers the highway-env ids)

    if not isinstance(env_id, str):
        raise EnvError(f"env_id must be a string such as 'highway-v0'; got {env_id!r}")
    module, _, name = env_id.rpartition(":")
    if module:  # gymnasium's "module:env-id": importing the module registers the id (in any worker process)
        import importlib

        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            raise EnvError(f"env id {env_id!r}: cannot import {module!r} ({exc}), the module that should register "
                           f"{name!r}; is it on the Python path?") from None
    try:
        spec = gym.spec(name)
    except gym.error.Error as exc:
        raise EnvError(f"env id {env_id!r} is not registered with gymnasium ({exc}); highway-env ids include "
                       "'highway-v0', 'highway-fast-v0', 'merge-v0', 'racetrack-v0'") from None
    if config is not None and not isinstance(config, dict):
        raise EnvError(f"env config must be a dict; got {type(config).__name__}")
    env_class = _entry_point_class(spec)
    if not hasattr(env_class, "default_config"):
        raise EnvError(f"env {env_id!r} ({env_class.__name__}) is not a highway-env environment "
                       "(no default_config); the agent reads highway-env's road network")
    if _is_goal_conditioned(env_class):
        raise EnvError(f"env {env_id!r} ({env_class.__name__}) {_GOAL_CONDITIONED_HINT}")
    merged = agent_env_config(config)
    defaults = env_class.default_config()
    validate_env_config(merged, defaults, env_id)
    if _mutates_vehicle_class(env_class):
        merged["other_vehicles_type"] = own_vehicle_class_path(
            merged.get("other_vehicles_type", defaults["other_vehicles_type"]))
    if "spawn_probability" in defaults:
        merged["spawn_probability"] = spawn_probability_per_step(
            merged.get("spawn_probability", defaults["spawn_probability"]), defaults["policy_frequency"],
            merged.get("policy_frequency", defaults["policy_frequency"]))
    own_duration = "duration" in defaults and defaults["duration"] is not None
    if not own_duration or spec.max_episode_steps is not None:
        # The registered step limit counts the env's default policy steps; ours are AGENT_POLICY_FREQUENCY's.
        registered = spec.max_episode_steps / defaults["policy_frequency"] if spec.max_episode_steps else 0.0
        default = registered if registered >= MIN_REGISTERED_DURATION_S else DEFAULT_EPISODE_DURATION_S
        duration = float(merged.setdefault("duration", default) if not own_duration
                         else merged.get("duration", defaults["duration"]))
        policy_frequency = merged.get("policy_frequency", defaults["policy_frequency"])
        make_kwargs.setdefault("max_episode_steps", max(1, math.ceil(duration * policy_frequency - 1e-9)))
    patched_spec = dataclasses.replace(spec, entry_point=agent_env_class(env_class))
    return gym.make(patched_spec, config=merged, render_mode=render_mode, **make_kwargs)


def spawn_probability_per_step(probability: float, env_frequency: float, policy_frequency: float) -> float:
    """The chance per policy step that gives the traffic the arrival rate an env's ``spawn_probability`` means.

    The intersections draw a new vehicle with ``spawn_probability`` at every policy step, and their default policy
    frequency is 1 Hz: at the agent's 5 Hz the same probability would bring five times the attempts per second
    (15.6 vehicles on the road on average over intersection-v1's 13 s instead of 10.3). So ``probability`` is read
    per step of the env's own ``env_frequency`` [Hz] and scaled to the same expected attempts per second at
    ``policy_frequency`` [Hz] (a user's value too)."""
    try:
        probability = float(probability)
    except (TypeError, ValueError):
        raise EnvError(f"spawn_probability={probability!r} must be a number in [0, 1]") from None
    if not 0.0 <= probability <= 1.0:
        raise EnvError(f"spawn_probability={probability!r} must be in [0, 1] (a chance per step of the env's own "
                       f"{env_frequency} Hz)")
    return min(1.0, probability * env_frequency / policy_frequency)


def agent_env_class(env_class: type) -> type:
    """The class make_env instantiates: ``env_class`` with the reward patch, the lane-keeping state patch and a
    constructor that takes ``render_mode`` (each only where needed)."""
    return render_mode_class(kinematic_lane_keeping_class(continuous_reward_class(env_class)))


_LANE_KEEPING_CLASSES: dict[type, type] = {}


def kinematic_lane_keeping_class(env_class: type) -> type:
    """For lane-keeping-v0 (``LaneKeepingEnv``), a subclass (cached) whose per-step ``store_data`` works with the
    agent's kinematic ego; other classes unchanged.

    LaneKeepingEnv builds its ego from the action's vehicle class, a ``BicycleVehicle`` (with a ``state``
    column) only under ``dynamical=True``; the agent's ``dynamical=False`` gives the kinematic ``Vehicle``,
    without one, and every ``env.step`` raised ``AttributeError: 'Vehicle' object has no attribute 'state'``.
    The patch records the kinematic ego's state in BicycleVehicle's layout ``[x, y, heading, speed,
    lateral_speed = 0, yaw_rate]``.

    ``LaneKeepingEnv.step`` also observes before it simulates, so every observation it returned was a step old: the
    agent planned from where the car had been (0.17 m off at a bend, enough to put a corner off the road). The
    patched ``step`` observes again after the simulation.
    """
    from highway_env.envs.lane_keeping_env import LaneKeepingEnv

    known = _patched_before(_LANE_KEEPING_CLASSES, env_class)
    if known is not None or not issubclass(env_class, LaneKeepingEnv):
        return known or env_class

    class KinematicLaneKeeping(env_class):
        def store_data(self) -> None:
            ego = self.vehicle
            if hasattr(ego, "state"):
                return super().store_data()
            beta = math.atan(0.5 * math.tan(float(ego.action.get("steering", 0.0))))  # the kinematic model's slip
            yaw_rate = ego.speed * math.sin(beta) / (ego.LENGTH / 2)
            self.trajectory.append(np.array([[ego.position[0]], [ego.position[1]], [ego.heading], [ego.speed],
                                             [0.0], [yaw_rate]]))

        def step(self, action):
            _, reward, terminated, truncated, info = super().step(action)
            return self.observation_type.observe(), reward, terminated, truncated, info

    return _remember_patch(_LANE_KEEPING_CLASSES, env_class, KinematicLaneKeeping)


def _mutates_vehicle_class(env_class: type) -> bool:
    from highway_env.envs.intersection_env import IntersectionEnv

    return issubclass(env_class, IntersectionEnv)


def own_vehicle_class_path(path: str) -> str:
    """The import path of a subclass (made once, kept in this module) of the vehicle class at ``path``.

    highway-env's ``IntersectionEnv._make_vehicles`` sets ``DISTANCE_WANTED``, ``COMFORT_ACC_MAX`` and
    ``COMFORT_ACC_MIN`` on its ``other_vehicles_type`` class itself (``IDMVehicle`` by default): every env made
    later in the same process (highway, merge, ...) then had intersection drivers. Given its own subclass,
    the intersection changes that subclass only.
    """
    if path.startswith(__name__ + "."):
        return path  # ours already
    from highway_env import utils

    try:
        base = utils.class_from_path(path)
    except (ImportError, AttributeError, ValueError) as exc:
        raise EnvError(f"env config other_vehicles_type={path!r} cannot be imported ({exc}); e.g. "
                       "'highway_env.vehicle.behavior.IDMVehicle'") from None
    name = "Intersection_" + path.replace(".", "_")
    if name not in globals():
        globals()[name] = type(name, (base,), {"__module__": __name__})
    return f"{__name__}.{name}"


def _is_goal_conditioned(env_class: type) -> bool:
    from highway_env.envs.parking_env import GoalEnv

    return issubclass(env_class, GoalEnv)


_RENDER_MODE_CLASSES: dict[type, type] = {}


def render_mode_class(env_class: type) -> type:
    """``env_class``, or a subclass (cached) whose constructor takes ``render_mode`` when the class's own does
    not (lane-keeping-v0's ``LaneKeepingEnv.__init__(config)``): gymnasium.make always passes it."""
    import inspect

    known = _patched_before(_RENDER_MODE_CLASSES, env_class)
    if known is not None or "render_mode" in inspect.signature(env_class.__init__).parameters:
        return known or env_class

    class RenderModeAdapter(env_class):
        def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
            modes = getattr(self, "metadata", {}).get("render_modes", [])
            if render_mode is not None and render_mode not in modes:
                raise EnvError(f"render_mode={render_mode!r} is not one of {env_class.__name__}'s {modes}")
            super().__init__(config)
            self.render_mode = render_mode

    return _remember_patch(_RENDER_MODE_CLASSES, env_class, RenderModeAdapter)


_PATCHED_CLASSES: dict[type, type] = {}


def continuous_reward_class(env_class: type) -> type:
    """A subclass of ``env_class`` whose reward code runs under ``ContinuousAction`` (cached).

    The patch has to live on the class: highway-env's ``__init__`` already calls ``reset()``, which
    computes the rewards once.
    """
    known = _patched_before(_PATCHED_CLASSES, env_class)  # (an env of make_env's, wrapped again: as it is)
    if known is not None or not hasattr(env_class, "_rewards"):
        return known or env_class

    class ContinuousRewards(env_class):
        def _rewards(self, action):
            return super()._rewards(self._discrete_equivalent())

        def _discrete_equivalent(self) -> int:
            from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle

            ego = self.vehicle
            speeds = np.asarray(self.config.get("action", {}).get("target_speeds", MDPVehicle.DEFAULT_TARGET_SPEEDS),
                                dtype=float)
            if speeds.size < 2:
                speeds = np.asarray(MDPVehicle.DEFAULT_TARGET_SPEEDS, dtype=float)
            # The attributes the MDPVehicle-based reward code reads, derived from what the ego does.
            ego.target_speeds = speeds
            ego.speed_index = int(np.argmin(np.abs(speeds - ego.speed)))
            if not isinstance(ego, ControlledVehicle):
                # (an IDM ego steers towards its own target lane: overwriting it would undo MOBIL's changes)
                ego.target_lane_index = ego.lane_index
            lane, previous = ego.lane_index, getattr(self, "_cilqr_previous_lane", None)
            self._cilqr_previous_lane = lane
            if previous is not None and lane is not None and previous[:2] == lane[:2] and previous[2] != lane[2]:
                return 0 if lane[2] < previous[2] else 2  # LANE_LEFT / LANE_RIGHT
            return 1  # IDLE

    return _remember_patch(_PATCHED_CLASSES, env_class, ContinuousRewards)


def _patched_before(cache: dict[type, type], env_class: type) -> type | None:
    """The class to use for ``env_class`` if one of ``cache``'s patches already decided it: ``env_class`` itself
    when it is one of the patched subclasses, its patched subclass when it has one; else None."""
    if env_class in cache.values():
        return env_class
    return cache.get(env_class)


def _remember_patch(cache: dict[type, type], env_class: type, patched: type) -> type:
    """``patched`` (a subclass of ``env_class``) named as ``env_class`` (as it shows in gymnasium's and highway-env's
    messages and reprs) and kept in ``cache``."""
    patched.__name__ = patched.__qualname__ = env_class.__name__
    patched.__module__ = env_class.__module__
    cache[env_class] = patched
    return patched


def substeps_per_step(sim: float, pol: float) -> int:
    """Simulator sub-steps per ``env.step``; :class:`EnvError` unless ``sim`` is an integer multiple of ``pol``."""
    ratio = sim / pol
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
        raise EnvError(f"simulation_frequency={sim} must be an integer multiple of policy_frequency={pol} "
                       f"(ratio {ratio:.3g}); highway-env would run int(sim // policy) sub-steps with the "
                       "action held. Choose e.g. simulation 15 Hz with policy 5 or 15 Hz")
    return int(round(ratio))


def env_timing(env) -> tuple[float, int]:
    """``(dt, substeps)``: the policy period [s] and the simulator sub-steps per ``env.step``."""
    config = env.unwrapped.config
    sim, pol = config["simulation_frequency"], config["policy_frequency"]
    return 1.0 / pol, substeps_per_step(sim, pol)


def _entry_point_class(spec):
    entry = spec.entry_point
    if callable(entry):
        return entry
    module, _, name = entry.partition(":")
    import importlib

    return getattr(importlib.import_module(module), name)
