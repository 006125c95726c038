"""L-LQR: the quadratic Lyapunov function of the linearised closed loop (paper, §V).

``V(x) = e^T P e`` with ``e = x - x*`` (wrapped on periodic dimensions) and ``P`` solving the
Lyapunov equation of the linearisation at the goal: ``A^T P + P A = -Q`` for the continuous
closed loop ``A = d f(x, pi(x)) / dx`` when the vector field is known, else the discrete
equation ``A_tau^T P A_tau - P = -Q`` of the Jacobian of the time-τ map. Both Jacobians are
taken by central differences. The estimate is the largest sublevel set ``{V <= c}`` that fits
in X (closed form for a box, :func:`quadratic_box_level`) and on which ``V`` decreases along
the true time-τ map at every sample of a dense sample of X (:func:`verify_level`).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg

from rl_roa.baselines._common import (
    ClosedLoop,
    as_closed_loop,
    cells_inside,
    check_grid,
    difference_box,
    on_states,
    verify_level,
)
from rl_roa.baselines.estimate import RoAEstimate, SolverFailure
from rl_roa.grid import Grid

__all__ = ["llqr", "lyapunov_matrix", "quadratic_box_level", "closed_loop_jacobian"]


def closed_loop_jacobian(
    closed_loop: ClosedLoop, grid: Grid, eps: float = 1e-6, kind: str = "auto"
) -> tuple[np.ndarray, str]:
    """Jacobian of the closed loop at the goal by central differences.

    Parameters
    ----------
    closed_loop : ClosedLoop
    grid : Grid
    eps : float
        Step of the differences.
    kind : {"auto", "field", "map"}
        ``"field"``: of the vector field (continuous time, ``2 M`` field evaluations);
        ``"map"``: of the time-τ map (discrete time, ``2 M`` states mapped); ``"auto"``:
        the field if known, else the map.

    Returns
    -------
    A : ndarray, shape (M, M)
    kind : str
        ``"field"`` or ``"map"``.
    """
    if kind not in ("auto", "field", "map"):
        raise ValueError(f"kind must be 'auto', 'field' or 'map', got {kind!r}")
    if not eps > 0:
        raise ValueError(f"eps must be positive, got {eps}")
    if kind == "auto":
        kind = "field" if closed_loop.vector_field is not None else "map"
    m = grid.ndim
    g = closed_loop.goal
    dx = np.eye(m) * eps
    xs = np.concatenate([g + dx, g - dx])
    if kind == "field":
        f = closed_loop.field(xs)
        diff = f[:m] - f[m:]
    else:
        y = closed_loop.map(grid.wrap(xs))
        diff = grid.wrap_difference(y[:m] - g) - grid.wrap_difference(y[m:] - g)
    a = (diff / (2 * eps)).T
    if not np.all(np.isfinite(a)):
        raise SolverFailure(f"non-finite Jacobian at the goal: {a.tolist()}", "nonfinite")
    return a, kind


def lyapunov_matrix(a: np.ndarray, q: np.ndarray, kind: str = "field") -> np.ndarray:
    """``P`` of the Lyapunov equation; :class:`SolverFailure` if ``a`` is not stable.

    Parameters
    ----------
    a : ndarray, shape (M, M)
        Closed-loop Jacobian.
    q : ndarray, shape (M, M)
        Symmetric positive definite.
    kind : {"field", "map"}
        Continuous (``A^T P + P A = -Q``; needs Re λ < 0) or discrete
        (``A^T P A - P = -Q``; needs |λ| < 1) time.
    """
    eig = np.linalg.eigvals(a)
    if kind == "field":
        if np.max(eig.real) >= 0:
            raise SolverFailure(
                f"the linearised closed loop is not Hurwitz (eigenvalues {np.round(eig, 6)}); "
                "no quadratic Lyapunov function exists",
                "unstable_linearisation",
            )
        p = scipy.linalg.solve_continuous_lyapunov(a.T, -q)
    elif kind == "map":
        if np.max(np.abs(eig)) >= 1:
            raise SolverFailure(
                f"the linearised time-tau map is not Schur stable (eigenvalues "
                f"{np.round(eig, 6)}); no quadratic Lyapunov function exists",
                "unstable_linearisation",
            )
        p = scipy.linalg.solve_discrete_lyapunov(a.T, q)
    else:
        raise ValueError(f"kind must be 'field' or 'map', got {kind!r}")
    p = 0.5 * (p + p.T)
    if np.min(np.linalg.eigvalsh(p)) <= 0:
        raise SolverFailure(f"Lyapunov solution is not positive definite: {p.tolist()}")
    return p


def quadratic_box_level(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Largest ``c`` with the ellipsoid ``{e^T P e <= c}`` inside the box ``[lo, hi]``.

    The ellipsoid's extent along axis ``i`` is ``sqrt(c (P^-1)_ii)``, so
    ``c* = min_i min(lo_i^2, hi_i^2) / (P^-1)_ii`` (``lo < 0 < hi``).
    """
    pinv_diag = np.diag(np.linalg.inv(p))
    reach = np.minimum(-np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
    if np.any(reach <= 0):
        raise ValueError(f"the goal must lie inside the box, got bounds {lo} and {hi}")
    return float(np.min(reach**2 / pinv_diag))


def llqr(
    system_or_map,
    grid: Grid,
    *,
    goal=None,
    vector_field=None,
    q=None,
    jacobian: str = "auto",
    samples_per_cell: int | None = None,
    margin: float = 0.0,
    decrease: str = "map",
    eps: float = 1e-6,
) -> RoAEstimate:
    """L-LQR estimate of the RoA of the goal.

    Parameters
    ----------
    system_or_map : ClosedLoopMap or callable
        The true closed loop (see :func:`rl_roa.baselines._common.as_closed_loop`).
    grid : Grid
        Grid of X; the estimate is a mask on its cells.
    goal : array_like, shape (M,), optional
        Equilibrium (default: the system's goal centre).
    vector_field : callable, optional
        Closed-loop ``dx/dt`` (default: from the system when it has ``derivatives``).
    q : array_like, shape (M, M), optional
        Weight of the Lyapunov equation (default identity).
    jacobian : {"auto", "field", "map"}
        Linearise the vector field (continuous Lyapunov equation) or the time-τ map
        (discrete); ``"auto"`` prefers the field.
    samples_per_cell : int, optional
        ``s**M`` decrease-check samples per cell (default ``2**M``).
    decrease : {"map", "field"}
        Check the decrease along the true time-τ map (default; costs propagations) or along
        the vector field (costs field evaluations).
    margin : float
        Required relative decrease along the map (default 0: strict decrease).
    eps : float
        Finite-difference step of the Jacobian.

    Returns
    -------
    RoAEstimate
        ``description`` holds ``P``, ``A``, the Jacobian kind, ``level_box`` and
        ``limited_by``.
    """
    t0 = time.perf_counter()
    grid = check_grid(grid)
    cl = as_closed_loop(system_or_map, grid, goal=goal, vector_field=vector_field)
    p0, e0 = cl.propagations, cl.evaluations
    m = grid.ndim
    q = np.eye(m) if q is None else np.asarray(q, dtype=np.float64)
    if q.shape != (m, m) or not np.allclose(q, q.T) or np.min(np.linalg.eigvalsh(q)) <= 0:
        raise ValueError(f"q must be a symmetric positive definite {m}x{m} matrix, got {q}")
    spc = 2**m if samples_per_cell is None else int(samples_per_cell)
    a, kind = closed_loop_jacobian(cl, grid, eps=eps, kind=jacobian)
    p = lyapunov_matrix(a, q, kind)

    def V(e: np.ndarray) -> np.ndarray:
        return np.einsum("ni,ij,nj->n", e, p, e)

    lo, hi = difference_box(grid, cl.goal)
    c_box = quadratic_box_level(p, lo, hi)
    points = grid.sub_cell_points(spc)
    level, info = verify_level(V, cl, grid, points, c_box, margin=margin, decrease=decrease)
    inside, samples_in = cells_inside(V, grid, cl.goal, level, points, spc)
    goal_vec = cl.goal.copy()
    V_states = on_states(V, grid, goal_vec)

    return RoAEstimate(
        grid=grid,
        inside=inside,
        level=level,
        samples_inside=samples_in,
        samples_per_cell=spc,
        method="llqr",
        V=V_states,
        description={
            "P": p.tolist(),
            "A": a.tolist(),
            "jacobian": kind,
            "goal": goal_vec.tolist(),
            "level_box": c_box,
            "limited_by": info["limited_by"],
            "violation": info["violation"],
            "samples_per_cell": spc,
            "margin": margin,
            "decrease": decrease,
        },
        propagations=cl.propagations - p0,
        seconds=time.perf_counter() - t0,
        evaluations=cl.evaluations - e0,
        checked=info["checked"],
    )
