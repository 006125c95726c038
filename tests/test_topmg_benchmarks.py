"""TopMG (the engine with the true closed-loop map) against simulated ground truth."""

import numpy as np
import pytest
from rl_roa.envs import closed_loop_map, default_grid, get_controller, ground_truth_roa

from rl_roa import analyze

PEND = "rl_roa/Pendulum-v0"


@pytest.mark.slow
def test_topmg_pendulum_lqr_matches_ground_truth(tmp_path):
    grid = default_grid(PEND, subdiv=14)  # 128 x 128 cells
    ctrl = get_controller(PEND, "lqr")
    phi = closed_loop_map(PEND, ctrl, tau=1.0)
    res = analyze(phi, grid, padding=1.0)
    node = res.node_containing([0.0, 0.0])
    assert node is not None and res.morse_graph.nodes[node]["attractor"]
    cells = res.morse_set_cells(node)
    assert len(cells) <= 64  # a small set around the upright, not a smear
    gt = ground_truth_roa(
        PEND, ctrl, grid, samples_per_cell=4, horizon=10.0, cache_dir=tmp_path, progress=False
    )
    scores = res.compare(node, gt.true_fraction)
    assert scores["roa_ratio"] >= 0.9, scores  # paper: 0.97
    assert scores["false_positive"] <= 0.005, scores
    # the two tilted equilibria of the saturated pendulum are attractors too
    tilted = [res.attractor_of([s * 2.094, 0.0]) for s in (-1, 1)]
    assert all(t is not None and t != node for t in tilted)
    assert phi.propagations == res.evaluations * 100
    assert np.isclose(res.coverage(node), (res.labels == node).mean())


def test_topmg_mountain_car_energy_controller(tmp_path):
    # The stock dynamics clip the speed to |x_dot| <= 0.07 = the bound of X, so the
    # attractor (the car pressed against the wall at x = 0.6) sits on the boundary of X and a
    # padded image box pokes out of X: with escape="conservative" that is an escape. The
    # dynamics keep X invariant, so escape="ignore" is the right reading here.
    car = "rl_roa/MountainCar-v0"
    grid = default_grid(car, subdiv=12)
    phi = closed_loop_map(car, "energy", tau=1.0)
    res = analyze(phi, grid, padding=1.0, escape="ignore")
    assert len(res.attractors) == 1
    node = res.attractors[0]
    lo = res.morse_graph.nodes[node]["lower"]
    assert lo[0] >= 0.45  # the attractor lies in the goal
    gt = ground_truth_roa(
        car, "energy", grid, samples_per_cell=1, cache_dir=tmp_path, progress=False
    )
    scores = res.compare(node, gt.true_fraction)
    assert scores["roa_ratio"] >= 0.99 and scores["false_positive"] <= 0.005, scores
