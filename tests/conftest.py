"""Shared pytest fixtures and the suite's thread setting (``RL_ROA_THREADS``, default 1)."""

from __future__ import annotations

import os

import pytest
import torch

from tests.numerics import THREADS

# Subprocesses (the CLI, zoo, Ray workers) inherit the setting; this process's BLAS read
# these variables when numpy loaded, which is why `make test` exports them too.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, str(THREADS))
os.environ.setdefault("RL_ROA_THREADS", str(THREADS))
torch.set_num_threads(THREADS)


@pytest.fixture
def pinned_threads():
    """``RL_ROA_THREADS`` torch threads for the test: more stall on OpenMP barriers here."""
    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    yield
    torch.set_num_threads(threads)
