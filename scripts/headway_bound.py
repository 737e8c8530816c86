"""How many short-headway steps the start of an episode forces: the agent against braking at once.

    python scripts/headway_bound.py --env highway-fast-v0 --seeds 0-49

highway-env places the ego at 25 m/s behind the traffic, in some episodes 0.65-0.8 s behind a slower car. For
each seed whose car ahead at the reset is closer than 1 s, this drives the agent for the first ``--seconds`` and
counts its steps with a time headway below 1 s (the evaluation's ``share_headway_below_1s`` measure). Against
the same recorded car ahead it counts the steps of two drivers that only brake, at once, from the first step:
at the comfort limits (jerk down to the comfort deceleration) and at the vehicle's limits (the emergency
tier's). A count the agent cannot go below by braking, whatever its planner.
"""

import argparse

import numpy as np

from cilqr_agent.config import PlannerConfig
from cilqr_agent.evaluation import metrics
from cilqr_agent.evaluation.episode import run_episode
from cilqr_agent.evaluation.runner import parse_seeds

CORRIDOR = 2.5  # [m] the evaluation's corridor: half of both widths plus its 0.5 m margin


def short_steps_braking(ego0, lead_x, dt: float, lowest: float, jerk: float, length: float = 5.0) -> int:
    """Steps after the reset with a headway below 1 s for an ego that starts braking at once from ``ego0``
    (``[x, y, speed, heading]``, along +x) at ``jerk`` down to ``lowest``, behind a car at ``lead_x`` per step."""
    x, v, a, short = ego0[0], ego0[2], 0.0, 0
    for k in range(1, len(lead_x)):
        a = max(a - jerk * dt, lowest)
        x, v = x + v * dt, max(v + a * dt, 0.0)
        gap = lead_x[k] - x - length
        short += int(v > 1.0 and gap / v < 1.0)
    return short


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="highway-fast-v0")
    parser.add_argument("--seeds", default="0-49", help="e.g. 0-49 or 0,3,5-7")
    parser.add_argument("--seconds", type=float, default=6.0, help="simulated time driven per seed [s]")
    args = parser.parse_args()
    cfg = PlannerConfig()
    totals = np.zeros(3, dtype=int)
    for seed in parse_seeds(args.seeds):
        run = run_episode(args.env, seed, config=cfg, max_duration=args.seconds)
        ego, others = np.asarray(run.trace.ego), run.trace.others
        gap, _ = metrics.lead_gaps(ego, others, run.dt, ego_length=5.0, ego_width=2.0, other_length=5.0,
                                   other_width=2.0, corridor_margin=0.5)
        headway = metrics.time_headway(gap, ego[:, 2])
        if not headway[0] < 1.0:
            continue
        start = np.asarray(others[0])
        ahead = np.flatnonzero((start[:, 0] > ego[0, 0]) & (np.abs(start[:, 1] - ego[0, 1]) < CORRIDOR))
        lead = ahead[np.argmin(start[ahead, 0])]
        lead_x = np.array([np.asarray(rows)[lead, 0] for rows in others])
        counts = np.array([
            int(np.sum(headway[1:] < 1.0)),
            short_steps_braking(ego[0], lead_x, run.dt, cfg.comfort.acceleration[0], cfg.comfort.jerk),
            short_steps_braking(ego[0], lead_x, run.dt, cfg.emergency.acceleration[0], cfg.emergency.jerk)])
        totals += counts
        print(f"seed {seed}: headway {headway[0]:.2f} s at the reset; steps below 1 s: agent {counts[0]}, "
              f"braking at once at the comfort limits {counts[1]}, at the vehicle's limits {counts[2]}", flush=True)
    print(f"all: agent {totals[0]}, braking at once at the comfort limits {totals[1]}, at the vehicle's limits "
          f"{totals[2]}")


if __name__ == "__main__":
    main()
