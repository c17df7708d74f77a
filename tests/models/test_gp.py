"""Tests of gpreps.models.gp: the cache against GPyTorch and closed forms, fitting, errors.

Tolerances (stated once, used below):

* float64 cache vs GPyTorch's own predictive of the same model: ``rtol 1e-6`` on the variance
  and on the mean relative to ``|mean| + std`` (both paths factorise differently: Cholesky +
  Woodbury here, GPyTorch's root decompositions there; observed ~1e-8).
* float64 cache vs the dense N x N closed forms (numpy): ``rtol 1e-6`` likewise (observed
  ~1e-10).
* float32 cache vs the float64 GPyTorch predictive: ``5e-3`` (observed ~5e-4).
* direct O(N m^2) training evidence vs GPyTorch's exact marginal log-likelihood of the same
  model (N=100, Cholesky): ``rtol 1e-8`` on the value and on the gradient of every parameter
  (max-norm relative to GPyTorch's gradient); observed ~1e-13 and <1e-11.
"""

from __future__ import annotations

import math
import warnings

import gpytorch
import numpy as np
import pytest
import torch

from gpreps.errors import ConfigError, ModelFitError, ShapeError
from gpreps.models.gp import (
    JitterWarning,
    NonFiniteDataError,
    PredictiveCache,
    PredictWorkspace,
    SparseGP,
    SparseGPMarginalLogLikelihood,
    cached_mean,
    cached_predict,
)
from gpreps.models.gp.kernels import _SparseGPModel
from gpreps.models.gp.model import _init_inducing

RTOL64 = 1e-6
TOL32 = 5e-3
RTOL_EVIDENCE = 1e-8


def _data(n: int = 60, d: int = 2, D: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, d, generator=g, dtype=torch.float64) * 4.0 - 2.0
    cols = [torch.sin(1.5 * X[:, 0] + 0.5 * k) + 0.3 * k * X[:, -1] for k in range(D)]
    Y = torch.stack(cols, -1) * torch.tensor([1.0, 10.0, 0.1][:D], dtype=torch.float64)
    Y = Y + 0.05 * torch.randn(n, D, generator=g, dtype=torch.float64)
    Xt = torch.rand(40, d, generator=g, dtype=torch.float64) * 5.0 - 2.5
    return X, Y, Xt


def _close(a: torch.Tensor, b: torch.Tensor, scale: torch.Tensor, rtol: float) -> None:
    err = float(((a - b).abs() / scale).max())
    assert err <= rtol, f"max relative error {err:.3e} > {rtol:.1e}"


@pytest.fixture(
    scope="module", params=[("fitc", False), ("vfe", False), ("fitc", True), ("vfe", True)]
)
def fitted(request):
    approx, shared = request.param
    X, Y, Xt = _data()
    gp = SparseGP(num_inducing=12, approximation=approx, shared_kernel=shared, iterations=60)
    return gp.fit(X, Y), X, Y, Xt


# ---------------------------------------------------------------------------- vs GPyTorch
@pytest.mark.parametrize("include_noise", [True, False])
def test_cache_matches_gpytorch_float64(fitted, include_noise):
    gp, X, _, Xt = fitted
    for x in (Xt, X[:10]):  # off and on the training inputs
        mean, var = gp.predict(x, include_noise=include_noise)
        ref_mean, ref_var = gp.gpytorch_predict(x, include_noise=include_noise)
        assert mean.shape == ref_mean.shape == (x.shape[0], 3)
        _close(var, ref_var, ref_var, RTOL64)
        _close(mean, ref_mean, ref_mean.abs() + ref_var.sqrt(), RTOL64)


def test_cache_float32_matches_gpytorch(fitted):
    gp, _, _, Xt = fitted
    mean, var = gp.predict(Xt.float())
    assert mean.dtype == var.dtype == torch.float32
    ref_mean, ref_var = gp.gpytorch_predict(Xt)
    _close(var.double(), ref_var, ref_var, TOL32)
    _close(mean.double(), ref_mean, ref_mean.abs() + ref_var.sqrt(), TOL32)


def test_gpytorch_float32_copy_runs(fitted):
    # GPyTorch's own float32 predictive is far less accurate than the float32 cache (variance
    # errors up to ~90% on this data, from cancellation in K_uu^{-1}-sized terms), so it is
    # only checked to run; the float32 cache is held to TOL32 above.
    gp, _, _, Xt = fitted
    mean, var = gp.gpytorch_predict(Xt.float())
    assert mean.dtype == var.dtype == torch.float32 and mean.shape == (Xt.shape[0], 3)
    assert torch.isfinite(mean).all() and torch.isfinite(var).all()
    # the float64 model is untouched by the float32 copy
    assert gp.gpytorch_model().covar_module.inducing_points.dtype == torch.float64


# ---------------------------------------------------------------------------- training objective
def _perturbed_model(approx: str, shared: bool, ard: bool, seed: int = 0):
    """A model as ``fit`` builds it (N=100, d=3, D=3, m=15), its parameters moved off the init."""
    g = torch.Generator().manual_seed(seed)
    X, Y, _ = _data(n=100, d=3, D=3, seed=seed)
    gp = SparseGP(num_inducing=15, approximation=approx, shared_kernel=shared, ard=ard)
    Xs = (X - X.mean(0)) / X.std(0)
    Ys = (Y - Y.mean(0)) / Y.std(0)
    model = gp._build_model(Xs, Ys, _init_inducing(Xs, 15, seed), 1e-6)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return model.train()


@pytest.mark.parametrize("chunk_size", [None, 7])
@pytest.mark.parametrize("ard", [True, False])
@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("approx", ["fitc", "vfe"])
def test_direct_evidence_and_gradient_match_gpytorch(approx, shared, ard, chunk_size):
    model = _perturbed_model(approx, shared, ard)
    params = [p for p in model.parameters() if p.requires_grad]
    train_x, train_y = model.train_inputs[0], model.train_targets
    with gpytorch.settings.max_cholesky_size(10**6):
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        ref = mll(model(train_x), train_y)  # (D,): FITC evidence / VFE bound incl. trace term
    ref_grads = torch.autograd.grad(ref.sum(), params)
    direct = SparseGPMarginalLogLikelihood(model.likelihood, model, chunk_size=chunk_size)
    for args in ((), (train_x[0], train_y)):  # the model's (D, N, d) inputs, or (N, d)
        val = direct(*args)
        assert val.shape == ref.shape == (3,)
        _close(val.detach(), ref.detach(), ref.detach().abs(), RTOL_EVIDENCE)
        grads = torch.autograd.grad(val.sum(), params)
        for p, gr, gr_ref in zip(params, grads, ref_grads, strict=True):
            err = float((gr - gr_ref).abs().max() / gr_ref.abs().max())
            assert err <= RTOL_EVIDENCE, (tuple(p.shape), err)


def test_fit_trains_without_gpytorch_forward(monkeypatch):
    # the training loop uses only the direct evidence (GPyTorch's is the slow N > 800 path)
    def boom(*args, **kwargs):
        raise AssertionError("GPyTorch model evaluated during fit")

    monkeypatch.setattr(_SparseGPModel, "__call__", boom)
    for approx in ("fitc", "vfe"):
        X, Y, _ = _data(n=30)
        gp = SparseGP(num_inducing=6, approximation=approx, iterations=3).fit(X, Y)
        assert math.isfinite(gp.final_loss)


def test_fit_sets_and_restores_num_threads(monkeypatch):
    seen = []
    real = SparseGP._fit

    def spy(self, X, Y, init=None):
        seen.append(torch.get_num_threads())
        return real(self, X, Y, init)

    monkeypatch.setattr(SparseGP, "_fit", spy)
    X, Y, _ = _data(n=20)
    before = torch.get_num_threads()  # 1 in these tests (conftest)
    for threads in (2, None, 1):
        SparseGP(num_inducing=4, iterations=2, num_threads=threads).fit(X, Y)
        assert torch.get_num_threads() == before
    assert seen == [2, before, 1]


# ---------------------------------------------------------------------------- closed forms
def _dense_reference(gp: SparseGP, X, Y, Xt, approx: str, output: int):
    """Predictive (raw units, noisy) of one output from the dense N x N formulas in numpy."""
    c = gp.cache
    k = 0 if c.num_kernels == 1 else output
    xs = ((X - c.x_shift) / c.x_scale).numpy()
    xt = ((Xt - c.x_shift) / c.x_scale).numpy()
    r = ((Y[:, output] - c.y_shift[output]) / c.y_scale[output]).numpy()  # y - c, standardised
    ell = c.lengthscale[k].numpy()
    Z = c.Zs[k].numpy() * ell
    sf2, sn2 = float(c.outputscale[output]), float(c.noise[output])

    def kern(a, b):
        a, b = a / ell, b / ell
        return sf2 * np.exp(-0.5 * ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))

    Kuu = kern(Z, Z) + gp.jitter_used * sf2 * np.eye(len(Z))
    Kuf, Kus = kern(Z, xs), kern(Z, xt)
    Qff = Kuf.T @ np.linalg.solve(Kuu, Kuf)
    Qsf = Kus.T @ np.linalg.solve(Kuu, Kuf)
    if approx == "fitc":  # Snelson & Ghahramani 2006: Lambda = diag(K_ff - Q_ff) + sn2
        cov = Qff + np.diag(np.clip(sf2 - np.diag(Qff), 0.0, None) + sn2)
    else:  # Titsias 2009 (SGPR): Q_ff + sn2 I, exact k** at test points
        cov = Qff + sn2 * np.eye(len(xs))
    mean = Qsf @ np.linalg.solve(cov, r)
    var = sf2 - np.einsum("ij,ji->i", Qsf, np.linalg.solve(cov, Qsf.T)) + sn2
    ys, yc = float(c.y_scale[output]), float(c.y_shift[output])
    return yc + ys * mean, ys**2 * var


def test_cache_matches_dense_closed_form(fitted):
    gp, X, Y, Xt = fitted
    mean, var = gp.predict(Xt)
    for j in range(Y.shape[1]):
        ref_mean, ref_var = (
            torch.from_numpy(a) for a in _dense_reference(gp, X, Y, Xt, gp.approximation, j)
        )
        _close(var[:, j], ref_var, ref_var, RTOL64)
        _close(mean[:, j], ref_mean, ref_mean.abs() + ref_var.sqrt(), RTOL64)


def test_q_root_and_q_agree(fitted):
    gp, *_ = fitted
    c = gp.cache
    torch.testing.assert_close(
        c.Q_root @ c.Q_root.transpose(-1, -2), c.Q, rtol=1e-8, atol=1e-8 * float(c.Q.abs().max())
    )


# ---------------------------------------------------------------------------- fitting quality
@pytest.mark.parametrize("approx", ["fitc", "vfe"])
def test_recovers_sine_with_calibrated_variance(approx):
    g = torch.Generator().manual_seed(1)
    noise = 0.1

    def f(x):
        return torch.sin(2.0 * x[:, :1])

    X = torch.rand(200, 1, generator=g, dtype=torch.float64) * 6.0 - 3.0
    Y = f(X) + noise * torch.randn(200, 1, generator=g, dtype=torch.float64)
    Xt = torch.rand(400, 1, generator=g, dtype=torch.float64) * 5.6 - 2.8
    Yt = f(Xt) + noise * torch.randn(400, 1, generator=g, dtype=torch.float64)
    gp = SparseGP(num_inducing=20, approximation=approx, iterations=150).fit(X, Y)
    mean, var = gp.predict(Xt)
    rmse = float((mean - f(Xt)).square().mean().sqrt())
    assert rmse < 0.05, rmse
    assert abs(math.sqrt(float(gp.cache.noise[0])) * float(gp.cache.y_scale[0]) - noise) < 0.03
    z = (Yt - mean) / var.sqrt()
    assert 0.5 < float(z.var()) < 2.0, float(z.var())


def test_fit_is_deterministic():
    X, Y, Xt = _data(seed=3)
    a = SparseGP(num_inducing=8, iterations=15).fit(X, Y)
    b = SparseGP(num_inducing=8, iterations=15).fit(X, Y)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key


def test_lbfgs_and_no_ard_and_raw_units():
    X, Y, Xt = _data(seed=4)
    gp = SparseGP(num_inducing=8, iterations=15, optimizer="lbfgs", ard=False, standardise=False)
    gp.fit(X, Y)
    assert gp.cache.lengthscale.shape == (3, 2)
    assert torch.all(gp.cache.lengthscale[:, 0] == gp.cache.lengthscale[:, 1])
    mean, var = gp.predict(Xt)
    ref_mean, ref_var = gp.gpytorch_predict(Xt)
    _close(var, ref_var, ref_var, RTOL64)
    _close(mean, ref_mean, ref_mean.abs() + ref_var.sqrt(), RTOL64)


def test_standardize_is_the_former_spelling_of_standardise():
    X, Y, _ = _data(seed=4)
    assert SparseGP().standardise is True
    old = SparseGP(num_inducing=8, iterations=5, standardize=False)
    new = SparseGP(num_inducing=8, iterations=5, standardise=False)
    assert old.standardise is False
    old.fit(X, Y)
    new.fit(X, Y)
    for key, value in new.state_dict().items():
        assert torch.equal(value, old.state_dict()[key]), key
    assert SparseGP(standardise=False, standardize=False).standardise is False
    with pytest.raises(ConfigError, match="contradict"):
        SparseGP(standardise=True, standardize=False)


# ---------------------------------------------------------------------------- robustness
def _near_duplicates():
    g = torch.Generator().manual_seed(0)
    base = torch.tensor([[0.0], [1.0], [2.5]], dtype=torch.float64)
    X = base.repeat(4, 1) + 1e-9 * torch.randn(12, 1, generator=g, dtype=torch.float64)
    X = torch.cat([X, X])  # and exact duplicates
    Y = torch.cat([torch.sin(X), torch.full_like(X, 2.0)], -1)  # second output constant
    return X, Y


def test_duplicates_and_constant_output_default_jitter():
    X, Y = _near_duplicates()
    gp = SparseGP(num_inducing=20, iterations=30).fit(X, Y)
    assert gp.cache.num_inducing == 12  # capped at the number of unique inputs
    for dtype in (torch.float64, torch.float32):
        mean, var = gp.predict(X.to(dtype))
        assert torch.isfinite(mean).all() and (var > 0).all()
        torch.testing.assert_close(mean[:, 1], torch.full_like(mean[:, 1], 2.0), rtol=0, atol=1e-3)


@pytest.mark.parametrize("approx", ["fitc", "vfe"])
def test_jitter_escalation_warns_and_works(approx):
    X, Y = _near_duplicates()
    gp = SparseGP(num_inducing=20, iterations=20, jitter=1e-18, approximation=approx, name="node_a")
    with pytest.warns(JitterWarning, match="node_a: Cholesky"):
        gp.fit(X, Y)
    assert gp.jitter_used > 1e-18
    mean, var = gp.predict(X)
    ref_mean, ref_var = gp.gpytorch_predict(X)
    assert torch.isfinite(mean).all() and (var > 0).all()
    _close(mean, ref_mean, ref_mean.abs() + ref_var.sqrt(), 1e-4)


def test_jitter_limit_raises_model_fit_error_naming_node():
    X, Y = _near_duplicates()
    gp = SparseGP(num_inducing=20, iterations=5, jitter=1e-18, max_jitter=1e-17, name="ball_model")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", JitterWarning)
        with pytest.raises(ModelFitError, match="ball_model"):
            gp.fit(X, Y)


def test_non_finite_data_raises_value_error_with_count():
    X, Y, _ = _data()
    X = X.clone()
    X[3, 0] = float("nan")
    X[5, 1] = float("inf")
    with pytest.raises(NonFiniteDataError, match=r"hand_model: X contains 2 non-finite") as info:
        SparseGP(name="hand_model").fit(X, Y)
    assert isinstance(info.value, ValueError)
    Y = Y.clone()
    Y[0, 0] = float("nan")
    with pytest.raises(ValueError, match="Y contains 1 non-finite"):
        SparseGP().fit(X.nan_to_num(), Y)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"num_inducing": 0}, "num_inducing"),
        ({"num_inducing": 2.5}, "num_inducing"),
        ({"approximation": "dtc"}, "approximation"),
        ({"iterations": -1}, "iterations"),
        ({"lr": 0.0}, "lr"),
        ({"jitter": -1e-6}, "jitter"),
        ({"jitter": 1e-3, "max_jitter": 1e-4}, "max_jitter"),
        ({"optimizer": "sgd"}, "optimizer"),
        ({"ard": 1}, "ard"),
        ({"name": ""}, "name"),
        ({"num_threads": 0}, "num_threads"),
    ],
)
def test_config_validation(kwargs, word):
    with pytest.raises(ConfigError, match=word):
        SparseGP(**kwargs)


def test_shape_errors(fitted):
    gp, X, Y, _ = fitted
    with pytest.raises(ShapeError, match=r"expected \(B\.\.\., 2\)"):
        gp.predict(torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="noise"):
        gp.sample(torch.zeros(4, 2, dtype=torch.float64), torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match="Y"):
        SparseGP().fit(X, Y[:-1])
    with pytest.raises(ModelFitError, match="before fit"):
        SparseGP(name="n").predict(torch.zeros(1, 2))


# ---------------------------------------------------------------------------- fast-path API
def test_batch_shapes_workspace_and_sampling(fitted):
    gp, _, _, Xt = fitted
    c32 = gp.cache.to(dtype=torch.float32)
    x = Xt[:24].float().reshape(2, 3, 4, 2)
    ws = PredictWorkspace()
    mean, var = cached_predict(c32, x, workspace=ws)
    assert mean.shape == var.shape == (2, 3, 4, 3)
    flat_mean, flat_var = cached_predict(c32, x.reshape(-1, 2), workspace=ws)
    torch.testing.assert_close(mean.reshape(-1, 3), flat_mean)
    torch.testing.assert_close(var.reshape(-1, 3), flat_var)
    # the workspace is reused with a different size and never aliases the results
    small_mean, _ = cached_predict(c32, x.reshape(-1, 2)[:5], workspace=ws)
    torch.testing.assert_close(small_mean, flat_mean[:5])
    torch.testing.assert_close(cached_predict(c32, x)[0], mean)
    # chunking gives the same numbers (up to float32 GEMM blocking)
    for chunk in (1, 7, 24, 1000):
        cm, cv = cached_predict(c32, x, workspace=ws, chunk_size=chunk)
        _close(cv, var, var, TOL32)
        _close(cm, mean, mean.abs() + var.sqrt(), TOL32)
    with pytest.raises(ConfigError, match="chunk_size"):
        cached_predict(c32, x, chunk_size=0)
    # ... and shared by caches of another shape in between
    other = SparseGP(num_inducing=5, iterations=3).fit(*_data(n=20, d=3, D=2)[:2])
    cached_predict(other.cache.to(dtype=torch.float32), torch.zeros(24, 3), workspace=ws)
    torch.testing.assert_close(cached_predict(c32, x, workspace=ws)[0], mean)
    noise = torch.randn(2, 3, 4, 3)
    s = gp.sample(x, noise)
    torch.testing.assert_close(s, mean + var.sqrt() * noise)
    lat_mean, lat_var = gp.predict(x, include_noise=False)
    torch.testing.assert_close(
        var - lat_var, gp.cache.noise.float() * gp.cache.y_scale.float() ** 2 + 0 * var
    )


def test_cached_mean_is_the_predictive_mean_against_gpytorch(fitted):
    """The mean-only path (a roll-out with sample_scale 0) gives GPyTorch's predictive mean,
    in float64 and float32, for batch shapes, with and without a workspace."""
    gp, X, _, Xt = fitted
    ref_mean, ref_var = gp.gpytorch_predict(Xt)
    scale = ref_mean.abs() + ref_var.sqrt()
    _close(cached_mean(gp.cache, Xt), ref_mean, scale, RTOL64)
    c32 = gp.cache.to(dtype=torch.float32)
    ws = PredictWorkspace()
    m32 = cached_mean(c32, Xt.float().reshape(4, 10, 2), workspace=ws)
    assert m32.shape == (4, 10, 3) and m32.dtype == torch.float32
    _close(m32.reshape(40, 3).double(), ref_mean, scale, TOL32)
    both = cached_mean(c32, Xt.float(), workspace=ws), cached_predict(c32, Xt.float())[0]
    _close(both[0].double(), both[1].double(), scale, 1e-3)  # float32 sums in another order (~4e-5)
    with pytest.raises(ShapeError, match="X has shape"):
        cached_mean(gp.cache, torch.zeros(5, 3, dtype=torch.float64))


def test_shared_kernel_equals_independent_for_identical_outputs():
    g = torch.Generator().manual_seed(2)
    X = torch.rand(50, 2, generator=g, dtype=torch.float64) * 4 - 2
    y = torch.sin(X[:, :1] * 1.5) + 0.05 * torch.randn(50, 1, generator=g, dtype=torch.float64)
    Y = y.repeat(1, 3)
    Xt = torch.rand(30, 2, generator=g, dtype=torch.float64) * 4 - 2
    ind = SparseGP(num_inducing=10, iterations=40).fit(X, Y)
    sh = SparseGP(num_inducing=10, iterations=40, shared_kernel=True).fit(X, Y)
    assert sh.cache.num_kernels == 1 and sh.cache.Q.shape == (1, 10, 10)
    assert ind.cache.num_kernels == 3
    m1, v1 = ind.predict(Xt)
    m2, v2 = sh.predict(Xt)
    # Adam is (nearly) invariant to the D-fold gradient scale of the shared model
    _close(v2, v1, v1, 1e-3)
    _close(m2, m1, m1.abs() + v1.sqrt(), 1e-3)
    torch.testing.assert_close(m2[:, 0], m2[:, 2])


def test_cache_round_trip_weights_only(tmp_path, fitted):
    gp, _, _, Xt = fitted
    path = tmp_path / "gp.pt"
    torch.save(gp.state_dict(), path)
    state = torch.load(path, weights_only=True)
    again = SparseGP.from_cache(state, name="loaded")
    for a, b in zip(gp.predict(Xt), again.predict(Xt), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ModelFitError, match="loaded"):
        again.gpytorch_predict(Xt)
    cache = PredictiveCache.from_dict(state).to(dtype=torch.float32)
    assert cache.Q.dtype == torch.float32 and cache.shared == gp.shared_kernel
    bad = dict(state)
    del bad["Q_root"]
    with pytest.raises(ShapeError, match="Q_root"):
        PredictiveCache.from_dict(bad)
    bad = dict(state, alpha=state["alpha"][:, :-1])
    with pytest.raises(ShapeError, match="alpha"):
        PredictiveCache.from_dict(bad)
