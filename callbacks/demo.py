"""The SAC part of ``make demo``: a short training run with the RoA callback, then its report.

>>> from rl_roa.callbacks.demo import run_demo
>>> run_demo("demo_out", steps=3_000)   # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

from rl_roa.callbacks.training import TrainConfig, TrainResult, train_sac

__all__ = ["run_demo"]


def run_demo(
    out_dir: str | Path = "demo_out",
    steps: int = 8_000,
    *,
    roa_every: int = 2_000,
    seed: int = 0,
    env_id: str = "rl_roa/Pendulum-v0",
    verbose: int = 1,
) -> TrainResult:
    """Train SAC briefly on ``rl_roa/Pendulum-v0`` with the recorder and the RoA callback.

    About two minutes on two cores with the defaults (small networks, ``max_probe=128``).
    Prints the coverage at each evaluation, where the report is and how to open TensorBoard.

    Parameters
    ----------
    out_dir : str or Path, default "demo_out"
        The run goes to ``out_dir / "sac"``.
    steps : int, default 8_000
        SAC timesteps.
    roa_every : int, default 2_000
        Timesteps between RoA evaluations.
    seed : int, default 0
    env_id : str, default "rl_roa/Pendulum-v0"
    verbose : int, default 1

    Returns
    -------
    TrainResult
    """
    out = Path(out_dir)
    config = TrainConfig(
        env_id=env_id,
        total_timesteps=int(steps),
        roa_every=int(roa_every),
        seed=seed,
        out=str(out),
        exp_name="demo",
        reward="shaped" if env_id.startswith("rl_roa/") else None,
        termination_penalty=-100.0 if env_id.startswith("rl_roa/") else 0.0,
        net_arch=[64, 64],
        learning_starts=500,
        max_probe=128,
        verbose=verbose,
    )
    result = train_sac(config, run_dir=out / "sac")
    if verbose:
        cb = result.callback
        final = [h for h in cb.history if "error" not in h] if cb is not None else []
        if final:
            print(
                f"final certified coverage of the goal attractor: {final[-1]['coverage']:.3f} "
                f"({len(cb.history)} evaluations, {cb.failures} failures)"
            )
            if final[-1]["coverage"] == 0 and env_id == "rl_roa/Pendulum-v0":
                print(
                    "  (a run this short rarely learns to balance; the committed policy, trained "
                    "with train/policies/train_policy.py, certifies ~19 % of X: rl-roa analyze "
                    "--controller train/policies/pendulum_sac.zip --method topmg)"
                )
        print(f"SAC: {steps} steps in {result.seconds:.0f} s; policy: {result.model_path}")
        if result.report_path is not None:
            print(f"RoA report: {result.report_path}")
        print(f"TensorBoard: tensorboard --logdir {result.run_dir / 'tb'}")
    return result
