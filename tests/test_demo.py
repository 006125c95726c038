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


def test_demo_logs_coverage_at_each_evaluation(tmp_path, one_thread, capsys):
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
