"""The empirical check of every certificate: simulate the true env from certified cells."""

import gymnasium as gym
import numpy as np
import pytest
import rl_roa.envs  # noqa: F401  (registers the envs)
import torch
from rl_roa.callbacks import RoACallback
from rl_roa.callbacks.roa_callback import RoAAnalysisWarning
from rl_roa.envs.closed_loop import default_grid

from tests.numerics import THREADS
from tests.sb3 import FAST, events, tiny_model

ENV_ID = "rl_roa/Pendulum-v0"
torch.set_num_threads(THREADS)


class WrongGoal(RoACallback):
    """Deliberately broken: calls the largest attractor the goal's, wherever it is."""

    def _goal_node(self, result, snap):
        if not result.attractors:
            return None, "no attractor"
        return max(result.attractors, key=result.coverage), ""


def test_a_wrong_certificate_is_caught_and_flagged(tmp_path):
    cb = WrongGoal(
        eval_freq=300,
        config={"certificate_checks": 24, **FAST},
        grid=default_grid(ENV_ID, subdiv=10),
    )
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    with pytest.warns(RoAAnalysisWarning, match="certificate is not trustworthy"):
        model.learn(300, callback=cb)
    (entry,) = [h for h in cb.history if "error" not in h]
    # An untrained policy reaches the upright goal from (almost) nowhere.
    assert entry["empirical_precision"] < cb.config.confidence
    assert entry["certificate_flag"] == 1
    logged = events(tmp_path).Scalars("roa/empirical_precision")
    assert [e.step for e in logged] == [300]
    assert logged[0].value == pytest.approx(entry["empirical_precision"])


def test_precision_is_one_where_the_goal_attractor_is_certified(tmp_path):
    cb = RoACallback(
        eval_freq=300,
        config={"certificate_checks": 24, **FAST},
        grid=default_grid(ENV_ID, subdiv=10),
    )
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    model.learn(300, callback=cb)
    (entry,) = [h for h in cb.history if "error" not in h]
    if entry["goal_node"] is None:
        # No certificate at all: nothing to check, nothing logged.
        assert "empirical_precision" not in entry
    else:
        assert entry["empirical_precision"] >= cb.config.confidence
    assert np.isfinite(entry["propagations"])


def test_audit_logs_a_precision_bound_and_pays_for_it(tmp_path):
    # The hanging state as the goal: an untrained policy lets the pendulum hang, so there
    # is a certificate for the audit (reach the certified attractor's Morse set) to test.
    grid = default_grid(ENV_ID, subdiv=10)
    hanging = [np.pi, 0.0]
    # A point goal's attractor must lie within max(2 cells, 5 % of X) of it: at the env's
    # tau this coarse GP's hanging attractor is most of X, at tau="auto" (longer horizons
    # until the images gather) it is 2 cells.
    settings = {"grid": grid, "goal": hanging}
    plain = RoACallback(eval_freq=300, config={"tau": "auto", **FAST}, **settings)
    audited = RoACallback(eval_freq=300, config={"tau": "auto", "audit": 16, **FAST}, **settings)
    for cb, sub in ((plain, "plain"), (audited, "audited")):
        tiny_model("SAC", gym.make(ENV_ID), tmp_path / sub).learn(300, callback=cb)
    (a,) = [h for h in audited.history if "error" not in h]
    (p,) = [h for h in plain.history if "error" not in h]
    assert a["goal_node"] is not None
    # All 16 trajectories reach the hanging Morse set: a clean audit's bound.
    assert a["counterexamples"] == 0
    assert a["precision_bound"] == pytest.approx(0.05 ** (1 / 16))
    assert a["propagations"] > p["propagations"]
    assert "precision_bound" not in p
    logged = events(tmp_path / "audited").Scalars("roa/precision_bound")
    assert [e.step for e in logged] == [300]
    assert logged[0].value == pytest.approx(a["precision_bound"])
