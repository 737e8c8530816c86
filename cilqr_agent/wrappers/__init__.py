"""The CILQR planner beneath reinforcement learning: gymnasium wrappers around highway-env envs.

* :class:`PlannerActions`: highway-env's meta actions (or a continuous lane offset and speed set-point)
  become the planner's target lane and desired speed; the planner drives, and refuses what is unsafe.
* :class:`SafetyShield`: the env keeps its continuous ``[acceleration, steering]`` actions; each proposed
  action is checked over the planner's horizon and replaced by the closest safe plan's first control when
  it is unsafe.

Both leave the env's own observation to its user; the planner reads its own observer. Plans are drawn on
the env's rendered frames (see :func:`cilqr_agent.agent.drawing.draw_plans`).
"""

from .planner_actions import META_ACTIONS, PlannerActions
from .shield import SafetyShield

__all__ = ["META_ACTIONS", "PlannerActions", "SafetyShield"]
