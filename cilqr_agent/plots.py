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
