"""What a user hands the applications: a controller and recorded transitions.

Functions
---------
load_controller
    A batched controller from a built-in name, ``module:callable`` or a saved SB3 policy.
load_transitions
    Recorded transitions from an ``.npz`` (a ``TransitionRecorder``'s buffer).
"""

from __future__ import annotations

import importlib

import numpy as np

from rl_roa.apps.usage import UsageError

__all__ = ["load_controller", "load_transitions"]


def load_controller(spec: str, env_id: str):
    """A batched controller from a built-in name, ``module:callable`` or a saved SB3 policy.

    ``module:callable`` may name a controller (``(N, M) -> (N, U)``) or a factory taking no
    arguments that returns one. A path ending in ``.zip`` is loaded with SB3's
    ``load`` for SAC/TD3/PPO/… and queried deterministically on the env's observations.
    """
    if spec.endswith(".zip"):
        from rl_roa.callbacks.policy import policy_controller

        return policy_controller(spec, env_id)
    if ":" in spec:
        module, _, name = spec.partition(":")
        try:
            obj = getattr(importlib.import_module(module), name)
        except ImportError as e:
            raise UsageError(f"--controller {spec}: cannot import {module!r} ({e})") from None
        except AttributeError:
            raise UsageError(f"--controller {spec}: module {module!r} has no {name!r}") from None
        if isinstance(obj, type) or (callable(obj) and _takes_no_arguments(obj)):
            obj = obj()
        if not callable(obj):
            raise TypeError(f"{spec} is not callable")
        return obj
    from rl_roa.envs.controllers import controller_names, get_controller

    try:
        return get_controller(env_id, spec)
    except ValueError:
        names = ", ".join(n for _, n in controller_names(env_id)) or "none"
        raise UsageError(
            f"--controller {spec!r}: not a built-in controller of {env_id} (built-ins: {names}), "
            "a module:callable or a saved SB3 policy (.zip)"
        ) from None


def _takes_no_arguments(fn) -> bool:
    import inspect

    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return all(
        p.default is not p.empty or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in params
    )


def load_transitions(path) -> dict:
    """Recorded transitions from an ``.npz``: ``states``, ``actions``, ``next_states``.

    Optional: ``dones`` (or ``terminated`` / ``truncated``, combined), ``dt`` (a scalar or
    one value per row, which must all agree), and ``terminated``, ``rewards`` and
    ``observations`` (kept as they are, for an env without declared dynamics), as written by
    ``np.savez(path, **TransitionRecorder.get_transitions())``.
    """
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("states", "actions", "next_states") if k not in z]
        if missing:
            raise ValueError(f"{path} lacks {missing}; it holds {sorted(z.files)}")
        data = {k: np.asarray(z[k]) for k in ("states", "actions", "next_states")}
        if "dones" in z:
            data["dones"] = np.asarray(z["dones"], dtype=bool)
        elif "terminated" in z or "truncated" in z:
            n = len(data["states"])
            data["dones"] = np.zeros(n, dtype=bool)
            for k in ("terminated", "truncated"):
                if k in z:
                    data["dones"] |= np.asarray(z[k], dtype=bool).reshape(-1)
        for k in ("terminated", "rewards", "observations"):  # what complete_system reads
            if k in z:
                data[k] = np.asarray(z[k])
        if "dt" in z:
            dt = np.unique(np.asarray(z["dt"], dtype=np.float64).reshape(-1))
            if dt.size != 1:
                raise ValueError(f"{path}: the transitions have several dt values {dt[:5]}")
            data["dt"] = float(dt[0])
    return data
