"""Shared machinery of the Lyapunov baselines.

* :class:`ClosedLoop` — the closed loop as the baselines see it: the time-τ map (counting
  propagations), the goal equilibrium and, when known, the continuous vector field.
* :func:`verify_level` — the largest level ``c`` such that ``V`` decreases along the true
  time-τ map at every sample of ``{V <= c}`` (exact on the sample: the level just below the
  sample of smallest ``V`` that violates the decrease).
* :func:`box_level` — the largest level whose sublevel set stays inside X, from samples of
  the faces of X.
* :func:`cells_inside` — the grid cells whose corners and samples all lie in ``{V <= c}``.

Coordinates: a Lyapunov function is written in the *difference* ``e = x - x*`` (wrapped on
periodic dimensions, so ``e`` lives in ``[-period/2, period/2)`` there). Its sublevel set
must stay inside the box ``E = [lower - x*, upper - x*]`` (``[-period/2, period/2]`` along
periodic dimensions): that is what "fits in X" means for a function of a wrapped angle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rl_roa.grid import Grid

__all__ = [
    "on_states",
    "ClosedLoop",
    "as_closed_loop",
    "difference_box",
    "verify_level",
    "box_level",
    "cells_inside",
    "check_grid",
]


@dataclass
class ClosedLoop:
    """A closed loop for the baselines.

    Attributes
    ----------
    step : callable
        Time-τ map ``(N, M) -> (N, M)`` of the true closed loop.
    goal : ndarray, shape (M,)
        The equilibrium whose RoA is estimated.
    vector_field : callable or None
        ``(N, M) -> (N, M)``: ``dx/dt`` of the closed loop, if known.
    tau : float or None
        Duration of one call of ``step``, seconds.
    steps_per_call : int
        Propagations per state and call when ``step`` does not count them itself.
    propagations : int
        Integrator steps spent through :meth:`map` so far.
    evaluations : int
        Vector-field evaluations spent through :meth:`field` so far.
    """

    step: Callable[[np.ndarray], np.ndarray]
    goal: np.ndarray
    vector_field: Callable[[np.ndarray], np.ndarray] | None = None
    tau: float | None = None
    steps_per_call: int = 1
    propagations: int = 0
    evaluations: int = 0

    def map(self, states: np.ndarray) -> np.ndarray:
        """Images under the time-τ map, counting propagations."""
        before = getattr(self.step, "propagations", None)
        y = np.asarray(self.step(states), dtype=np.float64)
        after = getattr(self.step, "propagations", None)
        if isinstance(before, int | np.integer) and isinstance(after, int | np.integer):
            self.propagations += int(after - before)
        else:
            self.propagations += len(states) * self.steps_per_call
        if y.shape != np.shape(states):
            raise ValueError(f"the map returned shape {y.shape} for states {np.shape(states)}")
        return y

    def field(self, states: np.ndarray) -> np.ndarray:
        """Vector field at states, counting evaluations."""
        if self.vector_field is None:
            raise ValueError(
                "this method needs the closed-loop vector field: pass vector_field=... or a "
                "ClosedLoopMap of a system with derivatives()"
            )
        self.evaluations += len(states)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            return np.asarray(self.vector_field(states), dtype=np.float64)


def as_closed_loop(
    system_or_map,
    grid: Grid,
    *,
    goal=None,
    vector_field: Callable | None = None,
    steps_per_call: int | None = None,
) -> ClosedLoop:
    """A :class:`ClosedLoop` from a closed-loop map.

    Parameters
    ----------
    system_or_map : ClosedLoop or callable
        A :class:`ClosedLoop`, an ``rl_roa.envs.ClosedLoopMap`` (goal, vector field and
        propagation counter are then taken from it), or any time-τ map ``(N, M) -> (N, M)``.
    grid : Grid
        Grid of X (used to check dimensions).
    goal : array_like, shape (M,), optional
        The equilibrium (default: ``system.goal.center`` of a ``ClosedLoopMap``).
    vector_field : callable, optional
        ``dx/dt`` of the closed loop (default: ``system.derivatives(x, u(x))`` of a
        ``ClosedLoopMap``).
    steps_per_call : int, optional
        Propagations per state and call, for maps without a ``propagations`` counter
        (default: their ``steps_per_call`` attribute, else 1).
    """
    if isinstance(system_or_map, ClosedLoop):
        return system_or_map
    if not callable(system_or_map):
        raise TypeError(
            f"need a closed-loop map (callable (N, M) -> (N, M)), got {system_or_map!r}"
        )
    system = getattr(system_or_map, "system", None)
    controller = getattr(system_or_map, "controller", None)
    if goal is None:
        centre = getattr(getattr(system, "goal", None), "center", None)
        if centre is None:
            raise ValueError(
                f"cannot tell the goal equilibrium of {system_or_map!r}: pass goal=..."
            )
        goal = centre
    goal = np.asarray(goal, dtype=np.float64).reshape(-1)
    if goal.shape != (grid.ndim,) or not np.all(np.isfinite(goal)):
        raise ValueError(f"goal must be {grid.ndim} finite numbers, got {goal}")
    if not grid.contains(goal[None])[0]:
        raise ValueError(f"goal {goal.tolist()} lies outside X = {grid}")
    goal = grid.wrap(goal[None])[0]
    if (
        vector_field is None
        and controller is not None
        and hasattr(system, "derivatives")
        and hasattr(system, "physical_action")
    ):

        def vector_field(x, _s=system, _c=controller):
            return _s.derivatives(x, _s.physical_action(_c(x)))

    if steps_per_call is None:
        steps_per_call = int(getattr(system_or_map, "steps_per_call", 1))
    if steps_per_call < 1:
        raise ValueError(f"steps_per_call must be >= 1, got {steps_per_call}")
    tau = getattr(system_or_map, "tau", None)
    return ClosedLoop(
        system_or_map,
        goal,
        vector_field,
        None if tau is None else float(tau),
        int(steps_per_call),
    )


def check_grid(grid) -> Grid:
    """``grid`` if it is a :class:`Grid`, else TypeError."""
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be an rl_roa.Grid, got {type(grid).__name__}")
    return grid


def difference_box(grid: Grid, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(lo, hi)`` of the box E of differences ``e = x - x*`` (see module docstring)."""
    lo = grid.lower - goal
    hi = grid.upper - goal
    half = grid.period / 2
    lo = np.where(grid.periodic, -half, lo)
    hi = np.where(grid.periodic, half, hi)
    return lo, hi


def _values(V: Callable, e: np.ndarray, chunk: int = 2**16) -> np.ndarray:
    """``V`` on differences in chunks; non-finite values become +inf."""
    out = np.empty(len(e))
    for s in range(0, len(e), chunk):
        out[s : s + chunk] = V(e[s : s + chunk])
    out[~np.isfinite(out)] = np.inf
    return out


def verify_level(
    V: Callable[[np.ndarray], np.ndarray],
    closed_loop: ClosedLoop,
    grid: Grid,
    points: np.ndarray,
    level_max: float,
    *,
    images: np.ndarray | None = None,
    decrease: str = "map",
    first_chunk: int = 1024,
    max_chunk: int = 2**16,
    margin: float = 0.0,
) -> tuple[float, dict]:
    """Largest verified level: ``V(phi(x)) < V(x)`` at every sample ``x`` with ``V(x) <= c``.

    The samples in ``{V <= level_max}`` are checked in order of increasing ``V``, in chunks
    of growing size, until the first violation (an image with ``V`` not below
    ``(1 - margin) V(x)``, leaving X, or non-finite). The result is the largest checked
    level below it, which is exactly what a bisection on ``c`` would converge to on this
    sample, without mapping any sample above the first violation's chunk.

    Parameters
    ----------
    V : callable
        On differences ``e`` (N, M) -> (N,).
    closed_loop : ClosedLoop
    grid : Grid
    points : ndarray, shape (N, M)
        The dense sample of X.
    level_max : float
        Upper limit of the level (the largest level inside X).
    images : ndarray, shape (N, M), optional
        Precomputed images of ``points`` (no propagations are then spent).
    decrease : {"map", "field"}
        Check ``V(phi_tau(x)) < (1 - margin) V(x)`` along the time-τ map (default), or
        ``dV/dt < -margin V`` along the vector field (central difference in time of ``V``
        along ``f``; costs field evaluations, no propagations).
    first_chunk, max_chunk : int
        Chunk sizes of the scan (doubling from the first to the largest).
    margin : float
        Required relative decrease, ``0 <= margin < 1``.

    Returns
    -------
    level : float
    info : dict
        ``checked`` samples, ``limited_by`` ("box" or "decrease"), ``violation`` (the state
        that limits the level, or None).
    """
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"margin must lie in [0, 1), got {margin}")
    if decrease not in ("map", "field"):
        raise ValueError(f"decrease must be 'map' or 'field', got {decrease!r}")
    goal = closed_loop.goal
    v = _values(V, grid.wrap_difference(points - goal))
    tiny = 1e-12 * max(level_max, 1e-300)
    cand = np.flatnonzero(v <= level_max)
    order = cand[np.argsort(v[cand], kind="stable")]
    level = 0.0
    start, size = 0, int(first_chunk)
    while start < len(order):
        idx = order[start : start + size]
        if decrease == "field":
            ok = _rate(V, closed_loop, grid, points[idx]) < -margin * v[idx]
        else:
            y = images[idx] if images is not None else closed_loop.map(points[idx])
            vy = _values(V, grid.wrap_difference(y - goal))
            ok = grid.contains(y) & (vy < (1.0 - margin) * v[idx])
        ok |= v[idx] <= tiny
        if not np.all(ok):
            first = int(np.argmin(ok))
            if first > 0:
                level = float(v[idx[first - 1]])
            return level, {
                "checked": start + len(idx),
                "limited_by": "decrease",
                "violation": points[idx[first]].tolist(),
            }
        level = float(v[idx[-1]])
        start += len(idx)
        size = min(2 * size, int(max_chunk))
    return float(level_max), {"checked": len(order), "limited_by": "box", "violation": None}


def _rate(V, closed_loop: ClosedLoop, grid: Grid, x: np.ndarray, h: float = 1e-6):
    """``dV/dt`` along the closed-loop vector field by a central difference in time."""
    f = closed_loop.field(x)
    e = grid.wrap_difference(x - closed_loop.goal)
    rate = (_values(V, e + h * f) - _values(V, e - h * f)) / (2 * h)
    rate[~np.isfinite(rate)] = np.inf
    return rate


def box_level(
    V: Callable[[np.ndarray], np.ndarray],
    grid: Grid,
    goal: np.ndarray,
    per_cell: int = 2,
    max_points: int = 2**20,
) -> float:
    """Minimum of ``V`` on the faces of the difference box E, from a lattice on each face.

    Parameters
    ----------
    V : callable
        On differences (N, M) -> (N,).
    grid : Grid
    goal : ndarray, shape (M,)
    per_cell : int
        Lattice points per cell width along each face direction.
    max_points : int
        Coarsen the lattice so that all faces together hold at most this many points.
    """
    lo, hi = difference_box(grid, goal)
    m = grid.ndim
    n = np.asarray(grid.shape) * int(per_cell)
    if m > 1:
        while 2 * m * np.prod(n + 1) / np.min(n + 1) > max_points and np.any(n > 2):
            n = np.maximum(n // 2, 2)
    best = np.inf
    for d in range(m):
        axes = [np.linspace(lo[k], hi[k], n[k] + 1) for k in range(m) if k != d]
        if axes:
            mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, m - 1)
        else:
            mesh = np.zeros((1, 0))
        for side in (lo[d], hi[d]):
            e = np.insert(mesh, d, side, axis=1)
            best = min(best, float(np.min(_values(V, e))))
    return best


def cells_inside(
    V: Callable[[np.ndarray], np.ndarray],
    grid: Grid,
    goal: np.ndarray,
    level: float,
    points: np.ndarray | None = None,
    samples_per_cell: int = 1,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Cells whose ``2**M`` corners (and samples, if given) all have ``V <= level``.

    Parameters
    ----------
    V : callable
        On differences (N, M) -> (N,).
    grid : Grid
    goal : ndarray, shape (M,)
    level : float
    points : ndarray, shape (n_cells * samples_per_cell, M), optional
        Cell-major samples (see :meth:`rl_roa.Grid.sub_cell_points`).
    samples_per_cell : int

    Returns
    -------
    inside : ndarray of bool, shape (n_cells,)
    samples_inside : ndarray of bool, shape (len(points),) or None
        Whether each sample lies in ``{V <= level}``.
    """
    verts = grid.vertices()
    ev = grid.wrap_difference(verts - goal)
    vv = _values(V, ev)
    # A vertex on the seam of a periodic dimension is a corner of cells on both sides: take
    # the larger of V at e = -period/2 and at e = +period/2 there.
    seam = np.isclose(np.abs(ev), grid.period / 2) & grid.periodic
    if np.any(seam):
        rows = np.flatnonzero(np.any(seam, axis=1))
        alt = ev[rows].copy()
        alt[seam[rows]] = -alt[seam[rows]]
        vv[rows] = np.maximum(vv[rows], _values(V, alt))
    corner_max = vv[grid.cell_vertices(np.arange(grid.n_cells))].max(axis=1)
    inside = corner_max <= level
    samples_inside = None
    if points is not None:
        samples_inside = _values(V, grid.wrap_difference(points - goal)) <= level
        inside &= samples_inside.reshape(grid.n_cells, samples_per_cell).all(axis=1)
    return inside, samples_inside


def on_states(V: Callable, grid: Grid, goal: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """``V`` of differences to the goal as a function of states (periodic dims wrapped)."""
    goal = np.array(goal, dtype=np.float64, copy=True)

    def V_states(x: np.ndarray) -> np.ndarray:
        return V(grid.wrap_difference(np.asarray(x, dtype=np.float64) - goal))

    return V_states
