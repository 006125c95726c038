"""The compiled kernels (numba, optional) give exactly what the numpy reference gives."""

import numpy as np
import pytest

from rl_roa import Grid, TrueMap, analyze, kernels

pytest.importorskip("numba")


def _both(monkeypatch, fn):
    monkeypatch.setattr(kernels, "MIN_PAIRS", 0)
    monkeypatch.setattr(kernels, "ENABLED", False)
    reference = fn()
    monkeypatch.setattr(kernels, "ENABLED", True)
    return reference, fn()


@pytest.mark.parametrize("periodic", [(False, False, False), (True, False, True)])
def test_box_cover_matches_numpy(monkeypatch, periodic):
    grid = Grid([0, 0, 0], [1, 1, 1], (8, 4, 16), periodic)
    rng = np.random.default_rng(0)
    lo = rng.uniform(-0.3, 1.1, size=(500, 3))
    hi = lo + rng.uniform(0, 0.6, size=(500, 3))
    lo[7] = np.nan
    ref, got = _both(monkeypatch, lambda: grid.boxes_to_cells(lo, hi, dtype=np.int32))
    for a, b in zip(ref, got, strict=True):
        assert a.dtype == b.dtype
        assert np.array_equal(a, b)


@pytest.mark.parametrize("escape", ["conservative", "ignore"])
def test_analysis_matches_numpy(monkeypatch, escape):
    grid = Grid([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], (16, 16, 8), (True, False, False))

    def step(x):
        y = np.empty_like(x)
        y[:, 0] = x[:, 0] + 0.4 * np.sin(3 * x[:, 1])
        y[:, 1] = 1.6 * x[:, 1] * (1 - x[:, 1] ** 2)
        y[:, 2] = 0.5 * x[:, 2] + 0.3 * x[:, 1]
        return y

    ref, got = _both(monkeypatch, lambda: analyze(TrueMap(step, padding=0.5), grid, escape=escape))
    assert np.array_equal(ref.labels, got.labels)
    assert np.array_equal(ref.decomposition.reach, got.decomposition.reach)
    assert np.array_equal(ref.cells.adjacency.indices, got.cells.adjacency.indices)
    assert list(ref.morse_graph.nodes(data="size")) == list(got.morse_graph.nodes(data="size"))
    assert sorted(ref.morse_graph.edges) == sorted(got.morse_graph.edges)
    for n, cells in ref.morse_graph.nodes(data="cells"):
        assert np.array_equal(cells, got.morse_graph.nodes[n]["cells"])


@pytest.mark.filterwarnings("ignore::rl_roa.ShortTauWarning")
def test_condensation_reach_matches_kahn(monkeypatch):
    # Every cell a Morse set (its image: its centre and the next cell's): the numpy
    # reference takes its Kahn pass over the condensation, the kernel one DFS.
    grid = Grid([0.0, 0.0], [1.0, 1.0], (32, 32))

    def step(x):
        return (np.floor(x * 32) + 0.5) / 32

    ref, got = _both(monkeypatch, lambda: analyze(step, grid, escape="ignore"))
    assert ref.n_morse > 64
    assert np.array_equal(ref.decomposition.reach, got.decomposition.reach)
    assert np.array_equal(ref.labels, got.labels)


def test_compile_kernels():
    assert kernels.compile_kernels()
