"""Helpers for tests that train SB3 models: tiny models and TensorBoard read-back."""

from __future__ import annotations

from pathlib import Path

import torch
from sb3_contrib import TQC
from stable_baselines3 import A2C, DDPG, PPO, SAC, TD3
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

#: Small but real RoACallback settings: a small probe set, few hold-out pairs.
FAST = {"probe_budget": 2_000, "max_probe": 48, "n_holdout": 8, "max_recorded_pairs": 64}
ALGOS = {"SAC": SAC, "TD3": TD3, "DDPG": DDPG, "TQC": TQC, "PPO": PPO, "A2C": A2C}
ON_POLICY = ("PPO", "A2C")


def tiny_model(algo: str, env, tmp_path: Path, **kwargs):
    """A tiny ``algo`` model (``net_arch=[16]``) logging to ``tmp_path / "tb"``."""
    if algo == "PPO":
        defaults = {"n_steps": 64, "batch_size": 64, "n_epochs": 1}
    elif algo == "A2C":
        defaults = {"n_steps": 16}
    else:
        defaults = {"learning_starts": 100, "batch_size": 64}
    return ALGOS[algo](
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [16]},
        tensorboard_log=str(tmp_path / "tb"),
        seed=0,
        device="cpu",
        **{**defaults, **kwargs},
    )


def events(tmp_path: Path) -> EventAccumulator:
    """The loaded events of the only TensorBoard run under ``tmp_path / "tb"``."""
    (run,) = (tmp_path / "tb").iterdir()
    ea = EventAccumulator(str(run), size_guidance={"scalars": 0, "images": 0})
    ea.Reload()
    return ea


def state_dict_copy(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A detached CPU copy of a policy's weights."""
    return {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()}
