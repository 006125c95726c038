"""The common result of the Lyapunov baselines: :class:`RoAEstimate`, and :class:`SolverFailure`.

Every baseline (L-LQR, L-SoS, L-NN) returns an :class:`RoAEstimate` on the same
:class:`rl_roa.Grid` as GPMG and TopMG, so the benchmark and the CLI compare them with the
same metrics (:func:`rl_roa.roa_ratio`, :func:`rl_roa.false_positive`) and the same plots.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rl_roa.grid import Grid
from rl_roa.result import json_default as _json_default
from rl_roa.roa import false_positive, roa_ratio

__all__ = ["RoAEstimate", "SolverFailure"]


class SolverFailure(RuntimeError):
    """A Lyapunov function could not be certified (SDP infeasible/inaccurate, unstable system).

    Parameters
    ----------
    message : str
    status : str
        Solver status or reason, e.g. ``"infeasible"``, ``"optimal_inaccurate"``,
        ``"unstable_linearisation"``.
    """

    def __init__(self, message: str, status: str = "failed") -> None:
        super().__init__(message)
        self.status = status


@dataclass
class RoAEstimate:
    """A region-of-attraction estimate ``{V <= level}`` of the goal, as a mask on a grid.

    Attributes
    ----------
    grid : Grid
    inside : ndarray of bool, shape (n_cells,)
        Cells whose corners and samples all lie in the verified sublevel set.
    level : float
        The verified level ``c`` of the estimate ``{V <= c}``.
    method : str
        ``"llqr"``, ``"lsos"`` or ``"lnn"``.
    V : callable, optional
        ``V(states) -> (N,)`` on states (N, M) of X (periodic dims handled).
    description : dict
        JSON-ready description of V (e.g. ``P`` for L-LQR, degree and Gram matrix for L-SoS,
        architecture and training log for L-NN) and of the level (``level_box``: largest level
        inside X; ``limited_by``: ``"box"`` or ``"decrease"``).
    propagations : int
        Integrator steps of the true system spent (DESIGN §2).
    seconds : float
        Wall time.
    evaluations : int
        Vector-field evaluations of the true closed loop (linearisation, polynomial fit); not
        integrator steps, so not counted as propagations.
    checked : int
        Sample states whose decrease was checked on the true closed loop.
    samples_inside : ndarray of bool, shape (n_cells * samples_per_cell,), optional
        Whether each check sample (sub-cell centres, cell-major, the layout of
        ``rl_roa.envs.ground_truth``) lies in ``{V <= level}``: the set itself at sample
        resolution, finer than the cell mask.
    samples_per_cell : int
    """

    grid: Grid
    inside: np.ndarray
    level: float
    method: str
    V: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    description: dict[str, Any] = field(default_factory=dict)
    propagations: int = 0
    seconds: float = 0.0
    evaluations: int = 0
    checked: int = 0
    samples_inside: np.ndarray | None = field(default=None, repr=False)
    samples_per_cell: int = 0

    def __post_init__(self) -> None:
        inside = np.asarray(self.inside, dtype=bool).reshape(-1)
        if inside.shape != (self.grid.n_cells,):
            raise ValueError(
                f"inside must have one entry per cell ({self.grid.n_cells}), got {inside.shape}"
            )
        self.inside = inside

    @property
    def labels(self) -> np.ndarray:
        """Per-cell labels like :attr:`rl_roa.AnalysisResult.labels`: 0 inside, -1 else."""
        return np.where(self.inside, 0, -1).astype(np.int64)

    @property
    def coverage(self) -> float:
        """vol(estimate) / vol(X)."""
        return float(np.count_nonzero(self.inside) / self.grid.n_cells)

    def value(self, states) -> np.ndarray:
        """V at states (N, M)."""
        if self.V is None:
            raise ValueError(f"this {self.method} estimate carries no Lyapunov function")
        return self.V(np.atleast_2d(np.asarray(states, dtype=np.float64)))

    def compare(self, true_fraction) -> dict[str, float]:
        """``roa_ratio`` and ``false_positive`` against a ground truth (DESIGN §2).

        Parameters
        ----------
        true_fraction : ndarray of float, shape (n_cells,)
            Per-cell share in the true RoA (e.g. ``ground_truth_roa(...).true_fraction``).
        """
        return {
            "roa_ratio": roa_ratio(self.inside, true_fraction),
            "false_positive": false_positive(self.inside, true_fraction),
        }

    def compare_samples(self, true_inside) -> dict[str, float]:
        """``roa_ratio`` and ``false_positive`` of the set ``{V <= level}`` at sample resolution.

        Parameters
        ----------
        true_inside : ndarray of bool, shape (n_cells * samples_per_cell,)
            Per-sample ground truth in the same layout (e.g. ``ground_truth_roa(...,
            samples_per_cell=est.samples_per_cell).inside``).
        """
        if self.samples_inside is None:
            raise ValueError(f"this {self.method} estimate carries no per-sample membership")
        truth = np.asarray(true_inside, dtype=bool).reshape(-1)
        if truth.shape != self.samples_inside.shape:
            raise ValueError(
                f"true_inside has {truth.size} samples, the estimate {self.samples_inside.size} "
                f"({self.samples_per_cell} per cell)"
            )
        n_true = np.count_nonzero(truth)
        both = np.count_nonzero(truth & self.samples_inside)
        return {
            "roa_ratio": float(both / n_true) if n_true else float("nan"),
            "false_positive": float(np.count_nonzero(self.samples_inside & ~truth) / truth.size),
        }

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no per-cell arrays)."""
        return {
            "method": self.method,
            "grid": self.grid.to_dict(),
            "level": float(self.level),
            "coverage": self.coverage,
            "propagations": int(self.propagations),
            "evaluations": int(self.evaluations),
            "checked": int(self.checked),
            "seconds": float(self.seconds),
            "description": self.description,
        }

    def to_json(self, path=None, *, inside: bool = True) -> str:
        """The summary (and the cell mask as a list of cell indices); written if ``path``."""
        data = self.summary()
        if inside:
            data["inside_cells"] = np.flatnonzero(self.inside).tolist()
        text = json.dumps(data, default=_json_default)
        if path is not None:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(text)
        return text

    def plot(
        self,
        path=None,
        *,
        dims: tuple[int, int] = (0, 1),
        at: Sequence[float] | None = None,
        true_fraction=None,
        ax=None,
        title: str | None = None,
        names: Sequence[str] | None = None,
    ):
        """Draw the estimate on the grid (report conventions: Agg, returns the Figure).

        Parameters
        ----------
        path : str or Path, optional
            Save the PNG here.
        dims : (int, int)
            The two state dimensions shown; for M > 2 a slice through ``at`` (default the
            centre of X).
        true_fraction : ndarray, shape (n_cells,), optional
            Ground truth, drawn as a contour of the true RoA (share 0.5).
        ax : matplotlib Axes, optional
        title : str, optional
        names : sequence of str, optional
            Axis labels.
        """
        from matplotlib.colors import ListedColormap

        from rl_roa import report

        plt = report.plt
        grid = self.grid
        img = report._project(grid, self.inside.astype(np.int64), dims, at)
        if ax is None:
            fig, ax = plt.subplots(figsize=(5.5, 4.5))
        else:
            fig = ax.figure
        extent = [
            grid.lower[dims[0]],
            grid.upper[dims[0]],
            grid.lower[dims[1]],
            grid.upper[dims[1]],
        ]
        colours = [report._UNDECIDED, report._PALETTE[0]]
        ax.imshow(
            img.T,
            origin="lower",
            extent=extent,
            aspect="auto",
            cmap=ListedColormap(colours),
            vmin=-0.5,
            vmax=1.5,
            interpolation="nearest",
        )
        handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours]
        labels = ["outside", f"{self.method} estimate {self.coverage:.1%}"]
        if true_fraction is not None:
            truth = report._project(grid, np.asarray(true_fraction, dtype=float), dims, at)
            xs = grid.lower[dims[0]] + (np.arange(truth.shape[0]) + 0.5) * grid.width[dims[0]]
            ys = grid.lower[dims[1]] + (np.arange(truth.shape[1]) + 0.5) * grid.width[dims[1]]
            ax.contour(xs, ys, truth.T, levels=[0.5], colors="k", linewidths=1.0)
            handles.append(plt.Line2D([0], [0], color="k"))
            ratio = self.compare(true_fraction)
            labels.append(
                f"true RoA (ratio {ratio['roa_ratio']:.2f}, FP {ratio['false_positive']:.1e})"
            )
        ax.legend(handles, labels, loc="upper right", fontsize=7, framealpha=0.8)
        names = names or [f"x{d}" for d in range(grid.ndim)]
        ax.set_xlabel(names[dims[0]])
        ax.set_ylabel(names[dims[1]])
        ax.set_title(title or f"{self.method}: {{V <= {self.level:.3g}}} ({grid.n_cells:,} cells)")
        return report._finish(fig, path)
