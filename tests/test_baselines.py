"""Lyapunov baselines L-LQR, L-SoS, L-NN (issue 6): closed form, zero false positives, failures."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg

from rl_roa import Grid
from rl_roa.baselines import (
    METHODS,
    RoAEstimate,
    SolverFailure,
    estimate_roa,
    llqr,
    lsos,
)
from rl_roa.baselines._common import as_closed_loop, verify_level
from rl_roa.baselines.llqr import quadratic_box_level
from rl_roa.baselines.lnn import certified_level, lipschitz_margin
from rl_roa.baselines.lsos import exponents, monomials, sos_lyapunov

# ---------------------------------------------------------------------- a stable linear system

A_STABLE = np.array([[0.0, 1.0], [-2.0, -0.5]])
BOUND = np.array([1.0, 2.0])
GRID_LIN = Grid(-BOUND, BOUND, (32, 32))


def linear_map(a: np.ndarray, tau: float = 0.5):
    e = scipy.linalg.expm(a * tau)

    def step(x: np.ndarray) -> np.ndarray:
        return x @ e.T

    step.steps_per_call = 50  # as if dt = 0.01
    return step


def linear_field(a: np.ndarray):
    return lambda x: x @ a.T


@pytest.mark.parametrize("jacobian", ["field", "map"])
def test_llqr_linear_is_largest_sublevel_set_in_box(jacobian):
    est = llqr(
        linear_map(A_STABLE),
        GRID_LIN,
        goal=[0.0, 0.0],
        vector_field=linear_field(A_STABLE),
        jacobian=jacobian,
    )
    p = np.array(est.description["P"])
    if jacobian == "field":
        np.testing.assert_allclose(A_STABLE.T @ p + p @ A_STABLE, -np.eye(2), atol=1e-10)
    else:
        ad = scipy.linalg.expm(A_STABLE * 0.5)
        np.testing.assert_allclose(ad.T @ p @ ad - p, -np.eye(2), atol=1e-6)
    # Closed form for the box |x_i| <= b_i: c* = min_i b_i^2 / (P^-1)_ii.
    c_star = float(np.min(BOUND**2 / np.diag(np.linalg.inv(p))))
    assert est.level == pytest.approx(c_star, rel=1e-12)
    assert est.description["limited_by"] == "box"
    # The ellipsoid {V <= c*} touches the box: the tangent point is on a face and in X.
    i = int(np.argmin(BOUND**2 / np.diag(np.linalg.inv(p))))
    pinv = np.linalg.inv(p)
    tangent = pinv[:, i] * BOUND[i] / pinv[i, i]
    assert tangent[i] == pytest.approx(BOUND[i])
    assert np.all(np.abs(tangent) <= BOUND + 1e-12)
    assert tangent @ p @ tangent == pytest.approx(c_star)
    # The mask: exactly the cells whose four corners lie in the ellipsoid.
    lo, hi = GRID_LIN.cell_box(np.arange(GRID_LIN.n_cells))
    corners = np.stack(
        [lo, hi, np.c_[lo[:, 0], hi[:, 1]], np.c_[hi[:, 0], lo[:, 1]]], axis=1
    )  # (n, 4, 2)
    vals = np.einsum("nki,ij,nkj->nk", corners, p, corners)
    np.testing.assert_array_equal(est.inside, vals.max(axis=1) <= c_star)
    assert 0 < est.coverage < 1
    assert est.propagations == est.checked * 50 + (4 * 50 if jacobian == "map" else 0)


def test_quadratic_box_level_matches_sampled_faces():
    rng = np.random.default_rng(3)
    for _ in range(5):
        root = rng.standard_normal((3, 3))
        p = root @ root.T + 0.1 * np.eye(3)
        lo, hi = -rng.uniform(0.5, 2, 3), rng.uniform(0.5, 2, 3)
        c = quadratic_box_level(p, lo, hi)
        # dense sample of the box boundary: no point below c, some point near it
        pts = rng.uniform(lo, hi, (200_000, 3))
        face = rng.integers(0, 3, len(pts))
        side = rng.integers(0, 2, len(pts))
        pts[np.arange(len(pts)), face] = np.where(side == 1, hi[face], lo[face])
        v = np.einsum("ni,ij,nj->n", pts, p, pts)
        assert v.min() >= c * (1 - 1e-12)
        assert v.min() <= c * 1.05


def test_verify_level_is_first_violation():
    """The verified level is the largest sample level below the first decrease violation."""
    grid = Grid([-1, -1], [1, 1], (16, 16))

    def step(x):  # contracting inside radius 0.5, expanding outside
        r = np.linalg.norm(x, axis=1, keepdims=True)
        return np.where(r < 0.5, 0.5 * x, 1.5 * x)

    cl = as_closed_loop(step, grid, goal=[0, 0])
    pts = grid.sub_cell_points(1)

    def V(e):
        return np.sum(e**2, axis=1)

    level, info = verify_level(V, cl, grid, pts, 10.0, first_chunk=8)
    v = V(pts)
    assert level == pytest.approx(v[v < 0.25].max())
    assert info["limited_by"] == "decrease"
    assert cl.propagations == info["checked"] < len(pts)


def test_lipschitz_margin_is_half_the_steeper_secant():
    """Per axis: half the larger jump of dv to a neighbour; a failed neighbour makes it inf."""
    lattice = Grid([0, 0], [4, 2], (4, 2), periodic=[False, False])
    x = lattice.cell_centers()
    dv = -10.0 + 3.0 * x[:, 0] - 2.0 * x[:, 1]  # slopes 3 and -2, spacing 1
    np.testing.assert_allclose(lipschitz_margin(lattice, dv), (3 + 2) / 2)
    dv[0] = np.inf  # the image of sample 0 left X
    margin = lipschitz_margin(lattice, dv)
    neighbours = [1, 2]  # (0, 1) and (1, 0) in C order of the (4, 2) lattice
    assert np.all(np.isinf(margin[[0, *neighbours]]))
    assert np.all(np.isfinite(np.delete(margin, [0, *neighbours])))
    # periodic: the first and the last sample along axis 0 are neighbours
    ring = Grid([0, 0], [4, 1], (4, 1), periodic=[True, False])
    jumps = np.array([0.0, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(lipschitz_margin(ring, -10 + jumps), [1.5, 0.5, 0.5, 1.5])


def test_certified_level_stops_below_first_violation():
    v = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    dv = np.array([0.0, -0.5, -0.5, 0.1, -1.0])
    margin = np.array([0.0, 0.1, 0.6, 0.0, 0.0])
    exempt = np.zeros(5, bool)
    assert certified_level(v, dv, margin, exempt, np.inf) == 1.0  # sample 2 fails its margin
    exempt[2] = True
    assert certified_level(v, dv, margin, exempt, np.inf) == 2.0  # then sample 3 (dv > 0)
    exempt[3] = True
    assert certified_level(v, dv, margin, exempt, np.inf) == np.inf
    assert certified_level(v, dv, margin, exempt, 3.5) == 3.5


# ---------------------------------------------------------------------- failures


def test_unstable_system_fails_clearly():
    a = np.array([[0.2, 1.0], [0.0, -1.0]])  # eigenvalue +0.2
    kw = dict(goal=[0.0, 0.0], vector_field=linear_field(a))
    with pytest.raises(SolverFailure) as exc:
        lsos(linear_map(a), GRID_LIN, **kw)
    assert "infeasible" in exc.value.status
    with pytest.raises(SolverFailure) as exc:
        llqr(linear_map(a), GRID_LIN, **kw)
    assert exc.value.status == "unstable_linearisation"


def test_sos_program_status_checked():
    f_exps = exponents(2, 1, 1)  # linear field F(z) = m(z) @ coef
    stable = sos_lyapunov(f_exps, A_STABLE.T.copy(), radius=1.0)
    basis, q, info = stable
    assert info["status"] == "optimal" and np.min(np.linalg.eigvalsh(q)) > 0
    # V decreases along F on random points
    z = np.random.default_rng(0).standard_normal((100, 2))
    assert [tuple(b) for b in basis] == [(1, 0), (0, 1)]  # m(z) = z, V = z^T Q z
    grad = 2 * z @ q
    assert np.all(np.sum(grad * (z @ A_STABLE.T), axis=1) < 0)
    with pytest.raises(SolverFailure) as exc:
        sos_lyapunov(f_exps, np.array([[0.2, 0.0], [1.0, -1.0]]), radius=1.0)
    assert "infeasible" in exc.value.status
    # An iteration limit too small for SCS: reported, not returned as a certificate.
    with pytest.raises(SolverFailure) as exc:
        sos_lyapunov(f_exps, A_STABLE.T.copy(), radius=1.0, solver_options={"max_iters": 3})
    assert exc.value.status != "optimal"


def test_monomials():
    exps = exponents(2, 0, 2)
    assert [tuple(e) for e in exps] == [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    z = np.array([[2.0, 3.0]])
    np.testing.assert_allclose(monomials(z, exps), [[1, 2, 3, 4, 6, 9]])


def test_bad_input():
    step = linear_map(A_STABLE)
    with pytest.raises(ValueError, match="method must be one of"):
        estimate_roa("lyap", step, GRID_LIN, goal=[0, 0])
    with pytest.raises(TypeError, match="method must be a string"):
        estimate_roa(3, step, GRID_LIN, goal=[0, 0])
    with pytest.raises(TypeError, match="rl_roa.Grid"):
        estimate_roa("llqr", step, (32, 32), goal=[0, 0])
    with pytest.raises(TypeError, match="closed-loop map"):
        estimate_roa("llqr", "not a map", GRID_LIN, goal=[0, 0])
    with pytest.raises(ValueError, match="goal"):
        estimate_roa("llqr", step, GRID_LIN)
    with pytest.raises(ValueError, match="outside X"):
        estimate_roa("llqr", step, GRID_LIN, goal=[5.0, 0.0])
    with pytest.raises(ValueError, match="vector field"):
        estimate_roa("lsos", step, GRID_LIN, goal=[0, 0])
    with pytest.raises(ValueError, match="q must be"):
        llqr(step, GRID_LIN, goal=[0, 0], q=-np.eye(2))
    with pytest.raises(ValueError, match="samples_per_cell"):
        llqr(step, GRID_LIN, goal=[0, 0], samples_per_cell=3)
    with pytest.raises(ValueError, match="decrease"):
        llqr(step, GRID_LIN, goal=[0, 0], decrease="both")
    with pytest.raises(ValueError, match="growth"):
        estimate_roa("lnn", step, GRID_LIN, goal=[0, 0], growth=1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        estimate_roa("lnn", step, GRID_LIN, goal=[0, 0], hidden=(8, 4))
    with pytest.raises(ValueError, match="one entry per cell"):
        RoAEstimate(GRID_LIN, np.zeros(3, dtype=bool), 0.0, "llqr")


def test_import_needs_neither_envs_nor_cvxpy_nor_sb3():
    code = (
        "import sys, rl_roa.baselines; "
        "bad = [m for m in ('rl_roa.envs', 'cvxpy', 'stable_baselines3') "
        "if m in sys.modules]; print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------------- pendulum (LQR)

envs = pytest.importorskip("rl_roa.envs")

PEND = "rl_roa/Pendulum-v0"
FAST = {
    "llqr": {},
    "lsos": {"n_bisect": 2},
    "lnn": {
        "n_iterations": 4,
        "steps_per_iteration": 30,
        "hidden": (16, 16),
        "pretrain_steps": 100,
    },
}
FAST_ACRO = FAST | {"lsos": {"n_bisect": 1}, "lnn": FAST["lnn"] | {"horizon": 2}}


@pytest.fixture(scope="module")
def pendulum():
    grid = envs.default_grid(PEND, subdiv=10)
    truth = envs.ground_truth_roa(PEND, "lqr", grid, progress=False)
    return grid, truth


@pytest.mark.parametrize("method", METHODS)
def test_pendulum_estimates_have_no_false_positives(pendulum, method, tmp_path):
    grid, truth = pendulum
    phi = envs.closed_loop_map(PEND, "lqr", tau=1.0)
    est = estimate_roa(method, phi, grid, **FAST[method])
    assert isinstance(est, RoAEstimate) and est.method == method
    scores = est.compare(truth.true_fraction)
    assert scores["false_positive"] <= 1e-3
    assert scores["roa_ratio"] > 0.02  # a non-trivial inner estimate
    assert est.inside.shape == (grid.n_cells,)
    assert est.propagations == phi.propagations > 0
    assert est.seconds > 0
    # every sample state of the estimate converges in the ground truth's sense: V decreases
    x = grid.cell_centers(np.flatnonzero(est.inside))
    assert np.all(est.value(x) <= est.level)
    summary = json.loads(est.to_json(tmp_path / "est.json"))
    assert summary["method"] == method and len(summary["inside_cells"]) == est.inside.sum()
    fig = est.plot(tmp_path / "est.png", true_fraction=truth.true_fraction)
    assert (tmp_path / "est.png").stat().st_size > 0
    fig.clf()


def test_pendulum_lnn_level_set_is_certified_with_lipschitz_margins(pendulum):
    """Every dense sample of {V <= c} outside the initial set decreases V with its margin."""
    grid, truth = pendulum
    phi = envs.closed_loop_map(PEND, "lqr", tau=1.0)
    est = estimate_roa("lnn", phi, grid, **FAST["lnn"])
    assert est.compare(truth.true_fraction)["false_positive"] == 0.0
    assert est.compare_samples(truth.inside)["false_positive"] == 0.0
    # the L-LQR ellipsoid is the initial set, and L-NN certifies more than it
    assert est.coverage > estimate_roa("llqr", phi, grid).coverage
    # re-check the certificate independently on the lattice of sub-cell centres
    fine = Grid(grid.lower, grid.upper, tuple(2 * n for n in grid.shape), grid.periodic)
    x = fine.cell_centers()
    y = envs.closed_loop_map(PEND, "lqr", tau=1.0)(x)
    v, vy = est.value(x), np.full(len(x), np.inf)
    inside_x = fine.contains(y)
    vy[inside_x] = est.value(y[inside_x])
    margin = lipschitz_margin(fine, vy - v)
    init = est.description["initial_set"]
    e = grid.wrap_difference(x - np.array(est.description["goal"]))
    p = np.array(init["P"])
    exempt = (np.einsum("ni,ij,nj->n", e, p, e) <= init["level"]) | np.all(
        np.abs(e) <= init["goal_halfwidth"], axis=1
    )
    checked = (v <= est.level) & ~exempt & (v > 1e-12 * v.max())
    assert np.count_nonzero(checked) > 0
    assert np.all(vy[checked] - v[checked] + margin[checked] < 0)
    # and the sample just above the level violates it: the level is the largest one
    above = ~exempt & (v > est.level)
    first = np.flatnonzero(above)[np.argmin(v[above])]
    assert not vy[first] - v[first] + margin[first] < 0


def test_pendulum_field_decrease_is_also_sound(pendulum):
    grid, truth = pendulum
    phi = envs.closed_loop_map(PEND, "lqr", tau=1.0)
    est = llqr(phi, grid, decrease="field")
    assert est.propagations == 0 and est.evaluations > 0
    assert est.compare(truth.true_fraction)["false_positive"] <= 1e-3


def test_compare_samples_checks_layout(pendulum):
    grid, truth = pendulum
    est = llqr(envs.closed_loop_map(PEND, "lqr", tau=1.0), grid)
    assert est.samples_per_cell == truth.samples_per_cell == 4
    fine = est.compare_samples(truth.inside)
    assert (
        fine["false_positive"] == 0.0
        and fine["roa_ratio"] >= est.compare(truth.true_fraction)["roa_ratio"] - 0.05
    )
    with pytest.raises(ValueError, match="samples"):
        est.compare_samples(truth.inside[:-1])


# ---------------------------------------------------------------------- acrobot (LQR)

ACRO = "rl_roa/Acrobot-v0"


@pytest.fixture(scope="module")
def acrobot():
    grid = envs.default_grid(ACRO, subdiv=12)
    truth = envs.ground_truth_roa(ACRO, "lqr", grid, samples_per_cell=1, progress=False)
    return grid, truth


@pytest.mark.slow
@pytest.mark.parametrize("method", METHODS)
def test_acrobot_estimates_have_no_false_positives(acrobot, method):
    """Coarse 4-D grid (8^4): the cell mask is empty, so check the set at the cell centres."""
    grid, truth = acrobot
    phi = envs.closed_loop_map(ACRO, "lqr", tau=1.0)
    est = estimate_roa(method, phi, grid, samples_per_cell=1, **FAST_ACRO[method])
    assert est.compare(truth.true_fraction)["false_positive"] <= 1e-3
    fine = est.compare_samples(truth.inside)
    assert fine["false_positive"] == 0.0
    assert np.count_nonzero(est.samples_inside) >= 1  # at least the centres next to the goal
