"""RoACallback: model selection by certified coverage, any algorithm, reproducible reports."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import rl_roa.envs  # noqa: F401  (registers rl_roa/... ids)
import torch
from rl_roa.callbacks import RoAAnalysisWarning, RoACallback, StopTrainingOnCoverage
from rl_roa.callbacks.selection import package_versions, policy_sha256
from rl_roa.envs.closed_loop import resolve_system
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from tests.numerics import THREADS
from tests.sb3 import ALGOS, FAST, events, state_dict_copy, tiny_model

torch.set_num_threads(THREADS)
ENV_ID = "rl_roa/Pendulum-v0"


def _grid():
    return resolve_system(ENV_ID).default_grid(16)


class ScriptedRoACallback(RoACallback):
    """Real training, scripted analyses: coverage k is ``coverages[k]`` (None: it fails)."""

    def __init__(self, coverages, **kwargs):
        super().__init__(config={"figure_every": 0, "final_analysis": False}, **kwargs)
        self.coverages = list(coverages)

    def _analyze(self, snap):
        coverage = self.coverages[snap.index - 1]
        if coverage is None:
            raise RuntimeError("scripted failure")
        return {"timesteps": snap.timesteps, "coverage": coverage}, None, None


class SnapshotOnNewBest(BaseCallback):
    """Records, at each new best, the parent's evaluation index, hash and policy weights."""

    def __init__(self):
        super().__init__()
        self.snapshots = []

    def _on_step(self) -> bool:
        parent = self.parent
        self.snapshots.append(
            (
                len(parent.history) - 1,
                parent.best_coverage,
                policy_sha256(self.model.policy),
                state_dict_copy(self.model.policy),
            )
        )
        return True


def _assert_same_weights(policy, weights):
    state = policy.state_dict()
    assert state.keys() == weights.keys()
    for key, value in weights.items():
        assert torch.equal(state[key].cpu(), value), key


def test_best_model_is_the_policy_of_the_highest_coverage(tmp_path):
    snap = SnapshotOnNewBest()
    cb = ScriptedRoACallback(
        # A failure and a tie never make a new best; the tie keeps the earlier model.
        [0.2, 0.5, None, 0.5, 0.3],
        callback_on_new_best=snap,
        eval_freq=60,
        best_model_save_path=tmp_path / "best",
        log_path=tmp_path / "roa",
    )
    assert snap.parent is cb
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    with pytest.warns(RoAAnalysisWarning, match="scripted failure"):
        model.learn(300, callback=cb)
    assert [h["timesteps"] for h in cb.history] == [60, 120, 180, 240, 300]
    assert [s[:2] for s in snap.snapshots] == [(0, 0.2), (1, 0.5)]
    assert (cb.best_coverage, cb.best_eval_index, cb.best_timesteps) == (0.5, 1, 120)
    index, _, sha, weights = snap.snapshots[-1]
    assert cb.best_policy_sha256 == sha == cb.history[index]["policy_sha256"]
    assert cb.best_model_path == tmp_path / "best" / "best_model.zip"

    best = SAC.load(cb.best_model_path, device="cpu")
    _assert_same_weights(best.policy, weights)
    assert policy_sha256(best.policy) == sha
    # Training went on after the best evaluation: the final policy is another one.
    assert policy_sha256(model.policy) != sha
    hist = np.load(tmp_path / "roa" / "evaluations.npz")
    assert list(hist["policy_sha256"]) == [h["policy_sha256"] for h in cb.history]


def test_stop_training_on_coverage_zero_stops_after_first_evaluation(tmp_path):
    stop = StopTrainingOnCoverage(0.0, verbose=1)
    cb = RoACallback(callback_on_new_best=stop, eval_freq=100, config=FAST, grid=_grid())
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    model.learn(2_000, callback=cb)
    assert model.num_timesteps == 100
    assert len(cb.history) == 1 and "error" not in cb.history[0]
    assert cb.best_coverage >= 0.0 and cb.best_eval_index == 0
    assert [e.step for e in events(tmp_path).Scalars("roa/coverage")] == [100]


class CountEvaluations(BaseCallback):
    """``callback_after_eval``: counts its calls, stops training after ``stop_after``."""

    def __init__(self, stop_after: int):
        super().__init__()
        self.calls, self.stop_after = 0, stop_after

    def _on_step(self) -> bool:
        self.calls += 1
        return self.calls < self.stop_after


def test_callback_after_eval_runs_after_every_evaluation_and_may_stop(tmp_path):
    after = CountEvaluations(stop_after=3)
    cb = ScriptedRoACallback([0.1, None, 0.3, 0.4], callback_after_eval=after, eval_freq=50)
    assert after.parent is cb
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    model.learn(1_000, callback=cb)
    assert after.calls == 3 and model.num_timesteps == 150  # a failed evaluation counts too


def test_stop_training_on_coverage_threshold(tmp_path):
    cb = ScriptedRoACallback(
        [0.1, 0.4, 0.3, 0.7, 0.9], callback_on_new_best=StopTrainingOnCoverage(0.6), eval_freq=50
    )
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    model.learn(1_000, callback=cb)
    assert model.num_timesteps == 200  # the 4th evaluation reaches 0.7 >= 0.6
    assert cb.best_coverage == 0.7


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_callback_works_with_continuous_action_algorithms(algo, tmp_path):
    cb = RoACallback(
        eval_freq=128,
        config=FAST,
        grid=_grid(),
        best_model_save_path=tmp_path / "best",
        strict=True,
    )
    model = tiny_model(algo, gym.make(ENV_ID), tmp_path)
    model.learn(256, callback=cb)
    assert model.num_timesteps == 256
    ea = events(tmp_path)
    coverage = ea.Scalars("roa/coverage")
    assert [e.step for e in coverage] == [128, 256]
    assert all(0.0 <= e.value <= 1.0 for e in coverage)
    assert [e.value for e in ea.Scalars("roa/failures")] == [0.0, 0.0]
    best = ALGOS[algo].load(cb.best_model_path, device="cpu")
    assert policy_sha256(best.policy) == cb.history[cb.best_eval_index]["policy_sha256"]


@pytest.mark.parametrize("eval_freq", [120, 100])
def test_report_is_reproducible_and_names_the_final_policy(eval_freq, tmp_path):
    # 120: evaluations at 120, 240, and the final analysis at 300 of the final policy.
    # 100: the one due at 300 falls on the last call, before that step's gradient update:
    # it is deferred to the end of training and sees the final weights.
    cb = RoACallback(
        eval_freq=eval_freq,
        config={"seed": 3, **FAST},
        grid=_grid(),
        log_path=tmp_path / "roa",
        best_model_save_path=tmp_path / "best",
    )
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    model.learn(300, callback=cb)
    model.save(tmp_path / "final")
    final_sha = policy_sha256(SAC.load(tmp_path / "final", device="cpu").policy)

    data = json.loads((tmp_path / "roa" / "report" / "report.json").read_text())
    provenance = data["provenance"]
    assert provenance["versions"] == package_versions()
    assert set(data["provenance"]["versions"]) == {
        "rl_roa",
        "numpy",
        "scipy",
        "torch",
        "gpytorch",
        "stable_baselines3",
        "gymnasium",
    }
    assert all(isinstance(v, str) for v in data["provenance"]["versions"].values())
    assert len(final_sha) == 64
    assert data["extra"]["final_policy_sha256"] == final_sha
    certified = data["history"][-1]["policy_sha256"]
    assert (
        data["provenance"]["policy_sha256"]
        == data["result"]["metadata"]["policy_sha256"]
        == certified
    )
    assert data["extra"]["certifies_final_policy"] is True
    assert certified == final_sha
    steps = [h["timesteps"] for h in cb.history]
    assert steps == ([120, 240, 300] if eval_freq == 120 else [100, 200, 300])
    assert (provenance["tau"], provenance["source"]) == (cb.tau, "probe")
    assert data["metrics"]["confidence"] == provenance["settings"]["confidence"] == 0.95
    assert (
        data["provenance"]["seeds"]["callback"] == 3
        and data["provenance"]["seeds"]["holdout_states"] == 4
    )
    assert data["provenance"]["seeds"]["model"] == 0
    assert data["provenance"]["grid"] == cb.grid.to_dict() == data["result"]["grid"]
    assert len(data["result"]["labels"]) == cb.grid.n_cells
    assert len(data["result"]["morse_nodes"]) >= 1 and "morse_edges" in data["result"]

    # Model selection on the real analyses: the first evaluation of the highest coverage.
    coverages = [h["coverage"] for h in cb.history]
    assert cb.best_eval_index == int(np.argmax(coverages))
    assert data["extra"]["best"]["evaluation"] == cb.best_eval_index
    assert data["extra"]["best"]["coverage"] == max(coverages)
    best = SAC.load(tmp_path / "best" / "best_model.zip", device="cpu")
    assert policy_sha256(best.policy) == cb.history[cb.best_eval_index]["policy_sha256"]


def test_policy_sha256_is_order_free_and_sees_every_weight():
    net = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.Linear(3, 1))
    sha = policy_sha256(net)
    assert sha == policy_sha256(dict(reversed(list(net.state_dict().items()))))
    with torch.no_grad():
        net[1].bias += 1e-6
    assert policy_sha256(net) != sha
    with pytest.raises(TypeError, match="state_dict"):
        policy_sha256([1.0])


@pytest.mark.parametrize(
    ("make", "error"),
    [
        (lambda: StopTrainingOnCoverage(1.5), ValueError),
        (lambda: StopTrainingOnCoverage("0.5"), TypeError),
        (lambda: RoACallback(callback_on_new_best=object()), TypeError),
        (lambda: RoACallback(5_000), TypeError),  # eval_freq is no longer the first argument
    ],
)
def test_selection_validation(make, error):
    with pytest.raises(error):
        make()


def test_stop_training_on_coverage_needs_a_roa_callback(tmp_path):
    model = tiny_model("SAC", gym.make(ENV_ID), tmp_path)
    with pytest.raises(ValueError, match="callback_on_new_best of a RoACallback"):
        model.learn(10, callback=StopTrainingOnCoverage(0.5))
