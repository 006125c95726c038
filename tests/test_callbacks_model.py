"""RoACallback(source="model"): certificates from the recorded transitions alone."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import rl_roa.envs  # noqa: F401  (registers rl_roa/... ids)
import torch
from rl_roa.callbacks import RoACallback, TransitionRecorder
from rl_roa.envs.closed_loop import resolve_system

from rl_roa import Grid
from tests.numerics import THREADS
from tests.sb3 import events, tiny_model

torch.set_num_threads(THREADS)
ENV_ID = "rl_roa/Pendulum-v0"


def test_model_source_spends_no_propagation_and_logs_every_evaluation(tmp_path):
    env = TransitionRecorder(gym.make(ENV_ID))
    grid = resolve_system(ENV_ID).default_grid(16)
    cb = RoACallback(
        eval_freq=200,
        config={"source": "model", "model_pairs": 60, "figure_every": 0},
        grid=grid,
        strict=True,
    )
    model = tiny_model("SAC", env, tmp_path)
    model.learn(400, callback=cb)
    ea = events(tmp_path)
    coverage = ea.Scalars("roa/coverage")
    assert [e.step for e in coverage] == [200, 400]
    assert all(0.0 <= e.value <= 1.0 for e in coverage)
    assert [e.value for e in ea.Scalars("roa/propagations")] == [0.0, 0.0]
    rmse = [e.value for e in ea.Scalars("roa/model_rmse")]
    assert len(rmse) == 2 and all(np.isfinite(rmse)) and all(r > 0 for r in rmse)
    share = [e.value for e in ea.Scalars("roa/extrapolating_share")]
    assert all(0.0 <= v <= 1.0 for v in share)
    # The model saw the transitions recorded so far: 200, then 400 of them.
    assert [h["recorded_pairs"] for h in cb.history] == [200, 400]
    assert cb.total_propagations == 0
    assert cb.last_result.metadata["source"] == "model"
    assert cb.last_result.metadata["model"]["n_fit"] == 60


def test_model_source_needs_the_recorder(tmp_path):
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    cb = RoACallback(eval_freq=100, config={"source": "model"})
    with pytest.raises(ValueError, match="TransitionRecorder"):
        model.learn(100, callback=cb)


@pytest.mark.parametrize("override", [None, "escape"])
def test_model_source_follows_the_systems_bounds_rule(tmp_path, override):
    # Stock Pendulum-v1 clips its speed to X's bound: the model map clamps too, unless the
    # user says otherwise.
    env = TransitionRecorder(gym.make("Pendulum-v1"))
    grid = resolve_system("Pendulum-v1").default_grid(8)
    cb = RoACallback(
        eval_freq=200,
        config={
            "source": "model",
            "model_pairs": 40,
            "figure_every": 0,
            "outside": override,
        },
        grid=grid,
        strict=True,
    )
    tiny_model("SAC", env, tmp_path).learn(200, callback=cb)
    assert cb.last_result.metadata["model"]["outside"] == (override or "clip")
    assert cb.total_propagations == 0


def test_model_map_kwargs_are_checked_up_front():
    with pytest.raises(ValueError, match="unknown \\['seed'\\]"):
        RoACallback(config={"source": "model", "model_map_kwargs": {"seed": 3}})
    # The accepted keys are closed_loop_map's own, less what the callback sets itself.
    import inspect

    from rl_roa.callbacks.roa_callback import MODEL_MAP_KEYS

    from rl_roa.gp.dynamics import DynamicsModel

    params = set(inspect.signature(DynamicsModel.closed_loop_map).parameters)
    # corners and outside are fields of the config.
    own = {"self", "controller", "tau", "confidence", "seed", "corners", "outside"}
    assert params - own == MODEL_MAP_KEYS


def test_model_source_never_clamps_onto_a_grid_smaller_than_x():
    # Clamping onto X is the stock step's own rule; onto a smaller grid it would keep states
    # that truly leave it.
    from rl_roa.gp.dynamics import system_outside

    system = resolve_system("Pendulum-v1")
    assert system_outside(system, system.default_grid(8)) == "clip"
    half = Grid([-np.pi, -4.0], [np.pi, 4.0], (8, 8), periodic=[True, False])
    assert system_outside(system, half) == "escape"
    assert (
        system_outside(resolve_system(ENV_ID), resolve_system(ENV_ID).default_grid(8)) == "escape"
    )
