import numpy as np
import pytest

from rl_roa.data import Pairs, merge_duplicates, rollout_pairs, sample_states, segment_trajectories
from rl_roa.grid import Grid


@pytest.fixture
def grid():
    return Grid([-np.pi, -2.0], [np.pi, 2.0], (8, 8), periodic=[True, False])


class CountingStep:
    """A closed-loop map made of `k` Euler steps of a damped oscillator, counting them."""

    def __init__(self, k=10, dt=0.01):
        self.k, self.dt, self.propagations = k, dt, 0

    def __call__(self, x):
        x = x.copy()
        for _ in range(self.k):
            x = x + self.dt * np.stack([x[:, 1], -x[:, 0] - 0.5 * x[:, 1]], axis=1)
            self.propagations += len(x)
        return x


@pytest.mark.parametrize("method", ["sobol", "uniform"])
def test_sample_states_in_box_and_reproducible(grid, method):
    a = sample_states(grid, 100, method=method, seed=3)
    b = sample_states(grid, 100, method=method, seed=3)
    c = sample_states(grid, 100, method=method, seed=4)
    assert a.shape == (100, 2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(grid.contains(a))


def test_sample_states_sobol_is_balanced():
    x = sample_states(([0.0, 0.0], [1.0, 1.0]), 256, seed=0)
    counts = np.histogram2d(x[:, 0], x[:, 1], bins=4, range=[[0, 1], [0, 1]])[0]
    assert counts.min() == counts.max() == 16  # a (t, m, s)-net: every 1/16 box holds 16


def test_sample_states_validation():
    with pytest.raises(ValueError, match="method"):
        sample_states(([0.0], [1.0]), 4, method="grid")
    with pytest.raises(ValueError, match="n must be"):
        sample_states(([0.0], [1.0]), 0)
    with pytest.raises(ValueError, match="lower < upper"):
        sample_states(([1.0], [0.0]), 4)
    with pytest.raises(ValueError, match="Grid or"):
        sample_states(3.0, 4)


def test_rollout_counts_propagations_including_dropped(grid):
    step = CountingStep(k=10)
    step.propagations = 5  # earlier calls do not count
    X = sample_states(grid, 64, seed=0)
    X[:3, 1] = 1.99  # fast states; some of them leave [-2, 2] in omega
    pairs = rollout_pairs(step, X, grid)
    assert pairs.propagations == 64 * 10
    assert pairs.n_pairs + pairs.n_dropped == 64
    assert np.all(grid.contains(pairs.Y))


def test_rollout_drops_nonfinite_and_outside(grid):
    def step(x):
        y = x.copy()
        y[0] = np.nan
        y[1, 0] = np.inf
        y[2, 1] = 5.0  # leaves X along the non-periodic dimension: dropped
        y[3, 0] = 10.0  # periodic dimension: kept
        return y

    X = np.zeros((6, 2))
    X[:, 1] = np.linspace(-1, 1, 6)
    pairs = rollout_pairs(step, X, grid, steps_per_pair=7)
    assert (pairs.n_nonfinite, pairs.n_outside, pairs.n_pairs) == (2, 1, 3)
    assert pairs.propagations == 6 * 7
    assert pairs.n_dropped == 3
    np.testing.assert_array_equal(pairs.X, X[3:])


def test_rollout_validation(grid):
    with pytest.raises(ValueError, match="non-finite"):
        rollout_pairs(lambda x: x, [[0.0, np.nan]], grid)
    with pytest.raises(ValueError, match="shape"):
        rollout_pairs(lambda x: x[:, :1], [[0.0, 0.0]], grid)
    with pytest.raises(ValueError, match="shape"):
        rollout_pairs(lambda x: x, [0.0, 0.0], grid)
    assert rollout_pairs(lambda x: x, [[0.0, 0.0]]).propagations == 1


def test_segmentation_respects_episode_ends():
    lengths = [5, 1, 12, 3, 7]
    states, dones, ep = [], [], []
    for e, n in enumerate(lengths):
        states.append(np.stack([np.full(n, e), np.arange(n)], axis=1).astype(float))
        d = np.zeros(n, bool)
        d[-1] = True
        dones.append(d)
        ep.append(np.full(n, e))
    states, dones = np.concatenate(states), np.concatenate(dones)
    dones[-1] = False  # the last episode is still running: no effect
    pairs = segment_trajectories(states, dones, dt=0.05, tau=0.15)
    k = 3
    assert pairs.n_pairs == sum(max(0, n - k) for n in lengths)
    np.testing.assert_array_equal(pairs.X[:, 0], pairs.Y[:, 0])  # same episode
    np.testing.assert_array_equal(pairs.Y[:, 1] - pairs.X[:, 1], k)
    assert pairs.propagations == 0
    sparse = segment_trajectories(states, dones, dt=0.05, tau=0.15, stride=3)
    assert np.all(sparse.X[:, 1] % 3 == 0)
    assert sparse.n_pairs == sum(len(range(0, max(0, n - k), 3)) for n in lengths)


def test_segmentation_tau_multiple_and_nan():
    s = np.arange(20.0).reshape(10, 2)
    d = np.zeros(10, bool)
    with pytest.raises(ValueError, match="whole multiple"):
        segment_trajectories(s, d, dt=0.1, tau=0.25)
    with pytest.raises(ValueError, match="dones"):
        segment_trajectories(s, d[:-1], dt=0.1, tau=0.2)
    with pytest.raises(ValueError, match="dt"):
        segment_trajectories(s, d, dt=0.0, tau=0.2)
    s[4, 1] = np.nan
    pairs = segment_trajectories(s, d, dt=0.1, tau=0.2)
    assert pairs.n_nonfinite == 2 and pairs.n_pairs == 6
    assert segment_trajectories(s[:2], d[:2], dt=0.1, tau=0.2).n_pairs == 0


def test_merge_duplicates_and_seam(grid):
    X = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [3.0, 0.0], [3.0, 0.0]])
    Y = np.array([[1.0, 1.0], [3.0, 3.0], [2.0, 2.0], [3.1, 0.0], [-3.1 + 0.1, 0.0]])
    Xm, Ym, n = merge_duplicates(X, Y, grid)
    assert n == 2 and len(Xm) == 3
    row = {tuple(x): y for x, y in zip(Xm, Ym, strict=True)}
    np.testing.assert_allclose(row[(0.0, 0.0)], [2.0, 2.0])
    # images 3.1 and 2*pi - 3.0 (wrapped) average across the seam, not to ~0
    want = 3.0 + 0.5 * (0.1 + (2 * np.pi - 3.1 + 0.1 - 3.0))
    np.testing.assert_allclose(row[(3.0, 0.0)][0], want)
    Xn, Yn, n0 = merge_duplicates(X[2:4], Y[2:4])
    assert n0 == 0
    np.testing.assert_array_equal(Yn, Y[2:4])


def test_pairs_add_and_validation():
    a = Pairs(np.zeros((2, 2)), np.ones((2, 2)), 10, 1, 0)
    b = Pairs(np.ones((1, 2)), np.ones((1, 2)), 5, 0, 2)
    c = a + b
    assert c.n_pairs == 3 and c.propagations == 15 and c.n_dropped == 3
    assert c.to_dict()["n_outside"] == 2
    with pytest.raises(ValueError, match="same length"):
        Pairs(np.zeros((2, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        Pairs(np.zeros((2, 2)), np.full((2, 2), np.nan))
