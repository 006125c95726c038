"""Testing a certificate on the true map: counterexample search and GPMG's audit."""

import numpy as np
import pytest

from rl_roa import Grid, Pairs, analyze, gpmg
from rl_roa.counterexamples import Counterexamples, search_counterexamples
from tests.systems import bistable, rk4_flow

GRID = Grid([-2.05, -2.05], [1.95, 1.95], (32, 32))

# A wrong model of the bistable system: one attractor at (1, 0) that draws in all of X.
# Its Morse graph certifies the whole grid, half of which really goes to (−1, 0).
one_attractor = rk4_flow(lambda x: np.stack([1.0 - x[:, 0], -x[:, 1]], axis=1), 1.5, 0.05)


class Counted:
    """A map that counts its calls in ``propagations`` (one per state)."""

    def __init__(self, step):
        self.step, self.propagations = step, 0

    def __call__(self, x):
        self.propagations += len(x)
        return self.step(x)


def _right_certificate(step):
    result = analyze(step, GRID)
    return result, result.attractor_of([1.0, 0.0])


def test_a_false_certificate_is_caught_where_it_is_false():
    result, goal = _right_certificate(one_attractor)
    assert result.coverage(goal) == 1.0  # the wrong model certifies everything
    found = search_counterexamples(bistable, result, goal, 200, rng=np.random.default_rng(0))
    assert found.checked == 200
    # Half of X is the basin of (−1, 0): about half the draws fail, all of them from x < 0.
    assert 70 <= found.failed <= 130
    assert np.all(found.starts[:, 0] < 0.0)
    assert found.precision_bound(0.95) < 0.6
    # Every segment the trajectories ran is data, with the image of the true map.
    np.testing.assert_allclose(bistable(found.pairs.X), found.pairs.Y)


def test_a_true_certificate_passes_and_bounds_its_precision():
    result, goal = _right_certificate(bistable)
    step = Counted(bistable)
    found = search_counterexamples(step, result, goal, 100, rng=np.random.default_rng(1))
    assert found.failed == 0
    assert found.pairs.propagations == step.propagations >= 100  # at least one step each
    # Clopper–Pearson with no failure in n draws: the bound p solves p^n = 1 − c.
    assert found.precision_bound(0.95) == pytest.approx(0.05 ** (1 / 100), rel=1e-9)
    assert np.all(result.labels[GRID.point_to_cell(found.pairs.X)] == goal)


def test_escaping_trajectories_fail():
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (16, 16))
    result = analyze(lambda x: 0.5 * x, grid)
    goal = result.attractor_of([0.0, 0.0])
    found = search_counterexamples(
        lambda x: 3.0 * x, result, goal, 50, rng=np.random.default_rng(2)
    )
    assert found.failed == 50 and found.precision_bound() == 0.0
    assert len(found.pairs.escaped) >= 1


def test_precision_bound_of_no_checks_is_zero():
    none = Pairs(np.empty((0, 2)), np.empty((0, 2)))
    empty = Counterexamples(none, checked=0, failed=0, starts=np.empty((0, 2)))
    assert empty.precision_bound() == 0.0


def test_gpmg_audit_tests_the_final_certificate_and_counts_its_cost():
    step = Counted(bistable)
    run = gpmg(
        step,
        GRID,
        samples=60,
        rounds=2,
        per_round=10,
        checks=5,
        audit=40,
        goal_point=[1.0, 0.0],
        seed=0,
        fit_kwargs={"max_iter": 40},
    )
    assert run.goal is not None
    assert run.pairs.propagations == step.propagations
    # Each round's checks are logged on the entry of the map they tested.
    tested = [h["checked"] for h in run.history if "checked" in h]
    assert tested[:2] == [5, 5] and all(n == 40 for n in tested[2:])
    assert len(tested) >= 3
    assert run.audit is not None and run.audit.checked == 40
    meta = run.analysis.metadata["audit"]
    assert meta["failed"] == run.audit.failed
    assert meta["precision_bound"] == pytest.approx(run.audit.precision_bound(0.95))
    # Sound on this system: nothing of the left basin is certified for the right attractor.
    centers = GRID.cell_centers()
    certified = run.analysis.labels == run.goal
    assert not np.any(certified & (centers[:, 0] < -0.2))


def test_slow_contraction_is_no_counterexample():
    # A true certificate whose trajectories crawl: each τ-step stays in its cell for a
    # while. Crawling is not resting; only a horizon too short could fail them.
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (64, 64))
    step = lambda x: 0.8 * x  # noqa: E731
    result = analyze(step, grid)
    goal = result.attractor_of([0.0, 0.0])
    found = search_counterexamples(
        step, result, goal, 300, horizon=40, rng=np.random.default_rng(3)
    )
    assert found.failed == 0


@pytest.mark.filterwarnings("ignore:the map moves the median cell")  # slow on purpose
def test_a_failing_audit_recomputes_the_map_within_audit_rounds():
    # One τ-step is too short for 0.9 x to bring a state into the Morse set at the origin:
    # every audit fails, so exactly audit_rounds re-analyses, then the last map's test.
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (32, 32))
    step = Counted(lambda x: 0.9 * x)
    run = gpmg(
        step,
        grid,
        samples=40,
        audit=30,
        audit_rounds=2,
        check_horizon=1,
        goal_point=[0.0, 0.0],
        seed=1,
        fit_kwargs={"max_iter": 30},
    )
    assert [h["round"] for h in run.history if h.get("audit")] == [1, 2]
    assert [h["checked"] for h in run.history] == [30, 30, 30]
    # The last downset map still failed, so its strict reading was tested too: it certifies
    # only cells that reach nothing but the attractor, here the Morse set itself, and passes.
    assert run.analysis.rule == "strict"
    assert run.analysis.metadata["rule_fallback"] == "strict"
    assert run.history[-1]["rule_fallback"] == "strict"
    # What the rejected down-set RoA held of X in non-attracting Morse sets, for reports.
    assert 0.0 <= run.history[-1]["recurrent_in_roa_downset"] <= 1.0
    assert run.audit is not None and run.audit.checked == 30 and run.audit.failed == 0
    assert run.pairs.propagations == step.propagations


def _budgeted_run(budget, step=None):
    """GPMG on the bistable system with checks and an audit, under ``budget``."""
    step = Counted(bistable) if step is None else step
    run = gpmg(
        step,
        GRID,
        samples=60,
        rounds=5,
        per_round=10,
        checks=4,
        audit=40,
        budget=budget,
        goal_point=[1.0, 0.0],
        seed=0,
        fit_kwargs={"max_iter": 30},
    )
    return run, step


def test_a_budget_stop_reports_no_audit():
    run, step = _budgeted_run(60 + 15)
    assert run.audit is None and "audit" not in run.analysis.metadata
    assert run.pairs.propagations == step.propagations


def test_a_recurrent_set_passed_through_by_downset_falls_back_to_strict():
    # Gymnasium's undamped Pendulum-v1 under a saturated LQR keeps oscillating for ever near
    # the hanging state: a recurrent set of positive volume that the outer approximation
    # shows as non-attracting, so `downset` certifies it for the upright goal (DESIGN §1.6).
    from rl_roa.envs.adapters import StockPendulumLQR
    from rl_roa.envs.closed_loop import as_system, closed_loop_map, default_grid
    from rl_roa.envs.ground_truth import ground_truth_roa

    from rl_roa.audit import strict_fallback
    from rl_roa.goal import goal_attractor

    system = as_system("Pendulum-v1")
    grid = default_grid(system, subdiv=10)
    ctrl = StockPendulumLQR(system)
    truth = ground_truth_roa("Pendulum-v1", ctrl, grid, use_cache=False, progress=False)
    phi = closed_loop_map("Pendulum-v1", ctrl, tau=1.0)
    result = analyze(phi, grid)
    goal = goal_attractor(result, system.goal.center, system.goal.halfwidth)
    assert result.compare(goal, truth.true_fraction)["false_positive"] > 0.2
    rng = np.random.default_rng(0)
    found = search_counterexamples(phi, result, goal, 100, rng=rng)
    assert found.failed >= 10  # the audit sees it without any ground truth
    strict, second, _ = strict_fallback(phi, result, goal, found, 100, rng=rng)
    assert strict.rule == "strict" and strict.metadata["rule_fallback"] == "strict"
    assert second.failed == 0 and second.precision_bound() > found.precision_bound()
    assert strict.compare(goal, truth.true_fraction)["false_positive"] < 0.01
    # The strict certificate is a subset of the downset one, and still a large share of it.
    assert np.all(result.labels[strict.labels == goal] == goal)
    assert strict.compare(goal, truth.true_fraction)["roa_ratio"] > 0.5


@pytest.mark.parametrize("budget", [75, 97, 140, 400])
def test_the_budget_is_a_hard_cap_on_rounds_checks_and_audit(budget):
    run, step = _budgeted_run(budget)
    assert run.pairs.propagations == step.propagations <= budget
    finished = len(run.history) > 5 and run.audit is not None and not run.audit.budget_cut
    # Either the run ended on its own (rounds done, audit passed in full) or the budget
    # stopped it with less left than one more test step of the audit's draws.
    assert finished or budget - step.propagations < 40


def test_a_test_cut_short_by_the_budget_counts_the_unfinished_as_failed():
    result, goal = _right_certificate(bistable)

    def test(cap):
        step = Counted(bistable)
        out = search_counterexamples(
            step, result, goal, 50, rng=np.random.default_rng(3), max_propagations=cap
        )
        assert step.propagations == out.pairs.propagations
        return out

    full = test(None)
    assert full.failed == 0 and not full.budget_cut
    steps = full.pairs.propagations
    assert steps > 50  # some trajectories need more than one τ-step
    exact = test(steps)  # exactly enough: the same test
    assert not exact.budget_cut and exact.failed == 0 and exact.pairs.propagations == steps
    assert test(0).checked == 0
    few = test(20)  # only 20 of the 50 draws can start
    assert few.budget_cut and few.checked == 20 and few.pairs.propagations <= 20
    cut = test(steps - 1)  # all start; the last step pays for all running but one
    assert cut.budget_cut and cut.checked == 50 and cut.pairs.propagations == steps - 1
    assert cut.cut == 1 and cut.failed == 1  # the one stopped is a failure, not a pass
    assert cut.precision_bound() < full.precision_bound()
    with pytest.raises(ValueError, match="step_cost"):
        search_counterexamples(bistable, result, goal, 5, rng=np.random.default_rng(0), step_cost=0)


class CountedSteps(Counted):
    """Five propagations a state, declared like ClosedLoopMap.steps_per_call."""

    steps_per_call = 5

    def __call__(self, x):
        self.propagations += 5 * len(x)
        return self.step(x)


@pytest.mark.parametrize("budget", [400, 700, 1000])
def test_a_map_that_declares_its_cost_is_held_to_the_budget(budget):
    run, step = _budgeted_run(budget, CountedSteps(bistable))
    assert run.pairs.propagations == step.propagations <= budget
    assert run.pairs.n_pairs >= min(60, budget // 5) - 5  # the initial states fit (few exit)


def test_an_audit_cut_by_the_budget_is_reported_as_cut():
    run, step = _budgeted_run(200)
    assert step.propagations <= 200
    audit = run.analysis.metadata["audit"]
    assert run.audit is not None and run.audit.budget_cut and audit["budget_cut"]
    assert audit["cut"] == run.audit.cut > 0 and audit["failed"] >= audit["cut"]
    assert "rule_fallback" not in run.history[-1]  # no second test without budget
    assert run.audit.summary()["audit_cut"] == run.audit.cut
