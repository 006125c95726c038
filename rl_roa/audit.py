"""Audits: a finished certificate tested on the true map, for the report.

A failed ``downset`` certificate is also read under the ``strict`` rule
(:func:`strict_fallback`); :func:`audit_certificate` tests a Morse-graph RoA,
:func:`audit_region` any other certified region, and :func:`no_audit_reason` says why a
certificate went untested. GPMG audits inside its loop, where counterexamples become data.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rl_roa.counterexamples import Counterexamples, check_region, search_counterexamples
from rl_roa.data import Pairs
from rl_roa.grid import Grid
from rl_roa.result import AnalysisResult
from rl_roa.settings import GPMGSettings

__all__ = ["audit_certificate", "audit_region", "no_audit_reason", "strict_fallback"]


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
