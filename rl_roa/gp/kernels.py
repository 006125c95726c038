"""The Matérn kernel (``nu`` 1.5 or 2.5) every GP of this package uses."""

from __future__ import annotations

import math

import torch

__all__ = ["matern", "matern_and_slope"]


def matern(a: torch.Tensor, b: torch.Tensor, nu: float, exact: bool = True) -> torch.Tensor:
    """Matérn correlation between lengthscale-scaled point sets ``(M, N, D)`` and ``(M, P, D)``.

    With ``exact``, distances are summed from per-feature differences (no
    ``|a|^2 + |b|^2 - 2ab`` cancellation; for training matrices); otherwise ``torch.cdist``
    is used and the kernel formed in place in few elementwise passes, which are what a
    prediction spends. cdist's error near zero distance does not matter for the Matérn
    kernels with nu > 1, whose derivative vanishes at 0.
    """
    if exact:
        r2 = torch.zeros((a.shape[0], a.shape[1], b.shape[1]), dtype=a.dtype, device=a.device)
        for f in range(a.shape[-1]):
            diff = a[:, :, None, f] - b[:, None, :, f]
            r2.addcmul_(diff, diff)
        r = r2.sqrt_()
    else:
        r = torch.cdist(a, b)
    s = r.mul_(math.sqrt(2.0 * nu))  # c r
    e = torch.neg(s).exp_()
    if nu == 2.5:
        if exact:  # the rounding gpytorch's likelihood is checked against
            poly = s * s
            s = poly.div_(3.0).add_(s)
        else:
            s.addcmul_(s, s, value=1.0 / 3.0)  # c r + (c r)^2 / 3, element by element
    return s.add_(1.0).mul_(e)  # nu = 1.5: (1 + c r) e^{-c r}


def matern_and_slope(r: torch.Tensor, nu: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Matérn correlation and ``-2 d corr / d(r^2)`` at scaled distances ``r`` (consumed).

    The pair the closed-form ML-II gradient needs. The correlation equals :func:`matern`'s
    up to rounding (the polynomial is summed in another order, shared with the slope).
    """
    r.mul_(math.sqrt(2.0 * nu))  # r <- c r
    e = torch.exp(-r)
    if nu == 2.5:
        g = r + 1.0
        corr = r * r
        corr.div_(3.0).add_(g).mul_(e)  # (1 + cr + (cr)^2/3) e
        g.mul_(e).mul_(5.0 / 3.0)
    else:
        corr = r.add_(1.0).mul_(e)
        g = e.mul_(3.0)
    return corr, g
