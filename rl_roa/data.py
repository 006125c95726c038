"""Training data for the GP surrogate: initial states, pairs ``(x, phi_tau(x))``, propagations.

GPMG learns the time-``tau`` map ``phi_tau`` of a closed loop from pairs
``(x_i, y_i = phi_tau(x_i))`` (DESIGN §1.1). They come either from short rollouts of the
policy from chosen initial states (:func:`sample_states`, :func:`rollout_pairs`) or from
``tau``-segments cut out of recorded trajectories (:func:`segment_trajectories`). Every
integrator step of one state spent on the true system is one *propagation*; the count is kept
in :class:`Pairs` together with the pairs that had to be dropped (non-finite image, or an image
outside X along a non-periodic dimension): those are left out of the fit but their
propagations still count.

Functions
---------
sample_states
    Scrambled Sobol or uniform initial states in X.
rollout_pairs
    Apply a closed-loop time-``tau`` map to states, count propagations, drop bad images.
segment_trajectories
    Cut recorded trajectories into pairs without crossing episode ends.
merge_duplicates
    Merge pairs with identical inputs (their images averaged).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.stats import qmc

from rl_roa.grid import Grid

__all__ = [
    "Pairs",
    "merge_duplicates",
    "pairs_from_images",
    "propagate",
    "rollout_pairs",
    "sample_states",
    "segment_trajectories",
]


def _bounds(grid_or_bounds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower, upper and periodic mask of a :class:`Grid` or a ``(lower, upper)`` pair."""
    if isinstance(grid_or_bounds, Grid):
        return grid_or_bounds.lower, grid_or_bounds.upper, grid_or_bounds.periodic
    try:
        lower, upper = grid_or_bounds
    except (TypeError, ValueError):
        raise ValueError(
            f"expected a Grid or a (lower, upper) pair, got {grid_or_bounds!r}"
        ) from None
    lower = np.asarray(lower, dtype=np.float64).reshape(-1)
    upper = np.asarray(upper, dtype=np.float64).reshape(-1)
    if lower.shape != upper.shape or lower.size == 0:
        raise ValueError(f"lower and upper must match, got shapes {lower.shape} and {upper.shape}")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError(f"bounds must be finite, got {lower} and {upper}")
    if np.any(lower >= upper):
        raise ValueError(f"need lower < upper in every dimension, got {lower} and {upper}")
    return lower, upper, np.zeros(lower.size, dtype=bool)


def _as_states(name: str, value, ndim: int | None = None, *, finite: bool = True) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or (ndim is not None and arr.shape[1] != ndim):
        want = f"(N, {ndim})" if ndim is not None else "(N, M)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        raise ValueError(f"{name} has non-finite entries in rows {bad[:10].tolist()}")
    return arr


def sample_states(
    grid_or_bounds, n: int, method: str = "sobol", seed: int | np.random.Generator | None = None
) -> np.ndarray:
    """Initial states spread over the box X.

    Parameters
    ----------
    grid_or_bounds : Grid or tuple of array_like
        The state box: a :class:`~rl_roa.grid.Grid` or a pair ``(lower, upper)``.
    n : int
        Number of states, ``n >= 1``. Sobol points are best balanced when ``n`` is a power
        of two, but any ``n`` is accepted (the first ``n`` points of the scrambled sequence).
    method : {"sobol", "uniform"}, default "sobol"
        Scrambled Sobol (low discrepancy, :class:`scipy.stats.qmc.Sobol`) or i.i.d. uniform.
    seed : int or numpy.random.Generator, optional
        Seed of the scrambling or of the uniform draws.

    Returns
    -------
    ndarray, shape (n, M)
        States inside ``[lower, upper)``.

    Examples
    --------
    >>> x = sample_states(([0.0, -1.0], [1.0, 1.0]), 8, seed=0)
    >>> x.shape, bool(((x >= [0, -1]) & (x <= [1, 1])).all())
    ((8, 2), True)
    """
    lower, upper, _ = _bounds(grid_or_bounds)
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    n = int(n)
    rng = np.random.default_rng(seed)
    if method == "sobol":
        sampler = qmc.Sobol(d=lower.size, scramble=True, seed=rng)
        with warnings.catch_warnings():
            # "balance properties ... power of 2": the caller chose n on purpose.
            warnings.simplefilter("ignore", UserWarning)
            unit = sampler.random(n)
    elif method == "uniform":
        unit = rng.random((n, lower.size))
    else:
        raise ValueError(f"method must be 'sobol' or 'uniform', got {method!r}")
    return lower + unit * (upper - lower)


@dataclass
class Pairs:
    """Pairs ``(x_i, y_i = phi_tau(x_i))`` kept for the fit, and what they cost.

    Attributes
    ----------
    X : ndarray, shape (N, M)
        Initial states.
    Y : ndarray, shape (N, M)
        Their images after time ``tau`` (periodic dimensions as returned by the map, lifted
        or wrapped; the surrogate takes wrapped differences).
    propagations : int
        Integrator steps of one state spent on the true system for these pairs, including
        the dropped ones.
    n_nonfinite : int
        Pairs dropped because the image was not finite.
    n_outside : int
        Pairs dropped because the image left X along a non-periodic dimension.
    escaped : ndarray, shape (K, M), optional
        Initial states of the dropped pairs: evidence that the map leaves X (or blows up)
        there. The confidence map sends their cells to the sink (DESIGN §1.1).
    """

    X: np.ndarray
    Y: np.ndarray
    propagations: int = 0
    n_nonfinite: int = 0
    n_outside: int = 0
    escaped: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.X = _as_states("X", self.X)
        if self.escaped is None:
            self.escaped = np.empty((0, self.X.shape[1]))
        self.escaped = np.asarray(self.escaped, dtype=np.float64).reshape(-1, self.X.shape[1])
        self.Y = _as_states("Y", self.Y, self.X.shape[1])
        if len(self.X) != len(self.Y):
            raise ValueError(
                f"X and Y must have the same length, got {len(self.X)} and {len(self.Y)}"
            )
        if self.propagations < 0:
            raise ValueError(f"propagations must be >= 0, got {self.propagations}")

    @classmethod
    def empty(cls, ndim: int) -> Pairs:
        """No pairs, in ``ndim`` state dimensions."""
        return cls(np.empty((0, ndim)), np.empty((0, ndim)))

    @property
    def n_pairs(self) -> int:
        """Number of pairs kept."""
        return len(self.X)

    @property
    def n_dropped(self) -> int:
        """Number of pairs dropped (non-finite plus outside X)."""
        return self.n_nonfinite + self.n_outside

    @property
    def ndim(self) -> int:
        """State dimension M."""
        return self.X.shape[1]

    def __add__(self, other: Pairs) -> Pairs:
        """Concatenate two sets of pairs, adding their counts."""
        if not isinstance(other, Pairs):
            return NotImplemented
        if other.ndim != self.ndim:
            raise ValueError(f"cannot join pairs of dimension {self.ndim} and {other.ndim}")
        return Pairs(
            np.concatenate([self.X, other.X]),
            np.concatenate([self.Y, other.Y]),
            self.propagations + other.propagations,
            self.n_nonfinite + other.n_nonfinite,
            self.n_outside + other.n_outside,
            np.concatenate([self.escaped, other.escaped]),
        )

    def to_dict(self) -> dict:
        """Counts only, JSON-ready."""
        return {
            "n_pairs": self.n_pairs,
            "propagations": int(self.propagations),
            "n_nonfinite": int(self.n_nonfinite),
            "n_outside": int(self.n_outside),
        }


def _filter(X: np.ndarray, Y: np.ndarray, grid: Grid | None, propagations: int) -> Pairs:
    """Drop pairs with a non-finite image, or (given a grid) an image outside X."""
    finite = np.all(np.isfinite(Y), axis=1) & np.all(np.isfinite(X), axis=1)
    keep = finite.copy()
    n_outside = 0
    if grid is not None:
        inside = grid.contains(np.where(finite[:, None], Y, grid.lower))
        outside = finite & ~inside
        n_outside = int(outside.sum())
        keep &= inside
    ok_x = np.all(np.isfinite(X), axis=1)
    return Pairs(
        X[keep], Y[keep], int(propagations), int((~finite).sum()), n_outside, X[~keep & ok_x]
    )


def rollout_pairs(
    step: Callable[[np.ndarray], np.ndarray],
    X,
    grid: Grid | None = None,
    *,
    steps_per_pair: int | None = None,
) -> Pairs:
    """Images of states under a closed-loop time-``tau`` map, with the propagations spent.

    Parameters
    ----------
    step : callable
        Batched closed-loop map ``(N, M) -> (N, M)``. If it has an integer attribute
        ``propagations`` (integrator steps of one state so far), it is read before and after
        the call and the difference is the count.
    X : array_like, shape (N, M)
        Initial states (finite).
    grid : Grid, optional
        The state box. With it, pairs whose image leaves X along a non-periodic dimension
        are dropped (and counted in ``n_outside``; DESIGN §1.1).
    steps_per_pair : int, optional
        Integrator steps per state, used when ``step`` has no ``propagations`` counter.
        Without either, each state counts as one propagation.

    Returns
    -------
    Pairs
        The kept pairs; ``propagations`` covers all ``N`` states, dropped ones included.

    Examples
    --------
    >>> p = rollout_pairs(lambda x: 0.5 * x, [[1.0, 2.0], [3.0, 4.0]], steps_per_pair=10)
    >>> p.n_pairs, p.propagations
    (2, 20)
    """
    X = _as_states("X", X, None if grid is None else grid.ndim)
    Y, propagations = propagate(step, X, steps_per_pair=steps_per_pair)
    return _filter(X, Y, grid, propagations)


def propagate(
    step: Callable[[np.ndarray], np.ndarray], X: np.ndarray, *, steps_per_pair: int | None = None
) -> tuple[np.ndarray, int]:
    """All images ``step(X)`` (non-finite and outside-X ones included) and their cost.

    The counting rules of :func:`rollout_pairs`, for callers that follow trajectories
    and need every image, not only the kept pairs.
    """
    counter = getattr(step, "propagations", None)
    before = int(counter) if counter is not None else None
    Y = np.asarray(step(X.copy()), dtype=np.float64)
    if Y.shape != X.shape:
        raise ValueError(f"step must return shape {X.shape}, got {Y.shape}")
    if before is not None:
        propagations = int(step.propagations) - before
        if propagations < 0:
            raise ValueError(f"step.propagations decreased by {-propagations} during the call")
    elif steps_per_pair is not None:
        if int(steps_per_pair) != steps_per_pair or steps_per_pair < 0:
            raise ValueError(
                f"steps_per_pair must be a non-negative integer, got {steps_per_pair!r}"
            )
        propagations = int(steps_per_pair) * len(X)
    else:
        propagations = len(X)
    return Y, propagations


def pairs_from_images(X, Y, grid: Grid | None, propagations: int = 0) -> Pairs:
    """Pairs from states and their images, dropping (and counting) non-finite and escaped ones."""
    X = _as_states("X", X, None if grid is None else grid.ndim)
    Y = np.asarray(Y, dtype=np.float64)
    return _filter(X, Y, grid, propagations)


def segment_trajectories(
    states,
    dones,
    dt: float,
    tau: float,
    *,
    grid: Grid | None = None,
    stride: int = 1,
) -> Pairs:
    """Cut recorded trajectories into pairs ``(x_t, x_{t+k})`` with ``k dt = tau``.

    Parameters
    ----------
    states : array_like, shape (T, M)
        Consecutive recorded states, episodes one after the other.
    dones : array_like of bool, shape (T,)
        ``dones[t]`` is True when ``states[t]`` is the last state of its episode
        (termination or truncation); the next row starts a new episode. A pair never
        spans an episode end.
    dt : float
        Time between consecutive states, ``> 0``.
    tau : float
        Time horizon of the pairs; must be a whole multiple of ``dt``.
    grid : Grid, optional
        With it, pairs whose image leaves X (non-periodic dims) are dropped and counted.
    stride : int, default 1
        Start a segment every ``stride`` states (1: all overlapping segments; ``k``:
        non-overlapping ones).

    Returns
    -------
    Pairs
        ``propagations`` is 0: recorded transitions were paid for by whoever recorded them.
        Pairs touching a non-finite state are dropped and counted in ``n_nonfinite``.

    Examples
    --------
    >>> s = np.arange(10.0)[:, None]
    >>> d = np.zeros(10, bool); d[4] = True          # episodes 0..4 and 5..9
    >>> segment_trajectories(s, d, dt=0.1, tau=0.3).X.ravel().tolist()
    [0.0, 1.0, 5.0, 6.0]
    """
    states = _as_states("states", states, None if grid is None else grid.ndim, finite=False)
    dones = np.asarray(dones)
    if dones.shape != (len(states),):
        raise ValueError(f"dones must have shape ({len(states)},), got {dones.shape}")
    dones = dones.astype(bool)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt!r}")
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be positive, got {tau!r}")
    k = int(round(tau / dt))
    if k < 1 or abs(k * dt - tau) > 1e-9 * max(1.0, abs(tau)):
        raise ValueError(f"tau={tau!r} is not a whole multiple of dt={dt!r}")
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    n = len(states)
    if n <= k:
        empty = np.empty((0, states.shape[1]))
        return Pairs(empty, empty.copy())
    episode = np.cumsum(dones) - dones  # episode id of each row
    start = np.arange(n - k)
    same = episode[start] == episode[start + k]
    # Position inside its episode, so that the stride restarts with every episode.
    first_row = np.flatnonzero(np.r_[True, dones[:-1]])
    pos = np.arange(n) - first_row[episode]
    ok = same & (pos[start] % int(stride) == 0)
    t = start[ok]
    return _filter(states[t], states[t + k], grid, 0)


def merge_duplicates(X, Y, grid: Grid | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge pairs with identical inputs, averaging their images.

    Parameters
    ----------
    X, Y : array_like, shape (N, M)
        Pairs (finite).
    grid : Grid, optional
        With periodic dimensions, images are averaged as ``x + mean(wrapped y - x)`` so that
        images on both sides of the seam average correctly.

    Returns
    -------
    X, Y : ndarray, shape (K, M)
        Unique inputs (sorted lexicographically) and their mean images.
    n_merged : int
        ``N - K``, the number of pairs merged away.

    Examples
    --------
    >>> X, Y, n = merge_duplicates([[0.0], [0.0], [1.0]], [[1.0], [3.0], [5.0]])
    >>> X.ravel().tolist(), Y.ravel().tolist(), n
    ([0.0, 1.0], [2.0, 5.0], 1)
    """
    X = _as_states("X", X, None if grid is None else grid.ndim)
    Y = _as_states("Y", Y, X.shape[1])
    if len(X) != len(Y):
        raise ValueError(f"X and Y must have the same length, got {len(X)} and {len(Y)}")
    Xu, inverse, counts = np.unique(X, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    if len(Xu) == len(X):
        order = np.argsort(inverse)
        return Xu, Y[order], 0
    d = Y - X
    if grid is not None:
        d = grid.wrap_difference(d)
    sums = np.zeros_like(Xu)
    np.add.at(sums, inverse, d)
    return Xu, Xu + sums / counts[:, None], len(X) - len(Xu)
