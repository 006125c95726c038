"""The current SB3 policy as a batched closed-loop time-``tau`` map.

Functions and classes
---------------------
resolve_system
    Find the system of an env: declared batched dynamics, else its own simulator.
PolicyFunction
    An SB3 policy as a batched state -> normalised action function.
ClosedLoopMap
    ``phi_tau`` under the policy (the engine's :class:`rl_roa.closed_loop.ClosedLoopMap`,
    re-exported here).

A *system* is any object with the attributes of :class:`rl_roa.envs.base.BenchmarkEnv` that
the analysis needs: ``state_space`` (a ``Box`` X), ``periodic`` (bool mask), ``dt`` (control
period), ``n_substeps`` (integrator steps per control period, one propagation each),
``step_batch(states, actions)`` with actions normalised to [-1, 1], ``obs_from_state(states)``
and optionally ``goal`` (with ``center``) and ``DEFAULT_TAU``.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym
import numpy as np

from rl_roa.closed_loop import ClosedLoopMap
from rl_roa.grid import Grid
from rl_roa.system import SimulatorSystem, UnknownStateError, state_grid

__all__ = ["ClosedLoopMap", "PolicyFunction", "resolve_system", "system_grid"]

_REQUIRED = ("state_space", "periodic", "dt", "step_batch", "obs_from_state")


def _is_system(obj: Any) -> bool:
    return all(hasattr(obj, name) for name in _REQUIRED)


def _make(env_id: str | gym.envs.registration.EnvSpec) -> gym.Env:
    if isinstance(env_id, str) and env_id.startswith("rl_roa/"):
        importlib.import_module("rl_roa.envs")
    try:
        return gym.make(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"cannot make env {env_id!r}: {exc}") from exc


def resolve_system(
    env: gym.Env | str | Any, *, simulator: bool = True, **simulator_kwargs: Any
) -> Any:
    """The :class:`rl_roa.system.System` behind an environment, by what the env offers.

    Tried in this order (DESIGN §4.1):

    1. *declared*: a system object (returned as is), an env whose ``unwrapped`` has the
       system attributes (the ``rl_roa/...`` benchmark envs), or an adapter of
       :mod:`rl_roa.envs` (Gymnasium's ``Pendulum-v1``, ``MountainCarContinuous-v0``);
    2. *simulator-backed* (``simulator=True``): an env whose state can be read and written
       (:class:`rl_roa.system.SimulatorSystem`, which then steps ``env`` itself: pass a
       private instance).

    Parameters
    ----------
    env : gymnasium.Env, str or system
        An env id is made with ``gymnasium.make``.
    simulator : bool, default True
        Allow the simulator-backed path.
    **simulator_kwargs
        Passed to :class:`~rl_roa.system.SimulatorSystem` (``state_space``, ``periodic``,
        ``terminal``, ``goal``).

    Raises
    ------
    rl_roa.system.UnknownStateError
        When no path applies; the message says what to provide.
    """
    if _is_system(env) and not isinstance(env, gym.Wrapper):
        return env
    if isinstance(env, str | gym.envs.registration.EnvSpec):
        env = _make(env)
    if not isinstance(env, gym.Env):
        raise TypeError(f"env must be a gymnasium.Env, an env id or a system, got {env!r}")
    if _is_system(env.unwrapped):
        return env.unwrapped
    try:
        from rl_roa.envs.adapters import adapter_for

        return adapter_for(env)
    except (ImportError, ValueError):
        pass
    if simulator:
        return SimulatorSystem(env, **simulator_kwargs)
    spec = getattr(env, "spec", None)
    raise UnknownStateError(
        f"no batched dynamics for {spec.id if spec else type(env.unwrapped).__name__}: pass "
        "system=... (an object with state_space, periodic, dt, step_batch and obs_from_state), "
        "let the simulator be stepped (an env whose state can be read and written), or use "
        "source='model' (recorded transitions only)"
    )


def system_grid(system: Any, subdiv: int | None = None, memory_limit: int | None = None) -> Grid:
    """Grid of the system's state box (:func:`rl_roa.system.state_grid`)."""
    return state_grid(system, subdiv, memory_limit)


class PolicyFunction:
    """An SB3 policy as a batched state -> action function in the system's action units.

    Parameters
    ----------
    policy : stable_baselines3.common.policies.BasePolicy
        Queried as ``policy.predict(obs, deterministic=True)`` on the whole batch; SB3 returns
        actions in the units of ``policy.action_space`` (squashed policies unscaled, others
        clipped).
    system : object
        Provides ``obs_from_state`` and, optionally, ``action_space``: the units its
        ``step_batch`` takes (normalised [-1, 1] for the ``rl_roa/...`` envs, stock units for
        the adapters of Gymnasium envs). The policy's actions are mapped affinely from the
        policy's action box onto it (the identity when the boxes agree).
    obs_transform : callable, optional
        Applied to the observations before the policy (e.g. a ``VecNormalize``'s
        ``normalize_obs``).
    """

    def __init__(self, policy, system: Any, obs_transform=None) -> None:
        if not hasattr(policy, "predict"):
            raise TypeError(f"policy needs a predict method, got {type(policy).__name__}")
        space = policy.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"the policy's action space must be a Box, got {space}")
        self.policy = policy
        self.system = system
        self.obs_transform = obs_transform
        self.low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        target = getattr(system, "action_space", None)
        if isinstance(target, gym.spaces.Box) and np.all(np.isfinite(target.low)):
            self.sys_low = np.asarray(target.low, dtype=np.float64).reshape(-1)
            self.sys_high = np.asarray(target.high, dtype=np.float64).reshape(-1)
        else:
            self.sys_low, self.sys_high = -np.ones_like(self.low), np.ones_like(self.high)
        if self.sys_low.shape != self.low.shape:
            raise ValueError(
                f"policy actions have {self.low.size} entries, the system's {self.sys_low.size}"
            )
        self.identity = bool(
            np.array_equal(self.low, self.sys_low) and np.array_equal(self.high, self.sys_high)
        )

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Actions for states (N, M), shape (N, U), in the system's action units."""
        obs = self.system.obs_from_state(states)
        if self.obs_transform is not None:
            obs = self.obs_transform(obs)
        actions, _ = self.policy.predict(obs, deterministic=True)
        a = np.asarray(actions, dtype=np.float64).reshape(len(states), -1)
        if self.identity:
            return a
        unit = (a - self.low) / (self.high - self.low)
        return self.sys_low + unit * (self.sys_high - self.sys_low)
