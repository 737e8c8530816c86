"""Plots of episodes (matplotlib, headless): the road, the ego's path, the other vehicles, and some
planned horizons with their obstacle ellipses."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_road(ax, road, xlim, ylim, spacing: float = 2.0) -> None:
    """Lane edges of every lane of ``road.network`` that enters the window."""
    for lane in road.network.lanes_list():
        s = np.arange(0.0, lane.length + spacing, spacing)
        centre = np.array([lane.position(si, 0.0) for si in s])
        inside = ((centre[:, 0] > xlim[0] - 50) & (centre[:, 0] < xlim[1] + 50)
                  & (centre[:, 1] > ylim[0] - 50) & (centre[:, 1] < ylim[1] + 50))
        if not inside.any():
            continue
        for side in (-0.5, 0.5):
            edge = np.array([lane.position(si, side * lane.width_at(si)) for si in s[inside]])
            ax.plot(edge[:, 0], edge[:, 1], color="0.6", lw=0.6, zorder=1)


def draw_ellipses(ax, plan, scene_obstacles, k: int, color="tab:red") -> None:
    """The obstacle ellipses the plan's problem used at step ``k``."""
    from matplotlib.patches import Ellipse

    cand = next((c for c in plan.candidates if c.lane == plan.lane), None)
    if cand is None:
        return
    obs = cand.problem.obstacles
    for j in range(obs.count):
        (cx, cy), (a, b) = obs.centers[k, j], obs.half_axes[k, j]
        ax.add_patch(Ellipse((cx, cy), 2 * a, 2 * b, angle=np.degrees(obs.headings[k, j]), fill=False,
                             ec=color, lw=0.6, alpha=0.7, zorder=3))


def plot_episode(result, road, path: Path, n_plans: int = 4) -> Path:
    """Top-down trajectory plot of an episode, written as PNG to ``path``."""
    plt = _pyplot()
    trace = result.trace
    ego = np.array(trace.ego)
    xlim = (ego[:, 0].min() - 30, ego[:, 0].max() + 60)
    ylim = (ego[:, 1].min() - 15, ego[:, 1].max() + 15)
    fig, (ax, ax_speed) = plt.subplots(2, 1, figsize=(16, 8), gridspec_kw={"height_ratios": [3, 1]})
    draw_road(ax, road, xlim, ylim)
    for others in trace.others[:: max(1, len(trace.others) // 40)]:
        if len(others):
            ax.scatter(others[:, 0], others[:, 1], s=2, color="0.7", zorder=2)
    sc = ax.scatter(ego[:, 0], ego[:, 1], c=ego[:, 2], s=6, cmap="viridis", zorder=4)
    fig.colorbar(sc, ax=ax, label="ego speed [m/s]")
    steps = [i for i, p in enumerate(trace.plans) if p is not None]
    for i in steps[:: max(1, len(steps) // n_plans)][:n_plans]:
        plan = trace.plans[i]
        ax.plot(plan.xy[:, 0], plan.xy[:, 1], color="tab:orange", lw=1.2, zorder=5)
        draw_ellipses(ax, plan, None, 0)
        others = trace.others[i]
        if len(others):
            near = np.abs(others[:, 0] - ego[i, 0]) < 80
            ax.scatter(others[near, 0], others[near, 1], marker="s", s=12, color="tab:blue", zorder=5)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    stretched = (xlim[1] - xlim[0]) > 6 * (ylim[1] - ylim[0])
    if not stretched:
        ax.set_aspect("equal")
    ax.invert_yaxis()  # highway-env draws +y downwards
    s = result.summary
    ax.set_title(f"{result.env_id} seed {result.seed}: {'CRASHED' if s['crashed'] else 'no collision'}, "
                 f"{s['distance_m']:.0f} m, mean {s['mean_speed']:.1f} m/s; orange: planned horizons, "
                 "red: their obstacle ellipses at the planning time")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]" + (" (stretched)" if stretched else ""))
    ax_speed.plot(trace.t, ego[:, 2], label="speed [m/s]")
    if trace.controls:
        controls = np.array(trace.controls)
        ax_speed.plot(trace.t[1:], controls[:, 0], label="acceleration [m/s^2]")
        ax_speed.plot(trace.t[1:], 10 * controls[:, 1], label="10 x steering [rad]")
    ax_speed.set_xlabel("t [s]")
    ax_speed.legend(loc="upper right", fontsize=8)
    ax_speed.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------------
# Evaluation reports (records of cilqr_agent.evaluation.runner, drawn for cilqr_agent.evaluation.report)

POLICY_COLORS = {"cilqr": "tab:blue", "idm": "tab:green", "constant": "tab:gray"}
DISTRIBUTION_METRICS = (
    ("mean_speed_mps", "mean speed [m/s]"), ("distance_m", "distance [m]"),
    ("survived_time_s", "survived time [s]"), ("share_comfort_all", "steps inside comfort limits"),
    ("a_lat_max_abs_mps2", "max |a_lat| [m/s^2]"), ("jerk_lon_max_abs_mps3", "max |jerk_lon| [m/s^3]"),
    ("min_ttc_s", "min time-to-collision [s]"), ("min_gap_m", "min gap ahead [m]"),
)


def _save(fig, path: Path, caption: str | None) -> Path:
    if caption:
        fig.text(0.005, 0.005, caption, fontsize=7, color="0.4")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def plot_distributions(records, policies, path: Path, caption: str | None = None) -> Path:
    """Box plots (with every episode as a dot) of the main metrics, one box per policy."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    rng = np.random.default_rng(0)  # jitter of the dots only
    for ax, (key, label) in zip(axes.ravel(), DISTRIBUTION_METRICS):
        data = [np.array([r.row[key] for r in records if r.policy == p and r.row[key] is not None], dtype=float)
                for p in policies]
        positions = np.arange(1, len(policies) + 1)
        ax.boxplot([d if d.size else [np.nan] for d in data], positions=positions, widths=0.5, showfliers=False)
        for x, d, p in zip(positions, data, policies):
            ax.scatter(x + rng.uniform(-0.15, 0.15, d.size), d, s=8, alpha=0.6, color=POLICY_COLORS.get(p, "k"))
        ax.set_xticks(positions, policies)
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("per-episode metrics by policy (one dot per episode; TTC only where the ego closed in on a leader)")
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    return _save(fig, path, caption)


def plot_time_series(records, path: Path, caption: str | None = None) -> Path:
    """Speed, longitudinal and lateral acceleration, longitudinal jerk and the lateral position over time, one
    line per policy, with nuPlan's comfort limits; the steps a planner drove in its emergency tier are shaded
    orange, its fallback steps grey."""
    plt = _pyplot()
    fig, axes = plt.subplots(5, 1, figsize=(12, 12), sharex=True)
    for r in records:
        s, color = r.series, POLICY_COLORS.get(r.policy, "k")
        t = np.asarray(s["t"])
        label = f"{r.policy}{' (collision)' if r.row['collision'] else ''}"
        axes[0].plot(t, s["speed"], color=color, label=label)
        axes[1].step(t[:-1], s["a_lon"], where="post", color=color)
        axes[2].step(t[:-1], s["a_lat"], where="post", color=color)
        axes[3].step(t[1:-1], s["jerk_lon"], where="post", color=color)
        axes[4].plot(t, np.asarray(s["xy"])[:, 1], color=color)
        _shade_modes(axes, t, s.get("modes", []))
    from .metrics import NUPLAN_COMFORT as lim

    for ax, bounds in ((axes[1], (lim.a_lon_min, lim.a_lon_max)), (axes[2], (-lim.a_lat_abs, lim.a_lat_abs)),
                       (axes[3], (-lim.jerk_lon_abs, lim.jerk_lon_abs))):
        for b in bounds:
            ax.axhline(b, color="tab:red", lw=0.7, ls="--")
    for ax, label in zip(axes, ("speed [m/s]", "a_lon [m/s^2]", "a_lat [m/s^2]", "jerk_lon [m/s^3]",
                                "y [m] (lane changes)")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[4].invert_yaxis()  # highway-env draws +y downwards
    axes[0].legend(loc="lower right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("time series (red dashed: nuPlan's comfort limits; orange: emergency tier; grey: fallback)")
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    return _save(fig, path, caption)


def _shade_modes(axes, t: np.ndarray, modes) -> None:
    """Shade the steps driven in the emergency tier (orange) and by a fallback (grey) on every axis."""
    from ..planning.modes import Mode

    for k, mode in enumerate(modes):
        mode = Mode(mode)
        if mode is Mode.PLANNED or k + 1 >= len(t):
            continue
        color = "tab:orange" if mode is Mode.EMERGENCY else "0.6"
        for ax in axes:
            ax.axvspan(t[k], t[k + 1], color=color, alpha=0.25, lw=0)


def plot_trajectories(records, env_id: str, env_config: dict | None, seed: int, path: Path,
                      caption: str | None = None) -> Path:
    """Top-down ego paths of each policy on one seed's road (a panel per policy), coloured by speed,
    with the other vehicles every half second in grey."""
    from ..agent.environment import make_env

    env = make_env(env_id, env_config)
    env.reset(seed=seed)  # the same road as the episodes had
    road = env.unwrapped.road
    plt = _pyplot()
    xy_all = np.concatenate([np.asarray(r.series["xy"]) for r in records])
    xlim = (xy_all[:, 0].min() - 30, xy_all[:, 0].max() + 60)
    ylim = (xy_all[:, 1].min() - 15, xy_all[:, 1].max() + 15)
    stretched = (xlim[1] - xlim[0]) > 6 * (ylim[1] - ylim[0])
    fig, axes = plt.subplots(len(records), 1, figsize=(16, 2.6 * len(records) + 1 if stretched else 6 * len(records)),
                             squeeze=False)
    top_speed = max(float(np.max(r.series["speed"])) for r in records)
    for ax, r in zip(axes[:, 0], records):
        draw_road(ax, road, xlim, ylim)
        for others in r.series["others"]:
            if len(others):
                ax.scatter(others[:, 0], others[:, 1], s=2, color="0.7", zorder=2)
        xy = np.asarray(r.series["xy"])
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=r.series["speed"], s=5, cmap="viridis", vmin=0, vmax=top_speed, zorder=4)
        urgent = [k for k, mode in enumerate(r.series.get("modes", [])) if mode == "emergency"]
        if urgent:
            ax.scatter(xy[urgent, 0], xy[urgent, 1], s=18, facecolors="none", edgecolors="tab:orange", zorder=5,
                       label="emergency tier")
            ax.legend(loc="upper right", fontsize=8)
        if r.row["collision"]:
            ax.scatter(*xy[-1], marker="x", s=80, color="tab:red", zorder=6, label="collision")
            ax.legend(loc="upper right", fontsize=8)
        fig.colorbar(sc, ax=ax, label="speed [m/s]")
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        if not stretched:
            ax.set_aspect("equal")
        ax.invert_yaxis()  # highway-env draws +y downwards
        ax.set_title(f"{r.policy}: {r.row['distance_m']:.0f} m, mean {r.row['mean_speed_mps']:.1f} m/s"
                     f"{', collision' if r.row['collision'] else ''}{', off-road' if r.row['off_road'] else ''}",
                     fontsize=10)
        ax.set_ylabel("y [m]" + (" (stretched)" if stretched else ""))
    axes[-1, 0].set_xlabel("x [m]")
    env.close()
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    return _save(fig, path, caption)


def plot_replay(replay, path: Path) -> Path:
    """Top-down view of a replayed snapshot: lanes, the obstacles and their ellipses at a few horizon
    steps, every candidate's planned path (the planner's choice thick) and the ego's footprint."""
    from matplotlib.patches import Ellipse, Polygon

    from ..core.geometry import footprint
    from ..planning.snapshot import parse_snapshot

    plt = _pyplot()
    scene = parse_snapshot(replay.snapshot)
    plan = replay.plan
    fig, (ax, ax_u) = plt.subplots(2, 1, figsize=(14, 8), gridspec_kw={"height_ratios": [2, 1]})
    for lane in scene.lanes:
        c = lane.center
        ax.plot(c[:, 0], c[:, 1], color="0.8", lw=0.6, ls="--")
        tangent = np.gradient(c, axis=0)
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.maximum(np.hypot(*tangent.T), 1e-9)[:, None]
        for side in (-0.5, 0.5):
            edge = c + side * lane.width * normal
            ax.plot(edge[:, 0], edge[:, 1], color="0.5", lw=0.6)
    chosen = next((c for c in plan.candidates if c.lane == plan.lane), None)
    if chosen is not None:
        obs = chosen.problem.obstacles
        steps = sorted({0, obs.centers.shape[0] // 2, obs.centers.shape[0] - 1})
        for j in range(obs.count):
            for k in steps:
                (cx, cy), (a, b) = obs.centers[k, j], obs.half_axes[k, j]
                ax.add_patch(Ellipse((cx, cy), 2 * a, 2 * b, angle=np.degrees(obs.headings[k, j]), fill=False,
                                     ec="tab:red", lw=0.7, alpha=1.0 if k == 0 else 0.4))
    for ob in scene.obstacles:
        ax.add_patch(Polygon(footprint(ob.x, ob.y, ob.heading, ob.length, ob.width), color="tab:red", alpha=0.5))
    ego = scene.ego
    ax.add_patch(Polygon(footprint(ego.x, ego.y, ego.heading, ego.length, ego.width), color="tab:blue", alpha=0.6))
    for c in plan.candidates:
        X = c.result.states
        ax.plot(X[:, 0], X[:, 1], lw=2.5 if c.lane == plan.lane else 1.0,
                label=f"lane {c.lane}: cost {c.result.cost:.2f}, violation {c.result.max_violation:.3f}")
    xy = np.concatenate([c.result.states[:, :2] for c in plan.candidates])
    ax.set_xlim(xy[:, 0].min() - 30, xy[:, 0].max() + 30)
    ax.set_ylim(xy[:, 1].min() - 10, xy[:, 1].max() + 10)
    ax.invert_yaxis()  # highway-env draws +y downwards
    ax.legend(loc="upper right", fontsize=8)
    rec = replay.recorded
    ax.set_title(f"replay of {rec.get('env_id', 'a snapshot')} seed {rec.get('seed', '-')} step {rec.get('step', '-')}"
                 f" (recorded mode {rec.get('mode', '-')}, lane {rec.get('lane', '-')}); red: obstacle ellipses at "
                 "the start, middle and end of the horizon", fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax_u.plot(plan.t[:-1], plan.acceleration, label="acceleration [m/s^2]")
    ax_u.plot(plan.t[:-1], 10 * plan.steering, label="10 x steering [rad]")
    ax_u.plot(plan.t, plan.speed, label="speed [m/s]")
    ax_u.set_xlabel("horizon time [s]")
    ax_u.legend(loc="upper right", fontsize=8)
    ax_u.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path, None)


# --------------------------------------------------------------------------------------------------
# The paper's cases (cilqr_agent.scenarios.paper)

ROLE_COLORS = {"beside": "tab:purple", "front": "tab:brown", "obstacle": "tab:red", "slow": "tab:brown"}


def _case_window(run, margin: float = 15.0):
    ego = np.asarray(run.result.trace.ego)
    xs, ys = [ego[:, 0]], [ego[:, 1]]
    for j in run.rows.values():
        xy = np.array([o[j, :2] for o in run.result.trace.others])
        xs.append(xy[:, 0])
        ys.append(xy[:, 1])
    if run.stop_line is not None:
        xs.append(run.stop_line[:, 0])
        ys.append(run.stop_line[:, 1])
    x, y = np.concatenate(xs), np.concatenate(ys)
    return (x.min() - margin, x.max() + margin), (y.min() - margin, y.max() + margin)


def plot_case_trajectory(run, path: Path, title: str, n_times: int = 4) -> Path:
    """Top-down: the ego's path coloured by time, the case's vehicles' paths, and at ``n_times`` times
    the footprints, the planned horizon and the obstacle ellipses of that plan (at its start)."""
    from matplotlib.patches import Polygon

    from ..core.geometry import footprint

    plt = _pyplot()
    trace, cfg = run.result.trace, run.config
    ego = np.asarray(trace.ego)
    xlim, ylim = _case_window(run)
    stretched = (xlim[1] - xlim[0]) > 4 * (ylim[1] - ylim[0])
    height = 5.5 if stretched else float(np.clip(13 * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]), 4, 12)) + 1.5
    fig, ax = plt.subplots(figsize=(15, height))
    draw_road(ax, run.road, xlim, ylim, spacing=1.0)
    sc = ax.scatter(ego[:, 0], ego[:, 1], c=trace.t, s=6, cmap="viridis", zorder=4)
    fig.colorbar(sc, ax=ax, label="t [s]")
    for role, j in run.rows.items():
        xy = np.array([o[j, :2] for o in trace.others])
        ax.plot(xy[:, 0], xy[:, 1], color=ROLE_COLORS.get(role, "0.5"), lw=1, ls=":", label=f"{role} (path)")
    if run.stop_line_segments is not None:
        _draw_stop_line(ax, run.stop_line_segments)
    steps = np.linspace(0, len(trace.plans) - 1, n_times).round().astype(int)
    for i, k in enumerate(steps):
        alpha = 0.35 + 0.65 * (i + 1) / n_times
        e = ego[k]
        ax.add_patch(Polygon(footprint(e[0], e[1], e[3], cfg.ego_length, cfg.ego_width), color="tab:blue", alpha=alpha,
                             zorder=5))
        ax.annotate(f"{trace.t[k]:.1f} s", e[:2], textcoords="offset points", xytext=(0, -14), fontsize=8, ha="center")
        for role, j in run.rows.items():
            o = trace.others[k][j]
            ax.add_patch(Polygon(footprint(o[0], o[1], o[2], 5.0, 2.0), color=ROLE_COLORS.get(role, "0.5"),
                                 alpha=alpha, zorder=5))
        plan = trace.plans[k]
        if plan is not None:
            ax.plot(plan.xy[:, 0], plan.xy[:, 1], color="tab:orange", lw=1.3, zorder=5,
                    label="planned horizon" if i == 0 else None)
            draw_ellipses(ax, plan, None, 0)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    if not stretched:
        ax.set_aspect("equal")
    ax.invert_yaxis()  # highway-env draws +y downwards
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]" + (" (stretched)" if stretched else ""))
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{title}\nego footprints at {', '.join(f'{trace.t[k]:.1f}' for k in steps)} s, with the plan "
                 "of that step (orange) and the obstacle ellipses it was solved against (red)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, None)


def plot_case_profiles(run, path: Path, title: str) -> Path:
    """Speed, applied acceleration, yaw rate and steering of the ego over time."""
    from .metrics import yaw_rate

    plt = _pyplot()
    trace = run.result.trace
    ego = np.asarray(trace.ego)
    t = np.asarray(trace.t)
    controls = np.asarray(trace.controls)
    dt = run.config.dt
    fig, axes = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    axes[0].plot(t, ego[:, 2], color="tab:blue")
    axes[1].step(t[:-1], controls[:, 0], where="post", color="tab:green")
    axes[2].step(t[:-1], yaw_rate(ego[:, 3], dt), where="post", color="tab:orange")
    axes[3].step(t[:-1], controls[:, 1], where="post", color="tab:red")
    for ax, label in zip(axes, ("speed [m/s]", "acceleration [m/s^2]", "yaw rate [rad/s]", "steering [rad]")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{title}: profiles")
    fig.tight_layout()
    return _save(fig, path, None)


def plot_case_distances(run, gaps: dict, stop_gaps, path: Path, title: str) -> Path:
    """Footprint-to-footprint distance to each vehicle of the case (and the stop line gap) over time."""
    plt = _pyplot()
    t = np.asarray(run.result.trace.t)
    fig, ax = plt.subplots(figsize=(11, 4.5))
    for role, g in gaps.items():
        ax.plot(t, g, color=ROLE_COLORS.get(role, "0.5"), label=f"to the {role} vehicle (footprints)")
    if stop_gaps is not None:
        ax.plot(t, stop_gaps, color="tab:red", ls="--", label="front bumper to the stop line (along the lane)")
    ax.axhline(run.config.safety.s_safe, color="0.4", lw=0.8, ls=":", label=f"s_safe = {run.config.safety.s_safe} m")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{title}: distances", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, None)


def _draw_stop_line(ax, segments) -> None:
    for i, (a, b) in enumerate(segments):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:red", lw=3, zorder=6, label="stop line" if i == 0 else None)


def plot_reference_comparison(comparison, curve_offsets, point_offsets, path: Path) -> Path:
    """One planning step on the curve solved with the distance to the curve and with time-indexed points."""
    plt = _pyplot()
    problem = comparison.problem
    X1, X2, R = comparison.curve.states, comparison.points.states, comparison.reference_points
    xy = np.concatenate([X1[:, :2], X2[:, :2], R])
    xlim = (xy[:, 0].min() - 15, xy[:, 0].max() + 15)
    ylim = (xy[:, 1].min() - 15, xy[:, 1].max() + 15)
    fig, (ax, ax_off) = plt.subplots(1, 2, figsize=(15, 7), gridspec_kw={"width_ratios": [3, 2]})
    draw_road(ax, comparison.road, xlim, ylim, spacing=1.0)
    s = np.linspace(problem.reference.project(problem.x0[:2])[0], problem.reference.s_end, 200)
    centre = np.array([problem.reference.position(si) for si in s])
    ax.plot(centre[:, 0], centre[:, 1], color="0.6", ls="--", lw=0.8, label="lane centre (the reference curve)")
    _draw_stop_line(ax, comparison.stop_line_segments)
    ax.plot(X1[:, 0], X1[:, 1], "o-", ms=3, color="tab:blue", label="distance to the curve (the agent)")
    ax.plot(X2[:, 0], X2[:, 1], "o-", ms=3, color="tab:orange", label="time-indexed reference points (eq. 23)")
    ax.scatter(R[:, 0], R[:, 1], s=10, color="tab:green", label="reference points r_k (advance at v_des)")
    for k in range(0, len(R), 3):
        ax.plot([X2[k, 0], R[k, 0]], [X2[k, 1], R[k, 1]], color="tab:green", lw=0.6, alpha=0.7)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.legend(fontsize=8, loc="best")
    ax.set_title("the points pull the plan along the road and off the lane centre (paper Fig. 2)", fontsize=10)
    t = problem.model.dt * np.arange(len(X1))
    ax_off.plot(t, curve_offsets, color="tab:blue", label="distance to the curve")
    ax_off.plot(t, point_offsets, color="tab:orange", label="time-indexed points")
    ax_off.plot(t, X1[:, 2] / 10, color="tab:blue", ls=":", label="speed / 10 [m/s] (curve)")
    ax_off.plot(t, X2[:, 2] / 10, color="tab:orange", ls=":", label="speed / 10 [m/s] (points)")
    ax_off.set_xlabel("horizon time [s]")
    ax_off.set_ylabel("offset from the lane centre [m]")
    ax_off.grid(alpha=0.3)
    ax_off.legend(fontsize=8)
    fig.suptitle("the curve of curve_stop with its stop line: one planning step solved two ways (same constraints, "
                 "cold start)")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return _save(fig, path, None)
