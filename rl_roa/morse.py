"""The cell graph of a box map, its recurrent components and the Morse graph.

Everything on cells is numpy and ``scipy.sparse.csgraph``; only the Morse graph itself (a
handful of nodes) is a ``networkx.DiGraph``.

Steps (DESIGN §1.5):

1. :func:`cell_graph` — CSR adjacency on cells, and the cells that map to the *sink*
   ("escapes X"). The sink has no successors, so it is kept as a mask beside the matrix.
2. :func:`morse_decomposition` — strongly connected components; the recurrent ones (more
   than one cell, or a self-loop) are the Morse sets. For every component, the bitset of
   Morse sets (and the sink) it can reach: one breadth-first search per Morse set on the
   transposed graph, or, beyond :data:`MAX_SEARCHES` sets, Kahn's algorithm by levels over
   the condensation (numpy, walking the transposed cell graph so no condensed matrix is
   ever built); with numba, one depth-first pass over the condensation
   (:func:`rl_roa.kernels.condensation_reach`) on large graphs.
3. The Morse graph is the transitive reduction of reachability among Morse sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

from rl_roa import kernels
from rl_roa.grid import RANGE_CHUNK, Grid
from rl_roa.maps import BoxImages

__all__ = [
    "CellGraph",
    "MorseDecomposition",
    "SinkPruning",
    "cell_graph",
    "morse_decomposition",
    "prune_sink",
    "pruned_cell_graph",
]

ESCAPE_RULES = ("conservative", "ignore")


@dataclass
class CellGraph:
    """Directed graph on the cells of a grid, and the cells with an edge to the sink.

    Attributes
    ----------
    adjacency : scipy.sparse.csr_matrix, shape (n_cells, n_cells)
        ``adjacency[i, j] != 0`` iff cell j meets the image of cell i.
    escaping : ndarray of bool, shape (n_cells,)
        Cells with an edge to the sink ("escapes X", a non-finite or a too wide image).
    too_wide : ndarray of bool, shape (n_cells,)
        Cells sent to the sink because their image covered too many cells.
    cell_ids : ndarray of int64, shape (n,), optional
        For the graph of a subset of the cells (:func:`pruned_cell_graph`): node ``i`` is
        grid cell ``cell_ids[i]`` and every other cell is known to reach the sink. None:
        node ``i`` is cell ``i``.
    """

    adjacency: sp.csr_matrix
    escaping: np.ndarray
    too_wide: np.ndarray
    cell_ids: np.ndarray | None = None

    @property
    def n_edges(self) -> int:
        """Number of edges, those to the sink included."""
        return int(self.adjacency.nnz + np.count_nonzero(self.escaping))

    def with_sink(self) -> sp.csr_matrix:
        """The adjacency with the sink as an extra last node, shape (n + 1, n + 1)."""
        n = self.adjacency.shape[0]
        sink_col = sp.csr_matrix(self.escaping.astype(np.int8)[:, None])
        top = sp.hstack([self.adjacency, sink_col])
        return sp.vstack([top, sp.csr_matrix((1, n + 1), dtype=np.int8)]).tocsr()


#: Default cap on the cells one image box may cover; wider images go to the sink.
MAX_IMAGE_CELLS = 1024


def _sink_rows(grid: Grid, images: BoxImages, escape: str, max_image_cells, first, count, escapes):
    """Per image row: to the sink (invalid, too wide, or escaping under the escape rule)."""
    n, k = images.lo.shape[:2]
    lo = images.lo.reshape(-1, grid.ndim)
    hi = images.hi.reshape(-1, grid.ndim)
    cap = None if images.exact else max_image_cells
    too_wide = np.zeros(len(lo), dtype=bool)
    if cap is not None:
        too_wide = np.prod(count, axis=1) > cap
    if images.padding is not None:
        # Escaping is decided on the unpadded boxes (see BoxImages.padding), in chunks: the
        # comparisons are (N, M) temporaries.
        pad = np.asarray(images.padding)
        escapes = np.empty(len(lo), dtype=bool)
        for s in range(0, len(lo), RANGE_CHUNK):
            sl = slice(s, s + RANGE_CHUNK)
            out = ~grid.periodic & ((lo[sl] + pad < grid.lower) | (hi[sl] - pad > grid.upper))
            finite = np.all(np.isfinite(lo[sl]) & np.isfinite(hi[sl]), axis=1)
            escapes[sl] = np.any(out, axis=1) | ~finite
    escapes = escapes | too_wide
    wide = too_wide.reshape(n, k).any(axis=1)
    to_sink = images.invalid | wide
    if escape == "conservative":
        to_sink = to_sink | escapes.reshape(n, k).any(axis=1)
    return to_sink, wide, too_wide


def cell_graph(
    grid: Grid,
    images: BoxImages,
    *,
    escape: str = "conservative",
    max_image_cells: int | None = MAX_IMAGE_CELLS,
) -> CellGraph:
    """Build the cell graph from image boxes.

    Parameters
    ----------
    grid : Grid
    images : BoxImages
        K boxes per cell; a cell's successors are the cells meeting any of them.
    escape : {"conservative", "ignore"}
        ``"conservative"``: a cell whose image reaches outside X (non-periodic dimensions)
        also maps to the sink. ``"ignore"``: the part outside X is dropped, as CMGDB does.
        Non-finite images map to the sink under both rules.
    max_image_cells : int or None, default 1024
        A cell whose image box covers more cells than this (a GP too uncertain there) maps
        to the sink instead under both rules: sound, since such a cell is then undecided,
        and it bounds the number of edges. Not applied to exact boxes (``images.exact``,
        the true map), whose size is the dynamics' own spread.
    """
    if escape not in ESCAPE_RULES:
        raise ValueError(f"escape must be one of {ESCAPE_RULES}, got {escape!r}")
    n = grid.n_cells
    if images.lo.shape[0] != n or images.cells is not None:
        raise ValueError(
            f"images hold {images.lo.shape[0]} cells, the grid has {n} (images of a subset "
            "of cells go through pruned_cell_graph)"
        )
    k = images.lo.shape[1]
    lo = images.lo.reshape(-1, grid.ndim)
    hi = images.hi.reshape(-1, grid.ndim)
    cap = None if images.exact else max_image_cells
    ranges = grid.box_index_ranges(lo, hi)
    first, count, _ = ranges
    box_ptr, box_cells, escapes, too_wide = grid.boxes_to_cells(
        lo, hi, max_pairs=_max_pairs(n), max_cells=cap, dtype=grid.index_dtype, ranges=ranges
    )
    to_sink, wide, _ = _sink_rows(grid, images, escape, max_image_cells, first, count, escapes)
    if k == 1:
        # One box per cell: its cover is already the CSR row, duplicate-free.
        data = np.ones(len(box_cells), dtype=np.int8)
        adj = sp.csr_matrix((data, box_cells, box_ptr), shape=(n, n))
    else:
        rows = np.repeat(np.arange(n * k, dtype=np.int64) // k, np.diff(box_ptr))
        data = np.ones(len(rows), dtype=np.int8)
        adj = sp.csr_matrix((data, (rows, box_cells)), shape=(n, n))
        adj.sum_duplicates()
        adj.data[:] = 1
    return CellGraph(adj, to_sink, wide)


@dataclass
class SinkPruning:
    """Cells known to reach the sink, found without building their edges.

    Attributes
    ----------
    reach : ndarray of bool, shape (n_cells,)
        Cells shown to reach the sink (an image row sent there, or a box meeting such a
        cell, transitively). Every other cell may or may not: :func:`pruned_cell_graph`
        decides them exactly.
    rows_left : ndarray of int64
        Image rows (cells of ``images``) not in ``reach``.
    first, count : ndarray of int64, shape (n_rows * K, M)
        Box index ranges of every image box (:meth:`Grid.box_index_ranges`).
    rounds : int
        Prefix-sum rounds run.
    edges_left : int
        Box-cell pairs of the rows left (what their explicit graph will cost at most).
    too_wide : int
        Rows sent to the sink for an image wider than ``max_image_cells``.
    """

    reach: np.ndarray
    rows_left: np.ndarray
    first: np.ndarray
    count: np.ndarray
    rounds: int
    edges_left: int
    too_wide: int = 0


#: Stop the prefix-sum rounds of :func:`prune_sink` once a round settles fewer than this
#: share of the cells left and their explicit graph has at most ``edge_budget`` edges.
PRUNE_SETTLE = 0.01


def prune_sink(
    grid: Grid,
    images: BoxImages,
    *,
    max_image_cells: int | None = MAX_IMAGE_CELLS,
    reach: np.ndarray | None = None,
    max_rounds: int = 500,
    edge_budget: int = 2**25,
    settle: float | None = None,
) -> SinkPruning:
    """Find cells that reach the sink, in rounds of box queries on a prefix sum.

    Under ``escape="conservative"`` a cell that can reach the sink is in no region of
    attraction, and the Morse sets it reaches (or lies in) are not in any attractor's
    down-set: what the rest of the graph does there changes no label. So such cells need no
    edges. Round 0 marks the rows sent to the sink; each later round marks every cell one of
    whose image boxes meets a marked cell — one ``2**M``-corner query on an M-dimensional
    prefix sum of the marked cells per box (:meth:`Grid.box_counts`), whatever the box's
    size. In 4-D, where the acrobot's image boxes cover thousands of cells, this replaces
    billions of edges by a few gathers per cell.

    Parameters
    ----------
    grid : Grid
    images : BoxImages
        Of all cells or of a subset (``images.cells``).
    max_image_cells : int or None
        As in :func:`cell_graph`.
    reach : ndarray of bool, shape (n_cells,), optional
        Cells already known to reach the sink (e.g. from a cheaper map whose images are
        subsets of these).
    max_rounds : int
    edge_budget : int
        Stop early (see :data:`PRUNE_SETTLE`) once the rows left have at most this many
        box-cell pairs; negative: only ``settle`` stops it.
    settle : float, optional
        Stop once a round settles fewer than this share of the rows left, whatever their
        edges (a pre-pass whose leftovers are decided later anyway).
    """
    k = images.lo.shape[1]
    lo = images.lo.reshape(-1, grid.ndim)
    hi = images.hi.reshape(-1, grid.ndim)
    first, count, escapes = grid.box_index_ranges(lo, hi)
    to_sink, wide, _ = _sink_rows(
        grid, images, "conservative", max_image_cells, first, count, escapes
    )
    row_cells = np.arange(grid.n_cells) if images.cells is None else images.cells
    reach = np.zeros(grid.n_cells, dtype=bool) if reach is None else reach.copy()
    reach[row_cells[to_sink]] = True
    left = ~reach[row_cells]
    per_row = np.prod(count, axis=1).reshape(-1, k).sum(axis=1)
    rounds = 0
    offsets = np.arange(k)
    while rounds < max_rounds:
        rows = np.flatnonzero(left)
        if rows.size == 0:
            break
        rounds += 1
        boxes = (rows[:, None] * k + offsets).reshape(-1)
        hits = grid.box_counts(reach, first, count, boxes).reshape(-1, k).sum(axis=1)
        new = rows[hits > 0]
        reach[row_cells[new]] = True
        left[new] = False
        if new.size == 0:
            break
        if new.size < PRUNE_SETTLE * rows.size and 0 <= per_row[left].sum() <= edge_budget:
            break
        if settle is not None and new.size < settle * rows.size:
            break
    rows = np.flatnonzero(left)
    return SinkPruning(
        reach, rows, first, count, rounds, int(per_row[rows].sum()), int(np.count_nonzero(wide))
    )


def pruned_cell_graph(
    grid: Grid, images: BoxImages, pruning: SinkPruning, *, chunk_pairs: int = 2**24
) -> CellGraph:
    """The cell graph on the cells :func:`prune_sink` left, all others folded into the sink.

    Edges are built per chunk of cells (at most ``chunk_pairs`` box-cell pairs at a time)
    with int32 indices where they fit; an edge into a cell known to reach the sink becomes
    an edge to the sink. Labels computed on this graph equal those of the full graph under
    ``escape="conservative"`` (see :func:`prune_sink`); its Morse sets are those of the full
    graph that cannot reach the sink.
    """
    k = images.lo.shape[1]
    lo = images.lo.reshape(-1, grid.ndim)
    hi = images.hi.reshape(-1, grid.ndim)
    row_cells = np.arange(grid.n_cells) if images.cells is None else images.cells
    rows = pruning.rows_left
    ids = row_cells[rows]
    order = np.argsort(ids, kind="stable")
    rows, ids = rows[order], ids[order]
    s = len(ids)
    itype = grid.index_dtype
    local = np.full(grid.n_cells, -1, dtype=itype)
    local[ids] = np.arange(s, dtype=itype)
    to_sink = np.zeros(s, dtype=bool)
    per_row = np.prod(pruning.count, axis=1).reshape(-1, k).sum(axis=1)[rows]
    bounds = np.searchsorted(
        np.cumsum(per_row), np.arange(chunk_pairs, per_row.sum() + 1, chunk_pairs)
    )
    cuts = np.unique(np.r_[0, np.minimum(bounds + 1, s), s])
    blocks = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        boxes = (rows[a:b, None] * k + np.arange(k)).reshape(-1)
        ptr, cells, _, _ = grid.boxes_to_cells(
            lo[boxes],
            hi[boxes],
            max_pairs=max(chunk_pairs, int(per_row[a:b].sum())),
            dtype=itype,
        )
        src = np.repeat(np.arange(len(boxes), dtype=itype) // k, np.diff(ptr))
        dst = local[cells]
        gone = dst < 0
        to_sink[a + np.unique(src[gone])] = True
        src, dst = src[~gone], dst[~gone]
        block = sp.csr_matrix((np.ones(len(src), dtype=np.int8), (src, dst)), shape=(b - a, s))
        block.sum_duplicates()
        block.data[:] = 1
        blocks.append(block)
    if blocks:
        adj = sp.vstack(blocks, format="csr")
    else:
        adj = sp.csr_matrix((s, s), dtype=np.int8)
    return CellGraph(adj, to_sink, np.zeros(s, dtype=bool), cell_ids=ids)


def _max_pairs(n_cells: int) -> int:
    """Edges allowed in one cell graph: a memory guard (about 12 bytes an edge)."""
    from rl_roa.grid import DEFAULT_MEMORY_LIMIT

    return max(DEFAULT_MEMORY_LIMIT // 24, 64 * n_cells)


@dataclass
class MorseDecomposition:
    """Recurrent components of a cell graph and what each component reaches.

    Attributes
    ----------
    component : ndarray of int64, shape (n_cells,)
        Strongly connected component of every cell.
    morse_components : ndarray of int64, shape (G,)
        Component id of each Morse set, in topological order (Morse set 0 reaches no set
        before it).
    reach : ndarray of uint64, shape (n_components, W)
        Bit ``node_bit[i]`` set iff the component reaches Morse set i (itself included);
        bit ``node_bit[G]`` iff it reaches the sink.
    node_bit : ndarray of int64, shape (G + 1,)
        Bit position of each Morse node, the sink last.
    graph : networkx.DiGraph
        The Morse graph: nodes 0..G-1 with attributes ``cells`` (flat indices), ``size``,
        ``attractor``, ``reaches_sink``, ``lower``/``upper`` (bounding box); edges the
        transitive reduction of reachability.
    cell_ids, n_cells : optional
        Of a pruned graph (see :attr:`CellGraph.cell_ids`): ``component`` is then per node
        of that graph, node ``i`` being grid cell ``cell_ids[i]`` of ``n_cells``.
    """

    component: np.ndarray
    morse_components: np.ndarray
    reach: np.ndarray
    node_bit: np.ndarray
    graph: nx.DiGraph
    cell_ids: np.ndarray | None = None
    n_cells: int | None = None

    @property
    def n_morse(self) -> int:
        """Number of Morse sets G."""
        return len(self.morse_components)

    def cell_reach(self) -> np.ndarray:
        """Reach bitset of every cell, shape (n_cells, W)."""
        return self.reach[self.component]

    def reaches(self, node: int) -> np.ndarray:
        """Per component, whether it reaches Morse node ``node`` (``G``: the sink)."""
        b = int(self.node_bit[node])
        return (self.reach[:, b // 64] >> np.uint64(b % 64)) & np.uint64(1) == 1

    def node_mask(self, nodes) -> np.ndarray:
        """Bitset (W,) with the bits of the given Morse nodes set."""
        mask = np.zeros(self.reach.shape[1], dtype=np.uint64)
        for node in nodes:
            b = int(self.node_bit[node])
            mask[b // 64] |= np.uint64(1) << np.uint64(b % 64)
        return mask


def _gather(indptr: np.ndarray, indices: np.ndarray, rows: np.ndarray):
    """Concatenated ``indices[indptr[r]:indptr[r + 1]]`` over ``rows``, and each row's count."""
    counts = indptr[rows + 1] - indptr[rows]
    total = int(counts.sum())
    offsets = np.repeat(indptr[rows] - (np.cumsum(counts) - counts), counts)
    return indices[offsets + np.arange(total)], counts


def _unique_unsorted(values: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Distinct entries of ``values`` in O(len), no sort; ``last`` is scratch of size > max."""
    last[values] = np.arange(len(values))
    return values[last[values] == np.arange(len(values))]


#: Up to this many Morse sets (+ the sink), reachability is found by one breadth-first
#: search per set (C code, cost ~ the part of the graph that reaches the set); beyond it,
#: by the Kahn pass over the condensation (one pass, but numpy per level).
MAX_SEARCHES = 64


def _csgraph(indices: np.ndarray, indptr: np.ndarray, n: int) -> sp.csr_matrix:
    """A CSR matrix on these arrays that ``scipy.sparse.csgraph`` takes without a copy.

    csgraph converts any other data type to float64 (8 bytes an edge, on every call); its
    traversals never read the values, so a broadcast 1.0 stands in for them.
    """
    ones = np.broadcast_to(np.float64(1.0), indices.shape)
    return sp.csr_matrix((ones, indices, indptr), shape=(n, n), copy=False)


def _reach_by_search(
    adjacency: sp.csr_matrix,
    escaping: np.ndarray,
    comp: np.ndarray,
    n_comp: int,
    morse_comp: np.ndarray,
) -> np.ndarray:
    """Reach bitsets (bit i: Morse set ``morse_comp[i]``, bit G: the sink) by graph search.

    One breadth-first search per Morse set on the transposed cell graph, started from any
    one of its cells: a Morse set is strongly connected, so the cells that reach that cell
    are exactly the cells that reach the set. The sink is a virtual last node whose
    predecessors are the escaping cells. Same result as :func:`_reverse_topological_reach`.
    """
    n = adjacency.shape[0]
    g = len(morse_comp)
    pred = adjacency.T.tocsr()
    esc = np.flatnonzero(escaping).astype(pred.indices.dtype)
    indptr = np.r_[pred.indptr, pred.indptr[-1] + len(esc)]
    # Appending the sink's row copies every edge: only when the sink has predecessors.
    indices = np.concatenate([pred.indices, esc]) if len(esc) else pred.indices
    pred = _csgraph(indices, indptr, n + 1)
    one_cell = np.empty(n_comp, dtype=np.int64)
    one_cell[comp] = np.arange(n)
    # Bits per cell while searching (one store per visit); one cell then stands for its
    # component, all of whose cells reach the same sets.
    per_cell = np.zeros((n + 1, (g + 1 + 63) // 64), dtype=np.uint64)
    for bit, start in enumerate([*one_cell[morse_comp].tolist(), n]):
        cells = breadth_first_order(pred, start, directed=True, return_predecessors=False)
        word = per_cell[:, bit // 64]  # a view: the update lands in per_cell
        word[cells] |= np.uint64(1) << np.uint64(bit % 64)
    return per_cell[one_cell]


def _reverse_topological_reach(
    adjacency: sp.csr_matrix, comp: np.ndarray, n_comp: int, seeds: np.ndarray
) -> np.ndarray:
    """OR the seed bitsets of components backwards along the condensation, sinks first.

    Kahn's algorithm by levels on the condensation, walked through the transposed *cell*
    graph: a component is final once every edge leaving it has been visited, and each cell
    edge is visited once, when its target's component is final. O(V + E) plus a small
    constant per level.
    """
    n = adjacency.shape[0]
    src_comp = comp[np.repeat(np.arange(n), np.diff(adjacency.indptr))]
    leaving = src_comp != comp[adjacency.indices]
    outdeg = np.bincount(src_comp[leaving], minlength=n_comp)
    pred = adjacency.T.tocsr()  # pred[v] = the cells u with an edge u -> v
    order = np.argsort(comp, kind="stable")
    comp_ptr = np.zeros(n_comp + 1, dtype=np.int64)
    np.cumsum(np.bincount(comp, minlength=n_comp), out=comp_ptr[1:])

    reach = seeds.copy()
    flat = reach[:, 0] if reach.shape[1] == 1 else reach  # 1-D ufunc.at is much faster
    scratch = np.empty(n_comp, dtype=np.int64)
    frontier = np.flatnonzero(outdeg == 0)
    levels = 0
    while frontier.size:
        levels += 1
        cells, per_comp = _gather(comp_ptr, order, frontier)
        preds, per_cell = _gather(pred.indptr, pred.indices, cells)
        target = np.repeat(np.repeat(frontier, per_comp), per_cell)
        source = comp[preds]
        keep = source != target
        source, target = source[keep], target[keep]
        if source.size == 0:
            break
        np.bitwise_or.at(flat, source, flat[target])
        np.subtract.at(outdeg, source, 1)
        frontier = _unique_unsorted(source[outdeg[source] == 0], scratch)
    if reach.shape[1] == 1:
        reach[:, 0] = flat
    return reach


def morse_decomposition(graph: CellGraph, grid: Grid) -> MorseDecomposition:
    """Morse sets, their reachability and the Morse graph of a cell graph."""
    adj = graph.adjacency
    ids, n_cells = graph.cell_ids, grid.n_cells if graph.cell_ids is not None else None
    if adj.shape[0] == 0:
        empty = np.zeros(0, dtype=np.int64)
        return MorseDecomposition(
            empty,
            empty,
            np.zeros((0, 1), np.uint64),
            np.zeros(1, np.int64),
            nx.DiGraph(),
            ids,
            n_cells,
        )
    n_comp, comp = connected_components(
        _csgraph(adj.indices, adj.indptr, adj.shape[0]), directed=True, connection="strong"
    )
    comp = comp.astype(np.int64)  # scipy returns int32
    sizes = np.bincount(comp, minlength=n_comp)
    self_loop = np.bincount(comp, weights=(adj.diagonal() > 0), minlength=n_comp) > 0
    recurrent = (sizes > 1) | self_loop

    morse_comp = np.flatnonzero(recurrent)
    g = len(morse_comp)
    words = (g + 1 + 63) // 64
    seeds = np.zeros((n_comp, words), dtype=np.uint64)
    bits = np.arange(g)
    np.bitwise_or.at(seeds, (morse_comp, bits // 64), np.uint64(1) << (bits % 64).astype(np.uint64))
    sink_word, sink_mask = g // 64, np.uint64(1) << np.uint64(g % 64)
    seeds[np.unique(comp[graph.escaping]), sink_word] |= sink_mask
    if kernels.available(adj.nnz):
        reach = kernels.condensation_reach(adj.indptr, adj.indices, comp, seeds)
    elif g + 1 <= MAX_SEARCHES:
        reach = _reach_by_search(adj, graph.escaping, comp, n_comp, morse_comp)
    else:
        reach = _reverse_topological_reach(adj, comp, n_comp, seeds)

    # Number Morse sets topologically: a set reaches strictly more sets than any it reaches.
    n_reached = np.unpackbits(reach[morse_comp].view(np.uint8), axis=1).sum(axis=1)
    order = np.lexsort((morse_comp, -n_reached.astype(np.int64)))
    morse_comp = morse_comp[order]
    node_bit = np.r_[order, g].astype(np.int64)  # bit of node i; the sink's bit last

    morse_graph = _morse_graph(grid, comp, morse_comp, reach, node_bit, ids)
    return MorseDecomposition(comp, morse_comp, reach, node_bit, morse_graph, ids, n_cells)


def _unpack(rows: np.ndarray, n_bits: int) -> np.ndarray:
    """Bitset rows (n, W) as booleans (n, n_bits)."""
    return np.unpackbits(rows.view(np.uint8), axis=1, bitorder="little")[:, :n_bits].astype(bool)


def _morse_graph(grid, comp, morse_comp, reach, node_bit, cell_ids=None) -> nx.DiGraph:
    """The Morse graph: node attributes from the cells, edges the transitive reduction.

    With ``R[i, j]`` = "Morse set i reaches j" (i ≠ j), the edge i → j is kept iff no k
    with ``R[i, k]`` has ``R[k, j]``: one boolean matrix product, no per-pair Python.
    """
    g = len(morse_comp)
    mg = nx.DiGraph()
    if g == 0:
        return mg
    # Reach among Morse sets (and the sink), in node order.
    bits = _unpack(reach[morse_comp], g + 1)[:, node_bit]  # (g, g + 1)
    reaches_sink = bits[:, g]
    r = bits[:, :g].copy()
    np.fill_diagonal(r, False)
    ri = r.astype(np.float32)
    covered = (ri @ ri) > 0  # i reaches j through some other Morse set
    direct = r & ~covered
    attractor = ~r.any(axis=1) & ~reaches_sink

    node_of_comp = np.full(comp.max() + 1, -1, dtype=np.int64)
    node_of_comp[morse_comp] = np.arange(g)
    node = node_of_comp[comp]
    cells = np.flatnonzero(node >= 0)
    cells = cells[np.argsort(node[cells], kind="stable")]
    starts = np.searchsorted(node[cells], np.arange(g))
    if cell_ids is not None:  # nodes of a pruned graph -> grid cells (order kept: ids sorted)
        cells = np.asarray(cell_ids, dtype=np.int64)[cells]
    lo, hi = grid.cell_box(cells)
    lo_n = np.minimum.reduceat(lo, starts, axis=0)
    hi_n = np.maximum.reduceat(hi, starts, axis=0)
    sizes = np.diff(np.r_[starts, len(cells)])
    for i in range(g):
        mg.add_node(
            i,
            cells=cells[starts[i] : starts[i] + sizes[i]],
            size=int(sizes[i]),
            reaches_sink=bool(reaches_sink[i]),
            attractor=bool(attractor[i]),
            lower=lo_n[i].tolist(),
            upper=hi_n[i].tolist(),
        )
    mg.add_edges_from((int(a), int(b)) for a, b in zip(*np.nonzero(direct), strict=True))
    return mg
