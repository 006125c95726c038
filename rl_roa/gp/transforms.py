"""Inputs and targets as the GPs see them: unit-box features, angles on a circle, scaled targets.

- **Inputs** are scaled to the unit box. A periodic dimension ``u in [0, 1)`` becomes the
  point ``(cos 2 pi u, sin 2 pi u) / (2 pi)`` on a circle of circumference 1, so that
  distances across the seam are small and, locally, equal to the unit-box distance.
- **Targets** are displacements ``y - x`` (wrapped along periodic dimensions unless the images
  come lifted) or, with an ``anchor`` state ``a``, the images' wrapped offsets ``y - a``;
  standardised per output. Predictions come back lifted relative to the query point.
"""

from __future__ import annotations

import numpy as np
import torch

from rl_roa.gp.device import DTYPE
from rl_roa.grid import Grid

__all__ = [
    "displacement",
    "feature_dims",
    "feature_groups",
    "feature_names",
    "features",
    "from_targets",
    "standardisation",
    "standardised_targets",
    "state_units",
]


def feature_dims(grid: Grid) -> np.ndarray:
    """State dimension of each input feature (periodic dims give two features)."""
    return np.concatenate([[d, d] if p else [d] for d, p in enumerate(grid.periodic)]).astype(
        np.int64
    )


def feature_groups(grid: Grid, tie_periodic: bool) -> np.ndarray:
    """Lengthscale index of each input feature (cos and sin of an angle share one if tied)."""
    dims = feature_dims(grid)
    return dims if tie_periodic else np.arange(len(dims))


def feature_names(grid: Grid) -> list[str]:
    """``"x<d>"`` per feature, or ``"cos x<d>"`` / ``"sin x<d>"`` for an angle."""
    names = []
    for d, p in enumerate(grid.periodic):
        names += [f"cos x{d}", f"sin x{d}"] if p else [f"x{d}"]
    return names


def features(grid: Grid, points: np.ndarray) -> torch.Tensor:
    """Unit-box features of ``points`` (N, D), centred; periodic dims as a circle."""
    u = (points - grid.lower) / grid.period
    cols = []
    for d, p in enumerate(grid.periodic):
        if p:
            theta = 2.0 * np.pi * u[:, d]
            cols += [np.cos(theta) / (2 * np.pi), np.sin(theta) / (2 * np.pi)]
        else:
            cols.append(u[:, d] - 0.5)
    return torch.as_tensor(np.stack(cols, axis=1), dtype=DTYPE)


def displacement(
    grid: Grid, X: np.ndarray, Y: np.ndarray, lifted: bool, anchor: np.ndarray | None = None
) -> np.ndarray:
    """The GP's targets, ``Y - X`` or ``Y - anchor``.

    ``Y - X`` (state columns of ``X``) is wrapped along periodic dims unless lifted; with an
    ``anchor`` the targets are the images' wrapped offsets ``Y - anchor`` instead.
    """
    if anchor is not None:
        return grid.wrap_difference(Y - anchor)
    d = Y - X[:, : Y.shape[1]]
    return d if lifted else grid.wrap_difference(d)


def from_targets(
    grid: Grid, points: np.ndarray, targets: np.ndarray, anchor: np.ndarray | None
) -> np.ndarray:
    """Images from predicted targets, lifted relative to the query ``points``."""
    x = points[:, : targets.shape[1]]
    if anchor is None:
        return x + targets
    # An anchored image, moved by whole periods to within half a period of x.
    return x + grid.wrap_difference(anchor + targets - x)


def standardisation(
    grid: Grid, X: np.ndarray, Y: np.ndarray, lifted: bool, anchor: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of the targets, per output (a constant output: sd 1)."""
    disp = displacement(grid, X, Y, lifted, anchor)
    mean = disp.mean(axis=0)
    std = disp.std(axis=0)
    return mean, np.where(std > 1e-12 * (1.0 + np.abs(mean)), std, 1.0)


def standardised_targets(
    grid: Grid,
    X: np.ndarray,
    Y: np.ndarray,
    lifted: bool,
    anchor: np.ndarray | None,
    mean: np.ndarray,
    std: np.ndarray,
) -> torch.Tensor:
    """The targets in standardised units, one row per output, shape (M, N)."""
    disp = (displacement(grid, X, Y, lifted, anchor) - mean) / std
    return torch.as_tensor(disp.T.copy(), dtype=DTYPE)


def state_units(
    input_grid: Grid,
    lengthscale: np.ndarray,
    outputscale: np.ndarray,
    noise: np.ndarray,
    y_std: np.ndarray,
) -> dict:
    """Hyperparameters in state / target units (JSON-ready lists).

    ``lengthscale`` (M, n_features) is per feature of the unit-box inputs, ``outputscale``
    and ``noise`` (M,) in standardised units. ``lengthscale[l][f]`` comes back in the units of
    feature ``f``'s state dimension (for an angle: along the chord, about radians-like units
    for short distances).
    """
    period = input_grid.period[feature_dims(input_grid)]
    var = y_std**2
    return {
        "features": feature_names(input_grid),
        "lengthscale": (lengthscale * period[None, :]).tolist(),
        "outputscale": (outputscale * var).tolist(),
        "noise": (noise * var).tolist(),
    }
