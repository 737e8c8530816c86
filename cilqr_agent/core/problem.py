"""The optimal-control problem as data: model, start, reference, weights, bounds, road and obstacles.

Shapes are checked here, once, when the problem is built (never inside the solver's loops).

Notation: ``N`` planner steps, states ``X: (N+1, n)`` = ``[px, py, v, theta]`` (and the applied ``[a, delta]``
for the rates model, ``n = 6``), controls ``U: (N, 2)``,
``J`` obstacles, ``C`` circles covering the ego. Obstacle arrays are given for every state index
``k = 0..N`` (the ellipse at step ``k`` sits at the obstacle's predicted pose at time ``k dt``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import PlannerConfig
from .constraints import lateral_acceleration, road_constraints
from .costs import (COMFORT_A_HI, COMFORT_A_LO, COMFORT_JERK, COMFORT_LAT, COMFORT_LAT_JERK, HALF_LENGTH,
                    LATERAL_GAIN, N_WEIGHTS, S_HEADWAY, SPEED_HI, SPEED_LO, T_HEADWAY, V_DES, W_ACC, W_BEYOND,
                    W_DACC, W_DSTEER, W_HEADWAY, W_LEVEL_ACC, W_LEVEL_STEER, W_OFF, W_POINT, W_STEER, W_TERMINAL,
                    W_UNHELD, W_VEL)
from .drivable import RoadProfile
from .dynamics import (ACC_LEVEL, N_CONTROL, N_STATE, STEER_LEVEL, V, VehicleModel, bicycle_steering,
                       held_acceleration)
from ..errors import ProblemError
from ._jit import njit
from .geometry import ego_circles, ellipse_half_axes
from .reference import ReferenceCurve


ELLIPSE_RECOVERY_TIME = 2.0     # [s] an ellipse the ego starts inside grows back to its size over this
ELLIPSE_RECOVERY_SHRINK = 0.95  # it starts this fraction of the size that just touches the ego's circles
UNHELD_WEIGHT = 10.0            # [-] the acceleration level the speed clip would not hold, per the level's own weight
SPEED_SNAP = 0.1                # [m/s] a start speed this close outside the speed range is planned from the range


@dataclass(frozen=True)
class Obstacles:
    """Obstacle ellipses over the horizon.

    Attributes:
        centers: ``(N+1, J, 2)`` predicted centres [m].
        headings: ``(N+1, J)`` predicted headings [rad]; the ellipse's long axis follows it.
        half_axes: ``(N+1, J, 2)`` half axes ``(a, b)`` [m], already inflated for the ego's circles.
    """

    centers: np.ndarray
    headings: np.ndarray
    half_axes: np.ndarray

    @property
    def count(self) -> int:
        return self.centers.shape[1]

    @classmethod
    def none(cls, horizon: int) -> "Obstacles":
        return cls(np.zeros((horizon + 1, 0, 2)), np.zeros((horizon + 1, 0)), np.ones((horizon + 1, 0, 2)))

    @classmethod
    def from_predictions(cls, centers, headings, lengths, widths, speeds, *, ego_radius: float,
                         t_safe: float, s_safe: float, lateral_factor: float) -> "Obstacles":
        """Ellipses for predicted poses ``centers: (N+1, J, 2)``, ``headings: (N+1, J)``.

        ``lengths, widths, speeds: (J,)`` are the obstacles' sizes [m] and speeds [m/s]; see
        :func:`cilqr_agent.core.geometry.ellipse_half_axes` for how the axes are made.
        """
        centers = np.asarray(centers, dtype=np.float64)
        headings = np.asarray(headings, dtype=np.float64)
        if centers.ndim != 3 or centers.shape[2] != 2:
            raise ProblemError(f"obstacle centers have shape {centers.shape}; expected (N+1, J, 2)")
        if headings.shape != centers.shape[:2]:
            raise ProblemError(f"obstacle headings have shape {headings.shape}; expected {centers.shape[:2]}")
        a, b = ellipse_half_axes(lengths, widths, speeds, ego_radius=ego_radius, t_safe=t_safe,
                                 s_safe=s_safe, lateral_factor=lateral_factor)
        J = centers.shape[1]
        if np.shape(a) != (J,):
            raise ProblemError(f"obstacle lengths/widths/speeds must have shape ({J},); got {np.shape(a)}")
        axes = np.broadcast_to(np.stack([a, b], axis=-1), centers.shape).copy()
        return cls(centers, headings, axes)

    @classmethod
    def for_config(cls, centers, headings, lengths, widths, speeds, config: PlannerConfig) -> "Obstacles":
        """:meth:`from_predictions` with the ego circles and safety margins of ``config``."""
        _, radius = ego_circles(config.ego_length, config.ego_width, config.safety.ego_circles)
        s = config.safety
        return cls.from_predictions(centers, headings, lengths, widths, speeds, ego_radius=radius,
                                    t_safe=s.t_safe, s_safe=s.s_safe, lateral_factor=s.lateral_factor)

    def around(self, path_xy, path_heading, config: PlannerConfig, lengths, widths, moving=None,
               held=None) -> "Obstacles":
        """The ellipses, with those the ego cannot keep out of shrunk to let it.

        ``path_xy: (N+1, 2)``, ``path_heading: (N+1,)`` are the ego's poses along its lane while it brakes at once,
        comfortably (:func:`comfortable_braking`); the first is where it is now.

        * An ellipse of a moving obstacle ahead of the ego that this path enters (a vehicle cut in close, or one
          predicted to cut in) is shrunk at each step to ``ELLIPSE_RECOVERY_SHRINK`` of the size that just
          touches the ego's circles there: comfortable braking keeps out of it, and the ellipse is back to its
          size where that braking has opened the gap. The speed-grown margin is what gives way, never the
          obstacle's rectangle grown by a circle's radius: where comfortable braking cannot keep out of that,
          the comfort tier has no plan and the emergency tier brakes harder (or the fallback ladder takes over).
        * Any other ellipse the ego is already inside (a vehicle closing in from behind or beside, a stopped one)
          starts just outside the ego's circles and grows back to its size over ``ELLIPSE_RECOVERY_TIME``;
          that of an obstacle that does not move (``moving`` False) stays shrunk: the ego, which does not
          reverse, could not make room for it to grow. A stopped obstacle ahead is passed or stopped behind
          with its whole margin, not braked up to.
        * A follower ``held`` behind the ego (predicted to stop the standstill gap behind that path) is shrunk at each
          step as an obstacle ahead is: its speed-grown ellipse reaches further than that gap, and a follower
          closing in on a waiting ego would otherwise leave no plan, not even waiting.
        """
        if not self.count:
            return self
        path_xy, path_heading = np.asarray(path_xy, dtype=float), np.asarray(path_heading, dtype=float)
        offsets, radius = ego_circles(config.ego_length, config.ego_width, config.safety.ego_circles)
        q = self._ego_inside(path_xy, path_heading, offsets)  # (N+1, J): < 1 where the path is inside
        grows = np.ones(self.count, dtype=bool) if moving is None else np.asarray(moving, dtype=bool)
        ahead = grows & (np.cos(path_heading[0]) * (self.centers[0, :, 0] - path_xy[0, 0]) +
                         np.sin(path_heading[0]) * (self.centers[0, :, 1] - path_xy[0, 1]) > 0.0)
        if held is not None:
            ahead |= np.asarray(held, dtype=bool)
        factor = np.ones_like(q)
        factor[:, ahead] = np.where(q[:, ahead] < 1.0, np.sqrt(q[:, ahead]) * ELLIPSE_RECOVERY_SHRINK, 1.0)
        inside = ~ahead & (q[0] < 1.0)
        if inside.any():
            t = config.dt * np.arange(self.centers.shape[0])
            start = np.sqrt(q[0, inside]) * ELLIPSE_RECOVERY_SHRINK
            ramp = np.clip(t / ELLIPSE_RECOVERY_TIME, 0.0, 1.0)[:, None] * grows[inside][None, :]
            factor[:, inside] = start[None, :] + (1.0 - start[None, :]) * ramp
        if np.all(factor >= 1.0):
            return self
        floor = np.stack([np.asarray(lengths, dtype=float) / 2 + radius, np.asarray(widths, dtype=float) / 2 + radius],
                         axis=-1)
        axes = np.maximum(self.half_axes * factor[..., None], floor[None])
        return Obstacles(self.centers, self.headings, np.minimum(axes, self.half_axes))

    def _ego_inside(self, path_xy, path_heading, offsets) -> np.ndarray:
        """``q`` of each ellipse at each step for the ego's circle nearest its centre, ``(N+1, J)``: below 1 where
        the ego at ``path_xy[k]`` is inside ellipse ``j`` of step ``k`` (the constraint is ``1 - q <= 0``)."""
        offsets = np.ascontiguousarray(offsets, dtype=np.float64)
        # Only the arithmetic is compiled: sines and cosines stay numpy's, so q is the broadcast formula's to the bit.
        return _circle_nearest_q(path_xy, np.cos(path_heading), np.sin(path_heading), offsets, self.centers,
                                 np.cos(self.headings), np.sin(self.headings), self.half_axes)


@njit
def _circle_nearest_q(path_xy, path_cos, path_sin, offsets, centers, cos_h, sin_h, half_axes):
    """:meth:`Obstacles._ego_inside` as a loop over steps, obstacles and circles (no (N+1, J, C, 2) temporaries)."""
    steps, J = centers.shape[0], centers.shape[1]
    q = np.empty((steps, J))
    for k in range(steps):
        for j in range(J):
            least = np.inf
            for c in range(offsets.shape[0]):
                dx = (path_xy[k, 0] + offsets[c] * path_cos[k]) - centers[k, j, 0]
                dy = (path_xy[k, 1] + offsets[c] * path_sin[k]) - centers[k, j, 1]
                dl = (cos_h[k, j] * dx + sin_h[k, j] * dy) / half_axes[k, j, 0]
                dt = (-sin_h[k, j] * dx + cos_h[k, j] * dy) / half_axes[k, j, 1]
                value = dl * dl + dt * dt
                if value < least or value != value:  # np.min: NaN wins
                    least = value
                    if value != value:
                        break
            q[k, j] = least
    return q


def comfortable_braking(speed: float, acceleration: float, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Distance driven and speed ``(N+1,)`` each when braking at once at the comfort limits (see
    :func:`braking`)."""
    return braking(speed, acceleration, cfg, "comfort")


def braking(speed: float, acceleration: float, cfg: PlannerConfig, tier: str) -> tuple[np.ndarray, np.ndarray]:
    """Distance driven and speed ``(N+1,)`` each when braking at once at a ``tier``'s limits: the acceleration
    falls from ``acceleration`` at the tier's jerk to its deceleration, down to a standstill (the level models,
    which have no jerk: at ``bounds.acceleration``, at once)."""
    if cfg.model == "bicycle_rates":
        limits = getattr(cfg, tier)
        lowest, jerk = limits.acceleration[0], limits.jerk
    else:
        lowest, jerk, acceleration = cfg.bounds.acceleration[0], np.inf, 0.0
    return _braking(max(float(speed), 0.0), float(acceleration), float(lowest), float(jerk), float(cfg.dt),
                    int(cfg.horizon))


@njit
def _braking(v, a, lowest, jerk, dt, horizon):
    dist, speeds = np.empty(horizon + 1), np.empty(horizon + 1)
    s = 0.0
    for k in range(horizon + 1):
        dist[k], speeds[k] = s, v
        a = a - jerk * dt
        a = lowest if lowest > a else a  # max(a, lowest) as Python's, also for a NaN
        s += v * dt
        v = v + a * dt
        v = 0.0 if 0.0 > v else v
    return dist, speeds


@dataclass(frozen=True)
class Problem:
    """One CILQR problem. Build it with :meth:`Problem.build` from a :class:`PlannerConfig`.

    Attributes:
        model: the vehicle model (its ``dt`` is the planner step).
        x0: ``(n,)`` start state.
        horizon: ``N``.
        reference: the curve the offset and tangent speed are measured against.
        weights: ``(N_WEIGHTS,)`` weight vector in the layout of :mod:`cilqr_agent.core.costs`.
        u_min, u_max: ``(2,)`` control bounds.
        road: ``(d_right, d_left)`` lateral offsets of the drivable edges from the reference [m],
            already shrunk by the ego's road margin; ``(-inf, inf)`` for none.
        road_profile: the edges at each arc length of the reference, which the solver reads (shrunk likewise);
            None: ``road`` everywhere.
        road_relief: ``(N+1,)`` how far [m] the corners may be beyond those edges at each step (zeros: nowhere):
            a start already beyond them is given the way back (:func:`road_relief`).
        obstacles: ellipses over the horizon.
        circle_offsets: ``(C,)`` centres of the ego's covering circles along its heading [m].
        ego_half_size: ``(half length, half width)`` of the ego [m], for the road-edge corners.
        q1, q2: barrier parameters.
        level_sharpness: ``q2``'s factor on the rates model's level limits (acceleration, lateral acceleration,
            steering).
        u_prev: ``(2,)`` the levels ``[a, u2]`` applied at the previous planning step (the level models'
            first-step change terms; the rates model's start levels, ``x0[4:6]``).
        reference_points: ``(N+1, 2)`` time-indexed reference points for the ``W_POINT`` term (the paper's
            eq. 23, off unless that weight is set; zeros by default) [m].
        leader_gap_s, floor_gap, floor_time: the headway floor ``gap >= floor_gap + v floor_time`` to the leader
            (see :func:`_headway`).
        braking_shortfall: how far [m] braking at once at the tier's limits leaves the gap to the leader short of
            that floor, at its worst step: braking keeps the gap widest at every step, so where it falls short no
            plan keeps the floor (``-inf``: no leader).
    """

    model: VehicleModel
    x0: np.ndarray
    horizon: int
    reference: ReferenceCurve
    weights: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    road: tuple[float, float]
    obstacles: Obstacles
    circle_offsets: np.ndarray
    ego_half_size: tuple[float, float]
    q1: float
    q2: float
    level_sharpness: float = 1.0
    u_prev: np.ndarray = field(default_factory=lambda: np.zeros(N_CONTROL))
    reference_points: np.ndarray | None = None
    level_bounds: np.ndarray | None = None
    level_scales: np.ndarray = field(default_factory=lambda: np.ones(3))
    steer_bounds: np.ndarray = field(default_factory=lambda: np.array([-np.inf, np.inf]))
    lateral_jerk: float = np.inf
    leader_gap_s: np.ndarray | None = None
    floor_gap: np.ndarray | None = None
    floor_time: float = 0.0
    road_profile: RoadProfile | None = None
    road_relief: np.ndarray | None = None
    braking_shortfall: float = -np.inf

    def __post_init__(self) -> None:
        N = self.horizon
        if not (isinstance(N, (int, np.integer)) and N >= 1):
            raise ProblemError(f"horizon={N!r} must be a positive integer")
        _shape(self.x0, (self.n_state,), "x0")
        if self.level_bounds is None:  # no level limits (the other models, or a problem built by hand)
            object.__setattr__(self, "level_bounds", np.tile([-np.inf, np.inf, np.inf], (N + 1, 1)))
        for name in ("leader_gap_s", "floor_gap", "road_relief"):
            value = np.full(N + 1, np.nan if name == "leader_gap_s" else 0.0) if getattr(self, name) is None \
                else np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            object.__setattr__(self, name, value)
            _shape(value, (N + 1,), name)
        if not (np.all(np.isfinite(self.road_relief)) and np.all(self.road_relief >= 0.0)):
            raise ProblemError("road_relief must be finite and non-negative [m]")
        _shape(self.level_bounds, (N + 1, 3), "level_bounds")
        if not (np.all(self.level_scales > 0) and self.lateral_jerk > 0):
            raise ProblemError("level_scales and lateral_jerk must be positive")
        if not (np.isfinite(self.level_sharpness) and self.level_sharpness >= 1.0):
            raise ProblemError(f"level_sharpness={self.level_sharpness!r} must be a number >= 1 (q2's factor on the "
                               f"level limits; 1: their margin is every other constraint's)")
        _shape(self.weights, (N_WEIGHTS,), "weights")
        points = np.zeros((N + 1, 2)) if self.reference_points is None else self.reference_points
        object.__setattr__(self, "reference_points", np.ascontiguousarray(points, dtype=np.float64))
        _shape(self.reference_points, (N + 1, 2), "reference_points")
        if self.weights[W_POINT] != 0.0 and not np.all(np.isfinite(self.reference_points)):
            raise ProblemError("reference_points must be finite where their weight is set [m]")
        _shape(self.u_min, (N_CONTROL,), "u_min")
        _shape(self.u_max, (N_CONTROL,), "u_max")
        _shape(self.u_prev, (N_CONTROL,), "u_prev")
        if not np.all(self.u_min < self.u_max):
            raise ProblemError(f"control bounds need u_min < u_max; got {self.u_min} and {self.u_max}")
        if not np.all(np.isfinite(self.x0)):
            raise ProblemError(f"x0={self.x0} must be finite")
        if not self.road[0] < self.road[1]:
            raise ProblemError(f"road edges (d_right, d_left)={self.road} need d_right < d_left")
        if self.road_profile is None:
            object.__setattr__(self, "road_profile", RoadProfile.constant(*self.road))
        profile = self.road_profile
        if not (profile.right.shape == profile.left.shape and profile.right.ndim == 1 and profile.right.size >= 2
                and profile.h > 0 and np.isfinite(profile.s0) and np.all(profile.right < profile.left)):
            raise ProblemError("road_profile needs right and left edges of one shape (M >= 2,) with right < left "
                               f"everywhere and a positive spacing; got spacing {profile.h} and "
                               f"{int(np.sum(~(profile.right < profile.left)))} samples where right >= left")
        J = self.obstacles.count
        _shape(self.obstacles.centers, (N + 1, J, 2), "obstacles.centers")
        _shape(self.obstacles.headings, (N + 1, J), "obstacles.headings")
        _shape(self.obstacles.half_axes, (N + 1, J, 2), "obstacles.half_axes")
        if J and not (np.all(np.isfinite(self.obstacles.centers)) and np.all(np.isfinite(self.obstacles.headings))):
            raise ProblemError("obstacle centers and headings must be finite (a static obstacle's heading: use "
                               "its cos_h / sin_h, or 0)")
        if J and not (np.all(np.isfinite(self.obstacles.half_axes)) and np.all(self.obstacles.half_axes > 0)):
            raise ProblemError("obstacle half_axes must be finite and positive [m]")

    @property
    def n_state(self) -> int:
        """The state's size (the model's)."""
        return self.model.n_state

    @classmethod
    def build(cls, x0, reference: ReferenceCurve, config: PlannerConfig | None = None, *,
              desired_speed: float, road: tuple[float, float] = (-np.inf, np.inf),
              road_profile: RoadProfile | None = None, obstacles: Obstacles | None = None, u_prev=None,
              tier: str = "comfort", leader_s=None, leader_length: float = 5.0, headway_recovery=True,
              leader_stopped=None) -> "Problem":
        """Assemble a problem from a config.

        Args:
            x0: ``(4,)`` start state ``[px, py, v, theta]`` (the rates model appends ``u_prev``, the
                levels being applied), or the model's whole state.
            reference: the reference curve.
            config: planner config (defaults if None).
            desired_speed: ``v_des`` [m/s].
            road: ``(d_right, d_left)`` drivable edges as offsets from the reference [m]; the
                config's road margin is taken off both.
            road_profile: the edges along the reference (:func:`~cilqr_agent.core.drivable.road_profile`), the
                margin taken off likewise; None: ``road`` everywhere.
            obstacles: ellipses over the horizon (see :meth:`Obstacles.from_predictions`).
            u_prev: control applied at the previous step (zeros if None).
            tier: ``"comfort"`` or ``"emergency"``: which of the config's limits the rates model keeps to.
            leader_s: ``(N+1,)`` arc length along ``reference`` of the centre of the leader of the plan's lane
                at each step [m] (NaN where there is none); None: no leader.
            leader_length: the leader's length [m].
            headway_recovery: where the floor to the leader gives way if braking at once could not keep it: True
                (every step: the ego's own lane, a close leader, a cut-in), False (none: a lane to move into, no
                cutting in behind its leader), or an ``(N+1,)`` bool array per step.
            leader_stopped: ``(N+1,)`` bool, where the leader stands still (None: nowhere). In both tiers alike
                (the emergency tier must be the looser), the floor gives way to braking at the comfort limits
                behind a moving leader (an emergency is then a plan that would otherwise collide, not one that
                keeps a time gap), and only to braking at the vehicle's own limits behind a stopped one (the
                room to pull out around it is braked for, as hard as it takes).
        """
        cfg = config or PlannerConfig()
        _check_tier(tier)
        w = cfg.weights
        weights = np.zeros(N_WEIGHTS)
        rates = cfg.model == "bicycle_rates"
        u_prev = np.zeros(N_CONTROL) if u_prev is None else np.asarray(u_prev, dtype=np.float64)
        x0 = start_state(x0, cfg, u_prev)
        # Lateral acceleration v^2 sin(beta) / (L/2) ~ v^2 delta / L (bicycle) or v omega (paper), with
        # the start speed standing for the horizon's: a steering weight that grows with v^4 (or v^2).
        v0 = float(x0[V]) if x0.ndim == 1 and x0.shape[0] > V else 0.0
        v0 = v0 if np.isfinite(v0) else 0.0
        lateral_gain = v0 * v0 / cfg.ego_length if cfg.model != "paper" else abs(v0)
        weights[W_OFF], weights[W_VEL], weights[V_DES] = w.offset, w.velocity, float(desired_speed)
        weights[W_TERMINAL] = w.terminal
        weights[W_HEADWAY], weights[T_HEADWAY], weights[S_HEADWAY] = (w.headway, cfg.safety.time_headway,
                                                                       cfg.safety.standstill_gap)
        if rates:
            # The controls are jerk and steering rate (lateral jerk ~ v^2 steering_rate / L); the levels
            # carried in the state take the acceleration and steering weights.
            weights[W_ACC], weights[W_STEER] = w.jerk, w.lateral_jerk * lateral_gain**2
            weights[W_LEVEL_ACC] = w.acceleration
            weights[W_UNHELD] = UNHELD_WEIGHT * w.acceleration
            weights[SPEED_LO], weights[SPEED_HI] = cfg.bounds.speed
            weights[W_LEVEL_STEER] = w.steering + w.lateral_acceleration * lateral_gain**2
            if tier == "emergency":
                c = cfg.comfort
                weights[W_BEYOND] = w.beyond_comfort
                weights[COMFORT_A_LO], weights[COMFORT_A_HI] = c.acceleration
                weights[COMFORT_LAT], weights[COMFORT_JERK], weights[COMFORT_LAT_JERK] = (
                    c.lateral_acceleration, c.jerk, c.lateral_jerk)
                weights[LATERAL_GAIN], weights[HALF_LENGTH] = lateral_gain, cfg.ego_length / 2
        else:
            weights[W_ACC] = w.acceleration
            weights[W_STEER] = w.steering + w.lateral_acceleration * lateral_gain**2
            weights[W_DACC], weights[W_DSTEER] = w.acceleration_change, w.steering_change
        if not np.isfinite(desired_speed):
            raise ProblemError(f"desired_speed={desired_speed!r} must be finite [m/s]")
        second = {"paper": cfg.bounds.yaw_rate, "bicycle": cfg.bounds.steering}.get(cfg.model, cfg.bounds.wide_steering)
        if cfg.model != "paper":
            second = _steering_bounds_for_curvature(second, reference, x0[:N_STATE], cfg)
        offsets, _ = ego_circles(cfg.ego_length, cfg.ego_width, cfg.safety.ego_circles)
        margin = cfg.safety.road_margin
        d_right, d_left = float(road[0]) + margin, float(road[1]) - margin
        model = VehicleModel(cfg.model, dt=cfg.dt, substeps=cfg.substeps, length=cfg.ego_length,
                             v_min=cfg.bounds.speed[0], v_max=cfg.bounds.speed[1])
        limits = getattr(cfg, tier)
        levels = _level_limits(x0, cfg, limits, second) if rates else {}
        if rates:
            u_min = np.array([-limits.jerk, cfg.bounds.steering_rate[0]])
            u_max = np.array([limits.jerk, cfg.bounds.steering_rate[1]])
        else:
            u_min = np.array([cfg.bounds.acceleration[0], second[0]])
            u_max = np.array([cfg.bounds.acceleration[1], second[1]])
        gap_s, floor, shortfall = _headway(x0, reference, cfg, leader_s, leader_length, headway_recovery,
                                           leader_stopped, tier)
        shrunk = RoadProfile.constant(d_right, d_left) if road_profile is None else road_profile.shrunk(margin)
        half_size = (cfg.ego_length / 2, cfg.ego_width / 2)
        return cls(
            model=model,
            x0=x0.copy(),
            horizon=cfg.horizon,
            reference=reference,
            weights=weights,
            u_min=u_min,
            u_max=u_max,
            road=(d_right, d_left),
            road_profile=shrunk,
            road_relief=road_relief(x0, reference, shrunk, half_size, cfg.horizon, cfg.dt),
            obstacles=obstacles if obstacles is not None else Obstacles.none(cfg.horizon),
            circle_offsets=offsets,
            ego_half_size=half_size,
            q1=cfg.barrier.q1,
            q2=cfg.barrier.q2,
            level_sharpness=cfg.barrier.level_sharpness,
            u_prev=u_prev,
            leader_gap_s=gap_s,
            floor_gap=floor,
            floor_time=cfg.safety.min_time_headway,
            braking_shortfall=shortfall,
            **levels,
        )


def start_state(x0, cfg: PlannerConfig, u_prev: np.ndarray) -> np.ndarray:
    """The model's start state from ``x0``: the rates model appends the levels ``u_prev`` to a motion state
    ``[px, py, v, theta]``, as the simulator will hold them; any other ``x0`` is taken as it is."""
    x0 = np.asarray(x0, dtype=np.float64)
    if cfg.model == "bicycle_rates" and x0.shape == (N_STATE,):
        x0 = np.concatenate([x0, u_prev])
        # Outside its speed range the simulator holds the acceleration that brings the speed back, not the one
        # asked for: a car stopped with the brake held accelerates by nothing. The plan starts from that level;
        # from the braking level it could not pull away, the clip swallowing its first jerks (and their gradient).
        lo, hi = cfg.bounds.speed
        x0[ACC_LEVEL] = held_acceleration(x0[V], x0[ACC_LEVEL], lo, hi)
        # A car braked to a stop stands a little below the floor (by one sub-step's braking), where any level
        # short of lifting it is clipped: planned from the floor itself, a level of zero holds it, unclipped.
        if lo - SPEED_SNAP <= x0[V] < lo or hi < x0[V] <= hi + SPEED_SNAP:
            x0[V] = min(max(x0[V], lo), hi)
    return x0


def _check_tier(tier: str) -> None:
    """A :class:`ProblemError` unless ``tier`` is one the config has limits for."""
    if tier not in ("comfort", "emergency"):
        raise ProblemError(f"tier={tier!r}; allowed: 'comfort', 'emergency'")


def braking_shortfall(x0, reference: ReferenceCurve, cfg: PlannerConfig, *, leader_s, leader_length: float = 5.0,
                      headway_recovery=True, leader_stopped=None, tier: str = "comfort", u_prev=None) -> float:
    """The :attr:`Problem.braking_shortfall` of the problem :meth:`Problem.build` would assemble from these arguments,
    without assembling it (a planner screens out lanes by it before building their problems)."""
    _check_tier(tier)
    u_prev = np.zeros(N_CONTROL) if u_prev is None else np.asarray(u_prev, dtype=np.float64)
    return _headway(start_state(x0, cfg, u_prev), reference, cfg, leader_s, leader_length, headway_recovery,
                    leader_stopped, tier)[2]


ROAD_RECOVERY_TIME = 2.0  # [s] a start beyond the road's edges is given this long to come back inside them ...
ROAD_RELIEF_SLACK = 0.1   # [m] ... starting from this much beyond where it stands


def road_relief(x0, reference: ReferenceCurve, profile: RoadProfile, half_size: tuple[float, float], horizon: int,
                dt: float) -> np.ndarray:
    """``(N+1,)`` how far [m] the ego's corners may be beyond the road's edges ``profile`` at each step: zero where
    the start ``x0`` has every corner inside them; otherwise its worst corner's excess (plus ``ROAD_RELIEF_SLACK``),
    shrinking to zero over ``ROAD_RECOVERY_TIME``. Without it, a car that has left the road (or come within its
    margin of the edge) has no feasible plan at all, and the fallback's braking keeps it where it is."""
    relief = np.zeros(horizon + 1)
    if not profile.bounded:
        return relief
    s, d, theta_r = reference.project(np.asarray(x0[:2], dtype=np.float64))
    c, g = np.empty(4), np.empty((4, N_STATE))
    road_constraints(np.asarray(x0, dtype=np.float64), s, d, theta_r, 0.0, 0.0, profile.s0, profile.h,
                     profile.right, profile.left, half_size[0], half_size[1], c, g)
    excess = float(np.max(c))
    if excess > 0.0:
        t = dt * np.arange(horizon + 1)
        relief[:] = (excess + ROAD_RELIEF_SLACK) * np.clip(1.0 - t / ROAD_RECOVERY_TIME, 0.0, 1.0)
    return relief


FLOOR_MARGIN = 1.0  # [m] the floor's give-way exceeds what braking at once leaves short by this


def _headway(x0, reference: ReferenceCurve, cfg: PlannerConfig, leader_s, leader_length: float, recovery,
             stopped, tier: str = "comfort") -> tuple[np.ndarray, np.ndarray, float]:
    """Where the gap to the leader closes at each step, ``(N+1,)`` on the reference's arc length [m] (NaN: no
    leader), the headway floor's gap per step, ``floor_gap`` in ``gap >= floor_gap + v min_time_headway`` [m], and
    how far braking at once at the ``tier``'s limits leaves the gap short of that floor at its worst step after
    the start [m] (``-inf`` without a leader; see ``Problem.braking_shortfall``).

    Where ``recovery`` holds (the ego's own lane), the floor gives way where even braking at once would leave
    the gap short of it: a leader already close, or one predicted to cut in. The braking is at the comfort
    limits behind a moving leader and at the vehicle's own (the emergency tier's) behind a ``stopped`` one, in
    both tiers (see :meth:`Problem.build`).
    The plan then brakes that hard, and the floor holds again once that braking has opened the gap; an
    impossible constraint would leave no plan at all. Elsewhere the floor holds: no cutting in behind the leader
    of a lane to move into.
    """
    N = cfg.horizon
    floor = np.full(N + 1, cfg.safety.standstill_gap)
    if leader_s is None:
        return np.full(N + 1, np.nan), floor, -np.inf
    leader_s = np.asarray(leader_s, dtype=np.float64)
    if leader_s.shape != (N + 1,):
        raise ProblemError(f"leader_s has shape {leader_s.shape}; expected ({N + 1},)")
    recovery = _per_step(recovery, N, "headway_recovery")
    stopped = _per_step(False if stopped is None else stopped, N, "leader_stopped")
    gap_s = leader_s - 0.5 * (leader_length + cfg.ego_length)
    s0, _, _ = reference.project(x0[:2])
    a0 = float(x0[ACC_LEVEL]) if x0.shape[0] > ACC_LEVEL else 0.0
    time_gap = cfg.safety.min_time_headway
    v0 = float(x0[V])
    at_tier = braking(v0, a0, cfg, tier)  # (distance, speed) braking at once at the tier's limits
    if recovery.any():
        dist, speeds = at_tier if tier == "comfort" else comfortable_braking(v0, a0, cfg)
        if stopped.any():  # behind a stopped leader: braking at the vehicle's limits
            hard_dist, hard_speeds = at_tier if tier == "emergency" else braking(v0, a0, cfg, "emergency")
            dist, speeds = np.where(stopped, hard_dist, dist), np.where(stopped, hard_speeds, speeds)
        # The gap that braking at once would leave, minus what the floor needs.
        short_by = gap_s - (s0 + dist) - (cfg.safety.standstill_gap + speeds * time_gap)
        short = recovery & np.isfinite(short_by) & (short_by < FLOOR_MARGIN)
        floor[short] += short_by[short] - FLOOR_MARGIN  # room for the barrier's margin: braking at the limits
                                                        # exactly is the edge of what they allow
    dist, speeds = at_tier
    shortfall = (floor + speeds * time_gap - (gap_s - (s0 + dist)))[1:]
    shortfall = shortfall[np.isfinite(shortfall)]
    return gap_s, floor, float(shortfall.max()) if shortfall.size else -np.inf


def _per_step(flags, N: int, name: str) -> np.ndarray:
    """A bool or an ``(N+1,)`` bool array as ``(N+1,)``."""
    flags = np.asarray(flags, dtype=bool)
    if flags.shape not in ((), (N + 1,)):
        raise ProblemError(f"{name} has shape {flags.shape}; expected a bool or ({N + 1},)")
    return np.broadcast_to(flags, (N + 1,))


RECOVERY_RATE_FRACTION = 0.5  # levels outside a tier's limits come back at this fraction of its rate limits


def _level_limits(x0, cfg: PlannerConfig, limits, steering) -> dict:
    """The rates model's per-step limits on its levels, as :class:`Problem` fields. Levels already outside
    a limit at the start (after an emergency) come back inside at ``RECOVERY_RATE_FRACTION`` of the tier's
    jerk and lateral jerk."""
    N = cfg.horizon
    t = cfg.dt * np.arange(N + 1)
    a0, delta0 = float(x0[ACC_LEVEL]), float(x0[STEER_LEVEL])
    lo, hi = limits.acceleration
    lat0 = abs(float(lateral_acceleration(max(float(x0[V]), 0.0), delta0, cfg.ego_length / 2)[0]))
    back = RECOVERY_RATE_FRACTION * t  # the way back, at part of the rates (the barrier keeps a margin)
    bounds = np.column_stack([np.minimum(lo, a0 + limits.jerk * back), np.maximum(hi, a0 - limits.jerk * back),
                              np.maximum(limits.lateral_acceleration, lat0 - limits.lateral_jerk * back)])
    steer = (min(steering[0], delta0), max(steering[1], delta0))
    return dict(level_bounds=bounds, level_scales=np.array([0.5 * (hi - lo), 0.5 * (steer[1] - steer[0]),
                                                            limits.lateral_acceleration]),
                steer_bounds=np.array(steer, dtype=np.float64), lateral_jerk=float(limits.lateral_jerk))


CURVE_STEERING_MARGIN = 1.5   # steering bound >= this times what the sharpest bend ahead needs
MAX_CURVE_STEERING = 0.7      # [rad] and never more than this (highway-env allows pi/4)
CURVE_LOOK_AHEAD_MIN_SPEED = 5.0  # [m/s] the bends ahead are looked for as far as this speed reaches at least


def _steering_bounds_for_curvature(bounds, reference: ReferenceCurve, x0, cfg: PlannerConfig):
    """Widen the steering bounds where the reference bends more sharply than they allow.

    The kinematic bicycle follows curvature ``kappa`` with ``sin(beta) = kappa L / 2`` and
    ``delta = atan(2 tan(beta))``; a comfortable highway bound (0.25 rad: radius 20 m) cannot take a
    racetrack hairpin, so the bound grows to ``CURVE_STEERING_MARGIN`` times the need there.
    """
    lo, hi = bounds
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (N_STATE,) or not np.all(np.isfinite(x0)):
        return bounds  # Problem's own checks report the bad start state
    s_ego, _, _ = reference.project(x0[:2])
    reach = max(float(x0[2]), CURVE_LOOK_AHEAD_MIN_SPEED) * cfg.horizon * cfg.dt + cfg.ego_length
    kappa = reference.max_curvature(s_ego, s_ego + reach)
    # Following curvature kappa at any speed v is a yaw rate of v kappa: the steering for kappa at 1 m/s.
    need = min(CURVE_STEERING_MARGIN * float(bicycle_steering(kappa, 1.0, cfg.ego_length)), MAX_CURVE_STEERING)
    return (min(lo, -need), max(hi, need))


def _shape(a, shape, name: str) -> None:
    arr = np.asarray(a)
    if arr.shape != tuple(shape):
        raise ProblemError(f"{name} has shape {arr.shape}; expected {tuple(shape)}")
