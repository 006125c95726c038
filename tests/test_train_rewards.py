"""The reward wrappers of train/policies/train_policy.py that made the committed policies."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import rl_roa.envs  # noqa: F401  (registers rl_roa/... ids)

_PATH = Path(__file__).resolve().parents[1] / "train" / "policies" / "train_policy.py"
_spec = importlib.util.spec_from_file_location("train_policy", _PATH)
train_policy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(train_policy)


def _reward(env: gym.Env, state, action) -> float:
    env.reset(seed=0, options={"state": state})
    return env.step(np.asarray(action, dtype=np.float32))[1]


def test_idle_penalty_charges_standing_still_outside_the_goal_only():
    env = train_policy.IdlePenalty(gym.make("rl_roa/Ackermann-v1", reward="sparse"), 2.0)
    assert _reward(env, [5.0, 5.0, 1.0], [-0.7, 0.3]) == -1.0 - 2.0  # parked away: charged
    assert _reward(env, [5.0, 5.0, 1.0], [-0.4, 0.3]) == -1.0  # driving: sparse only
    assert _reward(env, [0.2, 0.1, 3.0], [-1.0, 0.0]) == 0.0  # parked in the goal: free
    with pytest.raises(ValueError, match="standstill"):
        train_policy.IdlePenalty(gym.make("rl_roa/Pendulum-v0"), 2.0)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="weight"):
            train_policy.IdlePenalty(gym.make("rl_roa/Ackermann-v1"), bad)


def test_goal_shaping_skips_the_free_heading():
    v1 = train_policy.GoalShaping(gym.make("rl_roa/Ackermann-v1", reward="sparse"), 10.0)
    v0 = train_policy.GoalShaping(gym.make("rl_roa/Ackermann-v0", reward="sparse"), 10.0)
    parked = [-1.0, 0.0]  # V = 0 on both: the state stays
    expected = -1.0 - 10.0 * (4.0 / 20.0) ** 2
    assert _reward(v1, [4.0, 0.0, 0.0], parked) == pytest.approx(expected)
    assert _reward(v1, [4.0, 0.0, 3.0], parked) == pytest.approx(expected)  # heading free
    assert _reward(v0, [4.0, 0.0, 3.0], parked) < expected  # v0 shapes the heading too
