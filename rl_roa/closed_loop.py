"""The closed-loop time-τ map of a batched system under a controller, counting propagations.

A *system* is anything with ``step_batch(states, actions, n_substeps=None)``, ``dt`` (the
control period), ``sim_dt`` (the integrator step: one propagation), ``state_space`` (a box
with ``low``/``high``) and ``periodic`` — the benchmark envs of :mod:`rl_roa.envs`, their
adapters of stock Gymnasium envs, or a user's own. The engine needs no more than this to
turn any controller (an analytic one, a saved SB3 policy, the policy being trained) into the
map φτ it analyses.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rl_roa.system import in_box

__all__ = ["ClosedLoopMap"]


class ClosedLoopMap:
    """Batched time-τ map ``x -> φτ(x)`` of ``system`` under ``controller``.

    The controller is evaluated once per control period and held (zero-order hold) over
    its integrator substeps.

    Parameters
    ----------
    system : object
        See the module docstring.
    controller : callable
        ``(N, M) -> (N, U)`` actions in the system's action units.
    tau : float
        Duration in seconds; a whole number of control periods.
    control_period : float, optional
        Zero-order-hold period, a whole multiple of ``sim_dt`` (default: ``system.dt``).
    stop_outside : bool, optional
        States that leave X along a non-periodic dimension stop there and cost no further
        propagations: their image is outside X either way, which is all the analysis uses of
        it (the sink; a pair dropped from the fit). Default: the system's ``stop_outside``,
        else True. Non-finite states (a simulator's failure termination) always stop: the
        controller cannot be asked about them.

    Attributes
    ----------
    propagations : int
        Integrator steps of one state spent so far (DESIGN §1).
    n_periods, substeps : int
        Control periods per call and integrator steps per period.
    """

    def __init__(
        self,
        system: Any,
        controller: Callable,
        tau: float,
        control_period: float | None = None,
        *,
        stop_outside: bool | None = None,
    ) -> None:
        if not callable(controller):
            raise TypeError(f"controller must be callable, got {controller!r}")
        period = float(system.dt if control_period is None else control_period)
        sim_dt = float(getattr(system, "sim_dt", system.dt / getattr(system, "n_substeps", 1)))
        sub = period / sim_dt
        if period <= 0 or abs(sub - round(sub)) > 1e-9 or round(sub) < 1:
            raise ValueError(
                f"control_period={period} must be a positive multiple of sim_dt={sim_dt}"
            )
        n = float(tau) / period
        if not np.isfinite(n) or tau <= 0 or abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ValueError(
                f"tau={tau} must be a positive multiple of the control period {period}"
            )
        self.system = system
        self.controller = controller
        self.tau = float(tau)
        self.control_period = period
        self.substeps = int(round(sub))
        self.n_periods = int(round(n))
        if stop_outside is None:
            stop_outside = getattr(system, "stop_outside", True)
        self.stop_outside = bool(stop_outside)
        self.propagations = 0
        self._low = np.asarray(system.state_space.low, dtype=np.float64)
        self._high = np.asarray(system.state_space.high, dtype=np.float64)
        self._periodic = np.asarray(system.periodic, dtype=bool)

    @property
    def steps_per_call(self) -> int:
        """Propagations per state and call (at most, with ``stop_outside``)."""
        return self.n_periods * self.substeps

    @property
    def grid_box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lower, upper, periodic)`` of the state box X."""
        return self._low.copy(), self._high.copy(), self._periodic.copy()

    def _inside(self, x: np.ndarray) -> np.ndarray:
        return in_box(x, self._low, self._high, self._periodic)

    def __call__(self, states) -> np.ndarray:
        """Images of states (N, M) after ``tau`` seconds."""
        x = np.array(states, dtype=np.float64, copy=True)
        m = len(self._low)
        if x.ndim != 2 or x.shape[1] != m:
            raise ValueError(f"states must have shape (N, {m}), got {x.shape}")
        active = self._go_on(x)
        for _ in range(self.n_periods):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            xa = x[idx]
            with np.errstate(invalid="ignore", over="ignore"):
                u = self.controller(xa)
            x[idx] = self.system.step_batch(xa, u, n_substeps=self.substeps)
            self.propagations += idx.size * self.substeps
            active[idx] = self._go_on(x[idx])
        return x

    def _go_on(self, x: np.ndarray) -> np.ndarray:
        return self._inside(x) if self.stop_outside else np.all(np.isfinite(x), axis=1)

    def __repr__(self) -> str:
        return (
            f"ClosedLoopMap({type(self.system).__name__}, tau={self.tau}, "
            f"propagations={self.propagations:,})"
        )
