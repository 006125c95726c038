"""rl-roa: Morse graphs and regions of attraction of closed-loop policies (GPMG).

The engine is framework-agnostic: it imports neither Stable-Baselines3 nor the benchmark
environments. Entry point: :func:`analyze`.
"""

from rl_roa.analysis import AnalysisResult, analyze
from rl_roa.grid import Grid, GridTooLargeError
from rl_roa.maps import BoxImages, GPMap, TrueMap, confidence_z
from rl_roa.roa import false_positive, roa_ratio

__all__ = [
    "AnalysisResult",
    "BoxImages",
    "GPMap",
    "Grid",
    "GridTooLargeError",
    "TrueMap",
    "analyze",
    "confidence_z",
    "false_positive",
    "roa_ratio",
]
__version__ = "0.1.0"
