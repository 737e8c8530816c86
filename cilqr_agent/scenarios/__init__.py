"""The paper's cases: scenario envs, the presets of ``envs/`` and the reproduction of the paper's figures.

Importing this package registers the scenario env ids with gymnasium by string entry points, so that
highway-env is imported only when one of them is made.
"""

from __future__ import annotations

import gymnasium as gym

SCENARIOS = {  # env id -> entry point
    "cilqr-static-obstacle-v0": "cilqr_agent.scenarios.envs:StaticObstacleEnv",
    "cilqr-lane-change-v0": "cilqr_agent.scenarios.envs:LaneChangeEnv",
    "cilqr-curve-stop-v0": "cilqr_agent.scenarios.envs:CurveStopEnv",
}


def register_scenarios() -> None:
    """Register the scenario ids with gymnasium (idempotent; runs when :mod:`cilqr_agent` is imported)."""
    for env_id, entry_point in SCENARIOS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)


register_scenarios()
