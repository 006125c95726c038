"""Closed-form test systems with known Morse graphs, as batched RK4 time-τ maps.

Nothing here belongs to the engine: these are the tests' own systems. The pendulum under
saturated LQR is written out from DESIGN §3 (:func:`local_pendulum_lqr_map`) so that the
cmgdb cross-check has a variant that does not depend on the envs package; it is not the env's
map: the env holds the control for its 0.05 s period, the local copy re-evaluates it at every
RK4 stage (same gain, same attractors; images differ where the torque is not saturated).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from rl_roa import Grid


def rk4_flow(field, tau: float, dt: float = 0.01):
    """Batched time-τ map of ``ẋ = field(x)`` by fixed-step RK4, ``round(tau / dt)`` steps."""
    n = max(1, round(tau / dt))
    h = tau / n

    def step(x: np.ndarray) -> np.ndarray:
        x = np.array(x, dtype=np.float64, copy=True)
        for _ in range(n):
            k1 = field(x)
            k2 = field(x + h / 2 * k1)
            k3 = field(x + h / 2 * k2)
            k4 = field(x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    return step


# ---------------------------------------------------------------------- planar systems

BISTABLE_LOWER = (-2.0, -2.0)
BISTABLE_UPPER = (2.0, 2.0)


def bistable_field(x):
    """ẋ = x − x³, ẏ = −y: attractors (±1, 0), a saddle at the origin."""
    return np.stack([x[:, 0] - x[:, 0] ** 3, -x[:, 1]], axis=1)


def spiral_field(x):
    """A stable linear spiral around the origin."""
    return np.stack([-0.5 * x[:, 0] - 2.0 * x[:, 1], 2.0 * x[:, 0] - 0.5 * x[:, 1]], axis=1)


def rotation_field(x):
    """θ̇ = 1, ṙ = −r on a circle × interval: a periodic orbit at r = 0."""
    return np.stack([np.ones(len(x)), -x[:, 1]], axis=1)


bistable = rk4_flow(bistable_field, tau=1.5, dt=0.05)
spiral = rk4_flow(spiral_field, tau=1.0, dt=0.05)
rotation = rk4_flow(rotation_field, tau=1.0, dt=0.05)


def smooth_map(x):
    """A contracting, rotating smooth map of the square, like a time-tau map."""
    a, b = x[:, 0], x[:, 1]
    return np.stack(
        [0.8 * a + 0.3 * np.sin(2.0 * b), 0.7 * b - 0.4 * np.sin(1.5 * a) * np.cos(b)], axis=1
    )


# ---------------------------------------------------------------------- pendulum + LQR

PEND_G, PEND_L, PEND_M, PEND_B = 9.81, 0.5, 0.15, 0.1
PEND_I = PEND_M * PEND_L**2
PEND_U_MAX = 0.6371781908344007
PEND_LOWER = (-np.pi, -2.0 * np.pi)
PEND_UPPER = (np.pi, 2.0 * np.pi)
PEND_PERIODIC = (True, False)


def pendulum_lqr_gain() -> np.ndarray:
    """LQR gain K (1, 2) of the linearisation at upright, Q = I, R = 1."""
    a = np.array([[0.0, 1.0], [PEND_G / PEND_L, -PEND_B / PEND_I]])
    b = np.array([[0.0], [1.0 / PEND_I]])
    p = scipy.linalg.solve_continuous_are(a, b, np.eye(2), np.eye(1))
    return b.T @ p  # R^{-1} B^T P with R = 1


def local_pendulum_lqr_map(tau: float = 1.0, dt: float = 0.01):
    """Batched time-τ map of the pendulum under saturated LQR (θ = 0 upright).

    θ̈ = (g/l) sin θ + u/I − (b/I) θ̇ with u = clip(−K (wrap(θ), θ̇), ±u_max), the control
    re-evaluated at every RK4 stage. Images are returned with θ lifted (not wrapped).
    """
    k = pendulum_lqr_gain()[0]

    def field(x: np.ndarray) -> np.ndarray:
        th, om = x[:, 0], x[:, 1]
        th_w = np.mod(th + np.pi, 2.0 * np.pi) - np.pi
        u = np.clip(-(k[0] * th_w + k[1] * om), -PEND_U_MAX, PEND_U_MAX)
        acc = (PEND_G / PEND_L) * np.sin(th) + u / PEND_I - (PEND_B / PEND_I) * om
        return np.stack([om, acc], axis=1)

    return rk4_flow(field, tau, dt)


def pendulum_grid(subdiv: int) -> Grid:
    """The pendulum's state box with 2**subdiv cells, θ periodic."""
    return Grid.from_subdiv(PEND_LOWER, PEND_UPPER, subdiv, PEND_PERIODIC)
