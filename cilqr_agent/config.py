"""Planner configuration: frozen, typed, grouped dataclasses with defaults, loadable from TOML.

Unknown or misspelt keys are errors that name the key and list the allowed ones; values are checked
for type and range when the config is built.

    >>> cfg = PlannerConfig.from_dict({"horizon": 40, "weights": {"velocity": 2.0}})
    >>> cfg.horizon, cfg.weights.velocity
    (40, 2.0)
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

# Limits shared with the snapshot format and the simulator adapter.
HORIZON_RANGE = (2, 1000)        # [steps] the planner horizons allowed
MAX_DT = 5.0                     # [s] the longest planner step allowed
MODELS = ("bicycle_rates", "bicycle", "paper")  # the planner's vehicle models
EGO_SPEED_RANGE = (0.0, 40.0)    # [m/s] the ego's speeds: no reversing, up to highway-env's Vehicle.MAX_SPEED


@dataclass(frozen=True)
class CostWeights:
    """Weights of the objective (see :mod:`cilqr_agent.core.costs`)."""

    acceleration: float = 1.0          # on a^2                      [1 / (m/s^2)^2]
    steering: float = 200.0            # on delta^2 or omega^2       [1 / rad^2]
    offset: float = 0.5                # on d^2, offset to reference [1 / m^2]
    velocity: float = 1.0              # on (v_t - v_des)^2          [1 / (m/s)^2]
    terminal: float = 1.0              # multiplies offset and velocity at the last state
    acceleration_change: float = 0.5   # on (a_0 - a_prev)^2, first stage only
    steering_change: float = 200.0     # on (u2_0 - u2_prev)^2, first stage only
    lateral_acceleration: float = 0.0  # on a_lat^2 ~ (v0^2 delta / L)^2 or (v0 omega)^2 at the start speed
                                       # v0 [1 / (m/s^2)^2]: comfort that tightens with speed
    jerk: float = 0.2                  # on jerk^2, the rates model's first control [1 / (m/s^3)^2]
    lateral_jerk: float = 0.2          # on (v0^2 steering_rate / L)^2, the rates model's second control
                                       # at the start speed v0 [1 / (m/s^3)^2]
    headway: float = 0.2               # on the shortfall of the gap to the lane's leader below
                                       # safety.standstill_gap + v * safety.time_headway, squared [1 / m^2]
    beyond_comfort: float = 20.0       # the emergency tier (rates model): on how far a, |a_lat|, |jerk| and
                                       # |lateral jerk| go past the comfort limits, squared
                                       # [1 / (m/s^2)^2, 1 / (m/s^3)^2]: it uses the vehicle's extra room
                                       # only as far as it must


@dataclass(frozen=True)
class SafetyConfig:
    """Obstacle ellipses and road margins (see :mod:`cilqr_agent.core.geometry`)."""

    t_safe: float = 0.5          # ellipse length grows by v * t_safe                 [s]
    s_safe: float = 0.3          # margin added to both half axes                     [m]
    ego_circles: int = 3         # circles covering the ego's footprint               range: 1..8
    lateral_factor: float = 1.25 # lateral stretch of the ellipse around its rectangle range: (1, 3]
    road_margin: float = 0.1     # the ego's corners keep this far inside the edges  [m]
    time_headway: float = 1.5    # desired time gap to the leader of the plan's lane (a cost) [s]
    min_time_headway: float = 1.0  # the time gap's hard floor (a constraint); in the ego's own lane it
                                   # gives way where braking at the comfort limits (the vehicle's, behind
                                   # a stopped leader) could not keep it [s]
    standstill_gap: float = 2.0  # bumper-to-bumper gap added to both                        [m]


@dataclass(frozen=True)
class BoundsConfig:
    """Control bounds, enforced by the barrier."""

    acceleration: tuple[float, float] = (-5.0, 3.0)   # [m/s^2]
    steering: tuple[float, float] = (-0.25, 0.25)     # front wheel angle, bicycle model [rad]
    wide_steering: tuple[float, float] = (-0.7, 0.7)  # front wheel angle, rates model [rad]: its lateral-
                                                      # acceleration limit binds at speed, this one when
                                                      # manoeuvring slowly (around a stopped car)
    yaw_rate: tuple[float, float] = (-0.5, 0.5)       # paper model [rad/s]
    steering_rate: tuple[float, float] = (-1.0, 1.0)  # front wheel angle's rate, rates model [rad/s]
    speed: tuple[float, float] = EGO_SPEED_RANGE      # soft speed limits of the simulator's ego [m/s]


@dataclass(frozen=True)
class LimitsConfig:
    """Limits of one tier of driving (the ``bicycle_rates`` model), enforced by the barrier on the plan."""

    acceleration: tuple[float, float] = (-3.0, 2.0)  # longitudinal [m/s^2]
    lateral_acceleration: float = 3.0                # |v^2 sin(beta) / (L/2)|, the bicycle's [m/s^2]
    jerk: float = 3.0                                # |d a / dt| [m/s^3]
    lateral_jerk: float = 4.0                        # |v^2 d delta / dt / L| (small angles) [m/s^3]


@dataclass(frozen=True)
class EmergencyLimitsConfig(LimitsConfig):
    """The emergency tier: the vehicle's own limits, for when no comfortable plan is collision-free."""

    acceleration: tuple[float, float] = (-5.0, 3.0)  # [m/s^2] (the planner's bounds.acceleration)
    lateral_acceleration: float = 8.0                # [m/s^2]
    jerk: float = 25.0                               # [m/s^3]
    lateral_jerk: float = 40.0                       # [m/s^3]


@dataclass(frozen=True)
class BarrierConfig:
    """The exponential barrier ``q1 exp(q2 c)`` on the scaled constraints."""

    q1: float = 100.0                  # range: > 0
    q2: float = 10.0                   # range: > 0; Newton recovers about 1/q2 of scaled c per iteration
    growth: float = 10.0               # q1 *= growth while a converged plan still violates
    max_updates: int = 1               # how many times q1 may grow in one solve
    violation_tolerance: float = 1e-3  # largest scaled c accepted as feasible (1e-3 of an ellipse's q)
    motion_tolerance: float | None = None  # the same for the limits on the ego's own motion (the control bounds
                                       # and the comfort or emergency limits: a fraction of each limit's scale);
                                       # the collision constraints (obstacles, road edges, the headway floor)
                                       # keep violation_tolerance. None: violation_tolerance
    q2_final: float | None = None      # once a plan converges feasible, the collision constraints' q2 grows (x4)
                                       # up to this: it rides the obstacles and the road's edges as closely as
                                       # the hard-constrained optimum (320: within 5 % of IPOPT's cost on the
                                       # bench); None (or q2): off, the default: in closed loop at junctions the
                                       # margin it gives up cost collisions (see the README)
    level_sharpness: float = 1.0       # range: >= 1; q2 of the rates model's level limits (acceleration,
                                       # lateral acceleration, steering) is this times q2: above 1 plans use
                                       # more of them (5: bends at 2.8 m/s^2 of 3, against 2.45), and leave the
                                       # comfort tier less room when the traffic moves (more collisions at
                                       # junctions, see the README); 1: the margin of every other constraint


@dataclass(frozen=True)
class SolverOptions:
    """Iteration control of the CILQR solver."""

    max_iterations: int = 60           # range: >= 1
    tolerance: float = 1e-4            # stop when the relative cost decrease is below this
    mu_init: float = 1e-6              # Levenberg-Marquardt regularisation of Q_uu, first value
    mu_min: float = 1e-8
    mu_max: float = 1e8
    mu_factor: float = 10.0            # mu grows by this after a failed pass, shrinks after a good one
    line_search_steps: int = 8         # alpha = 1, 1/2, ... tried before mu grows
    armijo: float = 1e-4               # sufficient-decrease fraction of the expected reduction
    time_budget_s: float | None = None # wall-clock budget of one solve [s]; None = unlimited
    cold_start_retries: int = 2        # range: >= 0; a cold solve (no warm start) that ends infeasible is solved
                                       # again from the next best cold manoeuvre, up to this often


@dataclass(frozen=True)
class BehaviourConfig:
    """Closed-loop behaviour around the solver: targets, prediction, lane changes, fallbacks."""

    desired_speed: float | None = None   # [m/s]; None: the ego lane's speed limit
    speed_limit_factor: float = 1.0      # desired speed = factor * lane speed limit (when not set)
    default_speed_limit: float = 30.0    # [m/s] where a lane has no speed limit
    prediction: str = "lane_following"   # "lane_following" or "constant_velocity"
    lateral_prediction_time: float = 1.0 # [s] a vehicle's current lateral speed lasts this long
    prediction_branches: int = 3         # lane following: up to this many ways per vehicle at a junction
    lane_hold_time: float = 3.0          # [s] after a lane change ends, no new one starts
    lane_change_gain: float = 1.0        # [m] a new lane change must promise this much more progress over
                                         # the horizon than staying (MOBIL's incentive, as distance)
    courtesy_deceleration: float = 2.0   # [m/s^2] the new follower may not need to brake harder (MOBIL's b_safe)
    switch_weight: float = 0.05          # on the squared distance between a candidate plan and the last
                                         # plan shifted, summed over the horizon [1 / m^2]: consistency
    lane_span: int = 1                   # candidate lanes reach this many lanes across on each side
    target_lane: int | None = None       # a lane-change command: the lane id to reach, then keep; None: free choice
    min_lane_length: float = 40.0        # [m] a target lane must go on this far ahead of the ego
    perception_range: float = 150.0      # [m] obstacles farther away are left out of planning
    fallback_deceleration: float = 5.0   # [m/s^2] braking in lane when no plan is acceptable
    step_time_budget_s: float | None = None  # [s] wall-clock budget of a planning step's solves; None: none
    strict: bool = False                 # raise instead of falling back (debugging)


@dataclass(frozen=True)
class PlannerConfig:
    """Everything one planning step needs besides the scene."""

    horizon: int = 30                  # planner steps N
    dt: float = 0.2                    # planner step = 1 / policy frequency [s]
    model: str = "bicycle_rates"       # "bicycle_rates" (highway-env's ego through jerk and steering
                                       # rate), "bicycle" (the same car, u = [a, delta]) or "paper"
    substeps: int = 3                  # simulator sub-steps per planner step (bicycle model)
    ego_length: float = 5.0            # [m]
    ego_width: float = 2.0             # [m]
    reference_spacing: float = 2.0     # knot spacing of the fitted reference curves [m]
    lane_change_cost: float = 20.0     # added to a candidate plan per lane it crosses (hysteresis)
    weights: CostWeights = field(default_factory=CostWeights)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    bounds: BoundsConfig = field(default_factory=BoundsConfig)
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    solver: SolverOptions = field(default_factory=SolverOptions)
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    comfort: LimitsConfig = field(default_factory=LimitsConfig)            # the limits plans keep to
    emergency: EmergencyLimitsConfig = field(default_factory=EmergencyLimitsConfig)  # when no comfortable
                                                                                     # plan is collision-free

    def __post_init__(self) -> None:
        _validate(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "PlannerConfig":
        """Build from a nested dict (as read from TOML); unknown keys raise :class:`ConfigError`."""
        return _build(cls, data or {}, "")

    @classmethod
    def from_toml(cls, path: str | Path) -> "PlannerConfig":
        """Load a TOML file; its ``[planner]`` table if it has one, else the whole file."""
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"config file {str(path)!r} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from None
        return cls.from_dict(data.get("planner", data))

    def to_dict(self) -> dict[str, Any]:
        """A plain nested dict (JSON- and TOML-friendly) that :meth:`from_dict` reads back."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "PlannerConfig":
        """A copy with some top-level fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def as_config(config: "PlannerConfig | dict | str | Path | None") -> PlannerConfig:
    """Accept a config object, a nested dict, a TOML path, or None (defaults)."""
    if config is None:
        return PlannerConfig()
    if isinstance(config, PlannerConfig):
        return config
    if isinstance(config, dict):
        return PlannerConfig.from_dict(config)
    if isinstance(config, (str, Path)):
        return PlannerConfig.from_toml(config)
    raise ConfigError(f"config must be a PlannerConfig, a dict, a TOML path or None; got {type(config).__name__}")


def _build(cls, data: Any, prefix: str):
    if not isinstance(data, dict):
        raise ConfigError(f"config section {prefix or '<root>'!r} must be a table/dict; got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f" in section {prefix!r}" if prefix else ""
        raise ConfigError(f"unknown config key(s) {unknown}{where}; allowed: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _build(hint, value, key)
        else:
            kwargs[name] = _coerce(value, hint, key)
    return cls(**kwargs)


def _coerce(value: Any, hint: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {key!r} must be a number; got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {key!r} must be an integer; got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key {key!r} must be true or false; got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {key!r} must be a string; got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ConfigError(f"config key {key!r} must be a list of {len(args)} numbers [low, high]; got {value!r}")
        return tuple(_coerce(v, a, key) for v, a in zip(value, args))
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and type(None) in args:
        if value is None:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), key)
    return value


def _check(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"config key {key!r} = {value!r} is out of range; allowed: {allowed}")


def _positive(value: float) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def _validate(cfg: PlannerConfig) -> None:
    lo, hi = HORIZON_RANGE
    _check(isinstance(cfg.horizon, int) and lo <= cfg.horizon <= hi, "horizon", cfg.horizon, f"integer {lo}..{hi}")
    _check(_positive(cfg.dt) and cfg.dt <= MAX_DT, "dt", cfg.dt, f"0 < dt <= {MAX_DT:g} [s]")
    _check(cfg.model in MODELS, "model", cfg.model, " or ".join(repr(m) for m in MODELS))
    _check(isinstance(cfg.substeps, int) and 1 <= cfg.substeps <= 100, "substeps", cfg.substeps, "integer 1..100")
    _check(_positive(cfg.ego_length), "ego_length", cfg.ego_length, "> 0 [m]")
    _check(_positive(cfg.ego_width), "ego_width", cfg.ego_width, "> 0 [m]")
    _check(_positive(cfg.reference_spacing), "reference_spacing", cfg.reference_spacing, "> 0 [m]")
    _check(math.isfinite(cfg.lane_change_cost) and cfg.lane_change_cost >= 0, "lane_change_cost",
           cfg.lane_change_cost, ">= 0")
    for f in dataclasses.fields(cfg.weights):
        value = getattr(cfg.weights, f.name)
        _check(math.isfinite(value) and value >= 0, f"weights.{f.name}", value, ">= 0")
    s = cfg.safety
    _check(math.isfinite(s.t_safe) and s.t_safe >= 0, "safety.t_safe", s.t_safe, ">= 0 [s]")
    _check(math.isfinite(s.s_safe) and s.s_safe >= 0, "safety.s_safe", s.s_safe, ">= 0 [m]")
    _check(isinstance(s.ego_circles, int) and 1 <= s.ego_circles <= 8, "safety.ego_circles", s.ego_circles, "1..8")
    _check(1.0 < s.lateral_factor <= 3.0, "safety.lateral_factor", s.lateral_factor, "1 < k <= 3")
    _check(math.isfinite(s.road_margin) and s.road_margin >= 0, "safety.road_margin", s.road_margin, ">= 0 [m]")
    for f in dataclasses.fields(cfg.bounds):
        lo, hi = getattr(cfg.bounds, f.name)
        _check(math.isfinite(lo) and math.isfinite(hi) and lo < hi, f"bounds.{f.name}", (lo, hi),
               "finite [low, high] with low < high")
    for name in ("time_headway", "min_time_headway", "standstill_gap"):
        value = getattr(s, name)
        _check(math.isfinite(value) and value >= 0, f"safety.{name}", value, ">= 0")
    _check(s.min_time_headway <= s.time_headway, "safety.min_time_headway", s.min_time_headway,
           f"<= safety.time_headway ({s.time_headway}) [s]")
    for tier in ("comfort", "emergency"):
        lim = getattr(cfg, tier)
        lo, hi = lim.acceleration
        _check(math.isfinite(lo) and math.isfinite(hi) and lo < 0 < hi, f"{tier}.acceleration", (lo, hi),
               "finite [low, high] with low < 0 < high [m/s^2]")
        for name in ("lateral_acceleration", "jerk", "lateral_jerk"):
            _check(_positive(getattr(lim, name)), f"{tier}.{name}", getattr(lim, name), "> 0")
    b = cfg.barrier
    _check(_positive(b.q1), "barrier.q1", b.q1, "> 0")
    _check(_positive(b.q2), "barrier.q2", b.q2, "> 0")
    _check(_positive(b.growth) and b.growth >= 1, "barrier.growth", b.growth, ">= 1")
    _check(isinstance(b.max_updates, int) and b.max_updates >= 0, "barrier.max_updates", b.max_updates, ">= 0")
    _check(math.isfinite(b.violation_tolerance) and b.violation_tolerance >= 0, "barrier.violation_tolerance",
           b.violation_tolerance, ">= 0")
    _check(b.motion_tolerance is None or (math.isfinite(b.motion_tolerance) and b.motion_tolerance >= 0),
           "barrier.motion_tolerance", b.motion_tolerance, "None or a number >= 0")
    _check(math.isfinite(b.level_sharpness) and b.level_sharpness >= 1, "barrier.level_sharpness",
           b.level_sharpness, "a number >= 1")
    _check(b.q2_final is None or (math.isfinite(b.q2_final) and b.q2_final >= b.q2), "barrier.q2_final",
           b.q2_final, f"None or a number >= barrier.q2 ({b.q2!r}); set it with q2 (equal to q2: no sharpening)")
    o = cfg.solver
    _check(isinstance(o.max_iterations, int) and o.max_iterations >= 1, "solver.max_iterations",
           o.max_iterations, "integer >= 1")
    _check(_positive(o.tolerance), "solver.tolerance", o.tolerance, "> 0")
    _check(_positive(o.mu_min) and o.mu_min <= o.mu_init <= o.mu_max, "solver.mu_init", o.mu_init,
           "mu_min <= mu_init <= mu_max, all > 0")
    _check(_positive(o.mu_factor) and o.mu_factor > 1, "solver.mu_factor", o.mu_factor, "> 1")
    _check(isinstance(o.line_search_steps, int) and o.line_search_steps >= 1, "solver.line_search_steps",
           o.line_search_steps, "integer >= 1")
    _check(0 < o.armijo < 1, "solver.armijo", o.armijo, "0 < armijo < 1")
    _check(o.time_budget_s is None or _positive(o.time_budget_s), "solver.time_budget_s", o.time_budget_s,
           "None or > 0 [s]")
    _check(isinstance(o.cold_start_retries, int) and not isinstance(o.cold_start_retries, bool)
           and o.cold_start_retries >= 0, "solver.cold_start_retries", o.cold_start_retries, "integer >= 0")
    h = cfg.behaviour
    _check(h.desired_speed is None or (math.isfinite(h.desired_speed) and h.desired_speed >= 0),
           "behaviour.desired_speed", h.desired_speed, "None (lane speed limit) or >= 0 [m/s]")
    _check(_positive(h.speed_limit_factor), "behaviour.speed_limit_factor", h.speed_limit_factor, "> 0")
    _check(_positive(h.default_speed_limit), "behaviour.default_speed_limit", h.default_speed_limit, "> 0 [m/s]")
    _check(isinstance(h.prediction_branches, int) and not isinstance(h.prediction_branches, bool)
           and 1 <= h.prediction_branches <= 8, "behaviour.prediction_branches", h.prediction_branches,
           "an integer 1..8 (1: the road's own continuation only)")
    _check(h.prediction in ("lane_following", "constant_velocity"), "behaviour.prediction", h.prediction,
           "'lane_following' or 'constant_velocity'")
    for name in ("lateral_prediction_time", "lane_hold_time", "min_lane_length", "lane_change_gain",
                 "courtesy_deceleration", "switch_weight"):
        value = getattr(h, name)
        _check(math.isfinite(value) and value >= 0, f"behaviour.{name}", value, ">= 0")
    _check(isinstance(h.lane_span, int) and 0 <= h.lane_span <= 3, "behaviour.lane_span", h.lane_span, "0..3")
    _check(h.target_lane is None or (isinstance(h.target_lane, int) and not isinstance(h.target_lane, bool)
                                     and h.target_lane >= 0), "behaviour.target_lane",
           h.target_lane, "None (free lane choice) or a lane id >= 0 (highway-env's lane index across the road)")
    _check(_positive(h.perception_range), "behaviour.perception_range", h.perception_range, "> 0 [m]")
    _check(_positive(h.fallback_deceleration), "behaviour.fallback_deceleration", h.fallback_deceleration,
           "> 0 [m/s^2]")
    _check(h.step_time_budget_s is None or _positive(h.step_time_budget_s), "behaviour.step_time_budget_s",
           h.step_time_budget_s, "None or > 0 [s]")
