"""Reference controllers of the benchmark systems, as batched callables.

Every controller maps a batch of states ``(N, M)`` to **normalised** actions ``(N, U)`` in the
env's action space ``[-1, 1]^U`` (the env scales them to physical units), exactly what an RL
policy outputs, so :func:`rl_roa.envs.closed_loop_map` treats both alike. Physical saturation
bounds tighter than the env's (e.g. the acrobot LQR at 7 N m on an env allowing 14) are applied
before normalising.

:func:`get_controller` builds one by name: ``get_controller("rl_roa/Pendulum-v0", "lqr")``.
Each controller has ``name``, ``env_id`` and ``config()`` (JSON-ready parameters, used in
ground-truth cache keys).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import scipy.linalg
from rl_roa.envs.base import BenchmarkEnv

__all__ = [
    "Controller",
    "LQRController",
    "CorkePoseController",
    "LanderTimeOptimalController",
    "AcrobotHybridController",
    "MountainCarEnergyController",
    "QuadrotorPDController",
    "linearize",
    "lqr_gain",
    "get_controller",
    "controller_names",
    "make_env",
]


def make_env(env) -> BenchmarkEnv:
    """The unwrapped :class:`BenchmarkEnv` of an env id, an env, or a wrapped env."""
    if isinstance(env, str):
        import rl_roa.envs  # noqa: F401  (registers the ids)

        env = gym.make(env)
    raw = getattr(env, "unwrapped", env)
    if not isinstance(raw, BenchmarkEnv):
        raise TypeError(f"expected an rl_roa benchmark env or its id, got {type(raw).__name__}")
    return raw


def linearize(env: BenchmarkEnv, state, action_physical, eps: float = 1e-6):
    """Jacobians ``A = df/dx``, ``B = df/du`` of the vector field by central differences.

    Parameters
    ----------
    env : BenchmarkEnv
    state : array_like, shape (M,)
    action_physical : array_like, shape (U,)
        Operating point in physical units.

    Returns
    -------
    A : ndarray, shape (M, M)
    B : ndarray, shape (M, U)
    """
    x0 = np.asarray(state, dtype=np.float64)
    u0 = np.asarray(action_physical, dtype=np.float64)
    m, nu = x0.size, u0.size
    dx = np.eye(m) * eps
    du = np.eye(nu) * eps
    xs = np.concatenate([x0 + dx, x0 - dx, np.repeat(x0[None], 2 * nu, axis=0)])
    us = np.concatenate([np.repeat(u0[None], 2 * m, axis=0), u0 + du, u0 - du])
    f = env.derivatives(xs, us)
    a = ((f[:m] - f[m : 2 * m]) / (2 * eps)).T
    b = ((f[2 * m : 2 * m + nu] - f[2 * m + nu :]) / (2 * eps)).T
    return a, b


def lqr_gain(a, b, q, r) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time LQR: gain ``K = R^-1 B^T S`` and the CARE solution ``S``."""
    s = scipy.linalg.solve_continuous_are(a, b, q, r)
    k = np.linalg.solve(np.atleast_2d(r), b.T @ s)
    return k, s


class Controller:
    """Base class: a batched state-feedback law returning normalised actions."""

    name: str = "controller"

    def __init__(self, env: BenchmarkEnv) -> None:
        self.env = env
        self.env_id = env.ENV_ID

    def physical(self, states: np.ndarray) -> np.ndarray:
        """Actions in physical units, shape (N, U)."""
        raise NotImplementedError

    def __call__(self, states) -> np.ndarray:
        """Normalised actions in [-1, 1], shape (N, U), for states (N, M)."""
        x = np.atleast_2d(np.asarray(states, dtype=np.float64))
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return self.env.normalised_action(self.physical(x))

    def config(self) -> dict[str, Any]:
        """JSON-ready description (name, env, parameters)."""
        return {"name": self.name, "env_id": self.env_id, "env_params": self.env.params()}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config()})"


class LQRController(Controller):
    """Saturated LQR ``u = clip(u0 - K (x - x*), lo, hi)`` from the linearisation at the goal.

    Parameters
    ----------
    env : BenchmarkEnv
    q, r : array_like
        LQR weights, shapes (M, M) and (U, U).
    bound_low, bound_high : array_like, optional
        Physical saturation (default: the env's action bounds).
    u_ref : array_like, optional
        Physical input of the linearisation (default zero).
    u_offset : array_like, optional
        Feed-forward added to ``-K (x - x*)`` (default zero).
    """

    name = "lqr"

    def __init__(self, env, q, r, bound_low=None, bound_high=None, u_ref=None, u_offset=None):
        super().__init__(env)
        self.q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        self.r = np.atleast_2d(np.asarray(r, dtype=np.float64))
        nu = env.action_dim
        self.u_ref = np.zeros(nu) if u_ref is None else np.asarray(u_ref, dtype=np.float64)
        self.u_offset = np.zeros(nu) if u_offset is None else np.asarray(u_offset, dtype=float)
        self.a, self.b = linearize(env, env.goal.center, self.u_ref)
        self.k, self.s = lqr_gain(self.a, self.b, self.q, self.r)
        self.low = env.action_low if bound_low is None else np.asarray(bound_low, dtype=float)
        self.high = env.action_high if bound_high is None else np.asarray(bound_high, dtype=float)

    def physical(self, states):
        """Saturated LQR torque/force."""
        e = self.env.goal.difference(states)
        return np.clip(self.u_offset - e @ self.k.T, self.low, self.high)

    def config(self):
        """Description including gain and bounds."""
        return super().config() | {
            "K": self.k.tolist(),
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "u_offset": self.u_offset.tolist(),
        }


class CorkePoseController(Controller):
    r"""Corke's pose controller for the car-like robot, forward only.

    :math:`\rho = \|(x, y)\|`, :math:`\alpha = \operatorname{atan2}(-y, -x) - \theta`,
    :math:`\beta = -\theta - \alpha` (both wrapped to (-pi, pi]); ``V = k_rho rho``,
    ``omega = k_alpha alpha + k_beta beta``, steering ``gamma = atan(omega L / V)``,
    all saturated to the env's bounds (Corke, *Robotics, Vision and Control*, §4.2.4).
    """

    name = "corke"

    def __init__(self, env, gains=(1.0, 9.5, -9.0)) -> None:
        super().__init__(env)
        gains = tuple(float(g) for g in gains)
        if len(gains) != 3:
            raise ValueError(f"gains must be (k_rho, k_alpha, k_beta), got {gains}")
        self.gains = gains

    def physical(self, states):
        """Speed and steering angle."""
        k_rho, k_alpha, k_beta = self.gains
        x, y, th = states[:, 0], states[:, 1], states[:, 2]
        rho = np.hypot(x, y)
        alpha = np.angle(np.exp(1j * (np.arctan2(-y, -x) - th)))
        beta = np.angle(np.exp(1j * (-th - alpha)))
        v = k_rho * rho
        omega = k_alpha * alpha + k_beta * beta
        gamma = np.arctan2(omega * self.env.wheelbase, v)
        u = np.stack([v, gamma], axis=1)
        return np.clip(u, self.env.action_low, self.env.action_high)

    def config(self):
        """Description including the gains."""
        return super().config() | {"gains": list(self.gains)}


class LanderTimeOptimalController(Controller):
    """Time-optimal soft-landing law (Meditch 1964): free fall, then full thrust.

    Full thrust is applied iff the lander is descending and its height is at most the
    distance it needs to stop under full thrust (the switching curve, computed exactly for
    the varying mass); otherwise the engine is off. The controller is sampled (zero-order
    hold of ``env.dt``), so the test is made on the state predicted after one more period of
    free fall: the switch comes at most one period early instead of up to one period late
    (late costs ``sqrt(2 a |v| dt)`` of landing speed). ``margin`` (m) switches earlier still.
    ``cutoff`` (m, optional): engine off below that height while descending slower than
    ``cutoff_speed`` — the drop is then soft; without it the sampled law hovers a
    millimetre above the ground, switching on and off, until the fuel is gone.
    """

    name = "toc"

    def __init__(
        self,
        env,
        margin: float = 0.0,
        newton_steps: int = 8,
        cutoff: float | None = None,
        cutoff_speed: float = 0.4,
    ) -> None:
        super().__init__(env)
        self.margin = float(margin)
        self.newton_steps = int(newton_steps)
        self.cutoff = None if cutoff is None else float(cutoff)
        self.cutoff_speed = float(cutoff_speed)

    def stopping_distance(self, v, m) -> np.ndarray:
        """Height lost while braking from speed ``v < 0`` to 0 under full thrust (>= 0)."""
        env = self.env
        g, k, u = env.g, env.k, env.max_thrust
        v = np.minimum(v, 0.0)
        acc0 = u / m - g
        t = np.where(acc0 > 0, -v / np.maximum(acc0, 1e-12), 0.0)
        t_max = (m - 1e-9 * m) / (k * u)
        t = np.minimum(t, t_max)
        for _ in range(self.newton_steps):
            w = m - k * u * t
            gt = v - g * t + np.log(m / w) / k
            dg = -g + u / w
            t = np.clip(t - gt / np.maximum(dg, 1e-12), 0.0, t_max)
        w = m - k * u * t
        integ = t * np.log(m) - ((m * np.log(m) - m) - (w * np.log(w) - w)) / (k * u)
        disp = v * t - 0.5 * g * t**2 + integ / k
        return -disp

    def physical(self, states):
        """Thrust, 0 or ``max_thrust``."""
        h, v, m = states[:, 0], states[:, 1], states[:, 2]
        dt = self.env.dt
        v_next = v - self.env.g * dt
        h_next = h + v * dt - 0.5 * self.env.g * dt**2
        burn = (v_next < 0) & (h_next <= self.stopping_distance(v_next, m) + self.margin)
        if self.cutoff is not None:
            burn &= ~((h < self.cutoff) & (v > -self.cutoff_speed))
        return np.where(burn, self.env.max_thrust, 0.0)[:, None]

    def config(self):
        """Description including the margin."""
        return super().config() | {
            "margin": self.margin,
            "cutoff": self.cutoff,
            "cutoff_speed": self.cutoff_speed,
        }


class AcrobotHybridController(Controller):
    """Energy-pumping swing-up away from the top, LQR near it, switching on a fixed set.

    Swing-up (bang-bang energy pumping at the elbow): while the energy is below the upright
    energy ``E*``, ``tau = clip(pump sign(theta2_dot) - kp theta2, -swing_torque,
    swing_torque)`` — the elbow torque is applied along the elbow's motion, so the power it
    injects, ``tau theta2_dot``, is positive — and ``tau = -kp theta2`` once ``E >= E*``.
    The LQR (``lqr``) acts on the predetermined set ``(x - x*)^T S (x - x*) <= switch_level``
    (S: its Riccati solution). Spong's collocated-PFL swing-up was tried first and gains at
    most 33 of the 39 J needed against the damping of this acrobot (b = 1 at both joints).
    """

    name = "hybrid"

    def __init__(
        self,
        env,
        lqr: LQRController,
        switch_level: float = 400.0,
        kp: float = 5.0,
        pump: float = 30.0,
        swing_torque: float | None = None,
    ) -> None:
        super().__init__(env)
        self.lqr = lqr
        self.switch_level = float(switch_level)
        self.kp, self.pump = float(kp), float(pump)
        self.swing_torque = env.max_torque if swing_torque is None else float(swing_torque)
        self.e_top = float(env.energy(env.goal.center[None])[0])

    def physical(self, states):
        """Torque."""
        env = self.env
        e = env.goal.difference(states)
        near = np.einsum("ni,ij,nj->n", e, self.lqr.s, e) <= self.switch_level
        low_energy = env.energy(states) < self.e_top
        push = np.where(low_energy, self.pump * np.sign(states[:, 3]), 0.0)
        tau = np.clip(push - self.kp * states[:, 1], -self.swing_torque, self.swing_torque)
        u = np.where(near, self.lqr.physical(states)[:, 0], tau)
        return u[:, None]

    def config(self):
        """Description including the LQR and the switching set."""
        return super().config() | {
            "lqr": self.lqr.config(),
            "switch_level": self.switch_level,
            "kp": self.kp,
            "pump": self.pump,
            "swing_torque": self.swing_torque,
        }


class MountainCarEnergyController(Controller):
    """Energy pumping: full force along the velocity (right when at rest or in the goal)."""

    name = "energy"

    def physical(self, states):
        """Force +1 or -1."""
        x, v = states[:, 0], states[:, 1]
        right = (v >= 0) | (x >= self.env.goal.center[0] - self.env.goal.halfwidth[0])
        return np.where(right, 1.0, -1.0)[:, None]


class QuadrotorPDController(Controller):
    """PD hover controller ``T = m (g + kp (z* - z) - kd z_dot)``, saturated."""

    name = "pd"

    def __init__(self, env, kp: float = 4.0, kd: float = 4.0) -> None:
        super().__init__(env)
        self.kp, self.kd = float(kp), float(kd)

    def physical(self, states):
        """Thrust."""
        env = self.env
        z_ref = env.goal.center[0]
        t = env.mass * (env.g + self.kp * (z_ref - states[:, 0]) - self.kd * states[:, 1])
        return np.clip(t, env.action_low, env.action_high)[:, None]

    def config(self):
        """Description including the gains."""
        return super().config() | {"kp": self.kp, "kd": self.kd}


# ---------------------------------------------------------------------- registry
def _pendulum_lqr(env, **kw):
    return LQRController(env, np.eye(2), np.eye(1), **kw)


def _acrobot_lqr(env, torque_bound: float = 7.0, **kw):
    c = LQRController(
        env,
        np.diag([10.0, 10.0, 1.0, 1.0]),
        np.eye(1),
        bound_low=[-torque_bound],
        bound_high=[torque_bound],
        **kw,
    )
    return c


def _acrobot_hybrid(env, torque_bound: float = 14.0, **kw):
    lqr = _acrobot_lqr(env, torque_bound=torque_bound)
    return AcrobotHybridController(env, lqr, swing_torque=torque_bound, **kw)


def _ackermann_lqr(env, v_ref: float = 1.0, **kw):
    # The linearisation at rest is not stabilisable (Brockett): linearise about slow forward
    # motion at v_ref, then apply the gain without the feed-forward (V >= 0 saturates).
    c = LQRController(env, np.eye(3), np.eye(2), u_ref=[v_ref, 0.0], **kw)
    c.name = "lqr"
    return c


def _lander_toc_cutoff(env, cutoff: float = 0.01, **kw):
    # v1 (the absorbing landed state): the engine cut 1 cm above the ground.
    return LanderTimeOptimalController(env, cutoff=cutoff, **kw)


_REGISTRY: dict[tuple[str, str], Callable[..., Controller]] = {
    ("rl_roa/Pendulum-v0", "lqr"): _pendulum_lqr,
    ("rl_roa/Quadrotor1D-v0", "pd"): QuadrotorPDController,
    ("rl_roa/MountainCar-v0", "energy"): MountainCarEnergyController,
    ("rl_roa/Ackermann-v0", "corke"): CorkePoseController,
    ("rl_roa/Ackermann-v0", "lqr"): _ackermann_lqr,
    ("rl_roa/Ackermann-v1", "corke"): CorkePoseController,
    ("rl_roa/LunarLander1D-v0", "toc"): LanderTimeOptimalController,
    ("rl_roa/LunarLander1D-v1", "toc"): _lander_toc_cutoff,
    ("rl_roa/Acrobot-v0", "lqr"): _acrobot_lqr,
    ("rl_roa/Acrobot-v0", "hybrid"): _acrobot_hybrid,
}


def controller_names(env_id: str | None = None) -> list[tuple[str, str]]:
    """Registered ``(env_id, name)`` pairs (of one env if given)."""
    return sorted(k for k in _REGISTRY if env_id is None or k[0] == env_id)


def get_controller(env, name: str, **kwargs) -> Controller:
    """A reference controller by name.

    Parameters
    ----------
    env : str or gymnasium.Env
        Env id (``"rl_roa/Pendulum-v0"``) or an instance (whose parameters it then uses).
    name : str
        One of :func:`controller_names` for that env, e.g. ``"lqr"``, ``"corke"``, ``"toc"``,
        ``"hybrid"``, ``"energy"``, ``"pd"``.
    **kwargs
        Passed to the controller (e.g. ``gains=(1, 5, -2)`` for Corke, ``torque_bound=14``
        for the acrobot LQR).

    Examples
    --------
    >>> import numpy as np
    >>> pi = get_controller("rl_roa/Pendulum-v0", "lqr")
    >>> pi(np.zeros((3, 2))).shape
    (3, 1)
    """
    raw = make_env(env)
    key = (raw.ENV_ID, name)
    if key not in _REGISTRY:
        raise ValueError(
            f"no controller {name!r} for {raw.ENV_ID!r}; known: {controller_names(raw.ENV_ID)}"
        )
    ctrl = _REGISTRY[key](raw, **kwargs)
    ctrl.name = name
    return ctrl
