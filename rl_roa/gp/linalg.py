"""The jittered Cholesky factor every GP of this package takes of its kernel matrices."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["JITTER_MAX", "JITTER_START", "jittered_cholesky"]

#: First jitter tried after a failure at zero jitter (standardised units).
JITTER_START = 1e-10
#: Largest jitter before giving up: beyond it the model would no longer fit its data.
JITTER_MAX = 1e-1


def jittered_cholesky(
    K: torch.Tensor,
    noise: torch.Tensor | None = None,
    *,
    jitter: float = 0.0,
    max_jitter: float = JITTER_MAX,
    relative: bool = False,
    what: str = "kernel matrix",
) -> tuple[torch.Tensor, float, list[float]]:
    """Cholesky factor of ``K + (noise + jitter) I`` (batched), raising the jitter on failure.

    A failed factor is retried with the jitter times 10 (``JITTER_START`` after zero) until
    it exceeds ``max_jitter``.

    Parameters
    ----------
    K : Tensor, shape (B, N, N)
        Symmetric matrices; not modified.
    noise : Tensor, shape (B,), optional
        Diagonal added to each matrix besides the jitter.
    jitter : float, default 0.0
        The first jitter tried.
    max_jitter : float, default ``JITTER_MAX``
        Give up beyond this jitter.
    relative : bool, default False
        The jitter is relative to each matrix's mean diagonal.
    what : str
        What the matrix is, for the error message.

    Returns
    -------
    L : Tensor, shape (B, N, N)
        Lower factors.
    jitter : float
        The jitter of ``L``.
    raised : list of float
        The jitter after each failure (empty when the first try worked).

    Raises
    ------
    numpy.linalg.LinAlgError
        Not positive definite even with ``max_jitter``.
    """
    scale = K.diagonal(dim1=-2, dim2=-1).mean(-1) if relative else None
    raised: list[float] = []
    while True:
        added = jitter if scale is None else jitter * scale
        if noise is not None:
            added = noise + added
        Kj = K.clone()
        Kj.diagonal(dim1=-2, dim2=-1).add_(added[:, None] if torch.is_tensor(added) else added)
        L, info = torch.linalg.cholesky_ex(Kj)
        if int(info.max()) == 0:
            return L, jitter, raised
        jitter = JITTER_START if jitter == 0 else 10 * jitter
        if jitter > max_jitter:
            raise np.linalg.LinAlgError(f"{what} not positive definite even with jitter {jitter:g}")
        raised.append(jitter)
