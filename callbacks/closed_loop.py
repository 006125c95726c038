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

from typing import Any

import gymnasium as gym
import numpy as np
from rl_roa.envs.closed_loop import resolve_system

from rl_roa.closed_loop import ClosedLoopMap
from rl_roa.system import state_grid

__all__ = ["ClosedLoopMap", "PolicyFunction", "resolve_system", "system_grid"]

#: The grid of a system's box (:func:`rl_roa.system.state_grid`), under the callback's name.
system_grid = state_grid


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
