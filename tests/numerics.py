"""The test suite's thread setting and rounding bounds for comparing two float computations.

Two BLAS code paths (another blocking, another CPU's kernels, another thread count) sum the
same products in another order, so their results agree only to a rounding bound, never bit
for bit. The bounds here are the standard ones for a dot product (Higham, *Accuracy and
Stability of Numerical Algorithms*, 2nd ed., §3.1): summing ``N`` terms in any order changes
the sum by at most ``γ_N Σ|w_i k_i|`` with ``γ_N ≈ N·eps``. The size of the weights carries
the conditioning: a GP's ``α = K⁻¹ y`` grows with the condition number of ``K``.

``RL_ROA_THREADS`` (default 1) is the torch thread count every test module runs under; CI
runs the suite once with 1 and once with 2, so a comparison tied to one setting's rounding
fails there rather than on a user's CPU.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = [
    "EPS",
    "THREADS",
    "assert_close",
    "cholesky_atol",
    "cholesky_logdet_atol",
    "dot_atol",
    "gp_mean_atol",
]

EPS = float(np.finfo(np.float64).eps)

#: Torch threads for the tests (``RL_ROA_THREADS``); OpenMP/BLAS env vars follow it.
THREADS = max(1, int(os.environ.get("RL_ROA_THREADS", "1")))


def dot_atol(weights, bound: float = 1.0, scale=1.0, safety: float = 4.0) -> np.ndarray:
    """Rounding bound of ``weights @ k`` summed in two orders, per row of ``weights``.

    Parameters
    ----------
    weights : array_like, shape (M, N)
        One row of dot-product weights per output.
    bound : float, default 1.0
        A bound on ``|k_i|`` (a correlation is at most 1).
    scale : float or array_like, shape (M,), default 1.0
        Factor applied to the sum afterwards (a target standard deviation).
    safety : float, default 4.0
        Slack for the roundings around the sum (the kernel values, the final scaling): both
        paths compute the same ``k`` to a few ulps.

    Returns
    -------
    ndarray, shape (M,)
        ``safety · N · eps · ‖w‖₁ · bound · scale`` — twice the one-sided bound, since both
        results carry an error.
    """
    w = np.abs(np.asarray(weights, dtype=np.float64))
    n = w.shape[-1]
    return 2 * safety * n * EPS * w.sum(axis=-1) * bound * np.asarray(scale, dtype=np.float64)


def gp_mean_atol(gp, points=None) -> np.ndarray:
    """Rounding bound of the posterior mean of :class:`rl_roa.GPSurrogate` or its SVGP, per output.

    Both predict ``x + y_std · Σ_i w_i k(x, z_i) + y_mean``: the weights are ``s² α`` (exact
    GP, correlations ``≤ 1``) or the SVGP's ``w`` (kernel values ``≤ s²``). ``points`` adds
    the ulps of the final ``x + …`` (their largest magnitude).
    """
    if hasattr(gp, "_cache"):  # SVGP: the cached weights multiply covariances bounded by s2
        c = gp._cache(gp.device)
        weights, bound = c["w"].cpu().numpy(), c["s2"].cpu().numpy()[:, None]
        weights = weights * bound
    else:
        weights = (gp._alpha * gp._outputscale[:, None]).numpy()
    atol = dot_atol(weights, scale=gp._y_std)
    if points is not None:
        atol = atol + 4 * EPS * np.max(np.abs(points))
    return atol


def cholesky_atol(L, left, right) -> np.ndarray:
    """Rounding bound of ``leftᵀ K⁻¹ right``-type terms computed from two Cholesky factors.

    A Cholesky factor ``L̂`` of ``K`` is exact for ``K + ΔK`` with
    ``|ΔK| ≤ γ_{N+1} |L̂||L̂ᵀ|`` (Higham, Thm. 10.3); a solve ``K⁻¹ b`` moves by ``K⁻¹ ΔK K⁻¹ b``
    to first order, so two factorisations of the same ``K`` disagree on ``aᵀ K⁻¹ b`` by at
    most ``2 γ_{N+1} |K⁻¹a|ᵀ |L||Lᵀ| |K⁻¹b|``. The bound grows with ``K``'s conditioning
    through ``K⁻¹a`` and ``K⁻¹b``.

    Parameters
    ----------
    L : Tensor or ndarray, shape (..., N, N)
        Lower Cholesky factor of ``K``.
    left, right : Tensor or ndarray, shape (..., N, P)
        ``K⁻¹a`` and ``K⁻¹b`` (one column per term).

    Returns
    -------
    ndarray, shape (..., P)
    """
    L, left, right = (np.abs(np.asarray(t, dtype=np.float64)) for t in (L, left, right))
    n = L.shape[-1]
    llt = L @ np.swapaxes(L, -1, -2)
    return 2 * (n + 1) * EPS * np.einsum("...ip,...ij,...jp->...p", left, llt, right)


def cholesky_logdet_atol(L) -> np.ndarray:
    """Rounding bound of ``log det K`` from two Cholesky factors: ``2 γ Σ |K⁻¹| ∘ |L||Lᵀ|``.

    First order in the backward error of :func:`cholesky_atol`: ``δ log det K = tr(K⁻¹ ΔK)``.
    """
    L = np.asarray(L, dtype=np.float64)
    n = L.shape[-1]
    eye = np.broadcast_to(np.eye(n), L.shape)
    li = np.linalg.solve(L, eye)
    kinv = np.swapaxes(li, -1, -2) @ li
    absl = np.abs(L)
    return 2 * (n + 1) * EPS * (np.abs(kinv) * (absl @ np.swapaxes(absl, -1, -2))).sum((-1, -2))


def assert_close(actual, desired, atol) -> None:
    """``|actual − desired| ≤ atol`` elementwise, ``atol`` broadcast (e.g. one per output).

    ``np.testing.assert_allclose`` takes only a scalar ``atol``; a bound per output keeps a
    well-conditioned output from hiding behind an ill-conditioned one's tolerance.
    """
    actual, desired = np.asarray(actual, dtype=np.float64), np.asarray(desired, dtype=np.float64)
    assert actual.shape == desired.shape, (actual.shape, desired.shape)
    err = np.abs(actual - desired)
    bound = np.broadcast_to(np.asarray(atol, dtype=np.float64), err.shape)
    bad = ~(err <= bound)
    if bad.any():
        i = np.unravel_index(
            np.argmax(np.where(bad, err / np.maximum(bound, 1e-300), 0)), err.shape
        )
        raise AssertionError(
            f"{int(bad.sum())} of {err.size} elements beyond the rounding bound; worst at {i}: "
            f"|{actual[i]!r} - {desired[i]!r}| = {err[i]:.3g} > {bound[i]:.3g}"
        )
