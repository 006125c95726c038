"""The closed-loop time-τ map of a system under a controller, for the engine.

:func:`closed_loop_map` returns a :class:`ClosedLoopMap`: a callable ``(N, M) -> (N, M)``
that runs the closed loop for ``tau`` seconds (controller evaluated once per control period,
zero-order hold) and counts propagations. Returned states are **wrapped** into X along the
periodic dimensions (the engine re-lifts images relative to the image of the cell centre).
States that leave X along a non-periodic dimension, or become non-finite, stop there and cost
no more propagations (``stop_outside=False`` integrates on).
"""

from __future__ import annotations

from collections.abc import Callable

from rl_roa.closed_loop import ClosedLoopMap as _EngineClosedLoopMap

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


class ClosedLoopMap(_EngineClosedLoopMap):
    """:class:`rl_roa.closed_loop.ClosedLoopMap` of a system given as an env id or env.

    ``system`` goes through :func:`as_system` (``"rl_roa/Pendulum-v0"``, ``"Pendulum-v1"``,
    an env instance, …); everything else is the engine's class.
    """

    def __init__(
        self,
        system,
        controller: Callable,
        tau: float,
        control_period=None,
        *,
        stop_outside: bool = True,
    ) -> None:
        super().__init__(
            as_system(system), controller, tau, control_period, stop_outside=stop_outside
        )


def closed_loop_map(
    system, controller, tau: float | None = None, control_period=None, *, stop_outside: bool = True
):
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
    stop_outside : bool, default True
        Stop states that leave X (see :class:`rl_roa.closed_loop.ClosedLoopMap`); False
        follows them outside, e.g. to test a controller's physics.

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
    return ClosedLoopMap(sysobj, controller, tau, control_period, stop_outside=stop_outside)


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
