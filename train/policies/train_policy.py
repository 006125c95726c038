"""Train a SAC policy for a "Learned" benchmark row, keeping the best checkpoint.

    python train/policies/train_policy.py --env rl_roa/Ackermann-v0 --steps 60000 \
        --seed 1 --shaping 10 --termination-penalty -100 --save train/policies/ackermann_sac.zip

``train/sac.py`` with the additions the harder systems need:

* ``--shaping K``: the env's sparse reward (0 in the goal, -1 outside) plus
  ``-K * sum(((x - goal) / (high - low))**2)`` (wrapped angles) computed from
  ``info["state"]``; ``K = 1`` is the env's own ``reward="shaped"``.
  Dims the goal leaves free (``rl_roa/Ackermann-v1``'s heading) are not shaped.
* ``--idle-penalty W``: ``-W`` on every step that stands still (speed action at or below the
  env's ``STANDSTILL_ACTION``, ``rl_roa/Ackermann-v1``) and ends outside the goal: a car that
  can park must not learn to park anywhere (``IdlePenalty``).
* ``--speed-penalty W [--speed-power P]``: ``-W * s**P`` with ``s = (a[0] + 1) / 2``
  (Ackermann: the speed share) on every step.
* ``--rest-penalty W [--rest-eps E]``: ``-W * sqrt(s)`` (or ``-W * log(1 + s / E)``) on
  steps taken from a state in the goal region: stopping there pays (``GoalRestPenalty``).
* ``--eval-every T``: every ``T`` timesteps the deterministic policy is scored on a small
  grid (``--eval-subdiv``): the share of X whose closed loop reaches and holds the goal
  (``ground_truth_roa``) times the TopMG ``roa_ratio`` of the goal attractor (zero when the
  policy's attractor misses the goal point, e.g. a mountain car pinned to the wall at full
  speed, or does not lie in the goal box grown as in the benchmark's ``goal_attractor``).
  The best-scoring checkpoint (ties: one that parks, for envs with a standstill band, then
  the larger share) is saved to ``--save``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import rl_roa.envs  # noqa: F401  (registers the rl_roa/... ids)
import torch
from rl_roa.callbacks.closed_loop import PolicyFunction
from rl_roa.callbacks.training import TerminationPenalty, seed_everything


class SpeedPenalty(gym.Wrapper):
    """Subtract ``weight * ((a[0] + 1) / 2) ** power`` from the reward: a cost on the first action.

    For ``rl_roa/Ackermann-v0`` ``a[0]`` is the normalised speed (-1 is standing still), so
    this teaches the car to stop in the goal instead of creeping around it.
    """

    def __init__(self, env: gym.Env, weight: float, power: float = 1.0) -> None:
        super().__init__(env)
        self.weight = float(weight)
        self.power = float(power)

    def step(self, action):
        """Step; the reward pays for the first action component."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        a0 = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        cost = self.weight * ((a0 + 1.0) / 2.0) ** self.power
        return obs, float(reward) - cost, terminated, truncated, info


class GoalRestPenalty(gym.Wrapper):
    """Charge the speed action of a step taken in the goal: ``weight * c(s)``, ``s = (a[0]+1)/2``.

    ``c(s) = sqrt(s)`` by default; with ``eps > 0``, ``c(s) = log(1 + s / eps)``.

    For ``rl_roa/Ackermann-v0`` ``a[0]`` is the normalised speed (-1: standing still). The
    sparse reward is 0 anywhere in the goal box, so creeping around inside it pays as much as
    stopping, and the closed loop has no rest point (no attractor at the goal). This cost,
    charged only when the state *before* the step lies in the goal region, makes stopping
    there strictly best without taxing the drive to the goal (a cost on the speed everywhere,
    ``SpeedPenalty``, did). Near ``a[0] = -1`` SAC's tanh squashing and entropy bonus push
    the mean action back from the bound with a constant force in the pre-tanh variable; the
    square root's pull fades there (the car kept creeping at about 0.3 m/s), while the log's
    pull in the pre-tanh variable stays about ``2 * weight`` until ``s`` is near ``eps``.
    """

    def __init__(self, env: gym.Env, weight: float, eps: float = 0.0) -> None:
        super().__init__(env)
        self.weight = float(weight)
        self.eps = float(eps)
        self.goal = env.unwrapped.goal

    def cost(self, s: float) -> float:
        """The cost of the speed share ``s`` in [0, 1]."""
        return float(np.log1p(s / self.eps)) if self.eps > 0 else float(np.sqrt(s))

    def step(self, action):
        """Step; the reward pays for the speed action when starting from the goal."""
        before = np.asarray(self.env.unwrapped.state, dtype=np.float64)
        in_goal = bool(self.goal.contains(before[None])[0])
        obs, reward, terminated, truncated, info = self.env.step(action)
        if in_goal:
            a0 = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
            reward = float(reward) - self.weight * self.cost((a0 + 1.0) / 2.0)
        return obs, reward, terminated, truncated, info


class IdlePenalty(gym.Wrapper):
    """Subtract ``weight`` on each step that stands still and ends outside the goal.

    For envs with a standstill band (``STANDSTILL_ACTION``, ``rl_roa/Ackermann-v1``): the
    sparse reward is -1 per step outside the goal whatever the car does, and with
    termination costly, stopping where it stands is a safe local optimum (SAC found it on
    both seeds of a scratch run without this cost, band at a[0] <= 0). Charging standstill
    outside the goal leaves parking in the goal the only rest that pays.
    """

    def __init__(self, env: gym.Env, weight: float) -> None:
        if not (np.isfinite(weight) and weight >= 0):
            raise ValueError(f"weight must be finite and >= 0, got {weight!r}")
        super().__init__(env)
        band = getattr(env.unwrapped, "STANDSTILL_ACTION", None)
        if band is None:
            raise ValueError(
                f"{env.unwrapped.spec.id if env.unwrapped.spec else env.unwrapped!r} has no "
                "standstill band (STANDSTILL_ACTION); --idle-penalty needs one "
                "(rl_roa/Ackermann-v1)"
            )
        self.weight = float(weight)
        self.band = float(band)

    def step(self, action):
        """Step; standing still outside the goal costs ``weight``."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        a0 = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        if a0 <= self.band and not info["in_goal"]:
            reward = float(reward) - self.weight
        return obs, reward, terminated, truncated, info


class GoalShaping(gym.Wrapper):
    """Add ``-scale * sum(((x - goal) / (high - low))**2)`` to the reward (from info["state"]).

    Dims the goal box covers whole (a free heading) get no term: they have no target.
    """

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        system = env.unwrapped
        self.scale = float(scale)
        self.goal = system.goal
        self.width = np.where(
            self.goal.free, np.inf, system.state_space.high - system.state_space.low
        )

    def step(self, action):
        """Step; the reward gets the shaping term of the new state."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        d = self.goal.difference(np.asarray(info["state"], dtype=np.float64)[None])[0]
        extra = -self.scale * float(np.sum((d / self.width) ** 2))
        if np.isfinite(extra):
            reward = float(reward) + extra
        return obs, reward, terminated, truncated, info


def score(model, env_id: str, subdiv: int) -> dict[str, float]:
    """True-RoA share of X and the TopMG roa_ratio of the deterministic policy."""
    from rl_roa.envs.closed_loop import closed_loop_map, default_grid, resolve_system
    from rl_roa.envs.ground_truth import ground_truth_roa

    from rl_roa import TrueMap, analyze
    from rl_roa.goal import goal_attractor
    from rl_roa.roa import roa_ratio

    system = resolve_system(env_id)
    controller = PolicyFunction(model.policy, system)
    grid = default_grid(env_id, subdiv=subdiv)
    truth = ground_truth_roa(env_id, controller, grid, use_cache=False, progress=False)
    phi = closed_loop_map(env_id, controller)
    res = analyze(TrueMap(phi, padding=1.0), grid, show_progress=False)
    node = goal_attractor(res, system.goal.center, system.goal.halfwidth)
    est = res.labels == node if node is not None else np.zeros(grid.n_cells, bool)
    share = float(truth.true_fraction.mean())
    ratio = float(roa_ratio(est, truth.true_fraction)) if share > 0 else 0.0
    # Where the closed loop started at the goal point comes to rest (scaled by X's extent).
    x = np.asarray(system.goal.center, dtype=np.float64)[None]
    for _ in range(int(round(30.0 / system.dt))):
        x = system.step_batch(x, controller(x))
    rest = float(
        np.max(
            np.abs(system.goal.difference(x)[0]) / grid.period, where=~system.goal.free, initial=0.0
        )
    )
    # Largest first action (normalised) after 30 s from the corners and centre of the goal box.
    corners = np.array(np.meshgrid(*[(-1.0, 0.0, 1.0)] * grid.ndim)).reshape(grid.ndim, -1).T
    x = system.goal.center + corners * system.goal.halfwidth
    for _ in range(int(round(30.0 / system.dt))):
        x = system.step_batch(x, controller(x))
    a_rest = float(np.max(controller(x)[:, 0]))
    # A car with a standstill band (Ackermann-v1) parks there, or its goal has no rest point.
    band = getattr(system, "STANDSTILL_ACTION", None)
    parks = band is None or a_rest <= band
    return {
        "share": share,
        "topmg_ratio": ratio,
        "rest": rest,
        "rest_a0": a_rest,
        "parks": bool(parks),
        "score": share * min(ratio, 1.0),
    }


def main(argv: list[str] | None = None) -> None:
    """Parse the arguments, train, keep the best checkpoint."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True)
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--shaping", type=float, default=1.0)
    p.add_argument("--termination-penalty", type=float, default=0.0)
    p.add_argument(
        "--idle-penalty",
        type=float,
        default=0.0,
        help="cost per step standing still outside the goal (rl_roa/Ackermann-v1)",
    )
    p.add_argument(
        "--speed-penalty", type=float, default=0.0, help="cost on a[0] (Ackermann: speed)"
    )
    p.add_argument("--speed-power", type=float, default=1.0, help="exponent of --speed-penalty")
    p.add_argument(
        "--rest-penalty",
        type=float,
        default=0.0,
        help="cost on sqrt of the speed action in the goal (Ackermann: stop there)",
    )
    p.add_argument(
        "--rest-eps",
        type=float,
        default=0.0,
        help="with --rest-penalty: cost log(1 + s/eps) instead of sqrt(s), s = speed share",
    )
    p.add_argument("--net-arch", default="64,64")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--learning-starts", type=int, default=1_000)
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--eval-subdiv", type=int, default=8)
    p.add_argument(
        "--rest-tol",
        type=float,
        default=None,
        help="score 0 unless the loop from the goal point rests within this share of X",
    )
    p.add_argument("--init", default=None, help="continue training this saved SAC model")
    p.add_argument("--save", required=True)
    p.add_argument("--checkpoints", default=None, help="folder for every evaluated checkpoint")
    p.add_argument("--log", default=None, help="JSON log of the evaluations")
    args = p.parse_args(argv)

    torch.set_num_threads(1)
    seed_everything(args.seed)

    def make() -> gym.Env:
        env = gym.make(args.env, reward="sparse")
        if args.shaping:
            env = GoalShaping(env, args.shaping)
        if args.idle_penalty:
            env = IdlePenalty(env, args.idle_penalty)
        if args.speed_penalty:
            env = SpeedPenalty(env, args.speed_penalty, args.speed_power)
        if args.rest_penalty:
            env = GoalRestPenalty(env, args.rest_penalty, args.rest_eps)
        if args.termination_penalty:
            env = TerminationPenalty(env, args.termination_penalty)
        return env

    env = make_vec_env(make, n_envs=1, seed=args.seed)
    if args.init:
        model = SAC.load(args.init, env=env, device="cpu")
    else:
        model = SAC(
            "MlpPolicy",
            env,
            gamma=args.gamma,
            learning_starts=args.learning_starts,
            policy_kwargs={"net_arch": [int(n) for n in args.net_arch.split(",") if n]},
            seed=args.seed,
            device="cpu",
        )
    history: list[dict] = []
    best = {"score": -1.0, "parks": False, "share": -1.0}
    t0 = time.perf_counter()

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args.eval_every == 0:
                s = score(self.model, args.env, args.eval_subdiv)
                if args.rest_tol is not None and s["rest"] > args.rest_tol:
                    s["score"] = 0.0
                s.update(step=self.num_timesteps, seconds=round(time.perf_counter() - t0, 1))
                history.append(s)
                print(json.dumps(s), flush=True)
                if args.checkpoints:
                    Path(args.checkpoints).mkdir(parents=True, exist_ok=True)
                    self.model.save(Path(args.checkpoints) / f"step{self.num_timesteps}.zip")
                # Ties (score 0: TopMG finds no goal attractor on the small grid) go to a
                # checkpoint that parks, then to the larger true-RoA share.
                key = ("score", "parks", "share")
                if tuple(s[k] for k in key) > tuple(best[k] for k in key):
                    best.update(s)
                    self.model.save(args.save)
            return True

    model.learn(args.steps, callback=Eval())
    print(json.dumps({"best": best, "wall_seconds": round(time.perf_counter() - t0, 1)}))
    if args.log:
        Path(args.log).write_text(json.dumps({"args": vars(args), "history": history}, indent=1))


if __name__ == "__main__":
    main()
