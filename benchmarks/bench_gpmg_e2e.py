"""GPMG end to end on the LQR pendulum: GP fit + confidence map + Morse graph + RoA.

Issue 4's target: 2-D, 2^16 cells, 1,000 pairs, under 10 s on the project's machine.
Run: ``.venv/bin/python benchmarks/bench_gpmg_e2e.py [--subdiv 16] [--pairs 1000]``.
"""

from __future__ import annotations

import argparse
import time

import torch
from rl_roa.envs.closed_loop import closed_loop_map, default_grid

from rl_roa import GPMap, analyze, rollout_pairs, sample_states
from rl_roa.gp import fit as fit_gp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subdiv", type=int, default=16)
    ap.add_argument("--pairs", type=int, default=1000)
    ap.add_argument("--max-fit-pairs", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    phi = closed_loop_map("rl_roa/Pendulum-v0", "lqr", tau=1.0)
    grid = default_grid("rl_roa/Pendulum-v0", subdiv=args.subdiv)
    pairs = rollout_pairs(phi, sample_states(grid, args.pairs, seed=0), grid)
    t = time.perf_counter()
    gp = fit_gp(pairs.X, pairs.Y, grid, seed=0, max_fit_pairs=args.max_fit_pairs)
    fit = time.perf_counter() - t
    res = analyze(GPMap(gp, 0.95, escaped=pairs.escaped), grid)
    stages = {"fit": fit, **res.seconds}
    print("| cells | pairs | " + " | ".join(stages) + " | total (s) | Morse sets | attractors |")
    print("|---" * (len(stages) + 5) + "|")
    print(
        f"| 2^{args.subdiv} | {pairs.n_pairs} | "
        + " | ".join(f"{v:.2f}" for v in stages.values())
        + f" | {sum(stages.values()):.2f} | {res.n_morse} | {len(res.attractors)} |"
    )


if __name__ == "__main__":
    main()
