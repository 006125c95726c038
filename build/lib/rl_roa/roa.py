"""Regions of attraction of the attractors of a Morse decomposition, and their metrics.

Labelling (DESIGN §1.6), per attractor A:

- ``rule="downset"`` (default): a cell is in RoA(A) iff it cannot reach the sink and every
  Morse set it reaches lies in A's *exclusive down-set*: A and the Morse sets whose only
  reachable attractor is A and which cannot reach the sink.
- ``rule="strict"``: the Morse sets the cell reaches are exactly {A}.

Cells in no region are *undecided* (label −1). With ``escape="ignore"`` reaching the sink
does not disqualify a cell (the authors' looser labelling).
"""

from __future__ import annotations

import numpy as np

from rl_roa.morse import MorseDecomposition

__all__ = ["roa_labels", "roa_ratio", "false_positive", "RULES"]

RULES = ("downset", "strict")


def _subset(rows: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Rows of a bitset array that are subsets of ``mask``."""
    return np.all((rows & ~mask) == 0, axis=1)


def roa_labels(
    decomposition: MorseDecomposition, *, rule: str = "downset", escape: str = "conservative"
) -> np.ndarray:
    """Label every cell with the Morse node of the attractor whose RoA holds it, else −1.

    Parameters
    ----------
    decomposition : MorseDecomposition
    rule : {"downset", "strict"}
    escape : {"conservative", "ignore"}
        Whether reaching the sink excludes a cell from every RoA.

    Returns
    -------
    labels : ndarray of int64, shape (n_cells,)
        Per grid cell (of a pruned decomposition too: the cells left out get −1).
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    if escape not in ("conservative", "ignore"):
        raise ValueError(f"escape must be 'conservative' or 'ignore', got {escape!r}")
    mg = decomposition.graph
    g = decomposition.n_morse
    reach = decomposition.reach  # per component
    sink_mask = decomposition.node_mask([g])
    morse_mask = decomposition.node_mask(range(g))
    attractors = [n for n, a in mg.nodes(data="attractor") if a]
    attractor_mask = decomposition.node_mask(attractors)
    sets = reach & morse_mask
    comp_ok = np.any(sets != 0, axis=1)
    if escape == "conservative":
        comp_ok &= ~np.any(reach & sink_mask, axis=1)
    comp_label = np.full(reach.shape[0], -1, dtype=np.int64)
    for a in attractors:
        own = decomposition.node_mask([a])
        if rule == "strict":
            members = own
        else:
            members = own.copy()
            for s in range(g):
                row = reach[decomposition.morse_components[s]]
                only_a = np.array_equal(row & attractor_mask, own)
                clean = escape == "ignore" or not np.any(row & sink_mask)
                if only_a and clean:
                    members |= decomposition.node_mask([s])
        comp_label[comp_ok & _subset(sets, members)] = a
    labels = comp_label[decomposition.component]
    if decomposition.cell_ids is None:
        return labels
    # A pruned graph: every cell left out reaches the sink.
    full = np.full(decomposition.n_cells, -1, dtype=np.int64)
    full[decomposition.cell_ids] = labels
    return full


def _check_pair(estimated: np.ndarray, true_fraction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est = np.asarray(estimated, dtype=bool).reshape(-1)
    frac = np.asarray(true_fraction, dtype=np.float64).reshape(-1)
    if est.shape != frac.shape:
        raise ValueError(f"estimated {est.shape} and true_fraction {frac.shape} differ in size")
    if np.any(~np.isfinite(frac)) or np.any((frac < 0) | (frac > 1)):
        raise ValueError("true_fraction must hold shares in [0, 1]")
    return est, frac


def roa_ratio(estimated: np.ndarray, true_fraction: np.ndarray) -> float:
    """vol(estimated RoA ∩ true RoA) / vol(true RoA) (paper, Table II).

    Parameters
    ----------
    estimated : ndarray of bool, shape (n_cells,)
        Cells of the estimated RoA.
    true_fraction : ndarray of float, shape (n_cells,)
        Share of each cell in the true RoA (from sub-cell samples of the simulated truth).
    """
    est, frac = _check_pair(estimated, true_fraction)
    total = frac.sum()
    return float(frac[est].sum() / total) if total > 0 else float("nan")


def false_positive(estimated: np.ndarray, true_fraction: np.ndarray) -> float:
    """vol(estimated RoA minus true RoA) / vol(X)."""
    est, frac = _check_pair(estimated, true_fraction)
    return float((1.0 - frac[est]).sum() / len(frac))
