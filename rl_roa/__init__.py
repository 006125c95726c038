"""rl-roa: Morse graphs and regions of attraction of closed-loop policies (GPMG).

The engine is framework-agnostic: it imports neither Stable-Baselines3 nor the benchmark
environments. See :func:`analyze` for the entry point.
"""

from rl_roa.grid import Grid, GridTooLargeError

__all__ = ["Grid", "GridTooLargeError"]
__version__ = "0.1.0"
