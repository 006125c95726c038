"""Box maps: outer approximations of a time-τ map on the cells of a grid.

A box map turns every cell ξ into one or more image boxes in state coordinates; the cells
those boxes meet are the successors of ξ in the cell graph. Both maps here evaluate their
function once per *grid vertex* and once per *cell centre*, never ``2**M`` times per cell:
neighbouring cells share their corners.

- :class:`TrueMap` — the paper's TopMG map: bounding box of the true images at the corners
  and the centre, optionally padded.
- :class:`GPMap` — the paper's pointwise-confidence map F_μ (Step 3): the bounding box of the
  GP mean at the corners, united with the z-σ box of the GP at the centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.stats import norm

from rl_roa.grid import Grid
from rl_roa.progress import progress

__all__ = ["BoxImages", "BoxMap", "TrueMap", "GPMap", "confidence_z"]


@dataclass
class BoxImages:
    """Image boxes of every cell of a grid.

    Attributes
    ----------
    lo, hi : ndarray, shape (n_cells, K, M)
        K boxes per cell in lifted state coordinates; a cell's image is their union.
    invalid : ndarray of bool, shape (n_cells,)
        Cells with a non-finite image somewhere: they map to the sink.
    evaluations : int
        Points at which the underlying function was evaluated.
    center_images : ndarray, shape (n_cells, M), optional
        The (mean) image of each cell centre, for the displacement diagnostic.
    padding : ndarray, shape (M,), optional
        Padding already added to every box; whether an image escapes X is decided on the
        unpadded box, so padding never sends an attractor on the boundary of X (a car at
        its speed limit, a landed lander) to the sink.
    exact : bool
        True for boxes that bound the true map (TopMG): they are never capped by
        ``max_image_cells``.
    """

    lo: np.ndarray
    hi: np.ndarray
    invalid: np.ndarray
    evaluations: int
    center_images: np.ndarray | None = None
    padding: np.ndarray | None = None
    exact: bool = False

    def median_displacement(self, grid: Grid) -> float:
        """Median over cells of the centre's displacement, in cell widths (max norm).

        Below about 2 cells, weak contraction looks recurrent: images overlap their own
        cell and spurious Morse sets appear (DESIGN §1.9) — lengthen τ.
        """
        if self.center_images is None:
            return float("nan")
        d = grid.wrap_difference(self.center_images - grid.cell_centers()) / grid.width
        d = np.max(np.abs(d), axis=1)
        return float(np.median(d[np.isfinite(d)])) if np.isfinite(d).any() else float("nan")


@runtime_checkable
class BoxMap(Protocol):
    """What :func:`rl_roa.analyze` needs of a map: image boxes for all cells of a grid."""

    def cell_images(self, grid: Grid, *, show_progress: bool = False) -> BoxImages:
        """Image boxes of every cell of ``grid``."""
        ...


def _evaluate(fn, points: np.ndarray, chunk: int, desc: str, show: bool) -> np.ndarray:
    """``fn`` on ``points`` in chunks; checks the shape the function returns."""
    out = np.empty_like(points)
    for start in progress(range(0, len(points), chunk), desc=desc, disable=not show):
        block = points[start : start + chunk]
        res = np.asarray(fn(block), dtype=np.float64)
        if res.shape != block.shape:
            raise ValueError(
                f"the map returned shape {res.shape} for input of shape {block.shape}; "
                "a closed-loop map must send (N, M) states to (N, M) states"
            )
        out[start : start + chunk] = res
    return out


def _corner_boxes(
    grid: Grid, vertex_images: np.ndarray, reference: np.ndarray, cells: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounding boxes of the corner images of ``cells``, lifted next to ``reference``.

    Along periodic dimensions each corner image is moved by whole periods to lie within half
    a period of the cell's reference image (its centre image): images of neighbouring
    corners are close, so this undoes the wrap and the box does not span the circle.
    """
    m = grid.ndim
    lo = np.empty((len(cells), m))
    hi = np.empty((len(cells), m))
    invalid = np.empty(len(cells), dtype=bool)
    block = max(1, 2**22 // 2**m)  # bounds the (block, 2^M, M) temporary
    for s in range(0, len(cells), block):
        sl = slice(s, s + block)
        corners = vertex_images[grid.cell_vertices(cells[sl])]  # (b, 2^M, M)
        ref = reference[sl, None, :]
        corners = ref + grid.wrap_difference(corners - ref)
        invalid[sl] = ~np.all(np.isfinite(corners), axis=(1, 2))
        lo[sl] = corners.min(axis=1)
        hi[sl] = corners.max(axis=1)
    return lo, hi, invalid


class TrueMap:
    """Outer approximation of a known batched time-τ map (the paper's TopMG).

    Parameters
    ----------
    step : callable
        Closed-loop time-τ map, ``(N, M) ndarray -> (N, M) ndarray``. Periodic coordinates
        of the images may be wrapped or not.
    padding : float, default 0.0
        Grow each image box by this many cell widths on every side (covers the error of a
        corner-and-centre bound for maps that are not monotone over a cell).
    chunk_size : int, default 16384
        States per call of ``step``.
    """

    def __init__(self, step, padding: float = 0.0, chunk_size: int = 16384) -> None:
        if not callable(step):
            raise TypeError(f"step must be callable, got {type(step).__name__}")
        if padding < 0:
            raise ValueError(f"padding must be >= 0, got {padding}")
        self.step = step
        self.padding = float(padding)
        self.chunk_size = int(chunk_size)
        self.evaluations = 0

    def cell_images(self, grid: Grid, *, show_progress: bool = False) -> BoxImages:
        """Bounding box of φτ at the corners and centre of every cell, padded."""
        vert = _evaluate(
            self.step, grid.vertices(), self.chunk_size, "map: vertices", show_progress
        )
        cent = _evaluate(
            self.step, grid.cell_centers(), self.chunk_size, "map: centres", show_progress
        )
        n_eval = len(vert) + len(cent)
        self.evaluations += n_eval
        lo, hi, invalid = _corner_boxes(grid, vert, cent, np.arange(grid.n_cells))
        lo = np.minimum(lo, cent)
        hi = np.maximum(hi, cent)
        invalid |= ~np.all(np.isfinite(cent), axis=1)
        pad = self.padding * grid.width
        return BoxImages(
            (lo - pad)[:, None], (hi + pad)[:, None], invalid, n_eval, cent, pad, exact=True
        )


def confidence_z(confidence: float, ndim: int) -> float:
    """Z such that an M-dimensional box of ±z σ holds the truth with ``confidence``.

    With independent outputs, α = 1 − (1 − δ)^{1/M} per dimension and z = Φ⁻¹(1 − α/2)
    (DESIGN §1.4), where ``confidence`` = 1 − δ.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    delta = 1.0 - confidence
    alpha = 1.0 - (1.0 - delta) ** (1.0 / ndim)
    return float(norm.ppf(1.0 - alpha / 2.0))


class GPMap:
    """Pointwise-confidence map F_μ of a GP surrogate (paper, Step 3).

    F_μ(ξ) is every cell meeting R(ξ) ∪ B(ξ): R is the bounding box of the GP mean at the
    corners of ξ, B the box μ(c) ± zσ(c) at its centre c, with z from :func:`confidence_z`.

    Parameters
    ----------
    surrogate : object
        Anything with ``predict(points) -> (mean, std)``, both (N, M), the mean lifted
        relative to the input (e.g. :class:`rl_roa.GPSurrogate`).
    confidence : float, default 0.95
        1 − δ, the pointwise confidence of each cell's centre box.
    padding : float, default 0.0
        Extra padding of both boxes in cell widths.
    chunk_size : int, default 16384
        Points per call of ``predict``.
    escaped : array_like, shape (K, M), optional
        Sampled states whose true image left X (``Pairs.escaped``): the GP never saw those
        images, so their cells map to the sink (DESIGN §1.1) instead of to the GP's guess.
    """

    def __init__(
        self,
        surrogate,
        confidence: float = 0.95,
        padding: float = 0.0,
        chunk_size: int = 16384,
        escaped=None,
    ) -> None:
        if not hasattr(surrogate, "predict"):
            raise TypeError(f"surrogate needs a predict method, got {type(surrogate).__name__}")
        confidence_z(confidence, 1)  # validates
        self.surrogate = surrogate
        self.confidence = float(confidence)
        self.padding = float(padding)
        self.chunk_size = int(chunk_size)
        self.escaped = None if escaped is None else np.asarray(escaped, dtype=np.float64)
        self.center_sigma: np.ndarray | None = None  # σ at the cell centres, kept for plots

    def _mean(self, points):
        try:  # the vertices need no σ: skipping it is ~4x cheaper for GPSurrogate
            return self.surrogate.predict(points, return_std=False)[0]
        except TypeError:
            return self.surrogate.predict(points)[0]

    def cell_images(self, grid: Grid, *, show_progress: bool = False) -> BoxImages:
        """R(ξ) and B(ξ) for every cell: two boxes per cell."""
        vert = _evaluate(
            self._mean, grid.vertices(), self.chunk_size, "GP: vertices", show_progress
        )
        centers = grid.cell_centers()
        mu = np.empty_like(centers)
        sigma = np.empty_like(centers)
        for s in progress(
            range(0, len(centers), self.chunk_size), desc="GP: centres", disable=not show_progress
        ):
            m, sd = self.surrogate.predict(centers[s : s + self.chunk_size])
            mu[s : s + self.chunk_size] = m
            sigma[s : s + self.chunk_size] = sd
        self.center_sigma = sigma
        z = confidence_z(self.confidence, grid.ndim)
        lo_r, hi_r, invalid = _corner_boxes(grid, vert, mu, np.arange(grid.n_cells))
        invalid |= ~np.all(np.isfinite(mu) & np.isfinite(sigma), axis=1)
        if self.escaped is not None and len(self.escaped):
            cells = grid.point_to_cell(grid.wrap(self.escaped.reshape(-1, grid.ndim)))
            invalid[cells[cells >= 0]] = True
        pad = self.padding * grid.width
        lo = np.stack([lo_r, mu - z * sigma], axis=1) - pad
        hi = np.stack([hi_r, mu + z * sigma], axis=1) + pad
        return BoxImages(lo, hi, invalid, len(vert) + len(centers), mu, pad)
