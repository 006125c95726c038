"""Training pairs as every GP of this package takes them: checks, conventions, merged duplicates."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rl_roa.data import merge_duplicates
from rl_roa.grid import Grid

__all__ = ["TrainingPairs", "check_anchor", "check_input_grid", "merge_pairs", "prepare_pairs"]


class TrainingPairs(NamedTuple):
    """Validated, merged pairs and the conventions they were read under."""

    X: np.ndarray
    Y: np.ndarray
    input_grid: Grid
    lifted: bool
    n_given: int
    n_duplicates: int
    anchor: np.ndarray | None


def check_anchor(grid: Grid, anchor) -> np.ndarray | None:
    """``anchor`` as a finite state of ``grid``'s dimension, or None."""
    if anchor is None:
        return None
    a = np.asarray(anchor, dtype=np.float64)
    if a.shape != (grid.ndim,) or not np.all(np.isfinite(a)):
        raise ValueError(f"anchor must be a finite state of shape ({grid.ndim},), got {anchor!r}")
    return a


def check_input_grid(grid: Grid, input_grid: Grid | None) -> Grid:
    """The box the inputs are scaled to: ``grid``, or ``input_grid`` extending it."""
    if input_grid is None:
        return grid
    if not isinstance(input_grid, Grid):
        raise TypeError(f"input_grid must be a Grid, got {type(input_grid).__name__}")
    m = grid.ndim
    if (
        input_grid.ndim < m
        or not np.array_equal(input_grid.lower[:m], grid.lower)
        or not np.array_equal(input_grid.upper[:m], grid.upper)
        or not np.array_equal(input_grid.periodic[:m], grid.periodic)
    ):
        raise ValueError(
            f"input_grid must extend grid: its first {m} dimensions must have grid's bounds "
            f"and periodic mask, got {input_grid!r} for {grid!r}"
        )
    return input_grid


def merge_pairs(
    X: np.ndarray,
    Y: np.ndarray,
    in_grid: Grid,
    lifted: bool,
    anchor: np.ndarray | None = None,
    grid: Grid | None = None,
):
    """:func:`rl_roa.data.merge_duplicates` for inputs that may carry exogenous columns.

    With an ``anchor`` (and the state ``grid``) the images of a duplicate are averaged as
    offsets from it, like the targets: averaged relative to the input, two images either
    side of the input's antipode would average to the input, half a period off. The merged
    images are then ``anchor + mean(wrap(y - anchor))``, possibly outside X's box.
    """
    m = Y.shape[1]
    if anchor is not None:  # x + wrap(y - anchor) averages as the targets do; then back
        Y = X[:, :m] + grid.wrap_difference(Y - anchor)
    if X.shape[1] == m:
        Xu, Yu, n_dup = merge_duplicates(X, Y, None if lifted else in_grid)
    else:
        # Pad the images with the exogenous inputs (zero displacement there), merge, cut back.
        Xu, Yu, n_dup = merge_duplicates(X, np.c_[Y, X[:, m:]], None if lifted else in_grid)
        Yu = Yu[:, :m]
    if anchor is not None:
        Yu = anchor + (Yu - Xu[:, :m])
    return Xu, Yu, n_dup


def prepare_pairs(X, Y, grid: Grid, nu, periodic_targets, input_grid, anchor=None) -> TrainingPairs:
    """Validated, merged training pairs, with the target rule ``periodic_targets`` resolved.

    The checks and conventions every GP of this package fits under (exact and SVGP).
    """
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a Grid, got {type(grid).__name__}")
    if nu not in (1.5, 2.5):
        raise ValueError(f"nu must be 1.5 or 2.5 (Matérn with nu > 1), got {nu!r}")
    anchor = check_anchor(grid, anchor)
    m = grid.ndim
    in_grid = check_input_grid(grid, input_grid)
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != in_grid.ndim:
        raise ValueError(f"X must have shape (N, {in_grid.ndim}), got {X.shape}")
    if Y.shape != (len(X), m):
        raise ValueError(f"Y must have shape ({len(X)}, {m}), got {Y.shape}")
    bad = ~(np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(Y), axis=1))
    if bad.any():
        raise ValueError(
            f"{int(bad.sum())} pairs are not finite (rows {np.flatnonzero(bad)[:10].tolist()});"
            " drop them first (rl_roa.data.rollout_pairs does)"
        )
    if periodic_targets == "auto":
        per = grid.periodic
        lifted = bool(np.any((Y[:, per] < grid.lower[per]) | (Y[:, per] > grid.upper[per])))
    elif periodic_targets in ("wrap", "lifted"):
        lifted = periodic_targets == "lifted"
    else:
        raise ValueError(
            f"periodic_targets must be 'auto', 'wrap' or 'lifted', got {periodic_targets!r}"
        )
    n_input = len(X)
    X, Y, n_dup = merge_pairs(X, Y, in_grid, lifted, anchor, grid)
    if len(X) < m + 1:
        raise ValueError(
            f"need at least M + 1 = {m + 1} distinct pairs to fit a GP in {m} dimensions, "
            f"got {len(X)} (of {n_input} given)"
        )
    return TrainingPairs(X, Y, in_grid, lifted, n_input, int(n_dup), anchor)
