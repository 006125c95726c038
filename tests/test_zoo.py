"""rl-baselines3-zoo: the recorder as ``env_wrapper`` and the callback from a YAML file."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

pytest.importorskip("rl_zoo3")

YAML = """
Pendulum-v1:
  n_timesteps: 400
  policy: 'MlpPolicy'
  learning_starts: 100
  batch_size: 64
  policy_kwargs: "dict(net_arch=[16])"
  env_wrapper:
    - rl_roa.callbacks.TransitionRecorder:
        capacity: 2000
  callback:
    - rl_roa.callbacks.RoACallback:
        eval_freq: 200
        config:
          subdiv: 8
          source: both
          probe_budget: 2000
          max_probe: 48
          n_holdout: 8
        strict: true
"""


def test_zoo_train_with_recorder_and_callback_from_yaml(tmp_path):
    (tmp_path / "hyperparams.yml").write_text(YAML, encoding="utf-8")
    cmd = [
        sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", "Pendulum-v1",
        "-conf", "hyperparams.yml", "--tensorboard-log", "tb", "-f", "logs", "--seed", "0",
        "--eval-freq", "-1", "--log-interval", "-1",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    (run,) = (tmp_path / "tb" / "Pendulum-v1").iterdir()
    ea = EventAccumulator(str(run), size_guidance={"scalars": 0})
    ea.Reload()
    coverage = ea.Scalars("roa/coverage")
    assert [e.step for e in coverage] == [200, 400]
    assert all(0.0 <= e.value <= 1.0 for e in coverage)
    # The zoo wrapped the training env in the recorder: its transitions reached the fit.
    assert all(e.value > 0 for e in ea.Scalars("roa/recorded_pairs"))
    assert [e.value for e in ea.Scalars("roa/failures")] == [0.0, 0.0]
    assert (run / "roa_report" / "report.json").is_file()
    assert any(Path(tmp_path, "logs", "sac").glob("Pendulum-v1_*/Pendulum-v1.zip"))
