"""GPMG end to end: sample, fit, analyse, and refine where it matters (paper, Steps 1–4).

:func:`gpmg` runs the whole method on any batched closed-loop time-τ map (which it only
queries at sampled initial states, counting propagations) and returns the final analysis
and the history of its rounds.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rl_roa.analysis import AnalysisResult, analyze
from rl_roa.data import Pairs, rollout_pairs, sample_states
from rl_roa.grid import Grid
from rl_roa.maps import GPMap
from rl_roa.progress import progress
from rl_roa.surrogate import GPSurrogate

__all__ = ["STRATEGIES", "GPMGResult", "gpmg", "propose_states", "goal_attractor"]

STRATEGIES = ("roa", "sigma", "uniform")


@dataclass
class GPMGResult:
    """Outcome of :func:`gpmg`.

    Attributes
    ----------
    analysis : AnalysisResult
        Morse graph and RoA of the final confidence map.
    surrogate : GPSurrogate
    pairs : Pairs
        All data used, with the propagations spent.
    goal : int or None
        Morse node of the attractor of interest in ``analysis``.
    history : list of dict
        One entry per round: ``round``, ``pairs``, ``propagations``, ``coverage``,
        ``morse_nodes``, ``attractors``, ``gp_rmse`` (on the new round's pairs before they
        were added), seconds, and ``roa_ratio``/``false_positive`` when a truth was given.
    sigma : ndarray, shape (n_cells, M)
        GP σ at the cell centres of the final map.
    """

    analysis: AnalysisResult
    surrogate: GPSurrogate
    pairs: Pairs
    goal: int | None
    history: list[dict[str, Any]] = field(default_factory=list)
    sigma: np.ndarray | None = None

    @property
    def propagations(self) -> int:
        """Propagations of the true system spent in total."""
        return int(self.pairs.propagations)

    def coverage(self) -> float:
        """Coverage of the goal attractor (0 when there is none)."""
        return 0.0 if self.goal is None else self.analysis.coverage(self.goal)


def goal_attractor(
    result: AnalysisResult,
    goal_point,
    halfwidth=None,
    *,
    margin_cells: float = 2.0,
    margin_fraction: float = 0.15,
) -> int | None:
    """The attractor of interest: the attractor whose Morse set holds ``goal_point``.

    Falls back to the attractor whose set comes nearest the goal (within 5 % of X's extent
    per dimension), and None when there is none: an attractor elsewhere whose *region*
    holds the goal is not the goal's (a hanging pendulum's basin may hold the upright
    state when the policy cannot balance).

    With ``halfwidth`` (the goal box ``goal_point ± halfwidth``, as in the ground truth),
    the attractor must also lie inside that box grown by ``margin_cells`` cells or
    ``margin_fraction`` of X's extent, whichever is larger: a large recurrent set that merely
    passes through the goal (a pendulum rotating for ever) is no certificate of reaching it,
    while an outer approximation of the goal equilibrium a few cells (or a GP's uncertainty)
    wide still is. What such a certificate promises — reaching that neighbourhood of the
    goal — is what ``roa_ratio``/``false_positive`` and the callback's empirical check
    measure against the simulated truth.
    """
    if goal_point is None or not result.attractors:
        return None
    goal_point = np.asarray(goal_point, dtype=float)
    grid = result.grid

    def box(a: int) -> tuple[np.ndarray, np.ndarray]:
        d = result.morse_graph.nodes[a]
        return np.asarray(d["lower"]), np.asarray(d["upper"])

    def dist(a: int) -> float:
        lo, hi = box(a)
        gap = grid.wrap_difference(np.clip(goal_point, lo, hi) - goal_point)
        return float(np.max(np.abs(gap) / grid.period))

    node = result.node_containing(goal_point)
    if node is None or node not in result.attractors:
        node = min(result.attractors, key=dist)
        if dist(node) >= 0.05:
            return None
    if halfwidth is not None:
        slack = np.maximum(margin_cells * grid.width, margin_fraction * grid.period)
        reach = np.asarray(halfwidth, dtype=float) + slack
        lo, hi = box(node)
        lo_d = grid.wrap_difference(lo - goal_point)
        extent = hi - lo
        inside = (lo_d >= -reach - 1e-12) & (lo_d + extent <= reach + 1e-12)
        if not np.all(inside):
            return None
    return node


def _boundary_cells(grid: Grid, mask: np.ndarray) -> np.ndarray:
    """Cells outside ``mask`` with a face neighbour inside it."""
    arr = mask.reshape(grid.shape)
    near = np.zeros_like(arr)
    for d in range(grid.ndim):
        for shift in (-1, 1):
            rolled = np.roll(arr, shift, axis=d)
            if not grid.periodic[d]:
                index = [slice(None)] * grid.ndim
                index[d] = 0 if shift == 1 else -1
                rolled[tuple(index)] = False
            near |= rolled
    return np.flatnonzero(near.reshape(-1) & ~mask)


def propose_states(
    result: AnalysisResult,
    n: int,
    *,
    strategy: str = "roa",
    goal: int | None = None,
    sigma: np.ndarray | None = None,
    rng: np.random.Generator,
) -> np.ndarray:
    """New initial states for a refinement round (paper, Step 4).

    ``"roa"``: uniformly inside and on the boundary of RoA(goal) — the paper's choice;
    ``"sigma"``: in the undecided and boundary cells of largest σ; ``"uniform"``: all of X.
    Falls back to ``"uniform"`` when the chosen set is empty.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    grid = result.grid
    cells = np.arange(0)
    if strategy == "roa" and goal is not None:
        if goal in result.attractors:
            inside = result.labels == goal
        else:  # a Morse set holding the goal that is no attractor yet: split it
            inside = np.zeros(grid.n_cells, dtype=bool)
            inside[result.morse_set_cells(goal)] = True
        cells = np.r_[np.flatnonzero(inside), _boundary_cells(grid, inside)]
    elif strategy == "sigma" and sigma is not None:
        undecided = result.labels < 0
        decided = ~undecided
        cand = np.r_[np.flatnonzero(undecided), _boundary_cells(grid, decided)]
        cand = np.unique(cand)
        if cand.size:
            # NaN σ: cells pruned as reaching the sink before σ was computed; they go last.
            score = np.nan_to_num(np.max(sigma[cand] / grid.width, axis=1), nan=-np.inf)
            k = min(cand.size, max(n, cand.size // 10))
            cells = cand[np.argsort(score)[::-1][:k]]
    if cells.size == 0:
        return sample_states(grid, n, method="uniform", seed=rng)
    chosen = rng.choice(cells, size=n, replace=cells.size < n)
    lo, _ = grid.cell_box(chosen)
    return lo + rng.random((n, grid.ndim)) * grid.width


def gpmg(
    step: Callable[[np.ndarray], np.ndarray],
    grid: Grid,
    *,
    samples: int = 300,
    rounds: int = 0,
    per_round: int = 10,
    strategy: str = "roa",
    confidence: float = 0.95,
    goal_point=None,
    goal_halfwidth=None,
    budget: int | None = None,
    patience: int | None = None,
    true_fraction: np.ndarray | None = None,
    initial: str = "sobol",
    seed: int = 0,
    rule: str = "downset",
    escape: str = "conservative",
    fit_kwargs: dict | None = None,
    refit_every: int = 10,
    initial_pairs: Pairs | None = None,
    memory_limit: int | None = None,
    show_progress: bool = False,
    callback: Callable[[dict[str, Any]], None] | None = None,
) -> GPMGResult:
    """The GPMG method on a black-box closed-loop map.

    Parameters
    ----------
    step : callable
        Batched closed-loop time-τ map ``(N, M) -> (N, M)`` of the true system; queried
        only at sampled initial states. A ``propagations`` attribute, when present, counts
        the integrator steps it spends.
    grid : Grid
    samples : int, default 300
        Initial states (scrambled Sobol by default, ``initial="uniform"`` for i.i.d.).
    rounds, per_round : int
        Refinement rounds and new states per round (paper: 90 × 10 on Pendulum).
    strategy : {"roa", "sigma", "uniform"}
        Where refinement samples go (see :func:`propose_states`).
    confidence : float, default 0.95
        Pointwise confidence 1 − δ of the map.
    goal_point : array_like, shape (M,), optional
        A state in the attractor of interest (the goal).
    goal_halfwidth : array_like, shape (M,), optional
        Half-widths of the goal box: the goal attractor must lie in it (up to two cells,
        see :func:`goal_attractor`).
    budget : int, optional
        Stop before a round would exceed this many propagations.
    patience : int, optional
        Stop when the goal's RoA has not changed for this many rounds.
    true_fraction : ndarray, shape (n_cells,), optional
        Ground truth of the goal's RoA: adds ``roa_ratio``/``false_positive`` to the history.
    seed : int
    rule, escape : str
        Passed to :func:`rl_roa.analyze`.
    fit_kwargs : dict, optional
        Passed to :meth:`GPSurrogate.fit`.
    refit_every : int, default 10
        Hyperparameters are re-fitted (ML-II) every this many rounds; in between the GP is
        only conditioned on the new pairs (:meth:`GPSurrogate.condition`), which costs one
        Cholesky factor instead of an optimisation.
    initial_pairs : Pairs, optional
        Pairs already at hand (e.g. the callback's probes and recorded segments); the
        ``samples`` new initial states are added to them (``samples=0``: none).
    memory_limit : int, optional
        Passed to :func:`rl_roa.analyze`.
    callback : callable, optional
        Called with each round's history entry.
    """
    rng = np.random.default_rng(seed)
    fit_kwargs = {"seed": seed, **(fit_kwargs or {})}
    pairs = Pairs(np.empty((0, grid.ndim)), np.empty((0, grid.ndim)))
    if initial_pairs is not None:
        pairs = pairs + initial_pairs
    if samples > 0:
        start = sample_states(grid, samples, method=initial, seed=rng)
        pairs = pairs + rollout_pairs(step, start, grid)
    if pairs.n_pairs < grid.ndim + 1:
        raise ValueError(
            f"GPMG needs at least M + 1 = {grid.ndim + 1} pairs to fit the GP, got "
            f"{pairs.n_pairs} (samples={samples}"
            + ("" if initial_pairs is None else f", initial_pairs={initial_pairs.n_pairs}")
            + ")"
        )
    history: list[dict[str, Any]] = []
    previous = None
    unchanged = 0
    result = gp = gmap = goal = None
    for r in progress(range(rounds + 1), desc="GPMG rounds", disable=not show_progress):
        entry: dict[str, Any] = {"round": r}
        if r > 0:
            # Without a goal attractor yet, refine the Morse set that holds the goal point.
            target = goal
            if target is None and goal_point is not None:
                target = result.node_containing(goal_point)
            new_x = propose_states(
                result, per_round, strategy=strategy, goal=target, sigma=gmap.center_sigma, rng=rng
            )
            new = rollout_pairs(step, new_x, grid)
            if budget is not None and pairs.propagations + new.propagations > budget:
                break
            if new.n_pairs:
                entry["gp_rmse"] = float(gp.rmse(new.X, new.Y))
            pairs = pairs + new
        t = time.perf_counter()
        if gp is None or r % max(1, refit_every) == 0:
            gp = GPSurrogate.fit(pairs.X, pairs.Y, grid, **fit_kwargs)
        else:
            gp = gp.condition(pairs.X, pairs.Y)
        t_fit = time.perf_counter() - t
        gmap = GPMap(gp, confidence=confidence, escaped=pairs.escaped)
        result = analyze(
            gmap,
            grid,
            rule=rule,
            escape=escape,
            memory_limit=memory_limit,
            show_progress=show_progress,
        )
        result.seconds["fit"] = t_fit
        goal = goal_attractor(result, goal_point, goal_halfwidth)
        entry.update(
            pairs=int(pairs.n_pairs),
            propagations=int(pairs.propagations),
            coverage=0.0 if goal is None else result.coverage(goal),
            morse_nodes=result.n_morse,
            attractors=len(result.attractors),
            seconds=dict(result.seconds),
        )
        if true_fraction is not None and goal is not None:
            entry.update(result.compare(goal, true_fraction))
        history.append(entry)
        if callback is not None:
            callback(entry)
        mask = result.labels == goal if goal is not None else result.labels >= 0
        if previous is not None and np.array_equal(mask, previous):
            unchanged += 1
        else:
            unchanged = 0
        previous = mask
        if patience is not None and unchanged >= patience:
            break
    result.metadata.update(method="gpmg", confidence=confidence, gp=gp.info)
    return GPMGResult(result, gp, pairs, goal, history, gmap.center_sigma)
