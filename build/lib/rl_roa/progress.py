"""Progress bars for long stages (tqdm), silent unless asked for."""

from __future__ import annotations

from collections.abc import Iterable

from tqdm.auto import tqdm

__all__ = ["progress"]


def progress(iterable: Iterable, *, desc: str, disable: bool = True, total: int | None = None):
    """Wrap ``iterable`` in a tqdm bar unless ``disable``; bars vanish when done."""
    return tqdm(iterable, desc=desc, disable=disable, total=total, leave=False, dynamic_ncols=True)
