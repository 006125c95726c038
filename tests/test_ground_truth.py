"""Ground-truth RoA by simulation: correctness on Pendulum-LQR, sampling layout, cache."""

import numpy as np
import pytest
from rl_roa.envs import default_grid, get_controller, ground_truth_roa
from rl_roa.envs.ground_truth import default_cache_dir

PEND = "rl_roa/Pendulum-v0"


@pytest.fixture(scope="module")
def pend_gt(tmp_path_factory):
    grid = default_grid(PEND, shape=(32, 32))
    ctrl = get_controller(PEND, "lqr")
    cache = tmp_path_factory.mktemp("gt")
    gt = ground_truth_roa(PEND, ctrl, grid, horizon=10.0, cache_dir=cache, progress=False)
    return grid, ctrl, cache, gt


def test_pendulum_lqr_upright_in_roa_hanging_not(pend_gt):
    grid, _, _, gt = pend_gt
    assert gt.true_fraction.shape == (grid.n_cells,)
    assert gt.inside.shape == (grid.n_cells * 4,)
    np.testing.assert_allclose(gt.true_fraction, gt.inside.reshape(-1, 4).mean(axis=1))
    near = grid.point_to_cell(
        [[a, b] for a in np.linspace(-0.3, 0.3, 5) for b in np.linspace(-0.5, 0.5, 5)]
    )
    assert np.all(gt.true_fraction[near] == 1.0)
    hanging = grid.point_to_cell([[np.pi - 1e-3, 0.0], [-np.pi + 1e-3, 0.0], [2.5, 0.0]])
    assert np.all(gt.true_fraction[hanging] == 0.0)
    # the saturated pendulum has two tilted attractors as well: a good share is not in it
    assert 0.15 < gt.volume_fraction < 0.6
    assert gt.propagations > 0 and not gt.from_cache


def test_a_controller_changed_only_in_the_goal_box_is_not_served_the_cached_truth(tmp_path):
    grid = default_grid(PEND, shape=(16, 16))
    lqr = get_controller(PEND, "lqr")

    def ctrl(x):  # the LQR as a plain function (no config to tell it apart)
        return np.array(lqr(x), dtype=float)

    cache = tmp_path / "gt"
    first = ground_truth_roa(PEND, ctrl, grid, horizon=10.0, cache_dir=cache, progress=False)
    assert not first.from_cache
    from rl_roa.envs import make_env

    goal = make_env(PEND).goal

    def lazy_near_goal(x):  # the LQR, but no torque in the middle third of the goal box
        u = np.array(ctrl(x), dtype=float)
        u[np.all(np.abs(x - goal.center) <= goal.halfwidth / 3, axis=1)] = 0.0
        return u

    other = ground_truth_roa(
        PEND, lazy_near_goal, grid, horizon=10.0, cache_dir=cache, progress=False
    )
    assert not other.from_cache
    assert len(list(cache.glob("*.npz"))) == 2


def test_cold_cache_equals_warm_cache(pend_gt):
    grid, ctrl, cache, cold = pend_gt
    warm = ground_truth_roa(PEND, ctrl, grid, horizon=10.0, cache_dir=cache, progress=False)
    assert warm.from_cache
    np.testing.assert_array_equal(warm.inside, cold.inside)
    np.testing.assert_array_equal(warm.true_fraction, cold.true_fraction)
    fresh = ground_truth_roa(
        PEND, ctrl, grid, horizon=10.0, use_cache=False, progress=False, chunk_size=1000
    )
    assert not fresh.from_cache
    np.testing.assert_array_equal(fresh.inside, cold.inside)  # chunking changes nothing
    assert len(list(cache.glob("*.npz"))) == 1


def test_cache_key_covers_parameters(pend_gt, tmp_path):
    grid, ctrl, _, _ = pend_gt
    small = default_grid(PEND, shape=(8, 8))
    a = ground_truth_roa(PEND, ctrl, small, horizon=5.0, cache_dir=tmp_path, progress=False)
    b = ground_truth_roa(PEND, ctrl, small, horizon=6.0, cache_dir=tmp_path, progress=False)
    other = get_controller(PEND, "lqr", bound_low=[-0.3], bound_high=[0.3])
    c = ground_truth_roa(PEND, other, small, horizon=5.0, cache_dir=tmp_path, progress=False)
    assert not (a.from_cache or b.from_cache or c.from_cache)
    assert len(list(tmp_path.glob("*.npz"))) == 3


def test_cache_dir_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("RL_ROA_CACHE", str(tmp_path))
    assert default_cache_dir() == tmp_path / "ground_truth"
    small = default_grid(PEND, shape=(4, 4))
    ground_truth_roa(PEND, "lqr", small, horizon=1.0, progress=False)
    assert len(list((tmp_path / "ground_truth").glob("*.npz"))) == 1


def test_sample_points_lie_in_their_cells():
    grid = default_grid("rl_roa/LunarLander1D-v0", shape=(4, 2, 2))
    for spc in (1, 8, 27):
        pts = grid.sub_cell_points(spc)
        assert pts.shape == (grid.n_cells * spc, 3)
        np.testing.assert_array_equal(
            grid.point_to_cell(pts), np.repeat(np.arange(grid.n_cells), spc)
        )
    with pytest.raises(ValueError, match="samples_per_cell"):
        grid.sub_cell_points(6)


def test_bad_arguments():
    grid = default_grid(PEND, shape=(4, 4))
    with pytest.raises(ValueError, match="hold"):
        ground_truth_roa(PEND, "lqr", grid, horizon=1.0, hold=2.0, use_cache=False)
    with pytest.raises(ValueError, match="dimensions"):
        ground_truth_roa(PEND, "lqr", default_grid("rl_roa/Ackermann-v0", shape=4))


def test_lander_ground_truth_contains_nominal_start(tmp_path):
    grid = default_grid("rl_roa/LunarLander1D-v0", shape=(8, 8, 2))
    gt = ground_truth_roa(
        "rl_roa/LunarLander1D-v0",
        "toc",
        grid,
        samples_per_cell=1,
        cache_dir=tmp_path,
        progress=False,
    )
    # the lander at rest at 5 m with full tank: cell centre (5.625, 0.75, 0.875)
    cell = grid.point_to_cell([[5.1, 0.1, 0.9]])[0]
    assert gt.true_fraction[cell] == 1.0
    fast_low = grid.point_to_cell([[0.3, -5.9, 0.6]])[0]  # too fast too low: crash
    assert gt.true_fraction[fast_low] == 0.0


def test_cell_subset_matches_full_run(pend_gt):
    grid, ctrl, _, full = pend_gt
    rng = np.random.default_rng(0)
    cells = np.sort(rng.choice(grid.n_cells, 100, replace=False))
    sub = ground_truth_roa(
        PEND, ctrl, grid, horizon=10.0, use_cache=False, progress=False, cells=cells
    )
    np.testing.assert_array_equal(sub.true_fraction[cells], full.true_fraction[cells])
    assert np.isnan(sub.true_fraction).sum() == grid.n_cells - 100
    est = full.true_fraction > 0.5
    s = sub.scores(est)
    assert 0 <= s["roa_ratio"] <= 1 and 0 <= s["false_positive"] <= 1
    assert full.scores(full.true_fraction == 1.0)["false_positive"] == 0.0


def test_exits_fail_option(tmp_path):
    # Corke's controller swings wide: some states leave the square on their way to the goal
    ack = "rl_roa/Ackermann-v0"
    grid = default_grid(ack, shape=(8, 8, 4))
    strict = ground_truth_roa(
        ack, "corke", grid, samples_per_cell=1, cache_dir=tmp_path, progress=False
    )
    loose = ground_truth_roa(
        ack, "corke", grid, samples_per_cell=1, cache_dir=tmp_path, progress=False, exits_fail=False
    )
    assert not loose.from_cache
    assert np.all(loose.inside >= strict.inside)
    assert loose.volume_fraction > strict.volume_fraction
