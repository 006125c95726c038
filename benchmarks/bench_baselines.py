"""Lyapunov baselines L-LQR, L-SoS, L-NN beside TopMG and GPMG, in one run (issue 6).

For Pendulum-LQR (2^14 cells) and Acrobot-LQR (4-D, 2^16 cells) it measures, per method,
seconds, propagations (integrator steps of the true system, DESIGN §2) and roa_ratio /
false_positive against the simulated ground truth, beside the paper's figures (Tables II and
III). Two resolutions of the metrics:

* ``cells``: the cell mask (a cell counts when its corners and samples all lie in the
  verified set — an inner approximation, what the engine's metrics take);
* ``samples``: the set ``{V <= c}`` itself at the ground truth's sub-cell samples (finer;
  for a smooth set on a coarse 4-D grid the cell mask can be empty while the set is not).

TopMG is ``rl_roa.analyze`` on the true map (corners + centre, one-cell padding); GPMG is
``rl_roa.gpmg`` (GP surrogate). Both are cell-level. The markdown table goes to
``benchmarks/results_baselines.md``.

Usage::

    .venv/bin/python benchmarks/bench_baselines.py                 # both systems
    .venv/bin/python benchmarks/bench_baselines.py --systems pend --no-gpmg
"""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import time
import traceback
from pathlib import Path

import numpy as np
import torch
from rl_roa.envs import closed_loop_map, default_grid, ground_truth_roa

import rl_roa
from rl_roa.baselines import SolverFailure, estimate_roa

OUT = Path(__file__).with_name("results_baselines.md")

# name: env id, subdiv, samples per cell (check + ground truth), tau, GPMG settings,
# paper figures (Table II ratio, Table III propagations) per method.
SYSTEMS = {
    "pend": {
        "label": "Pend (LQR)",
        "env": "rl_roa/Pendulum-v0",
        "subdiv": 14,
        "spc": 4,
        "tau": 1.0,
        "topmg_padding": 1.0,
        "gpmg": {"samples": 300, "rounds": 0},
        "paper": {
            "llqr": (0.7, None),
            "lsos": (0.03, None),
            "lnn": (0.98, "667.1M"),
            "topmg": (0.97, "6.6M"),
            "gpmg": (0.91, "120,000"),
        },
    },
    "acro": {
        "label": "Acro (LQR)",
        "env": "rl_roa/Acrobot-v0",
        "subdiv": 16,
        "spc": 1,
        "tau": 1.0,
        "topmg_padding": 0.0,
        "gpmg": {"samples": 300, "rounds": 0},
        "paper": {
            "llqr": (0.27, None),
            "lsos": (0.26, None),
            "lnn": (0.89, "5.7B"),
            "topmg": (0.96, "1.1B"),
            "gpmg": (1.0, "100,000"),
        },
    },
}

METHOD_LABEL = {
    "llqr": "L-LQR",
    "llqr_s": "L-LQR (P = S)",
    "lsos": "L-SoS",
    "lnn": "L-NN",
    "topmg": "TopMG",
    "gpmg": "GPMG",
}


def method_kwargs(variant: str, controller) -> tuple[str, dict]:
    """Method name and extra arguments of a benchmark row."""
    if variant == "llqr_s":
        # Lyapunov weight Q + K^T R K: P is then the LQR's own Riccati solution S.
        c = controller
        return "llqr", {"q": c.q + c.k.T @ c.r @ c.k}
    if variant == "lnn":
        return "lnn", {}
    return variant, {}


def fmt_int(n) -> str:
    if n is None:
        return "—"
    n = float(n)
    for unit, div in (("B", 1e9), ("M", 1e6)):
        if n >= div:
            return f"{n / div:.2f}{unit}"
    return f"{int(n):,}"


def fmt(x, spec=".3f") -> str:
    return "—" if x is None or (isinstance(x, float) and np.isnan(x)) else format(x, spec)


def run_system(name: str, cfg: dict, args) -> list[dict]:
    env = cfg["env"]
    grid = default_grid(env, subdiv=cfg["subdiv"])
    t = time.perf_counter()
    truth = ground_truth_roa(env, "lqr", grid, samples_per_cell=cfg["spc"], progress=False)
    print(
        f"[{name}] grid {grid.shape} ({grid.n_cells:,} cells), truth {truth.volume_fraction:.4f} "
        f"of X ({time.perf_counter() - t:.1f} s, cached={truth.from_cache})",
        flush=True,
    )
    rows = []
    for variant in args.methods:
        phi = closed_loop_map(env, "lqr", tau=cfg["tau"])
        method, extra = method_kwargs(variant, phi.controller)
        row = {"system": cfg["label"], "method": variant, "paper": cfg["paper"][method]}
        try:
            est = estimate_roa(method, phi, grid, samples_per_cell=cfg["spc"], **extra)
        except SolverFailure as exc:
            row |= {"failed": f"{exc.status}", "propagations": phi.propagations}
            print(f"[{name}] {variant}: SolverFailure {exc}", flush=True)
            rows.append(row)
            continue
        cells = est.compare(truth.true_fraction)
        samples = est.compare_samples(truth.inside)
        row |= {
            "seconds": est.seconds,
            "propagations": est.propagations,
            "evaluations": est.evaluations,
            "ratio_cells": cells["roa_ratio"],
            "fp_cells": cells["false_positive"],
            "ratio_samples": samples["roa_ratio"],
            "fp_samples": samples["false_positive"],
            "coverage": est.coverage,
            "limited_by": est.description["limited_by"],
        }
        print(f"[{name}] {variant}: {row}", flush=True)
        if args.plots:
            est.plot(
                Path(args.plots) / f"{name}_{variant}.png",
                true_fraction=truth.true_fraction,
                title=f"{cfg['label']} {METHOD_LABEL[variant]}",
            )
        rows.append(row)
    goal = closed_loop_map(env, "lqr", tau=cfg["tau"]).system.goal.center
    if args.topmg:
        phi = closed_loop_map(env, "lqr", tau=cfg["tau"])
        t = time.perf_counter()
        try:
            res = rl_roa.analyze(phi, grid, padding=cfg["topmg_padding"])
            node = res.attractor_of(goal)
            sc = (
                res.compare(node, truth.true_fraction)
                if node is not None
                else {"roa_ratio": 0.0, "false_positive": 0.0}
            )
            rows.append(
                {
                    "system": cfg["label"],
                    "method": "topmg",
                    "paper": cfg["paper"]["topmg"],
                    "seconds": time.perf_counter() - t,
                    "propagations": phi.propagations,
                    "ratio_cells": sc["roa_ratio"],
                    "fp_cells": sc["false_positive"],
                }
            )
        except Exception as exc:  # report, keep benchmarking
            traceback.print_exc()
            rows.append({"system": cfg["label"], "method": "topmg", "failed": repr(exc)[:80]})
        print(f"[{name}] topmg: {rows[-1]}", flush=True)
    if args.gpmg:
        phi = closed_loop_map(env, "lqr", tau=cfg["tau"])
        t = time.perf_counter()
        try:
            res = rl_roa.gpmg(
                phi, grid, goal_point=goal, true_fraction=truth.true_fraction, **cfg["gpmg"]
            )
            last = res.history[-1] if res.history else {}
            rows.append(
                {
                    "system": cfg["label"],
                    "method": "gpmg",
                    "paper": cfg["paper"]["gpmg"],
                    "seconds": time.perf_counter() - t,
                    "propagations": res.propagations,
                    "ratio_cells": last.get("roa_ratio"),
                    "fp_cells": last.get("false_positive"),
                }
            )
        except Exception as exc:  # report, keep benchmarking
            traceback.print_exc()
            rows.append({"system": cfg["label"], "method": "gpmg", "failed": repr(exc)[:80]})
        print(f"[{name}] gpmg: {rows[-1]}", flush=True)
    return rows


def markdown(rows: list[dict], args, seconds: float) -> str:
    lines = [
        "# Lyapunov baselines beside TopMG and GPMG (issue 6)",
        "",
        f"Run {dt.datetime.now().isoformat(timespec='minutes')} on {platform.node()} "
        f"({platform.processor() or platform.machine()}, torch threads "
        f"{torch.get_num_threads()}), rl-roa {rl_roa.__version__}, {seconds:.0f} s in all. "
        "`.venv/bin/python benchmarks/bench_baselines.py`.",
        "",
        "Pendulum-LQR: 2^14 cells (128 × 128), 4 samples per cell; Acrobot-LQR: 2^16 cells "
        "(16^4), 1 sample (the centre) per cell. τ = 1 s, RK4 dt = 0.01 s (one propagation). "
        "Ground truth: `rl_roa.envs.ground_truth_roa` on the same samples (cached; not "
        "counted). Ratio/FP `cells`: the cell mask (inner approximation); `samples`: the "
        "verified set {V ≤ c} at the samples. Propagations: integrator steps of the true "
        "system; L-LQR and L-SoS also evaluate the vector field (linearisation, Taylor fit; "
        "`field evals`), which is not an integrator step.",
        "",
        "| system | method | ratio (cells) | FP (cells) | ratio (samples) | FP (samples) | "
        "paper ratio | propagations | paper propagations | field evals | seconds | limited by |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = r.get("paper", (None, None))
        if "failed" in r:
            lines.append(
                f"| {r['system']} | {METHOD_LABEL[r['method']]} | failed: {r['failed']} | | | | "
                f"{fmt(paper[0], '.2f')} | {fmt_int(r.get('propagations'))} | "
                f"{paper[1] or '—'} | | | |"
            )
            continue
        lines.append(
            f"| {r['system']} | {METHOD_LABEL[r['method']]} | {fmt(r.get('ratio_cells'))} | "
            f"{fmt(r.get('fp_cells'), '.1e')} | {fmt(r.get('ratio_samples'))} | "
            f"{fmt(r.get('fp_samples'), '.1e')} | {fmt(paper[0], '.2f')} | "
            f"{fmt_int(r.get('propagations'))} | {paper[1] or '—'} | "
            f"{fmt_int(r.get('evaluations'))} | {fmt(r.get('seconds'), '.1f')} | "
            f"{r.get('limited_by', '—')} |"
        )
    lines += [
        "",
        "Notes:",
        "- L-LQR / L-SoS / L-NN use the true model, so zero FP is expected (paper, §V); a "
        "nonzero FP here would be a bug (the decrease is checked on the samples only).",
        "- `limited by`: whether the verified level was capped by the box X (`box`) or by the "
        "first sample where V does not decrease along the true τ-map (`decrease`).",
        "- L-LQR uses Q = I in the Lyapunov equation (the default); L-LQR (P = S) uses "
        "Q + KᵀRK, so that V is the LQR's cost-to-go xᵀSx.",
        "- GPMG here: 300 Sobol pairs, no refinement round (the paper: 1,200 pairs on Pend). "
        "TopMG: corners + centre, padding 1 cell on Pend, 0 on Acro.",
        "",
    ]
    return "\n".join(lines)


def richards_pendulum_llqr(n: int = 251) -> dict[str, float]:
    """The paper's L-LQR 0.70, re-derived in the setting of Richards et al.'s pendulum example.

    That setting differs from the Pend (LQR) row in the controller and the truth, not the
    pendulum: the LQR is designed on the zero-order-hold discretisation (dt = 0.01 s) of the
    linearisation in normalised units (state / (pi, 2 pi), torque / u_max) with Q = I, R = 1,
    so K = (1.47, 0.26) N m per (rad, rad/s) against the row's (1.98, 0.98); V is its DARE
    cost-to-go; the decrease is checked over one 0.01 s step of the saturated nonlinear loop
    (10 Euler sub-steps) on an n x n lattice of [-pi, pi] x [-2 pi, 2 pi], a ball of radius
    0.1 (normalised) exempt; the truth is the lattice states that end within 0.1 of the
    origin after 500 steps, leaving X allowed. Returns the ratios and false positives.
    """
    import scipy.linalg
    import scipy.signal

    g, m, ell, b, step_dt = 9.81, 0.15, 0.5, 0.1, 0.01
    inertia = m * ell**2
    u_max = g * m * ell * np.sin(np.deg2rad(60))
    norm = np.array([np.pi, 2 * np.pi])
    a = np.array([[0.0, 1.0], [g / ell, -b / inertia]])
    bb = np.array([[0.0], [1.0 / inertia]])
    a_n = np.diag(1 / norm) @ a @ np.diag(norm)
    b_n = np.diag(1 / norm) @ bb * u_max
    ad, bd, *_ = scipy.signal.cont2discrete((a_n, b_n, np.eye(2), np.zeros((2, 1))), step_dt)
    p = scipy.linalg.solve_discrete_are(ad, bd, np.eye(2), np.eye(1))
    k = np.linalg.solve(bd.T @ p @ bd + np.eye(1), bd.T @ p @ ad)

    def step(z: np.ndarray, inner: int = 10) -> np.ndarray:
        x, u = z * norm, np.clip(-z @ k.T, -1, 1)[:, 0] * u_max
        for _ in range(inner):
            acc = g / ell * np.sin(x[:, 0]) + (u - b * x[:, 1]) / inertia
            x = x + step_dt / inner * np.stack([x[:, 1], acc], axis=1)
        return x / norm

    axis = np.linspace(-1, 1, n)
    z = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    end = z
    for _ in range(500):
        end = step(end)
    roa = np.linalg.norm(end, axis=1) <= 0.1
    v = np.einsum("ni,ij,nj->n", z, p, z)
    exempt = np.linalg.norm(z, axis=1) <= 0.1
    out = {"K": (u_max * k / norm).ravel().tolist(), "truth_share": float(roa.mean())}
    for label, n_steps in (("one 0.01 s step", 1), ("1 s (100 steps)", 100)):
        y = z
        for _ in range(n_steps):
            y = step(y)
        good = (np.einsum("ni,ij,nj->n", y, p, y) < v) | exempt
        order = np.argsort(v)
        first = int(np.argmin(good[order])) if not np.all(good) else len(v)
        safe = v <= v[order[first - 1]]
        out[label] = float((safe & roa).sum() / roa.sum())
        out[label + " FP"] = float((safe & ~roa).mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS))
    variants = ["llqr", "llqr_s", "lsos", "lnn"]
    ap.add_argument("--methods", nargs="+", default=variants, choices=variants)
    ap.add_argument("--no-topmg", dest="topmg", action="store_false")
    ap.add_argument("--no-gpmg", dest="gpmg", action="store_false")
    ap.add_argument("--plots", default=None, help="folder for the estimate figures")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument(
        "--richards-llqr",
        action="store_true",
        help="only print the paper's L-LQR figure re-derived in Richards et al.'s setting",
    )
    args = ap.parse_args()
    if args.richards_llqr:
        print(richards_pendulum_llqr())
        return
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rows = []
    for name in args.systems:
        rows += run_system(name, SYSTEMS[name], args)
    text = markdown(rows, args, time.perf_counter() - t0)
    Path(args.out).write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
