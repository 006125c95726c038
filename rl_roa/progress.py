"""Progress of long stages: a tqdm bar on a terminal, one line per stage otherwise.

Every stage that reports progress goes through :func:`progress`, so piped or logged output
(CI, ``rl-roa analyze > log``) holds one readable line per finished stage instead of a bar's
carriage returns and cursor movements.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator

__all__ = ["progress", "StageLine"]


class StageLine:
    """A stand-in for a tqdm bar off a terminal: counts, then prints one line when closed.

    Supports what the engine uses of a bar: iteration, ``update(n)`` and ``close()``. The
    line (``"GP predict: 16 chunks, 1.2 s"``) goes to stderr, like tqdm's bars.
    """

    def __init__(self, iterable: Iterable | None, *, desc: str, total: int | None, unit: str):
        self.iterable = iterable
        self.desc = desc
        self.total = total
        self.unit = unit
        self.n = 0
        self._t0 = time.perf_counter()
        self._closed = False

    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError(f"progress({self.desc!r}) was made without an iterable")
        try:
            for item in self.iterable:
                yield item
                self.n += 1
        finally:
            self.close()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more steps done."""
        self.n += n

    def close(self) -> None:
        """Print the stage's line once (later calls do nothing)."""
        if self._closed:
            return
        self._closed = True
        done = (
            f"{self.n}" if self.total is None or self.n == self.total else f"{self.n}/{self.total}"
        )
        seconds = time.perf_counter() - self._t0
        units = self.unit if self.n == 1 else f"{self.unit}s"
        print(f"{self.desc}: {done} {units}, {seconds:.1f} s", file=sys.stderr, flush=True)


def progress(
    iterable: Iterable | None = None,
    *,
    desc: str,
    disable: bool = True,
    total: int | None = None,
    unit: str = "step",
):
    """Track ``iterable`` (or steps counted with ``update``) through a long stage.

    Parameters
    ----------
    iterable : iterable, optional
        What the stage loops over; None for a bar advanced by ``update(n)``.
    desc : str
        Name of the stage, shown before the count.
    disable : bool, default True
        Nothing is shown when True (the callers' ``show_progress=False``).
    total : int, optional
        Expected number of steps (default ``len(iterable)`` when it has one).
    unit : str, default "step"
        What one step is ("chunk", "round").

    Returns
    -------
    tqdm or StageLine or iterable
        A tqdm bar that vanishes when done if stderr is a terminal; else a
        :class:`StageLine` printing one line at the end; with ``disable``, a silent tqdm (so
        ``update``/``close`` still work).
    """
    from tqdm.auto import tqdm

    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    if disable:
        return tqdm(iterable, desc=desc, total=total, disable=True)
    if not _stderr_is_terminal():
        return StageLine(iterable, desc=desc, total=total, unit=unit)
    return tqdm(
        iterable, desc=desc, total=total, unit=unit, leave=False, dynamic_ncols=True, disable=None
    )


def _stderr_is_terminal() -> bool:
    """Whether stderr is a terminal (tqdm's own test for ``disable=None``)."""
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):  # replaced or closed streams
        return False
