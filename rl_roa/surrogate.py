"""GP surrogate of a closed-loop time-``tau`` map (GPMG, DESIGN §1.2).

:class:`GPSurrogate` models ``phi_tau`` from pairs ``(x_i, y_i)`` with one independent exact
GP per output dimension, batched over the outputs (``batch_shape = [M]``):

- **Targets** are displacements ``y - x`` (wrapped difference along periodic dimensions, see
  :meth:`rl_roa.grid.Grid.wrap_difference`, unless the images come lifted — unwrapped —
  in which case ``y - x`` is used as is; see ``periodic_targets`` in :meth:`GPSurrogate.fit`),
  or, with an ``anchor`` state ``a``, the images themselves as wrapped offsets ``y - a``
  (for long ``tau``, when the images gather at an attractor), standardised per output (mean
  and standard deviation). Predictions are returned *lifted relative to the query point*:
  ``mean = x + predicted displacement``, an anchored image moved next to ``x``.
- **Inputs** are scaled to the unit box. A periodic dimension ``u in [0, 1)`` becomes the
  point ``(cos 2 pi u, sin 2 pi u) / (2 pi)`` on a circle of circumference 1 (the (cos, sin)
  embedding), so that distances across the seam are small and, locally, equal to the
  unit-box distance. Every feature has its own ARD lengthscale (``tie_periodic=True`` ties
  cos and sin of an angle: a rotation-invariant kernel, which fitted a pendulum worse).
- **Kernel**: zero mean, ``outputscale * Matern_nu`` with ARD lengthscales (``nu`` 1.5 or
  2.5, DESIGN requires ``nu > 1``), plus Gaussian noise, all in float64.
- **ML-II**: the exact marginal likelihood is written directly with a batched
  ``torch.linalg.cholesky_ex``, its gradient in closed form
  (``1/2 tr((K^-1 - alpha alpha^T) dK/dtheta)``), and minimised with scipy's L-BFGS-B in
  log-parameters with box constraints and weak log-normal priors (stopping rule: relative
  change of the loss, ``rtol``). The value equals gpytorch's ``ExactMarginalLogLikelihood``
  for a batch ``ScaleKernel(MaternKernel(ard_num_dims=D))`` model with a batch
  ``GaussianLikelihood`` and the same hyperparameters, and so do the posterior mean and
  variance (checked in ``tests/test_surrogate.py``); writing it out avoids gpytorch's
  per-step overhead (DESIGN §5: 8.7 s for 100 Adam steps at N = 1,000). Above
  ``max_fit_pairs`` (1,000) pairs, ML-II runs on a random subset; the posterior always
  conditions on all pairs.
- **Numerics**: exact duplicate inputs are merged; a failed Cholesky is retried with
  escalating diagonal jitter (from 1e-10, x10, up to 0.1 in standardised units); the
  escalations are counted in ``info["jitter_events"]``, noted in :attr:`GPSurrogate.warnings`
  and reported once as a :class:`GPFitWarning`.
- **Prediction** uses the cached factor ``L`` and ``alpha = K^-1 y``:
  ``mean = K_*^T alpha``, ``var = k_** - ||L^-1 K_*||^2`` (a batched triangular solve), in
  small chunks under ``torch.no_grad()``; ``return_std=False`` skips the O(N^2) part.
- **Large data**: ``method="auto"`` (the default) fits an inducing-point variational GP,
  :class:`rl_roa.svgp.SVGPSurrogate` (``info["model"] == "svgp"``, same ``predict``
  interface), above ``svgp_above`` (5,000) pairs; ``method="exact"`` keeps the exact GP,
  which above ``inducing_threshold`` pairs uses a random subsample of the pairs
  (``info["model"] == "subsample"``). ``info["selected_by"]`` states the choice.
- **Device**: ``device="cuda"`` (:meth:`predict`, or :meth:`fit` as the default of the
  predictions) runs the prediction there; the exact ML-II stays on the CPU (scipy L-BFGS-B
  on at most ``max_fit_pairs`` pairs). The SVGP trains and predicts on the device.
- **Exogenous inputs** (``input_grid`` in :meth:`GPSurrogate.fit`): the inputs may carry
  ``D - M`` extra coordinates after the state (e.g. the action of a one-step dynamics model
  ``f(x, u)``, :mod:`rl_roa.dynamics_model`). Inputs are then scaled to ``input_grid``'s
  box (D dimensions, the state dimensions first), targets stay ``y - x[:, :M]`` and the
  predictions ``x[:, :M] + displacement``.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from scipy import optimize

from rl_roa.data import merge_duplicates
from rl_roa.grid import Grid

__all__ = ["GPFitWarning", "GPSurrogate"]

_DTYPE = torch.float64
_FORMAT_VERSION = 1
_FORMAT_ANCHORED = 2
#: Box constraints on the hyperparameters (unit-box inputs, standardised targets).
_LENGTHSCALE_BOUNDS = (1e-3, 1e2)
_OUTPUTSCALE_BOUNDS = (1e-4, 1e4)
_NOISE_MAX = 1.0
#: Log-normal priors: (median, standard deviation of the log).
_LENGTHSCALE_PRIOR = (0.5, 1.5)
_OUTPUTSCALE_PRIOR = (1.0, 2.0)
_NOISE_PRIOR = (1e-4, 3.0)
#: Starting points of the optimiser: (lengthscale in the unit box, noise variance).
_RESTARTS = ((0.3, 1e-3), (0.1, 1e-5), (1.0, 1e-2))
#: Jitter escalation (added to the noise variance, standardised units; x10 per failure).
_JITTER_START = 1e-10
_JITTER_MAX = 1e-1
#: Elements of one (M, N, chunk) block in :meth:`GPSurrogate.predict` (4 MiB: small
#: blocks stay in cache; measured faster than larger ones).
_CHUNK_ELEMENTS = 2**19


class GPFitWarning(UserWarning):
    """A numerical problem the GP fit worked around (jitter, non-convergence, subsampling)."""


class _CholeskyFailure(RuntimeError):
    pass


# ---------------------------------------------------------------------------- kernel maths
def _matern_cross(a: torch.Tensor, b: torch.Tensor, nu: float, exact: bool = True) -> torch.Tensor:
    """Matérn correlation between scaled point sets ``(M, N, D)`` and ``(M, P, D)``.

    With ``exact``, distances are summed from per-feature differences (no
    ``|a|^2 + |b|^2 - 2ab`` cancellation; used for the training matrix); otherwise
    ``torch.cdist`` is used and the kernel formed in place in five elementwise passes
    (there were eight: 1.6x faster on (2, 4000, 330) blocks; these passes, more than the
    distances, are what a prediction spends). cdist's error near zero distance does not
    matter for the Matérn kernels with nu > 1, whose derivative vanishes at 0.
    """
    if exact:
        r2 = torch.zeros((a.shape[0], a.shape[1], b.shape[1]), dtype=a.dtype)
        for f in range(a.shape[-1]):
            diff = a[:, :, None, f] - b[:, None, :, f]
            r2.addcmul_(diff, diff)
        r = r2.sqrt_()
    else:
        r = torch.cdist(a, b)
    s = r.mul_(math.sqrt(2.0 * nu))  # c r
    e = torch.neg(s).exp_()
    if nu == 2.5:
        if exact:  # the training matrix: the rounding gpytorch's likelihood is checked to
            poly = s * s
            s = poly.div_(3.0).add_(s)
        else:
            s.addcmul_(s, s, value=1.0 / 3.0)  # c r + (c r)^2 / 3, element by element
    return s.add_(1.0).mul_(e)  # nu = 1.5: (1 + c r) e^{-c r}


def _displacement(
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


def _from_targets(
    grid: Grid, points: np.ndarray, targets: np.ndarray, anchor: np.ndarray | None
) -> np.ndarray:
    """Images from predicted targets, lifted relative to the query ``points``."""
    x = points[:, : targets.shape[1]]
    if anchor is None:
        return x + targets
    # An anchored image, moved by whole periods to within half a period of x.
    return x + grid.wrap_difference(anchor + targets - x)


def _check_anchor(grid: Grid, anchor) -> np.ndarray | None:
    """``anchor`` as a finite state of ``grid``'s dimension, or None."""
    if anchor is None:
        return None
    a = np.asarray(anchor, dtype=np.float64)
    if a.shape != (grid.ndim,) or not np.all(np.isfinite(a)):
        raise ValueError(f"anchor must be a finite state of shape ({grid.ndim},), got {anchor!r}")
    return a


def _standardisation(
    grid: Grid, X: np.ndarray, Y: np.ndarray, lifted: bool, anchor: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of the targets, per output."""
    disp = _displacement(grid, X, Y, lifted, anchor)
    mean = disp.mean(axis=0)
    std = disp.std(axis=0)
    return mean, np.where(std > 1e-12 * (1.0 + np.abs(mean)), std, 1.0)


def _check_input_grid(grid: Grid, input_grid: Grid | None) -> Grid:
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


def _merge(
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


def _prepare_pairs(X, Y, grid: Grid, nu, periodic_targets, input_grid, anchor=None):
    """Validated, merged training pairs: ``(X, Y, input_grid, lifted, n_given, n_merged)``.

    The checks and conventions every GP of this package fits under (exact and SVGP).
    """
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a Grid, got {type(grid).__name__}")
    if nu not in (1.5, 2.5):
        raise ValueError(f"nu must be 1.5 or 2.5 (Matérn with nu > 1), got {nu!r}")
    anchor = _check_anchor(grid, anchor)
    m = grid.ndim
    in_grid = _check_input_grid(grid, input_grid)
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
    X, Y, n_dup = _merge(X, Y, in_grid, lifted, anchor, grid)
    if len(X) < m + 1:
        raise ValueError(
            f"need at least M + 1 = {m + 1} distinct pairs to fit a GP in {m} dimensions, "
            f"got {len(X)} (of {n_input} given)"
        )
    return X, Y, in_grid, lifted, n_input, int(n_dup)


class SurrogateBase:
    """What the exact and the inducing-point GP share: shapes, input checks and the RMSE.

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


class GPSurrogate(SurrogateBase):
    """Independent exact GPs of the displacement ``phi_tau(x) - x``, one per state dimension.

    Build one with :meth:`fit` (or :meth:`load`); the constructor is internal.

    Attributes
    ----------
    grid : Grid
        The state box the inputs are scaled to (periodic dimensions taken from it).
    ndim : int
        State dimension M (number of inputs and of outputs).
    nu : float
        Matérn smoothness.
    info : dict
        ``n_pairs`` (pairs in the GP), ``n_hyper_pairs`` (pairs of the ML-II fit),
        ``n_input``, ``n_duplicates``, ``model`` (``"exact"`` or ``"subsample"``), ``nu``,
        ``periodic_targets`` (``"wrap"`` or ``"lifted"``), ``targets`` (``"displacement"``,
        or ``"image"`` with an ``anchor``), ``hyperparameters``
        (``features``, ``lengthscale`` (M, n_features) in state units, row = output;
        ``outputscale`` and ``noise`` (M,) in target units), ``jitter``,
        ``jitter_events``, ``iterations``, ``evaluations``, ``converged``, ``loss``,
        ``fit_seconds``.
    warnings : list of str
        Numerical events during the fit (jitter escalations, non-convergence, subsampling).
    anchor : ndarray of shape (M,) or None
        The state the images are modelled relative to (``fit(anchor=...)``); None: the
        targets are displacements.

    Examples
    --------
    >>> from rl_roa.data import sample_states
    >>> g = Grid([-1.0], [1.0], (8,))
    >>> X = sample_states(g, 32, seed=0)
    >>> gp = GPSurrogate.fit(X, 0.5 * X, g)
    >>> mean, std = gp.predict([[0.2]])
    >>> bool(abs(mean[0, 0] - 0.1) < 1e-3), bool(std[0, 0] < 1e-2), gp.info["model"]
    (True, True, 'exact')
    """

    def __init__(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        grid: Grid,
        *,
        nu: float,
        log_lengthscale: np.ndarray,
        log_outputscale: np.ndarray,
        log_noise: np.ndarray,
        jitter: float,
        lifted_targets: bool = False,
        tie_periodic: bool = False,
        info: dict | None = None,
        warnings_: list[str] | None = None,
        standardisation: tuple[np.ndarray, np.ndarray] | None = None,
        input_grid: Grid | None = None,
        anchor: np.ndarray | None = None,
    ) -> None:
        self.grid = grid
        self.input_grid = grid if input_grid is None else input_grid
        self.nu = float(nu)
        self.X = np.asarray(X, dtype=np.float64)
        self.Y = np.asarray(Y, dtype=np.float64)
        self.lifted_targets = bool(lifted_targets)
        self.anchor = _check_anchor(grid, anchor)
        self.tie_periodic = bool(tie_periodic)
        if standardisation is None:
            standardisation = _standardisation(
                grid, self.X, self.Y, self.lifted_targets, self.anchor
            )
        self._y_mean, self._y_std = standardisation
        self._log_lengthscale = torch.as_tensor(log_lengthscale, dtype=_DTYPE).clone()
        self._log_outputscale = torch.as_tensor(log_outputscale, dtype=_DTYPE).clone()
        self._log_noise = torch.as_tensor(log_noise, dtype=_DTYPE).clone()
        self.jitter = float(jitter)
        self.info = dict(info or {})
        self.warnings = list(warnings_ or [])
        self._build_cache()

    # ------------------------------------------------------------------ features
    @staticmethod
    def _feature_dims(grid: Grid) -> np.ndarray:
        """State dimension of each input feature (periodic dims give two features)."""
        return np.concatenate([[d, d] if p else [d] for d, p in enumerate(grid.periodic)]).astype(
            np.int64
        )

    @classmethod
    def _groups(cls, grid: Grid, tie_periodic: bool) -> np.ndarray:
        """Lengthscale index of each input feature."""
        dims = cls._feature_dims(grid)
        return dims if tie_periodic else np.arange(len(dims))

    @staticmethod
    def _feature_names(grid: Grid) -> list[str]:
        names = []
        for d, p in enumerate(grid.periodic):
            names += [f"cos x{d}", f"sin x{d}"] if p else [f"x{d}"]
        return names

    @staticmethod
    def _features(grid: Grid, points: np.ndarray) -> torch.Tensor:
        """Unit-box features, centred; periodic dims as a circle of circumference 1."""
        u = (points - grid.lower) / grid.period
        cols = []
        for d, p in enumerate(grid.periodic):
            if p:
                theta = 2.0 * np.pi * u[:, d]
                cols += [np.cos(theta) / (2 * np.pi), np.sin(theta) / (2 * np.pi)]
            else:
                cols.append(u[:, d] - 0.5)
        return torch.as_tensor(np.stack(cols, axis=1), dtype=_DTYPE)

    def _targets(self) -> torch.Tensor:
        disp = _displacement(self.grid, self.X, self.Y, self.lifted_targets, self.anchor)
        return torch.as_tensor(((disp - self._y_mean) / self._y_std).T.copy(), dtype=_DTYPE)

    # ------------------------------------------------------------------ cache
    def _build_cache(self) -> None:
        groups = torch.as_tensor(self._groups(self.input_grid, self.tie_periodic))
        with torch.no_grad():
            F = self._features(self.input_grid, self.X)
            ls = torch.exp(self._log_lengthscale)[:, groups]  # (M, Df)
            self._train_scaled = F[None, :, :] / ls[:, None, :]  # (M, N, Df)
            self._ls_feat = ls
            self._outputscale = torch.exp(self._log_outputscale)
            self._noise = torch.exp(self._log_noise)
            y = self._targets()
            K = _matern_cross(self._train_scaled, self._train_scaled, self.nu)
            K.mul_(self._outputscale[:, None, None])
            K.diagonal(dim1=-2, dim2=-1).add_((self._noise + self.jitter)[:, None])
            L, info = torch.linalg.cholesky_ex(K)
            if int(info.max()) > 0:
                raise _CholeskyFailure(f"posterior Cholesky failed with jitter {self.jitter:g}")
            self._alpha = torch.cholesky_solve(y[..., None], L)[..., 0]  # (M, N)
            self._L = L
            # Leave-one-out residuals over their predictive sd, in closed form:
            # r_i / s_i = [K^-1 y]_i / sqrt([K^-1]_ii) (standardisation cancels).
            inv_diag = torch.cholesky_inverse(L).diagonal(dim1=-2, dim2=-1)
            self._loo = (self._alpha.abs() / inv_diag.clamp_min(1e-300).sqrt()).T.numpy()
            self._log_det = 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(
        cls,
        X,
        Y,
        grid: Grid,
        *,
        nu: float = 2.5,
        max_iter: int = 100,
        rtol: float = 1e-6,
        seed: int | None = 0,
        inducing: int | None = None,
        inducing_threshold: int = 5000,
        min_noise: float = 1e-6,
        max_fit_pairs: int | None = 1000,
        warm_start: int | None = None,
        restarts: int = 1,
        periodic_targets: str = "auto",
        tie_periodic: bool = False,
        verbose: bool = False,
        input_grid: Grid | None = None,
        method: str = "auto",
        svgp_above: int | None = 5000,
        n_inducing: int | None = None,
        svgp_options: dict | None = None,
        device=None,
        anchor=None,
    ) -> GPSurrogate:
        """Fit the GP to pairs ``(x_i, y_i = phi_tau(x_i))`` by ML-II.

        Parameters
        ----------
        X, Y : array_like, shape (N, M)
            Initial states and their images (finite). Exact duplicate inputs are merged
            (images averaged); ``N`` must stay ``>= M + 1``.
        grid : Grid
            The state box (input scaling, periodic dimensions).
        nu : {2.5, 1.5}, default 2.5
            Matérn smoothness; must be > 1.
        max_iter : int, default 100
            Maximum L-BFGS-B iterations (per start).
        rtol : float, default 1e-6
            Stopping rule: L-BFGS-B stops when the loss (negative log marginal likelihood
            per pair, minus log priors) changes by less than ``rtol * max(1, |loss|)`` in
            one iteration (scipy's ``ftol``).
        seed : int, optional
            Seed of the random subsets (ML-II subset, warm start, large data).
        inducing : int, optional
            Number of pairs kept when the data are subsampled (default
            ``inducing_threshold``). Setting it subsamples whenever ``N > inducing``.
        inducing_threshold : int, default 5000
            Above this many pairs the GP is fitted to a random subsample
            (``info["model"] == "subsample"``) and a :class:`GPFitWarning` is issued.
        min_noise : float, default 1e-6
            Lower bound of the noise variance, relative to the variance of the standardised
            targets. Smaller values track deterministic data more closely but make the
            kernel matrix harder to factor (jitter then steps in).
        max_fit_pairs : int, optional
            ML-II runs on a random subset of at most this many pairs (default 1,000); the
            posterior then conditions on all pairs exactly. Each likelihood evaluation costs
            ``O(M N^3)``, so this bounds the fit time (``None``: all pairs).
        warm_start : int, optional
            With more pairs than this in the ML-II set, first optimise on a random subset of
            this size, then refine (``None``, the default, disables it).
        restarts : int, default 1
            Number of starting points of the optimiser (a short list of lengthscale / noise
            guesses); the lowest loss wins. With a warm start they run on its subset only.
        periodic_targets : {"auto", "wrap", "lifted"}, default "auto"
            Displacement along periodic dimensions: ``"wrap"`` takes the shortest wrapped
            difference (right when the images are wrapped into X and move less than half a
            period in ``tau``); ``"lifted"`` takes ``y - x`` as given (right when the map
            returns unwrapped angles, which is the only way to learn motions of more than
            half a turn: wrapping them makes the target jump by a period). ``"auto"``: lifted
            if some periodic image coordinate lies outside ``[lower, upper]``, else wrap.
        tie_periodic : bool, default False
            Give the cos and sin features of an angle one shared lengthscale (a stationary
            kernel on the circle). By default every input feature has its own ARD
            lengthscale, as gpytorch's ``MaternKernel(ard_num_dims=D)`` on the embedded
            inputs; measured on a pendulum map this fits markedly better (higher marginal
            likelihood, lower held-out error), because the dynamics are not rotation
            invariant in the angle.
        verbose : bool, default False
            Print the result of each optimisation.
        input_grid : Grid, optional
            Inputs with exogenous coordinates: ``X`` is then (N, D) with the state in its
            first M columns (those of ``grid``) followed by ``D - M`` further inputs (e.g.
            actions), scaled to the box of ``input_grid`` (D dimensions, its first M equal to
            ``grid``'s; only its bounds and periodic mask are used). ``Y`` stays (N, M).
            Default: the inputs are the state (``grid``).
        method : {"auto", "exact", "svgp"}, default "auto"
            ``"exact"``: this exact GP. ``"svgp"``: an inducing-point variational GP,
            :meth:`rl_roa.svgp.SVGPSurrogate.fit`. ``"auto"``: SVGP when there are more than
            ``svgp_above`` pairs, else exact. ``info["selected_by"]`` records the choice.
        svgp_above : int, optional
            Threshold of ``"auto"`` (default 5,000; None: never SVGP).
        n_inducing : int, optional
            Inducing points per output of the SVGP (default: see ``SVGPSurrogate.fit``).
        svgp_options : dict, optional
            Further keywords of :meth:`rl_roa.svgp.SVGPSurrogate.fit` (``batch_size``,
            ``lr``, ``max_epochs``, ``rtol``, ``patience``, ``init_pairs``, ...).
        device : str or torch.device, optional
            ``"cuda"`` when torch sees one; default CPU. Exact GP: the default device of
            :meth:`predict`; SVGP: training and prediction.
        anchor : array_like, shape (M,), optional
            Model the images themselves, as their wrapped offsets ``y - anchor``, instead of
            the displacements ``y - x`` (``periodic_targets`` then has no effect). For a long
            ``tau`` whose images gather at an attractor (give its state), the offsets are
            near zero all over X, while ``y - x`` runs across X and jumps by a period at
            the antipode of the attractor's angle: on the acrobot's swing-up at τ = 40 s
            (625 pairs) μ ± zσ held 95 % of held-out images with an anchor and 89 % without
            (``benchmarks/paper_run/acro_outside/scratch_runs.md``). Exact GP only:
            ``method="auto"`` then stays exact (and subsamples above ``inducing_threshold``).

        Returns
        -------
        GPSurrogate or rl_roa.svgp.SVGPSurrogate

        Raises
        ------
        ValueError
            Bad shapes, non-finite pairs, ``nu`` not in {1.5, 2.5}, fewer than ``M + 1``
            distinct pairs, an ``anchor`` that is not a finite state of ``grid`` or comes
            with ``method="svgp"``.
        """
        t0 = time.perf_counter()
        if method not in ("auto", "exact", "svgp"):
            raise ValueError(f"method must be 'auto', 'exact' or 'svgp', got {method!r}")
        n_given = len(np.asarray(X))
        if method == "auto" and anchor is not None:
            selected_by = "method='auto': an anchor (image targets) needs the exact GP"
        elif method == "auto" and svgp_above is not None and n_given > svgp_above:
            selected_by = f"method='auto': {n_given} pairs > svgp_above={svgp_above}"
        elif method == "auto":
            selected_by = f"method='auto': {n_given} pairs <= svgp_above={svgp_above}"
        else:
            selected_by = f"method={method!r}"
        if method == "svgp" or selected_by.startswith(f"method='auto': {n_given} pairs >"):
            from rl_roa.svgp import SVGPSurrogate

            if anchor is not None:
                raise ValueError(
                    "anchor (image targets) needs the exact GP, not method='svgp' "
                    "(method='exact' subsamples above inducing_threshold)"
                )
            if tie_periodic:
                raise ValueError("tie_periodic is not supported by the SVGP (method='svgp')")
            return SVGPSurrogate.fit(
                X,
                Y,
                grid,
                nu=nu,
                n_inducing=n_inducing,
                seed=seed,
                min_noise=min_noise,
                periodic_targets=periodic_targets,
                input_grid=input_grid,
                device=device,
                verbose=verbose,
                selected_by=selected_by,
                **(svgp_options or {}),
            )
        if not (0 < min_noise < _NOISE_MAX):
            raise ValueError(f"min_noise must be in (0, {_NOISE_MAX}), got {min_noise!r}")
        if int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        X, Y, in_grid, lifted, n_input, n_dup = _prepare_pairs(
            X, Y, grid, nu, "wrap" if anchor is not None else periodic_targets, input_grid, anchor
        )
        anchor = _check_anchor(grid, anchor)  # validated by _prepare_pairs already
        m = grid.ndim
        rng = np.random.default_rng(seed)
        notes: list[str] = []
        kind = "exact"
        cap = inducing_threshold if inducing is None else int(inducing)
        if cap < m + 1:
            raise ValueError(f"inducing must be >= M + 1 = {m + 1}, got {cap}")
        if len(X) > inducing_threshold or (inducing is not None and len(X) > cap):
            keep = np.sort(rng.choice(len(X), size=cap, replace=False))
            notes.append(f"subsampled {cap} of {len(X)} pairs")
            warnings.warn(
                f"GP fitted to a random subsample of {cap} of {len(X)} pairs",
                GPFitWarning,
                stacklevel=2,
            )
            X, Y = X[keep], Y[keep]
            kind = "subsample"

        y_mean, y_std = _standardisation(grid, X, Y, lifted, anchor)
        disp = (_displacement(grid, X, Y, lifted, anchor) - y_mean) / y_std
        F = cls._features(in_grid, X)
        y = torch.as_tensor(disp.T.copy(), dtype=_DTYPE)
        groups = cls._groups(in_grid, tie_periodic)
        n_hyper = len(X)
        if max_fit_pairs is not None and len(X) > max_fit_pairs:
            if max_fit_pairs < m + 1:
                raise ValueError(f"max_fit_pairs must be >= M + 1 = {m + 1}, got {max_fit_pairs}")
            hyper = np.sort(rng.choice(len(X), size=int(max_fit_pairs), replace=False))
            F, y, n_hyper = F[hyper], y[:, hyper], int(max_fit_pairs)
        fitter = _Fitter(F, y, groups, m, nu, min_noise)
        iterations = events = evaluations = 0
        starts = [fitter.initial(*_RESTARTS[k % len(_RESTARTS)]) for k in range(max(1, restarts))]
        if warm_start is not None and n_hyper > warm_start:
            # Hyperparameters first on a subset (restarts are cheap there), then refined.
            sub = np.sort(rng.choice(n_hyper, size=int(warm_start), replace=False))
            warm = _Fitter(F[sub], y[:, sub], groups, m, nu, min_noise)
            best = min(
                (warm.optimise(t, max(max_iter, 100), rtol, verbose) for t in starts),
                key=lambda res: res[1],
            )
            iterations += best[2]
            starts = [best[0]]
            fitter.jitter = warm.jitter
            events += warm.events
            evaluations += warm.evaluations
        results = [fitter.optimise(t, max_iter, rtol, verbose) for t in starts]
        theta, loss, it, converged = min(results, key=lambda res: res[1])
        iterations += it
        events += fitter.events
        evaluations += fitter.evaluations
        if not converged:
            notes.append(f"L-BFGS-B stopped after {max_iter} iterations without converging")
        log_ls, log_os, log_noise = fitter.split(theta)
        jitter = fitter.jitter
        # The posterior factor can still fail where the loss did not (rare): escalate.
        while True:
            try:
                gp = cls(
                    X,
                    Y,
                    grid,
                    nu=nu,
                    log_lengthscale=log_ls,
                    log_outputscale=log_os,
                    log_noise=log_noise,
                    jitter=jitter,
                    lifted_targets=lifted,
                    tie_periodic=tie_periodic,
                    input_grid=input_grid,
                    anchor=anchor,
                )
                break
            except _CholeskyFailure:
                jitter = _JITTER_START if jitter == 0 else 10 * jitter
                events += 1
                notes.append(f"posterior Cholesky failed; jitter raised to {jitter:g}")
                if jitter > _JITTER_MAX:
                    raise np.linalg.LinAlgError(
                        f"kernel matrix not positive definite even with jitter {jitter:g}"
                    ) from None
        if events:
            notes.append(
                f"Cholesky failed {events} times; jitter raised to {jitter:g}"
                " (relative to the standardised target variance)"
            )
            warnings.warn(
                f"kernel matrix not positive definite {events} times; fitted with "
                f"jitter {jitter:g} (standardised units)",
                GPFitWarning,
                stacklevel=2,
            )
        gp.warnings = notes
        gp.info = {
            "n_pairs": len(X),
            "n_hyper_pairs": n_hyper,
            "n_input": n_input,
            "n_duplicates": int(n_dup),
            "model": kind,
            "nu": float(nu),
            "periodic_targets": "lifted" if lifted else "wrap",
            "targets": "displacement" if anchor is None else "image",
            "anchor": None if anchor is None else anchor.tolist(),
            "hyperparameters": gp.hyperparameters(),
            "jitter": float(jitter),
            "jitter_events": int(events),
            "iterations": int(iterations),
            "evaluations": int(evaluations),
            "converged": bool(converged),
            "loss": float(loss),
            "fit_seconds": time.perf_counter() - t0,
        }
        gp.info["selected_by"] = selected_by
        if device is not None:
            from rl_roa.svgp import resolve_device

            gp.device = resolve_device(device)
        return gp

    # ------------------------------------------------------------------ hyperparameters
    def condition(self, X, Y) -> GPSurrogate:
        """The same GP (hyperparameters kept) conditioned on new pairs ``X, Y``.

        A posterior update without ML-II: one Cholesky factor, for refinement rounds
        between full refits. Duplicate inputs are merged; jitter escalates on failure.
        """
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        m, d_in = self.ndim, self.n_inputs
        if X.ndim != 2 or X.shape[1] != d_in or Y.shape != (len(X), m):
            raise ValueError(
                f"X and Y must have shapes (N, {d_in}) and (N, {m}), got {X.shape}, {Y.shape}"
            )
        X, Y, n_dup = _merge(X, Y, self.input_grid, self.lifted_targets, self.anchor, self.grid)
        if len(X) < m + 1:
            raise ValueError(f"need at least M + 1 = {m + 1} distinct pairs, got {len(X)}")
        jitter = self.jitter
        while True:
            try:
                gp = type(self)(
                    X,
                    Y,
                    self.grid,
                    nu=self.nu,
                    log_lengthscale=self._log_lengthscale,
                    log_outputscale=self._log_outputscale,
                    log_noise=self._log_noise,
                    jitter=jitter,
                    lifted_targets=self.lifted_targets,
                    tie_periodic=self.tie_periodic,
                    info={**self.info, "n_pairs": len(X), "n_duplicates": n_dup, "refit": False},
                    warnings_=self.warnings,
                    standardisation=(self._y_mean, self._y_std),
                    input_grid=self.input_grid,
                    anchor=self.anchor,
                )
                break
            except _CholeskyFailure:
                jitter = _JITTER_START if jitter == 0 else 10 * jitter
                if jitter > _JITTER_MAX:
                    raise np.linalg.LinAlgError(
                        f"kernel matrix not positive definite even with jitter {jitter:g}"
                    ) from None
        gp.info["jitter"] = jitter
        return gp

    def hyperparameters(self) -> dict:
        """Fitted hyperparameters in state / target units (JSON-ready lists).

        ``lengthscale[l][f]`` is output ``l``'s lengthscale of input feature ``f`` (names in
        ``features``: ``"x<d>"``, or ``"cos x<d>"`` / ``"sin x<d>"`` for an angle), in the
        units of state dimension ``d`` (for an angle: along the chord, about radians-like
        units for short distances).
        """
        period = self.input_grid.period[self._feature_dims(self.input_grid)]
        ls = self._ls_feat.numpy() * period[None, :]
        var = self._y_std**2
        return {
            "features": self._feature_names(self.input_grid),
            "lengthscale": ls.tolist(),
            "outputscale": (torch.exp(self._log_outputscale).numpy() * var).tolist(),
            "noise": (torch.exp(self._log_noise).numpy() * var).tolist(),
        }

    def log_marginal_likelihood(self) -> np.ndarray:
        """Log marginal likelihood per pair of each output GP (standardised targets, no priors).

        Equals gpytorch's ``ExactMarginalLogLikelihood`` of the same model, shape (M,).
        """
        y = self._targets()
        n = y.shape[-1]
        with torch.no_grad():
            quad = (y * self._alpha).sum(-1)
            lml = -0.5 * (quad + self._log_det + n * math.log(2 * math.pi)) / n
        return lml.numpy()

    # ------------------------------------------------------------------ prediction
    def loo_scores(self) -> np.ndarray:
        """Leave-one-out standardised errors ``|y_i - μ_{-i}(x_i)| / σ_{-i}(x_i)``, (N, M).

        Exact for the fitted hyperparameters (closed form from the Cholesky factor). Were the
        GP calibrated, each column would be half-normal; :class:`rl_roa.GPMap` uses their
        quantile to widen σ where it is not (``calibrate=True``).
        """
        return self._loo.copy()

    #: Default device of :meth:`predict` (None: the CPU); set by ``fit(device=...)``.
    device = None

    def _device_tensors(self, device):
        """The prediction cache on ``device`` (copied once per device and kept)."""
        from rl_roa.svgp import resolve_device

        dev = resolve_device(self.device if device is None else device)
        names = ("_train_scaled", "_ls_feat", "_alpha", "_L", "_outputscale", "_noise")
        if dev.type == "cpu":
            return dev, tuple(getattr(self, k) for k in names)
        moved = self.__dict__.setdefault("_moved", {})
        if dev not in moved:
            moved[dev] = tuple(getattr(self, k).to(dev) for k in names)
        return dev, moved[dev]

    def predict(
        self,
        points,
        chunk_size: int | None = None,
        include_noise: bool = False,
        *,
        return_std: bool = True,
        progress: bool | None = None,
        device=None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Posterior mean image and standard deviation at ``points``.

        Parameters
        ----------
        points : array_like, shape (P, M)
            Query states (finite; periodic coordinates need not be wrapped).
        chunk_size : int, optional
            Points per block; default keeps each ``(M, N, chunk)`` block near 4 MiB.
        include_noise : bool, default False
            Add the fitted observation noise to the variance (predictive σ of a new
            observation rather than of the latent map).
        return_std : bool, default True
            With False, only the mean is computed (``std`` is None) — about ``N`` times
            cheaper per point, e.g. for grid vertices.
        progress : bool, optional
            Show a tqdm progress bar; default: when ``P > 100,000``.
        device : str or torch.device, optional
            Where the arithmetic runs (default :attr:`device`: the CPU unless :meth:`fit` was
            given one); the cached factor is copied there once. Results are numpy arrays.

        Returns
        -------
        mean : ndarray, shape (P, M)
            Predicted image ``x + E[phi_tau(x) - x]``, lifted relative to ``x`` (not wrapped;
            with an ``anchor``, the predicted image moved to within half a period of ``x``).
        std : ndarray, shape (P, M) or None
            Posterior standard deviation of each output.
        """
        pts = self._check_points(points)
        p = len(pts)
        m, n = self._alpha.shape
        if chunk_size is None:
            chunk_size = max(64, _CHUNK_ELEMENTS // (m * n))
        if int(chunk_size) != chunk_size or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        chunk_size = int(chunk_size)
        dev, (train, ls_feat, alpha, L, s2, noise) = self._device_tensors(device)
        feats = self._features(self.input_grid, pts).to(dev)
        disp = torch.empty((m, p), dtype=_DTYPE, device=dev)
        var = torch.empty((m, p), dtype=_DTYPE, device=dev) if return_std else None
        starts = range(0, p, chunk_size)
        if progress is None:
            progress = p > 100_000
        if progress:
            from rl_roa.progress import progress as track

            starts = track(starts, desc="GP predict", unit="chunk", disable=False)
        with torch.no_grad():
            alpha_s2, s2sq = alpha * s2[:, None], s2 * s2
            for i in starts:
                b = feats[None, i : i + chunk_size, :] / ls_feat[:, None, :]
                # The correlation, not the covariance s2 * corr: s2 is folded into the
                # weights below, which saves a pass over the block.
                ks = _matern_cross(train, b, self.nu, exact=False)
                disp[:, i : i + chunk_size] = (alpha_s2[:, None, :] @ ks)[:, 0, :]
                if var is not None:
                    v = torch.linalg.solve_triangular(L, ks, upper=False)
                    q = (v * v).sum(-2).mul_(s2sq[:, None])
                    var[:, i : i + chunk_size] = (s2[:, None] - q).clamp_min(0.0)
        mean = _from_targets(
            self.grid, pts, disp.cpu().numpy().T * self._y_std + self._y_mean, self.anchor
        )
        if var is None:
            return mean, None
        if include_noise:
            var = var + noise[:, None]
        std = np.sqrt(var.cpu().numpy().T) * self._y_std
        return mean, std

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Save data, hyperparameters and fit info with ``torch.save``.

        The Cholesky factor is recomputed by :meth:`load` from the saved float64 values,
        which reproduces the predictions exactly on the same machine and library versions.
        """
        torch.save(
            {
                # Format 2 adds the anchor: a reader of format 1 must not predict without it.
                "format": _FORMAT_VERSION if self.anchor is None else _FORMAT_ANCHORED,
                "grid": self.grid.to_dict(),
                "X": torch.as_tensor(self.X),
                "Y": torch.as_tensor(self.Y),
                "nu": self.nu,
                "log_lengthscale": self._log_lengthscale,
                "log_outputscale": self._log_outputscale,
                "log_noise": self._log_noise,
                "jitter": self.jitter,
                "lifted_targets": self.lifted_targets,
                "anchor": None if self.anchor is None else torch.as_tensor(self.anchor),
                "tie_periodic": self.tie_periodic,
                "input_grid": None if self.input_grid is self.grid else self.input_grid.to_dict(),
                "info": self.info,
                "warnings": self.warnings,
            },
            Path(path),
        )

    @classmethod
    def load(cls, path: str | Path) -> GPSurrogate:
        """Load a surrogate written by :meth:`save`."""
        state = torch.load(Path(path), weights_only=True)
        if state.get("model") == "svgp":  # written by rl_roa.svgp.SVGPSurrogate.save
            from rl_roa.svgp import SVGPSurrogate

            return SVGPSurrogate._from_state(state, path)
        if state.get("format") not in (_FORMAT_VERSION, _FORMAT_ANCHORED) or (
            state["format"] == _FORMAT_ANCHORED and state.get("anchor") is None
        ):
            raise ValueError(f"unknown GPSurrogate file format {state.get('format')!r} in {path}")
        g = state["grid"]
        grid = Grid(g["lower"], g["upper"], g["shape"], g["periodic"])
        gi = state.get("input_grid")
        input_grid = (
            None if gi is None else Grid(gi["lower"], gi["upper"], gi["shape"], gi["periodic"])
        )
        return cls(
            state["X"].numpy(),
            state["Y"].numpy(),
            grid,
            nu=state["nu"],
            log_lengthscale=state["log_lengthscale"].numpy(),
            log_outputscale=state["log_outputscale"].numpy(),
            log_noise=state["log_noise"].numpy(),
            jitter=state["jitter"],
            lifted_targets=state["lifted_targets"],
            tie_periodic=state["tie_periodic"],
            info=state["info"],
            warnings_=state["warnings"],
            input_grid=input_grid,
            anchor=None if state.get("anchor") is None else state["anchor"].numpy(),
        )

    def __repr__(self) -> str:
        return (
            f"GPSurrogate(ndim={self.ndim}, n_pairs={len(self.X)}, nu={self.nu}, "
            f"model={self.info.get('model', '?')!r})"
        )


class _Fitter:
    """Negative log marginal likelihood per pair (plus priors), its gradient, and L-BFGS-B.

    The parameter vector is ``theta = [log lengthscale (M, M) | log outputscale (M,) |
    log noise (M,)]`` for unit-box inputs and standardised targets. The gradient is the
    closed form ``1/2 tr((K^-1 - alpha alpha^T) dK/dtheta)``, cheaper than autograd
    through the Cholesky factor.
    """

    def __init__(self, F: torch.Tensor, y: torch.Tensor, groups, m: int, nu, min_noise):
        self.nu = nu
        self.m = m
        groups = np.asarray(groups)
        self.k = int(groups.max()) + 1  # lengthscales per output
        self.min_noise = min_noise
        self.y = y  # (M, N)
        self.n = y.shape[-1]
        # Squared unscaled distance along each state dimension, (M_state, N, N); exact
        # differences, no |a|^2 + |b|^2 - 2ab cancellation.
        d2 = torch.zeros((self.k, self.n, self.n), dtype=_DTYPE)
        for f, d in enumerate(groups):
            diff = F[:, f, None] - F[None, :, f]
            d2[d] += diff * diff
        self.d2 = d2
        self.eye = torch.eye(self.n, dtype=_DTYPE)
        self.jitter = 0.0
        self.events = 0
        self.evaluations = 0

    def bounds(self) -> list[tuple[float, float]]:
        m = self.m
        ls = [tuple(np.log(_LENGTHSCALE_BOUNDS))] * (m * self.k)
        os_ = [tuple(np.log(_OUTPUTSCALE_BOUNDS))] * m
        noise = [(math.log(self.min_noise), math.log(_NOISE_MAX))] * m
        return ls + os_ + noise

    def initial(self, lengthscale: float = 0.3, noise: float = 1e-3) -> np.ndarray:
        m = self.m
        return np.concatenate(
            [
                np.full(m * self.k, math.log(lengthscale)),
                np.zeros(m),
                np.full(m, math.log(max(noise, 10 * self.min_noise))),
            ]
        )

    def split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m, q = self.m, self.m * self.k
        return theta[:q].reshape(m, self.k), theta[q : q + m], theta[q + m :]

    def factor(self, K0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Cholesky factor of ``K0 + (noise + jitter) I``, escalating the jitter on failure."""
        while True:
            K = K0.clone()
            K.diagonal(dim1=-2, dim2=-1).add_((noise + self.jitter)[:, None])
            L, info = torch.linalg.cholesky_ex(K)
            if int(info.max()) == 0:
                return L
            self.events += 1
            self.jitter = _JITTER_START if self.jitter == 0 else 10 * self.jitter
            if self.jitter > _JITTER_MAX:
                raise np.linalg.LinAlgError(
                    f"kernel matrix not positive definite even with jitter {self.jitter:g}"
                )

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        self.evaluations += 1
        m = self.m
        log_ls, log_os, log_noise = (torch.as_tensor(v, dtype=_DTYPE) for v in self.split(theta))
        inv_ls2 = torch.exp(-2.0 * log_ls)  # (M, M_state)
        r = torch.einsum("md,dij->mij", inv_ls2, self.d2).sqrt_()
        c = math.sqrt(2.0 * self.nu)
        r.mul_(c)  # r <- c r
        e = torch.exp(-r)
        if self.nu == 2.5:
            g = r + 1.0
            corr = r * r
            corr.div_(3.0).add_(g).mul_(e)  # (1 + cr + (cr)^2/3) e
            g.mul_(e).mul_(5.0 / 3.0)  # -2 dcorr/d(r^2)
        else:
            corr = r.add_(1.0).mul_(e)
            g = e.mul_(3.0)
        s2 = torch.exp(log_os)
        noise = torch.exp(log_noise)
        L = self.factor(corr * s2[:, None, None], noise)
        alpha = torch.cholesky_solve(self.y[..., None], L)  # (M, N, 1)
        nll = 0.5 * (self.y * alpha[..., 0]).sum(-1)
        nll = nll + torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
        nll = nll + 0.5 * self.n * math.log(2 * math.pi)
        W = torch.baddbmm(torch.cholesky_inverse(L), alpha, alpha.mT, alpha=-1.0)
        flat_w = W.reshape(m, 1, -1)
        g_os = 0.5 * s2 * (flat_w @ corr.reshape(m, -1, 1))[:, 0, 0]
        g_noise = 0.5 * noise * W.diagonal(dim1=-2, dim2=-1).sum(-1)
        wg = g.mul_(W).reshape(m, -1)
        g_ls = 0.5 * s2[:, None] * inv_ls2 * (wg @ self.d2.reshape(self.k, -1).T)
        value = float(nll.sum())
        grad = np.concatenate([g_ls.reshape(-1).numpy(), g_os.numpy(), g_noise.numpy()])
        # Log-normal priors on the hyperparameters (densities in theta, hence the -log theta).
        prior, dprior = 0.0, np.zeros_like(theta)
        offset = 0
        for (median, sd), size in (
            (_LENGTHSCALE_PRIOR, self.m * self.k),
            (_OUTPUTSCALE_PRIOR, self.m),
            (_NOISE_PRIOR, self.m),
        ):
            v = theta[offset : offset + size]
            z = (v - math.log(median)) / sd
            prior += float(np.sum(-0.5 * z * z - v))
            dprior[offset : offset + size] = -z / sd - 1.0
            offset += size
        return (value - prior) / self.n, (grad - dprior) / self.n

    def optimise(self, theta0: np.ndarray, max_iter: int, rtol: float, verbose: bool):
        """Minimise by L-BFGS-B; stop when the loss changes by less than ``rtol`` (relative)."""
        res = optimize.minimize(
            self,
            theta0,
            jac=True,
            method="L-BFGS-B",
            bounds=self.bounds(),
            options={"maxiter": int(max_iter), "ftol": float(rtol), "gtol": 1e-8},
        )
        if verbose:
            print(
                f"GP fit n={self.n}: loss {res.fun:.6g} after {res.nit} iterations "
                f"({res.nfev} evaluations), jitter {self.jitter:g}: {res.message}"
            )
        converged = bool(res.success) or res.nit < max_iter
        return np.asarray(res.x), float(res.fun), int(res.nit), converged
