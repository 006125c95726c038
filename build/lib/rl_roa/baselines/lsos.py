r"""L-SoS: a polynomial Lyapunov function from a sum-of-squares program (cvxpy + SCS).

In normalised differences ``z = (x - x*) / s`` (``s``: half extents of X), the closed-loop
vector field is fitted by least squares with a polynomial ``F(z)`` of degree ``field_degree``
(no constant term: the goal is an equilibrium) on a small ball ``|z| <= fit_radius``: that is
its Taylor polynomial at the goal, i.e. the unconstrained (unsaturated) dynamics, the model
the paper's L-SoS uses. Then, rescaled to the unit ball (``w = z / r``), the SDP

.. math::

    \max t \quad\text{s.t.}\quad V = m(z)^T Q m(z),\; Q \succeq \epsilon I,\;
    \operatorname{tr} Q = 1,\; -\nabla V \cdot F - t |z|^2 - s(z) (r^2 - |z|^2)
    \text{ is SOS},\; s \text{ SOS},\; t \ge t_{\min}

(``m``: the monomials of degrees 1..``degree``; an S-procedure restricts the decrease to the
ball ``|z| <= r``) is solved with SCS; ``r`` is enlarged by bisection while the program stays
feasible. Any status other than ``optimal`` — infeasible, inaccurate — raises
:class:`SolverFailure`, as does a solution that fails an a-posteriori check on the fitted
model; no certificate is returned then. The estimate is finally the verified sublevel set
of ``V`` on the *true* closed loop (:func:`rl_roa.baselines._common.verify_level`), like
L-LQR.

cvxpy is an optional dependency (``pip install rl-roa[baselines]``); it is imported lazily.
"""

from __future__ import annotations

import time
import warnings
from itertools import combinations_with_replacement

import numpy as np
import scipy.sparse as sp

from rl_roa.baselines._common import (
    ClosedLoop,
    as_closed_loop,
    box_level,
    cells_inside,
    check_grid,
    difference_box,
    on_states,
    verify_level,
)
from rl_roa.baselines.estimate import RoAEstimate, SolverFailure
from rl_roa.grid import Grid

__all__ = ["lsos", "sos_lyapunov", "fit_polynomial_field", "exponents", "monomials"]


def _import_cvxpy():
    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "L-SoS needs cvxpy and SCS: pip install 'rl-roa[baselines]' (cvxpy>=1.5, scs>=3.2)"
        ) from exc
    return cp


def exponents(m: int, min_degree: int, max_degree: int) -> np.ndarray:
    """Exponent vectors of all monomials in ``m`` variables of the given degrees.

    Returns
    -------
    ndarray of int64, shape (K, m)
        Graded order (by degree, then lexicographically by variable multiset).
    """
    rows = []
    for d in range(int(min_degree), int(max_degree) + 1):
        for combo in combinations_with_replacement(range(m), d):
            rows.append(np.bincount(np.asarray(combo, dtype=np.int64), minlength=m))
    return np.asarray(rows, dtype=np.int64).reshape(-1, m)


def monomials(z: np.ndarray, exps: np.ndarray) -> np.ndarray:
    """Monomials ``z**exps`` at points ``z`` (N, m), shape (N, K)."""
    z = np.asarray(z, dtype=np.float64)
    out = np.ones((len(z), len(exps)))
    for d in range(z.shape[1]):
        k = exps[:, d]
        if np.any(k):
            out *= z[:, d : d + 1] ** k[None, :]
    return out


def _ball(rng: np.random.Generator, n: int, m: int, r: float) -> np.ndarray:
    d = rng.standard_normal((n, m))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (r * rng.uniform(size=(n, 1)) ** (1.0 / m))


def fit_polynomial_field(
    closed_loop: ClosedLoop,
    grid: Grid,
    scale: np.ndarray,
    radius: float,
    degree: int = 3,
    n_points: int = 2000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares polynomial ``F(z) = C^T m(z)`` of the normalised closed-loop field.

    Parameters
    ----------
    closed_loop : ClosedLoop
        Needs its vector field.
    grid : Grid
    scale : ndarray, shape (M,)
        ``z = (x - x*) / scale``.
    radius : float
        Fit on the ball ``|z| <= radius``.
    degree : int
        Polynomial degree (monomials of degrees 1..degree).
    n_points : int
        Random fit points.
    seed : int

    Returns
    -------
    exps : ndarray, shape (K, M)
    coef : ndarray, shape (K, M)
        ``dz/dt ≈ m(z) @ coef``.
    rel_residual : float
        ``|residual| / |F|`` over the fit points.
    """
    m = grid.ndim
    rng = np.random.default_rng(seed)
    z = _ball(rng, int(n_points), m, float(radius))
    x = grid.wrap(closed_loop.goal + z * scale)
    f = closed_loop.field(x) / scale
    ok = np.all(np.isfinite(f), axis=1)
    if np.count_nonzero(ok) < m:
        raise SolverFailure("the vector field is not finite near the goal", "nonfinite")
    exps = exponents(m, 1, int(degree))
    # Fit in w = z / radius (unit ball) for conditioning, then rescale the coefficients.
    phi = monomials(z[ok] / radius, exps)
    coef_w, *_ = np.linalg.lstsq(phi, f[ok], rcond=None)
    res = phi @ coef_w - f[ok]
    rel = float(np.linalg.norm(res) / max(np.linalg.norm(f[ok]), 1e-300))
    coef = coef_w / float(radius) ** exps.sum(axis=1)[:, None]
    return exps, coef, rel


class _Index:
    """Positions of exponent vectors in the list of all monomials up to a degree."""

    def __init__(self, m: int, max_degree: int) -> None:
        self.exps = exponents(m, 0, max_degree)
        self.pos = {tuple(e): i for i, e in enumerate(self.exps)}

    def __len__(self) -> int:
        return len(self.exps)

    def __getitem__(self, e) -> int:
        return self.pos[tuple(int(v) for v in e)]


def _gram_map(index: _Index, basis: np.ndarray) -> sp.csr_matrix:
    """Coefficients of ``m(z)^T G m(z)`` as a matrix acting on ``vec(G)`` (row-major)."""
    n = len(basis)
    rows, cols = [], []
    for i in range(n):
        for j in range(n):
            rows.append(index[basis[i] + basis[j]])
            cols.append(i * n + j)
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(index), n * n))


def _vdot_map(index: _Index, basis: np.ndarray, f_exps: np.ndarray, coef: np.ndarray):
    """Coefficients of ``grad(m^T Q m) . F`` as a matrix acting on ``vec(Q)``."""
    n, m = len(basis), basis.shape[1]
    rows, cols, vals = [], [], []
    eye = np.eye(m, dtype=np.int64)
    for i in range(n):
        for j in range(n):
            alpha = basis[i] + basis[j]
            for k in range(m):
                if alpha[k] == 0:
                    continue
                beta = alpha - eye[k]
                for g, gamma in enumerate(f_exps):
                    c = coef[g, k]
                    if c == 0.0:
                        continue
                    rows.append(index[beta + gamma])
                    cols.append(i * n + j)
                    vals.append(alpha[k] * c)
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(index), n * n))


def _ball_multiplier_map(index: _Index, basis: np.ndarray, radius: float):
    """Coefficients of ``s(z) (r^2 - |z|^2)`` with ``s = m^T S m``, acting on ``vec(S)``."""
    n, m = len(basis), basis.shape[1]
    rows, cols, vals = [], [], []
    eye = np.eye(m, dtype=np.int64)
    for i in range(n):
        for j in range(n):
            alpha = basis[i] + basis[j]
            rows.append(index[alpha])
            cols.append(i * n + j)
            vals.append(radius**2)
            for k in range(m):
                rows.append(index[alpha + 2 * eye[k]])
                cols.append(i * n + j)
                vals.append(-1.0)
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(index), n * n))


def sos_lyapunov(
    f_exps: np.ndarray,
    coef: np.ndarray,
    radius: float,
    degree: int = 1,
    *,
    eps_v: float = 1e-4,
    min_decrease: float = 1e-5,
    solver_options: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Solve the SOS program of the module docstring for ``F(z) = m_f(z) @ coef``.

    Parameters
    ----------
    f_exps : ndarray, shape (K, M)
        Exponents of the field polynomial.
    coef : ndarray, shape (K, M)
    radius : float
        Radius of the ball of the S-procedure.
    degree : int
        ``V`` has degree ``2 * degree`` (monomials of degrees 1..degree).
    eps_v : float
        ``Q >= eps_v I`` (with ``trace Q = 1``).
    min_decrease : float
        Least accepted ``t`` in ``-dV/dt >= t |z|^2``.
    solver_options : dict, optional
        Passed to SCS (defaults ``eps_abs = eps_rel = 1e-7``, ``max_iters = 50000``).

    Returns
    -------
    basis : ndarray, shape (n, M)
        Exponents of ``m(z)``.
    Q : ndarray, shape (n, n)
    info : dict
        ``status``, ``decrease`` (the optimal ``t``), ``solve_seconds``, sizes.

    Raises
    ------
    SolverFailure
        Status not ``optimal`` (infeasible, inaccurate, ...) or an a-posteriori check failed.
    """
    cp = _import_cvxpy()
    degree = int(degree)
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    m = f_exps.shape[1]
    f_deg = int(f_exps.sum(axis=1).max())
    top = 2 * degree - 1 + f_deg
    top += top % 2
    index = _Index(m, top)
    basis = exponents(m, 1, degree)
    sig_basis = exponents(m, 1, top // 2)
    mult_basis = exponents(m, 1, top // 2 - 1) if top >= 4 else np.zeros((0, m), dtype=np.int64)
    n, ns, nm = len(basis), len(sig_basis), len(mult_basis)

    q = cp.Variable((n, n), PSD=True)
    sig = cp.Variable((ns, ns), PSD=True)
    t = cp.Variable()
    norm2 = np.zeros(len(index))
    for k in range(m):
        norm2[index[2 * np.eye(m, dtype=np.int64)[k]]] = 1.0
    lhs = -(_vdot_map(index, basis, f_exps, coef) @ cp.vec(q, order="C")) - t * norm2
    constraints = [q >> eps_v * np.eye(n), cp.trace(q) == 1, t >= min_decrease]
    if nm:
        mult = cp.Variable((nm, nm), PSD=True)
        lhs = lhs - _ball_multiplier_map(index, mult_basis, radius) @ cp.vec(mult, order="C")
    constraints.append(lhs == _gram_map(index, sig_basis) @ cp.vec(sig, order="C"))
    prob = cp.Problem(cp.Maximize(t), constraints)
    opts = {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iters": 50_000}
    opts.update(solver_options or {})
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # An inaccurate solution raises SolverFailure below; cvxpy's warning is redundant.
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            prob.solve(solver="SCS", **opts)
    except cp.error.SolverError as exc:
        raise SolverFailure(f"SCS failed: {exc}", "solver_error") from exc
    info = {
        "status": prob.status,
        "decrease": None if t.value is None else float(t.value),
        "solve_seconds": time.perf_counter() - t0,
        "gram_size": n,
        "sos_size": ns,
        "multiplier_size": nm,
        "radius": float(radius),
    }
    if prob.status != cp.OPTIMAL:
        raise SolverFailure(
            f"SOS program not solved to optimality (status {prob.status!r}): no Lyapunov "
            "certificate",
            str(prob.status),
        )
    qv = 0.5 * (q.value + q.value.T)
    if np.min(np.linalg.eigvalsh(qv)) <= 0:
        raise SolverFailure("the Gram matrix Q returned is not positive definite", "inaccurate")
    return basis, qv, info


def _model_check(basis, qv, f_exps, coef, radius, m, seed=1, n=4000) -> float:
    """Largest ``dV/dt / |z|^2`` of the fitted model on random points of the ball."""
    z = _ball(np.random.default_rng(seed), n, m, radius)
    z = z[np.linalg.norm(z, axis=1) > 1e-3 * radius]
    mz = monomials(z, basis)
    # grad of m(z)^T Q m(z) = 2 (Q m)^T dm/dz; dm_a/dz_k = a_k z^(a - e_k)
    qm = mz @ qv
    f = monomials(z, f_exps) @ coef
    vdot = np.zeros(len(z))
    for k in range(m):
        ek = basis[:, k]
        lowered = basis.copy()
        lowered[:, k] = np.maximum(lowered[:, k] - 1, 0)
        dm = monomials(z, lowered) * ek[None, :]
        vdot += 2.0 * np.sum(qm * dm, axis=1) * f[:, k]
    return float(np.max(vdot / np.sum(z**2, axis=1)))


def lsos(
    system_or_map,
    grid: Grid,
    *,
    goal=None,
    vector_field=None,
    degree: int = 1,
    field_degree: int = 3,
    radius: float | None = None,
    fit_radius: float = 0.01,
    n_bisect: int = 4,
    min_radius: float = 1 / 32,
    n_fit: int = 2000,
    samples_per_cell: int | None = None,
    margin: float = 0.0,
    decrease: str = "map",
    seed: int = 0,
    solver_options: dict | None = None,
) -> RoAEstimate:
    """L-SoS estimate of the RoA of the goal.

    Parameters
    ----------
    system_or_map : ClosedLoopMap or callable
        The true closed loop; its vector field is needed (``vector_field=`` for a plain map).
    grid : Grid
    goal : array_like, shape (M,), optional
    vector_field : callable, optional
    degree : int
        ``V`` has degree ``2 * degree`` (default 1: quadratic).
    field_degree : int
        Degree of the polynomial model of the vector field (default 3).
    radius : float, optional
        Ball radius in normalised units (1: the half-width of X). Default: the largest
        feasible one found by ``n_bisect`` bisection steps between ``min_radius`` times and
        1 times the largest ball inside X.
    fit_radius : float
        Radius (normalised) of the ball on which the field is fitted: small, so that the fit
        is the Taylor polynomial of the field at the goal — the unconstrained (unsaturated)
        dynamics, as in the paper — and not a compromise with saturation far away.
    n_bisect : int
    min_radius : float
        Smallest radius tried, as a fraction of the largest; if the SDP fails there,
        :class:`SolverFailure` is raised.
    n_fit : int
        Vector-field evaluations per polynomial fit.
    samples_per_cell : int, optional
        Decrease-check samples per cell (default ``2**M``).
    decrease : {"map", "field"}
        Check the decrease along the true time-τ map (default; costs propagations) or along
        the vector field (costs field evaluations).
    margin : float
        Required relative decrease along the true map.
    seed : int
    solver_options : dict, optional
        SCS options.

    Returns
    -------
    RoAEstimate
        ``description`` holds the Gram matrix ``Q``, the monomial exponents, the field fit and
        residual, the radius and the SDP log.

    Raises
    ------
    SolverFailure
        No feasible, accurately solved SOS program at the smallest radius.
    """
    t0 = time.perf_counter()
    grid = check_grid(grid)
    cl = as_closed_loop(system_or_map, grid, goal=goal, vector_field=vector_field)
    if cl.vector_field is None:
        raise ValueError(
            "L-SoS needs the closed-loop vector field (a closed-form model): pass "
            "vector_field=... or a ClosedLoopMap of a system with derivatives()"
        )
    p0, e0 = cl.propagations, cl.evaluations
    m = grid.ndim
    lo, hi = difference_box(grid, cl.goal)
    scale = (hi - lo) / 2
    r_max = float(np.min(np.minimum(-lo, hi) / scale))
    log: list[dict] = []

    if not 0 < fit_radius <= r_max:
        raise ValueError(f"fit_radius must lie in (0, {r_max:.4g}], got {fit_radius}")
    f_exps, coef_z, rel = fit_polynomial_field(
        cl, grid, scale, fit_radius, field_degree, n_fit, seed
    )
    f_deg = f_exps.sum(axis=1)[:, None]

    def attempt(r: float):
        # The SDP in w = z / r, on the unit ball: dw/dt = F(r w) / r.
        coef = coef_z * r ** (f_deg - 1.0)
        try:
            basis, qv, info = sos_lyapunov(f_exps, coef, 1.0, degree, solver_options=solver_options)
        except SolverFailure as exc:
            log.append({"radius": r, "status": exc.status})
            raise SolverFailure(
                f"SOS program not solved to optimality (status {exc.status!r}) on the ball of "
                f"normalised radius {r:.4g}: no Lyapunov certificate",
                exc.status,
            ) from exc
        worst = _model_check(basis, qv, f_exps, coef, 1.0, m)
        info |= {"radius": r, "model_check": worst}
        log.append({k: info[k] for k in ("radius", "status", "decrease")})
        if worst >= 0:
            raise SolverFailure(
                f"the SOS solution fails the a-posteriori decrease check on the model "
                f"(max dV/dt / |z|^2 = {worst:.3g} >= 0)",
                "inaccurate",
            )
        return basis, qv, f_exps, coef, info

    if radius is not None:
        if not 0 < radius <= r_max:
            raise ValueError(f"radius must lie in (0, {r_max:.4g}], got {radius}")
        best = attempt(float(radius))
    else:
        r_lo = r_max * float(min_radius)
        best = attempt(r_lo)
        r_hi = r_max
        try:
            best = attempt(r_hi)
            r_lo = r_hi
        except SolverFailure:
            for _ in range(int(n_bisect)):
                mid = 0.5 * (r_lo + r_hi)
                try:
                    best = attempt(mid)
                    r_lo = mid
                except SolverFailure:
                    r_hi = mid
    basis, qv, _, _, info = best
    w_scale = scale * info["radius"]

    def V(e: np.ndarray) -> np.ndarray:
        mz = monomials(e / w_scale, basis)
        return np.sum((mz @ qv) * mz, axis=1)

    points = grid.sub_cell_points(2**m if samples_per_cell is None else int(samples_per_cell))
    spc = len(points) // grid.n_cells
    c_box = box_level(V, grid, cl.goal)
    level, vinfo = verify_level(V, cl, grid, points, c_box, margin=margin, decrease=decrease)
    inside, samples_in = cells_inside(V, grid, cl.goal, level, points, spc)
    goal_vec = cl.goal.copy()
    V_states = on_states(V, grid, goal_vec)

    return RoAEstimate(
        grid=grid,
        inside=inside,
        level=level,
        samples_inside=samples_in,
        samples_per_cell=spc,
        method="lsos",
        V=V_states,
        description={
            "degree": 2 * int(degree),
            "field_degree": int(field_degree),
            "Q": qv.tolist(),
            "monomials": basis.tolist(),
            "scale": w_scale.tolist(),
            "goal": goal_vec.tolist(),
            "radius": info["radius"],
            "sdp_decrease": info["decrease"],
            "fit_radius": float(fit_radius),
            "fit_residual": rel,
            "field_coefficients": coef_z.tolist(),
            "sdp_log": log,
            "level_box": c_box,
            "limited_by": vinfo["limited_by"],
            "violation": vinfo["violation"],
            "samples_per_cell": spc,
            "decrease": decrease,
        },
        propagations=cl.propagations - p0,
        seconds=time.perf_counter() - t0,
        evaluations=cl.evaluations - e0,
        checked=vinfo["checked"],
    )
