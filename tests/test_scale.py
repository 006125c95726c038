"""Scale machinery: parent/child cell maps, prefix-sum box counts, sink pruning, adaptive
subdivision (issue 9), by property tests and small-grid cross-checks against the uniform,
unpruned engine."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rl_roa import Grid, TrueMap, analyze


@st.composite
def grid_pairs(draw, max_dim=3):
    """A coarse grid and a finer one of the same box."""
    m = draw(st.integers(1, max_dim))
    lower = np.array(draw(st.lists(st.floats(-10, 10), min_size=m, max_size=m)))
    span = np.array(draw(st.lists(st.floats(0.1, 10), min_size=m, max_size=m)))
    coarse = [draw(st.integers(0, 3)) for _ in range(m)]
    extra = [draw(st.integers(0, 2)) for _ in range(m)]
    periodic = draw(st.lists(st.booleans(), min_size=m, max_size=m))
    c = Grid(lower, lower + span, tuple(2**k for k in coarse), periodic)
    fine = tuple(2 ** (k + e) for k, e in zip(coarse, extra, strict=True))
    f = Grid(lower, lower + span, fine, periodic)
    return c, f


@settings(max_examples=60, deadline=None)
@given(grid_pairs())
def test_children_partition_the_fine_grid_and_lie_in_their_parent(pair):
    coarse, fine = pair
    kids = coarse.child_cells(np.arange(coarse.n_cells), fine)
    assert kids.shape == (coarse.n_cells, fine.n_cells // coarse.n_cells)
    assert np.array_equal(np.sort(kids.reshape(-1)), np.arange(fine.n_cells))
    parents = fine.parent_cells(kids.reshape(-1), coarse)
    assert np.array_equal(parents, np.repeat(np.arange(coarse.n_cells), kids.shape[1]))
    lo_c, hi_c = coarse.cell_box(parents)
    lo_f, hi_f = fine.cell_box(kids.reshape(-1))
    tol = 1e-9 * (1 + np.abs(fine.upper))
    assert np.all(lo_f >= lo_c - tol) and np.all(hi_f <= hi_c + tol)
    # The centre of a child is a point of its parent.
    assert np.array_equal(coarse.point_to_cell(fine.cell_centers(kids.reshape(-1))), parents)


def test_parent_child_reject_mismatched_grids():
    a = Grid([0, 0], [1, 1], (4, 4))
    with pytest.raises(ValueError, match="different boxes"):
        a.child_cells([0], Grid([0, 0], [2, 1], (8, 8)))
    with pytest.raises(ValueError, match="refines"):
        a.child_cells([0], Grid([0, 0], [1, 1], (8, 2)))
    with pytest.raises(ValueError, match="not finer"):
        a.child_cells([0], Grid([0, 0], [1, 1], (2, 2)))


@settings(max_examples=60, deadline=None)
@given(grid_pairs(max_dim=3).map(lambda p: p[1]), st.data())
def test_box_counts_equal_the_explicit_cover(grid, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    mask = rng.random(grid.n_cells) < data.draw(st.floats(0, 1))
    n = 20
    lo = grid.lower + rng.uniform(-0.3, 1.0, (n, grid.ndim)) * grid.period
    hi = lo + rng.uniform(0, 0.8, (n, grid.ndim)) * grid.period
    first, count, _ = grid.box_index_ranges(lo, hi)
    ptr, cells, _, _ = grid.boxes_to_cells(lo, hi)
    explicit = np.add.reduceat(np.r_[mask[cells], 0], ptr[:-1]) * (np.diff(ptr) > 0)
    assert np.array_equal(grid.box_counts(mask, first, count), explicit)


def _pendulum_like(x):
    """A damped pendulum whose fast states fly out of the velocity box (the sink)."""
    th, w = x[:, 0], x[:, 1]
    for _ in range(20):
        th, w = th + 0.05 * w, w + 0.05 * (-np.sin(th) - 0.3 * w + 0.4 * np.sign(w))
    return np.stack([th, w], axis=1)


@pytest.mark.parametrize("padding", [0.0, 1.0])
def test_sink_pruning_keeps_the_labels(padding):
    grid = Grid([-np.pi, -3], [np.pi, 3], (64, 64), [True, False])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = analyze(TrueMap(_pendulum_like, padding=padding), grid, prune=False)
        pruned = analyze(TrueMap(_pendulum_like, padding=padding), grid, prune=True)
    assert np.array_equal(full.labels, pruned.labels)
    assert 0 < pruned.metadata["sink_pruned_cells"] < grid.n_cells
    # The pruned Morse graph holds exactly the Morse sets that cannot reach the sink.
    keep = {
        tuple(c.tolist())
        for n, c in full.morse_graph.nodes(data="cells")
        if not full.morse_graph.nodes[n]["reaches_sink"]
    }
    assert {tuple(c.tolist()) for _, c in pruned.morse_graph.nodes(data="cells")} == keep
    assert pruned.cells.adjacency.shape[0] < grid.n_cells


def test_sink_pruning_with_a_gp_map_matches_and_skips_sigma():
    from rl_roa import GPMap, GPSurrogate

    grid = Grid([-np.pi, -3], [np.pi, 3], (32, 32), [True, False])
    rng = np.random.default_rng(0)
    x = rng.uniform(grid.lower, grid.upper, (120, 2))
    y = _pendulum_like(x)
    inside = grid.contains(y)
    gp = GPSurrogate.fit(x[inside], y[inside], grid, seed=0, max_iter=30)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = analyze(GPMap(gp, escaped=x[~inside]), grid, prune=False)
        pruned = analyze(GPMap(gp, escaped=x[~inside]), grid, prune=True)
    assert np.array_equal(full.labels, pruned.labels)
    assert pruned.metadata["sigma_cells"] < grid.n_cells


def _match(u, a):
    """Node map from result u to result a by identical cell sets, or None."""
    ku = {tuple(c.tolist()): n for n, c in u.morse_graph.nodes(data="cells")}
    ka = {tuple(c.tolist()): n for n, c in a.morse_graph.nodes(data="cells")}
    if set(ku) != set(ka):
        return None
    return {ku[k]: ka[k] for k in ku}


def test_adaptive_subdivision_matches_the_uniform_grid_on_pendulum_lqr():
    from rl_roa.envs.closed_loop import closed_loop_map, default_grid

    from rl_roa.roa import roa_ratio

    phi = closed_loop_map("rl_roa/Pendulum-v0", "lqr", tau=1.0)
    grid = default_grid("rl_roa/Pendulum-v0", subdiv=14)
    uniform = analyze(TrueMap(phi, padding=1.0), grid)
    adaptive = analyze(TrueMap(phi, padding=1.0), grid, subdivide=(8, 14))
    assert adaptive.grid == grid
    nodes = _match(uniform, adaptive)
    assert nodes is not None, "different Morse sets"
    assert {(nodes[a], nodes[b]) for a, b in uniform.morse_graph.edges} == set(
        adaptive.morse_graph.edges
    )
    assert len(uniform.attractors) == 3
    for a in uniform.attractors:
        truth = (uniform.labels == a).astype(float)
        assert roa_ratio(adaptive.labels == nodes[a], truth) >= 0.99
        assert np.mean((adaptive.labels == nodes[a]) & (uniform.labels != a)) <= 0.01
    info = adaptive.metadata["adaptive"]
    assert info["evaluation_fraction"] < 0.8  # measured 0.64 (2^8 -> 2^14)
    assert info["evaluations"] == adaptive.evaluations


def test_subdivide_rejects_bad_levels():
    grid = Grid([-1, -1], [1, 1], (4, 4))
    with pytest.raises(ValueError, match="k_min"):
        analyze(lambda x: 0.5 * x, grid, subdivide=(6, 4))


@pytest.mark.parametrize("env_id", ["rl_roa/Acrobot-v0", "rl_roa/Pendulum-v0"])
def test_torch_trigonometry_matches_numpy(env_id):
    torch = pytest.importorskip("torch")
    from rl_roa.envs.controllers import make_env

    env = make_env(env_id)
    rng = np.random.default_rng(0)
    m = env.state_space.shape[0]
    x = rng.uniform(env.state_space.low, env.state_space.high, (4096, m))
    u = rng.uniform(-1, 1, (4096, 1))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        slow = env.step_batch(x, u)  # numpy path (torch not single-threaded)
        torch.set_num_threads(1)
        fast = env.step_batch(x, u)  # torch sines and cosines
        # A state's image does not depend on the batch it comes in (maps are chunked).
        pieces = [env.step_batch(x[i : i + 7], u[i : i + 7]) for i in range(0, 4096, 7)]
        assert np.array_equal(np.concatenate(pieces), fast)
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)
    assert not np.array_equal(fast, slow)  # the torch path did run (an ulp apart somewhere)


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_leaf_graph_is_the_fine_cover_of_every_box(data):
    # Leaves at three levels (coarse cells split once, some of those split to the finest
    # level), random boxes that wrap periodic dimensions more than a turn, leave X, or are
    # empty, with and without a cap: the level-wise cover must reach exactly the leaves that
    # the boxes' cover by fine cells reaches, and flag the same too-wide leaves.
    import scipy.sparse as sp

    from rl_roa.adaptive import _coarse_ranges, _leaf_boxes, _leaf_graph, _leaf_pairs, _Leaves
    from rl_roa.maps import BoxImages

    m = data.draw(st.integers(1, 3))
    periodic = data.draw(st.lists(st.booleans(), min_size=m, max_size=m))
    k_min = data.draw(st.integers(m, 2 * m))
    k_max = k_min + data.draw(st.integers(0, 3))
    k_mid = (k_min + k_max + 1) // 2
    cap = data.draw(st.sampled_from([None, 4, 30]))
    lower, upper = -np.ones(m), np.ones(m)
    grids = {k: Grid.from_subdiv(lower, upper, k, periodic) for k in range(k_min, k_max + 1)}
    coarse, fine = grids[k_min], grids[k_max]
    rng = np.random.default_rng(data.draw(st.integers(0, 2**31)))
    leaves = _Leaves(grids, fine)

    def add(level, cells):
        n = len(cells)
        lo = rng.uniform(-3.5, 3.5, (n, 2, m))
        hi = lo + rng.uniform(-0.2, 2.5, (n, 2, m))  # some empty, some over a turn
        images = BoxImages(lo, hi, np.zeros(n, bool), evaluations=0, exact=True)
        leaves.add(level, cells, images, np.zeros(m), np.zeros((n, m)))

    split = rng.random(coarse.n_cells) < 0.5
    add(k_min, np.flatnonzero(~split))
    if split.any():
        mid = coarse.child_cells(np.flatnonzero(split), grids[k_mid]).reshape(-1)
        deeper = rng.random(len(mid)) < 0.5 if k_mid < k_max else np.zeros(len(mid), bool)
        add(k_mid, mid[~deeper])
        if deeper.any():
            add(k_max, grids[k_mid].child_cells(mid[deeper], fine).reshape(-1))
    leaf_of_fine = leaves.fine_map()
    assert np.all(leaf_of_fine >= 0)
    boxes = _leaf_boxes(leaves, cap, "conservative")
    graph = _leaf_graph(leaves, leaf_of_fine, coarse, boxes)
    n = len(leaves.level)
    lo, hi = leaves.lo.reshape(-1, m), leaves.hi.reshape(-1, m)
    ptr, cells, _, wide = fine.boxes_to_cells(lo, hi, max_cells=cap)
    rows = np.repeat(np.arange(2 * n) // 2, np.diff(ptr))
    want = sp.csr_matrix((np.ones(len(rows)), (rows, leaf_of_fine[cells])), shape=(n, n))
    assert (want.astype(bool) != graph.adjacency.astype(bool)).nnz == 0
    np.testing.assert_array_equal(graph.too_wide, wide.reshape(n, 2).any(axis=1))
    # The pair count that decides pruning: coarse cells met + fine cells met in split ones,
    # and exactly what _leaf_graph enumerates (counted by wrapping its enumerator).
    _, c_count = _coarse_ranges(boxes[0], boxes[1], fine, coarse)
    split = leaves.level[leaf_of_fine] > k_min
    expected = int(np.prod(c_count, axis=1).sum()) + int(np.count_nonzero(split[cells]))
    assert _leaf_pairs(leaves, leaf_of_fine, coarse, boxes) == expected
    import rl_roa.adaptive as adaptive

    enumerated, enumerate_ = [], adaptive._enumerate
    try:
        adaptive._enumerate = lambda f, c, cap: (
            enumerated.append(int(np.prod(c, axis=1).sum())) or enumerate_(f, c, cap)
        )
        _leaf_graph(leaves, leaf_of_fine, coarse, boxes)
    finally:
        adaptive._enumerate = enumerate_
    assert sum(enumerated) == expected
    # On a subset (sink pruning): the kept leaves' rows, edges into pruned leaves -> sink.
    pruned = rng.random(n) < 0.3
    sub = _leaf_graph(leaves, leaf_of_fine, coarse, boxes, pruned)
    kept = np.flatnonzero(~pruned)
    np.testing.assert_array_equal(sub.cell_ids, kept)
    full = want.astype(bool).tocsr()
    assert (full[kept][:, kept] != sub.adjacency.astype(bool)).nnz == 0
    into_pruned = np.asarray(full[kept][:, np.flatnonzero(pruned)].sum(axis=1)).ravel() > 0
    np.testing.assert_array_equal(sub.escaping, graph.escaping[kept] | into_pruned)


def _regions(res):
    """The labelled regions as cell sets (node numbers differ between graphs)."""
    return {frozenset(np.flatnonzero(res.labels == a).tolist()) for a in res.attractors}


def test_adaptive_sink_pruning_keeps_the_labels_of_the_leaf_graph():
    # One level (k_min = k_max): the pruned leaf graph against the full one. x1 -> x1 +
    # 0.6 x1 (x1^2 - 1): the origin attracts |x1| < 1, the lines x1 = ±1 repel, and beyond
    # them the state leaves X = [-2, 2]^2 (the sink).
    def phi(x):
        return np.c_[0.5 * x[:, 0], x[:, 1] + 0.6 * x[:, 1] * (x[:, 1] ** 2 - 1)]

    grid = Grid.from_subdiv([-2.0, -2.0], [2.0, 2.0], 12)
    full = analyze(TrueMap(phi, padding=1.0), grid, subdivide=(12, 12), prune=False)
    pruned = analyze(TrueMap(phi, padding=1.0), grid, subdivide=(12, 12), prune=True)
    uniform = analyze(TrueMap(phi, padding=1.0), grid, prune=True)
    history = pruned.metadata["adaptive"]["history"]
    assert history[-1]["sink_pruned_leaves"] > grid.n_cells // 10
    assert _regions(pruned) == _regions(full) == _regions(uniform)
    assert len(pruned.attractors) >= 1 and np.mean(pruned.labels >= 0) > 0.3
    # The pruned Morse graph: the full one's Morse sets that cannot reach the sink.
    keep = {
        tuple(c.tolist())
        for _, c in full.morse_graph.nodes(data="cells")
        if not full.morse_graph.nodes[_]["reaches_sink"]
    }
    got = {tuple(c.tolist()) for _, c in pruned.morse_graph.nodes(data="cells")}
    assert got <= {tuple(c.tolist()) for _, c in full.morse_graph.nodes(data="cells")}
    assert keep <= got
    # Across levels: a coarse grid where every leaf reaches the sink (boxes 1/8 of X wide)
    # still finds the origin's basin, by refining the leaves that reach the sink only
    # through others; against the uniform grid at k_max.
    fine = Grid.from_subdiv([-2.0, -2.0], [2.0, 2.0], 12)
    uniform = analyze(TrueMap(phi, padding=1.0), fine, prune=True)
    adaptive = analyze(TrueMap(phi, padding=1.0), fine, subdivide=(6, 12), prune=True)
    info = adaptive.metadata["adaptive"]
    assert info["history"][0]["sink_pruned_leaves"] == 64  # all of the 2^6 leaves
    assert _match(uniform, adaptive) is not None
    assert _regions(adaptive) == _regions(uniform)
    assert info["evaluation_fraction"] < 0.8  # measured 0.65


def test_adaptive_default_keeps_an_attractor_whose_coarse_images_leave_x():
    # The fixed point (0.95, 0) lies a tenth of a coarse cell from the edge of X: at 2^4
    # cells its padded image leaves X, so a pruned leaf graph cannot see its Morse set. The
    # default builds small leaf graphs explicitly and finds it; forced pruning stays sound.
    def phi(x):
        return np.c_[0.95 - 0.5 * (x[:, 0] - 0.95), 0.5 * x[:, 1]]

    grid = Grid.from_subdiv([-1.0, -1.0], [1.0, 1.0], 12)
    uniform = analyze(TrueMap(phi, padding=1.0), grid)
    adaptive = analyze(TrueMap(phi, padding=1.0), grid, subdivide=(4, 12))
    assert len(uniform.attractors) == 1
    assert _match(uniform, adaptive) is not None
    assert _regions(adaptive) == _regions(uniform)
    assert not any(h["pruned"] for h in adaptive.metadata["adaptive"]["history"])
    # Forced pruning at every level loses it (the documented trade-off), and certifies
    # nothing else instead.
    forced = analyze(TrueMap(phi, padding=1.0), grid, subdivide=(4, 12), prune=True)
    assert forced.metadata["adaptive"]["history"][0]["sink_pruned_leaves"] == 16
    assert not np.any(forced.labels >= 0)


def test_adaptive_subdivision_matches_the_uniform_grid_on_acrobot_lqr():
    # 4-D, the sink takes all of X at every level (RESULTS §7). The 2^12 leaf graph is built
    # explicitly (one Morse set, all refined); from 2^13 on the leaf graphs are too large
    # and pruned, and only the leaves that reach the sink through others are refined.
    from rl_roa.envs.closed_loop import closed_loop_map, default_grid

    phi = closed_loop_map("rl_roa/Acrobot-v0", "lqr", tau=1.0)
    grid = default_grid("rl_roa/Acrobot-v0", subdiv=16)
    uniform = analyze(TrueMap(phi), grid, prune=True)
    adaptive = analyze(TrueMap(phi), grid, subdivide=(12, 16))
    assert _match(uniform, adaptive) is not None
    assert set(uniform.morse_graph.edges) == set(adaptive.morse_graph.edges)
    assert np.array_equal(uniform.labels, adaptive.labels)
    history = adaptive.metadata["adaptive"]["history"]
    assert not history[0]["pruned"] and all(h["pruned"] for h in history[1:])
    assert adaptive.metadata["adaptive"]["evaluation_fraction"] < 1.0  # measured 0.93


def test_adaptive_subdivision_with_a_gp_map_matches_the_uniform_grid():
    # GPMap on Pendulum-LQR: the adaptive run's goal RoA is the uniform grid's to within a
    # few cells, at fewer GP evaluations (vertex means and centre σ).
    import warnings

    from rl_roa.envs.closed_loop import closed_loop_map, default_grid

    from rl_roa import GPMap, GPSurrogate
    from rl_roa.data import rollout_pairs, sample_states
    from rl_roa.goal import goal_attractor

    phi = closed_loop_map("rl_roa/Pendulum-v0", "lqr", tau=1.0)
    grid = default_grid("rl_roa/Pendulum-v0", subdiv=14)
    pairs = rollout_pairs(phi, sample_states(grid, 1500, seed=0), grid)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp = GPSurrogate.fit(pairs.X, pairs.Y, grid, seed=0)
    goal = phi.system.goal
    runs = {}
    for name, sub in (("uniform", None), ("adaptive", (10, 14))):
        res = analyze(GPMap(gp, escaped=pairs.escaped), grid, subdivide=sub)
        node = goal_attractor(res, goal.center, goal.halfwidth)
        assert node is not None, name
        runs[name] = (res, res.labels == node)
    (_, u_roa), (ada, a_roa) = runs["uniform"], runs["adaptive"]
    assert u_roa.mean() > 0.2
    assert np.mean(u_roa != a_roa) < 0.02
    assert ada.metadata["adaptive"]["evaluation_fraction"] < 0.95  # measured 0.84
