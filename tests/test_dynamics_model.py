"""The model source (issue 10): a GP of the open-loop dynamics closed with the current policy.

Transitions come from a noisy random behaviour policy (uniform random states and actions, one
batched env step each — the only propagations); the LQR controller plays the current policy.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_roa import GPSurrogate, Grid, analyze
from rl_roa.goal import goal_attractor
from rl_roa.gp.dynamics import (
    DynamicsModel,
    ModelMap,
    ModelMapWarning,
    extrapolation_mask,
    farthest_point_subsample,
    required_samples,
)
from rl_roa.gp.pathwise import PathwiseSamples
from rl_roa.gp.transforms import features

envs = pytest.importorskip("rl_roa.envs")
from rl_roa.envs.adapters import PendulumV1Adapter, StockPendulumLQR  # noqa: E402
from rl_roa.envs.closed_loop import as_system, closed_loop_map, default_grid  # noqa: E402
from rl_roa.envs.controllers import get_controller  # noqa: E402
from rl_roa.envs.ground_truth import ground_truth_roa  # noqa: E402
from rl_roa.envs.pendulum import PendulumEnv  # noqa: E402

V0 = "rl_roa/Pendulum-v0"
V1 = "Pendulum-v1"
#: Small model settings keep every rollout test fast (per-evaluation cost ~ S (J + N)).
FAST = {"n_features": 64, "corners": "mean"}


pytestmark = pytest.mark.usefixtures("pinned_threads")


def random_transitions(system, grid, n, low, high, seed=0):
    """One env step from uniform random states under uniform random actions."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(grid.lower, grid.upper, (n, grid.ndim))
    u = rng.uniform(low, high, (n, 1))
    return x, u, system.step_batch(x, u)


@pytest.fixture(scope="module")
def v0():
    system = as_system(V0)
    grid = default_grid(system, subdiv=12)
    x, u, y = random_transitions(system, grid, 3000, -1.0, 1.0)
    model = DynamicsModel.fit(x, u, y, grid, system.dt, max_pairs=120, seed=0)
    return system, grid, get_controller(V0, "lqr"), model


def _forbidden(*args, **kwargs):
    raise AssertionError("the model source called the true dynamics")


def analyze_without_dynamics(monkeypatch, box_map, grid, **kwargs):
    """``analyze`` with every true pendulum step raising: the model source must not propagate."""
    with monkeypatch.context() as mp:
        mp.setattr(PendulumEnv, "step_batch", _forbidden)
        mp.setattr(PendulumV1Adapter, "step_batch", _forbidden)
        mp.setattr(PendulumV1Adapter, "_stock_step", _forbidden)
        return analyze(box_map, grid, **kwargs)


# ---------------------------------------------------------------------- pieces
def test_required_samples_is_the_union_bound():
    assert required_samples(0.95, 2) == 79
    assert required_samples(0.9, 2) == 39
    assert required_samples(0.95, 4) == 159
    for conf, m in [(0.95, 2), (0.9, 3), (0.99, 1)]:
        s = required_samples(conf, m)
        assert 2 * m / (s + 1) <= 1 - conf + 1e-12 < 2 * m / s
    with pytest.raises(ValueError):
        required_samples(1.0, 2)


def test_surrogate_with_exogenous_inputs_round_trips(tmp_path):
    grid = Grid([-np.pi, -1.0], [np.pi, 1.0], (4, 4), [True, False])
    in_grid = Grid([-np.pi, -1.0, -1.0], [np.pi, 1.0, 1.0], (1, 1, 1), [True, False, False])
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(grid.lower, grid.upper, (80, 2)), rng.uniform(-1, 1, 80)]
    X[5] = X[4]  # a duplicate input is merged
    Y = X[:, :2] + 0.1 * np.c_[np.sin(X[:, 0]) + X[:, 2], X[:, 1] * X[:, 2]]
    gp = GPSurrogate.fit(X, Y, grid, input_grid=in_grid, periodic_targets="wrap")
    assert gp.n_inputs == 3 and gp.ndim == 2 and gp.info["n_duplicates"] == 1
    assert gp.info["hyperparameters"]["features"] == ["cos x0", "sin x0", "x1", "x2"]
    mean, std = gp.predict(X[:10])
    assert mean.shape == (10, 2) and std.shape == (10, 2)
    assert gp.rmse(X, Y) < 1e-3
    gp.save(tmp_path / "gp.pt")
    again = GPSurrogate.load(tmp_path / "gp.pt")
    np.testing.assert_allclose(again.predict(X[:10])[0], mean)
    cond = gp.condition(X[:40], Y[:40])
    assert cond.n_inputs == 3
    with pytest.raises(ValueError, match="input_grid must extend grid"):
        GPSurrogate.fit(X, Y, Grid([0, 0, 0], [1, 1, 1], 1), input_grid=in_grid)


def test_fit_drops_nonfinite_rows_and_spreads_the_subsample():
    system = as_system(V0)
    grid = default_grid(system, subdiv=8)
    x, u, y = random_transitions(system, grid, 1500, -1.0, 1.0)
    y[:7, 1] = np.nan
    u[7:10] = np.inf
    with pytest.warns(ModelMapWarning, match="dropped 10 of 1500"):
        model = DynamicsModel.fit(x, u, y, grid, system.dt, max_pairs=100, seed=0)
    info = model.info
    assert info["n_nonfinite"] == 10 and info["n_fit"] == 100 and info["n_holdout"] == 1390
    # Farthest-point subsample: the largest empty gap is smaller than a random subset's.
    feats = features(grid, x).numpy()
    fps = farthest_point_subsample(feats, 100, seed=0)
    rnd = np.random.default_rng(0).choice(len(x), 100, replace=False)

    def gap(idx):
        d = np.linalg.norm(feats[:, None] - feats[idx][None], axis=-1)
        return d.min(axis=1).max()

    assert gap(fps) < 0.7 * gap(rnd)
    assert np.all(extrapolation_mask(grid, x, 0.1) == model.extrapolation_mask(distance=0.1))
    # Held-out one-step error: far below the spread of the displacements.
    spread = np.std(grid.wrap_difference(y[10:] - x[10:]), axis=0)
    assert np.all(np.asarray(info["holdout_rmse_per_dim"]) < 0.01 * spread)
    assert model.rmse(x[10:50], u[10:50], y[10:50]) < 1e-3


def test_pathwise_samples_match_the_posterior():
    system = as_system(V0)
    grid = default_grid(system, subdiv=8)
    x, u, y = random_transitions(system, grid, 60, -1.0, 1.0, seed=3)
    model = DynamicsModel.fit(x, u, y, grid, system.dt, max_pairs=60, seed=0)
    smp = PathwiseSamples(model.gp, 2000, 256, seed=1)
    rng = np.random.default_rng(5)
    pts = np.c_[rng.uniform(grid.lower, grid.upper, (6, 2)), rng.uniform(-1, 1, (6, 1))]
    feats = features(model.gp.input_grid, pts)
    with torch.no_grad():
        disp = smp.displacement(feats[None].expand(2000, -1, -1).contiguous()).numpy()
    mean, std = model.gp.predict(pts)
    z = (disp.mean(axis=0) - (mean - pts[:, :2])) / (std / np.sqrt(2000))
    assert np.all(np.abs(z) < 5)
    ratio = disp.var(axis=0) / std**2
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


def test_envelope_contains_a_posterior_draw_of_the_truth(v0):
    """If the truth is a posterior draw, the envelope holds it with >= 1 - δ (order stats)."""
    system, grid, ctrl, model = v0
    coarse = default_grid(system, subdiv=8)
    starts = coarse.cell_centers()
    mmap = model.closed_loop_map(ctrl, 0.5, confidence=0.95, seed=0, **FAST)
    ends = mmap.rollout(starts)  # (S, P, M)
    truth_map = model.closed_loop_map(ctrl, 0.5, n_samples=40, seed=123, **FAST)
    with pytest.warns(ModelMapWarning):
        model.closed_loop_map(ctrl, 0.5, n_samples=5)
    truths = truth_map.rollout(starts)  # 40 independent "true" functions
    inside = np.all((truths >= ends.min(0)) & (truths <= ends.max(0)), axis=-1)
    assert inside.mean() >= 0.9  # >= 1 - 2M/(S+1) = 0.95 expected at S = 79


def test_envelope_contains_the_true_pendulum_image(v0):
    """The real pendulum: the true tau-image of a cell centre lies in its envelope."""
    system, grid, ctrl, model = v0
    coarse = default_grid(system, subdiv=8)
    starts = coarse.cell_centers()
    mmap = model.closed_loop_map(ctrl, 1.0, confidence=0.95, seed=0, **FAST)
    ends = mmap.rollout(starts)
    true = closed_loop_map(V0, ctrl, tau=1.0)(starts)
    mid = 0.5 * (ends.min(0) + ends.max(0))
    true = mid + grid.wrap_difference(true - mid)  # lift next to the envelope
    tol = 1e-9 * grid.width
    inside = np.all((true >= ends.min(0) - tol) & (true <= ends.max(0) + tol), axis=-1)
    assert inside.mean() >= 0.95


# ---------------------------------------------------------------------- RoA, must show
def test_pendulum_v0_model_source_roa(v0, monkeypatch):
    system, grid, ctrl, model = v0
    truth = ground_truth_roa(V0, ctrl, grid, progress=False).true_fraction
    mmap = model.closed_loop_map(ctrl, 1.0, confidence=0.9, **FAST)
    assert isinstance(mmap, ModelMap) and mmap.n_samples == 39
    res = analyze_without_dynamics(monkeypatch, mmap, grid)
    node = goal_attractor(res, system.goal.center, system.goal.halfwidth)
    assert node is not None
    scores = res.compare(node, truth)
    assert scores["roa_ratio"] >= 0.9, scores
    assert scores["false_positive"] <= 0.02, scores
    assert mmap.propagations == 0 and mmap.diagnostics["propagations"] == 0
    assert mmap.diagnostics["extrapolating_share"] == 0.0


def test_pendulum_v1_model_source_matches_the_true_map(monkeypatch):
    """Stock Pendulum-v1 (adapter, torque units). Against the engine on the *true* map.

    The saturated LQR of the undamped stock pendulum leaves a positive-measure region near
    the hanging state oscillating for ever; the engine's default down-set rule labels that
    Morse set part of the upright RoA even on the true map (false positive ~0.19 of X
    against the simulated truth, see benchmarks/results_model_source.md), so the model
    source is held to the true map's RoA here: it must recover >= 0.9 of it and add
    <= 2 % of X.
    """
    ad = PendulumV1Adapter()
    grid = ad.default_grid((32, 32))
    ctrl = StockPendulumLQR(ad)
    rng = np.random.default_rng(0)
    x = rng.uniform(grid.lower, grid.upper, (3000, 2))
    u = rng.uniform(-2.0, 2.0, (3000, 1))
    y = PendulumV1Adapter._stock_step(ad, x, u)  # one stock step (the recorder's view)
    y = ad.wrap(y)
    model = DynamicsModel.fit(x, u, y, grid, ad.dt, max_pairs=200, action_bounds=([-2], [2]))
    mmap = model.closed_loop_map(ctrl, 1.0, confidence=0.9, outside="clip", **FAST)
    res = analyze_without_dynamics(monkeypatch, mmap, grid)
    node = goal_attractor(res, ad.goal.center, ad.goal.halfwidth)
    assert node is not None
    est = res.labels == node
    # The true map's RoA (TopMG without padding).
    true_res = analyze(_stock_closed_loop(ad, ctrl), grid)
    true_node = goal_attractor(true_res, ad.goal.center, ad.goal.halfwidth)
    ref = true_res.labels == true_node
    assert np.count_nonzero(est & ref) >= 0.9 * np.count_nonzero(ref)
    assert np.count_nonzero(est & ~ref) <= 0.02 * grid.n_cells
    assert mmap.propagations == 0


def _stock_closed_loop(ad, ctrl, n=20):
    def phi(states):
        x = np.array(states, dtype=np.float64)
        for _ in range(n):
            x = PendulumV1Adapter._stock_step(ad, x, ctrl(x))
        return ad.wrap(x)

    return phi


def test_pendulum_v1_sac_certified_from_its_own_training_transitions(monkeypatch):
    """The issue's premise on Gymnasium's Pendulum-v1: no env step beyond SAC's own training.

    ``train/policies/pendulum_v1_sac.zip`` and the 15,000 transitions its recorder kept
    (``train_sac`` saves them). Closed with the SAC policy (a swing-up: every state reaches
    the goal), the model source must recover >= 0.9 of the true map's RoA. As that RoA is
    all of X, the same model is then closed with two policies it never saw, whose RoAs are
    not: the stock LQR (strict rule; a third of X misses the goal within 20 s) and zero
    torque (no goal attractor at all).
    Each must match the true map's RoA (>= 0.9 of it, <= 2 % of X beyond) and certify no
    more than 2 % of X outside the simulated truth.
    """
    pytest.importorskip("stable_baselines3")
    from pathlib import Path

    from rl_roa.callbacks.policy import policy_controller

    from rl_roa.apps.inputs import load_transitions

    policies = Path(__file__).resolve().parents[1] / "train" / "policies"
    ad = PendulumV1Adapter()
    grid = ad.default_grid((32, 32))
    ctrl = policy_controller(policies / "pendulum_v1_sac.zip", V1)
    data = load_transitions(policies / "pendulum_v1_sac_transitions.npz")
    assert len(data["states"]) == 15_000
    model = DynamicsModel.fit(
        data["states"], data["actions"], data["next_states"], grid, ad.dt,
        dones=data["dones"], max_pairs=200, action_bounds=([-2], [2]), seed=0,
    )  # fmt: skip
    mmap = model.closed_loop_map(ctrl, 1.0, confidence=0.9, outside="clip", **FAST)
    res = analyze_without_dynamics(monkeypatch, mmap, grid)
    node = goal_attractor(res, ad.goal.center, ad.goal.halfwidth)
    assert node is not None
    est = res.labels == node
    true_res = analyze(closed_loop_map(V1, ctrl, tau=1.0), grid)
    ref = true_res.labels == goal_attractor(true_res, ad.goal.center, ad.goal.halfwidth)
    assert np.count_nonzero(est & ref) >= 0.9 * np.count_nonzero(ref)
    assert np.count_nonzero(est & ~ref) <= 0.02 * grid.n_cells
    assert mmap.propagations == 0
    assert mmap.diagnostics["extrapolating_share"] < 0.2  # SAC's data spreads over X

    def zero_torque(states):
        return np.zeros((len(states), 1))

    for other, has_roa in ((StockPendulumLQR(ad), True), (zero_torque, False)):
        omap = model.closed_loop_map(other, 1.0, confidence=0.9, outside="clip", **FAST)
        res = analyze_without_dynamics(monkeypatch, omap, grid, rule="strict")
        node = goal_attractor(res, ad.goal.center, ad.goal.halfwidth)
        est = res.labels == node if node is not None else np.zeros(grid.n_cells, bool)
        true_res = analyze(closed_loop_map(V1, other, tau=1.0), grid, rule="strict")
        true_node = goal_attractor(true_res, ad.goal.center, ad.goal.halfwidth)
        assert (true_node is not None) == has_roa and (node is not None) == has_roa
        ref = true_res.labels == true_node if has_roa else np.zeros_like(est)
        truth = ground_truth_roa(V1, other, grid, progress=False, use_cache=False).true_fraction
        assert truth.mean() < 0.9  # so that certifying too much would show
        assert np.count_nonzero(est & ref) >= 0.9 * np.count_nonzero(ref)
        assert np.count_nonzero(est & ~ref) <= 0.02 * grid.n_cells
        assert np.count_nonzero(est & (truth < 1.0)) <= 0.02 * grid.n_cells


@pytest.mark.parametrize("region", ["all of X", "one quarter of X"])
def test_too_little_data_certifies_nothing_false(region, monkeypatch):
    """50 transitions: no false positive beyond the flagged (extrapolating) share.

    Measured: the pendulum's one-step map is smooth enough that a GP of 50 transitions still
    certifies ~0.26 of X (true RoA 0.32) with no false positive, even with every recorded
    state in one quarter of X (0.64 of the cells flagged); what it certifies where it
    extrapolates is right. ``sink_extrapolating=True`` certifies no flagged cell at all.
    """
    system = PendulumEnv()
    grid = default_grid(V0, subdiv=10)
    ctrl = get_controller(V0, "lqr")
    truth = ground_truth_roa(V0, ctrl, grid, progress=False).true_fraction
    rng = np.random.default_rng(7)
    hi = [np.pi, 2 * np.pi] if region == "all of X" else [0.0, 2 * np.pi]
    lo = [-np.pi, -2 * np.pi] if region == "all of X" else [-np.pi, 0.0]
    x = rng.uniform(lo, hi, (50, 2))
    u = rng.uniform(-1.0, 1.0, (50, 1))
    y = system.step_batch(x, u)
    model = DynamicsModel.fit(x, u, y, grid, system.dt, max_pairs=50, seed=0)
    mmap = model.closed_loop_map(ctrl, 1.0, confidence=0.9, **FAST)
    res = analyze_without_dynamics(monkeypatch, mmap, grid)
    flagged = mmap.extrapolating
    share = mmap.diagnostics["extrapolating_share"]
    assert 0.05 < share < 0.9
    node = goal_attractor(res, system.goal.center, system.goal.halfwidth)
    certified = res.labels == node if node is not None else np.zeros(grid.n_cells, bool)
    wrong = certified & (truth < 1.0)
    assert np.count_nonzero(wrong) / grid.n_cells <= min(share, 0.02)
    assert np.count_nonzero(wrong & flagged) <= 0.01 * np.count_nonzero(flagged)
    strict = model.closed_loop_map(ctrl, 1.0, confidence=0.9, sink_extrapolating=True, **FAST)
    res2 = analyze(strict, grid)
    assert not np.any((res2.labels >= 0) & strict.extrapolating)


def test_cli_model_source(tmp_path, monkeypatch):
    from rl_roa.apps.cli import main

    system = as_system(V0)
    grid = default_grid(system, subdiv=8)
    x, u, y = random_transitions(system, grid, 400, -1.0, 1.0)
    x[0, 0] = np.nan  # dropped and counted
    data = tmp_path / "transitions.npz"
    np.savez(data, states=x, actions=u, next_states=y, dt=np.full(len(x), system.dt))
    out = tmp_path / "out"
    argv = ["analyze", "--source", "model", "--data", str(data), "--grid", "2^8"]
    argv += ["--no-ground-truth", "--confidence", "0.8", "--corners", "mean"]
    argv += ["--max-pairs", "80"]
    # No env step at all, so no audit (it runs on the true system: see below).
    with monkeypatch.context() as mp:
        mp.setattr(PendulumEnv, "step_batch", _forbidden)
        with pytest.warns(ModelMapWarning, match="dropped 1 of 400"):
            assert main([*argv, "--audit", "0", "--out", str(out)]) == 0
    import json

    report = json.loads((out / "report.json").read_text())
    summary = report["metrics"]
    assert report["provenance"]["source"] == "model" and summary["propagations"] == 0
    assert summary["recorded_transitions"] == 400 and summary["model_pairs"] == 80
    assert summary["goal_node"] is not None and summary["coverage"] > 0.1
    assert summary["audit_skipped"] == "--audit 0"
    # By default the model's certificate is audited on the true system; its propagations
    # are the audit's alone, reported apart from the model's zero.
    with pytest.warns(ModelMapWarning, match="dropped 1 of 400"):
        assert main([*argv, "--out", str(tmp_path / "audited")]) == 0
    audited = json.loads((tmp_path / "audited" / "report.json").read_text())["metrics"]
    assert audited["propagations"] == 0 and audited["audit_propagations"] > 0
    assert audited["audit_checked"] == 40 and "precision_bound" in audited
    assert audited["goal_node"] is not None


def test_escaping_trajectories_go_to_the_sink():
    """An unstable closed loop: trajectories leave X, so no cell is certified."""
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (16, 16))
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, 1.0, (300, 2))
    u = rng.uniform(-1.0, 1.0, (300, 1))
    y = x + 0.1 * (x + u)  # x' = 1.1 x under u = 0: an unstable origin
    model = DynamicsModel.fit(x, u, y, grid, 0.1, max_pairs=100, seed=0)
    mmap = model.closed_loop_map(lambda s: np.zeros((len(s), 1)), 2.0, confidence=0.8, **FAST)
    res = analyze(mmap, grid)
    assert mmap.diagnostics["escaped_share"] > 0.5
    assert np.all(res.labels < 0)
    assert not any(res.morse_graph.nodes[n]["attractor"] for n in res.morse_graph)


def test_bad_arguments_raise():
    system = as_system(V0)
    grid = default_grid(system, subdiv=6)
    x, u, y = random_transitions(system, grid, 30, -1.0, 1.0)
    with pytest.raises(ValueError, match="next_states"):
        DynamicsModel.fit(x, u, y[:, :1], grid, system.dt)
    with pytest.raises(ValueError, match="dt"):
        DynamicsModel.fit(x, u, y, grid, 0.0)
    with pytest.raises(ValueError, match="no anchor"):  # its samples step x + displacement
        DynamicsModel.fit(x, u, y, grid, system.dt, fit_kwargs={"anchor": [0.0, 0.0]})
    model = DynamicsModel.fit(x, u, y, grid, system.dt, max_pairs=30)
    ctrl = get_controller(V0, "lqr")
    with pytest.raises(ValueError, match="multiple of dt"):
        model.closed_loop_map(ctrl, 0.33)
    with pytest.raises(ValueError, match="corners"):
        model.closed_loop_map(ctrl, 1.0, corners="edges")
    mmap = model.closed_loop_map(ctrl, 0.1, confidence=0.8, **FAST)
    with pytest.raises(ValueError, match="does not cover"):
        mmap.cell_images(Grid([0, 0], [1, 1], 4))


def test_mountain_car_continuous_model_source_clamps_like_the_stock_step():
    """Stock MountainCarContinuous-v0 clamps speed and position onto X, so the model map's
    default there is ``outside="clip"``: the car pumped to the right wall stays at the
    corner (0.6, 0.07) of X, the goal's attractor. With ``"escape"`` the model's
    overshoot past that wall sends the attractor to the sink and nothing is certified.
    The goal (x >= 0.45, any speed) is a box whose centre is far from that corner, which
    :func:`goal_attractor` must accept.
    """
    from rl_roa.envs.adapters import MountainCarContinuousAdapter

    from rl_roa.gp.dynamics import system_outside

    ad = MountainCarContinuousAdapter()
    grid = ad.default_grid((32, 32))
    assert system_outside(ad, grid) == "clip"

    def pump(states):  # full force along the velocity
        return np.where(np.asarray(states)[:, 1] >= 0, 1.0, -1.0)[:, None]

    true_res = analyze(closed_loop_map(ad, pump, tau=1.0), grid, escape="ignore")
    true_node = goal_attractor(true_res, ad.goal.center, ad.goal.halfwidth)
    assert true_node is not None
    ref = true_res.labels == true_node
    truth = ground_truth_roa(ad, pump, grid, progress=False, use_cache=False).true_fraction
    assert truth.min() == 1.0 and ref.all()  # every car gets there: the RoA is all of X
    x, u, y = random_transitions(ad, grid, 3000, -1.0, 1.0)
    model = DynamicsModel.fit(x, u, y, grid, ad.dt, max_pairs=500, action_bounds=([-1], [1]))
    cover = {}
    for outside in ("clip", "escape"):
        mmap = model.closed_loop_map(pump, 1.0, confidence=0.9, outside=outside, **FAST)
        res = analyze(mmap, grid)
        node = goal_attractor(res, ad.goal.center, ad.goal.halfwidth)
        est = res.labels == node if node is not None else np.zeros(grid.n_cells, bool)
        cover[outside] = np.count_nonzero(est) / grid.n_cells
    assert cover["clip"] >= 0.9 and cover["escape"] == 0.0, cover
