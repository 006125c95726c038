"""Where the GP arithmetic runs: one dtype (float64) and the torch device."""

from __future__ import annotations

import torch

__all__ = ["DTYPE", "resolve_device"]

#: Every GP tensor is float64: the kernel matrices of nearly noise-free maps are too badly
#: conditioned for float32.
DTYPE = torch.float64


def resolve_device(device=None) -> torch.device:
    """A torch device from ``None`` (CPU), a string or a :class:`torch.device`.

    Raises
    ------
    ValueError
        A CUDA device is asked for and torch sees none, or the string is no device.
    """
    if device is None:
        return torch.device("cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(
            f"device must be None, 'cpu', 'cuda' or a torch.device, got {device!r}"
        ) from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but torch sees no CUDA device")
    return dev
