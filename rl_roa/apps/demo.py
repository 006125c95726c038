"""The main job (``make demo``): analyse two systems, then train a small SAC with the callback.

1. A closed-form bistable system (two attractors and a saddle) with its exact time-τ map.
2. The damped pendulum under a saturated LQR controller: TopMG (true dynamics) on 2^14
   cells, then GPMG from short rollouts with counterexample checks and a final audit, both
   against the simulated ground truth (``--gpmg-rounds 25``: the benchmark row's setting).
3. SAC learning to hover ``rl_roa/Quadrotor1D-v0`` with the recorder and
   :class:`RoACallback` (:mod:`rl_roa.callbacks.demo`): the certified coverage of the hover
   rises from 0 as the policy learns; ``roa/*`` in TensorBoard, a coverage curve, a report.

Sits on top of the engine like the CLI (it imports the envs and callbacks).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rl_roa import Grid, analyze
from rl_roa.report import plot_morse_graph, plot_roa


def _bistable(x: np.ndarray, tau: float = 1.5, n: int = 30) -> np.ndarray:
    h = tau / n
    for _ in range(n):

        def f(s):
            return np.stack([s[:, 0] - s[:, 0] ** 3, -s[:, 1]], axis=1)

        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _print_result(name: str, result, goal_node=None, truth=None) -> None:
    print(
        f"\n== {name}: {result.grid.n_cells:,} cells, {result.n_morse} Morse sets, "
        f"{len(result.attractors)} attractors =="
    )
    for n, d in result.morse_graph.nodes(data=True):
        succ = sorted(result.morse_graph.successors(n))
        kind = "attractor" if d["attractor"] else "         "
        cov = f"RoA {result.coverage(n):6.1%}" if d["attractor"] else ""
        box = ", ".join(
            f"[{lo:.2f}, {hi:.2f}]" for lo, hi in zip(d["lower"], d["upper"], strict=True)
        )
        print(f"  node {n:2d} {kind} {d['size']:5d} cells  box {box}  -> {succ} {cov}")
    print(
        f"  undecided {result.undecided():.1%} of X; stages "
        + ", ".join(f"{k} {v:.2f}s" for k, v in result.seconds.items())
    )
    if truth is not None and goal_node is not None:
        cmp = result.compare(goal_node, truth)
        print(
            f"  goal attractor {goal_node}: roa_ratio {cmp['roa_ratio']:.3f}, "
            f"false positives {cmp['false_positive']:.2%} of X"
        )


def analyse_examples(out: Path, gpmg_rounds: int = 4) -> None:
    """Steps 1 and 2: the bistable system and the LQR pendulum (TopMG and GPMG).

    ``gpmg_rounds`` refinement rounds of 6 rollouts each after 200 initial ones; the
    benchmark row's 25 take several minutes on two shared cores, 4 about a minute.
    """
    from rl_roa.envs.closed_loop import closed_loop_map, default_grid
    from rl_roa.envs.ground_truth import ground_truth_roa
    from rl_roa.goal import goal_attractor
    from rl_roa.refine import gpmg

    res = analyze(_bistable, Grid([-2, -2], [2, 2], (64, 64)))
    _print_result("bistable x' = x - x^3, y' = -y", res)
    plot_roa(res, out / "bistable_roa.png", names=["x", "y"]).clf()

    env_id = "rl_roa/Pendulum-v0"
    grid = default_grid(env_id, subdiv=14)
    truth = ground_truth_roa(env_id, "lqr", grid, progress=True)
    phi = closed_loop_map(env_id, "lqr", tau=1.0)
    res = analyze(phi, grid, padding=1.0, show_progress=True)
    goal = goal_attractor(res, [0.0, 0.0], phi.system.goal.halfwidth)
    _print_result(
        f"pendulum, saturated LQR, TopMG ({phi.propagations:,} propagations)",
        res,
        goal,
        truth.true_fraction,
    )
    plot_roa(res, out / "pendulum_topmg_roa.png", names=["theta", "theta_dot"]).clf()

    phi = closed_loop_map(env_id, "lqr", tau=1.0)
    t = time.perf_counter()
    # The benchmark row's setting: each round tests the certificate on the true map
    # (counterexamples become data), and the final certificate is audited.
    run = gpmg(
        phi,
        grid,
        samples=200,
        rounds=gpmg_rounds,
        per_round=6,
        checks=4,
        audit=40,
        calibrate=False,
        goal_point=[0.0, 0.0],
        goal_halfwidth=phi.system.goal.halfwidth,
        seed=0,
        true_fraction=truth.true_fraction,
        show_progress=True,
    )
    _print_result(
        f"pendulum, saturated LQR, GPMG ({run.propagations:,} propagations, "
        f"{time.perf_counter() - t:.1f}s)",
        run.analysis,
        run.goal,
        truth.true_fraction,
    )
    if run.audit is not None:
        print(
            f"  audit: {run.audit.failed} of {run.audit.checked} trajectories from the "
            f"certified RoA missed the goal's Morse set; at least "
            f"{run.audit.precision_bound(0.95):.1%} of it reaches (95 % confidence)"
        )
    plot_roa(run.analysis, out / "pendulum_gpmg_roa.png", names=["theta", "theta_dot"]).clf()
    plot_morse_graph(run.analysis, out / "pendulum_gpmg_morse_graph.png").clf()
    print(f"\nfigures in {out}/")


def main(argv: list[str] | None = None) -> int:
    """Run the demo; ``--no-sac`` skips the training part, ``--sac-only`` the rest."""
    parser = argparse.ArgumentParser(
        prog="python -m rl_roa.apps.demo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    parser.add_argument("--sac-steps", type=int, default=10_000, help="SAC timesteps")
    parser.add_argument(
        "--roa-every", type=int, default=1_000, help="timesteps between RoA evaluations"
    )
    parser.add_argument("--seed", type=int, default=1, help="seed of the SAC run")
    parser.add_argument(
        "--gpmg-rounds", type=int, default=4, help="refinement rounds of the pendulum's GPMG"
    )
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--no-sac", action="store_true", help="skip the SAC run")
    group.add_argument("--sac-only", action="store_true", help="only the SAC run")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not args.sac_only:
        analyse_examples(out, gpmg_rounds=args.gpmg_rounds)
    if not args.no_sac:
        from rl_roa.callbacks.demo import run_demo

        run_demo(out / "sac", steps=args.sac_steps, roa_every=args.roa_every, seed=args.seed)
    print(f"\ndemo done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
