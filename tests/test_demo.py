"""The SAC part of ``make demo`` (``rl_roa.callbacks.demo``) at tiny budgets."""

from __future__ import annotations

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

pytest.importorskip("stable_baselines3")

from rl_roa.callbacks.demo import run_demo  # noqa: E402


def _scalars(result, tag: str) -> list:
    ea = EventAccumulator(str(result.tensorboard_dir), size_guidance={"scalars": 0})
    ea.Reload()
    assert tag in ea.Tags()["scalars"], ea.Tags()["scalars"]
    return ea.Scalars(tag)


def test_demo_logs_coverage_at_each_evaluation(tmp_path, pinned_threads, capsys):
    """Every evaluation's coverage lands in TensorBoard at its timestep, and files exist."""
    result = run_demo(
        tmp_path,
        steps=300,
        roa_every=100,
        learning_starts=100,
        net_arch=(8,),
        max_probe=24,
        ground_truth=False,
    )
    history = result.callback.history
    assert [int(h["timesteps"]) for h in history] == [100, 200, 300]
    events = _scalars(result, "roa/coverage")
    assert [e.step for e in events] == [100, 200, 300]
    np.testing.assert_allclose([e.value for e in events], [h["coverage"] for h in history])
    assert result.callback.failures == 0
    assert result.coverage_figure.is_file()
    assert result.report_path is not None and result.report_path.is_file()
    out = capsys.readouterr().out
    assert "tensorboard --logdir" in out
    assert str(result.coverage_figure) in out


def test_demo_rejects_bad_budgets(tmp_path):
    with pytest.raises(ValueError, match="roa_every"):
        run_demo(tmp_path, steps=100, roa_every=0)


def test_goal_pull_adds_the_distance_in_half_widths():
    """The demo's reward term: -weight * sum(|x - goal| / halfwidth), on top of the env's."""
    import gymnasium as gym
    import rl_roa.envs  # noqa: F401  (registers the ids)
    from rl_roa.callbacks.demo import DEMO_ENV, _GoalPull

    plain = gym.make(DEMO_ENV, reward="shaped")
    pulled = _GoalPull(gym.make(DEMO_ENV, reward="shaped"), 0.3)
    start = {"state": np.array([1.3, 0.2])}
    plain.reset(seed=0, options=start)
    pulled.reset(seed=0, options=start)
    action = np.array([0.1], dtype=np.float32)
    _, r0, *_, info = plain.step(action)
    _, r1, *_ = pulled.step(action)
    goal = plain.unwrapped.goal
    expected = -0.3 * np.sum(np.abs(info["state"] - goal.center) / goal.halfwidth)
    assert r1 - r0 == pytest.approx(expected)
    assert expected < -1.0  # about 3 and 2 half-widths off the hover: the pull is felt


@pytest.mark.slow
def test_demo_coverage_rises_from_zero(tmp_path, pinned_threads):
    """The demo's own settings, stopped at 4,000 steps: 0 at first, then a certificate.

    The run is deterministic for a seed (the callback leaves SAC's random stream alone),
    so this is the first 4,000 steps of ``make demo``'s curve, without the ground truth.
    """
    result = run_demo(tmp_path, steps=4_000, roa_every=1_000, ground_truth=False, verbose=0)
    coverage = [h["coverage"] for h in result.callback.history]
    assert len(coverage) == 4
    assert coverage[0] == 0.0
    assert max(coverage) > 0.1, coverage
