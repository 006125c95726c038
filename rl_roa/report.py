"""Figures and reports: RoA maps, Morse graphs, σ heat maps, coverage over rounds or training.

All functions take an optional ``path`` (saved as PNG when given) and return the matplotlib
``Figure``, so the SB3 callback can hand them to TensorBoard. The Agg backend is used: no
screen is needed.
"""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

__all__ = ["plot_roa", "plot_morse_graph", "plot_sigma", "plot_history", "write_report"]

_PALETTE = plt.get_cmap("tab10").colors
_UNDECIDED = (0.85, 0.85, 0.85)


def _finish(fig, path):
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110, bbox_inches="tight")
    return fig


def _project(grid, values, dims: tuple[int, int], at=None, reduce: str = "slice"):
    """A 2-D image of per-cell ``values`` over ``dims``.

    ``reduce="slice"`` takes the cells whose other coordinates hold ``at`` (default: the
    centre of X); ``"max"`` the largest value along the other dimensions.
    """
    arr = np.asarray(values).reshape(grid.shape)
    others = [d for d in range(grid.ndim) if d not in dims]
    if not others:
        img = arr
    elif reduce == "max":
        img = arr.max(axis=tuple(others))
    else:
        at = (grid.lower + grid.upper) / 2 if at is None else np.asarray(at, dtype=float)
        index = [slice(None)] * grid.ndim
        for d in others:
            k = int(np.clip((at[d] - grid.lower[d]) // grid.width[d], 0, grid.shape[d] - 1))
            index[d] = k
        img = arr[tuple(index)]
    if dims[0] > dims[1]:
        img = img.T
    return img


def plot_roa(
    result,
    path=None,
    *,
    dims: tuple[int, int] = (0, 1),
    at: Sequence[float] | None = None,
    ax=None,
    title: str | None = None,
    names: Sequence[str] | None = None,
):
    """Cells coloured by RoA, Morse sets drawn dark, undecided cells grey.

    Parameters
    ----------
    result : AnalysisResult
    path : str or Path, optional
        Save the figure here.
    dims : (int, int)
        The two state dimensions shown; for M > 2 a slice through ``at`` (default: the
        centre of X) along the others.
    ax : matplotlib Axes, optional
    title : str, optional
    names : sequence of str, optional
        Axis labels (state names).
    """
    grid = result.grid
    attractors = result.attractors
    colour_of = {a: i + 1 for i, a in enumerate(attractors)}
    code = np.zeros(grid.n_cells, dtype=np.int64)
    for a, c in colour_of.items():
        code[result.labels == a] = c
    n_col = len(attractors) + 1
    morse = np.zeros(grid.n_cells, dtype=bool)
    for _, cells in result.morse_graph.nodes(data="cells"):
        morse[cells] = True
    colours = [_UNDECIDED] + [_PALETTE[i % 10] for i in range(len(attractors))]
    img = _project(grid, code, dims, at)
    ms = _project(grid, morse, dims, at)
    if ax is None:
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
    else:
        fig = ax.figure
    extent = [grid.lower[dims[0]], grid.upper[dims[0]], grid.lower[dims[1]], grid.upper[dims[1]]]
    ax.imshow(
        img.T,
        origin="lower",
        extent=extent,
        aspect="auto",
        cmap=ListedColormap(colours),
        vmin=-0.5,
        vmax=n_col - 0.5,
        interpolation="nearest",
    )
    overlay = np.ma.masked_where(~ms.T, ms.T)
    ax.imshow(
        overlay,
        origin="lower",
        extent=extent,
        aspect="auto",
        cmap=ListedColormap([(0.1, 0.1, 0.1)]),
        interpolation="nearest",
        alpha=0.85,
    )
    handles = (
        [plt.Rectangle((0, 0), 1, 1, color=_UNDECIDED)]
        + [plt.Rectangle((0, 0), 1, 1, color=colours[colour_of[a]]) for a in attractors]
        + [plt.Rectangle((0, 0), 1, 1, color=(0.1, 0.1, 0.1))]
    )
    labels = (
        [f"undecided {result.undecided():.1%}"]
        + [f"RoA({a}) {result.coverage(a):.1%}" for a in attractors]
        + ["Morse sets"]
    )
    ax.legend(handles, labels, loc="upper right", fontsize=7, framealpha=0.8)
    _label_axes(ax, grid, dims, names)
    ax.set_title(title or f"Regions of attraction ({grid.n_cells:,} cells)")
    return _finish(fig, path)


def plot_morse_graph(result, path=None, *, ax=None):
    """The Morse graph drawn top-down: attractors at the bottom, coloured like their RoA."""
    mg = result.morse_graph
    if ax is None:
        fig, ax = plt.subplots(figsize=(4.5, 4.5))
    else:
        fig = ax.figure
    ax.set_axis_off()
    if mg.number_of_nodes() == 0:
        ax.text(0.5, 0.5, "no Morse sets", ha="center", va="center")
        return _finish(fig, path)
    # Layer = longest path from a source; draw sources on top.
    layer = {}
    for n in nx.topological_sort(mg):
        layer[n] = max((layer[p] + 1 for p in mg.predecessors(n)), default=0)
    for n, lvl in layer.items():
        mg.nodes[n]["_layer"] = lvl
    pos = nx.multipartite_layout(mg, subset_key="_layer", align="horizontal")
    pos = {n: (x, -y) for n, (x, y) in pos.items()}
    attractors = result.attractors
    colours = [
        _PALETTE[attractors.index(n) % 10] if n in attractors else (0.7, 0.7, 0.7) for n in mg
    ]
    nx.draw_networkx(
        mg,
        pos,
        ax=ax,
        node_color=colours,
        node_size=520,
        font_size=8,
        labels={n: f"{n}\n{mg.nodes[n]['size']}" for n in mg},
        arrows=True,
    )
    for n in mg:
        del mg.nodes[n]["_layer"]
    ax.set_title("Morse graph (node id / cells)")
    return _finish(fig, path)


def _label_axes(ax, grid, dims: tuple[int, int], names: Sequence[str] | None) -> None:
    """State names on the two plotted axes (``x0``, ``x1``, ... when none are given)."""
    names = names or [f"x{d}" for d in range(grid.ndim)]
    ax.set_xlabel(names[dims[0]])
    ax.set_ylabel(names[dims[1]])


def plot_sigma(
    grid,
    sigma,
    path=None,
    *,
    dims: tuple[int, int] = (0, 1),
    at=None,
    ax=None,
    names: Sequence[str] | None = None,
):
    """Heat map of the GP's largest per-output σ at the cell centres (axes: ``names``)."""
    s = np.max(np.asarray(sigma).reshape(grid.n_cells, -1), axis=1)
    img = _project(grid, s, dims, at)
    if ax is None:
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
    else:
        fig = ax.figure
    extent = [grid.lower[dims[0]], grid.upper[dims[0]], grid.lower[dims[1]], grid.upper[dims[1]]]
    im = ax.imshow(img.T, origin="lower", extent=extent, aspect="auto", cmap="magma")
    fig.colorbar(im, ax=ax, label="max σ")
    _label_axes(ax, grid, dims, names)
    ax.set_title("GP posterior σ at cell centres")
    return _finish(fig, path)


def plot_history(history: Sequence[dict], path=None, *, x: str = "propagations", ax=None):
    """Coverage (and ratio / false positives when known) against rounds or timesteps."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(5.5, 3.5))
    else:
        fig = ax.figure
    xs = [h.get(x, i) for i, h in enumerate(history)]
    for key, style in (("coverage", "-o"), ("roa_ratio", "-s"), ("false_positive", "-^")):
        ys = [h.get(key) for h in history]
        if any(y is not None for y in ys):
            ax.plot(xs, [np.nan if y is None else y for y in ys], style, label=key, ms=3)
    ax.set_xlabel(x)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Certified coverage")
    return _finish(fig, path)


def write_report(
    out_dir,
    result,
    *,
    history: Sequence[dict] = (),
    sigma=None,
    extra: dict | None = None,
    title: str = "rl-roa verification report",
    names: Sequence[str] | None = None,
) -> Path:
    """A report directory: ``index.html``, PNG figures and ``report.json``.

    ``names`` labels the state axes of the maps. Returns the path of ``index.html``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = {
        "roa.png": plot_roa(result, out / "roa.png", names=names),
        "morse_graph.png": plot_morse_graph(result, out / "morse_graph.png"),
    }
    if sigma is not None:
        figures["sigma.png"] = plot_sigma(result.grid, sigma, out / "sigma.png", names=names)
    if history:
        figures["history.png"] = plot_history(history, out / "history.png")
    for fig in figures.values():
        plt.close(fig)
    data = {"result": json.loads(result.to_json()), "history": list(history), **(extra or {})}
    (out / "report.json").write_text(json.dumps(data, default=str, indent=1), encoding="utf-8")
    summary = result.summary()
    rows = "".join(
        f"<tr><td>{n['id']}</td><td>{n['size']}</td><td>{'yes' if n['attractor'] else ''}</td>"
        f"<td>{n['coverage']:.4f}</td><td>{'yes' if n['reaches_sink'] else ''}</td></tr>"
        for n in summary["morse_nodes"]
    )
    extra_rows = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
        for k, v in (extra or {}).items()
        if not isinstance(v, dict | list)
    )
    imgs = "".join(f'<figure><img src="{name}" alt="{name}"></figure>' for name in figures)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:2px 8px;text-align:left}}
figure{{display:inline-block;margin:0 1em 1em 0}}img{{max-width:520px}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Grid {summary["grid"]["shape"]} over {summary["grid"]["lower"]} – {summary["grid"]["upper"]};
rule <b>{summary["rule"]}</b>, escape <b>{summary["escape"]}</b>; undecided
{summary["undecided"]:.2%} of X.</p>
<table>{extra_rows}</table>
<h2>Morse sets</h2><table><tr><th>node</th><th>cells</th><th>attractor</th><th>coverage</th>
<th>reaches sink</th></tr>{rows}</table>
<h2>Figures</h2>{imgs}
<p>Full data: <a href="report.json">report.json</a></p></body></html>"""
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index
