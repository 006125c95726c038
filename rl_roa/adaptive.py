"""Adaptive subdivision: Morse graph and RoA at a fine level, refining only where it matters.

``analyze(step, grid, subdivide=(k_min, k_max))`` starts from the uniform grid of
``2**k_min`` cells and, level by level (CMGDB's round-robin bisection), splits only

- the cells of Morse sets,
- the cells next to a boundary between regions of attraction (labels that differ across a
  face, undecided cells included), and
- optionally, with a GP map, the cells whose σ box spans more than ``sigma_cells`` cells of
  their level (off by default: splitting a cell shrinks the spread of its corner means, not
  σ, so where σ dominates an image it only adds GP predictions — new *data* is what helps),

until they reach ``2**k_max`` cells. CMGDB's adaptive mode refines Morse sets only, so its
RoA boundaries stay at the coarse level; here they end at the fine level.

The partition is a set of *leaves*, cells of different levels. The cell graph lives on the
leaves: the image boxes of a leaf (computed once, on its own level's grid, at its own
vertices and centre) reach the leaves that hold a fine cell of their cover (found coarse
cells first, fine cells only inside split ones, so a 4-D grid's boxes are never expanded
into millions of fine cells). The result is reported on the uniform grid of ``2**k_max`` cells:
labels per fine cell (a leaf's label on all its fine cells) and Morse sets as fine cells, so
every metric reads it like a uniform result.
"""

from __future__ import annotations

import time
from typing import Any

import networkx as nx
import numpy as np
import scipy.sparse as sp

from rl_roa.grid import Grid, GridTooLargeError
from rl_roa.maps import GPMap, as_box_map, confidence_z
from rl_roa.morse import MAX_IMAGE_CELLS, PRUNE_SETTLE, CellGraph, morse_decomposition
from rl_roa.result import AnalysisResult
from rl_roa.roa import roa_labels

__all__ = ["analyze_adaptive", "boundary_cells"]


def boundary_cells(grid: Grid, labels: np.ndarray) -> np.ndarray:
    """Cells with a face neighbour of another label (periodic dims wrap), bool (n_cells,)."""
    arr = np.asarray(labels).reshape(grid.shape)
    out = np.zeros(arr.shape, dtype=bool)
    for d in range(grid.ndim):
        for shift in (1, -1):
            diff = np.roll(arr, shift, axis=d) != arr
            if not grid.periodic[d]:
                edge = [slice(None)] * grid.ndim
                edge[d] = 0 if shift == 1 else -1
                diff[tuple(edge)] = False
            out |= diff
    return out.reshape(-1)


class _Leaves:
    """The current partition: level and cell index of every leaf, and its image boxes."""

    def __init__(self, grids: dict[int, Grid], fine: Grid) -> None:
        self.grids = grids
        self.fine = fine
        m = fine.ndim
        self.level = np.zeros(0, dtype=np.int64)
        self.cell = np.zeros(0, dtype=np.int64)
        self.lo = np.zeros((0, 0, m))
        self.hi = np.zeros((0, 0, m))
        self.pad = np.zeros((0, m))
        self.invalid = np.zeros(0, dtype=bool)
        self.sigma = np.zeros((0, m))

    def add(self, level, cells, images, pad, sigma) -> None:
        k = images.lo.shape[1]
        if self.lo.shape[1] == 0:
            self.lo = np.zeros((0, k, self.fine.ndim))
            self.hi = np.zeros((0, k, self.fine.ndim))
        self.level = np.r_[self.level, np.full(len(cells), level)]
        self.cell = np.r_[self.cell, cells]
        self.lo = np.concatenate([self.lo, images.lo])
        self.hi = np.concatenate([self.hi, images.hi])
        self.pad = np.concatenate([self.pad, np.broadcast_to(pad, (len(cells), len(pad)))])
        self.invalid = np.r_[self.invalid, images.invalid]
        self.sigma = np.concatenate([self.sigma, sigma])

    def keep(self, mask: np.ndarray) -> None:
        for name in ("level", "cell", "lo", "hi", "pad", "invalid", "sigma"):
            setattr(self, name, getattr(self, name)[mask])

    def fine_map(self) -> np.ndarray:
        """Leaf id of every fine cell, shape (fine.n_cells,)."""
        out = np.full(self.fine.n_cells, -1, dtype=self.fine.index_dtype)
        for lev in np.unique(self.level):
            ids = np.flatnonzero(self.level == lev)
            kids = self.grids[int(lev)].child_cells(self.cell[ids], self.fine)
            out[kids] = ids[:, None]
        return out


def _images(box_map, grid: Grid, cells: np.ndarray, show_progress: bool):
    """Images of ``cells`` of ``grid`` and the σ at their centres (zeros for exact maps)."""
    images = box_map.cell_images(grid, show_progress=show_progress, cells=cells)
    sigma = np.zeros((len(cells), grid.ndim))
    if isinstance(box_map, GPMap) and box_map.center_sigma is not None:
        sigma = box_map.center_sigma[cells]
    return images, sigma


def _enumerate(first: np.ndarray, count: np.ndarray, max_pairs: int):
    """Every index tuple of the ranges ``first[i] + [0, count[i])`` (C order).

    Returns the range (box) of each tuple and the tuples, lifted (not wrapped).
    """
    per = np.prod(count, axis=1)
    total = int(per.sum())
    if total > max_pairs:
        raise GridTooLargeError(
            f"{total:,} box-cell pairs (~{total * 8 * (first.shape[1] + 2) / 2**30:.1f} GiB) "
            f"exceed max_pairs={max_pairs:,}: the image boxes are too large for this grid"
        )
    owner = np.repeat(np.arange(len(first)), per)
    local = np.arange(total) - (np.cumsum(per) - per)[owner]
    multi = np.empty((total, first.shape[1]), dtype=np.int64)
    for d in range(first.shape[1] - 1, -1, -1):
        c = count[owner, d]
        multi[:, d] = first[owner, d] + local % c
        local //= c
    return owner, multi


def _flat(grid: Grid, multi: np.ndarray) -> np.ndarray:
    """Flat indices of lifted multi-indices (periodic dimensions wrapped)."""
    n = np.asarray(grid.shape, dtype=np.int64)
    return np.where(grid.periodic, np.mod(multi, n), multi) @ grid.strides


#: ``prune=None``: a level's leaf graph is built explicitly up to this many box-leaf pairs
#: (~50 bytes each while they are enumerated), and pruned beyond.
AUTO_PRUNE_PAIRS = 2**23


def _leaf_boxes(leaves: _Leaves, cap_cells, escape: str):
    """Fine index ranges of every leaf's image boxes, and the leaves sent to the sink.

    Returns ``first, count`` (per box, on the fine grid; zero count for a box wider than
    ``cap_cells``), ``to_sink`` and ``wide`` (per leaf).
    """
    fine = leaves.fine
    n, k, m = leaves.lo.shape
    lo = leaves.lo.reshape(-1, m)
    hi = leaves.hi.reshape(-1, m)
    first, count, _ = fine.box_index_ranges(lo, hi)
    too_wide = np.zeros(len(lo), dtype=bool)
    if cap_cells is not None:
        too_wide = np.prod(count, axis=1) > cap_cells
        count[too_wide] = 0
    # Escapes are decided on the unpadded boxes (BoxImages.padding), per leaf's own padding.
    pad = np.repeat(leaves.pad, k, axis=0)
    out = ~fine.periodic & ((lo + pad < fine.lower) | (hi - pad > fine.upper))
    finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
    escapes = np.any(out, axis=1) | ~finite | too_wide
    wide = too_wide.reshape(n, k).any(axis=1)
    to_sink = leaves.invalid | wide
    if escape == "conservative":
        to_sink |= escapes.reshape(n, k).any(axis=1)
    return first, count, to_sink, wide


def _prune_leaves(fine: Grid, leaf_of_fine, boxes, k: int) -> np.ndarray:
    """Leaves that reach the sink, by box queries on a prefix sum of the fine grid.

    :func:`rl_roa.morse.prune_sink` on the leaves: a leaf reaches the sink if one of its
    boxes meets a fine cell of a leaf that does — the leaf graph's own cover rule, so the
    leaves found are exactly ones the explicit graph would send there, found without
    forming a box-cell pair. Stops when a round finds fewer than
    :data:`~rl_roa.morse.PRUNE_SETTLE` of the leaves left (the rest is decided exactly by
    the explicit graph on them). ``boxes`` is :func:`_leaf_boxes`'s result.
    """
    first, count, to_sink, _ = boxes
    reach = to_sink.copy()
    offsets = np.arange(k)
    while True:
        rows = np.flatnonzero(~reach)
        if rows.size == 0:
            break
        boxes = (rows[:, None] * k + offsets).reshape(-1)
        mask = reach[leaf_of_fine]
        hits = fine.box_counts(mask, first[boxes], count[boxes]).reshape(-1, k).sum(axis=1)
        new = rows[hits > 0]
        reach[new] = True
        if new.size < max(1, PRUNE_SETTLE * rows.size):
            break
    return reach


def _coarse_ranges(first, count, fine: Grid, coarse: Grid):
    """The coarse index ranges of fine index ranges (zero count where the box is empty)."""
    ratio = np.asarray(fine.shape, dtype=np.int64) // np.asarray(coarse.shape, dtype=np.int64)
    c_first = np.floor_divide(first, ratio)
    c_count = np.where(count > 0, np.floor_divide(first + count - 1, ratio) - c_first + 1, 0)
    c_count[np.any(count == 0, axis=1)] = 0
    return c_first, c_count


def _leaf_pairs(leaves: _Leaves, leaf_of_fine, coarse: Grid, boxes) -> int:
    """Box-cell pairs :func:`_leaf_graph` would enumerate, counted without forming them.

    The coarse cells each box meets, plus the fine cells it meets inside split coarse
    cells (a prefix-sum query on the fine grid).
    """
    first, count = boxes[0], boxes[1]
    _, c_count = _coarse_ranges(first, count, leaves.fine, coarse)
    stage1 = int(np.prod(c_count, axis=1).sum())
    split = leaves.level[leaf_of_fine] > round(np.log2(coarse.n_cells))
    if not split.any():
        return stage1
    return stage1 + int(leaves.fine.box_counts(split, first, count).sum())


def _leaf_graph(
    leaves: _Leaves,
    leaf_of_fine,
    coarse: Grid,
    boxes,
    pruned: np.ndarray | None = None,
) -> CellGraph:
    """Cell graph on the leaves: each image box reaches the leaves it meets.

    The box's cover is exactly its cover by fine cells (the uniform rule), found level-wise
    so that no box is expanded into fine cells where a coarse leaf stands for them: first
    the coarse cells it meets (index ranges derived from the fine ones), then, only inside
    coarse cells that were split, the fine cells of the box clipped to them. A coarse box of
    a 4-D grid meets millions of fine cells but only its coarse ones where nothing is split.

    ``boxes`` is :func:`_leaf_boxes`'s result. With ``pruned`` (leaves known to reach the
    sink) the graph is on the other leaves only (``cell_ids``), an edge into a pruned leaf
    becoming an edge to the sink, as :func:`rl_roa.morse.pruned_cell_graph` does on a grid.
    """
    fine = leaves.fine
    n, k, _ = leaves.lo.shape
    first, count, to_sink, wide = boxes
    ids = np.arange(n) if pruned is None else np.flatnonzero(~pruned)
    sel = (ids[:, None] * k + np.arange(k)).reshape(-1)  # the boxes that get edges
    first, count = first[sel], count[sel]
    max_pairs = max(2**26, 64 * fine.n_cells)
    ratio = np.asarray(fine.shape, dtype=np.int64) // np.asarray(coarse.shape, dtype=np.int64)
    c_first, c_count = _coarse_ranges(first, count, fine, coarse)
    box, c_multi = _enumerate(c_first, c_count, max_pairs)
    coarse_leaf = np.full(coarse.n_cells, -1, dtype=np.int64)  # leaf id, or -1 if split
    at_coarse = np.flatnonzero(leaves.level == round(np.log2(coarse.n_cells)))
    coarse_leaf[leaves.cell[at_coarse]] = at_coarse
    leaf = coarse_leaf[_flat(coarse, c_multi)]
    whole = leaf >= 0
    rows, cols = [box[whole]], [leaf[whole]]
    split = ~whole
    if split.any():  # split coarse cells: the box clipped to them, in fine cells
        b, kk = box[split], c_multi[split]
        s_first = np.maximum(first[b], kk * ratio)
        s_count = np.minimum(first[b] + count[b], (kk + 1) * ratio) - s_first
        sub, f_multi = _enumerate(s_first, s_count, max_pairs)
        rows.append(b[sub])
        cols.append(leaf_of_fine[_flat(fine, f_multi)].astype(np.int64))
    rows = np.concatenate(rows) // k
    cols = np.concatenate(cols)
    to_sink, wide = to_sink[ids].copy(), wide[ids]
    if pruned is not None:
        local = np.full(n, -1, dtype=np.int64)
        local[ids] = np.arange(len(ids))
        cols = local[cols]
        gone = cols < 0
        to_sink[np.unique(rows[gone])] = True
        rows, cols = rows[~gone], cols[~gone]
    s = len(ids)
    adj = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(s, s))
    adj.sum_duplicates()
    adj.data[:] = 1
    return CellGraph(adj, to_sink, wide, cell_ids=None if pruned is None else ids)


def _fine_graph_nodes(dec, fine: Grid, leaf_of_fine: np.ndarray) -> nx.DiGraph:
    """The Morse graph with node ``cells`` (and boxes) as cells of the fine grid."""
    mg = dec.graph.copy()
    for node, leaves in dec.graph.nodes(data="cells"):
        cells = np.flatnonzero(np.isin(leaf_of_fine, leaves))
        lo, hi = fine.cell_box(cells)
        mg.nodes[node].update(
            cells=cells,
            size=int(len(cells)),
            lower=lo.min(axis=0).tolist(),
            upper=hi.max(axis=0).tolist(),
        )
    return mg


def analyze_adaptive(
    step,
    grid: Grid,
    subdivide: tuple[int, int],
    *,
    padding: float = 0.0,
    confidence: float = 0.95,
    rule: str = "downset",
    escape: str = "conservative",
    memory_limit: int | None = None,
    max_image_cells: int | None = MAX_IMAGE_CELLS,
    show_progress: bool = False,
    keep: bool = True,
    boundary: bool = True,
    sigma_cells: float | None = None,
    prune: bool | None = None,
):
    """Adaptive subdivision from ``2**k_min`` to ``2**k_max`` cells (see the module docstring).

    Parameters
    ----------
    step : callable, surrogate or box map
        As for :func:`rl_roa.analyze`; a box map must accept ``cell_images(grid,
        cells=...)`` (:class:`~rl_roa.maps.TrueMap` and :class:`~rl_roa.maps.GPMap` do).
    grid : Grid
        Gives X and its periodic dimensions (its shape is not used).
    subdivide : (int, int)
        ``(k_min, k_max)`` with ``0 <= k_min <= k_max``.
    boundary : bool, default True
        Refine the cells next to RoA boundaries (False: Morse sets only, like CMGDB).
    sigma_cells : float, optional
        GP maps: also refine cells whose ±zσ box is wider than this many cells of their
        level along some dimension. None (default): no such rule, since splitting shrinks
        the spread of the corner means, not σ, and so mostly adds GP predictions.
    prune : bool, optional
        Sink pruning on the leaves (``escape="conservative"`` only; see
        :func:`rl_roa.morse.prune_sink`): the leaves that reach the sink get no edges. The
        labels of a level are those of its unpruned leaf graph, but the Morse sets among
        pruned leaves are unknown, so refinement changes: every leaf that reaches the sink
        only *through other leaves* is refined (its pieces may not), one whose own image
        leaves X only where it borders a region of attraction — an attractor whose coarse
        cells' images leave X is then not looked for. None (default): a level is pruned
        only when its explicit leaf graph would exceed :data:`AUTO_PRUNE_PAIRS` box-leaf
        pairs (as in 4-D, where coarse images cover much of X); True: every level; False:
        never.
    padding, confidence, rule, escape, memory_limit, max_image_cells, show_progress, keep
        As for :func:`rl_roa.analyze` (``padding`` is in cells of each leaf's own level).

    Returns
    -------
    AnalysisResult
        On ``Grid.from_subdiv(grid.lower, grid.upper, k_max, grid.periodic)``, with
        ``metadata["adaptive"]``: leaves per level, evaluations, and the share of the
        evaluations a uniform ``2**k_max`` grid needs (vertices + centres).
    """
    k_min, k_max = (int(k) for k in subdivide)
    if not 0 <= k_min <= k_max:
        raise ValueError(
            f"subdivide must be (k_min, k_max) with 0 <= k_min <= k_max, got {subdivide}"
        )
    grids = {
        k: Grid.from_subdiv(grid.lower, grid.upper, k, grid.periodic)
        for k in range(k_min, k_max + 1)
    }
    fine = grids[k_max]
    prune = None if prune is None else bool(prune)
    if escape != "conservative":
        prune = False  # nothing reaches the sink by leaving X: nothing to prune
    fine.check_memory(memory_limit, pruned=prune is not False)
    box_map = as_box_map(step, padding=padding, confidence=confidence)
    if not hasattr(box_map, "clear_cache"):
        raise TypeError(
            f"adaptive subdivision needs a box map with cell_images(grid, cells=...); "
            f"got {type(box_map).__name__}"
        )
    box_map.clear_cache()
    is_gp = isinstance(box_map, GPMap)
    z = confidence_z(confidence if not is_gp else box_map.confidence, grid.ndim)
    pad_cells = float(getattr(box_map, "padding", 0.0))
    seconds = {"map": 0.0, "graph": 0.0, "morse": 0.0, "roa": 0.0}
    evaluations = 0
    history: list[dict[str, Any]] = []

    leaves = _Leaves(grids, fine)
    t = time.perf_counter()
    cells0 = np.arange(grids[k_min].n_cells)
    images, sigma = _images(box_map, grids[k_min], cells0, show_progress)
    evaluations += images.evaluations
    leaves.add(k_min, cells0, images, pad_cells * grids[k_min].width, sigma)
    seconds["map"] += time.perf_counter() - t
    exact = bool(images.exact)

    while True:
        t = time.perf_counter()
        leaf_of_fine = leaves.fine_map()
        cap = None
        if not exact and max_image_cells is not None:
            cap = int(max_image_cells * fine.n_cells / grids[int(leaves.level.min())].n_cells)
        boxes = _leaf_boxes(leaves, cap, escape)
        pruned = None
        # None: explicit when affordable (then every Morse set is known), else pruned.
        if prune or (
            prune is None
            and _leaf_pairs(leaves, leaf_of_fine, grids[k_min], boxes) > AUTO_PRUNE_PAIRS
        ):
            k = leaves.lo.shape[1]
            pruned = _prune_leaves(fine, leaf_of_fine, boxes, k)
        graph = _leaf_graph(leaves, leaf_of_fine, grids[k_min], boxes, pruned)
        seconds["graph"] += time.perf_counter() - t
        t = time.perf_counter()
        dec = morse_decomposition(graph, fine)
        seconds["morse"] += time.perf_counter() - t
        t = time.perf_counter()
        leaf_labels = roa_labels(dec, rule=rule, escape=escape)[: len(leaves.level)]
        seconds["roa"] += time.perf_counter() - t
        levels, counts = np.unique(leaves.level, return_counts=True)
        history.append(
            {
                "leaves": dict(zip(levels.tolist(), counts.tolist(), strict=True)),
                "pruned": pruned is not None,
                "sink_pruned_leaves": 0 if pruned is None else int(np.count_nonzero(pruned)),
                "morse_sets": dec.n_morse,
            }
        )

        select = np.zeros(len(leaves.level), dtype=bool)
        for _, members in dec.graph.nodes(data="cells"):
            select[members] = True
        if boundary:
            edge = boundary_cells(fine, leaf_labels[leaf_of_fine])
            select[np.unique(leaf_of_fine[edge])] = True
        if pruned is not None:
            # Pruned leaves have no edges, so their Morse sets are unknown: refine every
            # leaf that reaches the sink only through other leaves (its pieces may not),
            # whether the prefix sums found it or the explicit graph on the rest did.
            to_sink = pruned.copy()
            sink_bit = dec.node_mask([dec.n_morse])
            kept_to_sink = np.any(dec.cell_reach() & sink_bit, axis=1)
            to_sink[graph.cell_ids[kept_to_sink]] = True
            select |= to_sink & ~boxes[2]
        if is_gp and sigma_cells is not None:
            width = np.stack([grids[int(lv)].width for lv in leaves.level])
            select |= np.any(2 * z * leaves.sigma > sigma_cells * width, axis=1)
        select &= leaves.level < k_max
        if not select.any():
            break
        t = time.perf_counter()
        split = np.flatnonzero(select)
        new = []
        for lev in np.unique(leaves.level[split]):
            parents = split[leaves.level[split] == lev]
            g_next = grids[int(lev) + 1]
            kids = grids[int(lev)].child_cells(leaves.cell[parents], g_next).reshape(-1)
            images, sigma = _images(box_map, g_next, kids, show_progress)
            new.append((int(lev) + 1, kids, images, pad_cells * g_next.width, sigma))
            evaluations += images.evaluations
        leaves.keep(~select)
        for item in new:
            leaves.add(*item)
        seconds["map"] += time.perf_counter() - t

    labels = leaf_labels[leaf_of_fine].astype(np.int64)
    morse_graph = _fine_graph_nodes(dec, fine, leaf_of_fine)
    uniform = fine.n_vertices + fine.n_cells
    if exact and not getattr(box_map, "centers", True):
        uniform = fine.n_vertices
    return AnalysisResult(
        grid=fine,
        morse_graph=morse_graph,
        labels=labels,
        rule=rule,
        escape=escape,
        seconds=seconds,
        evaluations=evaluations,
        n_edges=graph.n_edges,
        images=None,
        cells=graph if keep else None,
        decomposition=dec if keep else None,
        metadata={
            "map": type(box_map).__name__,
            "median_displacement_cells": float("nan"),
            "too_wide_cells": int(np.count_nonzero(boxes[3][leaf_of_fine])),  # fine cells
            "sink_pruning": any(h["pruned"] for h in history),
            "adaptive": {
                "subdivide": [k_min, k_max],
                "leaves": int(len(leaves.level)),
                "history": history,
                "evaluations": int(evaluations),
                "uniform_evaluations": int(uniform),
                "evaluation_fraction": evaluations / uniform,
            },
        },
    )
