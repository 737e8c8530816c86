"""Per-episode metrics (outcome, progress, comfort, safety margin, planner), computed from plain arrays of a
:class:`~.episode.Trace`.

Every metric is defined once, as a small pure function of arrays, so that it can be checked on synthetic
traces with answers known by hand; :func:`episode_metrics` assembles them from a ``Trace`` into a flat,
JSON-friendly dict (python ``float``/``int``/``bool``, ``None`` where a value is undefined, e.g. the
time-to-collision of an episode that never closes in on anyone; never NaN or infinity).

Conventions:

* A trace has ``N + 1`` recorded times ``t[0..N]`` (index 0 is the reset) and ``N`` steps; the ego row
  at time ``k`` is ``[x, y, speed, heading]`` and ``others[k]`` is a ``(V, 3)`` array ``[x, y, heading]``.
* Rates of change are forward differences over the step ``dt`` [s]: step ``k`` (``0 <= k < N``) goes from
  time ``k`` to time ``k + 1``. The longitudinal acceleration is taken from the *speed series*
  (``(v[k+1] - v[k]) / dt``): what the car did, including the simulator's speed clipping, not the
  commanded ``controls``.
* Comfort limits are nuPlan's (:data:`NUPLAN_COMFORT`). Two views of comfort are reported: the raw
  per-step differences above (what happened from one step to the next), and nuPlan's own check,
  ``ego_is_comfortable``: six signals smoothed by Savitzky-Golay filters (:func:`nuplan_signals`), an
  episode passing only if every sample of every signal lies strictly inside its limit
  (:func:`nuplan_comfortable`). The filters' windows are given in seconds (nuPlan's 8 and 15 samples
  at 10 Hz), so that they mean the same at the agent's 5 Hz.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
from scipy.signal import savgol_filter

from ..core.geometry import footprint, rectangles_overlap
from ..planning.modes import Mode


@dataclass(frozen=True)
class ComfortLimits:
    """Bounds of comfortable driving (nuPlan's defaults)."""

    a_lon_min: float = -4.05      # [m/s^2]
    a_lon_max: float = 2.40       # [m/s^2]
    a_lat_abs: float = 4.89       # [m/s^2]
    jerk_lon_abs: float = 4.13    # [m/s^3]
    jerk_abs: float = 8.37        # [m/s^3] rate of change of the acceleration's magnitude
    yaw_rate_abs: float = 0.95    # [rad/s]
    yaw_accel_abs: float = 1.93   # [rad/s^2]


NUPLAN_COMFORT = ComfortLimits()


# --------------------------------------------------------------------------------------------------
# Small reductions (empty input -> None)


def max_abs(values: np.ndarray) -> float | None:
    """Largest absolute value of ``values`` (same units), ``None`` when empty."""
    values = np.asarray(values, dtype=float)
    return float(np.max(np.abs(values))) if values.size else None


def rms(values: np.ndarray) -> float | None:
    """Root mean square ``sqrt(mean(values^2))`` (same units), ``None`` when empty."""
    values = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(values**2))) if values.size else None


def share(mask: np.ndarray) -> float | None:
    """Fraction in [0, 1] of ``True`` entries, ``None`` when empty."""
    mask = np.asarray(mask, dtype=bool)
    return float(np.mean(mask)) if mask.size else None


def _finite_min(values: np.ndarray) -> float | None:
    """Smallest finite entry, ``None`` when there is none (NaN marks "undefined at this time")."""
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    return float(finite.min()) if finite.size else None


# --------------------------------------------------------------------------------------------------
# Geometry of contacts


def ego_frame(ego_pose: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Offsets of ``points`` ``(V, >=2)`` in the frame of ``ego_pose`` ``[x, y, speed, heading]``.

    Returns:
        ``(lon, lat)`` [m]: the offset along the ego's heading (positive ahead) and across it (positive
        to the left), one entry per point.
    """
    points = np.atleast_2d(np.asarray(points, dtype=float))
    c, s = math.cos(ego_pose[3]), math.sin(ego_pose[3])
    dx = points[:, 0] - ego_pose[0]
    dy = points[:, 1] - ego_pose[1]
    return c * dx + s * dy, -s * dx + c * dy


def overlapping(ego_pose: np.ndarray, others: np.ndarray, ego_length: float, ego_width: float,
                other_length: float, other_width: float) -> list[int]:
    """Indices of the other vehicles whose footprint overlaps the ego's (touching edges do not count).

    Args:
        ego_pose: ``[x, y, speed, heading]`` of the ego.
        others: ``(V, 3)`` rows ``[x, y, heading]``.
        ego_length, ego_width, other_length, other_width: rectangle sizes [m].
    """
    ego_box = footprint(ego_pose[0], ego_pose[1], ego_pose[3], ego_length, ego_width)
    return [j for j, (x, y, h) in enumerate(np.asarray(others, dtype=float).reshape(-1, 3))
            if rectangles_overlap(ego_box, footprint(x, y, h, other_length, other_width))]


def first_contact(ego: np.ndarray, others: Sequence[np.ndarray], ego_length: float, ego_width: float,
                  other_length: float, other_width: float) -> tuple[int, int] | None:
    """``(time index, vehicle index)`` of the first recorded footprint overlap, ``None`` if there is none.

    When several vehicles overlap at that time, the one whose centre is nearest to the ego's is taken.
    """
    for k, (pose, rows) in enumerate(zip(ego, others)):
        hits = overlapping(pose, rows, ego_length, ego_width, other_length, other_width)
        if hits:
            rows = np.asarray(rows, dtype=float).reshape(-1, 3)
            return k, min(hits, key=lambda j: math.hypot(rows[j, 0] - pose[0], rows[j, 1] - pose[1]))
    return None


def front_contact(ego_pose: np.ndarray, other: np.ndarray, ego_length: float, ego_width: float,
                  other_length: float, other_width: float) -> bool:
    """Whether the other footprint overlaps the ego's *front half*.

    The front half is the rectangle of the ego's width spanning from its centre to its front bumper
    (length ``ego_length / 2``, centred ``ego_length / 4`` ahead of the centre along the heading).
    So a rear-end hit by a follower is not a front contact, a hit into a leader is, and a side contact
    is one when any part of it reaches ahead of the ego's centre.

    Args:
        ego_pose: ``[x, y, speed, heading]``.
        other: ``[x, y, heading]`` of the other vehicle.
        ego_length, ego_width, other_length, other_width: rectangle sizes [m].
    """
    x, y, heading = ego_pose[0], ego_pose[1], ego_pose[3]
    shift = ego_length / 4
    front = footprint(x + shift * math.cos(heading), y + shift * math.sin(heading), heading,
                      ego_length / 2, ego_width)
    return rectangles_overlap(front, footprint(other[0], other[1], other[2], other_length, other_width))


def at_fault(ego: np.ndarray, others: Sequence[np.ndarray], contact: tuple[int, int] | None, *,
             crashed: bool, ego_length: float, ego_width: float, other_length: float,
             other_width: float) -> bool:
    """Whether the ego's first collision is at fault: its front half hit the other vehicle.

    * With a recorded footprint overlap (``contact``), it is :func:`front_contact` of that vehicle at
      that time.
    * With only the simulator's ``crashed`` flag (highway-env detects contacts between recorded times and
      pushes the cars apart), the vehicle nearest to the ego at the last recorded time is taken, and the
      collision is at fault when that vehicle's centre lies ahead of the ego's centre (``lon > 0``).
    * No collision: ``False``.
    """
    if contact is not None:
        k, j = contact
        return front_contact(ego[k], np.asarray(others[k]).reshape(-1, 3)[j], ego_length, ego_width,
                             other_length, other_width)
    rows = np.asarray(others[-1], dtype=float).reshape(-1, 3) if len(others) else np.zeros((0, 3))
    if not crashed or not len(rows):
        return False
    lon, lat = ego_frame(ego[-1], rows)
    return bool(lon[np.argmin(np.hypot(lon, lat))] > 0)


# --------------------------------------------------------------------------------------------------
# Progress


def path_length(xy: np.ndarray) -> float:
    """Distance travelled [m]: the sum of the lengths of the segments between consecutive positions."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) if len(xy) > 1 else 0.0


def mean_speed(speed: np.ndarray) -> float:
    """Mean of the speed samples after the reset (``speed[1:]``; ``speed[0]`` if there is no step) [m/s]."""
    speed = np.asarray(speed, dtype=float)
    return float(np.mean(speed[1:])) if len(speed) > 1 else float(speed[0])


def lane_changes(lanes: Iterable[tuple | None]) -> int:
    """Number of changes of the lane id between consecutive known lanes on the same road.

    ``lanes`` are highway-env lane indices ``(from, to, id)`` or ``None`` (unknown: skipped, so a change
    across a ``None`` still counts). Moving on to the next road segment ``(from, to)`` is not a change.
    """
    count, previous = 0, None
    for lane in lanes:
        if lane is None:
            continue
        lane = tuple(lane)
        if previous is not None and previous[:2] == lane[:2] and previous[2] != lane[2]:
            count += 1
        previous = lane
    return count


# --------------------------------------------------------------------------------------------------
# Comfort


def longitudinal_acceleration(speed: np.ndarray, dt: float) -> np.ndarray:
    """Per step ``(N,)`` [m/s^2]: the forward difference of the speed, ``(v[k+1] - v[k]) / dt``."""
    return np.diff(np.asarray(speed, dtype=float)) / dt


def yaw_rate(heading: np.ndarray, dt: float) -> np.ndarray:
    """Per step ``(N,)`` [rad/s]: the forward difference of the unwrapped heading over ``dt``."""
    return np.diff(np.unwrap(np.asarray(heading, dtype=float))) / dt


def lateral_acceleration(speed: np.ndarray, heading: np.ndarray, dt: float) -> np.ndarray:
    """Per step ``(N,)`` [m/s^2]: ``v * yaw_rate``, with ``v`` the mean speed over the step."""
    speed = np.asarray(speed, dtype=float)
    return 0.5 * (speed[1:] + speed[:-1]) * yaw_rate(heading, dt)


def longitudinal_jerk(speed: np.ndarray, dt: float) -> np.ndarray:
    """Per step from the second on ``(N - 1,)`` [m/s^3]: the difference of the longitudinal
    acceleration over ``dt``; entry ``k`` belongs to step ``k + 1``."""
    return np.diff(longitudinal_acceleration(speed, dt)) / dt


def comfort_masks(a_lon: np.ndarray, a_lat: np.ndarray, jerk: np.ndarray, yaw: np.ndarray,
                  limits: ComfortLimits = NUPLAN_COMFORT) -> dict[str, np.ndarray]:
    """Per step ``(N,)`` booleans: inside each comfort limit, and inside all of them (``"all"``).

    ``jerk`` has ``N - 1`` entries (step 0 has no previous acceleration); step 0 counts as inside the
    jerk limit in ``"all"``, while the ``"jerk_lon"`` mask keeps its ``N - 1`` entries.
    """
    a_lon, a_lat, jerk, yaw = (np.asarray(v, dtype=float) for v in (a_lon, a_lat, jerk, yaw))
    masks = {
        "a_lon": (a_lon >= limits.a_lon_min) & (a_lon <= limits.a_lon_max),
        "a_lat": np.abs(a_lat) <= limits.a_lat_abs,
        "jerk_lon": np.abs(jerk) <= limits.jerk_lon_abs,
        "yaw_rate": np.abs(yaw) <= limits.yaw_rate_abs,
    }
    jerk_per_step = np.concatenate([np.ones(min(len(a_lon), 1), dtype=bool), masks["jerk_lon"]])
    masks["all"] = masks["a_lon"] & masks["a_lat"] & masks["yaw_rate"] & jerk_per_step
    return masks


# --------------------------------------------------------------------------------------------------
# nuPlan's comfort check

SAVGOL_ORDER = 2                  # polynomial order of nuPlan's Savitzky-Golay filters
ACCELERATION_WINDOW_S = 0.8       # [s] smoothing of accelerations (nuPlan: 8 samples at 10 Hz)
JERK_WINDOW_S = 1.5               # [s] derivative of the smoothed accelerations (nuPlan: 15 samples at 10 Hz)
YAW_RATE_WINDOW_S = 0.5           # [s] derivative of the heading (nuPlan: 5 samples at 10 Hz)
YAW_ACCEL_ORDER = 3               # the second derivative of the heading fits a cubic
NUPLAN_UNITS = {"a_lon": "mps2", "a_lat": "mps2", "jerk_lon": "mps3", "jerk": "mps3", "yaw_rate": "radps",
                "yaw_accel": "radps2"}  # the signals, and the unit suffix of their metric keys
NUPLAN_SIGNALS = tuple(NUPLAN_UNITS)


def savgol_window(seconds: float, dt: float, samples: int, order: int = SAVGOL_ORDER) -> int | None:
    """The odd window (in samples) nearest to ``seconds`` at step ``dt``, at least ``order + 1`` wide (the
    narrowest a polynomial of that order can be fitted on) and at most ``samples``; ``None`` when the
    series is too short for any."""
    n = max(int(round(seconds / dt)), order + 1)
    n += 1 - n % 2                      # odd: a centred window
    n = min(n, samples - (1 - samples % 2))
    return n if n > order else None


def _savgol(y: np.ndarray, seconds: float, dt: float, deriv: int = 0, order: int = SAVGOL_ORDER) -> np.ndarray:
    window = savgol_window(seconds, dt, len(y), order)
    if window is None:
        return np.full(len(y), np.nan)
    return savgol_filter(y, window_length=window, polyorder=order, deriv=deriv, delta=dt)


def nuplan_signals(speed: np.ndarray, heading: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """nuPlan's six comfort signals at every recorded time ``(N + 1,)``, Savitzky-Golay filtered.

    * ``a_lon`` [m/s^2]: the smoothed derivative of the speed;
    * ``a_lat`` [m/s^2]: ``v * yaw_rate``, smoothed like ``a_lon``;
    * ``jerk_lon`` [m/s^3]: the smoothed derivative of ``a_lon``;
    * ``jerk`` [m/s^3]: the smoothed derivative of the acceleration's magnitude ``hypot(a_lon, a_lat)``;
    * ``yaw_rate`` [rad/s], ``yaw_accel`` [rad/s^2]: first and second derivatives of the unwrapped heading.

    All NaN when the series is too short for the filters (fewer than 3 or 4 samples).
    """
    speed = np.asarray(speed, dtype=float)
    heading = np.unwrap(np.asarray(heading, dtype=float))
    yaw = _savgol(heading, YAW_RATE_WINDOW_S, dt, deriv=1)
    a_lon = _savgol(speed, ACCELERATION_WINDOW_S, dt, deriv=1)
    a_lat = _savgol(speed * yaw, ACCELERATION_WINDOW_S, dt)
    return {
        "a_lon": a_lon,
        "a_lat": a_lat,
        "jerk_lon": _savgol(a_lon, JERK_WINDOW_S, dt, deriv=1),
        "jerk": _savgol(np.hypot(a_lon, a_lat), JERK_WINDOW_S, dt, deriv=1),
        "yaw_rate": yaw,
        "yaw_accel": _savgol(heading, JERK_WINDOW_S, dt, deriv=2, order=YAW_ACCEL_ORDER),
    }


def nuplan_bounds(limits: ComfortLimits = NUPLAN_COMFORT) -> dict[str, tuple[float, float]]:
    """``(low, high)`` of each of :data:`NUPLAN_SIGNALS`, in its unit."""
    return {"a_lon": (limits.a_lon_min, limits.a_lon_max), "a_lat": (-limits.a_lat_abs, limits.a_lat_abs),
            "jerk_lon": (-limits.jerk_lon_abs, limits.jerk_lon_abs), "jerk": (-limits.jerk_abs, limits.jerk_abs),
            "yaw_rate": (-limits.yaw_rate_abs, limits.yaw_rate_abs),
            "yaw_accel": (-limits.yaw_accel_abs, limits.yaw_accel_abs)}


def nuplan_inside(signals: dict[str, np.ndarray], limits: ComfortLimits = NUPLAN_COMFORT) -> dict[str, np.ndarray]:
    """Per signal, per sample: strictly inside its bounds (nuPlan's test); a NaN sample is not inside."""
    return {name: (signals[name] > lo) & (signals[name] < hi) for name, (lo, hi) in nuplan_bounds(limits).items()}


def nuplan_comfortable(signals: dict[str, np.ndarray], limits: ComfortLimits = NUPLAN_COMFORT) -> bool | None:
    """nuPlan's ``ego_is_comfortable``: every sample of every signal inside its limit; ``None`` when the
    episode is too short to filter."""
    if any(not np.any(np.isfinite(v)) for v in signals.values()):
        return None
    return bool(all(np.all(inside) for inside in nuplan_inside(signals, limits).values()))


def percentile_abs(values: np.ndarray, q: float) -> float | None:
    """The ``q``-th percentile of ``|values|`` over the finite ones (same unit), ``None`` if there is none."""
    values = np.asarray(values, dtype=float)
    values = np.abs(values[np.isfinite(values)])
    return float(np.percentile(values, q)) if values.size else None


def time_headway(gap: np.ndarray, speed: np.ndarray, min_speed: float = 1.0) -> np.ndarray:
    """Per recorded time [s]: the bumper-to-bumper gap to the vehicle ahead over the ego's speed; NaN where
    nobody is ahead or the ego is slower than ``min_speed`` [m/s] (a stopped car has no headway to keep)."""
    gap, speed = np.asarray(gap, dtype=float), np.asarray(speed, dtype=float)
    headway = np.full(gap.shape, np.nan)
    moving = np.isfinite(gap) & (speed >= min_speed)
    headway[moving] = np.maximum(gap[moving], 0.0) / speed[moving]
    return headway


STALL_SPEED = 1.0       # [m/s] slower than this, the ego stands (nearly) still ...
STALL_FREE_GAP = 20.0   # [m] ... with no vehicle this close ahead in its corridor (the road ahead is free) ...
STALL_TIME = 3.0        # [s] ... for this long at a stretch: the episode stalled


def longest_stall(speed: np.ndarray, gap: np.ndarray, dt: float) -> float:
    """The longest stretch [s] at which the ego is slower than ``STALL_SPEED`` while nothing is within
    ``STALL_FREE_GAP`` ahead of it in its corridor (``gap``: :func:`lead_gaps`, NaN where nobody is ahead);
    standing behind a car is queueing, not stalling."""
    free = ~(np.nan_to_num(gap, nan=np.inf) < STALL_FREE_GAP)
    stalled = (np.asarray(speed) < STALL_SPEED) & free
    longest = run = 0
    for still in stalled:
        run = run + 1 if still else 0
        longest = max(longest, run)
    return float(longest * dt)


def per_km(count: int, distance_m: float) -> float | None:
    """``count`` per kilometre driven; ``None`` when nothing was driven."""
    return float(count / (distance_m / 1000.0)) if distance_m > 0 else None


# --------------------------------------------------------------------------------------------------
# Safety margin to the vehicle ahead


def lead_gaps(ego: np.ndarray, others: Sequence[np.ndarray], dt: float, *, ego_length: float,
              ego_width: float, other_length: float, other_width: float,
              corridor_margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Gap to the vehicle ahead in the ego's corridor and its closing speed, per recorded time.

    A vehicle is *ahead in the corridor* at time ``k`` when, in the ego's frame at that time, its
    centre has ``lon > 0`` and ``|lat| < (ego_width + other_width) / 2 + corridor_margin``; the vehicle
    ahead is the one with the smallest ``lon``. Its gap is ``lon - (ego_length + other_length) / 2``
    (bumper to bumper along the ego's heading; negative when the rectangles overlap lengthwise).
    The closing speed is the backward difference of that same vehicle's gap,
    ``(gap[k-1] - gap[k]) / dt`` (positive when closing), where ``gap[k-1]`` is measured the same way
    in the ego's frame at ``k - 1`` whether or not the vehicle was in the corridor then.

    Returns:
        ``(gap, closing)`` ``(N + 1,)`` each [m], [m/s]; NaN where nobody is ahead in the corridor, and
        the closing speed also NaN at time 0 or when the number of other vehicles changed (the rows
        of ``others`` can then no longer be matched).
    """
    n = len(ego)
    gap, closing = np.full(n, np.nan), np.full(n, np.nan)
    half_corridor = (ego_width + other_width) / 2 + corridor_margin
    reach = (ego_length + other_length) / 2
    for k in range(n):
        rows = np.asarray(others[k], dtype=float).reshape(-1, 3)
        if not len(rows):
            continue
        lon, lat = ego_frame(ego[k], rows)
        ahead = np.flatnonzero((lon > 0) & (np.abs(lat) < half_corridor))
        if not ahead.size:
            continue
        j = ahead[np.argmin(lon[ahead])]
        gap[k] = lon[j] - reach
        previous = np.asarray(others[k - 1], dtype=float).reshape(-1, 3) if k > 0 else None
        if previous is not None and len(previous) == len(rows):
            lon_before, _ = ego_frame(ego[k - 1], previous[j:j + 1])
            closing[k] = (lon_before[0] - reach - gap[k]) / dt
    return gap, closing


def time_to_collision(gap: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """Per recorded time [s]: ``max(gap, 0) / closing`` while closing (``closing > 0``), else NaN."""
    gap, closing = np.asarray(gap, dtype=float), np.asarray(closing, dtype=float)
    ttc = np.full(gap.shape, np.nan)
    closing_in = np.isfinite(gap) & np.isfinite(closing) & (closing > 0)
    ttc[closing_in] = np.maximum(gap[closing_in], 0.0) / closing[closing_in]
    return ttc


# --------------------------------------------------------------------------------------------------
# Planner


def percentile_ms(seconds: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile (linear interpolation) of durations given in [s], in [ms]; ``None`` if empty."""
    return float(np.percentile(1e3 * np.asarray(seconds, dtype=float), q)) if len(seconds) else None


def fallbacks(modes: Sequence[str]) -> int:
    """Number of steps that did not drive an accepted plan (fallback plans, braking, errors); a plan of
    the emergency tier is an accepted plan."""
    return sum(1 for mode in modes if Mode(mode).is_fallback)


def emergencies(modes: Sequence[str]) -> int:
    """Number of steps driven by a plan of the emergency tier (no comfortable plan was collision-free)."""
    return sum(1 for mode in modes if mode == Mode.EMERGENCY)


def counts(labels: Sequence[Any]) -> dict[str, int]:
    """How many times each label occurs, keyed by ``str(label)``, sorted by label."""
    return {str(k): int(v) for k, v in sorted(Counter(str(label) for label in labels).items())}


# --------------------------------------------------------------------------------------------------
# Rates over episodes


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate ``successes / n`` (``z = 1.96``: 95 %); ``(0.0, 1.0)`` if ``n == 0``."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n; got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denominator = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


# --------------------------------------------------------------------------------------------------
# One episode


def episode_metrics(trace, *, dt: float, ego_length: float = 5.0, ego_width: float = 2.0,
                    other_length: float = 5.0, other_width: float = 2.0, crashed: bool | None = None,
                    corridor_margin: float = 0.5, limits: ComfortLimits = NUPLAN_COMFORT) -> dict[str, Any]:
    """All the metrics of one episode, from its :class:`~.episode.Trace`.

    Args:
        trace: the episode's records (``ego``, ``others``, ``on_road``, ``lane``, ``t`` per recorded time;
            ``mode``, ``status``, ``step_time_s``, ``solve_time_s``, ``iterations`` per step).
        dt: the step (policy period) [s].
        ego_length, ego_width, other_length, other_width: rectangle sizes [m] (highway-env's 5 x 2).
        crashed: the simulator's collision flag, if known; a collision is either a recorded footprint
            overlap or this flag.
        corridor_margin: added to the half width of the ego's corridor for the vehicle ahead [m].
        limits: comfort limits.

    Returns:
        A flat dict of python scalars or ``None`` (undefined), plus ``modes`` and ``statuses`` count
        dicts. Keys carry their units (``_s``, ``_m``, ``_mps``, ``_mps2``, ``_mps3``, ``_radps``,
        ``_ms``); ``share_*`` are fractions of steps in [0, 1].
    """
    ego = np.asarray(trace.ego, dtype=float).reshape(-1, 4)
    t = np.asarray(trace.t, dtype=float)
    speed, heading = ego[:, 2], ego[:, 3]
    sizes = dict(ego_length=ego_length, ego_width=ego_width, other_length=other_length, other_width=other_width)

    contact = first_contact(ego, trace.others, **sizes)
    collision = contact is not None or bool(crashed)
    end = contact[0] if contact is not None else len(t) - 1

    a_lon = longitudinal_acceleration(speed, dt)
    a_lat = lateral_acceleration(speed, heading, dt)
    jerk = longitudinal_jerk(speed, dt)
    yaw = yaw_rate(heading, dt)
    masks = comfort_masks(a_lon, a_lat, jerk, yaw, limits)

    signals = nuplan_signals(speed, heading, dt)
    inside = nuplan_inside(signals, limits)

    gap, closing = lead_gaps(ego, trace.others, dt, corridor_margin=corridor_margin, **sizes)
    headway = time_headway(gap, speed)[1:]  # after the reset: the steps the driver is responsible for
    stall_s = longest_stall(speed[1:], gap[1:], dt)
    distance = path_length(ego[:, :2])
    changes = lane_changes(trace.lane)
    on_road = np.asarray(trace.on_road, dtype=bool)[1:]  # after the reset too (lane-keeping-v0 places the ego
                                                         # with a corner on its lane's edge)
    iterations = np.asarray(trace.iterations, dtype=float)

    return {
        # outcome
        "collision": collision,
        "at_fault_collision": at_fault(ego, trace.others, contact, crashed=bool(crashed), **sizes),
        "first_contact_time_s": float(t[contact[0]]) if contact is not None else None,
        "off_road": bool(np.any(~on_road)),
        "off_road_steps": int(np.sum(~on_road)),
        # progress
        "steps": int(len(t) - 1),
        "duration_s": float(t[-1] - t[0]),
        "survived_time_s": float(t[end] - t[0]),
        "distance_m": distance,
        "mean_speed_mps": mean_speed(speed),
        "lane_changes": changes,
        "lane_changes_per_km": per_km(changes, distance),
        "longest_stall_s": stall_s,
        "stalled": stall_s >= STALL_TIME - 1e-9,
        # the env's own success, where it defines one (exit taken, arrived); None elsewhere
        "success": getattr(trace, "success", None),
        # comfort
        "a_lon_max_abs_mps2": max_abs(a_lon),
        "a_lon_rms_mps2": rms(a_lon),
        "a_lat_max_abs_mps2": max_abs(a_lat),
        "a_lat_rms_mps2": rms(a_lat),
        "jerk_lon_max_abs_mps3": max_abs(jerk),
        "jerk_lon_rms_mps3": rms(jerk),
        "yaw_rate_max_abs_radps": max_abs(yaw),
        "yaw_rate_rms_radps": rms(yaw),
        **{f"share_comfort_{name}": share(mask) for name, mask in masks.items()},
        # nuPlan's check, on its filtered signals
        "nuplan_comfortable": nuplan_comfortable(signals, limits),
        **{f"nuplan_share_{name}": share(inside[name]) for name in NUPLAN_SIGNALS},
        **{f"nuplan_{name}_p95_{unit}": percentile_abs(signals[name], 95) for name, unit in NUPLAN_UNITS.items()},
        **{f"nuplan_{name}_max_{unit}": percentile_abs(signals[name], 100) for name, unit in NUPLAN_UNITS.items()},
        # safety margin
        "min_ttc_s": _finite_min(time_to_collision(gap, closing)),
        "min_gap_m": _finite_min(gap),
        "min_headway_s": _finite_min(headway),
        "share_headway_below_1s": share(np.isfinite(headway) & (headway < 1.0)),
        # planner
        "planning_ms_p50": percentile_ms(trace.step_time_s, 50),
        "planning_ms_p95": percentile_ms(trace.step_time_s, 95),
        "planning_ms_max": percentile_ms(trace.step_time_s, 100),
        "solve_ms_p50": percentile_ms(trace.solve_time_s, 50),
        "solve_ms_p95": percentile_ms(trace.solve_time_s, 95),
        # the simulator's own step, beside which the planning step is spent
        "env_step_ms_p50": percentile_ms(trace.env_step_time_s, 50),
        "env_step_ms_p95": percentile_ms(trace.env_step_time_s, 95),
        "iterations_mean": float(np.mean(iterations)) if iterations.size else None,
        "iterations_max": int(np.max(iterations)) if iterations.size else None,
        "fallbacks": fallbacks(trace.mode) if len(trace.mode) else None,  # None: the driver does not plan
        "emergencies": emergencies(trace.mode) if len(trace.mode) else None,
        "modes": counts(trace.mode),
        "statuses": counts(trace.status),
    }
