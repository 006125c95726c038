"""Closed-form test systems and a cmgdb adapter shared by the cross-check test and benchmark.

Nothing here belongs to the engine. :func:`pendulum_lqr_map` is the official closed loop
``rl_roa.envs.closed_loop_map("rl_roa/Pendulum-v0", "lqr", tau)`` when ``rl_roa.envs`` imports,
and otherwise the same system written out from DESIGN §3 (:func:`local_pendulum_lqr_map`),
so that the engine cross-check does not depend on the envs package. The two are not the
same map: the env holds the control for its 0.05 s period, the local copy re-evaluates it
at every RK4 stage (same gain, same attractors; images differ where the torque is not
saturated).
"""

from __future__ import annotations

import inspect

import numpy as np
import scipy.linalg

from rl_roa import Grid, analyze
from rl_roa.morse import cell_graph


def _uncapped(fn) -> dict:
    """Keyword switching off the engine's cap on image-box sizes, if ``fn`` has one.

    cmgdb covers every image box in full, so a cross-check must not send wide images to the
    sink (``max_image_cells``).
    """
    has_cap = "max_image_cells" in inspect.signature(fn).parameters
    return {"max_image_cells": None} if has_cap else {}


#: Extra keywords for :func:`rl_roa.analyze` / :func:`rl_roa.morse.cell_graph` in a
#: comparison with cmgdb.
ANALYZE_AS_CMGDB = _uncapped(analyze)
CELL_GRAPH_AS_CMGDB = _uncapped(cell_graph)

# ---------------------------------------------------------------------- integration


def rk4_flow(rhs, x: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """Time-``tau`` map of ``x' = rhs(x)`` by fixed-step RK4, on an (N, M) batch."""
    n_steps = int(round(tau / dt))
    if not np.isclose(n_steps * dt, tau):
        raise ValueError(f"tau={tau} is not a whole number of steps dt={dt}")
    x = np.array(x, dtype=np.float64, copy=True)
    for _ in range(n_steps):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * dt * k1)
        k3 = rhs(x + 0.5 * dt * k2)
        k4 = rhs(x + dt * k3)
        x += (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


# ---------------------------------------------------------------------- bistable

BISTABLE_LOWER = (-2.0, -2.0)
BISTABLE_UPPER = (2.0, 2.0)


def bistable_rhs(x: np.ndarray) -> np.ndarray:
    """x' = x − x³, y' = −y: sinks at (±1, 0), a saddle at the origin."""
    return np.stack([x[:, 0] - x[:, 0] ** 3, -x[:, 1]], axis=1)


def bistable_map(tau: float = 1.5, dt: float = 0.05):
    """Batched time-τ map of the bistable system."""

    def step(x: np.ndarray) -> np.ndarray:
        return rk4_flow(bistable_rhs, x, tau, dt)

    return step


# ---------------------------------------------------------------------- pendulum + LQR

PEND_G, PEND_L, PEND_M, PEND_B = 9.81, 0.5, 0.15, 0.1
PEND_I = PEND_M * PEND_L**2
PEND_U_MAX = 0.6371781908344007
PEND_LOWER = (-np.pi, -2.0 * np.pi)
PEND_UPPER = (np.pi, 2.0 * np.pi)
PEND_PERIODIC = (True, False)


def pendulum_lqr_gain() -> np.ndarray:
    """LQR gain K (1, 2) of the linearisation at upright, Q = I, R = 1."""
    a = np.array([[0.0, 1.0], [PEND_G / PEND_L, -PEND_B / PEND_I]])
    b = np.array([[0.0], [1.0 / PEND_I]])
    p = scipy.linalg.solve_continuous_are(a, b, np.eye(2), np.eye(1))
    return b.T @ p  # R^{-1} B^T P with R = 1


def pendulum_lqr_map(tau: float = 1.0):
    """The pendulum-LQR time-τ map and where it comes from (``"rl_roa.envs"`` or ``"local"``)."""
    try:
        from rl_roa.envs.closed_loop import closed_loop_map
    except ImportError:
        return local_pendulum_lqr_map(tau), "local"
    return closed_loop_map("rl_roa/Pendulum-v0", "lqr", tau=tau), "rl_roa.envs"


def local_pendulum_lqr_map(tau: float = 1.0, dt: float = 0.01):
    """Batched time-τ map of the pendulum under saturated LQR (θ = 0 upright).

    θ̈ = (g/l) sin θ + u/I − (b/I) θ̇ with u = clip(−K (wrap(θ), θ̇), ±u_max), the control
    re-evaluated at every RK4 stage. Images are returned with θ lifted (not wrapped).
    """
    k = pendulum_lqr_gain()[0]

    def rhs(x: np.ndarray) -> np.ndarray:
        th, om = x[:, 0], x[:, 1]
        th_w = np.mod(th + np.pi, 2.0 * np.pi) - np.pi
        u = np.clip(-(k[0] * th_w + k[1] * om), -PEND_U_MAX, PEND_U_MAX)
        acc = (PEND_G / PEND_L) * np.sin(th) + u / PEND_I - (PEND_B / PEND_I) * om
        return np.stack([om, acc], axis=1)

    def step(x: np.ndarray) -> np.ndarray:
        return rk4_flow(rhs, x, tau, dt)

    return step


def pendulum_grid(subdiv: int) -> Grid:
    """The pendulum's state box with 2**subdiv cells, θ periodic."""
    return Grid.from_subdiv(PEND_LOWER, PEND_UPPER, subdiv, PEND_PERIODIC)


# ---------------------------------------------------------------------- cmgdb adapter


def corner_centre_rects(step, grid: Grid, padding: float, *, snap: bool = False):
    """A cmgdb batch rect function computing our ``TrueMap`` box from the rectangles.

    For each rectangle ``[lo…, hi…]`` it evaluates ``step`` at the ``2**M`` corners and the
    centre, lifts the corner images along periodic dimensions to within half a period of the
    centre image, takes the bounding box and pads it by ``padding`` cell widths: the same box
    as :class:`rl_roa.TrueMap`, but paid for cmgdb's way (``2**M + 1`` evaluations a cell,
    no sharing of vertices between cells).

    cmgdb's rectangle coordinates can differ from our grid's vertices in the last bits (the
    pendulum's bounds are multiples of π). ``snap=True`` replaces each rectangle by the grid
    cell holding its centre and evaluates ``step`` at that cell's vertices and centre as
    :class:`rl_roa.Grid` computes them (``Grid.vertices``, ``Grid.cell_vertices``,
    ``Grid.cell_centers``), so that the boxes are bit-identical to ``TrueMap``'s.
    """
    m = grid.ndim
    pad = padding * grid.width
    per = grid.periodic
    period = grid.period
    corner_bits = (np.arange(2**m)[:, None] >> np.arange(m)) & 1  # (2^M, M)
    vertices = grid.vertices() if snap else None

    def rect_map(rects) -> np.ndarray:
        rects = np.asarray(rects, dtype=np.float64)
        lo, hi = rects[:, :m], rects[:, m:]
        n = len(rects)
        if snap:
            cells = grid.point_to_cell(0.5 * (lo + hi))
            corners = vertices[grid.cell_vertices(cells)].transpose(1, 0, 2)
            centre = grid.cell_centers(cells)
        else:
            corners = np.where(corner_bits[:, None, :] == 1, hi[None], lo[None])  # (2^M, n, M)
            centre = 0.5 * (lo + hi)
        pts = np.concatenate([corners.reshape(-1, m), centre])
        img = np.asarray(step(pts), dtype=np.float64)
        c_img = img[-n:]
        v_img = img[:-n].reshape(2**m, n, m)
        # Lift the periodic coordinates next to the centre image; the others stay as
        # evaluated (c + (v - c) would round them).
        diff = v_img[..., per] - c_img[None, :, per]
        diff = np.mod(diff + period[per] / 2, period[per]) - period[per] / 2
        v_img[..., per] = c_img[None, :, per] + diff
        blo = np.minimum(v_img.min(axis=0), c_img) - pad
        bhi = np.maximum(v_img.max(axis=0), c_img) + pad
        return np.hstack([blo, bhi])

    return rect_map


def cmgdb_model(grid: Grid, subdiv: int, rect_map):
    """A uniform-grid cmgdb Model of ``grid`` with a batch rect map."""
    import CMGDB

    def scalar_map(rect):
        return rect_map(np.asarray(rect, dtype=np.float64)[None])[0].tolist()

    model = CMGDB.Model(
        subdiv,
        subdiv,
        subdiv,
        10000,
        grid.lower.tolist(),
        grid.upper.tolist(),
        grid.periodic.tolist(),
        scalar_map,
    )
    model.set_batch_map(rect_map)
    return model


def cmgdb_morse_sets(grid: Grid, morse_graph) -> list[np.ndarray]:
    """Per cmgdb Morse vertex, the sorted flat indices of our cells (by box centres)."""
    out = []
    for v in range(morse_graph.num_vertices()):
        boxes = np.asarray(morse_graph.morse_set_boxes(v), dtype=np.float64)
        m = grid.ndim
        centres = 0.5 * (boxes[:, :m] + boxes[:, m:])
        out.append(np.sort(grid.point_to_cell(centres)))
    return out
