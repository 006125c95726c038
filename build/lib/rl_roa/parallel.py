"""Embarrassingly parallel maps, on Ray when asked for and installed, else in this process.

Ray is an optional extra (``pip install rl-roa[ray]``) and is imported only when a
``ray_address`` is given. The results are the same as the single-process run's, in the
order of the inputs: each task is a pure function of its item.

``ray_address``:

- ``None``: plain ``[fn(item) for item in items]`` (no Ray).
- ``"local"``: a local Ray instance started here (``num_cpus`` workers; an instance already
  running in this process is reused). Without Ray installed: single-process, with a
  :class:`ParallelWarning`.
- ``"auto"`` or ``"host:port"`` / ``"ray://host:port"``: connect to an existing cluster
  (``ray.init(address=...)``); Ray must be installed.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable
from typing import Any

__all__ = ["ParallelWarning", "parallel_map", "ray_available"]


class ParallelWarning(UserWarning):
    """Ray was asked for but is not installed: the work ran in this process."""


def ray_available() -> bool:
    """Whether ``import ray`` works."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _ensure_ray(ray_address: str, num_cpus: int | None):
    import ray

    if not ray.is_initialized():
        if ray_address == "local":
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=ray_address, log_to_driver=False)
    return ray


def parallel_map(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    *,
    ray_address: str | None = None,
    num_cpus: int | None = None,
) -> list[Any]:
    """``[fn(item) for item in items]``, as Ray tasks when ``ray_address`` is given.

    Parameters
    ----------
    fn : callable
        A picklable function of one item: a module-level function of an importable
        module (the workers import it) or a :func:`functools.partial` of one.
    items : iterable
    ray_address : str, optional
        ``None``, ``"local"``, ``"auto"`` or a cluster address (see the module docstring).
    num_cpus : int, optional
        Workers of a local instance started here (default: all cores).

    Returns
    -------
    list
        The results, in the order of ``items``.

    Raises
    ------
    ImportError
        A cluster address is given but Ray is not installed.
    """
    items = list(items)
    if ray_address is None:
        return [fn(item) for item in items]
    if not isinstance(ray_address, str) or not ray_address:
        raise TypeError(f"ray_address must be None or a non-empty string, got {ray_address!r}")
    if not ray_available():
        if ray_address != "local":
            raise ImportError(
                f"ray_address={ray_address!r} needs Ray: pip install 'rl-roa[ray]'"
            ) from None
        warnings.warn(
            "Ray is not installed (pip install 'rl-roa[ray]'): running in this process",
            ParallelWarning,
            stacklevel=2,
        )
        return [fn(item) for item in items]
    if num_cpus is not None and (int(num_cpus) != num_cpus or num_cpus < 1):
        raise ValueError(f"num_cpus must be a positive integer, got {num_cpus!r}")
    ray = _ensure_ray(ray_address, num_cpus)
    task = ray.remote(_call)
    fn_ref = ray.put(fn)  # shipped once, not once per task
    return ray.get([task.remote(fn_ref, item) for item in items])


def _call(fn, item):
    """A Ray task: ``fn(item)`` (``ray.remote`` wants a plain function, not a partial)."""
    return fn(item)
