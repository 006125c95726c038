"""What :func:`rl_roa.analyze` returns: the Morse graph and regions of attraction of one map."""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field, replace
from typing import Any

import networkx as nx
import numpy as np

from rl_roa.grid import Grid
from rl_roa.maps import BoxImages
from rl_roa.morse import CellGraph, MorseDecomposition
from rl_roa.roa import false_positive, roa_labels, roa_ratio

__all__ = ["AnalysisResult", "json_default"]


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
        assumption, which an undamped system oscillating for ever breaks;
        ``relabel("strict")`` drops these sets and every cell that can reach them.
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
        from rl_roa.report import plot_roa  # matplotlib loads on the first plot only

        return plot_roa(self, path, **kwargs)


def json_default(obj):
    """``json.dumps`` fallback for numpy scalars and arrays."""
    if isinstance(obj, np.integer | np.floating | np.bool_):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
