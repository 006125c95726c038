"""CMGDB, the authors' Morse-graph tool, on our grid and box map: the reference we check against.

Functions
---------
corner_centre_rect_map
    A cmgdb batch rect function computing :class:`rl_roa.TrueMap`'s box of each rectangle.
uniform_model
    A uniform-grid ``CMGDB.Model`` of a :class:`rl_roa.Grid`.
morse_set_cells
    cmgdb's Morse sets as the flat indices of our cells.

``CMGDB`` (``pip install cmgdb``) is imported only by :func:`uniform_model`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rl_roa.grid import Grid

__all__ = ["corner_centre_rect_map", "morse_set_cells", "uniform_model"]


def corner_centre_rect_map(
    step: Callable[[np.ndarray], np.ndarray], grid: Grid, padding: float, *, snap: bool = False
) -> Callable[[np.ndarray], np.ndarray]:
    """A cmgdb batch rect function computing our ``TrueMap`` box from the rectangles.

    For each rectangle ``[lo…, hi…]`` it evaluates ``step`` at the ``2**M`` corners and the
    centre, lifts the corner images along periodic dimensions to within half a period of the
    centre image, takes the bounding box and pads it by ``padding`` cell widths: the same box
    as :class:`rl_roa.TrueMap`, but paid for cmgdb's way (``2**M + 1`` evaluations a cell,
    no sharing of vertices between cells).

    Parameters
    ----------
    step : callable
        Batched time-τ map, ``(N, M) -> (N, M)``.
    grid : Grid
        The grid cmgdb subdivides (its cell widths scale ``padding``).
    padding : float
        Padding of each image box, in cell widths.
    snap : bool, default False
        cmgdb's rectangle coordinates can differ from our grid's vertices in the last bits
        (the pendulum's bounds are multiples of π). ``True`` replaces each rectangle by the
        grid cell holding its centre and evaluates ``step`` at that cell's vertices and
        centre as :class:`rl_roa.Grid` computes them, so that the boxes are bit-identical to
        ``TrueMap``'s.

    Returns
    -------
    callable
        ``rects (n, 2M) -> boxes (n, 2M)``, both as ``[lo…, hi…]`` rows.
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


def uniform_model(grid: Grid, rect_map: Callable[[np.ndarray], np.ndarray]) -> Any:
    """A uniform-grid cmgdb Model of ``grid`` with a batch rect map.

    ``Model(k, k, k, …)`` starts and ends at ``2**k`` cells, bisecting dimensions round-robin
    like :meth:`rl_roa.Grid.from_subdiv` (the short constructor refines only Morse sets).

    Parameters
    ----------
    grid : Grid
        A grid of ``2**k`` cells as :meth:`rl_roa.Grid.from_subdiv` makes it.
    rect_map : callable
        ``rects (n, 2M) -> boxes (n, 2M)``, e.g. :func:`corner_centre_rect_map`.

    Returns
    -------
    CMGDB.Model
    """
    import CMGDB

    subdiv = int(np.log2(grid.n_cells))
    uniform = Grid.from_subdiv(grid.lower, grid.upper, subdiv, grid.periodic)
    if tuple(uniform.shape) != tuple(grid.shape):
        raise ValueError(
            f"cmgdb bisects round-robin: a grid of 2**{subdiv} cells has shape "
            f"{tuple(uniform.shape)}, got {tuple(grid.shape)}"
        )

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


def morse_set_cells(grid: Grid, morse_graph: Any) -> list[np.ndarray]:
    """Per cmgdb Morse vertex, the sorted flat indices of our cells (by box centres).

    Parameters
    ----------
    grid : Grid
        The grid of the model that computed ``morse_graph``.
    morse_graph : CMGDB.MorseGraph

    Returns
    -------
    list of ndarray of int
        One array per cmgdb Morse vertex, in cmgdb's vertex order.
    """
    m = grid.ndim
    out = []
    for v in range(morse_graph.num_vertices()):
        boxes = np.asarray(morse_graph.morse_set_boxes(v), dtype=np.float64)
        centres = 0.5 * (boxes[:, :m] + boxes[:, m:])
        out.append(np.sort(grid.point_to_cell(centres)))
    return out
