"""What the exact and the inducing-point GP share: shapes, input checks and the RMSE."""

from __future__ import annotations

import numpy as np

from rl_roa.grid import Grid

__all__ = ["SurrogateBase"]


class SurrogateBase:
    """Base of the GP surrogates of a closed-loop map.

    Subclasses set ``grid`` (the state grid), ``input_grid`` (state plus exogenous inputs)
    and implement ``predict(points, return_std=...)``.
    """

    grid: Grid
    input_grid: Grid

    @property
    def ndim(self) -> int:
        """State dimension M."""
        return self.grid.ndim

    @property
    def n_inputs(self) -> int:
        """Input dimension D (M, plus the exogenous inputs of ``input_grid``)."""
        return self.input_grid.ndim

    def _check_points(self, points) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != self.n_inputs:
            raise ValueError(f"points must have shape (N, {self.n_inputs}), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
            raise ValueError(f"points has non-finite rows {bad[:10].tolist()}")
        return pts

    def rmse(self, X, Y, *, per_dim: bool = False) -> float | np.ndarray:
        """Root mean squared error of the predicted images against ``Y`` (wrapped difference).

        Parameters
        ----------
        X, Y : array_like, shape (N, M)
            Held-out pairs.
        per_dim : bool, default False
            Return the RMSE of each output, shape (M,), instead of the overall one.
        """
        X = self._check_points(X)
        Y = np.asarray(Y, dtype=np.float64)
        if Y.shape != (len(X), self.ndim):
            raise ValueError(f"Y must have shape ({len(X)}, {self.ndim}), got {Y.shape}")
        mean, _ = self.predict(X, return_std=False)
        err = self.grid.wrap_difference(Y - mean)
        if per_dim:
            return np.sqrt(np.mean(err**2, axis=0))
        return float(np.sqrt(np.mean(err**2)))
