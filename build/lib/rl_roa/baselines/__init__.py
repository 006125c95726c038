"""Lyapunov-function baselines of the GPMG paper: L-LQR, L-SoS and L-NN (Tables II, III).

Each method takes the true closed loop (an ``rl_roa.envs.ClosedLoopMap``, or any time-τ map
with ``goal=`` and optionally ``vector_field=``) and a :class:`rl_roa.Grid`, and returns an
:class:`RoAEstimate` on that grid: a verified sublevel set ``{V <= c}`` of a Lyapunov
function, with the propagations and seconds it cost. Use :func:`estimate_roa` to treat them
alike::

    from rl_roa.baselines import estimate_roa
    est = estimate_roa("llqr", phi, grid)      # "llqr" | "lsos" | "lnn"
    est.compare(truth.true_fraction)           # {"roa_ratio": ..., "false_positive": ...}
    est.compare_samples(truth.inside)          # the same at the ground truth's samples
    est.plot("llqr.png", true_fraction=truth.true_fraction)

* :func:`llqr` — ``V = e^T P e`` from the Lyapunov equation of the linearisation.
* :func:`lsos` — ``V = m(e)^T Q m(e)`` from a sum-of-squares program (cvxpy + SCS, the
  ``rl-roa[baselines]`` extra) on a polynomial fit of the closed-loop vector field.
* :func:`lnn` — a Lyapunov neural network (Richards et al. 2018) in torch.

The verified level is checked on the *true* time-τ map at a dense sample of X (the sub-cell
centres of the grid), so the estimate is an inner approximation of the true RoA up to that
sampling; it is not a formal certificate between the samples.
"""

from __future__ import annotations

from rl_roa.baselines._common import ClosedLoop, as_closed_loop
from rl_roa.baselines.estimate import RoAEstimate, SolverFailure
from rl_roa.baselines.llqr import llqr
from rl_roa.baselines.lnn import lnn
from rl_roa.baselines.lsos import lsos

__all__ = [
    "METHODS",
    "ClosedLoop",
    "RoAEstimate",
    "SolverFailure",
    "as_closed_loop",
    "estimate_roa",
    "llqr",
    "lnn",
    "lsos",
]

#: Method names accepted by :func:`estimate_roa`.
METHODS = ("llqr", "lsos", "lnn")


def estimate_roa(method: str, system_or_map, grid, **kwargs) -> RoAEstimate:
    """Estimate the RoA of the goal with one of the Lyapunov baselines.

    Parameters
    ----------
    method : {"llqr", "lsos", "lnn"}
    system_or_map : ClosedLoopMap or callable
        The true closed loop; a plain time-τ map needs ``goal=...`` (and, for L-SoS,
        ``vector_field=...``).
    grid : rl_roa.Grid
    **kwargs
        Passed to :func:`llqr`, :func:`lsos` or :func:`lnn`.

    Returns
    -------
    RoAEstimate

    Raises
    ------
    SolverFailure
        When no Lyapunov function could be certified (unstable linearisation, SDP
        infeasible or solved inaccurately).

    Examples
    --------
    A contraction ``x -> x / 2`` on ``[-1, 1]^2``: ``P = 4/3 I`` solves the discrete Lyapunov
    equation, and the largest sublevel set in the box is ``{V <= 4/3}``, the unit disc.

    >>> from rl_roa import Grid
    >>> grid = Grid([-1, -1], [1, 1], (16, 16))
    >>> est = estimate_roa("llqr", lambda x: 0.5 * x, grid, goal=[0, 0])
    >>> round(est.level, 6), est.description["limited_by"], est.description["jacobian"]
    (1.333333, 'box', 'map')
    >>> est.propagations == est.checked + 4  # decrease checks + the Jacobian's 2 M states
    True
    """
    if not isinstance(method, str):
        raise TypeError(f"method must be a string, got {method!r}")
    fn = {"llqr": llqr, "lsos": lsos, "lnn": lnn}.get(method.lower())
    if fn is None:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return fn(system_or_map, grid, **kwargs)
