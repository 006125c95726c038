"""rl-roa: Morse graphs and regions of attraction of closed-loop policies (GPMG).

The engine is framework-agnostic: it imports neither Stable-Baselines3 nor the benchmark
environments. Entry point: :func:`analyze`.
"""

from rl_roa.analysis import ShortTauWarning, analyze
from rl_roa.data import (
    Pairs,
    merge_duplicates,
    rollout_pairs,
    sample_states,
    segment_trajectories,
)
from rl_roa.grid import Grid, GridTooLargeError
from rl_roa.maps import BoxImages, GPMap, TrueMap, confidence_z
from rl_roa.result import AnalysisResult
from rl_roa.roa import false_positive, roa_ratio
from rl_roa.settings import GPMGSettings, recommended_settings

__all__ = [
    "AnalysisResult",
    "BoxImages",
    "GPMGResult",
    "GPMGSettings",
    "GPFitWarning",
    "GPMap",
    "GPSurrogate",
    "Pairs",
    "ShortTauWarning",
    "Grid",
    "GridTooLargeError",
    "TrueMap",
    "analyze",
    "confidence_z",
    "false_positive",
    "gpmg",
    "merge_duplicates",
    "recommended_settings",
    "roa_ratio",
    "rollout_pairs",
    "sample_states",
    "segment_trajectories",
]
__version__ = "0.1.0"

# The GP parts import torch and gpytorch (a second or two): load them on first use.
_LAZY = {
    "GPSurrogate": "rl_roa.gp",
    "GPFitWarning": "rl_roa.gp",
    "GPMGResult": "rl_roa.refine",
    "gpmg": "rl_roa.refine",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rl_roa' has no attribute {name!r}")
