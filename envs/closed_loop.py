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
from typing import Any

import gymnasium as gym
from rl_roa.envs.adapters import ADAPTERS, StateAdapter, adapter_for
from rl_roa.envs.base import BenchmarkEnv

from rl_roa.closed_loop import ClosedLoopMap as _EngineClosedLoopMap
from rl_roa.system import SimulatorSystem, UnknownStateError, state_grid

__all__ = ["ClosedLoopMap", "closed_loop_map", "default_grid", "as_system", "resolve_system"]


_REQUIRED = ("state_space", "periodic", "dt", "step_batch", "obs_from_state")


def _is_system(obj: Any) -> bool:
    return all(hasattr(obj, name) for name in _REQUIRED)


def resolve_system(system: Any, *, simulator: bool = True, **simulator_kwargs: Any) -> Any:
    """The :class:`rl_roa.system.System` behind an env, by what the env offers (DESIGN §4.1).

    Tried in this order:

    1. *declared*: a system object (returned as is), an env id or env whose ``unwrapped``
       has the system attributes (the ``rl_roa/...`` benchmark envs), or an adapter
       (Gymnasium's ``Pendulum-v1``, ``MountainCarContinuous-v0``);
    2. *simulator-backed* (``simulator=True``): an env whose state can be read and written
       (:class:`rl_roa.system.SimulatorSystem`, which then resets and steps that env: pass a
       private instance, or an id).

    Parameters
    ----------
    system : str, gymnasium.Env or system
        An env id is made with ``gymnasium.make``.
    simulator : bool, default True
        Allow the simulator-backed path.
    **simulator_kwargs
        Passed to :class:`~rl_roa.system.SimulatorSystem` (``state_space``, ``periodic``,
        ``terminal``, ``goal``, ``dt``).

    Raises
    ------
    ValueError
        For an id Gymnasium cannot make.
    rl_roa.system.UnknownStateError
        When no path applies; the message says what to provide.
    """
    if isinstance(system, StateAdapter | BenchmarkEnv):
        return system
    if _is_system(system) and not isinstance(system, gym.Wrapper):
        return system
    if isinstance(system, str) and system in ADAPTERS:
        return adapter_for(system)
    if isinstance(system, str | gym.envs.registration.EnvSpec):
        if isinstance(system, str) and system.startswith("rl_roa/"):
            import rl_roa.envs  # noqa: F401  (registers the ids)
        try:
            system = gym.make(system)
        except gym.error.Error as exc:
            raise ValueError(f"cannot make env {system!r}: {exc}") from exc
    if not isinstance(system, gym.Env):
        raise TypeError(f"cannot make a system out of {system!r}")
    if _is_system(system.unwrapped):
        return system.unwrapped
    spec = getattr(system.unwrapped, "spec", None) or getattr(system, "spec", None)
    if spec is not None and spec.id in ADAPTERS:
        return adapter_for(system)
    if simulator:
        return SimulatorSystem(system, **simulator_kwargs)
    raise UnknownStateError(
        f"no batched dynamics for {spec.id if spec else type(system.unwrapped).__name__}: pass "
        "an object with state_space, periodic, dt, step_batch and obs_from_state, let the "
        "simulator be stepped (an env whose state can be read and written), or use "
        "source='model' (recorded transitions only)"
    )


#: The name the engine-facing helpers below have always used.
as_system = resolve_system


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
        stop_outside: bool | None = None,
    ) -> None:
        super().__init__(
            as_system(system), controller, tau, control_period, stop_outside=stop_outside
        )


def closed_loop_map(
    system,
    controller,
    tau: float | None = None,
    control_period=None,
    *,
    stop_outside: bool | None = None,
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
    stop_outside : bool, optional
        Stop states that leave X (see :class:`rl_roa.closed_loop.ClosedLoopMap`; default:
        the system's ``stop_outside``, else True); False follows them outside, e.g. to test
        a controller's physics.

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
    ``subdiv`` (``2**subdiv`` cells, bisected round-robin like CMGDB; see
    :func:`rl_roa.system.state_grid`).
    """
    from rl_roa.grid import Grid

    s = resolve_system(system)
    if (shape is None) == (subdiv is None):
        raise ValueError(f"give exactly one of shape and subdiv, got {shape!r} and {subdiv!r}")
    if subdiv is not None:
        return state_grid(s, int(subdiv))
    return Grid(s.state_space.low, s.state_space.high, shape, s.periodic)
