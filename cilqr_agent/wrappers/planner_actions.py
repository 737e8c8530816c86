"""``PlannerActions``: a reinforcement-learning policy commands a lane and a speed, the CILQR planner drives.

    >>> import gymnasium as gym, highway_env
    >>> from cilqr_agent.wrappers import PlannerActions
    >>> env = PlannerActions(gym.make("highway-fast-v0"))          # Discrete(5): highway-env's meta actions
    >>> obs, info = env.reset(seed=0)                               # obs: the env's own observation
    >>> obs, reward, terminated, truncated, info = env.step(0)      # LANE_LEFT
    >>> info["planner"]["done"]                                     # e.g. 'lane change deferred: gap (...)'

The meta actions are highway-env's (``0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER``): the lane
ones move the target lane by one across the road (clipped to it, from the target in force, as highway-env's
``ControlledVehicle`` does), the speed ones step through ``target_speeds`` (default: the env's
``DiscreteMetaAction`` speeds if it was configured with them, else 20, 25, 30 m/s). With
``actions="continuous"`` the action is a ``Box`` ``[target lane offset, desired speed]``: the offset, rounded,
is the lane across from the lane the ego is in now (-1 left, 0 this one, +1 right; unlike the discrete actions it
is not relative to the target in force, so +1 held moves on lane by lane, and 0 asked before the ego has crossed
into the new lane turns it back), the speed a set-point in ``speed_range`` [m/s].

The planner executes the command when it is safe: a lane change waits for a collision-free and courteous
plan into the lane (``behaviour.target_lane``), the speed is the plan's desired speed, a leader is followed at
the time gap. ``info["planner"]`` says what was asked, what was done and why.

Underneath, the env's action type becomes :data:`~cilqr_agent.agent.environment.AGENT_ACTION` (continuous
acceleration and steering, no reversing) and its policy frequency the planner's
(:data:`~cilqr_agent.agent.environment.AGENT_POLICY_FREQUENCY`, 5 Hz) when the user's is lower: one wrapper
step then runs ``repeat`` planner steps, and lasts the user's policy period. Its reward is the mean of the env's
rewards over them (the same scale as the env's own), its observation, termination and info those after the last.
The env's reward code sees the discrete action equivalent to what the ego did (see
:func:`~cilqr_agent.agent.environment.continuous_reward_class`).
"""

from __future__ import annotations

import copy
from collections import Counter

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..config import PlannerConfig
from ..errors import ConfigError, EnvError
from ..agent.environment import (AGENT_ACTION, AGENT_POLICY_FREQUENCY, continuous_reward_class,
                                 substeps_per_step)
from .base import PlannerWrapper, ego_lane

META_ACTIONS = {0: "LANE_LEFT", 1: "IDLE", 2: "LANE_RIGHT", 3: "FASTER", 4: "SLOWER"}  # highway-env's ACTIONS_ALL
DEFAULT_TARGET_SPEEDS = (20.0, 25.0, 30.0)  # [m/s] highway-env's MDPVehicle.DEFAULT_TARGET_SPEEDS
ACTION_KINDS = ("discrete", "continuous")


class PlannerActions(PlannerWrapper):
    """Meta actions (or a continuous lane offset and speed set-point) executed by the CILQR planner.

    Args:
        env: a highway-env env as ``gymnasium.make`` returns it, any action and observation configured.
        config: the planner's config (:class:`~cilqr_agent.PlannerConfig`, dict, TOML path or None).
        actions: ``"discrete"`` (``Discrete(5)``, highway-env's meta actions) or ``"continuous"``
            (``Box([-1, v_min], [1, v_max])``: target lane offset, desired speed [m/s]).
        target_speeds: the discrete speed steps [m/s], ascending (default: the env's DiscreteMetaAction
            ``target_speeds`` if configured, else 20, 25, 30).
        speed_range: ``(v_min, v_max)`` of the continuous set-point [m/s] (default: 0 to the top target speed).
        draw_plans: draw the planner's plans on the env's rendered frames (when it has a ``render_mode``).
    """

    def __init__(self, env: gym.Env, config: PlannerConfig | dict | str | None = None, actions: str = "discrete",
                 *, target_speeds=None, speed_range=None, draw_plans: bool = True) -> None:
        if actions not in ACTION_KINDS:
            raise ConfigError(f"actions={actions!r}; allowed: 'discrete' (Discrete(5): LANE_LEFT, IDLE, LANE_RIGHT, "
                              "FASTER, SLOWER) or 'continuous' (Box [target lane offset, desired speed])")
        super().__init__(env, config, draw_plans=draw_plans, actions=actions, target_speeds=target_speeds,
                         speed_range=speed_range)
        self.actions = actions
        user_action = copy.deepcopy(self.base.config["action"])
        if target_speeds is None:  # (DiscreteMetaAction's, or the ContinuousAction's of racetrack-v0)
            target_speeds = user_action.get("target_speeds")
        self.target_speeds = _speeds(DEFAULT_TARGET_SPEEDS if target_speeds is None else target_speeds)
        if actions == "discrete":
            self.action_space = spaces.Discrete(len(META_ACTIONS))
        else:
            lo, hi = _speed_range((0.0, float(self.target_speeds[-1])) if speed_range is None else speed_range)
            self.action_space = spaces.Box(np.array([-1.0, lo], dtype=np.float32), np.array([1.0, hi], dtype=np.float32),
                                           dtype=np.float32)
        self.repeat, control_frequency = _control_frequency(self.base.config)
        # What the planner needs of the env, re-applied at every reset (a reset's options may carry a config).
        self._forced = {"action": dict(AGENT_ACTION), "policy_frequency": control_frequency}
        self.base.configure(copy.deepcopy(self._forced))
        self.base.__class__ = continuous_reward_class(type(self.base))
        env.spec  # noqa: B018 - gymnasium caches the specs here, at the user's step counts, before the scaling
        _scale_time_limits(env, self.repeat)
        self.target_lane: int | None = None
        self.last_report: dict | None = None  # the last step's info["planner"]
        self.speed_index = 0
        self.desired_speed = float(self.target_speeds[0])

    # --- gymnasium ---------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        if "config" in options:
            changed = sorted(set(options["config"]) & {"policy_frequency", "simulation_frequency"})
            if changed:
                raise ConfigError(f"reset(options={{'config': ...}}) sets {changed}: under PlannerActions the "
                                  "planner's steps per policy step are fixed when the wrapper is made; configure the "
                                  "frequencies on the env before wrapping it")
            options["config"] = {**options["config"], **copy.deepcopy(self._forced)}
        self.last_report = None
        self._stop_planner()
        obs, info = self.env.reset(seed=seed, options=options or None)
        self._start_planner()
        lane, _ = ego_lane(self.base)
        self.target_lane = lane
        self.speed_index = int(np.argmin(np.abs(self.target_speeds - self.base.vehicle.speed)))
        self.desired_speed = float(self.target_speeds[self.speed_index])
        info = dict(info)
        info["planner"] = self.last_report = {
            "asked": None, "target_lane": lane, "desired_speed": self.desired_speed, "lane": lane, "done": "reset",
            "mode": None, "modes": {}, "lane_change": False, "deferred": False, "notes": []}
        return obs, info

    def step(self, action):
        if self.policy is None:
            raise EnvError("PlannerActions.step before reset(): call env.reset() first")
        asked, note = self._command(action)
        self.policy.command(target_lane=self.target_lane, desired_speed=self.desired_speed)
        rewards, modes, changing = [], Counter(), False
        for _ in range(self.repeat):
            controls = self.policy()
            obs, reward, terminated, truncated, info = self.env.step(controls)
            rewards.append(float(reward))
            modes[str(self.policy.last_mode)] += 1
            decision = self.policy.last_decision
            changing |= bool(decision is not None and decision.lane_change)
            if terminated or truncated:
                break
        info = dict(info)
        info["planner"] = self.last_report = self._report(asked, note, modes, changing)
        # The mean keeps the env's scale; a terminal step's reward (a crash's) counts whole, whichever planner
        # step of the policy step it came at.
        reward = rewards[-1] if terminated else float(np.mean(rewards))
        return obs, reward, terminated, truncated, info

    def drawing_overlay(self):
        report = self.last_report
        if report is None:
            return [], ()
        return [], (f"asked {report['asked']}: target lane {report['target_lane']} at {report['desired_speed']:g} m/s",
                    report["done"], f"mode {report['mode']}")

    # --- commands ----------------------------------------------------------------------------

    def _command(self, action) -> tuple[object, str | None]:
        """Apply ``action`` to the target lane and speed; ``(what was asked, a note when it was cut back)``."""
        lane, count = ego_lane(self.base)
        target = lane if self.target_lane is None else self.target_lane
        note = None
        if self.actions == "discrete":
            asked = _meta_action(action)
            if asked in ("LANE_LEFT", "LANE_RIGHT"):
                side = -1 if asked == "LANE_LEFT" else 1
                wanted = target + side
                if not 0 <= wanted < count:
                    note = f"no lane to the {'left' if side < 0 else 'right'} of lane {target}"
                target = int(np.clip(wanted, 0, count - 1))
            elif asked in ("FASTER", "SLOWER"):
                step = 1 if asked == "FASTER" else -1
                index = self.speed_index + step
                if not 0 <= index < len(self.target_speeds):
                    note = f"already at the {'top' if step > 0 else 'lowest'} target speed " \
                           f"{self.target_speeds[self.speed_index]:g} m/s"
                self.speed_index = int(np.clip(index, 0, len(self.target_speeds) - 1))
                self.desired_speed = float(self.target_speeds[self.speed_index])
        else:
            values = np.asarray(action, dtype=np.float64).reshape(-1)
            if values.shape != (2,):
                raise EnvError(f"action {action!r} has {values.size} value(s); PlannerActions(actions='continuous') "
                               "takes [target lane offset, desired speed]")
            asked = {"lane_offset": float(values[0]), "desired_speed": float(values[1])}
            low, high = self.action_space.low, self.action_space.high
            if not np.all(np.isfinite(values)):
                note = "non-finite action ignored: the command in force is kept"
            else:
                values = np.clip(values, low, high)
                wanted = lane + int(np.round(values[0]))
                target = int(np.clip(wanted, 0, count - 1))
                if wanted != target:
                    note = f"no lane {wanted}: target lane {target}"
                self.desired_speed = float(values[1])
        # A road whose lane count changed (merge, racetrack) keeps the target on it.
        self.target_lane = int(np.clip(target, 0, count - 1))
        return asked, note

    def _report(self, asked, note, modes: Counter, changing: bool) -> dict:
        """``info["planner"]``: what was asked, what was done and why."""
        lane, _ = ego_lane(self.base)
        decision = self.policy.last_decision
        mode = str(self.policy.last_mode)
        notes = list(decision.notes) if decision is not None else []
        deferred = False
        if decision is None:
            errors = self.policy.diagnostics.errors
            done = f"planning failed ({errors[-1] if errors else 'no plan'}): braking in lane"
        elif self.target_lane != lane:
            if changing:
                done = f"changing lanes towards lane {self.target_lane}"
            else:
                deferred = True
                done = notes[0] if notes else \
                    f"lane change deferred: gap (no collision-free plan into lane {self.target_lane} yet)"
        else:
            done = f"keeping lane {lane} at up to {self.desired_speed:g} m/s"
        if decision is not None and self.policy.last_mode.is_fallback:
            done = f"{done}; no acceptable plan: {mode}"
        if note:
            done = f"{note}; {done}"
        return {"asked": asked, "target_lane": self.target_lane, "desired_speed": self.desired_speed, "lane": lane,
                "done": done, "mode": mode, "modes": dict(modes), "lane_change": bool(changing),
                "deferred": deferred, "notes": notes}


def _meta_action(action) -> str:
    try:
        index = int(np.asarray(action).reshape(()))
        valid = float(np.asarray(action).reshape(())) == index
    except (TypeError, ValueError):
        valid = False
    if not valid or index not in META_ACTIONS:
        raise EnvError(f"action {action!r} is not a meta action; allowed: "
                       + ", ".join(f"{i} {name}" for i, name in META_ACTIONS.items())
                       + " (or make the wrapper with actions='continuous')")
    return META_ACTIONS[index]


def _speeds(values) -> np.ndarray:
    try:
        speeds = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        speeds = np.array([np.nan])
    if speeds.size < 1 or not np.all(np.isfinite(speeds)) or np.any(speeds < 0) or np.any(np.diff(speeds) <= 0):
        raise ConfigError(f"target_speeds={values!r} must be one or more finite speeds >= 0 [m/s] in ascending "
                          "order, e.g. [20, 25, 30]")
    return speeds


def _speed_range(values) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in values)
    except (TypeError, ValueError):
        lo = hi = np.nan
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo < hi):
        raise ConfigError(f"speed_range={values!r} must be [low, high] [m/s] with 0 <= low < high, e.g. [0, 30]")
    return lo, hi


def _control_frequency(config: dict) -> tuple[int, float]:
    """``(repeat, planner frequency)``: the planner's steps per user policy step, and their frequency [Hz]."""
    sim, pol = config["simulation_frequency"], config["policy_frequency"]
    substeps_per_step(sim, pol)  # the user's pair must be valid to begin with
    repeat = max(1, int(round(AGENT_POLICY_FREQUENCY / pol)))
    while repeat > 1 and abs(sim / (pol * repeat) - round(sim / (pol * repeat))) > 1e-9:
        repeat -= 1  # the planner's frequency must divide the simulation's too
    return repeat, pol * repeat


def _scale_time_limits(env: gym.Env, repeat: int) -> None:
    """A gymnasium ``TimeLimit`` inside counts env steps: make it count the wrapper's policy steps (the specs,
    cached before, keep the user's count, so that ``gymnasium.make(wrapped.spec)`` makes the same env)."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit) and repeat > 1:
            env._max_episode_steps *= repeat
        env = env.env


__all__ = ["META_ACTIONS", "PlannerActions"]
