"""``SafetyShield``: any policy proposes highway-env's continuous ``[acceleration, steering]``; unsafe proposals
are replaced by the closest safe plan's first control.

    >>> env = SafetyShield(cilqr_agent.make_env("highway-fast-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> info["shield"]["intervened"], info["shield"]["sent"]

Each step:

1. the planner plans as it would drive (:class:`~cilqr_agent.agent.policy.CILQRPolicy` on its own observer,
   starting from the action last sent): its plan's levels ``[a, delta]`` per step are a continuation that
   keeps every constraint. At a step where it has no acceptable plan, the same planner on the bicycle drives
   instead (``backup``), if it has one: proposals can turn the ego further than the rates model steers back in
   time, and the checks below count on the simulator's instant steering;
2. the quick check: the proposal held over the first step, then that continuation open loop, rolled through
   the kinematic bicycle that highway-env integrates for its ego (``model="bicycle"``, the env's sub-steps),
   against the planner's predicted obstacle ellipses, the road edges and the time-gap floor over the whole
   horizon (at the tier of the planner's step) and the planner's steering bound (``bounds.steering``: at
   speed, highway-env's kinematic ego turns at any rate asked, which no plan should count on to recover).
   The planner's own plan goes through the same check, and the proposal passes when it violates no kind
   more than that plan does (which is nothing, but where the env's start leaves a gap short of the floor,
   or the planning model and the bicycle differ a little). A proposal that passes is sent as it is;
3. the full check, since an open-loop continuation drifts once the first step differs: a CILQR solve on the
   same problems (the plan's lane and the ego's) with the first control pinned to the proposal by a stiff
   tracking term (``PIN_WEIGHT``), warm-started from that rollout. A feasible plan that starts with the
   proposal means the proposal is safe: it is sent as it is;
4. otherwise the repair: the same solve with ``tracking_weight`` on the deviation of the first control from the
   proposal (per squared unit of the action's ``[-1, 1]`` range; the first-stage change terms of the bicycle
   problem, against the proposal), so the planner's objective and the constraints trade against it; the
   feasible plan of lowest cost gives the first control sent;
5. when no plan the planner would take (feasible, arriving in its lane, courteous) is found, the planner's own
   action is sent (its plan, or its fallback). A check that raises sends it too, with the error as the reason.

``info["shield"]`` records the proposal, what was sent, whether it intervened (the sent action differs from the
proposal once clipped to ``[-1, 1]``, as highway-env clips it anyway), why, and ``episode_intervention_rate``;
:attr:`SafetyShield.intervention_rate` is the share of steps it intervened in over the wrapper's life.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np

from ..config import PlannerConfig
from ..errors import ConfigError, EnvError
from ..agent.policy import CILQRPolicy
from ..planning.modes import Mode
from ..planning.planner import Planner
from ..planning.scene import WarmStart
from .base import PlannerWrapper

CHECKED_KINDS = ("control", "obstacle", "road", "headway")  # what a proposal's plan must keep over the horizon
SAME_ACTION = 1e-4  # [-] sent and proposed actions closer than this (in [-1, 1] units) are the same
DEFAULT_TRACKING_WEIGHT = 1000.0  # on the squared deviation from the proposal, in [-1, 1] action units
PIN_WEIGHT = 1e6          # the check's: the first control stays within ~1e-5 of the proposal
PINNED_TOLERANCE = 1e-3   # [-] a pinned plan whose first control is this close to the proposal starts with it
REFUSED, REPAIRED = (220, 40, 40), (40, 120, 230)  # colours of the drawn proposal rollout and its repair


class SafetyShield(PlannerWrapper):
    """Checks each proposed continuous action over the planner's horizon; replaces the unsafe ones.

    Args:
        env: a highway-env env with ``ContinuousAction`` (longitudinal and lateral), as ``gymnasium.make`` or
            :func:`cilqr_agent.make_env` returns it; its observation is left to its user.
        config: the planner's config (:class:`~cilqr_agent.PlannerConfig`, dict, TOML path or None: the agent's
            defaults). The checks and repairs run on the simulator's bicycle whatever its ``model`` (levels as
            controls: a proposal may leave the acceleration and steering anywhere in the action's range).
        tracking_weight: weight of the squared deviation of the sent action from the proposal [-].
        draw_plans: draw the plans (and a refused proposal's rollout) on the env's rendered frames.
    """

    def __init__(self, env: gym.Env, config: PlannerConfig | dict | str | None = None, *,
                 tracking_weight: float = DEFAULT_TRACKING_WEIGHT, draw_plans: bool = True) -> None:
        super().__init__(env, config, draw_plans=draw_plans,
                         tracking_weight=tracking_weight)
        from highway_env.envs.common.action import ContinuousAction

        action_type = self.base.action_type
        # (highway-env's DiscreteAction is a ContinuousAction subclass: a grid of its values, which no repair hits)
        if not (type(action_type) is ContinuousAction and action_type.longitudinal and action_type.lateral
                and not action_type.dynamical):
            raise EnvError(f"SafetyShield needs the env's ContinuousAction with longitudinal and lateral control "
                           f"([acceleration, steering]) on the kinematic ego (dynamical=False); the env has "
                           f"{type(action_type).__name__}"
                           f"{' (dynamical)' if getattr(action_type, 'dynamical', False) else ''}. Configure "
                           "{'action': {'type': 'ContinuousAction'}} (or use cilqr_agent.make_env), or use "
                           "PlannerActions for meta actions")
        if isinstance(tracking_weight, bool) or not (isinstance(tracking_weight, (int, float))
                                                     and np.isfinite(tracking_weight) and tracking_weight > 0):
            raise ConfigError(f"tracking_weight={tracking_weight!r} must be a number > 0 (e.g. "
                              f"{DEFAULT_TRACKING_WEIGHT:g})")
        self.tracking_weight = float(tracking_weight)
        self.checker: Planner | None = None  # solves tracking the proposal (the repair)
        self.pinner: Planner | None = None   # solves with the first control pinned to the proposal (the check)
        self.backup: CILQRPolicy | None = None  # the planner on the bicycle, at steps its own model has no plan
        self.steps = self.interventions = 0                  # over the wrapper's life
        self.episode_steps = self.episode_interventions = 0  # since the last reset
        self._refused: np.ndarray | None = None
        self._repaired: np.ndarray | None = None

    @property
    def intervention_rate(self) -> float:
        """Share of the steps (over the wrapper's life) whose proposal was replaced; NaN before any step."""
        return self.interventions / self.steps if self.steps else float("nan")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._refused = self._repaired = None  # (a human window renders inside the env's reset: draw nothing old)
        self._stop_planner()
        obs, info = self.env.reset(seed=seed, options=options)
        self._start_planner()
        self.backup = None
        self.checker = Planner(self._checker_config(self.tracking_weight))
        self.pinner = Planner(self._checker_config(PIN_WEIGHT))
        self.episode_steps = self.episode_interventions = 0
        return obs, info

    def step(self, action):
        verdict = self.shield(action)
        obs, reward, terminated, truncated, info = self.env.step(verdict["sent"])
        for policy in (self.policy, self.backup):
            if policy is not None:
                policy.applied(verdict["sent"])
        self.steps += 1
        self.episode_steps += 1
        self.interventions += verdict["intervened"]
        self.episode_interventions += verdict["intervened"]
        info = dict(info)
        info["shield"] = {**verdict, "episode_intervention_rate": self.episode_interventions / self.episode_steps}
        return obs, reward, terminated, truncated, info

    # --- the shield --------------------------------------------------------------------------

    def shield(self, action) -> dict:
        """The verdict on a proposed action: ``proposed``, ``sent`` (float32 in ``[-1, 1]^2``), ``intervened``,
        ``reason``, ``violations`` (of the check, by kind) and the planner's ``mode``."""
        if self.policy is None:
            raise EnvError("SafetyShield.step before reset(): call env.reset() first")
        raw = np.asarray(action, dtype=np.float64).reshape(-1)
        if raw.shape != (2,):
            raise EnvError(f"action {action!r} has {raw.size} value(s); the env takes [acceleration, steering] "
                           "in [-1, 1]")
        own, planner = self.policy(), self.policy  # the planner's step: its plan is the continuation checked
        backup, self.backup = self.backup, None
        if self.policy.last_mode.is_fallback and self.policy.config.model != "bicycle":
            # No acceptable plan: the state may be one that only the simulator's instant steering gets out of
            # (proposals may lead there, and the checks count on it). The same planner on the bicycle, kept from
            # the step before if it drove then (its warm starts and lane change go on), else a fresh one.
            self.backup = backup or CILQRPolicy(self.env, self.policy.config.replace(model="bicycle"),
                                                observer=self.policy.observer)
            backup_action = self.backup(None)
            if not self.backup.last_mode.is_fallback:
                own, planner = backup_action, self.backup
        plan, scene, mode = planner.last_plan, planner.last_scene, planner.last_mode
        self._refused = self._repaired = None
        verdict = {"proposed": raw.astype(np.float32), "mode": str(mode), "violations": {}}
        if not np.all(np.isfinite(raw)):
            return {**verdict, **self._decide(raw, own, "non-finite proposal: the planner's own action")}
        proposal = np.clip(raw, -1.0, 1.0).astype(np.float32)  # what highway-env's clip applies
        if plan is None or scene is None:
            return {**verdict, **self._decide(proposal, own, "no plan to check against (planning failed): the "
                                                              "planner's braking action")}
        try:
            judged = self._judge(proposal, own, plan, scene, mode, verdict)  # (fills verdict["violations"])
            return {**verdict, **judged}
        except Exception as exc:  # noqa: BLE001 - a shield must always answer with a safe action
            if self.policy.config.behaviour.strict:
                raise
            return {**verdict, **self._decide(proposal, own, f"the check failed ({type(exc).__name__}: {exc}): the "
                                                              f"planner's own action ({mode})")}

    def _judge(self, proposal: np.ndarray, own: np.ndarray, plan, scene, mode: Mode, verdict: dict) -> dict:
        """The check, the full check and the repair of a finite proposal (the module's steps 2-5); fills
        ``verdict["violations"]`` and returns ``sent``, ``intervened`` and ``reason``."""
        tier = "emergency" if mode is Mode.EMERGENCY else "comfort"
        own_rollout = np.column_stack([plan.acceleration, plan.steering])
        # The planner's own plan through the same check: where it cannot keep a constraint either (a gap that
        # the env's start left short of the floor, the planning model's own small mismatch with the bicycle),
        # the proposal may do as much but not worse. Both on the scene as it is: the obstacles the ego cannot
        # brake out of depend on its present acceleration, which the proposal does not change before it is sent.
        allowed = _checked(self.checker.evaluate(scene, plan.lane, own_rollout, tier=tier).result)
        controls = self.policy.action_map.to_controls(proposal)
        rollout = own_rollout.copy()
        rollout[0] = controls
        check = self.checker.evaluate(scene, plan.lane, rollout, tier=tier).result
        violations = _checked(check)
        verdict["violations"] = violations
        worse = {kind: violations[kind] - allowed[kind] for kind in CHECKED_KINDS
                 if violations[kind] > allowed[kind] + self.checker.config.barrier.violation_tolerance}
        if not worse:
            return {"sent": proposal, "intervened": False,
                    "reason": "safe over the horizon (held one step, then the planner's plan)"}
        self._refused = check.states[:, :2]
        lanes = [scene.lanes[scene.lane_position(plan.lane)]]
        if plan.lane != scene.ego_lane:
            lanes.append(scene.lanes[scene.lane_position(scene.ego_lane)])
        warm = {lane.id: WarmStart(rollout) for lane in lanes}
        # Is there a safe plan that starts with the proposal? (The rollout above keeps the plan's later levels
        # open loop, which drifts once the first step differs.) The first control pinned by a stiff tracking term:
        # the proposal is the first stage's previous control, from which the change terms measure.
        pinned = [c for c in _acceptable(self.pinner.solve_candidates(scene, lanes, warm, tier=tier, u_prev=controls))
                  if np.max(np.abs(self._action(c) - proposal)) <= PINNED_TOLERANCE]
        if pinned:
            self._refused = None
            return {"sent": proposal, "intervened": False,
                    "reason": f"safe: a plan that starts with it keeps every constraint (lane {pinned[0].lane})"}
        repairs = _acceptable(self.checker.solve_candidates(scene, lanes, warm, tier=tier, u_prev=controls))
        if repairs:
            self._repaired = repairs[0].result.states[:, :2]
            return self._decide(proposal, self._action(repairs[0]), f"unsafe ({_worst(worse)}): the closest safe "
                                f"plan's first control (lane {repairs[0].lane})")
        return self._decide(proposal, own, f"unsafe ({_worst(worse)}), no safe plan near it: the planner's own "
                            f"action ({mode})")

    def _action(self, candidate) -> np.ndarray:
        return self.policy.action_map.to_action(*candidate.result.controls[0])

    @staticmethod
    def _decide(proposal: np.ndarray, sent: np.ndarray, reason: str) -> dict:
        sent = np.asarray(sent, dtype=np.float32)
        same = bool(np.all(np.isfinite(proposal)) and np.max(np.abs(sent - proposal)) <= SAME_ACTION)
        return {"sent": sent, "intervened": not same, "reason": reason if not same else f"{reason} (the proposal)"}

    def _checker_config(self, tracking_weight: float) -> PlannerConfig:
        """The policy's config on the simulator's own bicycle (levels as controls: the env's acceleration range,
        the planner's steering bound, so that what the check accepts the planner can recover from), with the
        deviation of the first control from the proposal as its first-stage change terms."""
        cfg = self.policy.config
        amap = self.policy.action_map
        half_acc, half_steer = 0.5 * (amap.acc[1] - amap.acc[0]), 0.5 * (amap.steer[1] - amap.steer[0])
        weights = dataclasses.replace(cfg.weights, acceleration_change=tracking_weight / half_acc**2,
                                      steering_change=tracking_weight / half_steer**2)
        bounds = dataclasses.replace(cfg.bounds, acceleration=amap.acc)
        return cfg.replace(model="bicycle", weights=weights, bounds=bounds)

    def drawing_overlay(self):
        paths = []
        if self._refused is not None:
            paths.append((self._refused, REFUSED))
        if self._repaired is not None:
            paths.append((self._repaired, REPAIRED))
        return paths, (f"shield: {self.episode_interventions}/{self.episode_steps} interventions",)


def _acceptable(candidates) -> list:
    """The candidates the planner itself would take (feasible, arriving in their lane, courteous), cheapest
    first."""
    ok = [c for c in candidates if c.acceptable and np.all(np.isfinite(c.result.controls[0]))]
    return sorted(ok, key=lambda c: c.result.cost)


def _checked(result) -> dict:
    """Each checked kind's largest violation in a solve or evaluation ``result``."""
    return {kind: result.violations[kind] for kind in CHECKED_KINDS}


def _worst(excess: dict) -> str:
    kind = max(excess, key=excess.get)
    return f"{kind} violated by {excess[kind]:.3g} more than the planner's own plan"


__all__ = ["SafetyShield"]
