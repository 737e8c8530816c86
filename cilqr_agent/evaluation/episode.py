"""One episode: make the env, drive it (the CILQR policy, or a baseline driver), record a trace, summarise.

    >>> from cilqr_agent import run_episode
    >>> result = run_episode("highway-fast-v0", seed=0, env_config={"vehicles_count": 5, "duration": 5})
    >>> sorted(result.summary)[:3]
    ['crashed', 'distance_m', 'duration_s']
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import metrics
from .._version import __version__
from ..config import PlannerConfig, as_config
from .drivers import make_driver
from ..agent.drawing import draw_plans as plans_drawing
from ..agent.environment import DEFAULT_EPISODE_DURATION_S, make_env
from .failures import FailureCapture
from ..core.geometry import footprint

DEFAULT_MAX_DURATION = DEFAULT_EPISODE_DURATION_S  # [s] make_env gives envs without a duration this one


@dataclass
class Trace:
    """Per-step records of an episode (time ``t`` after each ``env.step``; index 0 is the reset).

    The planner's fields (``mode`` to ``plans``) are filled only when the driver plans (``cilqr``).
    """

    t: list[float] = field(default_factory=list)              # [s]
    ego: list[np.ndarray] = field(default_factory=list)       # [x, y, speed, heading]
    action: list[np.ndarray] = field(default_factory=list)    # the action sent, in [-1, 1]^2
    controls: list[np.ndarray] = field(default_factory=list)  # [a, delta] the simulator applied
    mode: list[str] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    lane: list[tuple] = field(default_factory=list)           # ego lane index after the step
    step_time_s: list[float] = field(default_factory=list)    # policy call wall time [s]
    env_step_time_s: list[float] = field(default_factory=list)  # env.step wall time [s] (an IDM ego drives in it)
    solve_time_s: list[float] = field(default_factory=list)   # solver time of the step [s]
    iterations: list[int] = field(default_factory=list)       # solver iterations, all candidates of the step
    others: list[np.ndarray] = field(default_factory=list)    # (V, 3) other vehicles [x, y, heading]
    plans: list[Any] = field(default_factory=list)            # the Plan behind each action (or None)
    on_road: list[bool] = field(default_factory=list)         # all four corners of the ego on a lane
    reward: list[float] = field(default_factory=list)
    success: bool | None = None  # the env's success (see env_success) at any step; None where it defines none


@dataclass
class EpisodeResult:
    env_id: str
    seed: int
    config: PlannerConfig
    trace: Trace
    summary: dict[str, Any]
    policy: str = "cilqr"
    dt: float = 0.2                                          # the env's policy period [s]
    metrics: dict[str, Any] = field(default_factory=dict)   # cilqr_agent.evaluation.metrics.episode_metrics
    failures: list[dict] = field(default_factory=list)      # captured events (see cilqr_agent.evaluation.failures)


def run_episode(env_id: str = "highway-fast-v0", seed: int = 0, config: PlannerConfig | dict | str | None = None,
                env_config: dict | None = None, *, policy: str = "cilqr",
                constant_controls: tuple[float, float] = (0.0, 0.0), video: str | Path | None = None,
                plot: str | Path | None = None, max_duration: float | None = None, progress: bool = False,
                capture_steps_before: int | None = None, capture_max_events: int = 20,
                draw_plans: bool = True) -> EpisodeResult:
    """Drive one episode.

    Args:
        env_id: a highway-env id (or one registered by others).
        seed: the env's reset seed (reproduces the traffic).
        config: planner config (object, dict, TOML path or None).
        env_config: highway-env config on top of the agent's settings (see :func:`make_env`).
        policy: ``"cilqr"``, ``"idm"`` (highway-env's IDM/MOBIL driver in the ego's place) or
            ``"constant"`` (a fixed control, ``constant_controls`` = ``[a, delta]`` [m/s^2, rad]).
        video: a folder to write an MP4 of the episode into (gymnasium's ``RecordVideo``, needs moviepy).
        plot: write a trajectory plot (PNG) to this path.
        max_duration: stop after this much simulated time [s]; default: the env's ``duration`` when it
            has one, else 40 s.
        progress: print a line every simulated second.
        capture_steps_before: with ``cilqr``, keep the planning snapshots of this many steps before
            every collision and every fallback (and of that step itself) in ``result.failures``.
        capture_max_events: at most this many captured events per episode (the count of all is kept).
        draw_plans: with a video and ``cilqr``, draw the plans, the other candidates and the obstacle ellipses
            on its frames (see :func:`cilqr_agent.agent.drawing.draw_plans`).
    """
    cfg = as_config(config)
    env = make_env(env_id, env_config, render_mode="rgb_array" if video else None)
    if video:
        env = _record_video(env, Path(video), f"{env_id}-seed{seed}", fps=env.unwrapped.config["policy_frequency"])
    drawing = None
    try:
        driver = make_driver(policy, env, cfg, constant_controls)
        if video and draw_plans and driver.plans:
            drawing = plans_drawing(env, driver.policy)
        capture = None
        if capture_steps_before is not None and driver.plans:
            capture = FailureCapture(capture_steps_before, capture_max_events, env_id=env_id, seed=seed,
                                     package_version=__version__)
        return _drive(env, env_id, seed, driver, max_duration, plot, progress, capture)
    finally:
        if drawing is not None:
            drawing.close()
        env.close()


def _drive(env, env_id, seed, driver, max_duration, plot, progress, capture) -> EpisodeResult:
    obs, _ = env.reset(seed=seed)
    driver.start(env)
    base = env.unwrapped
    duration = max_duration or base.config.get("duration") or DEFAULT_MAX_DURATION
    dt = 1.0 / base.config["policy_frequency"]
    trace = Trace()
    _record(trace, base, 0.0)
    wall0 = time.perf_counter()
    terminated = truncated = False
    t, step = 0.0, 0
    while not (terminated or truncated) and t < duration - 1e-9:
        action = driver.act(obs)
        t_env = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        trace.env_step_time_s.append(time.perf_counter() - t_env)
        t += dt
        _record(trace, base, t, action, reward, driver)
        reached = env_success(base)
        if reached is not None:
            trace.success = bool(trace.success) or reached
        if capture is not None:
            capture.after_step(step, round(t, 9), driver.policy, crashed=bool(base.vehicle.crashed))
        step += 1
        if progress and abs(t - round(t)) < dt / 2:
            print(f"  t={t:5.1f}s  x={trace.ego[-1][0]:8.1f}  v={trace.ego[-1][2]:5.2f}  "
                  f"mode={trace.mode[-1] if trace.mode else driver.name}")
    wall = time.perf_counter() - wall0
    crashed = bool(base.vehicle.crashed)
    ego = base.vehicle
    m = metrics.episode_metrics(trace, dt=dt, crashed=crashed, ego_length=ego.LENGTH, ego_width=ego.WIDTH)
    summary = summarise(m, driver, crashed=crashed, wall_time_s=wall)
    summary.update(env_id=env_id, seed=seed, policy=driver.name, terminated=bool(terminated),
                   truncated=bool(truncated))
    result = EpisodeResult(env_id=env_id, seed=seed, config=driver.config, trace=trace, summary=summary,
                           policy=driver.name, dt=dt, metrics=m, failures=capture.events if capture else [])
    if capture is not None:
        summary["failure_events"] = capture.event_count
    if plot:
        from .plots import plot_episode

        plot_episode(result, base.road, Path(plot))
    return result


def _record(trace: Trace, base, t: float, action=None, reward=None, driver=None) -> None:
    ego = base.vehicle
    trace.t.append(t)
    trace.ego.append(np.array([ego.position[0], ego.position[1], ego.speed, ego.heading]))
    trace.lane.append(tuple(ego.lane_index) if ego.lane_index is not None else None)
    trace.on_road.append(footprint_on_road(base.road, ego))
    trace.others.append(np.array([[v.position[0], v.position[1], v.heading] for v in base.road.vehicles
                                  if v is not ego]).reshape(-1, 3))
    if action is None:
        return
    trace.action.append(np.asarray(action, dtype=float))
    trace.controls.append(driver.applied_controls(base, action))
    trace.reward.append(float(reward))
    if not driver.plans:
        return
    policy = driver.policy
    plan = policy.last_plan
    trace.mode.append(policy.last_mode)
    trace.status.append(plan.status.value if plan is not None else "none")
    trace.step_time_s.append(policy.diagnostics.step_times_s[-1])
    trace.solve_time_s.append(plan.solve_time_s if plan is not None else 0.0)
    trace.iterations.append(sum(c.result.total_iterations for c in plan.candidates) if plan is not None else 0)
    trace.plans.append(plan)


def env_success(base) -> bool | None:
    """The env's own success now, where it defines one: exit-v0's (the ego in the exit lane or on the exit
    road: ``ExitEnv._is_success``) and the intersections' (``has_arrived``: 25 m along the exit lane); None
    for the other envs, which define none."""
    from highway_env.envs.exit_env import ExitEnv
    from highway_env.envs.intersection_env import IntersectionEnv

    if isinstance(base, ExitEnv):
        return bool(base._is_success())
    if isinstance(base, IntersectionEnv):
        return bool(base.has_arrived(base.vehicle))
    return None


def footprint_on_road(road, vehicle) -> bool:
    """Whether every corner of the vehicle's footprint lies on some lane of the road.

    highway-env's own ``vehicle.on_road`` tests the centre point only.
    """
    corners = footprint(vehicle.position[0], vehicle.position[1], vehicle.heading, vehicle.LENGTH, vehicle.WIDTH)
    lanes = road.network.lanes_list()
    return all(any(lane.on_lane(corner) for lane in lanes) for corner in corners)


def summarise(m: dict[str, Any], driver, *, crashed: bool, wall_time_s: float) -> dict[str, Any]:
    """The printed summary of an episode, from its :func:`~cilqr_agent.evaluation.metrics.episode_metrics` ``m`` (the
    planner's entries are None for a driver that does not plan)."""
    planner = {key: m[key] for key in ("planning_ms_p50", "planning_ms_p95", "solve_ms_p50", "solve_ms_p95")}
    planner.update(fallbacks=None, modes=None, errors=[])
    if driver.plans:
        diag = driver.policy.diagnostics
        planner.update(fallbacks=int(diag.fallbacks), modes=dict(diag.modes), errors=list(diag.errors))
    return {
        "crashed": crashed,
        "steps": m["steps"],
        "duration_s": m["duration_s"],
        "distance_m": m["distance_m"],
        "mean_speed": m["mean_speed_mps"],
        "off_road_steps": m["off_road_steps"],
        "lane_changes": m["lane_changes"],
        **planner,
        "env_step_ms_p50": m["env_step_ms_p50"],  # the simulator's, for every driver
        "env_step_ms_p95": m["env_step_ms_p95"],
        "wall_time_s": wall_time_s,
    }


def format_summary(summary: dict[str, Any]) -> str:
    """A few readable lines."""
    lines = [
        f"env {summary.get('env_id')}  seed {summary.get('seed')}  policy {summary.get('policy', 'cilqr')}  "
        f"{'CRASHED' if summary['crashed'] else 'no collision'}  "
        f"{summary['duration_s']:.1f} s simulated in {summary['wall_time_s']:.1f} s",
        f"distance {summary['distance_m']:.1f} m  mean speed {summary['mean_speed']:.2f} m/s  "
        f"lane changes {summary['lane_changes']}  off-road steps {summary['off_road_steps']}",
    ]
    if summary.get("planning_ms_p50") is not None:
        lines += [
            f"planning step p50 {summary['planning_ms_p50']:.2f} ms  p95 {summary['planning_ms_p95']:.2f} ms  "
            f"(solver p50 {summary['solve_ms_p50']:.2f} ms  p95 {summary['solve_ms_p95']:.2f} ms)",
            f"fallbacks {summary['fallbacks']}  modes {summary['modes']}",
        ]
    if summary.get("env_step_ms_p50") is not None:
        lines.append(f"env.step (the simulator) p50 {summary['env_step_ms_p50']:.2f} ms  "
                     f"p95 {summary['env_step_ms_p95']:.2f} ms")
    if summary.get("errors"):
        lines.append(f"errors caught: {summary['errors'][:3]}")
    return "\n".join(lines)


def _record_video(env, folder: Path, name: str, fps: float):
    """gymnasium's RecordVideo into ``folder`` (``<name>-episode-0.mp4``), one frame per step, real time."""
    from gymnasium.wrappers import RecordVideo

    try:
        import moviepy  # noqa: F401  (RecordVideo writes with moviepy)
    except ImportError:
        raise RuntimeError("a video needs moviepy: pip install 'cilqr-agent[video]'") from None
    folder.mkdir(parents=True, exist_ok=True)
    return RecordVideo(env, video_folder=str(folder), name_prefix=name, episode_trigger=lambda e: True,
                       disable_logger=True, fps=int(round(fps)))
