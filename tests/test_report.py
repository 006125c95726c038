"""Figures and the report directory: files written, axes named after the state."""

from __future__ import annotations

import json

import numpy as np

from rl_roa import Grid, TrueMap, analyze
from rl_roa.report import plot_roa, plot_sigma, write_report
from tests.systems import bistable

GRID = Grid([-2.0, -2.0], [2.0, 2.0], (16, 16))


def test_maps_name_their_axes_and_the_report_has_its_files(tmp_path):
    result = analyze(TrueMap(bistable), GRID, show_progress=False)
    sigma = np.full((GRID.n_cells, 2), 0.1)
    named = plot_roa(result, names=("theta", "theta_dot")).axes[0]
    assert (named.get_xlabel(), named.get_ylabel()) == ("theta", "theta_dot")
    unnamed = plot_sigma(GRID, sigma).axes[0]
    assert (unnamed.get_xlabel(), unnamed.get_ylabel()) == ("x0", "x1")
    index = write_report(tmp_path, result, sigma=sigma, names=("a", "b"))
    for name in ("index.html", "roa.png", "morse_graph.png", "sigma.png", "report.json"):
        assert (tmp_path / name).stat().st_size > 0
    assert index == tmp_path / "index.html"
    data = json.loads((tmp_path / "report.json").read_text())
    assert len(data["result"]["morse_nodes"]) == result.n_morse
