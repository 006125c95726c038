"""Closed-form test systems with known Morse graphs, as batched RK4 time-τ maps."""

from __future__ import annotations

import numpy as np


def rk4_flow(field, tau: float, dt: float = 0.01):
    """Batched time-τ map of ``ẋ = field(x)`` by fixed-step RK4."""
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
