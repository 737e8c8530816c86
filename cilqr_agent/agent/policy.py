"""The gymnasium-compatible driving policy: observation in, continuous action out.

    >>> import cilqr_agent as ca
    >>> env = ca.make_env("highway-fast-v0")
    >>> policy = ca.CILQRPolicy(env)
    >>> obs, info = env.reset(seed=0)
    >>> action = policy(obs)                 # float32 (2,), inside env.action_space
    >>> action, _ = policy.predict(obs)      # Stable-Baselines3 style

The policy reads ``env.unwrapped`` (road network, action ranges, frequencies) on every call, so it
works through gymnasium wrappers and across resets. The planner's ``dt`` and sub-steps come from the
env's policy and simulation frequencies; its speed limits from the action's ``speed_range`` and its
steering bound is kept inside the env's steering range.

Anything that goes wrong inside planning (an unusable ego row, a solver failure, an exception) ends in
braking in lane: the action is always finite and inside the action space, and ``diagnostics`` counts what
happened. With ``behaviour.strict = true`` the error is raised instead. An observation the agent cannot
read at all (not a ``(vehicles, features)`` array, or an env whose observation lacks the features it needs)
is the env's configuration, not one step's bad luck: it raises :class:`ObservationError` in every mode,
since braking for ever with the reason hidden in the diagnostics would help no one.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..config import PlannerConfig, as_config
from ..errors import EnvError, ObservationError
from ..planning.behaviour import Decision, DrivingBehaviour
from ..planning.modes import Mode
from ..planning.planner import Plan
from ..planning.snapshot import to_snapshot
from ..planning.timing import StageTimes
from .actions import ActionMap
from .environment import env_timing
from .observation import observation_features, read_rows, scene_from_observation
from .route import Navigator


@dataclass
class PolicyDiagnostics:
    """Counts over the policy's life (reset with :meth:`CILQRPolicy.reset`)."""

    steps: int = 0
    modes: Counter = field(default_factory=Counter)      # steps per Mode, keyed by its value (a plain string)
    statuses: Counter = field(default_factory=Counter)   # solver status of the chosen plan
    dropped_rows: int = 0                               # observation rows left out (non-finite, absurd)
    errors: list[str] = field(default_factory=list)     # exceptions caught inside planning (last 20)
    step_times_s: list[float] = field(default_factory=list)   # wall time of each policy call [s]
    solve_times_s: list[float] = field(default_factory=list)  # solver time of each step [s]

    @property
    def fallbacks(self) -> int:
        return sum(n for mode, n in self.modes.items() if Mode(mode).is_fallback)


class CILQRPolicy:
    """Drives highway-env's ego with the receding-horizon CILQR planner.

    Args:
        env: an environment made with :func:`cilqr_agent.make_env` (any wrappers around it).
        config: a :class:`PlannerConfig`, a nested dict, a TOML path, or None (defaults).
        observer: a highway-env ``Kinematics`` observation type of the env (absolute, SI features) that the
            policy reads on every call instead of the observation it is given; None: the env's own
            observation. The wrappers of :mod:`cilqr_agent.wrappers` pass their own, so that the env's
            observation stays whatever its user configured.
    """

    def __init__(self, env, config: PlannerConfig | dict | str | None = None, observer=None) -> None:
        self.env = env
        self.observer = observer
        self.action_map = ActionMap.from_env(env)
        self.config = self._config_for_env(as_config(config), env)
        self.behaviour = DrivingBehaviour(self.config)
        self.last_plan: Plan | None = None
        self.last_scene = None
        self.last_mode: Mode | None = None
        self.last_decision: Decision | None = None
        self.diagnostics = PolicyDiagnostics()
        self.navigator = Navigator()  # the ego's route, where the env gives it a destination
        self._previous_controls: np.ndarray | None = None

    def __call__(self, obs=None) -> np.ndarray:
        t0 = time.perf_counter()
        times = self.stage_times
        times.clear()
        if self.observer is not None:
            obs = self.observer.observe()
        # Structural errors raise in every mode (see the module's docstring); only data faults fall back.
        rows = read_rows(obs, observation_features(self.env.unwrapped, self.observer))
        diag = self.diagnostics
        diag.steps += 1
        self.last_decision = None
        try:
            with times.stage("scene"):
                scene, info = scene_from_observation(rows, self.env.unwrapped, self.config, self._previous_controls,
                                                     observation_type=self.observer, navigator=self.navigator)
            diag.dropped_rows += info.dropped
            decision = self.last_decision = self.behaviour.step(scene)
            plan = decision.plan
            controls = np.array([plan.acceleration[0], plan.steering[0]])
            if not np.all(np.isfinite(controls)):
                raise FloatingPointError(f"the chosen plan's first control {controls} is not finite")
            mode = decision.mode
            self.last_scene = dataclasses.replace(decision.scene or scene, warm_starts=decision.warm_starts,
                                                  candidate_lanes=decision.lanes)
            diag.statuses[plan.status.value] += 1
            diag.solve_times_s.append(plan.solve_time_s)
        except Exception as exc:  # noqa: BLE001 - a driving agent must always answer
            if self.config.behaviour.strict:
                raise
            diag.errors = (diag.errors + [f"{type(exc).__name__}: {exc}"])[-20:]
            plan, mode = None, Mode.ERROR_BRAKE
            self.last_scene = None
            controls = np.array([-self.config.behaviour.fallback_deceleration, 0.0])
        diag.modes[mode.value] += 1
        self.last_plan, self.last_mode = plan, mode
        action = self.action_map.to_action(*controls)
        # What the simulator will apply (after its own clipping), for the next step's rate terms.
        self._previous_controls = self.action_map.to_controls(action)
        diag.step_times_s.append(time.perf_counter() - t0)
        return action

    @property
    def stage_times(self) -> StageTimes:
        """Where the last call's time went, by stage (see :mod:`cilqr_agent.planning.timing`)."""
        return self.behaviour.planner.times

    def command(self, *, target_lane: int | None, desired_speed: float | None) -> None:
        """Set the lane to reach then keep (None: free choice) and the speed to aim for [m/s] (None: the lane's
        limit) from the next call on: ``behaviour.target_lane`` and ``behaviour.desired_speed``, per step."""
        self.config = self.behaviour.command(target_lane=target_lane, desired_speed=desired_speed)

    def applied(self, action) -> None:
        """Tell the policy that the env was sent ``action`` (in ``[-1, 1]^2``) instead of its own (a safety
        shield's choice, a user's override): the next step starts from the controls the simulator applies."""
        self._previous_controls = self.action_map.to_controls(action)

    def last_snapshot(self, **meta) -> dict | None:
        """The last planning step as a snapshot dict (JSON-able; see :mod:`cilqr_agent.planning.snapshot`), or None
        when the last step did not plan (an error before or inside planning).

        It holds everything that step's solves saw: the scene, each lane's warm start, the lanes solved
        and the full planner config, so :func:`cilqr_agent.plan_snapshot` (or ``cilqr-agent replay``)
        re-solves it exactly. ``meta`` carries what the step decided (mode, lane, first control, status)
        and any keywords given here (e.g. ``env_id``, ``seed``, ``step``).
        """
        return self.snapshot_of(self.last_scene, self.last_plan, self.last_mode, **meta)

    def snapshot_of(self, scene, plan: Plan | None, mode: Mode | None, **meta) -> dict | None:
        """The snapshot of a planning step of this policy from what it kept of it (``last_scene``,
        ``last_plan``, ``last_mode`` at that step), written by :func:`~cilqr_agent.planning.snapshot.to_snapshot`
        with this policy's config; see :meth:`last_snapshot`."""
        if scene is None or plan is None:
            return None
        return to_snapshot(scene, self.config, plan, mode, **meta)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3's protocol: ``(action, state)``; a true ``episode_start`` resets the policy.

        A batch of one observation ``(1, V, F)`` (a vectorised env with one env) gives a ``(1, 2)``
        action; the policy drives one env, so larger batches are an error.
        """
        if episode_start is not None and np.any(episode_start):
            self.reset()
        obs = np.asarray(observation)
        if obs.ndim == 3:
            if obs.shape[0] != 1:
                raise ObservationError(f"predict got a batch of {obs.shape[0]} observations; a CILQRPolicy drives "
                                       "one env: make one policy per env")
            return self(obs[0])[None, :], state
        return self(obs), state

    def reset(self) -> None:
        """Forget the previous episode (warm starts, lane-change commitment, route, diagnostics)."""
        self.behaviour.reset()
        self.navigator.reset()
        self.last_plan = None
        self.last_scene = None
        self.last_mode = None
        self.last_decision = None
        self.diagnostics = PolicyDiagnostics()
        self._previous_controls = None

    def _config_for_env(self, config: PlannerConfig, env) -> PlannerConfig:
        if config.model not in ("bicycle_rates", "bicycle"):
            raise EnvError(f"model={config.model!r} cannot drive highway-env's ego, whose controls are "
                           "[acceleration, steering]; use model='bicycle_rates' or 'bicycle' (the 'paper' model is "
                           "for headless use)")
        dt, substeps = env_timing(env)
        action_type = env.unwrapped.action_type
        speed_range = action_type.speed_range or (env.unwrapped.vehicle.MIN_SPEED, env.unwrapped.vehicle.MAX_SPEED)
        lo_a, hi_a = config.bounds.acceleration
        lo_s, hi_s = config.bounds.steering
        env_acc, env_steer = self.action_map.acc, self.action_map.steer
        bounds = dataclasses.replace(
            config.bounds, speed=(float(speed_range[0]), float(speed_range[1])),
            acceleration=(max(lo_a, env_acc[0]), min(hi_a, env_acc[1])),
            steering=(max(lo_s, env_steer[0]), min(hi_s, env_steer[1])),
            wide_steering=(max(config.bounds.wide_steering[0], env_steer[0]),
                           min(config.bounds.wide_steering[1], env_steer[1])))

        def inside(limits):  # a tier's accelerations inside what the env's action can ask for
            lo, hi = limits.acceleration
            return dataclasses.replace(limits, acceleration=(max(lo, bounds.acceleration[0]),
                                                             min(hi, bounds.acceleration[1])))

        return config.replace(dt=dt, substeps=substeps, bounds=bounds, comfort=inside(config.comfort),
                              emergency=inside(config.emergency))


__all__ = ["CILQRPolicy", "PolicyDiagnostics"]
