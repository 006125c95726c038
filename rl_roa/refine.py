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
from rl_roa.data import Pairs, pairs_from_images, propagate, rollout_pairs, sample_states
from rl_roa.gp import GPSurrogate
from rl_roa.gp import fit as fit_gp
from rl_roa.grid import Grid
from rl_roa.maps import GPMap
from rl_roa.progress import progress
from rl_roa.settings import GPMGSettings

__all__ = [
    "STRATEGIES",
    "Counterexamples",
    "audit_certificate",
    "audit_region",
    "GPMGResult",
    "goal_attractor",
    "goal_reason",
    "gpmg",
    "no_audit_reason",
    "propose_states",
    "search_counterexamples",
    "strict_fallback",
    "check_region",
]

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
        All data gathered, with every propagation spent; the final test's segments (and a
        batch that crossed the budget) come after the last fit and are not in it.
    goal : int or None
        Morse node of the attractor of interest in ``analysis``.
    history : list of dict
        One entry per round: ``round``, ``pairs``, ``propagations``, ``coverage``,
        ``morse_nodes``, ``attractors``, ``gp_rmse`` (on the new round's pairs before they
        were added), seconds, and ``roa_ratio``/``false_positive`` when a truth was given.
    sigma : ndarray, shape (n_cells, M)
        GP σ at the cell centres of the final map.
    audit : Counterexamples or None
        The test of the final certificate on the true map (``gpmg(audit=...)``), None when
        the final map was never tested; ``audit.budget_cut`` when the budget stopped it
        early (its ``cut`` trajectories count as failed).
    """

    analysis: AnalysisResult
    surrogate: GPSurrogate
    pairs: Pairs
    goal: int | None
    history: list[dict[str, Any]] = field(default_factory=list)
    sigma: np.ndarray | None = None
    audit: Counterexamples | None = None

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

    Falls back to the attractor whose set comes nearest the goal (the goal box when
    ``halfwidth`` is given; within 5 % of X's extent per dimension; ties broken by the
    distance to ``goal_point``), and None when there is none: an attractor elsewhere whose
    *region* holds the goal is not the goal's (a hanging pendulum's basin may hold the
    upright state when the policy cannot balance).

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
    margins = (margin_cells, margin_fraction)
    node = result.node_containing(goal_point)
    if node is not None and node in result.attractors:
        return node if _goal_fits(result, node, goal_point, halfwidth, *margins) else None
    # Ties in the box: the nearer the centre.
    near = [
        a
        for a in result.attractors
        if _goal_gaps(result, a, goal_point, halfwidth)[0] < NEAR_GOAL
        and _goal_fits(result, a, goal_point, halfwidth, *margins)
    ]
    return min(near, key=lambda a: _goal_gaps(result, a, goal_point, halfwidth)) if near else None


#: How near (a share of X's extent, per dimension) an attractor must come to the goal box
#: to be the goal's when it does not hold the goal point (:func:`goal_attractor`).
NEAR_GOAL = 0.05


def _node_box(result: AnalysisResult, a: int) -> tuple[np.ndarray, np.ndarray]:
    d = result.morse_graph.nodes[a]
    return np.asarray(d["lower"]), np.asarray(d["upper"])


def _goal_gaps(result: AnalysisResult, a: int, goal_point, halfwidth) -> tuple[float, float]:
    """Gaps of attractor ``a``: to the goal box (its centre without ``halfwidth``), to the centre.

    Each is the largest share of X's extent over the dimensions.
    """
    grid = result.grid
    lo, hi = _node_box(result, a)
    gap = np.maximum(np.maximum(lo - goal_point, goal_point - hi), 0.0)
    per = grid.periodic
    if per.any():  # on a circle: 0 inside the arc [lo, hi], else the nearer end
        p = grid.period[per]
        arc = np.mod(goal_point[per] - lo[per], p) <= hi[per] - lo[per]
        ends = np.minimum(
            np.abs(grid.wrap_difference(lo - goal_point)[per]),
            np.abs(grid.wrap_difference(hi - goal_point)[per]),
        )
        gap[per] = np.where(arc, 0.0, ends)
    to_box = gap
    if halfwidth is not None:  # to the box, not its centre (a goal x >= 0.45, any v)
        to_box = np.maximum(gap - np.asarray(halfwidth, dtype=float), 0.0)
    return float(np.max(to_box / grid.period)), float(np.max(gap / grid.period))


def _goal_reach(result: AnalysisResult, halfwidth, margin_cells: float, margin_fraction: float):
    """Half-widths of the goal neighbourhood: the goal box grown by the margins."""
    grid = result.grid
    slack = np.maximum(margin_cells * grid.width, margin_fraction * grid.period)
    return np.asarray(halfwidth, dtype=float) + slack


def _goal_fits(
    result: AnalysisResult, a: int, goal_point, halfwidth, margin_cells, margin_fraction
) -> bool:
    """Inside the goal box grown by the margins (always, without ``halfwidth``)."""
    if halfwidth is None:
        return True
    reach = _goal_reach(result, halfwidth, margin_cells, margin_fraction)
    lo, hi = _node_box(result, a)
    lo_d = result.grid.wrap_difference(lo - goal_point)
    extent = hi - lo
    return bool(np.all((lo_d >= -reach - 1e-12) & (lo_d + extent <= reach + 1e-12)))


def goal_reason(
    result: AnalysisResult,
    goal_point,
    halfwidth=None,
    *,
    margin_cells: float = 2.0,
    margin_fraction: float = 0.15,
    names=None,
) -> str:
    """Why :func:`goal_attractor` picks the attractor it picks, or none, in one sentence.

    Same arguments as :func:`goal_attractor` (whose decision this explains, not changes),
    plus ``names`` for the state dimensions. When no attractor is the goal's — the certified
    coverage is then 0 — the sentence says which rule rejected the candidates, with numbers:
    no attractor at all, the nearest attractor too far from the goal box, or one holding
    or touching the goal but reaching beyond its neighbourhood (too large).

    Examples
    --------
    >>> import numpy as np
    >>> from rl_roa import Grid, analyze
    >>> res = analyze(lambda x: 0.1 * x, Grid([-1, -1], [1, 1], (8, 8)))
    >>> goal_reason(res, [0.0, 0.0]).split(" ", 2)[2]
    'holds the goal point; its RoA covers 100.0% of X'
    """
    margins = (margin_cells, margin_fraction)
    if goal_point is None:
        return "no goal given"
    if not result.attractors:
        return (
            "no Morse sets (everything escapes or is undecided)"
            if result.n_morse == 0
            else f"no attractor: none of the {result.n_morse} Morse sets is attracting"
        )
    goal_point = np.asarray(goal_point, dtype=float)
    node = goal_attractor(
        result,
        goal_point,
        halfwidth,
        **dict(zip(("margin_cells", "margin_fraction"), margins, strict=True)),
    )
    holder = result.node_containing(goal_point)
    if node is not None:
        how = "holds the goal point" if node == holder else "lies next to the goal"
        return f"attractor {node} {how}; its RoA covers {result.coverage(node):.1%} of X"
    box = "goal box" if halfwidth is not None else "goal"
    candidates = [holder] if holder in result.attractors else []
    if not candidates:
        candidates = [
            a
            for a in result.attractors
            if _goal_gaps(result, a, goal_point, halfwidth)[0] < NEAR_GOAL
        ]
    if candidates:  # near enough, but reaching beyond the goal's neighbourhood
        a = min(candidates, key=lambda a: _goal_gaps(result, a, goal_point, halfwidth))
        where = "holds the goal point" if a == holder else f"touches the {box}"
        return f"attractor {a} {where} but is too large: " + _overshoot(
            result, a, goal_point, halfwidth, margins, names
        )
    gaps = {a: _goal_gaps(result, a, goal_point, halfwidth) for a in result.attractors}
    a = min(gaps, key=gaps.get)
    inside = "" if holder is None else f"; the goal lies in Morse set {holder}, not attracting"
    return (
        f"no attractor near the {box}: the nearest, attractor {a}, lies {gaps[a][0]:.1%} of "
        f"X's extent from it (at most {NEAR_GOAL:.0%} accepted){inside}"
    )


def _overshoot(result: AnalysisResult, a: int, goal_point, halfwidth, margins, names) -> str:
    """Where attractor ``a``'s box leaves the goal neighbourhood, in state units."""
    grid = result.grid
    share = result.morse_graph.nodes[a]["size"] / grid.n_cells
    reach = _goal_reach(result, halfwidth, *margins)
    lo, hi = _node_box(result, a)
    lo_d = grid.wrap_difference(lo - goal_point)
    beyond = np.maximum(-reach - lo_d, lo_d + (hi - lo) - reach)
    d = int(np.argmax(beyond))
    name = (names or [f"x{i}" for i in range(grid.ndim)])[d]
    g, w = goal_point[d], reach[d]
    return (
        f"{share:.1%} of X, {name} in [{lo[d]:.4g}, {hi[d]:.4g}] against the goal "
        f"neighbourhood [{g - w:.4g}, {g + w:.4g}] (goal box grown by "
        f"max({margins[0]:g} cells, {margins[1]:.0%} of X))"
    )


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


@dataclass
class Counterexamples:
    """Outcome of :func:`search_counterexamples` on one certificate.

    Attributes
    ----------
    pairs : Pairs
        Every τ-segment of the simulated trajectories (the data they add to the GP).
    checked : int
        Trajectories started in the certified RoA.
    failed : int
        Those that did not reach the attractor's Morse set (or left X) within the horizon.
    starts : ndarray, shape (failed, M)
        Initial states of the failed trajectories.
    budget_cut : bool
        The propagation budget stopped the test early: fewer draws started than asked, or
        trajectories were cut short.
    cut : int
        Trajectories cut short by the budget, counted in ``failed`` (not shown to reach).
    """

    pairs: Pairs
    checked: int
    failed: int
    starts: np.ndarray
    budget_cut: bool = False
    cut: int = 0

    def summary(self, confidence: float = 0.95) -> dict[str, Any]:
        """``audit_checked``, ``counterexamples`` and ``precision_bound``, for reports."""
        return {
            "audit_checked": self.checked,
            "counterexamples": self.failed,
            "audit_cut": self.cut,
            "audit_budget_cut": self.budget_cut,
            "precision_bound": self.precision_bound(confidence),
        }

    def precision_bound(self, confidence: float = 0.95) -> float:
        """One-sided Clopper–Pearson lower bound on the share of the RoA that really reaches.

        With ``checked`` uniform draws from the certified region and ``failed`` failures,
        the true share is at least this with probability ``confidence`` (0 with no checks).
        """
        from scipy.stats import beta

        n, f = self.checked, self.failed
        if n == 0 or f == n:
            return 0.0
        return float(beta.ppf(1.0 - confidence, n - f, f + 1))


def search_counterexamples(
    step: Callable[[np.ndarray], np.ndarray],
    result: AnalysisResult,
    goal: int,
    n: int,
    *,
    horizon: int = 20,
    hold: int = 1,
    rng: np.random.Generator,
    max_propagations: int | None = None,
    step_cost: int = 1,
) -> Counterexamples:
    """Test the certificate of ``goal`` on the true map, and keep what the test shows.

    The certificate claims that every state of RoA(goal) enters the goal's Morse set and
    stays there. ``n`` states drawn uniformly from RoA(goal) are iterated through ``step``
    (the true time-τ map) until they have been in the Morse set for ``hold`` consecutive
    τ-steps (passed), leave X (whatever the analysis's ``escape`` rule: the certificate
    claims the Morse set is reached), come to rest outside the Morse set, or run ``horizon``
    τ-steps (failed).

    Why it matters: a confidence box that misses the true image near a stable equilibrium
    of the true system can erase that attractor from the Morse graph and hand its whole
    basin to the goal (Pendulum-LQR, seed 1: a third of X). A true trajectory from that
    basin runs into the missed equilibrium and keeps sampling exactly there, so its
    segments are the data that repair the map; trajectories that pass cost ``hold`` + the
    time to reach.

    With ``max_propagations`` the test spends at most that, counting ``step_cost``
    propagations per state and τ-step (a bound on the true cost, e.g. the map's
    ``steps_per_call``): only as many of the ``n`` draws start as the first step can pay for
    (the others are not checked; a prefix of i.i.d. draws is still i.i.d.), and at each
    later step the running trajectories the budget cannot pay for stop and count as failed
    (``cut``) — not shown to reach, so the precision bound stays conservative.
    """
    grid = result.grid
    target = np.zeros(grid.n_cells, dtype=bool)
    target[result.morse_set_cells(goal)] = True
    return check_region(
        step,
        grid,
        result.labels == goal,
        target,
        n,
        horizon=horizon,
        hold=hold,
        rng=rng,
        max_propagations=max_propagations,
        step_cost=step_cost,
    )


def check_region(
    step: Callable[[np.ndarray], np.ndarray],
    grid: Grid,
    certified: np.ndarray,
    target: np.ndarray,
    n: int,
    *,
    horizon: int = 20,
    hold: int = 1,
    rng: np.random.Generator,
    max_propagations: int | None = None,
    step_cost: int = 1,
) -> Counterexamples:
    """:func:`search_counterexamples` of any certified region: masks of cells, shape (n_cells,).

    ``n`` states drawn uniformly from the ``certified`` cells must enter the ``target``
    cells and stay ``hold`` τ-steps within ``horizon`` τ-steps (e.g. a Lyapunov baseline's
    sublevel set and the goal box's cells).
    """
    if int(step_cost) != step_cost or step_cost < 1:
        raise ValueError(f"step_cost must be an integer >= 1, got {step_cost!r}")
    target = np.asarray(target, dtype=bool)
    certified = np.flatnonzero(np.asarray(certified, dtype=bool))
    empty = Pairs(np.empty((0, grid.ndim)), np.empty((0, grid.ndim)))
    if n <= 0 or certified.size == 0:
        return Counterexamples(empty, 0, 0, np.empty((0, grid.ndim)))
    cells = rng.choice(certified, size=n)  # i.i.d. draws, as the bound assumes
    lo, _ = grid.cell_box(cells)
    starts = lo + rng.random((n, grid.ndim)) * grid.width
    step_cost = int(step_cost)
    limited = max_propagations is not None
    started_all = True
    if limited:
        affordable = max(0, int(max_propagations)) // step_cost
        started_all = affordable >= n
        n = min(n, affordable)
        starts = starts[:n]
        if n == 0:
            return Counterexamples(empty, 0, 0, np.empty((0, grid.ndim)), budget_cut=True)
    x = starts.copy()
    alive = np.arange(n)  # trajectories still running
    streak = np.zeros(n, dtype=np.int64)
    failed = np.zeros(n, dtype=bool)
    n_cut = 0
    pairs = empty
    for _ in range(horizon):
        if limited:  # run on the ones the budget pays for; the rest stop, failed
            room = max(0, (int(max_propagations) - pairs.propagations) // step_cost)
            if room < alive.size:
                failed[alive[room:]] = True
                n_cut += alive.size - room
                alive = alive[:room]
        if alive.size == 0:
            break
        y, cost = propagate(step, x[alive])
        pairs = pairs + pairs_from_images(x[alive], y, grid, cost)
        cell = grid.point_to_cell(np.where(np.isfinite(y), y, np.inf))
        lost = cell < 0  # blew up or left X: the certificate promised otherwise
        failed[alive[lost]] = True
        alive, y, cell = alive[~lost], y[~lost], cell[~lost]
        # At rest outside the Morse set: an equilibrium the certificate missed. Confirmed,
        # and further segments there add nothing. (Slow but moving trajectories run on.)
        moved = np.abs(grid.wrap_difference(y - x[alive])) / grid.width
        stalled = np.all(moved < 1e-3, axis=1) & ~target[cell]
        x[alive] = grid.wrap(y)
        streak[alive] = np.where(target[cell], streak[alive] + 1, 0)
        failed[alive[stalled]] = True
        alive = alive[(streak[alive] < hold) & ~stalled]
    failed[alive] = True
    return Counterexamples(
        pairs,
        n,
        int(failed.sum()),
        starts[failed],
        budget_cut=not started_all or n_cut > 0,
        cut=n_cut,
    )


def strict_fallback(
    step: Callable[[np.ndarray], np.ndarray],
    result: AnalysisResult,
    goal: int,
    tested: Counterexamples,
    n: int,
    *,
    horizon: int = 20,
    confidence: float = 0.95,
    rng: np.random.Generator,
    max_propagations: int | None = None,
    step_cost: int = 1,
) -> tuple[AnalysisResult, Counterexamples, Pairs]:
    """After a failed test of a ``downset`` certificate, test its ``strict`` reading.

    A failure that no data repairs: a recurrent set of positive volume that the outer
    approximation shows as non-attracting (an undamped pendulum's oscillations) is passed
    through by the ``downset`` rule (DESIGN §1.6 assumes such sets have measure zero). The
    strict rule excludes every cell that can reach it. Returns the labelling with the
    higher precision bound (the strict one marked ``metadata["rule_fallback"]``), its test,
    and the pairs the second test ran. ``max_propagations`` and ``step_cost`` limit the
    second test as in :func:`search_counterexamples`; when it cannot start at all, the
    ``downset`` labelling and its test are returned.
    """
    strict = result.relabel("strict")
    second = search_counterexamples(
        step,
        strict,
        goal,
        n,
        horizon=horizon,
        rng=rng,
        max_propagations=max_propagations,
        step_cost=step_cost,
    )
    if second.checked == 0:  # no budget left for the second test
        return result, tested, second.pairs
    if second.precision_bound(confidence) > tested.precision_bound(confidence):
        strict.metadata["rule_fallback"] = "strict"
        return strict, second, second.pairs
    return result, tested, second.pairs


def gpmg(
    step: Callable[[np.ndarray], np.ndarray],
    grid: Grid,
    *,
    settings: GPMGSettings | None = None,
    samples: int | None = None,
    rounds: int | None = None,
    per_round: int | None = None,
    strategy: str | None = None,
    confidence: float | None = None,
    calibrate: bool | None = None,
    goal_point=None,
    goal_halfwidth=None,
    budget: int | None = None,
    patience: int | None = None,
    true_fraction: np.ndarray | None = None,
    initial: str = "sobol",
    seed: int = 0,
    rule: str | None = None,
    escape: str | None = None,
    fit_kwargs: dict | None = None,
    refit_every: int | None = None,
    checks: int | None = None,
    audit: int | None = None,
    audit_rounds: int | None = None,
    check_horizon: int | None = None,
    initial_pairs: Pairs | None = None,
    memory_limit: int | None = None,
    show_progress: bool = False,
    callback: Callable[[dict[str, Any]], None] | None = None,
    escape_rule: str = "cell",
) -> GPMGResult:
    """The GPMG method on a black-box closed-loop map.

    Parameters
    ----------
    step : callable
        Batched closed-loop time-τ map ``(N, M) -> (N, M)`` of the true system; queried
        only at sampled initial states. A ``propagations`` attribute, when present, counts
        the integrator steps it spends.
    grid : Grid
    settings : GPMGSettings, optional
        Where every keyword below left at None takes its value (e.g.
        :func:`rl_roa.settings.recommended_settings` of the system); default
        ``GPMGSettings()``, whose values the defaults below state. A keyword given here
        overrides it (``budget=None`` cannot lift a budget of ``settings``: pass
        ``settings.replace(budget=None)``). ``targets``, the grid, τ and ``follow_outside``
        are the caller's to apply (they shape ``step``, ``grid`` and ``fit_kwargs``).
    samples : int, default 300
        Initial states (scrambled Sobol by default, ``initial="uniform"`` for i.i.d.).
    rounds, per_round : int
        Refinement rounds and new states per round (paper: 90 × 10 on Pendulum).
    strategy : {"roa", "sigma", "uniform"}
        Where refinement samples go (see :func:`propose_states`).
    confidence : float, default 0.95
        Pointwise confidence 1 − δ of the map.
    calibrate : bool, default True
        Widen σ by the GP's leave-one-out errors (:class:`rl_roa.GPMap`).
    goal_point : array_like, shape (M,), optional
        A state in the attractor of interest (the goal).
    goal_halfwidth : array_like, shape (M,), optional
        Half-widths of the goal box: the goal attractor must lie in it (up to two cells,
        see :func:`goal_attractor`).
    budget : int, optional
        A cap on the propagations spent: the initial states and each round's new states are
        trimmed to what is left, and the checks and the audit get only the rest (see
        ``max_propagations`` of :func:`search_counterexamples`). GPMG stops when a round
        cannot add a state, or when an audit was cut short by the budget (its cut
        trajectories count as failed). The cap is hard when ``step`` has
        ``steps_per_call`` (a bound on a state's cost, as :class:`ClosedLoopMap` has);
        otherwise a state's cost is estimated by the largest mean cost of a batch of
        rollouts so far, and a round may spend more than estimated.
    patience : int, optional
        Stop when the goal's RoA has not changed for this many rounds.
    true_fraction : ndarray, shape (n_cells,), optional
        Ground truth of the goal's RoA: adds ``roa_ratio``/``false_positive`` to the history.
    seed : int
    rule, escape : str
        Passed to :func:`rl_roa.analyze`.
    fit_kwargs : dict, optional
        Passed to :func:`rl_roa.gp.fit`.
    refit_every : int, default 10
        Hyperparameters are re-fitted (ML-II) every this many rounds; in between the GP is
        only conditioned on the new pairs (:meth:`GPSurrogate.condition`), which costs one
        Cholesky factor instead of an optimisation.
    checks : int, default 0
        Trajectories per refinement round that test the current certificate on the true
        map (:func:`search_counterexamples`); every segment they run joins the data.
    audit : int, default 0
        After the rounds, test the final certificate with this many trajectories; while
        some fail (at most ``audit_rounds`` times, within ``budget``) their segments join
        the data, the map is recomputed and tested again. The last test is
        ``GPMGResult.audit``: with zero failures, a statement on the certified region
        itself (:meth:`Counterexamples.precision_bound`) that the pointwise confidence of
        the map does not give.
    audit_rounds : int, default 5
        Re-analyses the audit may trigger; the map after the last one is tested once more.
        If that test still fails under ``rule="downset"``, the ``strict`` labelling of the
        same Morse graph is tested too and kept when its precision bound is higher
        (``result.metadata["rule_fallback"]``).
    check_horizon : int, default 20
        τ-steps a test trajectory may take to reach the goal's Morse set.
    initial_pairs : Pairs, optional
        Pairs already at hand (e.g. the callback's probes and recorded segments); the
        ``samples`` new initial states are added to them (``samples=0``: none).
    memory_limit : int, optional
        Passed to :func:`rl_roa.analyze`.
    callback : callable, optional
        Called with each round's history entry.
    escape_rule : {"cell", "nearest"}, default "cell"
        Where the sampled states whose images left X send the map to the sink (see
        :class:`rl_roa.GPMap`): their cells, or every cell nearer to one of them than to a
        kept sample (systems that terminate).
    """
    given = {
        "samples": samples,
        "rounds": rounds,
        "per_round": per_round,
        "strategy": strategy,
        "confidence": confidence,
        "calibrate": calibrate,
        "budget": budget,
        "rule": rule,
        "escape": escape,
        "refit_every": refit_every,
        "checks": checks,
        "audit": audit,
        "audit_rounds": audit_rounds,
        "check_horizon": check_horizon,
    }
    s = (GPMGSettings() if settings is None else settings).replace(
        **{k: v for k, v in given.items() if v is not None}
    )
    samples, rounds, per_round, strategy = s.samples, s.rounds, s.per_round, s.strategy
    confidence, calibrate, budget = s.confidence, s.calibrate, s.budget
    rule, escape, refit_every = s.rule, s.escape, s.refit_every
    checks, audit, audit_rounds, check_horizon = s.checks, s.audit, s.audit_rounds, s.check_horizon
    rng = np.random.default_rng(seed)
    fit_kwargs = {"seed": seed, **(fit_kwargs or {})}
    pairs = Pairs(np.empty((0, grid.ndim)), np.empty((0, grid.ndim)))
    if initial_pairs is not None:
        pairs = pairs + initial_pairs
    known_cost = getattr(step, "steps_per_call", None)
    asked = samples
    if budget is not None and known_cost:
        samples = min(samples, max(0, budget - pairs.propagations) // int(known_cost))
    cost = max(1, int(known_cost or 1))  # propagations per state and τ-step

    def observed(batch: Pairs, n_states: int) -> int:
        # Without steps_per_call: the largest mean cost per state of a batch so far.
        if known_cost or n_states == 0:
            return cost
        return max(cost, -(-batch.propagations // n_states))

    if samples > 0:
        start = sample_states(grid, samples, method=initial, seed=rng)
        fresh = rollout_pairs(step, start, grid)
        pairs = pairs + fresh
        cost = observed(fresh, samples)
    if pairs.n_pairs < grid.ndim + 1:
        raise ValueError(
            f"GPMG needs at least M + 1 = {grid.ndim + 1} pairs to fit the GP, got "
            f"{pairs.n_pairs} (samples={asked}"
            + ("" if samples == asked else f", {samples} within budget={budget}")
            + ("" if initial_pairs is None else f", initial_pairs={initial_pairs.n_pairs}")
            + ")"
        )
    history: list[dict[str, Any]] = []
    previous = None
    unchanged = 0
    result = gp = gmap = goal = tested = None
    audit_round = 0
    over_budget = False
    r = 0
    bar = progress(
        None, total=rounds + 1, desc="GPMG rounds", disable=not show_progress, unit="round"
    )
    while True:
        entry: dict[str, Any] = {"round": r}
        if r > 0:
            new = Pairs(np.empty((0, grid.ndim)), np.empty((0, grid.ndim)))
            if r <= rounds:
                # Without a goal attractor yet, refine the Morse set that holds the goal.
                target = goal
                if target is None and goal_point is not None:
                    target = result.node_containing(goal_point)
                n_new = per_round
                if budget is not None:
                    n_new = min(per_round, max(0, budget - pairs.propagations) // cost)
                    if n_new == 0:
                        over_budget = True
                        break
                new_x = propose_states(
                    result,
                    n_new,
                    strategy=strategy,
                    goal=target,
                    sigma=gmap.center_sigma,
                    rng=rng,
                )
                new = rollout_pairs(step, new_x, grid)
                cost = observed(new, len(new_x))
            n_checks = checks if r <= rounds else audit
            if n_checks and goal is not None:
                left = None
                if budget is not None:
                    left = budget - pairs.propagations - new.propagations
                tested = search_counterexamples(
                    step,
                    result,
                    goal,
                    n_checks,
                    horizon=check_horizon,
                    rng=rng,
                    max_propagations=left,
                    step_cost=cost,
                )
                # Logged on the entry of the map tested (after its callback was called).
                history[-1].update(checked=tested.checked, counterexamples=tested.failed)
                new = new + tested.pairs
                if r <= rounds:
                    tested = None  # a round's checks are no audit of the final map
                elif tested.budget_cut:
                    pairs = pairs + new  # the audit the budget allowed is the last word
                    over_budget = True
                    tested = tested if tested.checked else None
                    break
                elif tested.failed == 0 or audit_round > audit_rounds:
                    pairs = pairs + new  # spent and kept, but not in the final fit
                    break  # the final certificate passed its audit, or no re-analysis left
            if budget is not None and pairs.propagations + new.propagations > budget:
                pairs = pairs + new  # spent and kept, but not in the final fit
                over_budget = True
                break
            if new.n_pairs:
                entry["gp_rmse"] = float(gp.rmse(new.X, new.Y))
            pairs = pairs + new
            tested = None  # the map changes: the last test no longer describes it
        t = time.perf_counter()
        if gp is None or r % max(1, refit_every) == 0:
            gp = fit_gp(pairs.X, pairs.Y, grid, **fit_kwargs)
        else:
            gp = gp.condition(pairs.X, pairs.Y)
        t_fit = time.perf_counter() - t
        gmap = GPMap(
            gp,
            confidence=confidence,
            calibrate=calibrate,
            escaped=pairs.escaped,
            kept=pairs.X,
            escape_rule=escape_rule,
        )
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
        if r > rounds:
            entry["audit"] = True
        if true_fraction is not None and goal is not None:
            entry.update(result.compare(goal, true_fraction))
        history.append(entry)
        if callback is not None:
            callback(entry)
        bar.update(1)
        mask = result.labels == goal if goal is not None else result.labels >= 0
        if previous is not None and np.array_equal(mask, previous):
            unchanged += 1
        else:
            unchanged = 0
        previous = mask
        stop = patience is not None and unchanged >= patience
        if (r >= rounds or stop) and (audit <= 0 or goal is None):
            break
        if r >= rounds or stop:
            audit_round += 1
            r = max(r, rounds)
        r += 1
    bar.close()
    fallback = tested is not None and tested.failed and not over_budget
    if fallback and rule == "downset" and goal is not None:
        downset_failed = tested.failed
        held = result.recurrent_share(goal)
        result, tested, spent = strict_fallback(
            step,
            result,
            goal,
            tested,
            audit,
            horizon=check_horizon,
            confidence=confidence,
            rng=rng,
            max_propagations=None if budget is None else budget - pairs.propagations,
            step_cost=cost,
        )
        pairs = pairs + spent
        if result.rule == "strict":
            history[-1].update(
                rule_fallback="strict",
                coverage=result.coverage(goal),
                downset_counterexamples=downset_failed,
                recurrent_in_roa_downset=held,
                checked=tested.checked,
                counterexamples=tested.failed,
            )
            if true_fraction is not None:
                history[-1].update(result.compare(goal, true_fraction))
    result.metadata.update(method="gpmg", confidence=confidence, gp=gp.info)
    if tested is not None:
        result.metadata["audit"] = {
            "checked": tested.checked,
            "failed": tested.failed,
            "cut": tested.cut,
            "budget_cut": tested.budget_cut,
            "precision_bound": tested.precision_bound(confidence),
        }
    return GPMGResult(result, gp, pairs, goal, history, gmap.center_sigma, tested)


def no_audit_reason(settings: GPMGSettings, goal: int | None) -> dict[str, str]:
    """``{"audit_skipped": why}`` for a certificate reported without an audit."""
    if settings.audit <= 0:
        return {"audit_skipped": "--audit 0"}
    if goal is None:
        return {"audit_skipped": "no goal attractor: nothing is certified"}
    return {"audit_skipped": "the propagation budget left nothing for it"}


def audit_certificate(
    step: Callable[[np.ndarray], np.ndarray],
    result: AnalysisResult,
    goal: int | None,
    settings: GPMGSettings,
    *,
    seed: int = 0,
) -> tuple[AnalysisResult, dict[str, Any]]:
    """Test RoA(goal) of a finished analysis (TopMG, the model source) on the true map ``step``.

    ``settings.audit`` trajectories from the certified region (:func:`search_counterexamples`,
    ``settings.check_horizon``); a failed ``downset`` certificate falls back to its
    ``strict`` reading when that tests better (:func:`strict_fallback`). GPMG audits inside
    :func:`gpmg`, where counterexamples become data.

    Returns
    -------
    result : AnalysisResult
        ``result``, or its strict relabelling after the fallback.
    summary : dict
        :meth:`Counterexamples.summary`, ``audit_propagations`` (spent by the tests, counted
        by ``step.propagations``) and, after a fallback, ``rule_fallback`` and
        ``recurrent_in_roa_downset``; or :func:`no_audit_reason`.
    """
    if settings.audit <= 0 or goal is None:
        return result, no_audit_reason(settings, goal)
    extra: dict[str, Any] = {}
    rng = np.random.default_rng(seed)
    before = getattr(step, "propagations", 0)
    found = search_counterexamples(
        step, result, goal, settings.audit, horizon=settings.check_horizon, rng=rng
    )
    if found.failed and settings.rule == "downset":
        held = result.recurrent_share(goal)
        result, found, _ = strict_fallback(
            step,
            result,
            goal,
            found,
            settings.audit,
            horizon=settings.check_horizon,
            confidence=settings.confidence,
            rng=rng,
        )
        if result.rule == "strict":
            # What the down-set RoA held, and why the audit failed it.
            extra.update(rule_fallback="strict", recurrent_in_roa_downset=held)
    extra.update(found.summary(settings.confidence))
    extra["audit_propagations"] = int(getattr(step, "propagations", 0) - before)
    return result, extra


def audit_region(
    step: Callable[[np.ndarray], np.ndarray],
    grid: Grid,
    certified: np.ndarray,
    goal_center,
    goal_halfwidth,
    settings: GPMGSettings,
    *,
    seed: int = 0,
) -> dict[str, Any]:
    """Test a certified region that is no Morse-graph RoA (a Lyapunov sublevel set).

    ``settings.audit`` states drawn from the ``certified`` cells (mask, shape (n_cells,))
    must reach the cells meeting the goal box within ``settings.check_horizon`` τ-steps of
    ``step`` (:func:`check_region`). Returns the summary entries as
    :func:`audit_certificate` does.
    """
    certified = np.asarray(certified, dtype=bool)
    if settings.audit <= 0:
        return {"audit_skipped": "--audit 0"}
    if not certified.any():
        return {"audit_skipped": "the estimate certifies no cell"}
    gap = np.abs(grid.wrap_difference(grid.cell_centers() - np.asarray(goal_center, float)))
    target = np.all(gap <= np.asarray(goal_halfwidth, float) + grid.width / 2, axis=1)
    before = getattr(step, "propagations", 0)
    found = check_region(
        step,
        grid,
        certified,
        target,
        settings.audit,
        horizon=settings.check_horizon,
        rng=np.random.default_rng(seed),
    )
    summary = found.summary(settings.confidence)
    summary["audit_propagations"] = int(getattr(step, "propagations", 0) - before)
    return summary
