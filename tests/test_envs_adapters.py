"""Adapters for Gymnasium's own Pendulum-v1 and MountainCarContinuous-v0."""

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from rl_roa.envs import adapter_for, closed_loop_map
from rl_roa.envs.adapters import ObservationPolicy, StateAccessWrapper

STOCK = ["Pendulum-v1", "MountainCarContinuous-v0"]


@pytest.mark.parametrize("env_id", STOCK)
def test_check_env_on_state_access_wrapper(env_id):
    env = StateAccessWrapper(gym.make(env_id).unwrapped)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # check_env warns that the env is wrapped
        check_env(env, skip_render_check=True)  # stock rendering needs pygame
    obs, info = env.reset(seed=0, options={"state": [0.2, 0.01]})
    np.testing.assert_allclose(info["state"], [0.2, 0.01], atol=1e-7)
    assert env.observation_space.contains(obs)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["state"].shape == (2,)


@pytest.mark.parametrize("env_id", STOCK)
def test_batched_dynamics_equal_stock_step(env_id):
    env = gym.make(env_id)
    ad = adapter_for(env)
    rng = np.random.default_rng(0)
    low, high = ad.state_space.low, ad.state_space.high
    xs = rng.uniform(low, high, size=(40, 2))
    acts = rng.uniform(-1.3, 1.3, size=(40, 1)) * ad.action_space.high
    acts = acts.astype(np.float32)
    env.reset(seed=0)
    for x, a in zip(xs, acts, strict=True):
        # several steps so the float32 state of the stock car is exercised too
        ad.set_state(env, x)
        cur = ad.get_state(env)[None]
        if env_id.startswith("Mountain"):
            cur = np.asarray(env.unwrapped.state)[None]
        for _ in range(3):
            env.step(a)
            cur = ad.step_batch(cur, a[None])
            np.testing.assert_allclose(ad.get_state(env), ad.wrap(cur)[0], rtol=0, atol=1e-12)


def test_pendulum_adapter_state_and_observation():
    env = gym.make("Pendulum-v1")
    ad = adapter_for(env)
    obs, _ = env.reset(seed=3)
    x = ad.get_state(env)
    np.testing.assert_allclose(ad.obs_from_state(x[None])[0], obs, atol=1e-6)
    ad.set_state(env, [3.0, 1.0])
    obs, *_ = env.step(np.zeros(1, dtype=np.float32))
    np.testing.assert_allclose(ad.obs_from_state(ad.get_state(env)[None])[0], obs, atol=1e-6)
    with pytest.raises(ValueError, match="outside"):
        ad.set_state(env, [0.0, 9.0])
    with pytest.raises(ValueError, match="shape"):
        ad.set_state(env, [0.0])
    with pytest.raises(ValueError, match="no state adapter"):
        adapter_for("CartPole-v1")


def test_wrapper_rejects_nan_action():
    env = adapter_for("Pendulum-v1").wrap_env(gym.make("Pendulum-v1"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))


def test_observation_policy_closed_loop_on_stock_pendulum():
    ad = adapter_for("Pendulum-v1")

    def policy(obs):  # a hand-made "trained" policy: PD on the upright
        th = np.arctan2(obs[:, 1], obs[:, 0])
        return np.clip(-10 * th - 2 * obs[:, 2], -2, 2)[:, None]

    phi = closed_loop_map(ad, ObservationPolicy(policy, ad), tau=5.0)
    y = phi(np.array([[0.3, 0.0], [-0.3, 0.5]]))
    assert ad.goal.contains(y).all()
    assert phi.propagations == 2 * 100  # 0.05 s a stock step
    assert closed_loop_map("Pendulum-v1", ObservationPolicy(policy, ad), tau=1.0).system.dt == 0.05


@pytest.mark.parametrize("offset", [0.05, 0.2, 0.4])
def test_stock_lqr_leaves_saturated_centres_that_never_reach_the_goal(offset):
    # Why issue 10's Pendulum-v1 row is capped (results_model_source.md): where the clipped
    # torque is constant the flow is conservative, and gravity balances the 2 N m limit at
    # |theta| = pi - asin(0.4) with cos(theta) < 0, a centre. Orbits around it stay saturated
    # and never come near the upright goal. Any linear gain that holds the upright
    # (k1 > 5) saturates near the centre; checked here for the stock LQR.
    from rl_roa.envs.adapters import PendulumV1Adapter, StockPendulumLQR

    ad = PendulumV1Adapter()
    ctrl = StockPendulumLQR(ad)
    gravity, authority = 1.5 * ad.g / ad.l, 3 * ad.max_torque / (ad.m * ad.l**2)
    centre = np.pi - np.arcsin(authority / gravity)
    x = np.array([[centre + offset, 0.0], [-(centre + offset), 0.0]])
    nearest = np.inf
    for _ in range(int(200 / ad.dt)):  # 200 s, ten times the ground truth's horizon
        u = ctrl(x)
        assert np.all(np.abs(u) == ad.max_torque)
        x = ad.step_batch(x, u)
        nearest = min(nearest, np.abs(np.mod(x[:, 0] + np.pi, 2 * np.pi) - np.pi).min())
        assert not ad.goal.contains(x).any()
    assert nearest > 2.0  # every orbit stays more than 2 rad from upright


def test_downset_roa_holding_the_oscillating_set_is_reported(tmp_path, capsys):
    # The centres above make a recurrent, non-attracting Morse set of positive volume; the
    # down-set rule labels it into the upright RoA, and the analysis says how much. With its
    # default audit the CLI finds trajectories that never arrive and falls back to strict.
    from rl_roa.apps.cli import main

    argv = ["analyze", "--env", "Pendulum-v1", "--controller"]
    argv += ["rl_roa.envs.adapters:StockPendulumLQR", "--method", "topmg", "--grid", "2^10"]
    argv += ["--padding", "0"]
    assert main(argv + ["--audit", "0", "--out", str(tmp_path / "downset")]) == 0
    out = capsys.readouterr().out
    held = json.loads((tmp_path / "downset" / "report.json").read_text())
    assert held["metrics"]["recurrent_in_roa"] > 0.2 and "non-attracting Morse sets" in out
    assert held["metrics"]["false_positive"] > 0.2  # what the note warns of
    assert held["metrics"]["truth_exits_fail"] is True and held["metrics"]["truth_horizon"] > 0
    # Reported beside it, the strict RoA of the same Morse graph leaves that set out.
    assert held["metrics"]["coverage_strict"] < held["metrics"]["coverage"] - 0.2
    assert held["metrics"]["false_positive_strict"] <= 0.01
    assert main(argv + ["--out", str(tmp_path / "audited")]) == 0
    out = capsys.readouterr().out
    audited = json.loads((tmp_path / "audited" / "report.json").read_text())
    assert audited["metrics"]["rule_fallback"] == "strict"
    assert audited["metrics"]["recurrent_in_roa"] == 0.0 and "non-attracting" not in out
    # ... and says what the down-set RoA it rejected held.
    assert audited["metrics"]["recurrent_in_roa_downset"] > 0.2
    # The result is strict already: both rules give the same coverage.
    assert audited["metrics"]["coverage_strict"] == audited["metrics"]["coverage"]
    assert audited["metrics"]["false_positive"] <= 0.01
