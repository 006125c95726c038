"""Shared machinery of the benchmark environments: goal regions and the base env class.

:class:`BenchmarkEnv` implements ``reset``/``step``/reward/validation/rendering once; a system
only declares its constants (state box, periodic mask, goal, action bounds, time steps) and its
vector field :meth:`BenchmarkEnv.field` (component-major arrays, for speed). The batched integrator
:meth:`BenchmarkEnv.step_batch` is the single implementation of the dynamics: ``env.step``
calls it on a batch of one state.

Conventions
-----------
* **State** ``x`` is a float64 vector in the box X (:attr:`BenchmarkEnv.state_space`); periodic
  coordinates (angles) are kept wrapped into ``[low, high)``.
* **Action** is normalised: ``Box(-1, 1, (U,))``. :meth:`BenchmarkEnv.physical_action` maps it
  affinely onto ``[action_low, action_high]`` (the physical bounds) after clipping to
  ``[-1, 1]``; a system may override it (``rl_roa/Ackermann-v1``'s standstill band), and then
  :meth:`BenchmarkEnv.normalised_action` must invert it on the physical range.
  Controllers in :mod:`rl_roa.envs.controllers` return normalised actions too, so
  an RL policy and an analytic controller are interchangeable.
* **Time**: one call of ``step`` advances ``dt`` seconds (the control period, a zero-order hold)
  in ``n_substeps = dt / sim_dt`` integrator steps of ``sim_dt``. One integrator step of one
  state is one *propagation* (DESIGN §3).
"""

from __future__ import annotations

import contextlib
import sys
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rl_roa.system import BoxGoal, in_box, wrap_states

__all__ = [
    "BoxGoal",
    "BenchmarkEnv",
    "fast_cos",
    "fast_sin",
    "trig_backend",
    "using_trig",
    "wrap_states",
]


#: Torch's vectorised sines beat numpy's only while torch runs single-threaded (its pool wakes
#: for every small op), so it takes the trigonometry only then; its results do not depend on
#: the batch size, so a state's image is the same in any chunk.
_FORCED_TRIG: str | None = None  # set by using_trig


def _torch_trig():
    """The torch module when it should take the trigonometry, else None.

    Never imports torch (a second or more) unless forced: whoever set its thread count has
    imported it.
    """
    if _FORCED_TRIG is not None:
        if _FORCED_TRIG == "numpy":
            return None
        import torch

        return torch
    torch = sys.modules.get("torch")
    return torch if torch is not None and torch.get_num_threads() == 1 else None


def trig_backend() -> str:
    """``"torch"`` or ``"numpy"``: what :func:`fast_sin` / :func:`fast_cos` use right now."""
    return "numpy" if _torch_trig() is None else "torch"


@contextlib.contextmanager
def using_trig(backend: str):
    """Force the trigonometry backend (``"torch"`` or ``"numpy"``) inside the block.

    For a worker process, to match the process that sent it the work (they differ by an ulp).
    """
    global _FORCED_TRIG
    if backend not in ("torch", "numpy"):
        raise ValueError(f"backend must be 'torch' or 'numpy', got {backend!r}")
    before, _FORCED_TRIG = _FORCED_TRIG, backend
    try:
        yield
    finally:
        _FORCED_TRIG = before


def _trig(name: str, a: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    torch = _torch_trig()
    if torch is None:
        return getattr(np, name)(a, out=out)
    with torch.no_grad():
        res = getattr(torch, name)(torch.from_numpy(np.require(a, np.float64, ["C", "W"])))
    if out is None:
        return res.numpy()
    out[...] = res.numpy()
    return out


def fast_sin(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``np.sin(a, out=out)`` in float64, from torch's kernels where faster (see above)."""
    return _trig("sin", a, out)


def fast_cos(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``np.cos(a, out=out)`` in float64, from torch's kernels where faster (see above)."""
    return _trig("cos", a, out)


class BenchmarkEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base class of the rl_roa benchmark systems (see the module docstring for conventions).

    Parameters
    ----------
    render_mode : {None, "rgb_array"}
        ``"rgb_array"`` draws the state projected on its first two coordinates inside X, with
        the goal region shaded.
    reward : {"sparse", "shaped"}
        ``"sparse"`` (the paper's): 0 inside the goal region, -1 otherwise. ``"shaped"``:
        ``-sum(((x - goal) / (high - low))**2)`` with wrapped angle differences, minus 1
        outside the goal (so it is at most the sparse reward).
    trig_obs : bool
        If True, each periodic coordinate (angle) of the observation is replaced by its
        (cos, sin) pair; otherwise the observation is the state itself. Observations are
        float32 within the bounds of X (see :meth:`obs_from_state`); the exact float64 state
        is in ``info["state"]``.

    Notes
    -----
    Episodes terminate when the state leaves X along a non-periodic dimension or becomes
    non-finite (reward -1); otherwise they only truncate (``max_episode_steps`` of the
    registration). ``reset(options={"state": x})`` starts at ``x``: it must have shape (M,),
    be finite and lie in X (periodic coordinates may be any finite number and are wrapped);
    anything else raises ``ValueError``. ``reset(options={"low": l, "high": h})`` samples
    uniformly from the sub-box ``[l, h]``; the default samples uniformly from X.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    # ---- to be declared by subclasses -------------------------------------------------
    #: Names of the state coordinates.
    state_names: ClassVar[tuple[str, ...]] = ()
    #: Bounds of the state box X.
    STATE_LOW: ClassVar[tuple[float, ...]] = ()
    STATE_HIGH: ClassVar[tuple[float, ...]] = ()
    #: Periodic coordinates.
    PERIODIC: ClassVar[tuple[bool, ...]] = ()
    #: Goal centre and tolerance.
    GOAL_CENTER: ClassVar[tuple[float, ...]] = ()
    GOAL_HALFWIDTH: ClassVar[tuple[float, ...]] = ()
    #: Integrator step (the unit of a propagation) and control period, seconds.
    SIM_DT: ClassVar[float] = 0.01
    DT: ClassVar[float] = 0.05
    #: Default ground-truth horizon and hold time, seconds.
    DEFAULT_HORIZON: ClassVar[float] = 20.0
    DEFAULT_HOLD: ClassVar[float] = 1.0
    #: Default time-τ of the closed-loop map, seconds.
    DEFAULT_TAU: ClassVar[float] = 1.0
    #: Registered id.
    ENV_ID: ClassVar[str] = ""
    #: Recommended analysis settings (:func:`rl_roa.settings.recommended_settings`): a dict
    #: of :class:`rl_roa.settings.GPMGSettings` fields for every controller, or one mapping
    #: ``"*"``, controller names and ``"controller/variant"`` to such dicts. None: the
    #: generic settings. The paper benchmark's rows read these, so they are its configuration.
    RECOMMENDED: ClassVar[dict[str, Any] | None] = None

    def __init__(
        self, *, render_mode: str | None = None, reward: str = "sparse", trig_obs: bool = False
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if reward not in ("sparse", "shaped"):
            raise ValueError(f"reward must be 'sparse' or 'shaped', got {reward!r}")
        if not isinstance(trig_obs, bool | np.bool_):
            raise TypeError(f"trig_obs must be a bool, got {trig_obs!r}")
        self.render_mode = render_mode
        self.reward_mode = reward
        self.trig_obs = bool(trig_obs)
        low = np.asarray(self.STATE_LOW, dtype=np.float64)
        high = np.asarray(self.STATE_HIGH, dtype=np.float64)
        self.state_space = spaces.Box(low, high, dtype=np.float64)
        self.periodic = np.asarray(self.PERIODIC, dtype=bool)
        self.periodic.setflags(write=False)
        self.goal = BoxGoal(
            center=np.asarray(self.GOAL_CENTER, dtype=np.float64),
            halfwidth=np.asarray(self.GOAL_HALFWIDTH, dtype=np.float64),
            periodic=self.periodic,
            period=high - low,
        )
        self.sim_dt = float(self.SIM_DT)
        self.dt = float(self.DT)
        n_sub = self.dt / self.sim_dt
        if abs(n_sub - round(n_sub)) > 1e-9 or round(n_sub) < 1:
            raise ValueError(f"dt={self.dt} is not a whole multiple of sim_dt={self.sim_dt}")
        self.n_substeps = int(round(n_sub))
        lo_a, hi_a = self.action_bounds()
        self.action_low = np.asarray(lo_a, dtype=np.float64)
        self.action_high = np.asarray(hi_a, dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=self.action_low.shape, dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self.state: np.ndarray | None = None

    # ---- subclass hooks ----------------------------------------------------------------
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Physical lower and upper action bounds, each shape (U,)."""
        raise NotImplementedError

    def field(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Vector field in component-major layout: ``x`` (M, N), physical ``u`` (U, N) -> (M, N).

        Subclasses implement this one (rows are state components, so each is a contiguous
        vector on the hot path); :meth:`derivatives` is its (N, M) face.
        """
        raise NotImplementedError

    def derivatives(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Vector field ``dx/dt`` at ``states`` (N, M) under physical ``actions`` (N, U)."""
        x = np.asarray(states, dtype=np.float64)
        u = np.asarray(actions, dtype=np.float64)
        return self.field(x.T, u.T).T

    def params(self) -> dict[str, Any]:
        """Physical parameters (JSON-ready), part of every ground-truth cache key."""
        return {}

    # ---- geometry ----------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        """Dimension M of the state."""
        return int(self.state_space.shape[0])

    @property
    def action_dim(self) -> int:
        """Dimension U of the action."""
        return int(self.action_space.shape[0])

    def wrap(self, states) -> np.ndarray:
        """Wrap periodic coordinates into X; returns a new float64 array (N, M)."""
        return wrap_states(
            np.atleast_2d(states), self.state_space.low, self.state_space.high, self.periodic
        )

    def in_state_space(self, states) -> np.ndarray:
        """Whether each state (N, M) is finite and inside X along non-periodic dims, (N,)."""
        return in_box(states, self.state_space.low, self.state_space.high, self.periodic)

    def physical_action(self, actions) -> np.ndarray:
        """Map normalised actions (N, U) in [-1, 1] (clipped) to physical units."""
        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        return self.action_low + (a + 1.0) * (0.5 * (self.action_high - self.action_low))

    def normalised_action(self, physical) -> np.ndarray:
        """Inverse of :meth:`physical_action` (physical units -> [-1, 1], clipped)."""
        u = np.asarray(physical, dtype=np.float64)
        a = 2.0 * (u - self.action_low) / (self.action_high - self.action_low) - 1.0
        return np.clip(a, -1.0, 1.0)

    # ---- dynamics ----------------------------------------------------------------------
    def _substep_t(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One integrator step of ``sim_dt`` (classical RK4), component-major (M, N)."""
        h = self.sim_dt
        f = self.field
        k1 = f(x, u)
        k2 = f(x + (0.5 * h) * k1, u)
        k3 = f(x + (0.5 * h) * k2, u)
        k4 = f(x + h * k3, u)
        k2 += k3
        k2 *= 2.0
        k2 += k1
        k2 += k4
        k2 *= h / 6.0
        return x + k2

    def substep(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """One integrator step of ``sim_dt`` on states (N, M) under physical actions (N, U)."""
        x = np.ascontiguousarray(np.asarray(states, dtype=np.float64).T)
        u = np.ascontiguousarray(np.asarray(actions, dtype=np.float64).T)
        return self._substep_t(x, u).T

    def step_batch(self, states, actions, n_substeps: int | None = None) -> np.ndarray:
        """Advance a batch of states by one control period (zero-order hold on the action).

        Parameters
        ----------
        states : array_like, shape (N, M)
        actions : array_like, shape (N, U)
            Normalised actions; clipped to [-1, 1]. NaN actions give NaN states.
        n_substeps : int, optional
            Integrator steps to take (default :attr:`n_substeps`, i.e. ``dt`` seconds).

        Returns
        -------
        ndarray, shape (N, M)
            Next states, periodic coordinates wrapped into X. This is the only
            implementation of the dynamics (``step`` uses it); it costs
            ``N * n_substeps`` propagations.
        """
        x = np.asarray(states, dtype=np.float64)
        a = np.asarray(actions, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.state_dim:
            raise ValueError(f"states must have shape (N, {self.state_dim}), got {x.shape}")
        if a.shape != (x.shape[0], self.action_dim):
            raise ValueError(
                f"actions must have shape ({x.shape[0]}, {self.action_dim}), got {a.shape}"
            )
        u = np.ascontiguousarray(self.physical_action(a).T)
        xt = np.ascontiguousarray(x.T)
        steps = self.n_substeps if n_substeps is None else int(n_substeps)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            for _ in range(steps):
                xt = self._substep_t(xt, u)
        return self.wrap(xt.T)

    # ---- observation / reward ----------------------------------------------------------
    def _make_observation_space(self) -> spaces.Box:
        low, high = [], []
        for d in range(self.state_dim):
            if self.periodic[d] and self.trig_obs:
                low += [-1.0, -1.0]
                high += [1.0, 1.0]
            else:
                low.append(self.state_space.low[d])
                high.append(self.state_space.high[d])
        return spaces.Box(
            np.array(low, dtype=np.float32), np.array(high, dtype=np.float32), dtype=np.float32
        )

    def obs_from_state(self, states) -> np.ndarray:
        """Observations (float32) of a batch of states (N, M), following ``trig_obs``.

        Coordinates are clipped to the bounds of X (and NaN set to 0) so that the observation
        stays in :attr:`observation_space`; this only matters on the step that terminates an
        episode by leaving X. The exact state is always in ``info["state"]``.
        """
        x = np.atleast_2d(np.asarray(states, dtype=np.float64))
        x = np.clip(np.nan_to_num(x, nan=0.0), self.state_space.low, self.state_space.high)
        if not self.trig_obs:
            return x.astype(np.float32)
        cols = []
        for d in range(self.state_dim):
            if self.periodic[d]:
                cols += [np.cos(x[:, d]), np.sin(x[:, d])]
            else:
                cols.append(x[:, d])
        return np.stack(cols, axis=1).astype(np.float32)

    def reward_batch(self, states) -> np.ndarray:
        """Reward of arriving in each state (N, M), shape (N,) (see the class docstring)."""
        x = np.atleast_2d(states)
        in_goal = self.goal.contains(x)
        r = np.where(in_goal, 0.0, -1.0)
        if self.reward_mode == "shaped":
            scale = self.state_space.high - self.state_space.low
            d = np.where(self.goal.free, 0.0, self.goal.difference(x) / scale)
            with np.errstate(invalid="ignore"):
                r = r - np.sum(d**2, axis=1)
            r = np.where(np.isfinite(r), r, -1.0 - self.state_dim)
        return r

    # ---- gymnasium API -----------------------------------------------------------------
    def _check_state(self, x) -> np.ndarray:
        arr = np.asarray(x, dtype=np.float64)
        if arr.shape != (self.state_dim,):
            raise ValueError(
                f"options['state'] must have shape ({self.state_dim},), got {np.shape(x)}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"options['state'] must be finite, got {arr}")
        if not self.in_state_space(arr[None])[0]:
            raise ValueError(
                f"options['state']={arr.tolist()} lies outside the state box X = "
                f"[{self.state_space.low.tolist()}, {self.state_space.high.tolist()}]"
            )
        return self.wrap(arr[None])[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; see the class docstring for ``options``."""
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        if options.get("state") is not None:
            self.state = self._check_state(options["state"])
        else:
            low = np.asarray(options.get("low", self.state_space.low), dtype=np.float64)
            high = np.asarray(options.get("high", self.state_space.high), dtype=np.float64)
            self._check_state(low)
            self._check_state(high)
            self.state = self.wrap(self.np_random.uniform(low, high)[None])[0]
        return self.obs_from_state(self.state)[0], {"state": self.state.copy()}

    def step(self, action):
        """Advance ``dt`` seconds under a normalised action; NaN actions raise ValueError."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a}")
        x = self.step_batch(self.state[None], a[None])[0]
        self.state = x
        terminated = not bool(self.in_state_space(x[None])[0])
        reward = -1.0 if terminated else float(self.reward_batch(x[None])[0])
        obs = self.obs_from_state(x)[0]
        info = {"state": x.copy(), "in_goal": bool(self.goal.contains(x[None])[0])}
        return obs, reward, terminated, False, info

    def render(self):
        """An RGB image (uint8, 200 x 200 x 3) of the state in the first two coordinates."""
        if self.render_mode != "rgb_array":
            return None
        size = 200
        img = np.full((size, size, 3), 255, dtype=np.uint8)
        dims = [0, 1] if self.state_dim > 1 else [0, 0]
        low = self.state_space.low[dims]
        high = self.state_space.high[dims]

        def to_px(p):
            t = (np.asarray(p, dtype=np.float64) - low) / (high - low)
            t = np.clip(t, 0.0, 1.0)
            return int(t[0] * (size - 1)), int((1.0 - t[1]) * (size - 1))

        c = self.goal.center[dims]
        hw = np.minimum(self.goal.halfwidth[dims], high - low)
        x0, y1 = to_px(c - hw)
        x1, y0 = to_px(c + hw)
        img[y0 : y1 + 1, x0 : x1 + 1] = (200, 240, 200)
        if self.state is not None and np.all(np.isfinite(self.state[dims])):
            px, py = to_px(self.state[dims])
            img[max(py - 3, 0) : py + 4, max(px - 3, 0) : px + 4] = (220, 30, 30)
        return img

    # ---- helpers for the engine --------------------------------------------------------
    def default_grid(self, shape):
        """An :class:`rl_roa.Grid` of X with ``shape`` cells (int or sequence)."""
        from rl_roa.grid import Grid

        return Grid(self.state_space.low, self.state_space.high, shape, self.periodic)
