"""Why no Ackermann controller passes the v0 (pose-goal) goal rule: TopMG on ideal stoppers.

    python train/policies/ack_rest_check.py

Runs TopMG (the row's true map: 2^15 cells, tau = 1 s, padding 1 cell, conservative escape)
on closed loops built to come to rest at the goal and prints, for each, the true-RoA share,
the attractor through the goal point and whether ``goal_attractor`` accepts it (the
attractor must lie in the goal box grown by max(2 cells, 15 % of X): |x|, |y| <= 3.5,
|theta| <= 1.19). Controllers:

* ``sac+stop``: the committed ``ackermann_sac.zip`` with its speed set to 0 in the goal box;
* ``corke``: Corke's pose controller, gains (1, 5, -2) (V = rho, continuous, V -> 0 at
  the goal);
* ``oracle``: the same capped at 2 m/s and exactly at rest (V = 0) in the goal box, with
  and without the 1-cell padding.

Every one of them has a single attractor through the goal that spans all headings (the
car that overshoots its rest set can only come back on a loop); see
``train/policies/README.md`` ("Ackermann: the goal rule").
"""

from __future__ import annotations

import numpy as np
import rl_roa.envs  # noqa: F401
import torch
from rl_roa.callbacks.policy import policy_controller
from rl_roa.envs.closed_loop import closed_loop_map, default_grid, resolve_system
from rl_roa.envs.controllers import CorkePoseController
from rl_roa.envs.ground_truth import ground_truth_roa

from rl_roa import TrueMap, analyze
from rl_roa.goal import goal_attractor
from rl_roa.roa import roa_ratio

ENV = "rl_roa/Ackermann-v0"
POLICY = "train/policies/ackermann_sac.zip"


def controllers(system):
    """The closed loops to test, by name."""
    sac = policy_controller(POLICY, ENV)
    corke = CorkePoseController(system, (1.0, 5.0, -2.0))

    def sac_stop(x):
        a = np.array(sac(x), dtype=np.float64)
        a[system.goal.contains(x), 0] = -1.0
        return a

    def corke_full(x):
        return system.normalised_action(corke.physical(np.asarray(x, dtype=np.float64)))

    def oracle(x):
        x = np.asarray(x, dtype=np.float64)
        u = corke.physical(x)
        u[:, 0] = np.minimum(u[:, 0], 2.0)
        u[system.goal.contains(x), 0] = 0.0
        return system.normalised_action(u)

    return {
        "sac+stop": (sac_stop, 1.0),
        "corke": (corke_full, 1.0),
        "oracle": (oracle, 1.0),
        "oracle, no padding": (oracle, 0.0),
    }


def main() -> None:
    """Print one line per closed loop."""
    torch.set_num_threads(1)
    system = resolve_system(ENV)
    grid = default_grid(ENV, subdiv=15)
    goal, hw = system.goal.center, system.goal.halfwidth
    for name, (ctl, padding) in controllers(system).items():
        # use_cache=False: the cache key probes 256 states of X, none of them in the goal box,
        # so "sac+stop" would be served the plain policy's ground truth.
        truth = ground_truth_roa(ENV, ctl, grid, progress=False, use_cache=False)
        res = analyze(
            TrueMap(closed_loop_map(ENV, ctl), padding=padding), grid, show_progress=False
        )
        node = goal_attractor(res, goal)  # through the goal point, no box test
        ok = goal_attractor(res, goal, hw) is not None
        share = float(truth.true_fraction.mean())
        if node is None:
            print(f"{name}: share {share:.3f}, {len(res.attractors)} attractors, none at the goal")
            continue
        d = res.morse_graph.nodes[node]
        est = res.labels == node
        print(
            f"{name}: share {share:.3f}, attractor of {d['size']} cells, box "
            f"{np.round(d['lower'], 2).tolist()} .. {np.round(d['upper'], 2).tolist()}, "
            f"goal rule {'accepts' if ok else 'rejects'} it (ratio if accepted "
            f"{roa_ratio(est, truth.true_fraction):.3f})"
        )


if __name__ == "__main__":
    main()
