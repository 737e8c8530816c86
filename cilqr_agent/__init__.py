"""cilqr-agent: a receding-horizon Constrained Iterative LQR planner that drives highway-env's ego car.

The planner's core (dynamics, reference curves, costs, constraints, the solver and headless
planning on snapshots) knows nothing of the simulator.
"""

from importlib.metadata import PackageNotFoundError, version as _version

from .config import (BarrierConfig, BoundsConfig, CostWeights, PlannerConfig, SafetyConfig,
                     SolverOptions)
from .dynamics import VehicleModel
from .environment import make_env
from .episode import EpisodeResult, run_episode
from .evaluation import Evaluation, evaluate
from .errors import (CilqrError, ConfigError, EnvError, ObservationError, ProblemError,
                     SnapshotError)
from .planner import Plan, Planner, plan_snapshot
from .policy import CILQRPolicy
from .problem import Obstacles, Problem
from . import scenarios  # noqa: F401  (registers the paper's scenario env ids with gymnasium)
from .reference import ReferenceCurve
from .snapshot import Scene, parse_snapshot
from .solver import CILQRSolver, IterationRecord, SolveResult, Status, solve

try:
    __version__ = _version("cilqr-agent")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "CILQRPolicy", "EpisodeResult", "Evaluation", "evaluate", "make_env", "run_episode",
    "BarrierConfig", "BoundsConfig", "CILQRSolver", "CilqrError", "ConfigError", "CostWeights",
    "EnvError", "IterationRecord", "ObservationError", "Obstacles", "Plan", "Planner", "PlannerConfig",
    "Problem", "Scene", "parse_snapshot", "plan_snapshot",
    "ProblemError", "ReferenceCurve", "SafetyConfig", "SnapshotError", "SolveResult", "SolverOptions",
    "Status", "VehicleModel", "__version__", "solve",
]
