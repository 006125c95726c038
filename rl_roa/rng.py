"""Keep the process-wide random generators as they were around library work."""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator

import numpy as np
import torch

__all__ = ["global_rng_kept"]


@contextlib.contextmanager
def global_rng_kept() -> Iterator[None]:
    """Restore the global random generators on exit, whatever happens inside.

    These are torch's (CPU and every initialised CUDA device), numpy's legacy one and
    ``random``'s. Training code draws from them (SB3 samples actions and minibatches from
    torch's), so an analysis run beside it, such as :class:`~rl_roa.callbacks.RoACallback`'s,
    must leave them alone: otherwise adding a monitoring callback changes what is trained.
    Not thread-safe: another thread drawing meanwhile sees the inside's draws and then loses
    its own.
    """
    cuda = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    np_state, py_state = np.random.get_state(), random.getstate()  # noqa: NPY002
    with torch.random.fork_rng(devices=cuda):
        try:
            yield
        finally:
            np.random.set_state(np_state)  # noqa: NPY002
            random.setstate(py_state)
