"""Cross-check of the Morse decomposition against cmgdb on the same grid and box map.

cmgdb gets a batch rect function that computes exactly our ``TrueMap`` box (corners and
centre, lifted along θ, one-cell padding), so any difference is in the cell graph, the SCCs
or the Morse graph, not in the map. cmgdb drops the part of an image that leaves X, so we
compare with ``escape="ignore"``; the sink only adds edges out of cells, so
``escape="conservative"`` must give the same Morse graph too (checked below).

Known difference, tolerated (``check_cell_graphs_agree_up_to_ties``): cmgdb counts a box
face within ~1e-15·(upper − lower) of a grid line as touching it (and places its grid lines
at ``lower·(1 − i/n) + upper·i/n``), while ``rl_roa.Grid.box_index_ranges`` compares
exactly. A face that lies on a grid line up to rounding then touches the cell beyond it in
cmgdb and not in rl-roa: an equilibrium on a grid vertex with integer padding, where lifting
the corner images (``c + (v − c)``) moves the face off the line by an ulp. The
"pendulum-local" case (the pendulum with the control re-evaluated at every RK4 stage, upright
equilibrium on a vertex) has 4 such edges at 2^12. Once the engine counts near-touching
faces as touching (``rl_roa.grid.TOUCH_TOL``), the cell graphs must agree exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from rl_roa.envs import closed_loop_map, default_grid

import rl_roa.grid
from rl_roa import Grid, TrueMap, analyze
from rl_roa.cmgdb import corner_centre_rect_map, morse_set_cells, uniform_model
from rl_roa.morse import cell_graph, morse_decomposition
from rl_roa.result import AnalysisResult
from tests.systems import (
    BISTABLE_LOWER,
    BISTABLE_UPPER,
    bistable,
    local_pendulum_lqr_map,
    pendulum_grid,
)

CMGDB = pytest.importorskip("CMGDB")

PADDING = 1.0  # cells
# cmgdb covers every image box in full: no cap sending wide images to the sink.
AS_CMGDB = {"max_image_cells": None}
TIE_TOL = 1e-9  # cell widths: closer than this to touching counts as a rounding tie

CASES = [
    ("bistable", 12),
    ("bistable", 13),
    ("pendulum", 12),
    ("pendulum", 14),
    ("pendulum-local", 12),
]


@dataclass
class Run:
    name: str
    subdiv: int
    grid: Grid
    ours: AnalysisResult
    morse_graph: object  # CMGDB.MorseGraph
    map_graph: object  # CMGDB.MapGraph
    rects: np.ndarray  # rectangles cmgdb asked for, (n, 2M)
    images: np.ndarray  # what our rect function returned for them, (n, 2M)


def _system(name: str, subdiv: int):
    if name == "bistable":
        return bistable, Grid.from_subdiv(BISTABLE_LOWER, BISTABLE_UPPER, subdiv)
    if name == "pendulum-local":
        return local_pendulum_lqr_map(tau=1.0), pendulum_grid(subdiv)
    step = closed_loop_map("rl_roa/Pendulum-v0", "lqr", tau=1.0)
    return step, default_grid("rl_roa/Pendulum-v0", subdiv=subdiv)


def _run(name: str, subdiv: int) -> Run:
    step, grid = _system(name, subdiv)
    ours = analyze(TrueMap(step, padding=PADDING), grid, escape="ignore", **AS_CMGDB)

    rect_map = corner_centre_rect_map(step, grid, PADDING, snap=True)
    seen_rects, seen_images, memo = [], [], {}

    def recording(rects):
        # cache_map_graph=True makes cmgdb ask for the same rectangles twice: answer the
        # second time from memory (same boxes, half the test time).
        rects = np.ascontiguousarray(rects, dtype=np.float64)
        key = rects.tobytes()
        if key not in memo:
            memo[key] = rect_map(rects)
            seen_rects.append(rects.copy())
            seen_images.append(memo[key])
        return memo[key]

    model = uniform_model(grid, recording)
    morse_graph, map_graph = CMGDB.ComputeMorseGraph(model, cache_map_graph=True)
    return Run(
        name,
        subdiv,
        grid,
        ours,
        morse_graph,
        map_graph,
        np.vstack(seen_rects),
        np.vstack(seen_images),
    )


def _key(cells) -> frozenset:
    return frozenset(np.asarray(cells).tolist())


def _cmgdb_cell_of_vertex(run: Run) -> np.ndarray:
    """Our flat cell index of every cmgdb grid vertex (cmgdb numbers them in tree order)."""
    boxes = np.array(
        [run.morse_graph.phase_space_box(v) for v in range(run.map_graph.num_vertices())]
    )
    m = run.grid.ndim
    return run.grid.point_to_cell(0.5 * (boxes[:, :m] + boxes[:, m:]))


def _our_morse_graph(run: Run) -> nx.DiGraph:
    mg = run.ours.morse_graph
    return nx.relabel_nodes(mg, {n: _key(c) for n, c in mg.nodes(data="cells")})


def _cmgdb_morse_graph(run: Run) -> nx.DiGraph:
    sets = morse_set_cells(run.grid, run.morse_graph)
    g = nx.DiGraph()
    g.add_nodes_from(_key(c) for c in sets)
    g.add_edges_from((_key(sets[u]), _key(sets[v])) for u, v in run.morse_graph.edges())
    return g


def check_same_uniform_grid(run: Run):
    # cmgdb's Model(k, k, k, ...) is uniform and bisects like Grid.from_subdiv.
    m = run.grid.ndim
    widths = run.rects[:, m:] - run.rects[:, :m]
    np.testing.assert_allclose(widths, np.broadcast_to(run.grid.width, widths.shape), rtol=1e-12)
    cells = run.grid.point_to_cell(0.5 * (run.rects[:, :m] + run.rects[:, m:]))
    assert run.map_graph.num_vertices() == run.grid.n_cells
    assert np.array_equal(np.unique(cells), np.arange(run.grid.n_cells))


def check_same_box_map(run: Run):
    # Our rect function for cmgdb reproduces TrueMap's boxes bit for bit.
    m = run.grid.ndim
    cells = run.grid.point_to_cell(0.5 * (run.rects[:, :m] + run.rects[:, m:]))
    assert np.array_equal(run.images[:, :m], run.ours.images.lo[cells, 0])
    assert np.array_equal(run.images[:, m:], run.ours.images.hi[cells, 0])


def check_same_morse_sets(run: Run):
    theirs = morse_set_cells(run.grid, run.morse_graph)
    ours = [c for _, c in run.ours.morse_graph.nodes(data="cells")]
    assert len(ours) == len(theirs) == run.morse_graph.num_vertices()
    assert sorted(map(len, ours)) == sorted(map(len, theirs))
    assert {_key(c) for c in ours} == {_key(c) for c in theirs}
    if run.name == "bistable":
        assert len(ours) == 3


def check_same_morse_graph_edges(run: Run):
    ours = nx.transitive_reduction(_our_morse_graph(run))
    theirs = nx.transitive_reduction(_cmgdb_morse_graph(run))
    assert set(ours.nodes) == set(theirs.nodes)
    assert set(ours.edges) == set(theirs.edges)


def check_attractors_are_cmgdb_minimal_nodes(run: Run):
    # Without the sink an attractor is a Morse set with no edge out in cmgdb's graph.
    theirs = _cmgdb_morse_graph(run)
    minimal = {n for n in theirs if theirs.out_degree(n) == 0}
    ours = {_key(d["cells"]) for _, d in run.ours.morse_graph.nodes(data=True) if d["attractor"]}
    assert ours == minimal
    if run.name.startswith("pendulum"):
        assert len(ours) == 3  # upright and the two tilted equilibria (DESIGN §5)


def check_conservative_escape_gives_the_same_morse_graph(run: Run):
    cells = cell_graph(run.grid, run.ours.images, escape="conservative", **AS_CMGDB)
    dec = morse_decomposition(cells, run.grid)
    a = nx.relabel_nodes(dec.graph, {n: _key(c) for n, c in dec.graph.nodes(data="cells")})
    b = _our_morse_graph(run)
    assert set(a.nodes) == set(b.nodes)
    assert set(a.edges) == set(b.edges)


def check_cell_graphs_agree_up_to_ties(run: Run):
    grid = run.grid
    cell_of = _cmgdb_cell_of_vertex(run)
    rows, cols = [], []
    for v in range(run.map_graph.num_vertices()):
        succ = np.asarray(run.map_graph.adjacencies(v), dtype=np.int64)
        rows.append(np.full(len(succ), cell_of[v]))
        cols.append(cell_of[succ])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    n = grid.n_cells
    theirs = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    theirs.data[:] = 1
    ours = run.ours.cells.adjacency[:n, :n]
    diff = (theirs != ours).tocoo()
    # Every difference must be a box that touches the cell up to rounding.
    lo = run.ours.images.lo[diff.row, 0]
    hi = run.ours.images.hi[diff.row, 0]
    c_lo, c_hi = grid.cell_box(diff.col)
    shift = np.where(grid.periodic, np.round((0.5 * (lo + hi) - c_lo) / grid.period), 0.0)
    c_lo, c_hi = c_lo + shift * grid.period, c_hi + shift * grid.period
    gap = np.maximum(c_lo - hi, lo - c_hi) / grid.width  # > 0 apart, < 0 overlapping
    closest = gap.max(axis=1) if len(gap) else np.zeros(0)
    worst = float(np.abs(closest).max()) if len(closest) else 0.0
    assert worst <= TIE_TOL, (
        f"{diff.nnz} cell edges differ, not only rounding ties (box-cell gap up to {worst:.3g} "
        "cell widths)"
    )
    assert diff.nnz <= 1e-3 * ours.nnz
    if hasattr(rl_roa.grid, "TOUCH_TOL"):  # the engine resolves ties like cmgdb
        assert diff.nnz == 0


CHECKS = [
    check_same_uniform_grid,
    check_same_box_map,
    check_same_morse_sets,
    check_same_morse_graph_edges,
    check_attractors_are_cmgdb_minimal_nodes,
    check_conservative_escape_gives_the_same_morse_graph,
    check_cell_graphs_agree_up_to_ties,
]


@pytest.mark.parametrize(("name", "subdiv"), CASES, ids=[f"{n}-2^{k}" for n, k in CASES])
def test_agrees_with_cmgdb(name: str, subdiv: int):
    # One test item per case, so that each case's maps are computed once (also under xdist);
    # every check runs and all failures are reported together.
    run = _run(name, subdiv)
    failures = []
    for check in CHECKS:
        try:
            check(run)
        except AssertionError as exc:
            failures.append(f"{check.__name__}: {exc}")
    assert not failures, "\n".join(failures)
