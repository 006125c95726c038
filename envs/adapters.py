"""State adapters for Gymnasium's own ``Pendulum-v1`` and ``MountainCarContinuous-v0``.

A :class:`StateAdapter` gives a stock env what the engine needs: the state box X and periodic
mask, a goal region, reading and writing the true state (``env.unwrapped.state``), the
observation of a batch of states (to query a policy trained on the stock env), and batched
dynamics equal to the stock ``step``. Actions are in the **stock** action units (torque in
[-2, 2] for the pendulum, force in [-1, 1] for the car), as a stock-trained policy outputs them.

>>> import gymnasium as gym
>>> env = gym.make("Pendulum-v1")
>>> ad = adapter_for(env)
>>> _ = env.reset(seed=0)
>>> ad.set_state(env, [0.5, 0.0])
>>> ad.get_state(env).tolist()
[0.5, 0.0]
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import scipy.linalg
from gymnasium import spaces
from rl_roa.envs.base import BoxGoal, in_box, wrap_states
from rl_roa.envs.mountain_car import MAX_SPEED, mountain_car_update

__all__ = [
    "StateAdapter",
    "PendulumV1Adapter",
    "StockPendulumLQR",
    "MountainCarContinuousAdapter",
    "StateAccessWrapper",
    "ObservationPolicy",
    "adapter_for",
    "ADAPTERS",
]


class StateAdapter:
    """Base class: the engine's view of a stock Gymnasium env (see the module docstring).

    Attributes
    ----------
    env_id : str
    state_space : gymnasium.spaces.Box
        The box X used for analysis.
    periodic : ndarray of bool
    goal : BoxGoal
    dt, sim_dt : float
        One stock step; one propagation per step (``n_substeps = 1``).
    action_space : gymnasium.spaces.Box
        The stock action space.
    model_outside : {"escape", "clip"}
        What a learned model's step beyond X means (``DynamicsModel.closed_loop_map``'s
        ``outside``): ``"clip"`` where the stock step itself clamps the state onto X's
        bounds, so that a model overshooting a bound by its error does not "escape".
    """

    env_id: str = ""
    n_substeps = 1
    model_outside = "escape"

    def __init__(self, env: gym.Env | None = None) -> None:
        if env is None:
            env = gym.make(self.env_id)
        self.stock = env.unwrapped
        self.action_space = env.action_space

    # -- state access
    def get_state(self, env: gym.Env) -> np.ndarray:
        """The true state of a stock env, periodic coordinates wrapped (float64, (M,))."""
        state = getattr(env.unwrapped, "state", None)
        if state is None:
            raise RuntimeError("the env has no state yet: call reset() first")
        return self.wrap(np.asarray(state, dtype=np.float64)[None])[0]

    def set_state(self, env: gym.Env, state) -> None:
        """Write ``state`` (M,) into a stock env after ``reset`` (ValueError outside X)."""
        x = np.asarray(state, dtype=np.float64)
        m = self.state_space.shape[0]
        if x.shape != (m,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state must be a finite array of shape ({m},), got {state!r}")
        if not self.in_state_space(x[None])[0]:
            raise ValueError(f"state {x.tolist()} lies outside X of {self.env_id}")
        env.unwrapped.state = self._stock_state(x)

    def _stock_state(self, x: np.ndarray) -> np.ndarray:
        return x.copy()

    def wrap(self, states) -> np.ndarray:
        """Wrap periodic coordinates into X."""
        return wrap_states(states, self.state_space.low, self.state_space.high, self.periodic)

    def in_state_space(self, states) -> np.ndarray:
        """Finite and inside X along non-periodic dims, (N,)."""
        return in_box(states, self.state_space.low, self.state_space.high, self.periodic)

    # -- batched model
    def obs_from_state(self, states) -> np.ndarray:
        """Stock observations of a batch of states (N, M), float32."""
        raise NotImplementedError

    def step_batch(self, states, actions, n_substeps: int | None = None) -> np.ndarray:
        """Stock dynamics on a batch (N, M) x (N, U), ``n_substeps`` stock steps (default 1)."""
        x = np.asarray(states)
        a = np.asarray(actions)
        m = self.state_space.shape[0]
        if x.ndim != 2 or x.shape[1] != m or a.shape != (x.shape[0], 1):
            raise ValueError(f"need states (N, {m}) and actions (N, 1), got {x.shape}, {a.shape}")
        for _ in range(1 if n_substeps is None else int(n_substeps)):
            x = self._stock_step(x, a)
        return self.wrap(x)

    def _stock_step(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        """Parameters of the stock physics (JSON-ready; part of cache keys)."""
        return {}

    def default_grid(self, shape):
        """An :class:`rl_roa.Grid` of X."""
        from rl_roa.grid import Grid

        return Grid(self.state_space.low, self.state_space.high, shape, self.periodic)

    def wrap_env(self, env: gym.Env) -> StateAccessWrapper:
        """``env`` wrapped so that ``reset(options={"state": x})`` and ``info["state"]`` work."""
        return StateAccessWrapper(env, self)

    @property
    def ENV_ID(self) -> str:  # noqa: N802 (mirrors BenchmarkEnv.ENV_ID)
        """The stock env id."""
        return self.env_id


class PendulumV1Adapter(StateAdapter):
    """``Pendulum-v1``: state ``(theta, theta_dot)``, theta = 0 upright.

    X = [-pi, pi) x [-8, 8] with theta periodic (the stock env keeps theta unwrapped; the
    adapter wraps it). Goal ``|theta|, |theta_dot| <= 0.1``. Reads g, m, l, dt and the bounds
    from the env it was made from.
    """

    env_id = "Pendulum-v1"
    model_outside = "clip"  # the stock step clips the speed to +-8, X's bound

    def __init__(self, env: gym.Env | None = None) -> None:
        super().__init__(env)
        s = self.stock
        self.g, self.m, self.l = float(s.g), float(s.m), float(s.l)
        self.max_speed, self.max_torque = float(s.max_speed), float(s.max_torque)
        self.dt = self.sim_dt = float(s.dt)
        self.state_space = spaces.Box(
            np.array([-np.pi, -self.max_speed]), np.array([np.pi, self.max_speed]), dtype=np.float64
        )
        self.periodic = np.array([True, False])
        self.goal = BoxGoal(
            np.zeros(2), np.array([0.1, 0.1]), self.periodic, np.array([2 * np.pi, 1])
        )

    def obs_from_state(self, states):
        """``(cos theta, sin theta, theta_dot)`` as float32 (N, 3)."""
        x = np.atleast_2d(np.asarray(states, dtype=np.float64))
        return np.stack([np.cos(x[:, 0]), np.sin(x[:, 0]), x[:, 1]], axis=1).astype(np.float32)

    def _stock_step(self, x, a):
        th, thdot = x[:, 0], x[:, 1]
        u = np.clip(a[:, 0], -self.max_torque, self.max_torque)
        acc = 3 * self.g / (2 * self.l) * np.sin(th) + 3.0 / (self.m * self.l**2) * u
        newthdot = np.clip(thdot + acc * self.dt, -self.max_speed, self.max_speed)
        newth = th + newthdot * self.dt
        return np.stack([newth, newthdot], axis=1).astype(np.float64, copy=False)

    def params(self):
        """Stock physical parameters."""
        return {"g": self.g, "m": self.m, "l": self.l, "dt": self.dt, "max_speed": self.max_speed}


class StockPendulumLQR:
    """Saturated discrete-time LQR (Q = I, R = 1) of stock ``Pendulum-v1``, torque units.

    From the Euler linearisation of the stock update at the upright state; no controller
    ships with Gymnasium, and this is the analytic reference the model-source benchmark and
    the tests use.
    """

    name = "lqr"

    def __init__(self, adapter: PendulumV1Adapter | None = None) -> None:
        ad = PendulumV1Adapter() if adapter is None else adapter
        dt, a, b = ad.dt, 3 * ad.g / (2 * ad.l), 3 / (ad.m * ad.l**2)
        A = np.array([[1 + a * dt**2, dt], [a * dt, 1.0]])
        B = np.array([[b * dt**2], [b * dt]])
        P = scipy.linalg.solve_discrete_are(A, B, np.eye(2), np.eye(1))
        self.K = np.linalg.solve(np.eye(1) + B.T @ P @ B, B.T @ P @ A)
        self.u_max = ad.max_torque

    def __call__(self, states) -> np.ndarray:
        """Torques (N, 1) for states (N, 2), the angle wrapped first."""
        x = np.array(states, dtype=np.float64)
        x[:, 0] = np.mod(x[:, 0] + np.pi, 2 * np.pi) - np.pi
        return np.clip(-x @ self.K.T, -self.u_max, self.u_max)

    def config(self) -> dict[str, Any]:
        """What identifies the controller (the ground-truth cache key uses it)."""
        return {"name": "stock-pendulum-lqr", "K": self.K.tolist()}


class MountainCarContinuousAdapter(StateAdapter):
    """``MountainCarContinuous-v0``: state ``(x, x_dot)`` in X = [-1.2, 0.6] x [-0.07, 0.07].

    The stock env stores its state as float32 after each step; :meth:`step_batch` keeps the
    dtype of the states it is given (float32 states reproduce the stock arithmetic bit for
    bit). One stock step counts as 0.1 s (DESIGN §3). Goal: ``x >= 0.45`` (the stock goal
    also asks ``x_dot >= 0``, which the adapter drops: the paper's goal is a position).
    """

    env_id = "MountainCarContinuous-v0"
    # The stock step clips speed, then position, to X's bounds (its reset of the speed at
    # the left wall is not a clamp: the model learns it from data).
    model_outside = "clip"
    dt = sim_dt = 0.1

    def __init__(self, env: gym.Env | None = None) -> None:
        super().__init__(env)
        s = self.stock
        self.state_space = spaces.Box(
            np.array([s.min_position, -MAX_SPEED]),
            np.array([s.max_position, MAX_SPEED]),
            dtype=np.float64,
        )
        self.periodic = np.array([False, False])
        lo, hi = float(s.goal_position), float(s.max_position)
        self.goal = BoxGoal(
            np.array([(lo + hi) / 2, 0.0]),
            np.array([(hi - lo) / 2, MAX_SPEED]),
            self.periodic,
            np.ones(2),
        )

    def _stock_state(self, x):
        return x.astype(np.float32)

    def obs_from_state(self, states):
        """The state itself, float32 (N, 2)."""
        return np.atleast_2d(np.asarray(states)).astype(np.float32)

    def _stock_step(self, x, a):
        p, v = mountain_car_update(x[:, 0], x[:, 1], a[:, 0])
        return np.stack([p, v], axis=1)

    def step_batch(self, states, actions, n_substeps=None):
        """Stock dynamics; float32 states give float32 results (like the stock env)."""
        x = np.asarray(states)
        out = super().step_batch(x, actions, n_substeps)
        return out.astype(np.float32) if x.dtype == np.float32 else out

    def params(self):
        """Stock physical parameters."""
        s = self.stock
        return {"power": float(s.power), "goal_position": float(s.goal_position)}


ADAPTERS: dict[str, type[StateAdapter]] = {
    "Pendulum-v1": PendulumV1Adapter,
    "MountainCarContinuous-v0": MountainCarContinuousAdapter,
}


def adapter_for(env) -> StateAdapter:
    """The :class:`StateAdapter` of a stock env (instance, wrapped instance, or id).

    Raises
    ------
    ValueError
        If there is no adapter for that env id.
    """
    if isinstance(env, str):
        env_id, instance = env, None
    else:
        spec = getattr(env.unwrapped, "spec", None) or getattr(env, "spec", None)
        env_id, instance = (spec.id if spec is not None else ""), env
    if env_id not in ADAPTERS:
        raise ValueError(f"no state adapter for env {env_id!r}; known: {sorted(ADAPTERS)}")
    return ADAPTERS[env_id](instance)


class StateAccessWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """A stock env with ``reset(options={"state": x})`` and ``info["state"]`` (via an adapter)."""

    def __init__(self, env: gym.Env, adapter: StateAdapter | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self.adapter = adapter_for(env) if adapter is None else adapter

    def reset(self, *, seed=None, options=None):
        """Reset; ``options["state"]`` (checked against X) overrides the start state."""
        options = {} if options is None else dict(options)
        state = options.pop("state", None)
        obs, info = self.env.reset(seed=seed, options=options or None)
        if state is not None:
            self.adapter.set_state(self.env, state)
            x = np.asarray(self.env.unwrapped.state, dtype=np.float64)
            obs = self.adapter.obs_from_state(x[None])[0].astype(self.observation_space.dtype)
        info["state"] = self.adapter.get_state(self.env)
        return obs, info

    def step(self, action):
        """Step; NaN actions raise ValueError; adds ``info["state"]``."""
        if not np.all(np.isfinite(np.asarray(action, dtype=np.float64))):
            raise ValueError(f"action must be finite, got {action!r}")
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["state"] = self.adapter.get_state(self.env)
        return obs, reward, terminated, truncated, info


class ObservationPolicy:
    """A state controller from an observation policy: ``states -> policy(obs_from_state)``.

    Parameters
    ----------
    policy : callable
        Batched ``obs (N, ...) -> actions (N, U)``, e.g.
        ``lambda o: model.predict(o, deterministic=True)[0]`` for an SB3 model.
    system : StateAdapter or BenchmarkEnv
        Supplies ``obs_from_state``.
    """

    def __init__(self, policy, system) -> None:
        if not callable(policy):
            raise TypeError(f"policy must be callable, got {policy!r}")
        self.policy = policy
        self.system = system
        self.name = getattr(policy, "__name__", type(policy).__name__)

    def __call__(self, states) -> np.ndarray:
        """Actions of the policy at a batch of states."""
        obs = self.system.obs_from_state(states)
        return np.asarray(self.policy(obs), dtype=np.float64).reshape(len(obs), -1)
