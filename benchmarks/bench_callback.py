"""Overhead of RoACallback on SAC training, with vs without, in the same process.

    python benchmarks/bench_callback.py --steps 20000 --eval-freq 5000

Trains SAC on rl_roa/Pendulum-v0 (shaped reward, termination penalty -100) twice from the
same seed (without the callback, then with it at default settings except eval_freq),
reports the wall times and the overhead (with - without) / without, then compares the data
sources of the fit ("probe", "recorded", "both") on the final policy by the GP's hold-out
RMSE. Writes benchmarks/results_callback.md.
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import rl_roa.envs  # noqa: F401
import torch
from rl_roa.callbacks import RoACallback, TransitionRecorder
from rl_roa.callbacks.training import TerminationPenalty, seed_everything
from stable_baselines3 import SAC

HERE = Path(__file__).resolve().parent


class TimedRoACallback(RoACallback):
    """RoACallback that measures the wall time spent inside its own hooks."""

    inside = 0.0

    def _on_step(self) -> bool:
        t = time.perf_counter()
        try:
            return super()._on_step()
        finally:
            self.inside += time.perf_counter() - t

    def _on_training_end(self) -> None:
        t = time.perf_counter()
        try:
            super()._on_training_end()
        finally:
            self.inside += time.perf_counter() - t


def flush_denormals() -> bool:
    """Flush float32 denormals to zero for the runs; ``True`` when the CPU supports it.

    SAC's float32 updates on this pendulum meet denormal numbers, which x86 handles slowly
    (3,000 steps: 52-53 s kept, 37 s flushed). With them kept, one 20k pair of runs differed
    by +14 % with 3.9 s spent in the callback, and a profiled 3k pair showed the same kernels
    6-7 % slower in the run with the callback (cause not understood). Flushed, the gap was
    the time inside the callback. The flush (FTZ/DAZ) also applies to the analysis's float64
    work, so the figure is the callback's cost in that floating-point mode.
    """
    return bool(torch.set_flush_denormal(True))


def train(
    steps: int,
    seed: int,
    net_arch: list[int],
    callback: RoACallback | None,
    penalty: float = -100.0,
):
    seed_everything(seed)
    env = gym.make("rl_roa/Pendulum-v0", reward="shaped")
    if penalty:
        # Without it SAC learns to spin the pendulum out of X (ending the episode is cheaper
        # than staying outside the goal), and the callback then analyses a policy whose
        # probe rollouts mostly leave X: cheap analyses, an overhead figure that flatters.
        env = TerminationPenalty(env, penalty)
    env = TransitionRecorder(env)
    model = SAC("MlpPolicy", env, policy_kwargs={"net_arch": net_arch}, seed=seed, verbose=0)
    t, c = time.perf_counter(), time.process_time()
    model.learn(steps, callback=callback)
    return model, time.perf_counter() - t, time.process_time() - c


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--eval-freq", type=int, default=5_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--net-arch", type=str, default="256,256")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--termination-penalty", type=float, default=-100.0)
    p.add_argument(
        "--keep-denormals",
        action="store_true",
        help="do not flush denormal floats to zero (torch's default)",
    )
    p.add_argument("--out", type=Path, default=HERE / "results_callback.md")
    p.add_argument("--log-path", type=Path, default=None, help="callback log_path (report)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    flushed = not args.keep_denormals and flush_denormals()
    warnings.simplefilter("ignore")
    arch = [int(n) for n in args.net_arch.split(",")]

    _, t_plain, c_plain = train(args.steps, args.seed, arch, None, args.termination_penalty)
    print(f"without callback: {t_plain:.1f} s wall, {c_plain:.1f} s CPU")
    cb = TimedRoACallback(eval_freq=args.eval_freq, log_path=args.log_path)
    model, t_cb, c_cb = train(args.steps, args.seed, arch, cb, args.termination_penalty)
    overhead = (t_cb - t_plain) / t_plain
    overhead_cpu = (c_cb - c_plain) / c_plain
    # Within the same run: time inside the callback against the rest of that run. Robust to
    # the load of other jobs drifting between the two runs.
    overhead_inside = cb.inside / (t_cb - cb.inside)
    analysis = sum(h.get("seconds", 0.0) for h in cb.history)
    print(
        f"with callback:    {t_cb:.1f} s wall, {c_cb:.1f} s CPU ({len(cb.history)} evaluations, "
        f"{analysis:.1f} s in analyses, {cb.inside:.1f} s inside the callback)"
    )
    print(
        f"overhead: wall {overhead:+.1%}, CPU {overhead_cpu:+.1%}, "
        f"inside/rest {overhead_inside:+.1%}"
    )

    rows = []
    for source in ("probe", "recorded", "both"):
        cb.config = cb.config.replace(source=source)
        e = cb.analyze_policy()
        rows.append((source, e))
        print(
            f"source={source:8s} pairs={e['pairs']:4d} rmse={e.get('gp_rmse', np.nan):.4f} "
            f"coverage={e['coverage']:.3f} seconds={e['seconds']:.1f}"
        )

    lines = [
        "# RoACallback overhead on SAC (rl_roa/Pendulum-v0)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, torch threads {args.threads}, "
        "2 cores shared with other jobs (wall times are noisy).",
        f"Command: `python benchmarks/bench_callback.py --steps {args.steps} "
        f"--eval-freq {args.eval_freq} --net-arch {args.net_arch} "
        f"--termination-penalty {args.termination_penalty:g}"
        f"{'' if flushed else ' --keep-denormals'}` (shaped reward; denormals "
        f"{'flushed to zero' if flushed else 'kept'})",
        "",
        "| run | steps | evaluations | wall (s) | CPU (s) | inside the callback (s) |",
        "|---|---|---|---|---|---|",
        f"| SAC without callback | {args.steps} | 0 | {t_plain:.1f} | {c_plain:.1f} | 0 |",
        f"| SAC with RoACallback (defaults, eval_freq={args.eval_freq}) | {args.steps} | "
        f"{len(cb.history)} | {t_cb:.1f} | {c_cb:.1f} | {cb.inside:.1f} |",
        "",
        f"- Overhead, wall (with - without) / without: **{overhead:+.1%}** (target < 10 %)",
        f"- Overhead, process CPU time: **{overhead_cpu:+.1%}**",
        f"- Overhead within the same run, time inside the callback / rest of the run: "
        f"**{overhead_inside:+.1%}** (analyses {analysis:.1f} s; the rest is figures, the "
        "report and logging)",
        "",
        "The wall-clock difference between two runs is at the mercy of the other jobs on the "
        "machine; the within-run share is the robust figure.",
        "",
        "Per evaluation: "
        + ", ".join(
            f"{h['timesteps']}: {h.get('seconds', float('nan')):.1f} s, coverage "
            f"{h.get('coverage', float('nan')):.3f}"
            for h in cb.history
        ),
        "",
        "## Data source of the fit, on the final policy",
        "",
        "Hold-out RMSE is on 32 fixed probe pairs of the current deterministic policy.",
        "",
        "| source | pairs | GP hold-out RMSE | coverage | morse nodes | seconds |",
        "|---|---|---|---|---|---|",
    ]
    for source, e in rows:
        lines.append(
            f"| {source} | {e['pairs']} | {e.get('gp_rmse', float('nan')):.4f} | "
            f"{e['coverage']:.3f} | {e['morse_nodes']} | {e['seconds']:.1f} |"
        )
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
