"""Model selection by certified coverage, and what identifies a certified policy.

Classes and functions
---------------------
StopTrainingOnCoverage
    ``callback_on_new_best`` of :class:`rl_roa.callbacks.RoACallback`: stops training once
    the best certified goal coverage reaches a threshold (like SB3's
    ``StopTrainingOnRewardThreshold`` under ``EvalCallback``).
policy_sha256
    SHA-256 of a policy's weights (its ``state_dict``), in a fixed order.

The versions a certificate depends on are the engine's
(:func:`rl_roa.certify.package_versions`): every face records them.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from numbers import Real
from typing import TYPE_CHECKING

import torch
from stable_baselines3.common.callbacks import BaseCallback

if TYPE_CHECKING:
    from rl_roa.callbacks.roa_callback import RoACallback

from rl_roa.certify import package_versions

__all__ = ["StopTrainingOnCoverage", "package_versions", "policy_sha256"]


class StopTrainingOnCoverage(BaseCallback):
    """Stop training once the certified goal coverage reaches a threshold.

    Pass it as ``callback_on_new_best`` of :class:`~rl_roa.callbacks.RoACallback`: it is
    called after each evaluation that raises ``roa/coverage`` above the best so far, and stops
    the training (returns ``False``) once ``parent.best_coverage >= threshold``. Like
    ``StopTrainingOnRewardThreshold`` under SB3's ``EvalCallback``.

    Parameters
    ----------
    threshold : float
        Coverage in [0, 1] (vol(certified RoA of the goal) / vol(X)). ``0.0`` stops after the
        first successful evaluation.
    verbose : int, default 0
        1: say why the training stops.

    Attributes
    ----------
    parent : RoACallback
        Set by the ``RoACallback`` that owns this callback.

    Raises
    ------
    TypeError
        If ``threshold`` is not a real number.
    ValueError
        If ``threshold`` lies outside [0, 1], or (when training starts) if the callback is not
        the ``callback_on_new_best`` of a ``RoACallback``.

    Examples
    --------
    >>> from rl_roa.callbacks import RoACallback, StopTrainingOnCoverage
    >>> stop = StopTrainingOnCoverage(0.3, verbose=1)
    >>> cb = RoACallback(callback_on_new_best=stop, eval_freq=5_000)
    >>> stop.parent is cb
    True
    """

    parent: RoACallback

    def __init__(self, threshold: float, verbose: int = 0) -> None:
        super().__init__(verbose=verbose)
        if isinstance(threshold, bool) or not isinstance(threshold, Real):
            raise TypeError(f"threshold must be a real number, got {threshold!r}")
        if not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1] (a coverage), got {threshold!r}")
        self.threshold = float(threshold)

    def _init_callback(self) -> None:
        if self.parent is None or not hasattr(self.parent, "best_coverage"):
            raise ValueError(
                "StopTrainingOnCoverage must be the callback_on_new_best of a RoACallback, "
                f"got parent {self.parent!r}"
            )

    def _on_step(self) -> bool:
        best = float(self.parent.best_coverage)
        continue_training = bool(best < self.threshold)
        if self.verbose >= 1 and not continue_training:
            print(
                f"Stopping training because the certified coverage {best:.4f} reached the "
                f"threshold {self.threshold}"
            )
        return continue_training


def policy_sha256(policy: torch.nn.Module | Mapping[str, torch.Tensor]) -> str:
    """SHA-256 of a policy's weights, independent of device and of the dict's order.

    Parameters
    ----------
    policy : torch.nn.Module or mapping of str to torch.Tensor
        An SB3 policy (``model.policy``) or a ``state_dict``.

    Returns
    -------
    str
        64 hex digits.

    Notes
    -----
    The hash runs over the ``state_dict`` entries sorted by name; for each entry it takes the
    name (UTF-8), the dtype (e.g. ``torch.float32``), the shape, and the raw bytes of the
    contiguous CPU tensor, each followed by a NUL byte. ``model.save`` then ``SAC.load`` (or
    any other algorithm) gives the same hash.

    Examples
    --------
    >>> import torch
    >>> net = torch.nn.Linear(2, 1)
    >>> policy_sha256(net) == policy_sha256(dict(reversed(net.state_dict().items())))
    True
    """
    if isinstance(policy, torch.nn.Module):
        state = policy.state_dict()
    elif isinstance(policy, Mapping):
        state = policy
    else:
        raise TypeError(
            f"policy must be a torch.nn.Module or a state_dict, got {type(policy).__name__}"
        )
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name]
        if not isinstance(tensor, torch.Tensor):
            raise TypeError(f"state_dict entry {name!r} is not a tensor: {type(tensor).__name__}")
        flat = tensor.detach().cpu().contiguous().reshape(-1)
        for part in (name, str(tensor.dtype), str(tuple(tensor.shape))):
            digest.update(part.encode("utf-8") + b"\0")
        digest.update(flat.view(torch.uint8).numpy().tobytes() + b"\0")
    return digest.hexdigest()
