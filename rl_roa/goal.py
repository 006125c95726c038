"""The goal attractor: which attractor of an analysis is the goal's, and why (or why none).

:func:`goal_attractor` decides, :func:`goal_reason` explains the decision in one sentence.
"""

from __future__ import annotations

import numpy as np

from rl_roa.result import AnalysisResult

__all__ = ["NEAR_GOAL", "goal_attractor", "goal_reason"]

#: How near (a share of X's extent, per dimension) an attractor must come to the goal box
#: to be the goal's when it does not hold the goal point (:func:`goal_attractor`).
NEAR_GOAL = 0.05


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
        result, goal_point, halfwidth, margin_cells=margin_cells, margin_fraction=margin_fraction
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
