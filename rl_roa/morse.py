"""The cell graph of a box map, its recurrent components and the Morse graph.

Everything on cells is numpy and ``scipy.sparse.csgraph``; only the Morse graph itself (a
handful of nodes) is a ``networkx.DiGraph``.

Steps (DESIGN §1.5):

1. :func:`cell_graph` — CSR adjacency on cells plus one *sink* node ("escapes X").
2. :func:`morse_decomposition` — strongly connected components; the recurrent ones (more
   than one cell, or a self-loop) are the Morse sets. The condensation is formed by sparse
   products with the component indicator, and one pass over it in reverse topological order
   gives, for every component, the bitset of Morse sets (and the sink) it can reach.
3. The Morse graph is the transitive reduction of reachability among Morse sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from rl_roa.grid import Grid, GridTooLargeError
from rl_roa.maps import BoxImages

__all__ = ["CellGraph", "MorseDecomposition", "cell_graph", "morse_decomposition"]

ESCAPE_RULES = ("conservative", "ignore")


@dataclass
class CellGraph:
    """Directed graph on the cells of a grid and one sink node (index ``n_cells``).

    Attributes
    ----------
    adjacency : scipy.sparse.csr_matrix, shape (n_cells + 1, n_cells + 1)
        ``adjacency[i, j] != 0`` iff cell j meets the image of cell i.
    escaping : ndarray of bool, shape (n_cells,)
        Cells with an edge to the sink.
    """

    adjacency: sp.csr_matrix
    escaping: np.ndarray

    @property
    def sink(self) -> int:
        """Index of the sink node."""
        return self.adjacency.shape[0] - 1

    @property
    def n_edges(self) -> int:
        """Number of edges (duplicates merged)."""
        return int(self.adjacency.nnz)


def cell_graph(
    grid: Grid,
    images: BoxImages,
    *,
    escape: str = "conservative",
    chunk_pairs: int = 2**23,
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
    chunk_pairs : int
        Box-cell pairs produced at a time (bounds the temporaries).
    """
    if escape not in ESCAPE_RULES:
        raise ValueError(f"escape must be one of {ESCAPE_RULES}, got {escape!r}")
    n = grid.n_cells
    lo = images.lo.reshape(-1, grid.ndim)
    hi = images.hi.reshape(-1, grid.ndim)
    k = images.lo.shape[1]
    if images.lo.shape[0] != n:
        raise ValueError(f"images hold {images.lo.shape[0]} cells, the grid has {n}")
    _, count, escapes = grid.box_index_ranges(lo, hi)
    sizes = np.prod(count, axis=1)
    total = int(sizes.sum())
    est = total * 12 + n * 16
    if est > 2**34:
        raise GridTooLargeError(
            f"the cell graph would hold {total:,} edges (~{est / 2**30:.1f} GiB): "
            "the image boxes are too large for this grid (GP σ too big, or padding)"
        )
    rows_all, cols_all = [], []
    # Chunk boundaries so that each chunk holds at most chunk_pairs pairs.
    bounds = np.searchsorted(np.cumsum(sizes), np.arange(chunk_pairs, total, chunk_pairs))
    starts = np.unique(np.r_[0, bounds, len(lo)])
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        rows, cols, _ = grid.boxes_to_cells(lo[a:b], hi[a:b], max_pairs=max(total, 1))
        rows_all.append(((rows + a) // k).astype(np.int32 if n < 2**31 else np.int64))
        cols_all.append(cols.astype(rows_all[-1].dtype))
    box_escapes = escapes.reshape(n, k).any(axis=1)
    to_sink = images.invalid.copy()
    if escape == "conservative":
        to_sink |= box_escapes
    sink_rows = np.flatnonzero(to_sink)
    rows_all.append(sink_rows.astype(rows_all[0].dtype if rows_all else np.int64))
    cols_all.append(np.full(len(sink_rows), n, dtype=rows_all[-1].dtype))
    rows = np.concatenate(rows_all)
    cols = np.concatenate(cols_all)
    data = np.ones(len(rows), dtype=np.int8)
    adj = sp.csr_matrix((data, (rows, cols)), shape=(n + 1, n + 1))
    adj.sum_duplicates()
    adj.data[:] = 1
    return CellGraph(adj, to_sink)


@dataclass
class MorseDecomposition:
    """Recurrent components of a cell graph and what each component reaches.

    Attributes
    ----------
    component : ndarray of int64, shape (n_cells + 1,)
        Strongly connected component of every node (the sink included).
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
    """

    component: np.ndarray
    morse_components: np.ndarray
    reach: np.ndarray
    node_bit: np.ndarray
    graph: nx.DiGraph

    @property
    def n_morse(self) -> int:
        """Number of Morse sets G."""
        return len(self.morse_components)

    def cell_reach(self) -> np.ndarray:
        """Reach bitset of every cell (not the sink), shape (n_cells, W)."""
        return self.reach[self.component[:-1]]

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


def _reverse_topological_reach(cond: sp.csr_matrix, seeds: np.ndarray) -> np.ndarray:
    """OR the seed bitsets backwards along a DAG, sinks first (Kahn's algorithm by levels).

    ``cond`` is the condensation without self-loops; ``seeds`` (n, W) the own bits of each
    node. Each level is one vectorised step, so the cost is O(V + E) plus a small constant
    per level.
    """
    reach = seeds.copy()
    pred = cond.T.tocsr()  # pred[v] lists the u with u -> v
    outdeg = np.diff(cond.indptr).astype(np.int64)
    frontier = np.flatnonzero(outdeg == 0)
    while frontier.size:
        sub = pred[frontier].tocoo()
        if sub.nnz == 0:
            break
        src = frontier[sub.row]
        dst = sub.col.astype(np.int64)
        np.bitwise_or.at(reach, dst, reach[src])
        np.subtract.at(outdeg, dst, 1)
        cand = np.unique(dst)
        frontier = cand[outdeg[cand] == 0]
    return reach


def morse_decomposition(graph: CellGraph, grid: Grid) -> MorseDecomposition:
    """Morse sets, their reachability and the Morse graph of a cell graph."""
    adj = graph.adjacency
    n_nodes = adj.shape[0]
    sink = graph.sink
    n_comp, comp = connected_components(adj, directed=True, connection="strong")
    comp = comp.astype(np.int64)  # scipy returns int32
    sizes = np.bincount(comp, minlength=n_comp)
    self_loop = np.bincount(comp, weights=(adj.diagonal() > 0), minlength=n_comp) > 0
    recurrent = (sizes > 1) | self_loop
    recurrent[comp[sink]] = False

    # Condensation by sparse products with the indicator P (nodes x components).
    ind = sp.csr_matrix(
        (np.ones(n_nodes, dtype=np.int8), (np.arange(n_nodes), comp)), shape=(n_nodes, n_comp)
    )
    cond = (ind.T @ adj @ ind).tocsr()
    cond.setdiag(0)
    cond.eliminate_zeros()

    morse_comp = np.flatnonzero(recurrent)
    g = len(morse_comp)
    words = (g + 1 + 63) // 64
    seeds = np.zeros((n_comp, words), dtype=np.uint64)
    own = np.r_[morse_comp, comp[sink]]
    bits = np.arange(g + 1)
    np.bitwise_or.at(seeds, (own, bits // 64), np.uint64(1) << (bits % 64).astype(np.uint64))
    reach = _reverse_topological_reach(cond, seeds)

    # Number Morse sets topologically: a set reaches strictly more sets than any it reaches.
    n_reached = np.unpackbits(reach[morse_comp].view(np.uint8), axis=1).sum(axis=1)
    order = np.lexsort((morse_comp, -n_reached.astype(np.int64)))
    morse_comp = morse_comp[order]
    node_bit = np.r_[order, g].astype(np.int64)  # bit of node i; the sink's bit last

    morse_graph = _morse_graph(grid, comp, morse_comp, reach, node_bit)
    return MorseDecomposition(comp, morse_comp, reach, node_bit, morse_graph)


def _bits_of(row: np.ndarray, n_bits: int) -> np.ndarray:
    """Indices of the set bits of one bitset row."""
    flags = np.unpackbits(row.view(np.uint8), bitorder="little")[:n_bits]
    return np.flatnonzero(flags)


def _morse_graph(grid, comp, morse_comp, reach, node_bit) -> nx.DiGraph:
    g = len(morse_comp)
    node_of_bit = np.argsort(node_bit)
    cells_of = np.argsort(comp[:-1], kind="stable")
    bounds = np.searchsorted(comp[:-1][cells_of], np.r_[morse_comp, morse_comp + 1])
    mg = nx.DiGraph()
    for i, c in enumerate(morse_comp):
        cells = np.sort(cells_of[bounds[i] : bounds[g + i]])
        reached = node_of_bit[_bits_of(reach[c], g + 1)]
        lo, hi = grid.cell_box(cells)
        mg.add_node(
            i,
            cells=cells,
            size=len(cells),
            reaches_sink=bool(g in reached),
            attractor=bool(len(reached) == 1),  # only itself: no other set, no sink
            lower=lo.min(axis=0).tolist(),
            upper=hi.max(axis=0).tolist(),
        )
        mg.add_edges_from((i, int(j)) for j in reached if j != i and j < g)
    if g:
        reduced = nx.transitive_reduction(mg)
        reduced.add_nodes_from(mg.nodes(data=True))
        mg = reduced
    return mg
