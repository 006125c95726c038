"""The closed-loop time-τ map of a system under a controller, for the engine.

:func:`closed_loop_map` returns a :class:`ClosedLoopMap`: a callable ``(N, M) -> (N, M)``
that runs the closed loop for ``tau`` seconds (controller evaluated once per control period,
zero-order hold) and counts propagations. Returned states are **wrapped** into X along the
periodic dimensions (the engine re-lifts images relative to the image of the cell centre).
Non-finite results stay NaN (the engine sends them to its sink); states that leave X along a
non-periodic dimension are integrated on regardless (the engine decides what escaping means).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["ClosedLoopMap", "closed_loop_map", "default_grid", "as_system"]


def as_system(system):
    """An object with ``step_batch``, ``dt``, ``sim_dt``, ``state_space``, ``periodic``, ``goal``.

    Accepts an env id (``"rl_roa/Pendulum-v0"``, or a stock id with an adapter such as
    ``"Pendulum-v1"``), a benchmark env (wrapped or not), a stock env with an adapter, or such
    an object itself (returned unchanged).
    """
    from rl_roa.envs.adapters import ADAPTERS, StateAdapter, adapter_for
    from rl_roa.envs.base import BenchmarkEnv
    from rl_roa.envs.controllers import make_env

    if isinstance(system, StateAdapter | BenchmarkEnv):
        return system
    if isinstance(system, str):
        return adapter_for(system) if system in ADAPTERS else make_env(system)
    raw = getattr(system, "unwrapped", None)
    if isinstance(raw, BenchmarkEnv):
        return raw
    if raw is not None:
        return adapter_for(system)
    if all(hasattr(system, a) for a in ("step_batch", "dt", "sim_dt", "state_space", "periodic")):
        return system
    raise TypeError(f"cannot make a system out of {system!r}")


class ClosedLoopMap:
    """Batched time-τ map ``x -> phi_tau(x)`` of ``system`` under ``controller``.

    Parameters
    ----------
    system : BenchmarkEnv or StateAdapter
        See :func:`as_system`.
    controller : callable
        ``(N, M) -> (N, U)`` actions in the system's action units (normalised for benchmark
        envs, stock units for adapters).
    tau : float
        Duration in seconds; a whole number of control periods.
    control_period : float, optional
        Zero-order-hold period of the controller, a whole multiple of ``sim_dt``
        (default: the system's ``dt``).

    Attributes
    ----------
    propagations : int
        Integrator steps times states spent so far (DESIGN §1).
    n_periods : int
        Control periods per call.
    """

    def __init__(self, system, controller: Callable, tau: float, control_period=None) -> None:
        self.system = as_system(system)
        if not callable(controller):
            raise TypeError(f"controller must be callable, got {controller!r}")
        self.controller = controller
        period = self.system.dt if control_period is None else float(control_period)
        sub = period / self.system.sim_dt
        if period <= 0 or abs(sub - round(sub)) > 1e-9:
            raise ValueError(
                f"control_period={period} must be a positive multiple of sim_dt="
                f"{self.system.sim_dt}"
            )
        n = float(tau) / period
        if tau <= 0 or abs(n - round(n)) > 1e-9:
            raise ValueError(
                f"tau={tau} must be a positive multiple of the control period {period}"
            )
        self.tau = float(tau)
        self.control_period = period
        self.substeps = int(round(sub))
        self.n_periods = int(round(n))
        self.propagations = 0

    @property
    def steps_per_call(self) -> int:
        """Propagations per state and call."""
        return self.n_periods * self.substeps

    @property
    def grid_box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lower, upper, periodic)`` of the state box X."""
        s = self.system
        return s.state_space.low.copy(), s.state_space.high.copy(), np.array(s.periodic)

    def __call__(self, states) -> np.ndarray:
        """Images of states (N, M) after ``tau`` seconds, periodic dims wrapped."""
        x = np.asarray(states, dtype=np.float64)
        m = self.system.state_space.shape[0]
        if x.ndim != 2 or x.shape[1] != m:
            raise ValueError(f"states must have shape (N, {m}), got {x.shape}")
        for _ in range(self.n_periods):
            with np.errstate(invalid="ignore", over="ignore"):
                u = self.controller(x)
            x = self.system.step_batch(x, u, n_substeps=self.substeps)
        self.propagations += x.shape[0] * self.steps_per_call
        return x

    def __repr__(self) -> str:
        return (
            f"ClosedLoopMap({type(self.system).__name__}, tau={self.tau}, "
            f"propagations={self.propagations:,})"
        )


def closed_loop_map(system, controller, tau: float | None = None, control_period=None):
    """The time-τ closed-loop map for the engine (:class:`ClosedLoopMap`).

    Parameters
    ----------
    system : str or env or StateAdapter
        E.g. ``"rl_roa/Pendulum-v0"``; see :func:`as_system`.
    controller : callable or str
        A batched controller, or the name of a registered one (:func:`get_controller`).
    tau : float, optional
        Seconds (default: the system's ``DEFAULT_TAU``).
    control_period : float, optional
        Zero-order-hold period (default: the system's ``dt``).

    Examples
    --------
    >>> import numpy as np
    >>> phi = closed_loop_map("rl_roa/Pendulum-v0", "lqr", tau=1.0)
    >>> y = phi(np.array([[0.1, 0.0]]))
    >>> bool(abs(y[0, 0]) < 0.1), phi.propagations
    (True, 100)
    """
    sysobj = as_system(system)
    if isinstance(controller, str):
        from rl_roa.envs.controllers import get_controller

        controller = get_controller(sysobj, controller)
    if tau is None:
        tau = getattr(sysobj, "DEFAULT_TAU", 1.0)
    return ClosedLoopMap(sysobj, controller, tau, control_period)


def default_grid(system, shape=None, subdiv: int | None = None):
    """An :class:`rl_roa.Grid` of the state box X of ``system``.

    Give either ``shape`` (cells per dimension, int or sequence of powers of two) or
    ``subdiv`` (``2**subdiv`` cells, bisected round-robin like CMGDB).
    """
    from rl_roa.grid import Grid

    s = as_system(system)
    low, high, per = s.state_space.low, s.state_space.high, s.periodic
    if (shape is None) == (subdiv is None):
        raise ValueError(f"give exactly one of shape and subdiv, got {shape!r} and {subdiv!r}")
    if subdiv is not None:
        return Grid.from_subdiv(low, high, int(subdiv), per)
    return Grid(low, high, shape, per)
