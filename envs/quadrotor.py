"""Vertical (1-D) quadrotor ``rl_roa/Quadrotor1D-v0`` (paper Table I, "Quad")."""

from __future__ import annotations

import numpy as np
from rl_roa.envs.base import BenchmarkEnv

__all__ = ["Quadrotor1DEnv"]


class Quadrotor1DEnv(BenchmarkEnv):
    r"""A quadrotor moving along the vertical: :math:`\ddot z = T/m - g`.

    * State ``(z, z_dot)`` in X = [0, 2] x [-0.5, 1.5] (no periodic dims); leaving X ends
      the episode (e.g. hitting the ground at z = 0).
    * Action: ``Box(-1, 1, (1,))``, thrust ``T = m g (1 + a)`` in [0, 2 m g] (a = 0 hovers).
    * Goal: hover at ``z = 1``: ``|z - 1| <= 0.1`` and ``|z_dot| <= 0.1``.
    * Time: RK4, ``sim_dt`` = 0.01 s, ``dt`` = 0.05 s; episodes of 200 steps (10 s).

    Version history: v0 — first version.
    """

    ENV_ID = "rl_roa/Quadrotor1D-v0"
    state_names = ("z", "z_dot")
    STATE_LOW = (0.0, -0.5)
    STATE_HIGH = (2.0, 1.5)
    PERIODIC = (False, False)
    GOAL_CENTER = (1.0, 0.0)
    GOAL_HALFWIDTH = (0.1, 0.1)
    SIM_DT = 0.01
    DT = 0.05
    DEFAULT_HORIZON = 10.0
    DEFAULT_HOLD = 1.0
    DEFAULT_TAU = 0.3
    RECOMMENDED = {"samples": 400, "rounds": 20, "per_round": 20, "subdiv": 14}

    def __init__(self, *, mass: float = 1.0, g: float = 9.81, **kwargs) -> None:
        if not mass > 0:
            raise ValueError(f"mass must be > 0, got {mass}")
        self.mass, self.g = float(mass), float(g)
        super().__init__(**kwargs)

    def action_bounds(self):
        """Thrust bounds ``[0, 2 m g]``."""
        return np.array([0.0]), np.array([2.0 * self.mass * self.g])

    def params(self):
        """Physical parameters."""
        return {"mass": self.mass, "g": self.g}

    def field(self, x, u):
        """Vector field, component-major (2, N)."""
        out = np.empty_like(x)
        out[0] = x[1]
        out[1] = u[0] / self.mass - self.g
        return out
