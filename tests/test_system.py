"""Defaults found from data (rl_roa.system) and the nearest-escape rule of GPMap."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rl_roa import Grid
from rl_roa.maps import nearest_is_escaped
from rl_roa.system import (
    ObservationModel,
    auto_tau,
    box_rule,
    infer_box,
    termination_rule,
    visited_states,
)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_esc=st.integers(1, 6),
    n_kept=st.integers(0, 6),
    periodic=st.lists(st.booleans(), min_size=2, max_size=2),
)
def test_nearest_escape_matches_brute_force(seed, n_esc, n_kept, periodic):
    rng = np.random.default_rng(seed)
    grid = Grid([-np.pi, -2.0], [np.pi, 2.0], (8, 16), periodic)
    esc = rng.uniform(grid.lower, grid.upper, (n_esc, 2))
    kept = rng.uniform(grid.lower, grid.upper, (n_kept, 2))
    got = nearest_is_escaped(grid, np.arange(grid.n_cells), esc, kept)
    c = grid.cell_centers()

    def dist(p):  # in cell widths, wrapped on periodic dims
        d = np.abs(grid.wrap_difference(c[:, None, :] - p[None]) / grid.width)
        return np.sqrt((d**2).sum(-1)).min(axis=1)

    d_esc = dist(esc)
    d_kept = dist(kept) if n_kept else np.full(len(c), np.inf)
    clear = np.abs(d_esc - d_kept) > 1e-9  # ties may go either way
    np.testing.assert_array_equal(got[clear], (d_esc < d_kept)[clear])


def test_observation_model_is_exact_for_trig_observations():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-np.pi, np.pi, 300), rng.uniform(-8, 8, 300)])
    obs = np.column_stack([np.cos(x[:, 0]), np.sin(x[:, 0]), x[:, 1]]).astype(np.float32)
    model = ObservationModel.fit(x, obs, [True, False])
    assert model.degree == 1 and model.relative_error < 1e-6
    np.testing.assert_allclose(model(x[:5]), obs[:5], atol=1e-5)
    with pytest.raises(ValueError, match="too few"):
        ObservationModel.fit(x[:3], obs[:3], [True, False])


def test_infer_box_is_robust_and_widened():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (10_000, 2))
    x[0] = [1e6, -1e6]  # an outlier does not stretch the box
    lo, hi = infer_box(x)
    np.testing.assert_allclose(lo, -1.2, atol=0.02)
    np.testing.assert_allclose(hi, 1.2, atol=0.02)


def test_termination_rule_reads_the_rewards():
    term = np.array([False] * 9 + [True])
    assert termination_rule(term, np.r_[np.full(9, -0.1), 100.0]) == "continue"  # the flag
    assert termination_rule(term, np.r_[np.ones(9), 0.0]) == "sink"  # the pole fell
    assert termination_rule(np.zeros(10, bool), np.zeros(10)) == "sink"


def test_auto_tau_is_the_first_period_that_moves_two_cells():
    grid = Grid([0.0], [1.28], (128,))  # cells of 0.01
    x = np.full((5, 1), 0.1)
    tau, moved = auto_tau(lambda s: s + 0.007, grid, x, 0.5)  # 0.7 cells a period
    assert tau == pytest.approx(1.5) and moved == pytest.approx(2.1)


def _episodes(lengths, fail, dt=0.1):
    """Recorded rows of episodes of the given lengths; state = (episode, step)."""
    rows = [(e, k) for e, n in enumerate(lengths) for k in range(n)]
    x = np.array(rows, dtype=np.float64)
    last = np.r_[np.diff(x[:, 0]) != 0, True]
    return {
        "states": x,
        "next_states": x + [0.0, 1.0],
        "terminated": last & np.repeat(fail, lengths),
        "truncated": last & ~np.repeat(fail, lengths),
        "dt": np.full(len(x), dt),
    }


def test_visited_states_keep_those_an_episode_went_on_from_long_enough():
    # dt 0.1: 5 s are 50 steps. A failing episode of 80 steps keeps its first 30 states; an
    # episode that was truncated (no failure) keeps all of its states.
    tr = _episodes([80, 40, 60], np.array([True, True, False]))
    x, survival = visited_states(tr)
    assert survival == 5.0
    from_first = x[x[:, 0] == 0]
    assert from_first[:, 1].min() == 0 and from_first[:, 1].max() == 31  # steps 0-30, + next
    assert not np.any(x[:, 0] == 1)  # 40 steps then a fall: never 5 s ahead
    assert np.sum(x[:, 0] == 2) == 2 * 60  # the truncated episode: every state and its next
    # Success terminations (failures=False): every state an episode went on from.
    assert len(visited_states(tr, failures=False)[0]) == 180 + 180 - 2


def test_visited_states_halve_the_survival_while_the_policy_fails_early():
    tr = _episodes([20] * 10, np.ones(10, bool))  # every episode falls after 2 s
    x, survival = visited_states(tr)
    assert survival == 1.25  # 5 s, 2.5 s: too few states; 1.25 s: 8 of 20 each
    assert x[:, 1].max() == 8  # steps 0-7 and their next states
    tr = _episodes([1] * 10, np.ones(10, bool))  # falls at once: every state an episode left
    assert visited_states(tr)[1] is None
    assert box_rule(None) == "states an episode went on from"
    assert box_rule(1.25) == "states an episode went on from for at least 1.25 s before a failure"
