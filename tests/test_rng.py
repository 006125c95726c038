"""global_rng_kept: the process-wide generators come back as they were."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from rl_roa.rng import global_rng_kept


def _draws():
    return torch.rand(3).tolist(), np.random.rand(3).tolist(), [random.random() for _ in range(3)]  # noqa: NPY002


def test_draws_inside_nested_or_raising_leave_the_generators_alone():
    torch.manual_seed(1), np.random.seed(1), random.seed(1)  # noqa: NPY002
    expected = _draws()
    torch.manual_seed(1), np.random.seed(1), random.seed(1)  # noqa: NPY002
    with global_rng_kept():
        torch.manual_seed(7), np.random.seed(7), random.seed(7)  # noqa: NPY002
        _draws()
        with global_rng_kept():
            _draws()
    with pytest.raises(RuntimeError), global_rng_kept():
        _draws()
        raise RuntimeError("inside")
    assert _draws() == expected
