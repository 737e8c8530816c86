"""What both wrappers share: the highway-env env beneath, the planner's own observer and policy, the drawing.

The planner never reads the observation the env returns to its user (normalised, relative, an occupancy
grid: whatever was configured): it reads its own ``Kinematics`` observer, built with the settings of
:data:`cilqr_agent.agent.environment.AGENT_OBSERVATION` (absolute SI features, vehicles behind included)
on the env's unwrapped instance after every reset, and drives through a
:class:`~cilqr_agent.agent.policy.CILQRPolicy` that reads that observer.
"""

from __future__ import annotations

import copy

import gymnasium as gym

from ..config import PlannerConfig, as_config
from ..errors import EnvError
from ..agent.drawing import draw_plans
from ..agent.environment import AGENT_OBSERVATION
from ..agent.policy import CILQRPolicy


def highway_base(env):
    """``env.unwrapped``, checked to be a single-agent highway-env environment (else :class:`EnvError`)."""
    if not isinstance(env, gym.Env):
        raise EnvError(f"the wrappers wrap a gymnasium env as gymnasium.make returns it; got {type(env).__name__}")
    base = env.unwrapped
    if not (hasattr(base, "road") and isinstance(getattr(base, "config", None), dict) and "action" in base.config
            and hasattr(base, "configure")):
        raise EnvError(f"{type(base).__name__} is not a highway-env environment (no road and config with an "
                       "'action' table); wrap an env made with gymnasium.make('highway-v0') or another highway-env id")
    if base.config["action"].get("type") == "MultiAgentAction":
        raise EnvError("a MultiAgentAction env drives several vehicles; the planner drives one ego: configure "
                       "{'action': {'type': 'DiscreteMetaAction'}} or {'action': {'type': 'ContinuousAction'}}")
    return base


class PlannerWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """A gymnasium wrapper whose steps the CILQR planner drives (or checks): ``policy`` after the first reset.

    ``last_plan`` is the planner's last plan; with ``draw_plans`` and a ``render_mode``, it is drawn on every
    rendered frame (see :func:`cilqr_agent.agent.drawing.draw_plans`) until the wrapper is closed.
    """

    def __init__(self, env: gym.Env, config: PlannerConfig | dict | str | None = None, *,
                 draw_plans: bool = True, **arguments) -> None:
        self.base = highway_base(env)
        # (recorded so that gymnasium can make the wrapped env again from its spec, as its env checker does)
        gym.utils.RecordConstructorArgs.__init__(self, config=config, draw_plans=draw_plans, **arguments)
        gym.Wrapper.__init__(self, env)
        self.config = as_config(config)
        self.policy: CILQRPolicy | None = None
        self.draw_plans = bool(draw_plans)
        self._drawing = None

    @property
    def last_plan(self):
        return None if self.policy is None else self.policy.last_plan

    def drawing_overlay(self):
        """Extra paths ``[(xy (M, 2), rgb)]`` and lines of text for the plan drawing (none here)."""
        return [], ()

    def _stop_planner(self) -> None:
        """Before a reset: no policy (and so no plan drawn) until the new scene's is started."""
        self.policy = None

    def _start_planner(self) -> None:
        """After a reset: the planner's observer on the new scene, a fresh policy, the drawing if rendering."""
        from highway_env.envs.common.observation import observation_factory

        network = self.base.road.network if self.base.road is not None else None
        if network is None or not network.lanes_list() or self.base.vehicle is None:
            raise EnvError(f"{type(self.base).__name__} has no lanes or no ego vehicle after reset; the planner "
                           "follows highway-env lanes (use a road env such as highway-v0, merge-v0, racetrack-v0)")
        observer = observation_factory(self.base, copy.deepcopy(AGENT_OBSERVATION))
        self.policy = CILQRPolicy(self.env, self.config, observer=observer)
        if self.draw_plans and self.base.render_mode is not None and self._drawing is None:
            self._drawing = draw_plans(self.env, self)

    def close(self) -> None:
        if self._drawing is not None:
            self._drawing.close()
            self._drawing = None
        super().close()


def ego_lane(base) -> tuple[int, int]:
    """``(lane id, lane count)`` of the ego's road: highway-env's lane index across it, 0 the leftmost."""
    _from, _to, lane_id = base.vehicle.lane_index
    return int(lane_id), len(base.road.network.graph[_from][_to])

