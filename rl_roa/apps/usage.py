"""Checks of the ``rl-roa`` command line that turn user mistakes into one-line messages.

Everything here runs before an analysis spends time or memory: an unknown env id, an env
rl-roa cannot step, a confidence outside (0, 1), a missing file, a grid that will not fit.
Each check raises :class:`UsageError` with what was wrong and what would be accepted;
:func:`rl_roa.apps.cli.main` prints it on one line and exits with status 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rl_roa.grid import DEFAULT_MEMORY_LIMIT, Grid, GridTooLargeError

__all__ = [
    "UsageError",
    "USER_ERRORS",
    "check_analyze_args",
    "check_env",
    "check_grid_memory",
    "one_line",
]


class UsageError(ValueError):
    """A mistake in the command line: the message says what was wrong and what is accepted."""


#: Exceptions that report a user's mistake, not a bug: printed as one line, exit status 2.
#: The engine raises ``TypeError``/``ValueError`` for bad arguments (STYLE), and
#: ``GridTooLargeError`` (a ``MemoryError``) before allocating a grid that will not fit.
USER_ERRORS: tuple[type[BaseException], ...] = (
    UsageError,
    GridTooLargeError,
    argparse.ArgumentTypeError,
    FileNotFoundError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
    ValueError,
    TypeError,
)


def one_line(error: BaseException) -> str:
    """The message of ``error`` on one line (whitespace runs collapsed)."""
    text = " ".join(str(error).split())
    if isinstance(error, FileNotFoundError) and error.filename and error.strerror:
        text = f"{error.strerror}: {error.filename}"
    plain = UsageError | GridTooLargeError | ValueError | argparse.ArgumentTypeError
    if not text or not isinstance(error, plain):
        text = f"{type(error).__name__}: {text}" if text else type(error).__name__
    return text


def _accepted_envs() -> str:
    from rl_roa.envs import ENV_IDS
    from rl_roa.envs.adapters import ADAPTERS

    return ", ".join([*ENV_IDS, *ADAPTERS])


def check_env(env_id: str):
    """The system of ``env_id`` (:func:`rl_roa.envs.closed_loop.as_system`), or a UsageError.

    Unknown ids and envs rl-roa cannot step (discrete actions, e.g. ``CartPole-v1``, or a
    state that can be neither read nor written) get a message listing the declared ids.
    """
    import gymnasium

    from rl_roa.envs.closed_loop import as_system

    try:
        return as_system(env_id)
    except (gymnasium.error.Error, ValueError) as e:  # NameNotFound, no readable state, ...
        raise UsageError(
            f"--env {env_id!r}: {one_line(e)} Use one of: {_accepted_envs()}"
        ) from None
    except TypeError:
        pass
    why = "has no batched dynamics or state adapter in rl-roa"
    try:
        env = gymnasium.make(env_id)
    except Exception:  # noqa: BLE001 (the id resolved once; say what we know)
        env = None
    if env is not None:
        space = env.action_space
        env.close()
        if not isinstance(space, gymnasium.spaces.Box):
            why = f"has discrete actions ({space}); rl-roa needs continuous (Box) actions"
    raise UsageError(f"--env {env_id!r} {why}. Use one of: {_accepted_envs()}")


def check_grid_memory(grid: Grid, *, pruned: bool, limit: int | None = None) -> None:
    """:meth:`Grid.check_memory`, with the largest ``--grid 2^K`` that fits in the message."""
    try:
        grid.check_memory(limit, pruned=pruned)
    except GridTooLargeError as e:
        fits = None
        k = int(sum(int(n).bit_length() - 1 for n in grid.shape))
        limit = DEFAULT_MEMORY_LIMIT if limit is None else int(limit)
        while k > 0 and fits is None:
            k -= 1
            g = Grid.from_subdiv(grid.lower, grid.upper, k, grid.periodic)
            if g.memory_estimate(pruned=pruned) <= limit:
                fits = k
        hint = "" if fits is None else f"; the largest --grid that fits is 2^{fits}"
        raise GridTooLargeError(f"--grid: {one_line(e)}{hint}") from None


def _positive(args, name: str, *, zero: bool = False) -> None:
    value = getattr(args, name, None)
    if value is None:
        return
    if value < 0 or (value == 0 and not zero):
        bound = ">= 0" if zero else "> 0"
        flag = "--" + name.replace("_", "-")
        raise UsageError(f"{flag} {value}: must be {bound}")


def check_analyze_args(args: argparse.Namespace) -> None:
    """Check the values of ``rl-roa analyze`` that need no env: ranges and files."""
    c = args.confidence  # None: the env's recommended setting
    if c is not None and not 0.0 < c < 1.0:
        raise UsageError(f"--confidence {c}: must lie strictly between 0 and 1, e.g. 0.95")
    for name in ("samples", "per_round", "max_pairs", "tau", "truth_horizon"):
        _positive(args, name)
    # budget and truth_cells: 0 is how "none" / "all" arrive (no cap, every cell).
    for name in ("rounds", "checks", "audit", "padding", "budget", "truth_cells"):
        _positive(args, name, zero=True)
    spec = args.controller
    if spec.endswith(".zip") and not Path(spec).is_file():
        raise UsageError(f"--controller {spec}: no such file (a saved SB3 policy .zip)")
    if args.data is not None and not Path(args.data).is_file():
        raise UsageError(f"--data {args.data}: no such file (transitions .npz)")
    if args.source == "model" and args.data is None:
        raise UsageError("--source model needs --data transitions.npz")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
