"""cilqr-agent: a receding-horizon Constrained Iterative LQR planner that drives highway-env's ego car.

The package is layered; each folder imports only the ones before it:

* :mod:`cilqr_agent.core`: vehicle models, costs, constraints, reference curves, the problem, the solver;
* :mod:`cilqr_agent.planning`: scenes and their snapshot format, prediction, the planner, the behaviour;
* :mod:`cilqr_agent.agent`: the simulator adapter (``make_env``, observation -> scene, ``CILQRPolicy``);
* :mod:`cilqr_agent.evaluation`: episodes, metrics, evaluation over seeds, plots;
* :mod:`cilqr_agent.wrappers`: the planner beneath reinforcement learning (``PlannerActions``, ``SafetyShield``);
* :mod:`cilqr_agent.scenarios` and :mod:`cilqr_agent.tools`: the paper's cases, the benchmark.

Importing the package does not import highway-env; the first ``make_env`` does.
"""

from ._version import __version__
from .config import (BarrierConfig, BehaviourConfig, BoundsConfig, CostWeights, PlannerConfig, SafetyConfig,
                     SolverOptions)
from .errors import CilqrError, ConfigError, EnvError, ObservationError, ProblemError, SnapshotError
from .core.problem import Obstacles, Problem
from .core.reference import ReferenceCurve
from .core.solver import CILQRSolver, SolveResult, Status
from .planning.planner import Plan, Planner, plan_snapshot
from .planning.scene import EgoState, Lane, ObstacleState, Scene
from .planning.snapshot import parse_snapshot, to_snapshot
from .agent.environment import make_env
from .agent.policy import CILQRPolicy
from .agent.drawing import draw_plans
from .evaluation.episode import EpisodeResult, run_episode
from .evaluation.runner import Evaluation, evaluate
from .wrappers import PlannerActions, SafetyShield
from . import scenarios  # noqa: F401  (registers the paper's scenario env ids with gymnasium)

__all__ = [
    "BarrierConfig", "BehaviourConfig", "BoundsConfig", "CILQRPolicy", "CILQRSolver", "CilqrError", "ConfigError",
    "CostWeights", "EgoState", "EnvError", "EpisodeResult", "Evaluation", "Lane", "ObservationError",
    "ObstacleState", "Obstacles", "Plan", "Planner", "PlannerActions", "PlannerConfig", "Problem", "ProblemError",
    "ReferenceCurve", "SafetyConfig", "SafetyShield", "Scene", "SnapshotError", "SolveResult", "SolverOptions",
    "Status", "__version__", "draw_plans", "evaluate", "make_env", "parse_snapshot", "plan_snapshot", "run_episode",
    "to_snapshot",
]
