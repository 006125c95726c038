"""Gaussian-process models of closed-loop maps and of one-step dynamics (GPMG, DESIGN §1.2).

Modules, from the bottom up: :mod:`~rl_roa.gp.device` (dtype, device),
:mod:`~rl_roa.gp.kernels` (the Matérn kernel), :mod:`~rl_roa.gp.linalg` (the jittered
Cholesky), :mod:`~rl_roa.gp.transforms` (features and targets), :mod:`~rl_roa.gp.pairs`
(training-pair checks), :mod:`~rl_roa.gp.mll` (ML-II), then the models:
:mod:`~rl_roa.gp.exact` (:class:`GPSurrogate`), :mod:`~rl_roa.gp.svgp`
(:class:`SVGPSurrogate`), :mod:`~rl_roa.gp.pathwise` (posterior function samples) and
:mod:`~rl_roa.gp.dynamics` (a GP of ``f(x, u)`` closed with a policy).

:func:`fit` picks the model for a set of pairs; :func:`load` reads either back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from rl_roa.gp.base import SurrogateBase
from rl_roa.gp.device import resolve_device
from rl_roa.gp.exact import GPFitWarning, GPSurrogate
from rl_roa.gp.svgp import SVGPSurrogate
from rl_roa.grid import Grid

__all__ = ["GPFitWarning", "GPSurrogate", "SVGPSurrogate", "SurrogateBase", "fit", "load"]


def fit(
    X,
    Y,
    grid: Grid,
    *,
    method: str = "auto",
    svgp_above: int | None = 5000,
    nu: float = 2.5,
    seed: int | None = 0,
    min_noise: float = 1e-6,
    periodic_targets: str = "auto",
    input_grid: Grid | None = None,
    device=None,
    verbose: bool = False,
    anchor=None,
    tie_periodic: bool = False,
    max_iter: int = 100,
    rtol: float = 1e-6,
    subsample_size: int | None = None,
    subsample_above: int = 5000,
    max_fit_pairs: int | None = 1000,
    warm_start: int | None = None,
    restarts: int = 1,
    n_inducing: int | None = None,
    svgp_options: dict | None = None,
) -> GPSurrogate | SVGPSurrogate:
    """Fit a GP surrogate to pairs ``(x_i, y_i = phi_tau(x_i))``, exact or SVGP.

    Parameters
    ----------
    X, Y : array_like, shape (N, D) and (N, M)
        Initial states (with exogenous inputs when ``input_grid`` is given) and images.
    grid : Grid
        The state box (input scaling, periodic dimensions).
    method : {"auto", "exact", "svgp"}, default "auto"
        ``"exact"``: :meth:`GPSurrogate.fit`. ``"svgp"``: an inducing-point variational GP,
        :meth:`SVGPSurrogate.fit`. ``"auto"``: SVGP when there are more than ``svgp_above``
        pairs and no ``anchor``, else exact. ``info["selected_by"]`` records the choice.
    svgp_above : int, optional
        Threshold of ``"auto"`` (default 5,000; None: never SVGP).
    nu, seed, min_noise, periodic_targets, input_grid, device, verbose
        Of either model, as :meth:`GPSurrogate.fit`.
    anchor, tie_periodic, max_iter, rtol, subsample_size, subsample_above, max_fit_pairs,
    warm_start, restarts
        Of the exact GP only, as :meth:`GPSurrogate.fit`; an ``anchor`` or ``tie_periodic``
        with ``method="svgp"`` is an error.
    n_inducing : int, optional
        Inducing points per output of the SVGP (default: see :meth:`SVGPSurrogate.fit`).
    svgp_options : dict, optional
        Further keywords of :meth:`SVGPSurrogate.fit` (``batch_size``, ``lr``,
        ``max_epochs``, ``rtol``, ``patience``, ``init_pairs``, ...).

    Returns
    -------
    GPSurrogate or SVGPSurrogate

    Raises
    ------
    ValueError
        A bad ``method``, an ``anchor`` or ``tie_periodic`` with ``method="svgp"``, and the
        errors of the model's own ``fit``.
    """
    if method not in ("auto", "exact", "svgp"):
        raise ValueError(f"method must be 'auto', 'exact' or 'svgp', got {method!r}")
    n_given = len(np.asarray(X))
    many = svgp_above is not None and n_given > svgp_above
    if method == "auto" and anchor is not None:
        selected_by = "method='auto': an anchor (image targets) needs the exact GP"
    elif method == "auto" and many:
        selected_by = f"method='auto': {n_given} pairs > svgp_above={svgp_above}"
    elif method == "auto":
        selected_by = f"method='auto': {n_given} pairs <= svgp_above={svgp_above}"
    else:
        selected_by = f"method={method!r}"
    if method == "svgp" or (method == "auto" and many and anchor is None):
        if anchor is not None:
            raise ValueError(
                "anchor (image targets) needs the exact GP, not method='svgp' "
                "(method='exact' subsamples above subsample_above)"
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
    return GPSurrogate.fit(
        X,
        Y,
        grid,
        nu=nu,
        max_iter=max_iter,
        rtol=rtol,
        seed=seed,
        subsample_size=subsample_size,
        subsample_above=subsample_above,
        min_noise=min_noise,
        max_fit_pairs=max_fit_pairs,
        warm_start=warm_start,
        restarts=restarts,
        periodic_targets=periodic_targets,
        tie_periodic=tie_periodic,
        verbose=verbose,
        input_grid=input_grid,
        device=device,
        anchor=anchor,
        selected_by=selected_by,
    )


def load(path: str | Path, device=None) -> GPSurrogate | SVGPSurrogate:
    """Load a surrogate written by :meth:`GPSurrogate.save` or :meth:`SVGPSurrogate.save`.

    ``device`` (default CPU) is where it predicts.
    """
    state = torch.load(Path(path), weights_only=True)
    if state.get("model") == "svgp":
        return SVGPSurrogate.from_state(state, path, device)
    gp = GPSurrogate.from_state(state, path)
    if device is not None:
        gp.device = resolve_device(device)
    return gp
