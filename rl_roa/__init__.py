"""rl-roa: Morse graphs and regions of attraction of closed-loop policies (GPMG).

The engine is framework-agnostic: it imports neither Stable-Baselines3 nor the benchmark
environments. Entry point: :func:`analyze`.

Contents
--------
Grid, analyze, AnalysisResult
    The state grid and the analysis of a closed-loop map (Morse graph, RoA labels).
TrueMap, GPMap, ClosedLoopMap
    Box maps of the true dynamics and of a GP surrogate; a controller closed with a system.
GPSurrogate, gpmg, GPMGResult, GPMGSettings, recommended_settings
    GPMG: the surrogate, the sampling-fit-analysis-refinement loop, its result and settings.
goal_attractor, goal_reason
    The attractor of a goal region, and why there is none.
System, BoxGoal
    What the analysis needs of a system, and a box goal region.
Pairs, sample_states, rollout_pairs, segment_trajectories
    Data: pairs ``x -> phi_tau(x)`` from rollouts or recorded trajectories.
roa_ratio, false_positive
    Scores against a ground-truth RoA.
"""

from typing import TYPE_CHECKING

from rl_roa.analysis import ShortTauWarning, analyze
from rl_roa.data import Pairs, rollout_pairs, sample_states, segment_trajectories
from rl_roa.grid import Grid, GridTooLargeError
from rl_roa.maps import GPMap, TrueMap
from rl_roa.result import AnalysisResult
from rl_roa.roa import false_positive, roa_ratio
from rl_roa.settings import GPMGSettings, recommended_settings

if TYPE_CHECKING:
    from rl_roa.closed_loop import ClosedLoopMap
    from rl_roa.goal import goal_attractor, goal_reason
    from rl_roa.gp import GPFitWarning, GPSurrogate
    from rl_roa.refine import GPMGResult, gpmg
    from rl_roa.system import BoxGoal, System

__all__ = [
    "AnalysisResult",
    "BoxGoal",
    "ClosedLoopMap",
    "GPFitWarning",
    "GPMGResult",
    "GPMGSettings",
    "GPMap",
    "GPSurrogate",
    "Grid",
    "GridTooLargeError",
    "Pairs",
    "ShortTauWarning",
    "System",
    "TrueMap",
    "analyze",
    "false_positive",
    "goal_attractor",
    "goal_reason",
    "gpmg",
    "recommended_settings",
    "roa_ratio",
    "rollout_pairs",
    "sample_states",
    "segment_trajectories",
]
__version__ = "0.1.0"

# torch, gpytorch and gymnasium take seconds to import: these load on first use.
_LAZY = {
    "BoxGoal": "rl_roa.system",
    "ClosedLoopMap": "rl_roa.closed_loop",
    "GPFitWarning": "rl_roa.gp",
    "GPMGResult": "rl_roa.refine",
    "GPSurrogate": "rl_roa.gp",
    "System": "rl_roa.system",
    "goal_attractor": "rl_roa.goal",
    "goal_reason": "rl_roa.goal",
    "gpmg": "rl_roa.refine",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rl_roa' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
