"""Engine on closed-form systems whose Morse graphs are known."""

import sys

import networkx as nx
import numpy as np
import pytest

from rl_roa import BoxImages, Grid, GridTooLargeError, TrueMap, analyze
from tests.systems import bistable, rotation, spiral


@pytest.fixture(scope="module")
def bistable_result():
    return analyze(bistable, Grid([-2, -2], [2, 2], (64, 64)))


def test_bistable_two_attractors_and_a_saddle(bistable_result):
    res = bistable_result
    assert res.n_morse == 3
    assert len(res.attractors) == 2
    right = res.node_containing([1.0, 0.0])
    left = res.node_containing([-1.0, 0.0])
    saddle = res.node_containing([0.0, 0.0])
    assert {right, left} == set(res.attractors)
    assert saddle is not None and saddle not in res.attractors
    # The saddle precedes both attractors in the Morse graph.
    assert set(res.morse_graph.successors(saddle)) == {left, right}
    assert nx.is_directed_acyclic_graph(res.morse_graph)


def test_bistable_roa_is_the_half_plane(bistable_result):
    res = bistable_result
    grid = res.grid
    right = res.node_containing([1.0, 0.0])
    centers = grid.cell_centers()
    in_roa = res.labels == right
    # Every cell of the RoA lies in x > 0 and it misses at most one column of x > 0.
    assert np.all(centers[in_roa, 0] > 0)
    half = centers[:, 0] > 0
    assert np.count_nonzero(half & ~in_roa) <= grid.shape[1]
    assert res.coverage(right) == pytest.approx(0.5, abs=1 / grid.shape[0])


def test_spiral_single_attractor_covers_x():
    res = analyze(spiral, Grid([-2, -2], [2, 2], (64, 64)))
    assert len(res.attractors) == 1
    (a,) = res.attractors
    assert res.node_containing([0.0, 0.0]) == a
    assert res.coverage(a) >= 0.95


def test_periodic_rotation_wraps_around_theta():
    grid = Grid([-np.pi, -1], [np.pi, 1], (32, 32), periodic=[True, False])
    res = analyze(rotation, grid)
    assert res.n_morse == 1
    (node,) = res.morse_graph.nodes
    cells = res.morse_set_cells(node)
    theta_index = grid.flat_to_multi(cells)[:, 0]
    assert set(theta_index.tolist()) == set(range(32))  # all the way round
    assert res.coverage(node) == 1.0


def test_strict_rule_never_larger_than_downset(bistable_result):
    strict = analyze(bistable, bistable_result.grid, rule="strict")
    for a in strict.attractors:
        assert np.all(bistable_result.labels[strict.labels == a] == a)


def test_under_strict_is_the_strict_analysis_of_the_same_graph(bistable_result):
    relabelled = bistable_result.under_strict()
    direct = analyze(bistable, bistable_result.grid, rule="strict")
    assert relabelled.rule == "strict" and relabelled is not bistable_result
    np.testing.assert_array_equal(relabelled.labels, direct.labels)
    assert relabelled.under_strict() is relabelled
    # Without the decomposition, or on an adaptive result, there is nothing to relabel.
    grid = Grid([-2, -2], [2, 2], (16, 16))
    assert analyze(bistable, grid, keep=False).under_strict() is None
    assert analyze(bistable, grid, subdivide=(6, 8)).under_strict() is None


def test_bistable_roas_hold_no_other_morse_set(bistable_result):
    # The saddle reaches both attractors: it is in neither RoA (strict gives 0 by rule).
    for a in bistable_result.attractors:
        assert bistable_result.recurrent_share(a) == 0.0
    with pytest.raises(ValueError, match="no Morse node"):
        bistable_result.recurrent_share(99)


def test_escape_to_sink_is_conservative():
    # An unstable linear map pushes everything out of X: no attractor reaches into X.
    grid = Grid([-1, -1], [1, 1], (16, 16))
    res = analyze(lambda x: 2.0 * x, grid)
    assert res.attractors == []
    assert np.all(res.labels == -1)
    # The origin is a repeller: every Morse set (the one holding it, and sets made by
    # images touching their own cell) reaches the sink.
    assert res.node_containing([0.0, 0.0]) is not None
    assert all(res.morse_graph.nodes(data="reaches_sink")[n] for n in res.morse_graph)


def test_nan_images_go_to_the_sink():
    grid = Grid([-2, -2], [2, 2], (16, 16))

    def step(x):
        y = 0.5 * x
        y[x[:, 0] > 1.5] = np.nan
        return y

    res = analyze(step, grid)
    assert res.cells.escaping.any()
    centers = grid.cell_centers()
    assert np.all(res.labels[centers[:, 0] > 1.5] == -1)
    assert np.all(res.labels[centers[:, 0] < 1.0] >= 0)


def test_wrong_map_output_shape_is_a_clear_error():
    grid = Grid([-1, -1], [1, 1], (8, 8))
    with pytest.raises(ValueError, match=r"\(N, M\)"):
        analyze(lambda x: x[:, :1], grid)


def test_grid_over_memory_limit_states_the_estimate():
    grid = Grid([-1, -1], [1, 1], (1024, 1024))
    with pytest.raises(GridTooLargeError, match="GiB"):
        analyze(lambda x: x, grid, memory_limit=1000)


def test_bad_options_are_rejected():
    grid = Grid([-1, -1], [1, 1], (8, 8))
    with pytest.raises(ValueError, match="rule"):
        analyze(lambda x: 0.5 * x, grid, rule="loose")
    with pytest.raises(ValueError, match="escape"):
        analyze(lambda x: 0.5 * x, grid, escape="maybe")
    with pytest.raises(TypeError):
        analyze(42, grid)
    with pytest.raises(ValueError, match="padding"):
        TrueMap(lambda x: x, padding=-1)


def test_vertices_are_shared_between_cells():
    grid = Grid([-1, -1], [1, 1], (32, 32))
    calls = []

    def step(x):
        calls.append(len(x))
        return 0.5 * x

    res = analyze(step, grid)
    assert sum(calls) == grid.n_vertices + grid.n_cells == 33 * 33 + 32 * 32
    assert res.evaluations == sum(calls)


def test_more_than_64_morse_sets():
    # Identity map: every cell's image is itself and its touching neighbours -> one big SCC;
    # a map that fixes isolated points instead gives many Morse sets. Use a contraction to
    # the centres of a 9x9 lattice of cells.
    grid = Grid([0, 0], [9, 9], (16, 16))

    class Lattice:
        def cell_images(self, grid, *, show_progress=False):
            # Each cell maps onto itself only if its multi-index is even in both dims,
            # else onto the cell below-left: many isolated recurrent cells.
            lo, hi = grid.cell_box(np.arange(grid.n_cells))
            w = grid.width
            multi = grid.flat_to_multi(np.arange(grid.n_cells))
            even = np.all(multi % 2 == 0, axis=1)
            shift = np.where(even[:, None], 0.0, -w * (multi % 2))
            c = (lo + hi) / 2 + shift
            box_lo, box_hi = c - 0.1 * w, c + 0.1 * w
            return BoxImages(box_lo[:, None], box_hi[:, None], np.zeros(grid.n_cells, bool), 0)

    res = analyze(Lattice(), grid)
    assert res.n_morse == 64
    assert len(res.attractors) == 64
    assert np.all(res.labels >= 0)
    assert all(res.coverage(a) == 4 / 256 for a in res.attractors)


def test_engine_imports_without_sb3():
    import subprocess

    code = (
        "import sys; import rl_roa, rl_roa.analysis, rl_roa.maps, rl_roa.morse, rl_roa.roa;"
        "import rl_roa.refine, rl_roa.settings, rl_roa.certify, rl_roa.report;"
        "bad = [m for m in sys.modules if m.startswith(('stable_baselines3', 'rl_roa.envs',"
        " 'rl_roa.callbacks'))]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_short_tau_warns_with_the_displacement():
    grid = Grid([-2, -2], [2, 2], (64, 64))
    with pytest.warns(UserWarning, match="cells"):
        res = analyze(lambda x: 0.99 * x, grid)
    assert res.metadata["median_displacement_cells"] < 2


def test_too_wide_images_go_to_the_sink_and_stay_undecided():
    grid = Grid([-2, -2], [2, 2], (32, 32))

    class Blurry:
        """Contracts to the origin, but the image of cells with x > 1 spans half of X."""

        def cell_images(self, grid, *, show_progress=False):
            c = grid.cell_centers()
            lo, hi = 0.5 * c - 0.01, 0.5 * c + 0.01
            wide = c[:, 0] > 1
            lo[wide], hi[wide] = [-2, -2], [0, 0]
            return BoxImages(lo[:, None], hi[:, None], np.zeros(grid.n_cells, bool), 0)

    res = analyze(Blurry(), grid, max_image_cells=100)
    centers = grid.cell_centers()
    assert res.metadata["too_wide_cells"] == np.count_nonzero(centers[:, 0] > 1)
    assert np.all(res.labels[centers[:, 0] > 1] == -1)
    assert np.all(res.labels[np.abs(centers).max(axis=1) < 0.9] >= 0)


@pytest.mark.parametrize("seed", range(5))
def test_both_reach_algorithms_agree_on_random_graphs(seed):
    """The per-set graph search and the Kahn pass give identical reach bitsets."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from rl_roa.morse import _reach_by_search, _reverse_topological_reach

    rng = np.random.default_rng(seed)
    n = 400
    rows = rng.integers(0, n, 900)
    cols = np.clip(rows + rng.integers(-3, 8, 900), 0, n - 1)  # mostly forward, some cycles
    adj = sp.csr_matrix((np.ones(900, dtype=np.int8), (rows, cols)), shape=(n, n))
    escaping = rng.random(n) < 0.02
    n_comp, comp = connected_components(adj, directed=True, connection="strong")
    comp = comp.astype(np.int64)
    sizes = np.bincount(comp, minlength=n_comp)
    loops = np.bincount(comp, weights=adj.diagonal() > 0, minlength=n_comp) > 0
    morse = np.flatnonzero((sizes > 1) | loops)
    g = len(morse)
    assert g > 3
    seeds = np.zeros((n_comp, (g + 64) // 64), dtype=np.uint64)
    for bit, c in enumerate(morse):
        seeds[c, bit // 64] |= np.uint64(1) << np.uint64(bit % 64)
    seeds[np.unique(comp[escaping]), g // 64] |= np.uint64(1) << np.uint64(g % 64)
    a = _reverse_topological_reach(adj, comp, n_comp, seeds)
    b = _reach_by_search(adj, escaping, comp, n_comp, morse)
    assert np.array_equal(a, b)


def test_padding_does_not_push_a_boundary_attractor_out_of_x():
    # Everything flows to the right edge x = 1 (a speed limit, say) and stays there.
    grid = Grid([0, -1], [1, 1], (16, 16))

    def step(x):
        return np.stack([np.minimum(1.0, x[:, 0] + 0.5), 0.3 * x[:, 1]], axis=1)

    res = analyze(step, grid, padding=1.0)
    assert len(res.attractors) == 1
    (a,) = res.attractors
    assert res.morse_graph.nodes[a]["upper"][0] == 1.0
    assert res.coverage(a) == 1.0


def test_a_cycle_through_the_goal_is_not_the_goal_attractor():
    from rl_roa.refine import goal_attractor

    grid = Grid([-np.pi, -1], [np.pi, 1], (32, 32), periodic=[True, False])
    res = analyze(rotation, grid)
    (node,) = res.attractors
    assert goal_attractor(res, [0.0, 0.0]) == node  # it passes through the goal point
    assert goal_attractor(res, [0.0, 0.0], [0.1, 0.1]) is None  # but never stays there
    # A spiral's attractor does lie in a small goal box.
    spiral_res = analyze(spiral, Grid([-2, -2], [2, 2], (64, 64)))
    assert goal_attractor(spiral_res, [0.0, 0.0], [0.05, 0.05]) in spiral_res.attractors
