"""The SAC part of ``make demo``: SAC learns to hover a 1-D quadrotor while it is certified.

SAC trains on ``rl_roa/Quadrotor1D-v0`` (hover at z = 1 m) with the
:class:`~rl_roa.callbacks.TransitionRecorder` and the :class:`~rl_roa.callbacks.RoACallback`.
At each evaluation the callback closes the current deterministic policy with the env's
dynamics, fits a GP to short probe rollouts and certifies the region of attraction of the
hover attractor; a simulated ground truth scores that certificate. The coverage curve goes to
``coverage.png``, the scalars to TensorBoard, the report to ``report/``.

>>> from rl_roa.callbacks.demo import run_demo
>>> run_demo("runs/demo/sac")   # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from rl_roa.callbacks.roa_callback import RoACallback, simulated_ground_truth
from rl_roa.callbacks.training import make_recorded_env, seed_everything

__all__ = ["DemoResult", "plot_coverage", "run_demo"]

#: The demo's system: a double integrator with gravity. SAC learns its hover within the
#: demo's budget (the swing-up pendulums need several times more) and GPMG certifies a
#: hover from a few hundred probe rollouts (the paper's "Quad" row).
DEMO_ENV = "rl_roa/Quadrotor1D-v0"


class _GoalPull(gym.Wrapper):
    """Add ``-weight * sum(|x - goal| / halfwidth)`` to the reward (from ``info["state"]``).

    The env's shaped reward is quadratic, so flat near the goal: SAC's hover then settles
    where the goal box ends or just outside, which the ground truth rejects (it asks for the
    goal box itself). A term linear in the distance keeps pulling to the centre.
    """

    def __init__(self, env: gym.Env, weight: float) -> None:
        super().__init__(env)
        self.weight = float(weight)
        self.goal = env.unwrapped.goal

    def step(self, action):
        """Step; the reward gets the pull of the new state."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        d = self.goal.difference(np.asarray(info["state"], dtype=np.float64)[None])[0]
        reward = float(reward) - self.weight * float(np.sum(np.abs(d) / self.goal.halfwidth))
        return obs, reward, terminated, truncated, info


@dataclass
class DemoResult:
    """What :func:`run_demo` made."""

    model: object
    """The trained SB3 ``SAC`` model."""
    callback: RoACallback
    """Its :attr:`~RoACallback.history` holds one dict per evaluation."""
    run_dir: Path
    tensorboard_dir: Path
    """The SAC run's event folder (``tb/sac_1``); ``tensorboard --logdir`` its parent."""
    coverage_figure: Path
    """Certified coverage, true-RoA share and false positives against timesteps."""
    report_path: Path | None
    """The final verification report's ``index.html``."""
    seconds: float
    """Wall time of ``learn``, the evaluations included."""
    true_shares: list[float]
    """The simulated true-RoA share of X at each evaluation (empty without ground truth)."""


def run_demo(
    out_dir: str | Path = "runs/demo/sac",
    steps: int = 10_000,
    *,
    roa_every: int = 1_000,
    seed: int = 1,
    ground_truth: bool = True,
    net_arch: tuple[int, ...] = (64, 64),
    learning_rate: float = 1e-3,
    learning_starts: int = 500,
    max_probe: int = 256,
    goal_pull: float = 0.3,
    verbose: int = 1,
) -> DemoResult:
    """Train SAC on the 1-D quadrotor with the RoA callback; plot the coverage curve.

    Parameters
    ----------
    out_dir : str or Path, default "runs/demo/sac"
        Receives ``tb/`` (TensorBoard), ``roa/evaluations.npz``, ``report/``,
        ``coverage.png`` and ``model.zip``.
    steps : int, default 10_000
        SAC timesteps.
    roa_every : int, default 1_000
        Timesteps between RoA evaluations (``eval_every_timesteps``).
    seed : int, default 1
        Seeds random, numpy, torch, the env, SAC and the callback's probes. Runs are
        reproducible: the same seed gives the same curve (the callback does not perturb
        training's random stream).
    ground_truth : bool, default True
        Also simulate the true closed loop from every grid cell at each evaluation
        (``roa/roa_ratio``, ``roa/false_positive``, and the true share in the figure).
    net_arch : tuple of int, default (64, 64)
        Hidden layers of SAC's actor and critics.
    learning_rate : float, default 1e-3
        SAC's Adam step (SB3's default 3e-4 learns too slowly for a demo).
    learning_starts : int, default 500
        Uniform random steps before the first gradient step.
    max_probe : int, default 256
        Probe rollouts of the callback's GP per evaluation.
    goal_pull : float, default 0.3
        Weight of a reward term linear in the distance to the hover state, in goal-box
        half-widths (0: the env's shaped reward alone; see :class:`_GoalPull` and
        ``benchmarks/RESULTS.md`` §9 for the weights tried).
    verbose : int, default 1
        0 silent; 1 a line per evaluation and a summary.

    Returns
    -------
    DemoResult
    """
    import torch
    from stable_baselines3 import SAC

    if steps < 1 or roa_every < 1:
        raise ValueError(f"steps and roa_every must be >= 1, got {steps} and {roa_every}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # One thread: the GP, the grid and SAC's small nets gain nothing from more on two
    # shared cores, and OpenMP barriers stall there.
    torch.set_num_threads(1)
    seed_everything(seed)

    # The shaped reward (minus the squared distance to the hover state) and a penalty for
    # leaving X (crashing): without it, ending the episode early saves reward.
    env = make_recorded_env(DEMO_ENV, reward="shaped", termination_penalty=-100.0)
    if goal_pull:
        env = _GoalPull(env, goal_pull)
    env.reset(seed=seed)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=learning_rate,
        learning_starts=learning_starts,
        policy_kwargs={"net_arch": list(net_arch)},
        tensorboard_log=str(out / "tb"),
        seed=seed,
        device="cpu",
    )
    # The simulated truth of each evaluation, kept for the figure: the callback logs only
    # how the certificate compares with it (roa_ratio, false_positive).
    true_shares: list[float] = []
    simulate = simulated_ground_truth()

    def truth(phi, grid):
        found = simulate(phi, grid)
        true_shares.append(float(np.mean(found.true_fraction)))
        return found

    callback = RoACallback(
        eval_every_timesteps=roa_every,
        config={"max_probe": max_probe, "seed": seed},
        ground_truth=truth if ground_truth else None,
        log_path=out / "roa",
        report_dir=out / "report",
        verbose=verbose,
    )
    t0 = time.perf_counter()
    model.learn(steps, callback=callback, tb_log_name="sac")
    seconds = time.perf_counter() - t0
    env.close()
    model.save(out / "model.zip")

    figure = plot_coverage(callback.history, out / "coverage.png", true_shares=true_shares)

    runs = list((out / "tb").glob("sac_*"))
    tb_dir = max(runs, key=lambda p: p.stat().st_mtime) if runs else out / "tb"
    result = DemoResult(
        model, callback, out, tb_dir, figure, callback.report_path, seconds, true_shares
    )
    if verbose:
        _print_summary(result, steps)
    return result


def plot_coverage(
    history: list[dict], path: str | Path, *, true_shares: list[float] | None = None
) -> Path:
    """The demo's figure: certified coverage per evaluation against SAC's timesteps.

    Parameters
    ----------
    history : list of dict
        :attr:`RoACallback.history` (failed evaluations are skipped).
    path : str or Path
        PNG written.
    true_shares : list of float, optional
        The simulated true-RoA share of X at each evaluation, in order; with
        ``false_positive`` from the history it shows how much of the certificate is real.

    Returns
    -------
    Path
    """
    import matplotlib.pyplot as plt

    ok = [h for h in history if "error" not in h]
    steps = [int(h["timesteps"]) for h in ok]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(steps, [h["coverage"] for h in ok], "-o", ms=4, label="certified coverage (GPMG)")
    if true_shares is not None and len(true_shares) == len(history):
        shares = [t for t, h in zip(true_shares, history, strict=True) if "error" not in h]
        ax.plot(steps, shares, "--s", ms=3, label="true RoA share (simulated)")
    fp = [h.get("false_positive", np.nan) for h in ok]
    if np.any(np.isfinite(fp)):
        ax.plot(steps, fp, ":^", ms=3, label="certified but not reaching the goal")
    ax.set_xlabel("SAC timesteps")
    ax.set_ylabel("share of the state box X")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"{DEMO_ENV}: region of attraction of the hover", fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _print_summary(result: DemoResult, steps: int) -> None:
    """The coverage per evaluation, where everything is, and how to read the curve."""
    cb = result.callback
    print(f"\n== SAC on {DEMO_ENV}: {steps:,} steps in {result.seconds:.0f} s ==")
    print("  timesteps  coverage  true_share  roa_ratio  false_pos  analysis_s")
    shares = result.true_shares if len(result.true_shares) == len(cb.history) else None
    for i, h in enumerate(cb.history):
        if "error" in h:
            print(f"  {int(h['timesteps']):9,d}  failed: {h['error']}")
            continue
        true = np.nan if shares is None else shares[i]
        cells = [h["coverage"], true, h.get("roa_ratio", np.nan), h.get("false_positive", np.nan)]
        print(
            f"  {int(h['timesteps']):9,d}  "
            + "  ".join(f"{v:9.3f}" for v in cells)
            + f" {h.get('seconds', np.nan):9.1f}"
        )
    print(
        "  coverage    share of X = [0, 2] m x [-0.5, 1.5] m/s certified (GP map, 95 % pointwise\n"
        "              confidence) to reach an attractor at the hover: one inside the goal box\n"
        "              z = 1 +- 0.1 m, z_dot = 0 +- 0.1 m/s grown by max(2 cells, 15 % of X)\n"
        "  true_share  share of X whose simulated closed loop reaches and holds the goal box\n"
        "  roa_ratio   share of that true RoA certified; false_pos: share of X certified\n"
        "              but not in it\n"
        "  The coverage rises from 0 once SAC hovers near z = 1; the false positives fall as\n"
        "  its hover moves into the goal box itself."
    )
    print(f"coverage curve: {result.coverage_figure}")
    if result.report_path is not None:
        print(f"RoA report:     {result.report_path}")
    print(f"evaluations:    {result.run_dir / 'roa' / 'evaluations.npz'}")
    print(f"policy:         {result.run_dir / 'model.zip'}")
    print(f"TensorBoard:    tensorboard --logdir {result.tensorboard_dir.parent}")
