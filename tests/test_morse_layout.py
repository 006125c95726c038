"""The Morse graph drawing: a layered diagram in which no edge passes through a node."""

from __future__ import annotations

from types import SimpleNamespace

import matplotlib.pyplot as plt
import networkx as nx
import numpy as np
import pytest
from matplotlib.patches import Circle, FancyArrowPatch

from rl_roa.report import NODE_RADIUS, edges_through_nodes, morse_graph_layout, plot_morse_graph

CLEARANCE = 1.5 * NODE_RADIUS


def _naive(graph: nx.DiGraph) -> dict:
    """The old drawing: longest-path layers, each centred by networkx's multipartite layout."""
    g = graph.copy()
    for n in nx.topological_sort(g):
        g.nodes[n]["layer"] = max((g.nodes[p]["layer"] + 1 for p in g.predecessors(n)), default=0)
    return nx.multipartite_layout(g, subset_key="layer", align="horizontal")


def _issue_graph() -> nx.DiGraph:
    """4 → 6 → 7 and 4 → 7: centred layers put 6 on the edge 4 → 7, reading 4 → 6 → 7."""
    g = nx.DiGraph([(4, 6), (6, 7), (4, 7)])
    g.add_edges_from([(1, 2), (2, 3), (1, 3), (3, 5)])  # a second chain, same trap
    return g


def test_the_naive_layout_puts_a_node_on_an_edge_and_ours_does_not():
    g = _issue_graph()
    naive = _naive(g)
    # networkx scales positions: measure the clearance in units of its layer spacing.
    ys = sorted({round(float(p[1]), 9) for p in naive.values()})
    unit = ys[1] - ys[0]
    hits = edges_through_nodes(g, naive, CLEARANCE * unit)
    assert ((4, 7), 6) in hits and ((1, 3), 2) in hits
    pos, routes = morse_graph_layout(g)
    assert edges_through_nodes(g, pos, CLEARANCE, routes=routes) == []
    # The long edges bend around the middle node instead of passing through it.
    assert len(routes[(4, 7)]) == 3 and routes[(4, 7)][1][0] != pos[6][0]
    # Still a layered drawing: every edge points down, layers evenly spaced.
    assert all(pos[u][1] > pos[v][1] for u, v in g.edges)
    levels = sorted({pos[n][1] for n in g}, reverse=True)
    assert len(levels) == 4 and np.allclose(np.diff(levels), levels[1] - levels[0])


@pytest.mark.parametrize("seed", range(6))
def test_random_morse_graphs_have_clear_edges(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(6, 16))
    dag = nx.DiGraph()
    dag.add_nodes_from(range(n))
    dag.add_edges_from((i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.3)
    for g in (dag, nx.transitive_reduction(dag)):  # Morse graphs are transitively reduced
        pos, routes = morse_graph_layout(g)
        assert edges_through_nodes(g, pos, CLEARANCE, routes=routes) == []
        assert set(routes) == set(g.edges)
        for (u, v), route in routes.items():
            assert route[0] == pos[u] and route[-1] == pos[v]
            assert all(a[1] > b[1] for a, b in zip(route[:-1], route[1:], strict=True))
        xs = {}
        for x, y in pos.values():
            xs.setdefault(y, []).append(x)
        assert all(min(np.diff(sorted(v)), default=1.0) >= 1.0 - 1e-9 for v in xs.values())


def test_the_drawing_uses_the_checked_positions(tmp_path):
    g = _issue_graph()
    for n in g:
        g.nodes[n]["size"] = 10 * n
    result = SimpleNamespace(morse_graph=g, attractors=[5, 7])
    fig = plot_morse_graph(result, tmp_path / "mg.png")
    ax = fig.axes[0]
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    arrows = [p for p in ax.patches if isinstance(p, FancyArrowPatch)]
    assert len(circles) == g.number_of_nodes() and len(arrows) == g.number_of_edges()
    pos, routes = morse_graph_layout(g)
    assert {tuple(c.center) for c in circles} == {tuple(p) for p in pos.values()}
    # Each arrow head ends on its target's rim, on the last leg of the edge's route.
    for arrow in arrows:
        u, v = (int(t) for t in arrow.get_gid().split()[1].split("->"))
        head = np.asarray(arrow._posA_posB[1])
        assert np.isclose(np.linalg.norm(head - pos[v]), NODE_RADIUS)
        assert len(routes[(u, v)]) >= 2
    assert (tmp_path / "mg.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plt.close(fig)
