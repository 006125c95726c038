"""RoACallback overhead with and without ``background=True``, in the same process.

    python benchmarks/bench_callback_background.py --steps 10000 --eval-freq 2500

Trains SAC on rl_roa/Pendulum-v0 three times from the same seed: without the callback, with
it synchronous (defaults), and with ``background=True``; reports wall and CPU time, the time
the training loop spent inside the callback, and the overheads. Writes
benchmarks/results_callback_background.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import warnings
from pathlib import Path

import torch
from bench_callback import TimedRoACallback, train

HERE = Path(__file__).resolve().parent


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--eval-freq", type=int, default=2_500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--net-arch", type=str, default="256,256")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=HERE / "results_callback_background.md")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    arch = [int(n) for n in args.net_arch.split(",")]

    load0 = os.getloadavg()[0]
    runs = []
    for label, background in (
        ("without callback", None),
        ("synchronous", False),
        ("background", True),
    ):
        cb = (
            None
            if background is None
            else TimedRoACallback(eval_freq=args.eval_freq, background=background)
        )
        # No termination penalty and denormals kept: the configuration its committed
        # results were measured in (bench_callback.py has since moved to both).
        _, wall, cpu = train(args.steps, args.seed, arch, cb, penalty=0.0)
        inside = 0.0 if cb is None else cb.inside
        analyses = 0.0 if cb is None else sum(h.get("seconds", 0.0) for h in cb.history)
        evals = 0 if cb is None else len(cb.history)
        superseded = 0 if cb is None else cb.superseded
        runs.append((label, wall, cpu, inside, analyses, evals, superseded))
        print(
            f"{label:17s} wall {wall:7.1f} s  CPU {cpu:7.1f} s  inside {inside:5.1f} s  "
            f"analyses {analyses:5.1f} s  evaluations {evals}  superseded {superseded}"
        )
    load1 = os.getloadavg()[0]
    plain = runs[0][1]

    lines = [
        "# RoACallback overhead, synchronous vs `background=True` (rl_roa/Pendulum-v0, SAC)",
        "",
        f"Machine: {platform.machine()}, 2 cores shared with other jobs, torch threads "
        f"{args.threads}; load average {load0:.1f} at the start, {load1:.1f} at the end.",
        f"Command: `python benchmarks/bench_callback_background.py --steps {args.steps} "
        f"--eval-freq {args.eval_freq} --net-arch {args.net_arch}`",
        "",
        "| run | wall (s) | CPU (s) | loop inside the callback (s) | analyses (s) | "
        "evaluations | superseded | overhead, wall | overhead, inside / rest |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, wall, cpu, inside, analyses, evals, superseded in runs:
        over = "" if label.startswith("without") else f"{(wall - plain) / plain:+.1%}"
        share = "" if label.startswith("without") else f"{inside / (wall - inside):+.1%}"
        lines.append(
            f"| {label} | {wall:.1f} | {cpu:.1f} | {inside:.1f} | {analyses:.1f} | {evals} | "
            f"{superseded} | {over} | {share} |"
        )
    lines += [
        "",
        "*Loop inside the callback*: wall time the training loop spent in the callback's "
        "hooks (with `background=True`: taking the CPU snapshot, logging the results that "
        "arrived, and waiting for the last analysis at the end). *Analyses*: wall time of the "
        "analyses themselves (in the worker thread when in the background). Target: < 3 % "
        "with `background=True`.",
    ]
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
