"""``analyze``: from a closed-loop map and a grid to the Morse graph and regions of attraction."""

from __future__ import annotations

import copy
import json
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import networkx as nx
import numpy as np

from rl_roa.grid import Grid
from rl_roa.maps import BoxImages, BoxMap, GPMap, TrueMap
from rl_roa.morse import (
    ESCAPE_RULES,
    MAX_IMAGE_CELLS,
    CellGraph,
    MorseDecomposition,
    cell_graph,
    morse_decomposition,
    prune_sink,
    pruned_cell_graph,
)
from rl_roa.roa import RULES, false_positive, roa_labels, roa_ratio

__all__ = ["analyze", "AnalysisResult", "ShortTauWarning"]

#: Median centre displacement (in cells) below which :func:`analyze` warns.
MIN_DISPLACEMENT_CELLS = 2.0

#: ``prune=None`` prunes sink-reaching cells (``escape="conservative"``) above this many
#: cells, where a full cell graph (thousands of edges a cell in 4-D) no longer fits.
PRUNE_AUTO_CELLS = 2**18


class ShortTauWarning(UserWarning):
    """The time-τ map moves most cells by less than ~2 cells: spurious Morse sets likely."""


@dataclass
class AnalysisResult:
    """Morse graph and regions of attraction of one map on one grid.

    Attributes
    ----------
    grid : Grid
    morse_graph : networkx.DiGraph
        Nodes are Morse sets (ids 0..G-1, topologically ordered) with attributes ``cells``,
        ``size``, ``attractor``, ``reaches_sink``, ``lower``, ``upper``.
    labels : ndarray of int64, shape (n_cells,)
        Morse node of the attractor whose RoA holds each cell; −1 undecided.
    rule, escape : str
        The labelling options used.
    seconds : dict
        Wall time per stage.
    evaluations : int
        Points at which the map's function was evaluated.
    n_edges : int
        Edges of the cell graph.
    """

    grid: Grid
    morse_graph: nx.DiGraph
    labels: np.ndarray
    rule: str
    escape: str
    seconds: dict[str, float]
    evaluations: int
    n_edges: int
    images: BoxImages | None = field(default=None, repr=False)
    cells: CellGraph | None = field(default=None, repr=False)
    decomposition: MorseDecomposition | None = field(default=None, repr=False)
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def attractors(self) -> list[int]:
        """Morse nodes that are attractors."""
        return [n for n, a in self.morse_graph.nodes(data="attractor") if a]

    @property
    def n_morse(self) -> int:
        """Number of Morse sets."""
        return self.morse_graph.number_of_nodes()

    def coverage(self, node: int) -> float:
        """vol(RoA(node)) / vol(X)."""
        if node not in self.morse_graph:
            raise ValueError(f"no Morse node {node}; nodes are {list(self.morse_graph)}")
        return float(np.count_nonzero(self.labels == node) / self.grid.n_cells)

    def recurrent_share(self, node: int) -> float:
        """Share of X in Morse sets other than ``node`` that its RoA holds.

        Non-zero only under ``rule="downset"``, which labels a recurrent but non-attracting
        Morse set into the RoA below it (DESIGN §1.6, assuming such sets have measure zero
        in the true dynamics). A large share means the certificate rests on that
        assumption: stock Pendulum-v1 under a saturated LQR oscillates for ever on a tenth
        of X, and its down-set RoA on the true map (no padding) holds 0.55 / 0.46 of X in
        such sets at 2^10 / 2^12 cells. ``relabel("strict")`` drops them and every cell
        that can reach them.
        """
        if node not in self.morse_graph:
            raise ValueError(f"no Morse node {node}; nodes are {list(self.morse_graph)}")
        held = sum(
            np.count_nonzero(self.labels[cells] == node)
            for n, cells in self.morse_graph.nodes(data="cells")
            if n != node
        )
        return float(held / self.grid.n_cells)

    def undecided(self) -> float:
        """Share of X in no region of attraction."""
        return float(np.count_nonzero(self.labels < 0) / self.grid.n_cells)

    def node_containing(self, point) -> int | None:
        """The Morse node whose cells hold ``point``, or None."""
        cell = int(self.grid.point_to_cell(np.atleast_2d(point))[0])
        for n, cells in self.morse_graph.nodes(data="cells"):
            i = np.searchsorted(cells, cell)
            if i < len(cells) and cells[i] == cell:
                return int(n)
        return None

    def attractor_of(self, point) -> int | None:
        """The attractor whose RoA (or set) holds ``point``, or None if undecided there."""
        cell = int(self.grid.point_to_cell(np.atleast_2d(point))[0])
        if cell < 0:
            return None
        label = int(self.labels[cell])
        return label if label >= 0 else None

    def morse_set_cells(self, node: int) -> np.ndarray:
        """Flat cell indices of a Morse set."""
        return self.morse_graph.nodes[node]["cells"]

    def compare(self, node: int, true_fraction: np.ndarray) -> dict[str, float]:
        """``roa_ratio`` and ``false_positive`` of RoA(node) against a ground truth."""
        est = self.labels == node
        return {
            "roa_ratio": roa_ratio(est, true_fraction),
            "false_positive": false_positive(est, true_fraction),
        }

    def under_strict(self) -> AnalysisResult | None:
        """The result labelled by ``rule="strict"`` (itself when it already is).

        DESIGN §1.6 asks for both rules to be reported: the down-set RoA also holds cells
        that may stay in a recurrent, non-attracting Morse set (see :meth:`recurrent_share`),
        the strict one does not. None when the result cannot be relabelled (an adaptive
        result, or ``keep=False``).
        """
        if self.rule == "strict":
            return self
        if self.decomposition is None or "adaptive" in self.metadata:
            return None
        return self.relabel("strict")

    def relabel(self, rule: str) -> AnalysisResult:
        """The same Morse graph labelled by another RoA ``rule`` (needs ``keep=True``)."""
        if self.decomposition is None:
            raise ValueError("relabel needs the decomposition: analyze(..., keep=True)")
        if "adaptive" in self.metadata:
            raise ValueError("relabel of an adaptive result is not supported (leaf-indexed)")
        labels = roa_labels(self.decomposition, rule=rule, escape=self.escape)
        return replace(
            self,
            labels=labels,
            rule=rule,
            seconds=dict(self.seconds),
            metadata=copy.deepcopy(self.metadata),
        )

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no per-cell arrays)."""
        nodes = [
            {
                "id": int(n),
                "size": int(d["size"]),
                "attractor": bool(d["attractor"]),
                "reaches_sink": bool(d["reaches_sink"]),
                "lower": d["lower"],
                "upper": d["upper"],
                "coverage": self.coverage(n) if d["attractor"] else 0.0,
            }
            for n, d in self.morse_graph.nodes(data=True)
        ]
        return {
            "grid": self.grid.to_dict(),
            "rule": self.rule,
            "escape": self.escape,
            "morse_nodes": nodes,
            "morse_edges": [[int(a), int(b)] for a, b in self.morse_graph.edges],
            "attractors": self.attractors,
            "undecided": self.undecided(),
            "evaluations": int(self.evaluations),
            "cell_edges": int(self.n_edges),
            "seconds": {k: round(v, 6) for k, v in self.seconds.items()},
            "metadata": self.metadata,
        }

    def to_json(self, path=None, *, labels: bool = True) -> str:
        """The summary (and the labels, run-length free as a list) as JSON; written if ``path``."""
        data = self.summary()
        if labels:
            data["labels"] = self.labels.tolist()
            data["morse_cells"] = {
                str(n): c.tolist() for n, c in self.morse_graph.nodes(data="cells")
            }
        text = json.dumps(data, default=json_default)
        if path is not None:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(text)
        return text

    def plot(self, path=None, **kwargs):
        """Draw the RoA map (see :func:`rl_roa.report.plot_roa`); saved if ``path``."""
        from rl_roa.report import plot_roa

        return plot_roa(self, path, **kwargs)


def json_default(obj):
    """``json.dumps`` fallback for numpy scalars and arrays."""
    if isinstance(obj, np.integer | np.floating | np.bool_):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def as_box_map(step, padding: float = 0.0, confidence: float = 0.95) -> BoxMap:
    """A box map from a box map, a fitted surrogate (→ :class:`GPMap`) or a callable."""
    if isinstance(step, BoxMap):
        return step
    if hasattr(step, "predict"):
        return GPMap(step, confidence=confidence, padding=padding)
    if callable(step):
        return TrueMap(step, padding=padding)
    raise TypeError(
        "step must be a closed-loop map (N, M) -> (N, M), a fitted surrogate with predict(), "
        f"or a box map with cell_images(); got {type(step).__name__}"
    )


def analyze(
    step,
    grid: Grid,
    *,
    padding: float = 0.0,
    confidence: float = 0.95,
    rule: str = "downset",
    escape: str = "conservative",
    memory_limit: int | None = None,
    max_image_cells: int | None = MAX_IMAGE_CELLS,
    show_progress: bool = False,
    keep: bool = True,
    prune: bool | None = None,
    subdivide: tuple[int, int] | None = None,
) -> AnalysisResult:
    """Morse graph and regions of attraction of a closed-loop map on a grid.

    Parameters
    ----------
    step : callable, surrogate or box map
        A batched time-τ map ``(N, M) -> (N, M)`` (wrapped in :class:`TrueMap`), a fitted
        surrogate with ``predict`` (wrapped in :class:`GPMap`), or any object with
        ``cell_images(grid)``.
    grid : Grid
    padding : float, default 0.0
        Image padding in cell widths (ignored when ``step`` is already a box map).
    confidence : float, default 0.95
        Confidence of the GP map when ``step`` is a surrogate.
    rule : {"downset", "strict"}
        RoA labelling rule (DESIGN §1.6).
    escape : {"conservative", "ignore"}
        ``"conservative"``: images reaching outside X go to the sink and exclude their cell
        from every RoA. ``"ignore"``: the outside part is dropped (CMGDB's behaviour).
    memory_limit : int, optional
        Bytes; refuse grids whose estimate exceeds it (default
        :data:`rl_roa.grid.DEFAULT_MEMORY_LIMIT`).
    max_image_cells : int or None, default 1024
        Cells whose (GP) image box covers more cells go to the sink (see
        :func:`rl_roa.morse.cell_graph`; the true map is never capped); their number is
        ``metadata["too_wide_cells"]``.
    show_progress : bool
        tqdm bars on the long stages.
    keep : bool, default True
        Keep the image boxes, cell graph and decomposition on the result (for plots and
        refinement); False frees them.
    prune : bool, optional
        Sink pruning (``escape="conservative"`` only; see :func:`rl_roa.morse.prune_sink`):
        cells that can reach the sink get no edges, found by box queries on a prefix sum,
        and the cell graph is built on the others only. The labels are the same as without
        it; the Morse graph keeps only the Morse sets that cannot reach the sink (and
        ``result.cells``/``decomposition`` are those of the pruned graph, with
        ``cell_ids``). With a :class:`GPMap` the means alone first decide what they can, so
        σ is predicted only at the centres of the cells left. None (default): on above
        :data:`PRUNE_AUTO_CELLS` cells.
    subdivide : (int, int), optional
        ``(k_min, k_max)``: adaptive subdivision from ``2**k_min`` to ``2**k_max`` cells
        (see :func:`rl_roa.adaptive.analyze_adaptive`); ``grid`` then only gives X and its
        periodic dimensions, and the result is on the uniform grid of ``2**k_max`` cells.
        ``prune`` then means, per level: None — pruned only when its leaf graph would pass
        :data:`rl_roa.adaptive.AUTO_PRUNE_PAIRS` pairs; True / False — always / never. The
        σ refinement rule (``sigma_cells``) is :func:`~rl_roa.adaptive.analyze_adaptive`'s.

    Returns
    -------
    AnalysisResult

    Examples
    --------
    >>> import numpy as np
    >>> grid = Grid([-2, -2], [2, 2], (32, 32))
    >>> res = analyze(lambda x: 0.5 * x, grid)
    >>> len(res.attractors), res.coverage(res.attractors[0])
    (1, 1.0)
    """
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be an rl_roa.Grid, got {type(grid).__name__}")
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    if escape not in ESCAPE_RULES:
        raise ValueError(f"escape must be one of {ESCAPE_RULES}, got {escape!r}")
    if subdivide is not None:
        from rl_roa.adaptive import analyze_adaptive

        return analyze_adaptive(
            step,
            grid,
            subdivide,
            padding=padding,
            confidence=confidence,
            rule=rule,
            escape=escape,
            memory_limit=memory_limit,
            max_image_cells=max_image_cells,
            show_progress=show_progress,
            keep=keep,
            prune=prune,
        )
    if prune is None:
        prune = grid.n_cells > PRUNE_AUTO_CELLS
    prune = bool(prune) and escape == "conservative"
    grid.check_memory(memory_limit, pruned=prune)
    box_map = as_box_map(step, padding=padding, confidence=confidence)
    clear = getattr(box_map, "clear_cache", None)
    if callable(clear):
        clear()
    seconds: dict[str, float] = {}
    meta: dict[str, Any] = {}

    t = time.perf_counter()
    pre_reach = None
    evaluations = 0
    if prune and isinstance(box_map, GPMap):
        # The means alone (R boxes, a subset of F_mu) settle most sink-reaching cells; σ,
        # the O(N^2) part of the GP, is then predicted only at the centres of the rest.
        pre = box_map.cell_images(grid, show_progress=show_progress, sigma=False)
        seconds["map_means"] = time.perf_counter() - t
        t1 = time.perf_counter()
        pre_pruning = prune_sink(grid, pre, max_image_cells=max_image_cells, settle=1e-3)
        pre_reach = pre_pruning.reach
        seconds["prune_means"] = time.perf_counter() - t1
        evaluations += pre.evaluations
        meta["sigma_cells"] = int(np.count_nonzero(~pre_reach))
        del pre, pre_pruning
        images = box_map.cell_images(
            grid, show_progress=show_progress, cells=np.flatnonzero(~pre_reach)
        )
    else:
        images = box_map.cell_images(grid, show_progress=show_progress)
    evaluations += images.evaluations
    seconds["map"] = time.perf_counter() - t

    displacement = images.median_displacement(grid)
    if displacement < MIN_DISPLACEMENT_CELLS:
        warnings.warn(
            f"the map moves the median cell centre by {displacement:.2f} cells (< "
            f"{MIN_DISPLACEMENT_CELLS:g}): weak contraction will look recurrent and give "
            "spurious Morse sets; lengthen tau or coarsen the grid",
            ShortTauWarning,
            stacklevel=2,
        )

    t = time.perf_counter()
    if prune:
        pruning = prune_sink(grid, images, max_image_cells=max_image_cells, reach=pre_reach)
        seconds["prune"] = time.perf_counter() - t
        cells = pruned_cell_graph(grid, images, pruning)
        meta.update(
            sink_pruned_cells=int(np.count_nonzero(pruning.reach)),
            prune_rounds=pruning.rounds,
            too_wide_cells=pruning.too_wide,
        )
        del pruning
    else:
        cells = cell_graph(grid, images, escape=escape, max_image_cells=max_image_cells)
        meta["too_wide_cells"] = int(np.count_nonzero(cells.too_wide))
    seconds["graph"] = time.perf_counter() - t

    t = time.perf_counter()
    dec = morse_decomposition(cells, grid)
    seconds["morse"] = time.perf_counter() - t

    t = time.perf_counter()
    labels = roa_labels(dec, rule=rule, escape=escape)
    seconds["roa"] = time.perf_counter() - t

    return AnalysisResult(
        grid=grid,
        morse_graph=dec.graph,
        labels=labels,
        rule=rule,
        escape=escape,
        seconds=seconds,
        evaluations=evaluations,
        n_edges=cells.n_edges,
        images=images if keep else None,
        cells=cells if keep else None,
        decomposition=dec if keep else None,
        metadata={
            "map": type(box_map).__name__,
            "median_displacement_cells": displacement,
            "sink_pruning": prune,
            **meta,
        },
    )
