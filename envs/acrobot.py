"""Two-link acrobot ``rl_roa/Acrobot-v0`` (paper Table I, "Acro"; Spong 1995)."""

from __future__ import annotations

import numpy as np
from rl_roa.envs.base import BenchmarkEnv, fast_cos, fast_sin

__all__ = ["AcrobotEnv"]


def _sin_cos(*angles: np.ndarray) -> list[np.ndarray]:
    """Sines of ``angles`` and the cosine of ``angles[-1]``, as numpy arrays."""
    return [fast_sin(x) for x in angles] + [fast_cos(angles[-1])]


class AcrobotEnv(BenchmarkEnv):
    r"""Acrobot: two links, torque at the elbow only.

    Parameters (DESIGN §3): m1 = m2 = 1, l1 = l2 = 1, centres of mass at lc1 = lc2 = 0.5
    (assumed: DESIGN gives none), moments of inertia about the centres of mass I1 = 0.2,
    I2 = 1, viscous damping b = 1 at both joints, g = 9.81. Equations
    :math:`M(q)\ddot q + C(q,\dot q)\dot q + b\dot q = \tau_g(q) + (0, \tau)^T`,
    theta1 measured from the downward vertical, theta2 relative to link 1.

    * State ``(theta1, theta2, theta1_dot, theta2_dot)`` in
      X = [0, 2 pi) x [-pi, pi) x [-6, 6]^2, both angles periodic.
    * Action: ``Box(-1, 1, (1,))``, torque ``max_torque * a`` (max_torque = 14 by default;
      controllers may saturate lower, e.g. the LQR at 7).
    * Goal: upright, ``(pi, 0, 0, 0)`` within ``(0.1, 0.1, 0.5, 0.5)``.
    * Time: RK4, ``sim_dt`` = 0.01 s, ``dt`` = 0.05 s; episodes of 400 steps (20 s);
      terminates when a velocity leaves [-6, 6].

    Version history: v0 — first version.
    """

    ENV_ID = "rl_roa/Acrobot-v0"
    state_names = ("theta1", "theta2", "theta1_dot", "theta2_dot")
    STATE_LOW = (0.0, -np.pi, -6.0, -6.0)
    STATE_HIGH = (2 * np.pi, np.pi, 6.0, 6.0)
    PERIODIC = (True, True, False, False)
    GOAL_CENTER = (np.pi, 0.0, 0.0, 0.0)
    GOAL_HALFWIDTH = (0.1, 0.1, 0.5, 0.5)
    SIM_DT = 0.01
    DT = 0.05
    DEFAULT_HORIZON = 30.0
    DEFAULT_HOLD = 1.0
    DEFAULT_TAU = 1.0
    #: The truth on a random subset of cells: every cell of 2^20 would need ~10^10 steps.
    #: "hybrid" is the paper's reading (its §V): trajectories followed outside X, where the
    #: swing-up passes 6 rad/s on its way up; one long step (at the paper's 25 s some states
    #: are still swinging); the GP modelling the images next to the goal. "hybrid/inside"
    #: stops trajectories at X's edge, as every other system does.
    RECOMMENDED = {
        "*": {"padding": 0.0, "truth_cells": 8192},
        "lqr": {"samples": 500, "rounds": 0, "per_round": 10, "subdiv": 20},
        "hybrid": {
            "samples": 312,
            "rounds": 0,
            "per_round": 10,
            "tau": 40.0,
            "escape": "ignore",
            "follow_outside": True,
            "targets": "image",
            "truth_horizon": 80.0,
            "subdiv": 16,
        },
        "hybrid/inside": {"samples": 1500, "rounds": 0, "per_round": 10, "subdiv": 20},
    }

    def __init__(
        self,
        *,
        m1: float = 1.0,
        m2: float = 1.0,
        l1: float = 1.0,
        lc1: float = 0.5,
        lc2: float = 0.5,
        i1: float = 0.2,
        i2: float = 1.0,
        damping: float = 1.0,
        g: float = 9.81,
        max_torque: float = 14.0,
        **kwargs,
    ) -> None:
        vals = (m1, m2, l1, lc1, lc2, i1, i2, max_torque)
        if not all(v > 0 for v in vals) or damping < 0:
            raise ValueError(f"acrobot parameters must be positive, got {vals}, damping={damping}")
        self.m1, self.m2, self.l1 = float(m1), float(m2), float(l1)
        self.lc1, self.lc2, self.i1, self.i2 = float(lc1), float(lc2), float(i1), float(i2)
        self.damping, self.g, self.max_torque = float(damping), float(g), float(max_torque)
        super().__init__(**kwargs)

    def action_bounds(self):
        """Torque bounds ``[-max_torque, max_torque]``."""
        return np.array([-self.max_torque]), np.array([self.max_torque])

    def params(self):
        """Physical parameters."""
        names = ("m1", "m2", "l1", "lc1", "lc2", "i1", "i2", "damping", "g", "max_torque")
        return {n: getattr(self, n) for n in names}

    def mass_matrix(self, theta2):
        """Entries ``(m11, m12, m22)`` of M(q), arrays shaped like ``theta2``."""
        c2 = np.cos(theta2)
        a = self.m2 * self.l1 * self.lc2
        m22 = self.i2 + self.m2 * self.lc2**2
        m12 = m22 + a * c2
        m11 = self.i1 + self.m1 * self.lc1**2 + self.m2 * self.l1**2 + m22 + 2 * a * c2
        return m11, m12, m22

    def bias(self, states, component_major: bool = False):
        """``h = C(q, qd) qd + b qd - tau_g(q)`` as two arrays (N,).

        ``states`` is (N, 4), or (4, N) with ``component_major=True``.
        """
        x = states if component_major else np.asarray(states).T
        t1, t2, w1, w2 = x[0], x[1], x[2], x[3]
        a = self.m2 * self.l1 * self.lc2
        s2 = np.sin(t2)
        s1 = np.sin(t1)
        s12 = np.sin(t1 + t2)
        g2 = self.m2 * self.g * self.lc2 * s12
        g1 = (self.m1 * self.lc1 + self.m2 * self.l1) * self.g * s1 + g2
        h1 = -a * s2 * (2 * w1 * w2 + w2**2) + self.damping * w1 + g1
        h2 = a * s2 * w1**2 + self.damping * w2 + g2
        return h1, h2

    def field(self, x, u):
        """Vector field, component-major (4, N) (the hot path: constants folded, few temps)."""
        t1, t2, w1, w2 = x[0], x[1], x[2], x[3]
        a = self.m2 * self.l1 * self.lc2
        m22 = self.i2 + self.m2 * self.lc2**2
        m11_0 = self.i1 + self.m1 * self.lc1**2 + self.m2 * self.l1**2 + m22
        g1c = (self.m1 * self.lc1 + self.m2 * self.l1) * self.g
        g2c = self.m2 * self.g * self.lc2
        b = self.damping
        s12, s1, s2, c2 = _sin_cos(t1 + t2, t1, t2)
        as2 = a * s2
        g2 = g2c * s12
        # r1 = -h1, r2 = u - h2 (see bias)
        r1 = as2 * (2.0 * w1 + w2) * w2
        r1 -= b * w1
        r1 -= g1c * s1
        r1 -= g2
        r2 = u[0] - as2 * w1 * w1
        r2 -= b * w2
        r2 -= g2
        ac2 = a * c2
        m12 = m22 + ac2
        m11 = m11_0 + 2.0 * ac2
        inv_det = 1.0 / (m11 * m22 - m12 * m12)
        out = np.empty_like(x)
        out[0] = w1
        out[1] = w2
        np.multiply(m22 * r1 - m12 * r2, inv_det, out=out[2])
        np.multiply(m11 * r2 - m12 * r1, inv_det, out=out[3])
        return out

    def energy(self, states) -> np.ndarray:
        """Total mechanical energy (N,); the potential is zero at the pivot height."""
        x = np.atleast_2d(states)
        t1, t2, w1, w2 = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
        m11, m12, m22 = self.mass_matrix(t2)
        kin = 0.5 * (m11 * w1**2 + 2 * m12 * w1 * w2 + m22 * w2**2)
        pot = -(self.m1 * self.lc1 + self.m2 * self.l1) * self.g * np.cos(t1) - (
            self.m2 * self.lc2 * self.g * np.cos(t1 + t2)
        )
        return kin + pot
