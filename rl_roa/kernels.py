"""Compiled kernels for the two graph loops numpy cannot express in one pass (optional numba).

- :func:`box_cover` — the cells meeting each box, written straight into CSR order (the numpy
  path sorts the boxes by shape, fills blocks and permutes the rows back).
- :func:`condensation_reach` — per strongly connected component, the bitset of seeds it
  reaches: one depth-first pass over the condensation on the *forward* graph, O(V + E·W),
  where the numpy path walks the transposed graph once per Morse set.

Both give exactly what the numpy reference does (``Grid.boxes_to_cells`` and
``rl_roa.morse.morse_decomposition`` without them; ``tests/test_kernels.py`` compares the two).
They are used only when numba is importable and the graph has at least
:data:`MIN_PAIRS` box-cell pairs, so small analyses never pay numba's import and compile
time; numba is imported on first use.
"""

from __future__ import annotations

import importlib.util
from functools import cache

import numpy as np

__all__ = ["MIN_PAIRS", "available", "box_cover", "compile_kernels", "condensation_reach"]

#: Graphs with fewer box-cell pairs stay on the numpy path.
MIN_PAIRS = 2**16

#: Set False to force the numpy path (tests compare the two).
ENABLED = importlib.util.find_spec("numba") is not None


def available(pairs: int) -> bool:
    """Whether the compiled kernels run for a graph of this many box-cell pairs."""
    return ENABLED and pairs >= MIN_PAIRS


def compile_kernels() -> bool:
    """Import numba and compile (or load from its cache) the kernels now; False without numba.

    For timings that must not include the first call's compilation (benchmarks).
    """
    if not ENABLED:
        return False
    cover, reach = _compiled()
    cover(*_tiny_cover_args())
    reach(*_tiny_reach_args())
    return True


@cache
def _compiled():
    import numba

    @numba.njit(cache=True, nogil=True)
    def cover(first, count, indptr, shape, strides, periodic, cells):
        n_box, m = count.shape
        idx = np.zeros(m, dtype=np.int64)
        for b in range(n_box):
            pos = indptr[b]
            if indptr[b + 1] == pos:
                continue
            idx[:] = 0
            while True:
                flat = 0
                for d in range(m):
                    j = first[b, d] + idx[d]
                    if periodic[d] and j >= shape[d]:
                        j -= shape[d]
                    flat += j * strides[d]
                cells[pos] = flat
                pos += 1
                d = m - 1  # C order: the last dimension runs fastest
                while d >= 0:
                    idx[d] += 1
                    if idx[d] < count[b, d]:
                        break
                    idx[d] = 0
                    d -= 1
                if d < 0:
                    break

    @numba.njit(cache=True, nogil=True)
    def reach(indptr, indices, comp, comp_ptr, members, reach):
        n_comp, words = reach.shape
        state = np.zeros(n_comp, dtype=np.int8)  # 0 unseen, 1 on the stack, 2 final
        stack = np.empty(n_comp, dtype=np.int64)
        pos = np.empty(n_comp, dtype=np.int64)  # member being scanned, per frame
        edge = np.empty(n_comp, dtype=np.int64)  # next edge of that member
        for root in range(n_comp):
            if state[root]:
                continue
            top = 0
            stack[0] = root
            pos[0] = comp_ptr[root]
            edge[0] = indptr[members[pos[0]]]
            state[root] = 1
            while top >= 0:
                c = stack[top]
                pushed = False
                while not pushed:
                    cell = members[pos[top]]
                    if edge[top] < indptr[cell + 1]:
                        t = comp[indices[edge[top]]]
                        edge[top] += 1
                        if t == c:
                            continue
                        if state[t] == 2:
                            for w in range(words):
                                reach[c, w] |= reach[t, w]
                        else:  # unseen: a component on the stack reaching c would be c
                            top += 1
                            stack[top] = t
                            pos[top] = comp_ptr[t]
                            edge[top] = indptr[members[pos[top]]]
                            state[t] = 1
                            pushed = True
                    else:
                        pos[top] += 1
                        if pos[top] == comp_ptr[c + 1]:
                            break
                        edge[top] = indptr[members[pos[top]]]
                if pushed:
                    continue
                state[c] = 2
                top -= 1
                if top >= 0:
                    parent = stack[top]
                    for w in range(words):
                        reach[parent, w] |= reach[c, w]

    return cover, reach


def _tiny_cover_args():
    """One box of one cell, int32 cells (the usual grid index type)."""
    one = np.ones((1, 1), dtype=np.int64)
    return (
        one - 1,
        one,
        np.array([0, 1]),
        np.array([1]),
        np.array([1]),
        np.array([False]),
        np.empty(1, dtype=np.int32),
    )


def _tiny_reach_args():
    """One cell without edges, int32 edge indices (scipy's CSR index type)."""
    zero = np.zeros(1, dtype=np.int64)
    indptr, comp_ptr = np.zeros(2, dtype=np.int64), np.array([0, 1])
    return indptr, np.zeros(0, dtype=np.int32), zero, comp_ptr, zero, np.zeros((1, 1), np.uint64)


def box_cover(grid_shape, strides, periodic, first, count, indptr, dtype=np.int64) -> np.ndarray:
    """Flat indices of the cells meeting each box, box after box, in C order within a box.

    ``first`` (already wrapped into ``[0, n)`` along periodic dimensions) and ``count`` per
    box and dimension, ``indptr`` their CSR row pointer (``cumsum`` of the products of
    ``count``): the cells of :meth:`rl_roa.Grid.boxes_to_cells`, in its order.
    """
    cover, _ = _compiled()
    cells = np.empty(int(indptr[-1]), dtype=dtype)
    cover(
        np.ascontiguousarray(first, dtype=np.int64),
        np.ascontiguousarray(count, dtype=np.int64),
        np.ascontiguousarray(indptr, dtype=np.int64),
        np.asarray(grid_shape, dtype=np.int64),
        np.asarray(strides, dtype=np.int64),
        np.asarray(periodic, dtype=np.bool_),
        cells,
    )
    return cells


def condensation_reach(
    indptr: np.ndarray, indices: np.ndarray, comp: np.ndarray, seeds: np.ndarray
) -> np.ndarray:
    """OR of the seed bitsets of every component a component reaches (itself included).

    Parameters
    ----------
    indptr, indices : ndarray
        The cell graph in CSR form (forward edges).
    comp : ndarray of int, shape (n,)
        Strongly connected component of every cell.
    seeds : ndarray of uint64, shape (n_comp, W)

    Returns
    -------
    ndarray of uint64, shape (n_comp, W)
    """
    _, reach = _compiled()
    n_comp = seeds.shape[0]
    comp = np.ascontiguousarray(comp, dtype=np.int64)
    members = np.argsort(comp, kind="stable")
    comp_ptr = np.zeros(n_comp + 1, dtype=np.int64)
    np.cumsum(np.bincount(comp, minlength=n_comp), out=comp_ptr[1:])
    out = np.ascontiguousarray(seeds, dtype=np.uint64).copy()
    reach(np.asarray(indptr, dtype=np.int64), indices, comp, comp_ptr, members, out)
    return out
