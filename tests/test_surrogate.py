import warnings

import gpytorch
import numpy as np
import pytest
import torch

from rl_roa.data import rollout_pairs, sample_states
from rl_roa.gp import GPFitWarning, GPSurrogate
from rl_roa.gp import fit as fit_gp
from rl_roa.gp.mll import MarginalLikelihood
from rl_roa.gp.transforms import feature_groups, features
from rl_roa.grid import Grid
from tests.numerics import (
    THREADS,
    assert_close,
    cholesky_atol,
    cholesky_logdet_atol,
    dot_atol,
    gp_mean_atol,
)
from tests.systems import smooth_map

pytestmark = pytest.mark.usefixtures("pinned_threads")


@pytest.fixture(scope="module")
def square():
    return Grid([-2.0, -2.0], [2.0, 2.0], (16, 16))


@pytest.fixture(scope="module")
def fitted(square):
    torch.set_num_threads(THREADS)
    X = sample_states(square, 200, seed=0)
    return GPSurrogate.fit(X, smooth_map(X), square, seed=0)


def test_recovers_smooth_map_and_is_calibrated(fitted, square):
    Xt = sample_states(square, 2000, method="uniform", seed=11)
    Yt = smooth_map(Xt)
    mean, std = fitted.predict(Xt)
    assert mean.shape == std.shape == (2000, 2)
    rmse = fitted.rmse(Xt, Yt)
    scale = np.std(Yt - Xt)
    assert rmse < 0.01 * scale, (rmse, scale)
    inside = np.abs(Yt - mean) <= 1.96 * std
    share = inside.mean()
    assert 0.85 <= share <= 1.0, share
    assert np.all(inside.mean(axis=0) >= 0.85)
    assert fitted.info["model"] == "exact" and fitted.info["n_pairs"] == 200
    assert fitted.ndim == 2
    assert fitted.rmse(Xt, Yt, per_dim=True).shape == (2,)
    assert fitted.info["fit_seconds"] > 0 and fitted.warnings == []


def test_fewer_points_is_calibrated_too(square):
    # Sparse data: error is not negligible, and the sigma must cover it.
    X = sample_states(square, 40, seed=2)
    gp = GPSurrogate.fit(X, smooth_map(X), square, seed=0)
    Xt = sample_states(square, 2000, method="uniform", seed=12)
    mean, std = gp.predict(Xt)
    err = np.abs(smooth_map(Xt) - mean)
    assert err.max() > 1e-3  # a real test of calibration
    share = np.mean(err <= 1.96 * std)
    assert 0.85 <= share <= 1.0, share


def test_predict_chunks_mean_only_and_noise(fitted, square):
    P = sample_states(square, 300, method="uniform", seed=1)
    m1, s1 = fitted.predict(P)
    m2, s2 = fitted.predict(P, chunk_size=7)
    # Other blocks run other BLAS kernels: equal to the rounding of a dot product with α.
    assert_close(m1, m2, gp_mean_atol(fitted, P))
    # var = k** - ||L^-1 k*||^2 cancels near the data: blocking changes the last digits
    np.testing.assert_allclose(s1, s2, rtol=1e-4, atol=1e-12)
    m3, s3 = fitted.predict(P, return_std=False)
    assert s3 is None
    np.testing.assert_array_equal(m1, m3)  # the same blocks and products: bit for bit
    _, s4 = fitted.predict(P, include_noise=True)
    assert np.all(s4 >= s1)
    # at the training inputs the latent sigma is tiny against the prior's (far from data)
    _, s_train = fitted.predict(fitted.X)
    _, s_far = fitted.predict([[50.0, 50.0]])
    prior_sd = np.sqrt(fitted.info["hyperparameters"]["outputscale"])
    np.testing.assert_allclose(s_far[0], prior_sd, rtol=1e-3)
    assert np.all(s_train < 0.05 * s_far)
    with pytest.raises(ValueError, match="shape"):
        fitted.predict(P[:, :1])
    with pytest.raises(ValueError, match="non-finite"):
        fitted.predict([[0.0, np.nan]])


def test_matches_gpytorch_exact_mll_and_posterior(fitted):
    """Our closed-form likelihood and posterior equal gpytorch's for the same hyperparameters."""
    gp = fitted
    m = gp.ndim
    F = features(gp.grid, gp.X)
    y = gp._targets()
    Fb = F.expand(m, *F.shape)
    batch = torch.Size([m])

    class BatchGP(gpytorch.models.ExactGP):
        def __init__(self, x, t, likelihood):
            super().__init__(x, t, likelihood)
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.MaternKernel(nu=gp.nu, ard_num_dims=F.shape[1], batch_shape=batch),
                batch_shape=batch,
            )

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(
                self.mean_module(x), self.covar_module(x)
            )

    lik = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=batch, noise_constraint=gpytorch.constraints.GreaterThan(1e-12)
    ).double()
    model = BatchGP(Fb, y, lik).double()
    model.covar_module.base_kernel.lengthscale = gp._ls_feat[:, None, :]
    model.covar_module.outputscale = gp._outputscale
    lik.noise = (gp._noise + gp.jitter)[:, None]
    model.train()
    lik.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10_000):
        ref = mll(model(Fb), y).numpy()
    # gpytorch factorises K itself: the two agree to the rounding of a Cholesky of K, which
    # grows with K's conditioning (~1e11 here), on the per-point likelihood gpytorch returns.
    L, alpha, n = gp._L.numpy(), gp._alpha.numpy()[..., None], gp._L.shape[-1]
    tol = (cholesky_atol(L, alpha, alpha)[:, 0] + cholesky_logdet_atol(L)) / (2 * n)
    assert np.all(tol < 1e-3 * np.abs(ref))  # still far below any term of the formula
    assert_close(gp.log_marginal_likelihood(), ref, tol)

    # and the value inside the optimiser is the same likelihood (plus priors)
    fitter = MarginalLikelihood(F, y, feature_groups(gp.grid, gp.tie_periodic), m, gp.nu, 1e-6)
    theta = np.concatenate(
        [gp._log_lengthscale.numpy().ravel(), gp._log_outputscale.numpy(), gp._log_noise.numpy()]
    )
    fitter.jitter = gp.jitter
    nll_with_priors, _ = fitter(theta)
    # the optimiser's loss is -sum(lml) minus the log priors / N: a small difference
    assert abs(nll_with_priors - (-ref.sum())) < 1.0

    model.eval()
    lik.eval()
    P = np.random.default_rng(0).uniform(-2, 2, size=(50, 2))
    Pf = features(gp.grid, P)
    exact = gpytorch.settings.max_cholesky_size(10_000)
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False), exact:
        post = model(Pf.expand(m, *Pf.shape))
        ref_mean, ref_var = post.mean.numpy(), post.variance.numpy()
    mean, std = gp.predict(P)
    ours_mean = ((mean - P - gp._y_mean) / gp._y_std).T
    ours_var = ((std / gp._y_std) ** 2).T
    # Mean k*ᵀK⁻¹y and variance k** − k*ᵀK⁻¹k* from two factorisations of K.
    with torch.no_grad():
        ks = model.covar_module(Fb, Pf.expand(m, *Pf.shape)).to_dense().numpy()  # (m, N, 50)
    kinv_ks = torch.cholesky_solve(torch.as_tensor(ks), gp._L).numpy()
    dot = dot_atol(gp._alpha * gp._outputscale[:, None])[:, None]
    mean_tol = cholesky_atol(L, kinv_ks, alpha) + dot
    var_tol = cholesky_atol(L, kinv_ks, kinv_ks)
    assert mean_tol.max() < 1e-3 * np.abs(ref_mean).max()  # not vacuous
    assert_close(ours_mean, ref_mean, mean_tol)
    assert_close(ours_var, ref_var, var_tol)


@pytest.mark.parametrize("nu", [1.5, 2.5])
@pytest.mark.parametrize("tie", [False, True])
def test_gradient_matches_finite_differences(nu, tie):
    grid = Grid([-np.pi, -1.0], [np.pi, 1.0], (4, 4), periodic=[True, False])
    X = sample_states(grid, 60, seed=5)
    F = features(grid, X)
    y = torch.as_tensor(np.random.default_rng(0).normal(size=(2, 60)))
    f = MarginalLikelihood(F, y, feature_groups(grid, tie), 2, nu, 1e-6)
    k = 2 * (2 if tie else 3) + 4
    theta = f.initial() + np.random.default_rng(1).normal(0, 0.3, size=k)
    _, grad = f(theta)
    eye = np.eye(k) * 1e-6
    fd = np.array([(f(theta + e)[0] - f(theta - e)[0]) / 2e-6 for e in eye])
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-5)


def test_save_load_identical(fitted, square, tmp_path):
    path = tmp_path / "gp.pt"
    fitted.save(path)
    loaded = GPSurrogate.load(path)
    P = sample_states(square, 500, method="uniform", seed=3)
    m1, s1 = fitted.predict(P)
    m2, s2 = loaded.predict(P)
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(s1, s2)
    assert loaded.info == fitted.info
    assert loaded.grid == fitted.grid and loaded.nu == fitted.nu


def test_singular_kernel_recovers_by_jitter(square):
    X = sample_states(square, 150, seed=0)
    # exact duplicates (merged) and near-duplicates 1e-11 apart (kept: K is singular)
    Xd = np.concatenate([X, X[:50], X[:50] + 1e-11])
    with pytest.warns(GPFitWarning, match="not positive definite"):
        gp = GPSurrogate.fit(Xd, smooth_map(Xd), square, min_noise=1e-15)
    assert gp.info["n_duplicates"] == 50 and gp.info["n_pairs"] == 200
    assert gp.info["jitter_events"] > 0 and gp.info["jitter"] > 0
    assert any("jitter" in w for w in gp.warnings)
    Xt = sample_states(square, 500, method="uniform", seed=9)
    mean, std = gp.predict(Xt)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(std))
    assert gp.rmse(Xt, smooth_map(Xt)) < 0.01


def test_fewer_pairs_than_m_plus_one_raises(square):
    X = np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]])  # 2 distinct pairs in 2-D
    with pytest.raises(ValueError, match=r"M \+ 1 = 3"):
        GPSurrogate.fit(X, smooth_map(X), square)


def test_input_validation(square):
    X = sample_states(square, 10, seed=0)
    Y = smooth_map(X)
    with pytest.raises(ValueError, match="nu"):
        GPSurrogate.fit(X, Y, square, nu=0.5)
    with pytest.raises(ValueError, match="shape"):
        GPSurrogate.fit(X, Y[:5], square)
    with pytest.raises(ValueError, match="shape"):
        GPSurrogate.fit(X[:, :1], Y[:, :1], square)
    Y[3, 1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        GPSurrogate.fit(X, Y, square)
    with pytest.raises(TypeError, match="Grid"):
        GPSurrogate.fit(X, smooth_map(X), (square.lower, square.upper))


def test_periodic_wrap_across_the_seam():
    grid = Grid([-np.pi, -1.0], [np.pi, 1.0], (16, 16), periodic=[True, False])

    def rotate(x):  # turn the angle by 0.6 + 0.2 omega, returned wrapped into [-pi, pi)
        y = np.stack([x[:, 0] + 0.6 + 0.2 * x[:, 1], 0.8 * x[:, 1]], axis=1)
        return grid.wrap(y)

    pairs = rollout_pairs(rotate, sample_states(grid, 120, seed=0), grid)
    assert np.any(np.abs(pairs.Y[:, 0] - pairs.X[:, 0]) > np.pi)  # some images jumped the seam
    gp = GPSurrogate.fit(pairs.X, pairs.Y, grid)
    assert gp.info["periodic_targets"] == "wrap"
    assert gp.info["hyperparameters"]["features"] == ["cos x0", "sin x0", "x1"]
    P = np.array([[3.0, 0.5], [-3.1, -0.5], [np.pi - 1e-9, 0.0], [-np.pi, 0.0]])
    mean, std = gp.predict(P)
    lifted = P[:, 0] + 0.6 + 0.2 * P[:, 1]
    np.testing.assert_allclose(mean[:, 0], lifted, atol=1e-3)  # lifted, not wrapped
    np.testing.assert_allclose(mean[:, 1], 0.8 * P[:, 1], atol=1e-3)
    assert np.all(std < 1e-2)
    # the embedding is continuous across the seam
    np.testing.assert_allclose(mean[2] - P[2], mean[3] - P[3], atol=1e-6)
    # a point given in another turn of the angle predicts the same displacement
    m2, _ = gp.predict(P + [2 * np.pi, 0.0])
    np.testing.assert_allclose(m2 - (P + [2 * np.pi, 0.0]), mean - P, atol=1e-9)
    tied = GPSurrogate.fit(pairs.X, pairs.Y, grid, tie_periodic=True)
    assert np.shape(tied.info["hyperparameters"]["lengthscale"]) == (2, 3)
    ls = np.asarray(tied.info["hyperparameters"]["lengthscale"])
    np.testing.assert_array_equal(ls[:, 0], ls[:, 1])
    np.testing.assert_allclose(tied.predict(P)[0], mean, atol=2e-3)


def _gather_at_top(x):
    """A circle map whose images gather at the top angle pi (a long-tau swing-up, in 2-D):
    theta -> pi - 0.3 sin(theta), omega -> 0.5 omega. Continuous on the circle, but its
    wrapped displacement jumps by a period at theta = 0, the antipode of the attractor."""
    return np.stack([np.pi - 0.3 * np.sin(x[:, 0]), 0.5 * x[:, 1]], axis=1)


@pytest.fixture(scope="module")
def circle():
    return Grid([0.0, -1.0], [2 * np.pi, 1.0], (16, 16), periodic=[True, False])


def test_anchored_images_learn_a_map_gathering_at_an_attractor(circle):
    X = sample_states(circle, 96, seed=0)
    Y = _gather_at_top(X)
    top = np.array([np.pi, 0.0])
    anchored = GPSurrogate.fit(X, Y, circle, anchor=top)
    plain = GPSurrogate.fit(X, Y, circle)
    assert anchored.info["targets"] == "image" and anchored.info["anchor"] == [np.pi, 0.0]
    assert plain.info["targets"] == "displacement" and plain.anchor is None
    # held-out points near the seam theta = 0 (= 2 pi), where y - x jumps by 2 pi
    rng = np.random.default_rng(5)
    near = np.c_[rng.uniform(-0.3, 0.3, 400) % (2 * np.pi), rng.uniform(-1, 1, 400)]
    err_anchored = anchored.rmse(near, _gather_at_top(near))
    err_plain = plain.rmse(near, _gather_at_top(near))
    assert err_anchored < 1e-3, err_anchored
    assert err_plain > 20 * err_anchored, (err_plain, err_anchored)
    mean, std = anchored.predict(near)
    np.testing.assert_allclose(circle.wrap(mean)[:, 0], _gather_at_top(near)[:, 0], atol=1e-2)
    assert np.all(np.abs(mean[:, 0] - near[:, 0]) <= np.pi)  # predict's promise: next to x
    assert np.all(std < 1e-2)
    # conditioning on more pairs keeps the anchor
    X2 = sample_states(circle, 20, method="uniform", seed=7)
    more = anchored.condition(np.r_[X, X2], np.r_[Y, _gather_at_top(X2)])
    assert more.anchor is not None and more.rmse(near, _gather_at_top(near)) < 1e-3


def test_anchored_save_load_and_errors(circle, tmp_path):
    X = sample_states(circle, 40, seed=1)
    gp = GPSurrogate.fit(X, _gather_at_top(X), circle, anchor=[np.pi, 0.0])
    gp.save(tmp_path / "gp.pt")
    loaded = GPSurrogate.load(tmp_path / "gp.pt")
    P = sample_states(circle, 200, method="uniform", seed=3)
    np.testing.assert_array_equal(loaded.predict(P)[0], gp.predict(P)[0])
    np.testing.assert_array_equal(loaded.anchor, gp.anchor)
    with pytest.raises(ValueError, match="anchor must be a finite state"):
        GPSurrogate.fit(X, _gather_at_top(X), circle, anchor=[np.pi])
    with pytest.raises(ValueError, match="anchor must be a finite state"):
        GPSurrogate.fit(X, _gather_at_top(X), circle, anchor=[np.nan, 0.0])
    with pytest.raises(ValueError, match="needs the exact GP"):
        fit_gp(X, _gather_at_top(X), circle, anchor=[np.pi, 0.0], method="svgp")
    # "auto" stays exact with an anchor, above svgp_above too
    many = fit_gp(X, _gather_at_top(X), circle, anchor=[np.pi, 0.0], svgp_above=20)
    assert many.info["model"] == "exact" and "anchor" in many.info["selected_by"]
    # a file written before anchors existed (no "anchor" key, format 1) still loads
    plain = GPSurrogate.fit(X, _gather_at_top(X), circle)
    plain.save(tmp_path / "plain.pt")
    state = torch.load(tmp_path / "plain.pt", weights_only=True)
    assert state["format"] == 1 and loaded_format(tmp_path / "gp.pt") == 2
    del state["anchor"]
    torch.save(state, tmp_path / "old.pt")
    old = GPSurrogate.load(tmp_path / "old.pt")
    assert old.anchor is None
    np.testing.assert_array_equal(old.predict(P)[0], plain.predict(P)[0])


def loaded_format(path):
    return torch.load(path, weights_only=True)["format"]


def test_anchored_duplicates_average_as_offsets_from_the_anchor(circle):
    # Two images either side of the top (pi -+ 0.1) of one input at the antipode theta = 0:
    # averaged relative to the input they would give theta = 0 (half a period off).
    X = np.r_[sample_states(circle, 30, seed=4), [[0.0, 0.2], [0.0, 0.2]]]
    Y = np.r_[_gather_at_top(X[:30]), [[np.pi - 0.1, 0.1], [np.pi + 0.1, 0.1]]]
    gp = GPSurrogate.fit(X, Y, circle, anchor=[np.pi, 0.0])
    assert gp.info["n_duplicates"] == 1
    row = np.flatnonzero(np.all(gp.X == [0.0, 0.2], axis=1))
    np.testing.assert_allclose(circle.wrap(gp.Y[row])[0], [np.pi, 0.1], atol=1e-12)
    # condition() merges the same way (a third image of that input, again near the top)
    more = gp.condition(np.r_[X, [[0.0, 0.2]]], np.r_[Y, [[-np.pi + 0.05, 0.1]]])
    row = np.flatnonzero(np.all(more.X == [0.0, 0.2], axis=1))
    np.testing.assert_allclose(circle.wrap(more.Y[row])[0], [np.pi + 0.05 / 3, 0.1], atol=1e-12)


def test_anchored_targets_with_exogenous_inputs(circle):
    # The image's angle depends on an exogenous input a in [-1, 1] (an action).
    grid_in = Grid([0.0, -1.0, -1.0], [2 * np.pi, 1.0, 1.0], (1, 1, 1), [True, False, False])
    X = sample_states(grid_in, 160, seed=2)
    Y = _gather_at_top(X[:, :2]) + np.c_[0.2 * X[:, 2], np.zeros(len(X))]
    gp = GPSurrogate.fit(X, Y, circle, input_grid=grid_in, anchor=[np.pi, 0.0])
    P = sample_states(grid_in, 300, method="uniform", seed=8)
    truth = _gather_at_top(P[:, :2]) + np.c_[0.2 * P[:, 2], np.zeros(len(P))]
    assert gp.rmse(P, truth) < 1e-3


def test_subsample_above_threshold(square):
    X = sample_states(square, 150, seed=0)
    with pytest.warns(GPFitWarning, match="subsample"):
        gp = GPSurrogate.fit(X, smooth_map(X), square, subsample_above=100, subsample_size=80)
    assert gp.info["model"] == "subsample" and gp.info["n_pairs"] == 80
    assert gp.rmse(X, smooth_map(X)) < 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gp = GPSurrogate.fit(X, smooth_map(X), square, subsample_above=1000)
    assert gp.info["model"] == "exact"


def test_warm_start_path(square):
    X = sample_states(square, 300, seed=4)
    gp = GPSurrogate.fit(X, smooth_map(X), square, warm_start=100, nu=1.5)
    Xt = sample_states(square, 500, method="uniform", seed=8)
    assert gp.rmse(Xt, smooth_map(Xt)) < 0.02
    assert gp.info["nu"] == 1.5 and gp.info["converged"]


def test_lifted_images_learn_fast_rotation():
    """Turning more than half a period in tau: lifted images, not wrapped ones, are learnable."""
    grid = Grid([-np.pi, 1.0], [np.pi, 2.0], (16, 16), periodic=[True, False])

    def spin(x):  # angle advances by 2 to 4 rad: a wrapped difference would jump at pi
        return np.stack([x[:, 0] + 2.0 * x[:, 1], x[:, 1]], axis=1)

    X = sample_states(grid, 150, seed=1)
    gp = GPSurrogate.fit(X, spin(X), grid)
    assert gp.info["periodic_targets"] == "lifted"
    Xt = sample_states(grid, 500, method="uniform", seed=2)
    mean, _ = gp.predict(Xt)
    np.testing.assert_allclose(mean, spin(Xt), atol=1e-3)
    wrapped = GPSurrogate.fit(X, grid.wrap(spin(X)), grid)
    assert wrapped.info["periodic_targets"] == "wrap"
    assert wrapped.rmse(Xt, spin(Xt)) > 10 * gp.rmse(Xt, spin(Xt))
    with pytest.raises(ValueError, match="periodic_targets"):
        GPSurrogate.fit(X, spin(X), grid, periodic_targets="unwrap")


def test_hyperparameters_on_a_subset_posterior_on_all(square):
    X = sample_states(square, 300, seed=6)
    gp = GPSurrogate.fit(X, smooth_map(X), square, max_fit_pairs=100)
    assert gp.info["n_hyper_pairs"] == 100 and gp.info["n_pairs"] == 300
    _, s_train = gp.predict(X)
    assert np.all(s_train < 1e-2)  # all 300 pairs condition the posterior
    Xt = sample_states(square, 500, method="uniform", seed=8)
    assert gp.rmse(Xt, smooth_map(Xt)) < 0.01
