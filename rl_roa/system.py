"""What an analysis needs of a dynamical system, and how to find it in any Gymnasium env.

Protocol
--------
System
    State box X, periodic mask, time steps, a batched step, ``obs_from_state``; optionally a
    goal and the recommended ``DEFAULT_TAU``. The benchmark envs of :mod:`rl_roa.envs` and
    their adapters of stock envs *declare* one; :class:`SimulatorSystem` makes one of any env
    whose state can be read and written; :class:`DataSystem` of recorded transitions alone.

Geometry shared by every system
-------------------------------
BoxGoal, wrap_states, in_box
    The goal region, wrapping of periodic coordinates, and the one in-box test.
state_grid
    The default grid of a system's box, chosen from its dimension within a memory budget.

Defaults found from recorded transitions
----------------------------------------
detect_periodic, infer_box, ObservationModel, termination_rule, auto_tau,
auto_tau_from_transitions
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rl_roa.grid import Grid, GridTooLargeError

__all__ = [
    "MAX_GRID_DIM",
    "BoxGoal",
    "DataSystem",
    "ObservationModel",
    "SimulatorSystem",
    "System",
    "UnknownStateError",
    "auto_tau",
    "auto_tau_from_transitions",
    "complete_system",
    "detect_periodic",
    "finite_box",
    "in_box",
    "infer_box",
    "read_state",
    "state_access",
    "state_grid",
    "termination_rule",
    "SURVIVAL_SECONDS",
    "box_rule",
    "visited_states",
    "wrap_states",
]

#: Above this many state dimensions a uniform grid is hopeless (2 cells a dimension at 2^7).
MAX_GRID_DIM = 6


class UnknownStateError(ValueError):
    """The state of an env can be neither read nor written; the message names the options."""


@runtime_checkable
class System(Protocol):
    """What the analysis needs of a system (DESIGN §4.1).

    Attributes
    ----------
    state_space : gymnasium.spaces.Box
        The box X, shape (M,), bounded.
    periodic : ndarray of bool, shape (M,)
        Periodic (angle) dimensions; they wrap within X.
    dt : float
        Control period in seconds (one env step).
    sim_dt : float
        Integrator step: one *propagation* (DESIGN §3).

    Optional attributes, read with ``getattr``: ``goal`` (a :class:`BoxGoal`),
    ``action_space`` (the units ``step_batch`` takes), ``DEFAULT_TAU``, ``state_names``, and
    ``stop_outside`` (default True): whether a trajectory that leaves X between two
    τ-samples has escaped. False where X is only a window onto the state space, such as a
    box inferred from recorded states: then only where the samples land counts.
    A step that terminates the episode as a failure returns a non-finite state: the
    analysis sends it to the sink ("escapes X").
    """

    state_space: Any
    periodic: np.ndarray
    dt: float
    sim_dt: float

    def step_batch(self, states: np.ndarray, actions: np.ndarray, n_substeps=None) -> np.ndarray:
        """States (N, M) after ``n_substeps`` integrator steps (default one control period)."""

    def obs_from_state(self, states: np.ndarray) -> np.ndarray:
        """The observations (N, ...) a policy sees at states (N, M)."""


# ---------------------------------------------------------------------- geometry
def wrap_states(states: np.ndarray, low: np.ndarray, high: np.ndarray, periodic: np.ndarray):
    """Wrap the periodic coordinates of ``states`` (N, M) into ``[low, high)`` (a new array)."""
    out = np.array(states, dtype=np.float64, copy=True)
    if np.any(periodic):
        p = np.asarray(periodic, dtype=bool)
        out[:, p] = low[p] + np.mod(out[:, p] - low[p], (high - low)[p])
    return out


def in_box(states, low: np.ndarray, high: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    """Whether each state (N, M) is finite and inside ``[low, high]`` off the periodic dims."""
    x = np.atleast_2d(np.asarray(states, dtype=np.float64))
    with np.errstate(invalid="ignore"):
        ok = (x >= low) & (x <= high)
    ok[:, np.asarray(periodic, dtype=bool)] = True
    return np.all(ok & np.isfinite(x), axis=1)


@dataclass(frozen=True)
class BoxGoal:
    """A box-shaped goal region ``|x - center| <= halfwidth`` (wrapped on periodic dims).

    Parameters
    ----------
    center : ndarray, shape (M,)
        Goal state (the centre of the box).
    halfwidth : ndarray, shape (M,)
        Tolerance per dimension (``np.inf`` for "any value"; zeros for a point goal).
    periodic : ndarray of bool, shape (M,)
        Periodic dimensions; differences along them are taken modulo ``period``.
    period : ndarray, shape (M,)
        Period of each periodic dimension (ignored elsewhere).
    """

    center: np.ndarray
    halfwidth: np.ndarray
    periodic: np.ndarray
    period: np.ndarray

    def difference(self, states) -> np.ndarray:
        """``states - center``, wrapped into ``[-period/2, period/2)`` on periodic dims."""
        d = np.asarray(states, dtype=np.float64) - self.center
        if np.any(self.periodic):
            p = self.periodic
            half = self.period[p] / 2
            d[..., p] = np.mod(d[..., p] + half, self.period[p]) - half
        return d

    @property
    def free(self) -> np.ndarray:
        """Dims the goal leaves free, bool of shape (M,).

        An infinite halfwidth, or a periodic dim the box covers whole (``rl_roa/Ackermann-v1``'s
        heading). Distances to the goal (shaped rewards) skip them: they have no target value.
        """
        hw = np.asarray(self.halfwidth, dtype=np.float64)
        return np.isinf(hw) | (np.asarray(self.periodic) & (2.0 * hw >= self.period))

    def contains(self, states) -> np.ndarray:
        """Whether each state (N, M) lies in the goal region; False for non-finite states."""
        d = self.difference(np.atleast_2d(states))
        with np.errstate(invalid="ignore"):
            return np.all(np.abs(d) <= self.halfwidth, axis=-1)

    @classmethod
    def around(cls, center, grid: Grid, halfwidth=None) -> BoxGoal:
        """A goal box around ``center`` on ``grid``'s geometry (a point goal by default)."""
        c = np.asarray(center, dtype=np.float64).reshape(-1)
        hw = np.zeros_like(c) if halfwidth is None else np.asarray(halfwidth, dtype=np.float64)
        if c.shape != (grid.ndim,) or hw.shape != c.shape:
            raise ValueError(
                f"goal centre and halfwidth need {grid.ndim} entries, got {c.tolist()}, "
                f"{np.atleast_1d(hw).tolist()}"
            )
        return cls(c, hw, grid.periodic.copy(), grid.period.copy())


def finite_box(space) -> tuple[np.ndarray, np.ndarray] | None:
    """``(low, high)`` of a flat ``Box`` with finite bounds, else None."""
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        return None
    low = np.asarray(space.low, dtype=np.float64)
    high = np.asarray(space.high, dtype=np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
        return None
    return low, high


def state_grid(system: Any, subdiv: int | None = None, memory_limit: int | None = None) -> Grid:
    """The default grid of a system's box X: ``2**subdiv`` cells, bisected round-robin.

    ``subdiv`` defaults to ``min(6 M, 16)`` (64 x 64 in 2-D, 16^4 in 4-D), lowered until the
    grid's memory estimate fits ``memory_limit``.

    Raises
    ------
    ValueError
        For an unbounded box, or above :data:`MAX_GRID_DIM` state dimensions (the message
        names the options: fewer coordinates through a ``state_fn``, or a latent space).
    """
    box = finite_box(system.state_space)
    if box is None:
        raise ValueError(
            "the state box must be bounded to make a grid, got "
            f"{getattr(system.state_space, 'low', '?')} .. "
            f"{getattr(system.state_space, 'high', '?')}"
        )
    low, high = box
    m = low.size
    if m > MAX_GRID_DIM:
        raise ValueError(
            f"the state has {m} dimensions; a cubical grid stops at {MAX_GRID_DIM} (2^16 cells "
            f"give fewer than 2 a dimension beyond that). Options: select at most "
            f"{MAX_GRID_DIM} coordinates with TransitionRecorder(state_fn=...) and a system "
            "over them, or analyse in a learned latent space."
        )
    periodic = np.asarray(system.periodic, dtype=bool)
    if subdiv is not None:
        return Grid.from_subdiv(low, high, int(subdiv), periodic)
    for k in range(min(6 * m, 16), m - 1, -1):
        grid = Grid.from_subdiv(low, high, k, periodic)
        try:
            grid.check_memory(memory_limit)
        except GridTooLargeError:
            continue
        return grid
    return Grid.from_subdiv(low, high, m, periodic)


# ---------------------------------------------------------------------- defaults from data
def _consecutive(states: np.ndarray, next_states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(states, dtype=np.float64)
    y = np.asarray(next_states, dtype=np.float64)
    ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
    return x[ok], y[ok]


def detect_periodic(
    states, next_states, *, min_jumps: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Periodic dimensions, seen as wrap-around jumps in one-step transitions.

    A dimension is periodic when at least ``min_jumps`` steps jump by nearly its whole range
    (at least 80 %) while the median step is a small part of it: an angle kept in
    ``[-pi, pi)`` jumps by about ``2 pi`` as it crosses the seam. A period within 5 % of
    ``2 pi`` is taken as ``2 pi`` exactly, on ``[-pi, pi)`` or ``[0, 2 pi)`` by where the
    values lie.

    Returns
    -------
    periodic : ndarray of bool, shape (M,)
    low, high : ndarray, shape (M,)
        The periodic dims' bounds (NaN elsewhere).
    """
    x, y = _consecutive(states, next_states)
    m = x.shape[1]
    periodic = np.zeros(m, dtype=bool)
    low = np.full(m, np.nan)
    high = np.full(m, np.nan)
    if len(x) < 2 * min_jumps:
        return periodic, low, high
    both = np.concatenate([x, y])
    lo, hi = both.min(axis=0), both.max(axis=0)
    span = hi - lo
    step = np.abs(y - x)
    for j in range(m):
        if span[j] <= 0:
            continue
        jumps = step[:, j] >= 0.8 * span[j]
        if jumps.sum() < min_jumps or np.median(step[:, j]) > 0.05 * span[j]:
            continue
        periodic[j] = True
        if abs(span[j] - 2 * np.pi) <= 0.05 * 2 * np.pi:
            start = -np.pi if lo[j] < -0.5 else 0.0
            low[j], high[j] = start, start + 2 * np.pi
        else:
            low[j], high[j] = lo[j], hi[j]
    return periodic, low, high


def infer_box(
    states,
    periodic=None,
    periodic_low=None,
    periodic_high=None,
    *,
    quantile: float = 0.005,
    widen: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """A state box from recorded states: robust quantiles, widened.

    Non-periodic dims span the ``quantile`` to ``1 - quantile`` range of the finite states,
    widened by ``widen`` of that width on each side (a dimension that never moved gets a
    width of 1). States beyond the box go to the sink in the analysis. Periodic dims take
    ``periodic_low``/``periodic_high``.
    """
    x = np.asarray(states, dtype=np.float64)
    x = x[np.all(np.isfinite(x), axis=1)]
    if x.ndim != 2 or len(x) == 0:
        raise ValueError("no finite recorded states to infer a state box from")
    lo = np.quantile(x, quantile, axis=0)
    hi = np.quantile(x, 1 - quantile, axis=0)
    width = np.where(hi > lo, hi - lo, 1.0)
    lo, hi = lo - widen * width, hi + widen * width
    if periodic is not None:
        p = np.asarray(periodic, dtype=bool)
        lo[p], hi[p] = np.asarray(periodic_low)[p], np.asarray(periodic_high)[p]
    return lo, hi


def termination_rule(terminated, rewards) -> str:
    """What a recorded termination means: ``"sink"`` (a failure) or ``"continue"`` (a success).

    A termination whose reward is above the mean reward of the other steps is a success (the
    car at the flag): the analysis then follows the physics on. Otherwise (a pole that fell)
    it is an exit to the sink. Without terminations or rewards: ``"sink"``.
    """
    term = np.asarray(terminated, dtype=bool)
    r = np.asarray(rewards, dtype=np.float64)
    if term.size == 0 or r.shape != term.shape or not term.any() or term.all():
        return "sink"
    ok = np.isfinite(r)
    if not (ok & term).any() or not (ok & ~term).any():
        return "sink"
    return "continue" if r[ok & term].mean() > r[ok & ~term].mean() else "sink"


class ObservationModel:
    """``obs_from_state`` learned from recorded (state, observation) pairs.

    Least squares on features of the state: a constant, the non-periodic coordinates and the
    (cos, sin) of the periodic ones; when those leave a relative error above ``tol``, their
    pairwise products too. Exact for observations such as (cos θ, sin θ, θ̇) of (θ, θ̇).

    Attributes
    ----------
    rmse : ndarray, shape (D,)
        Root-mean-square error per observation entry on the fitting pairs.
    relative_error : float
        Largest ``rmse`` over the observation's standard deviation (reported by the callback).
    degree : int
        1 or 2.
    """

    def __init__(self, periodic: np.ndarray, coef: np.ndarray, degree: int, obs_shape, dtype):
        self.periodic = np.asarray(periodic, dtype=bool)
        self.coef = coef
        self.degree = degree
        self.obs_shape = tuple(obs_shape)
        self.dtype = dtype
        self.rmse = np.zeros(coef.shape[1])
        self.relative_error = 0.0

    @staticmethod
    def _features(x: np.ndarray, periodic: np.ndarray, degree: int) -> np.ndarray:
        base = [x[:, ~periodic], np.cos(x[:, periodic]), np.sin(x[:, periodic])]
        f = np.concatenate(base, axis=1)
        cols = [np.ones((len(x), 1)), f]
        if degree >= 2:
            i, j = np.triu_indices(f.shape[1])
            cols.append(f[:, i] * f[:, j])
        return np.concatenate(cols, axis=1)

    @classmethod
    def fit(cls, states, observations, periodic, *, tol: float = 1e-3) -> ObservationModel:
        """Fit to pairs ``states`` (N, M), ``observations`` (N, ...); non-finite rows dropped."""
        x = np.asarray(states, dtype=np.float64)
        obs = np.asarray(observations)
        if x.ndim != 2 or len(obs) != len(x):
            raise ValueError(
                f"need states (N, M) and N observations, got {x.shape} and {obs.shape}"
            )
        y = obs.reshape(len(obs), -1).astype(np.float64)
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
        x, y = x[ok], y[ok]
        per = np.asarray(periodic, dtype=bool)
        if len(x) < 2 * (x.shape[1] + 1):
            raise ValueError(f"too few finite (state, observation) pairs to learn from: {len(x)}")
        scale = np.where(y.std(axis=0) > 0, y.std(axis=0), 1.0)
        model = None
        for degree in (1, 2):
            feats = cls._features(x, per, degree)
            coef, *_ = np.linalg.lstsq(feats, y, rcond=None)
            rmse = np.sqrt(np.mean((feats @ coef - y) ** 2, axis=0))
            model = cls(per, coef, degree, obs.shape[1:], obs.dtype)
            model.rmse = rmse
            model.relative_error = float(np.max(rmse / scale))
            if model.relative_error <= tol:
                break
        return model

    def __call__(self, states) -> np.ndarray:
        """Observations of states (N, M)."""
        x = np.atleast_2d(np.asarray(states, dtype=np.float64))
        y = self._features(x, self.periodic, self.degree) @ self.coef
        return y.reshape((len(x),) + self.obs_shape).astype(self.dtype, copy=False)


# ---------------------------------------------------------------------- state access
def state_access(env: gym.Env) -> str:
    """How the true state of ``env`` can be read and written.

    ``"mujoco"`` (Gymnasium's MuJoCo envs: ``data.qpos``/``data.qvel`` and ``set_state``),
    ``"methods"`` (a user's ``get_state()``/``set_state(state)`` pair) or ``"attribute"``
    (classic-control style ``unwrapped.state``; call after ``reset``).

    Raises
    ------
    UnknownStateError
        When none applies; the message names the options.
    """
    raw = env.unwrapped
    data = getattr(raw, "data", None)
    if data is not None and hasattr(data, "qpos") and callable(getattr(raw, "set_state", None)):
        return "mujoco"
    if callable(getattr(raw, "get_state", None)) and callable(getattr(raw, "set_state", None)):
        return "methods"
    if getattr(raw, "state", None) is not None:
        return "attribute"
    raise UnknownStateError(
        f"cannot read and write the state of {type(raw).__name__}: give the env a "
        "get_state()/set_state(state) pair or an unwrapped.state attribute (after reset), pass "
        "system=... (an object with step_batch), or use source='model' (recorded "
        "transitions only)"
    )


def read_state(raw: gym.Env, access: str) -> np.ndarray:
    """The state of an unwrapped env by ``access`` (:func:`state_access`), flat float64."""
    if access == "mujoco":
        return np.concatenate([raw.data.qpos, raw.data.qvel]).astype(np.float64)
    if access == "methods":
        return np.asarray(raw.get_state(), dtype=np.float64).reshape(-1)
    return np.asarray(raw.state, dtype=np.float64).reshape(-1)


class SimulatorSystem:
    """A :class:`System` stepping the env's own simulator from states it writes into it.

    Nothing about the dynamics is written by hand: each state of a batch is written into one
    private copy of the env (see :func:`state_access`), stepped with ``unwrapped.step`` (no
    time limit, no autoreset) and read back. MuJoCo envs recompute their observation after
    ``set_state``; others are asked for ``_get_obs()`` when they have one (checked against
    the observation ``reset`` returned), else an :class:`ObservationModel` learned from
    recorded pairs must be given (:meth:`learn_observation`).

    Parameters
    ----------
    env : gymnasium.Env
        A private instance (the system resets and steps it).
    state_space : Box or (low, high), optional
        X. Default: the env's own ``state_space`` attribute, else its observation space when
        finite and of the state's size; otherwise set one (:meth:`with_box`) before use.
    periodic : array_like of bool, optional
        Default: the env's ``periodic`` attribute, else none.
    terminal : {"sink", "continue"}, default "sink"
        A step that terminates the episode: an exit (non-finite state, the sink) or, for a
        success such as reaching the flag, the physics followed on (:func:`termination_rule`).
    goal : BoxGoal, optional
    dt : float, optional
        Seconds per env step. Default: ``unwrapped.dt``, else ``1 / metadata["render_fps"]``,
        else 1.
    seed : int, default 0
        Seed of the private env's first reset.
    """

    n_substeps = 1

    def __init__(
        self,
        env: gym.Env,
        *,
        state_space=None,
        periodic=None,
        terminal: str = "sink",
        goal: BoxGoal | None = None,
        dt: float | None = None,
        seed: int = 0,
    ) -> None:
        if not isinstance(env, gym.Env):
            raise TypeError(f"env must be a gymnasium.Env, got {type(env).__name__}")
        if terminal not in ("sink", "continue"):
            raise ValueError(f"terminal must be 'sink' or 'continue', got {terminal!r}")
        if not isinstance(env.action_space, spaces.Box):
            raise TypeError(
                f"the RoA analysis needs continuous actions (a Box), got {env.action_space}"
            )
        self.env = env
        self.raw = env.unwrapped
        obs0, _ = env.reset(seed=seed)
        self.access = state_access(env)
        x0 = self.read_state()
        m = x0.size
        self._state_dtype = x0.dtype
        if dt is None:
            dt = getattr(self.raw, "dt", None)
        if dt is None or not np.isfinite(dt) or dt <= 0:
            fps = (getattr(self.raw, "metadata", None) or {}).get("render_fps")
            dt = 1.0 / fps if fps else 1.0
        self.dt = self.sim_dt = float(dt)
        self.action_space = env.action_space
        self.terminal = terminal
        self.goal = goal
        self.spec = getattr(env, "spec", None)
        self.ENV_ID = self.spec.id if self.spec is not None else type(self.raw).__name__
        self.state_names = None
        declared = getattr(self.raw, "state_space", None)
        box = finite_box(declared) if declared is not None else None
        self.box_source = "declared"
        if box is None:
            obs_box = finite_box(env.observation_space)
            box = obs_box if obs_box is not None and obs_box[0].size == m else None
            self.box_source = "observation_space" if box is not None else "unset"
        if state_space is not None:
            box = finite_box(state_space) if isinstance(state_space, spaces.Box) else None
            if box is None:
                lo, hi = (np.asarray(b, dtype=np.float64) for b in state_space)
                box = (lo, hi)
            self.box_source = "given"
        per = getattr(self.raw, "periodic", None) if periodic is None else periodic
        self.periodic = np.zeros(m, dtype=bool) if per is None else np.asarray(per, dtype=bool)
        if self.periodic.shape != (m,):
            raise ValueError(f"periodic needs {m} entries, got {self.periodic.tolist()}")
        self.state_space = None
        if box is not None:
            self.with_box(*box)
        self._obs_model: Callable | None = None
        self.obs_source = "unknown"
        if np.shape(obs0) == x0.shape and np.allclose(np.asarray(obs0, np.float64), x0):
            self.obs_source = "state"  # e.g. InvertedPendulum: obs = (qpos, qvel)
        elif self.access == "mujoco":
            self.obs_source = "simulator"
        else:
            get_obs = getattr(self.raw, "_get_obs", None)
            try:
                ok = callable(get_obs) and np.allclose(
                    np.asarray(get_obs(), dtype=np.float64), np.asarray(obs0, dtype=np.float64)
                )
            except Exception:  # noqa: BLE001 - a private method of unknown signature
                ok = False
            if ok:
                self.obs_source = "simulator"

    @property
    def stop_outside(self) -> bool:
        """False for a box inferred from recorded states: it bounds the grid, not the physics."""
        return self.box_source != "recorded"

    # -- state access
    def read_state(self) -> np.ndarray:
        """The private env's state, flat float64 (M,)."""
        return read_state(self.raw, self.access)

    def write_state(self, x: np.ndarray) -> None:
        """Write one state (M,) into the private env."""
        raw = self.raw
        if self.access == "mujoco":
            nq = raw.data.qpos.size
            raw.set_state(x[:nq], x[nq:])
        elif self.access == "methods":
            raw.set_state(np.array(x, dtype=self._state_dtype))
        else:
            raw.state = np.array(x, dtype=self._state_dtype)

    # -- configuration found from data
    def with_box(self, low, high) -> SimulatorSystem:
        """Set X to ``[low, high]`` (in place; returns self)."""
        low = np.asarray(low, dtype=np.float64).reshape(-1)
        high = np.asarray(high, dtype=np.float64).reshape(-1)
        if low.shape != self.periodic.shape or not np.all(high > low):
            raise ValueError(f"need low < high with {self.periodic.size} entries each")
        self.state_space = spaces.Box(low, high, dtype=np.float64)
        return self

    def learn_observation(self, states, observations) -> ObservationModel:
        """Learn ``obs_from_state`` from recorded pairs (used when the env offers none)."""
        model = ObservationModel.fit(states, observations, self.periodic)
        self._obs_model = model
        self.obs_source = "learned"
        return model

    @property
    def needs_observation_model(self) -> bool:
        """True until an observation map is known."""
        return self.obs_source == "unknown"

    def config(self) -> dict[str, Any]:
        """What was found, JSON-ready (recorded in reports and hparams)."""
        out = {
            "path": "simulator",
            "env": self.ENV_ID,
            "state_access": self.access,
            "observation": self.obs_source,
            "box_source": self.box_source,
            "terminal": self.terminal,
            "dt": self.dt,
            "periodic": self.periodic.tolist(),
        }
        if self.state_space is not None:
            out["low"] = self.state_space.low.tolist()
            out["high"] = self.state_space.high.tolist()
        if isinstance(self._obs_model, ObservationModel):
            out["observation_relative_error"] = self._obs_model.relative_error
        return out

    def params(self) -> dict[str, Any]:
        """Part of ground-truth cache keys."""
        return self.config()

    # -- the System protocol
    def wrap(self, states) -> np.ndarray:
        """Wrap periodic coordinates into X."""
        box = self.state_space
        if box is None or not self.periodic.any():
            return np.array(states, dtype=np.float64, copy=True)
        return wrap_states(states, box.low, box.high, self.periodic)

    def obs_from_state(self, states) -> np.ndarray:
        """Observations at states (N, M): from the simulator, else the learned model."""
        x = np.atleast_2d(np.asarray(states, dtype=np.float64))
        if self.obs_source == "learned":
            return self._obs_model(x)
        if self.obs_source == "state":
            return x.astype(self.env.observation_space.dtype or np.float32)
        if self.obs_source != "simulator":
            raise ValueError(
                f"{self.ENV_ID}: no observation of a given state is known (no _get_obs): "
                "learn one from recorded (state, observation) pairs (learn_observation)"
            )
        saved = self.read_state()
        out = []
        for row in x:
            self.write_state(row)
            out.append(np.array(self.raw._get_obs(), copy=True))
        self.write_state(saved)
        return np.stack(out)

    def step_batch(self, states, actions, n_substeps: int | None = None) -> np.ndarray:
        """Each state stepped ``n_substeps`` env steps (default 1) in the real simulator.

        A failure termination leaves a NaN row (the sink); with ``terminal="continue"`` the
        physics is stepped on.
        """
        x = np.asarray(states, dtype=np.float64)
        a = np.asarray(actions, dtype=np.float32).reshape(len(x), -1)
        m = self.periodic.size
        if x.ndim != 2 or x.shape[1] != m:
            raise ValueError(f"states must have shape (N, {m}), got {x.shape}")
        k = 1 if n_substeps is None else int(n_substeps)
        out = np.empty_like(x)
        step = self.raw.step
        sink = self.terminal == "sink"
        for i in range(len(x)):
            self.write_state(x[i])
            terminated = False
            for _ in range(k):
                _, _, terminated, _, _ = step(a[i])
                if terminated and sink:
                    break
            out[i] = np.nan if (terminated and sink) else self.read_state()
        return self.wrap(self._snap_to_box(out))

    def _snap_to_box(self, x: np.ndarray) -> np.ndarray:
        """States a float32 simulator clipped onto X's bounds, put back exactly on them."""
        box = self.state_space
        if box is None:
            return x
        tol = 4 * np.finfo(np.float32).eps * np.maximum(np.abs(box.high), np.abs(box.low))
        with np.errstate(invalid="ignore"):
            x = np.where((x > box.high) & (x <= box.high + tol), box.high, x)
            return np.where((x < box.low) & (x >= box.low - tol), box.low, x)


#: Seconds an episode must go on from a recorded state, before a failure termination, for
#: the state to shape the inferred box (:func:`visited_states`).
SURVIVAL_SECONDS = 5.0


def _steps_to_failure(term: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Steps the episode went on from each row's state until its failure (inf: none follows)."""
    n = len(ends)
    idx = np.where(ends, np.arange(n), n)
    nxt = np.minimum.accumulate(idx[::-1])[::-1]  # the first episode end at or after each row
    fails = np.append(term, False)[nxt]
    return np.where(fails, nxt - np.arange(n) + 1, np.inf)


def box_rule(survival: float | None) -> str:
    """The rule :func:`visited_states` chose its states by, in words (for reports)."""
    if survival is None:
        return "states an episode went on from"
    return f"states an episode went on from for at least {survival:g} s before a failure"


def visited_states(
    tr: dict, *, failures: bool = True, survive: float = SURVIVAL_SECONDS
) -> tuple[np.ndarray, float | None]:
    """The recorded states the box is inferred from, and the survival that chose them.

    States an episode went on from (a terminal step's next state is not). When terminations
    are failures (``failures``), only states from which the episode went on for at least
    ``survive`` seconds before one: a state the behaviour policy (exploration included)
    failed from soon after says where episodes end, not where a policy can keep the system;
    a box spanning them is mostly a fall, which a few hundred probes cannot map. Halved until
    at least a tenth of the states qualify (a policy early in training fails soon from
    everywhere), down to one step; then every state an episode went on from (survival
    None; :func:`box_rule` says it in words).
    """
    x = np.asarray(tr["states"], dtype=np.float64)
    nxt = np.asarray(tr["next_states"], dtype=np.float64)
    n = len(x)
    term = np.asarray(tr.get("terminated", np.zeros(n, bool)), dtype=bool)
    if term.shape != (n,):
        term = np.zeros(n, bool)
    trunc = np.asarray(tr.get("truncated", np.zeros(n, bool)), dtype=bool)
    if trunc.shape != (n,):
        trunc = np.zeros(n, bool)
    dt = np.asarray(tr.get("dt", ()), dtype=np.float64)
    dt = float(np.median(dt[np.isfinite(dt)])) if np.isfinite(dt).any() else np.nan
    if not failures or not term.any() or not np.isfinite(dt) or dt <= 0:
        return np.concatenate([x, nxt[~term]]), None
    left = _steps_to_failure(term, term | trunc)
    seconds = float(survive)
    while seconds >= dt:
        keep = left * dt >= seconds
        if keep.sum() >= max(4, n // 10):
            return np.concatenate([x[keep], nxt[keep & ~term]]), seconds
        seconds /= 2
    return np.concatenate([x, nxt[~term]]), None


def complete_system(system: SimulatorSystem, transitions: dict | None) -> dict[str, Any]:
    """Find what a simulator-backed system does not declare, from recorded transitions.

    In place: periodic dims (unless declared), the state box (unless known), the
    termination rule, and a learned ``obs_from_state`` when the env offers none
    (DESIGN §4.1). ``transitions`` is a :meth:`TransitionRecorder.get_transitions` dict.

    Returns
    -------
    dict
        What was found (``system.config()`` and ``periodic_detected``), for reports.

    Raises
    ------
    ValueError
        When the box or the observation map is still unknown (no data to find it from).
    """
    found: dict[str, Any] = {"system": "simulator", "state_access": system.access}
    tr = transitions
    if tr is not None and len(tr["states"]) >= 4:
        states, nxt = tr["states"], tr["next_states"]
        box = system.state_space
        if len(tr.get("rewards", ())) == len(states):
            system.terminal = termination_rule(tr["terminated"], tr["rewards"])
        if box is None:  # first, as it may find the box unknown yet: nothing changed then
            visited, survival = visited_states(tr, failures=system.terminal == "sink")
            found.update(box_rule=box_rule(survival), box_survival=survival)
        plo = phi = None
        if not system.periodic.any() and getattr(system.raw, "periodic", None) is None:
            periodic, plo, phi = detect_periodic(states, nxt)
            if periodic.any():
                system.periodic = periodic
                found["periodic_detected"] = periodic.tolist()
        elif box is not None:
            plo, phi = box.low, box.high
        if box is None:
            system.with_box(*infer_box(visited, system.periodic, plo, phi))
            system.box_source = "recorded"
        obs = tr.get("observations")
        if system.needs_observation_model and obs is not None and obs.size:
            if len(obs) == len(states):
                system.learn_observation(states, obs)
    if system.state_space is None:
        raise ValueError(
            f"{system.ENV_ID}: the observation space is unbounded and no transitions are "
            "recorded yet, so the state box is unknown (wrap the env in TransitionRecorder, "
            "give recorded transitions, or a state_space)"
        )
    if system.needs_observation_model:
        raise ValueError(
            f"{system.ENV_ID}: the observation of a given state is unknown (no _get_obs) and "
            "no (state, observation) pairs are recorded yet (TransitionRecorder)"
        )
    found.update(system.config())
    return found


class DataSystem:
    """A :class:`System` known only from recorded transitions (``source="model"``).

    It has a box, a periodic mask, a time step and an observation map, but no step: the
    dynamics come from a model fitted to the transitions.
    """

    n_substeps = 1

    def __init__(self, low, high, periodic, dt: float, obs_from_state, action_space=None):
        self.state_space = spaces.Box(
            np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        )
        self.periodic = np.asarray(periodic, dtype=bool)
        self.dt = self.sim_dt = float(dt)
        self._obs = obs_from_state
        self.action_space = action_space
        self.goal: BoxGoal | None = None
        self.ENV_ID = "recorded transitions"
        self.box_source = "recorded"
        self.stop_outside = False  # the box bounds the grid, not the physics
        self.obs_source = "state" if obs_from_state is None else "learned"

    def obs_from_state(self, states) -> np.ndarray:
        """The observation map given (the state itself when none is)."""
        x = np.atleast_2d(np.asarray(states, dtype=np.float64))
        return x.astype(np.float32) if self._obs is None else self._obs(x)

    def step_batch(self, states, actions, n_substeps=None) -> np.ndarray:
        """Not available: a data-only system is stepped through a fitted model."""
        raise TypeError("a data-only system has no dynamics to step; use source='model'")

    def config(self) -> dict[str, Any]:
        """What was found, JSON-ready."""
        out = {
            "path": "data",
            "box_source": self.box_source,
            "observation": self.obs_source,
            "dt": self.dt,
            "periodic": self.periodic.tolist(),
            "low": self.state_space.low.tolist(),
            "high": self.state_space.high.tolist(),
        }
        if isinstance(self._obs, ObservationModel):
            out["observation_relative_error"] = self._obs.relative_error
        return out


def auto_tau(
    phi_period: Callable[[np.ndarray], np.ndarray],
    grid: Grid,
    states: np.ndarray,
    period: float,
    *,
    min_cells: float = 2.0,
    max_periods: int = 200,
) -> tuple[float, float]:
    """``tau="auto"``: the shortest whole number of periods that moves the median cell enough.

    Steps ``states`` with ``phi_period`` (the closed loop over one control period) until the
    median displacement from the start, in cell widths (max norm, wrapped), reaches
    ``min_cells`` (DESIGN §1.9); a state that left X or became non-finite counts as moved.

    Returns
    -------
    tau : float
        Seconds (``max_periods`` periods when the rule is never met).
    displacement : float
        The median displacement in cells at ``tau``.
    """
    x0 = np.asarray(states, dtype=np.float64)
    x = x0.copy()
    lo, hi = grid.lower, grid.upper
    med = 0.0
    for k in range(1, int(max_periods) + 1):
        x = phi_period(x)
        d = np.max(np.abs(grid.wrap_difference(x - x0) / grid.width), axis=1)
        d = np.where(in_box(x, lo, hi, grid.periodic), d, np.inf)
        med = float(np.median(d))
        if med >= min_cells:
            return k * float(period), med
    return int(max_periods) * float(period), med


def auto_tau_from_transitions(
    states, next_states, grid: Grid, dt: float, *, min_cells: float = 2.0, max_periods: int = 200
) -> tuple[float, float]:
    """``tau="auto"`` from recorded one-step transitions: their median move, extrapolated.

    Returns ``(tau, one-step median displacement in cells)``.
    """
    x, y = _consecutive(states, next_states)
    if len(x) == 0:
        raise ValueError("no finite recorded transitions to choose tau from")
    d = np.max(np.abs(grid.wrap_difference(y - x) / grid.width), axis=1)
    med = float(np.median(d))
    k = max_periods if med <= 0 else int(np.clip(np.ceil(min_cells / med), 1, max_periods))
    return k * float(dt), med
