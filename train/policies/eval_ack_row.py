"""Score a candidate Ackermann policy on the ``ack-learned`` benchmark row (without installing it).

    python train/policies/eval_ack_row.py runs/ack_rest/log_ckpt/step50000.zip --methods topmg

Runs ``rl_roa.apps.benchmark.run_method`` on the ``ack-learned`` row with its controller replaced
by the given zip (same env, grid, ground truth, GPMG budget and escape rule) and prints one
JSON line per method. The row runs ``rl_roa/Ackermann-v1`` (since session 6), so candidates
must be policies of that env; used to pick the committed ``ackermann_park_sac.zip`` (and
earlier, on v0, ``ackermann_sac.zip``) among checkpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import torch


def main(argv: list[str] | None = None) -> None:
    """Parse the arguments and print the row's results for the candidate policy."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy")
    p.add_argument("--methods", default="topmg,gpmg")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gpmg", default=None, help="override the row's GPMG budget: S,R,P")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from rl_roa.apps.benchmark import ROWS, run_method

    row = next(r for r in ROWS if r.key == "ack-learned")
    row = dataclasses.replace(row, controller=args.policy)
    settings = row.settings
    if args.gpmg:
        samples, rounds, per_round = (int(n) for n in args.gpmg.split(","))
        settings = settings.replace(samples=samples, rounds=rounds, per_round=per_round)
    for method in args.methods.split(","):
        res = run_method(row, method, seed=args.seed, settings=settings)
        print(json.dumps({"policy": args.policy, **res}, default=str), flush=True)


if __name__ == "__main__":
    main()
