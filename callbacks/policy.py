"""A saved Stable-Baselines3 policy (``.zip``) as a batched controller of an env's system.

Functions
---------
load_sb3_model
    Load an SB3 model zip, with the algorithm read from the zip (or tried in turn).
policy_controller
    The loaded policy closed over an env's batched dynamics: states (N, M) -> actions (N, U),
    deterministic, in the system's normalised action units.

This is what ``rl-roa analyze --controller path.zip`` and the "Learned" rows of
``rl-roa benchmark`` use (:func:`rl_roa.apps.inputs.load_controller`).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from rl_roa.callbacks.closed_loop import PolicyFunction, resolve_system

__all__ = ["ALGORITHMS", "load_sb3_model", "policy_controller", "saved_algorithm"]

#: SB3 algorithms tried, in this order, when the zip does not name its own.
ALGORITHMS: tuple[str, ...] = ("SAC", "TD3", "PPO", "DDPG", "A2C")


def saved_algorithm(path: str | Path) -> str | None:
    """The SB3 algorithm that saved a model zip, read from its ``data`` entry.

    Parameters
    ----------
    path : str or Path
        A zip written by ``model.save``.

    Returns
    -------
    str or None
        E.g. ``"SAC"`` (from the policy class's module ``stable_baselines3.sac.policies``), or
        None when the zip does not say (the caller then tries :data:`ALGORITHMS`).
    """
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data").decode("utf-8"))
    except (KeyError, ValueError, UnicodeDecodeError):
        return None
    policy_class = data.get("policy_class")
    module = policy_class.get("__module__", "") if isinstance(policy_class, dict) else ""
    parts = str(module).split(".")
    if len(parts) >= 2 and parts[0] == "stable_baselines3":
        name = parts[1].upper()
        if name in ALGORITHMS:
            return name
    return None


def load_sb3_model(path: str | Path, algo: str | None = None, device: str = "cpu") -> Any:
    """Load a Stable-Baselines3 model saved with ``model.save``.

    Parameters
    ----------
    path : str or Path
        The ``.zip`` file.
    algo : str, optional
        ``"SAC"``, ``"TD3"``, ``"PPO"``, ``"DDPG"`` or ``"A2C"``; default: read from the zip
        (:func:`saved_algorithm`), else each of :data:`ALGORITHMS` is tried in turn.
    device : str, default "cpu"
        Torch device of the loaded policy.

    Returns
    -------
    stable_baselines3.common.base_class.BaseAlgorithm

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    ValueError
        When ``path`` is not a zip, ``algo`` is unknown, or no algorithm can load it.
    """
    import stable_baselines3 as sb3

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no SB3 model at {p}")
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{p} is not a zip file written by an SB3 model's save()")
    if algo is not None:
        if not isinstance(algo, str) or algo.upper() not in ALGORITHMS:
            raise ValueError(f"algo must be one of {ALGORITHMS}, got {algo!r}")
        candidates: tuple[str, ...] = (algo.upper(),)
    else:
        found = saved_algorithm(p)
        candidates = (found,) if found else ALGORITHMS
    errors = []
    for name in candidates:
        try:
            return getattr(sb3, name).load(p, device=device)
        except Exception as exc:  # noqa: BLE001 - reported below, with every attempt
            errors.append(f"{name}: {type(exc).__name__}: {exc}")
    raise ValueError(f"could not load {p} as an SB3 model ({'; '.join(errors)})")


def policy_controller(
    path: str | Path,
    env_id: str | gym.Env | Any,
    *,
    algo: str | None = None,
    device: str = "cpu",
) -> PolicyFunction:
    """A saved SB3 policy as a batched, deterministic controller of an env's system.

    Parameters
    ----------
    path : str or Path
        Model zip (``model.save``) of SAC, TD3, PPO, DDPG or A2C with a ``Box`` action space.
    env_id : str, gymnasium.Env or system
        The environment the policy controls (see :func:`rl_roa.envs.closed_loop.resolve_system`);
        its ``obs_from_state`` turns states into the policy's observations.
    algo : str, optional
        See :func:`load_sb3_model`.
    device : str, default "cpu"

    Returns
    -------
    PolicyFunction
        ``controller(states)`` maps states (N, M) to actions (N, U) in the system's
        normalised action units (``policy.predict(obs, deterministic=True)``, mapped from the
        policy's action box). Extra attributes: ``model`` (the loaded SB3 model), ``path``
        and ``algo``.

    Raises
    ------
    ValueError
        When the policy's observation shape differs from the system's observations (e.g. a
        policy trained with ``trig_obs=True`` on a system built without), or the model
        cannot be loaded.
    TypeError
        When the policy's action space is not a ``Box``.

    Examples
    --------
    >>> controller = policy_controller("train/policies/pendulum_sac.zip",
    ...                                "rl_roa/Pendulum-v0")  # doctest: +SKIP
    >>> controller(np.zeros((5, 2))).shape  # doctest: +SKIP
    (5, 1)
    """
    system = resolve_system(env_id)
    model = load_sb3_model(path, algo=algo, device=device)
    m = int(np.asarray(system.state_space.low).size)
    probe = np.asarray(system.obs_from_state(np.asarray(system.state_space.low)[None, :m]))
    obs_space = model.observation_space
    if not isinstance(obs_space, gym.spaces.Box):
        raise TypeError(f"the policy's observation space must be a Box, got {obs_space}")
    if tuple(probe.shape[1:]) != tuple(obs_space.shape):
        raise ValueError(
            f"{path}: the policy observes shape {obs_space.shape}, the system of {env_id!r} "
            f"gives observations of shape {probe.shape[1:]} (trained on another env or with "
            "other observation options?)"
        )
    controller = PolicyFunction(model.policy, system)
    controller.model = model
    controller.path = Path(path)
    controller.algo = type(model).__name__
    return controller
