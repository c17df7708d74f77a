"""Tests of gpreps.models.moment_matching against independent references.

References and tolerances:

* ``SEGP.predict`` / ``log_marginal_likelihood`` vs a GPyTorch ``ExactGP`` with the same SE-ARD
  hyper-parameters (Cholesky path, float64): ``rtol 1e-6`` (observed ~1e-12).
* ``SEGP.moment_match`` and ``gaussian_sin`` vs Monte Carlo through the same GP / function:
  every entry of the mean, covariance and input-output covariance within ``Z_MAX = 5``
  standard errors of its MC estimate, the standard error estimated from the same samples
  (``std(h) / sqrt(n)`` of the summand ``h`` of each estimator). With ~100 compared entries
  a false alarm has probability ~1e-4; a wrong term (e.g. no ``E[var]``, ``ell`` for ``ell^2``,
  a missing ``|R|^{-1/2}``) is off by tens to thousands of standard errors.
* ``S -> 1e-10 I``: exactly the deterministic prediction (``M = mean(m)``,
  ``diag Sig = var(m)``, ``V = d mean / dm``) to ``1e-6``.
* Gradients: ``torch.autograd.gradcheck`` (float64, default tolerances).
"""

from __future__ import annotations

import math

import gpytorch
import pytest
import torch

from gpreps.errors import ConfigError, NonFiniteError, ShapeError
from gpreps.models.moment_matching import (
    SEGP,
    expected_quadratic_cost,
    gaussian_sin,
    linear_gaussian,
)

DT = torch.float64
Z_MAX = 5.0


# --------------------------------------------------------------------------- helpers
def random_gp(seed: int, N: int, D: int, E: int, *, mean: bool = False) -> SEGP:
    """A GP on random smooth data with random (not fitted) hyper-parameters."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(N, D, generator=g, dtype=DT)
    W = torch.randn(D, E, generator=g, dtype=DT)
    Y = (
        torch.sin(X @ W)
        + 0.5 * torch.cos(X[:, :1] * 2.0)
        + 0.05 * torch.randn(N, E, generator=g, dtype=DT)
    )
    if mean:
        Y = Y + torch.arange(1, E + 1, dtype=DT)
    log_ell = torch.log(math.sqrt(D) * (0.6 + 0.8 * torch.rand(E, D, generator=g, dtype=DT)))
    log_sf2 = torch.log(0.5 + 1.5 * torch.rand(E, generator=g, dtype=DT))
    log_sn2 = torch.log(0.005 + 0.03 * torch.rand(E, generator=g, dtype=DT))
    c = Y.mean(0) if mean else None
    return SEGP(X, Y, log_ell, log_sf2, log_sn2, mean=c)


def random_gaussian(g: torch.Generator, D: int, center: torch.Tensor, size: float):
    m = center + 0.3 * torch.randn(D, generator=g, dtype=DT)
    G = torch.randn(D, D, generator=g, dtype=DT) * (size / math.sqrt(D))
    S = G @ G.T + 0.02 * size**2 * torch.eye(D, dtype=DT)
    return m, S


def z_scores(estimate, exact, summands):
    """|exact - mean(h)| / (std(h) / sqrt(n)), ``summands`` (n, ...)."""
    n = summands.shape[0]
    se = summands.std(0) / math.sqrt(n)
    return (exact - estimate).abs() / se.clamp_min(1e-14)


def mc_moments(gp: SEGP, m, S, n: int, seed: int):
    """MC mean, covariance and Cov[x, f] of f(x), x ~ N(m, S), with per-entry z-score summands."""
    g = torch.Generator().manual_seed(seed)
    Lc = torch.linalg.cholesky(S)
    x = m + torch.randn(n, m.shape[0], generator=g, dtype=DT) @ Lc.T  # (n, D)
    mu, var = gp.predict(x)  # (n, E)
    mbar = mu.mean(0)
    dmu = mu - mbar
    h_cov = dmu[:, :, None] * dmu[:, None, :] + torch.diag_embed(var)  # law of total covariance
    h_xf = (x - m)[:, :, None] * dmu[:, None, :]  # (n, D, E)
    return (mbar, mu), (h_cov.mean(0), h_cov), (h_xf.mean(0), h_xf)


# --------------------------------------------------------------------------- GPyTorch reference
class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, X, y, likelihood, D):
        super().__init__(X, y, likelihood)
        self.mean_module = gpytorch.means.ConstantMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=D))

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _gpytorch_output(gp: SEGP, a: int):
    lik = gpytorch.likelihoods.GaussianLikelihood().to(DT)
    model = _ExactGP(gp.X, gp.Y[:, a], lik, gp.D).to(DT)
    model.mean_module.constant.data.fill_(float(gp.mean[a]))
    model.covar_module.base_kernel.lengthscale = gp.ell[a].reshape(1, -1)
    model.covar_module.outputscale = gp.sf2[a]
    lik.noise = gp.sn2[a].reshape(1)
    return model, lik


@pytest.mark.parametrize("with_mean", [False, True])
def test_predict_and_evidence_equal_gpytorch(with_mean):
    gp = random_gp(0, 40, 3, 2, mean=with_mean)
    g = torch.Generator().manual_seed(1)
    xs = 1.5 * torch.randn(25, 3, generator=g, dtype=DT)
    mu, var = gp.predict(xs)
    mu_n, var_n = gp.predict(xs, noise=True)
    lml = gp.log_marginal_likelihood()
    for a in range(gp.E):
        model, lik = _gpytorch_output(gp, a)
        model.train()
        lik.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
        ref_lml = mll(model(gp.X), gp.Y[:, a]) * gp.N  # GPyTorch divides by N
        torch.testing.assert_close(lml[a], ref_lml.detach(), rtol=1e-6, atol=1e-8)
        model.eval()
        lik.eval()
        with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
            post = model(xs)
            ref_mu, ref_var = post.mean, post.variance
        scale = ref_mu.abs() + ref_var.sqrt()
        assert ((mu[:, a] - ref_mu).abs() / scale).max() < 1e-6
        torch.testing.assert_close(var[:, a], ref_var, rtol=1e-6, atol=1e-10)
        torch.testing.assert_close(var_n[:, a], ref_var + gp.sn2[a], rtol=1e-6, atol=1e-10)
        torch.testing.assert_close(mu_n[:, a], mu[:, a])


# --------------------------------------------------------------------------- fitting
def _smooth_data(seed, N, noise_std):
    g = torch.Generator().manual_seed(seed)
    X = 2.0 * torch.rand(N, 2, generator=g, dtype=DT) - 1.0
    F = torch.stack(
        [torch.sin(3.0 * X[:, 0]) + X[:, 1] ** 2, torch.cos(2.0 * X[:, 0] * X[:, 1])], 1
    )
    return X, F, F + torch.tensor(noise_std, dtype=DT) * torch.randn(N, 2, generator=g, dtype=DT)


def test_fit_increases_evidence_and_recovers_noise():
    noise_std = [0.1, 0.3]
    X, _, Y = _smooth_data(3, 150, noise_std)
    gp = SEGP.fit(X, Y, iterations=60)
    log_ell, log_sf2, log_sn2, c = SEGP.initial_hyperparameters(X, Y)
    gp0 = SEGP(X, Y, log_ell, log_sf2, log_sn2, mean=c)
    assert gp.log_marginal_likelihood().sum() > gp0.log_marginal_likelihood().sum() + 10.0
    ratio = gp.sn2 / torch.tensor(noise_std, dtype=DT) ** 2
    assert ((ratio > 0.6) & (ratio < 1.6)).all(), ratio
    # a stationary point of the raw-unit evidence (the internal standardisation is exact)
    params = [t.clone().requires_grad_(True) for t in (gp.log_ell, gp.log_sf2, gp.log_sn2)]
    from gpreps.models.moment_matching import _lml

    _lml(gp.X, gp.Y, gp.mean, *params).sum().backward()
    assert max(float(p.grad.abs().max()) for p in params) < 1e-3


def test_fit_is_equivariant_under_units_and_keeps_noise_floor():
    X, F, Y = _smooth_data(4, 40, [0.05, 0.05])
    gp = SEGP.fit(X, Y, iterations=40, prior_mean="data")
    gp2 = SEGP.fit(10.0 * X + 3.0, 5.0 * Y - 7.0, iterations=40, prior_mean="data")
    torch.testing.assert_close(gp2.ell, 10.0 * gp.ell, rtol=1e-4, atol=0)
    torch.testing.assert_close(gp2.sf2, 25.0 * gp.sf2, rtol=1e-4, atol=0)
    torch.testing.assert_close(gp2.sn2, 25.0 * gp.sn2, rtol=1e-4, atol=0)
    torch.testing.assert_close(gp2.mean, 5.0 * gp.mean - 7.0)
    # noise-free data with duplicated inputs: the floor keeps K + sn2 I positive definite
    Xd = torch.cat([X[:20], X[:20]])
    Fd = torch.cat([F[:20], F[:20]])
    gpd = SEGP.fit(Xd, Fd, iterations=40)
    floor = 1e-6 * (Fd**2).mean(0)
    assert (gpd.sn2 >= floor * (1 - 1e-9)).all()
    assert torch.isfinite(gpd.beta).all() and torch.isfinite(gpd.iK).all()


def test_max_snr_bounds_the_noise_free_fit_and_leaves_a_noisy_one():
    """max_snr: noise-free data drive sf / sn to thousands without it and to about the bound
    with it (a soft bound: within 2x); data whose real sf / sn is ~10 fit the same with it
    (the penalty (log 10 / log 500)^30 ~ 1e-13 is nothing), at the stationary point of the
    unpenalised evidence."""
    X, F, Y = _smooth_data(5, 60, [0.1, 0.1])
    free = SEGP.fit(X, F, iterations=80)
    capped = SEGP.fit(X, F, iterations=80, max_snr=100.0)
    snr = lambda gp: (gp.sf2 / gp.sn2).sqrt()  # noqa: E731
    assert (snr(free) > 1000).all(), snr(free)
    assert ((snr(capped) > 50) & (snr(capped) < 200)).all(), snr(capped)
    noisy = SEGP.fit(X, Y, iterations=80)
    noisy_capped = SEGP.fit(X, Y, iterations=80, max_snr=500.0)
    assert (snr(noisy) < 100).all(), snr(noisy)
    for a, b in ((noisy.log_ell, noisy_capped.log_ell), (noisy.sn2, noisy_capped.sn2)):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8)
    with pytest.raises(ConfigError, match="max_snr=1.0 is out of range"):
        SEGP.fit(X, Y, max_snr=1.0)


# --------------------------------------------------------------------------- moment matching
MC_CASES = [  # (seed, N, D, E, with_mean, input size)
    (10, 30, 2, 3, False, 0.6),
    (11, 80, 5, 1, True, 0.8),
    (12, 55, 5, 3, True, 0.5),
]


@pytest.mark.parametrize("seed,N,D,E,with_mean,size", MC_CASES)
def test_moment_match_equals_monte_carlo(seed, N, D, E, with_mean, size):
    gp = random_gp(seed, N, D, E, mean=with_mean)
    g = torch.Generator().manual_seed(seed + 100)
    m, S = random_gaussian(g, D, gp.X[0], size)
    M, Sig, V = gp.moment_match(m, S)
    assert M.shape == (E,) and Sig.shape == (E, E) and V.shape == (D, E)
    (mc_m, hm), (mc_c, hc), (mc_xf, hxf) = mc_moments(gp, m, S, 100_000, seed + 200)
    z_m = z_scores(mc_m, M, hm)
    z_c = z_scores(mc_c, Sig, hc)
    z_x = z_scores(mc_xf, S @ V, hxf)
    worst = max(float(z_m.max()), float(z_c.max()), float(z_x.max()))
    print(f"case {seed}: max z mean {z_m.max():.2f} cov {z_c.max():.2f} xf {z_x.max():.2f}")
    assert worst < Z_MAX, (z_m, z_c, z_x)
    # the moments are not trivially small: the test has power
    assert float(torch.linalg.eigvalsh(Sig).min()) > 0


def test_moment_match_with_point_input_is_predict():
    gp = random_gp(20, 35, 3, 3, mean=True)
    m = gp.X[2] + 0.1
    M, Sig, V = gp.moment_match(m, 1e-10 * torch.eye(3, dtype=DT))
    mu, var = gp.predict(m[None])
    torch.testing.assert_close(M, mu[0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(Sig, torch.diag(var[0]), rtol=1e-6, atol=1e-6)
    mr = m.clone().requires_grad_(True)
    jac = torch.autograd.functional.jacobian(lambda x: gp.predict(x[None])[0][0], mr)  # (E, D)
    torch.testing.assert_close(V, jac.T, rtol=1e-6, atol=1e-6)
    # S = 0 exactly is allowed (no S^-1 anywhere)
    M0, Sig0, V0 = gp.moment_match(m, torch.zeros(3, 3, dtype=DT))
    torch.testing.assert_close(M0, mu[0], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(torch.diagonal(Sig0), var[0], rtol=1e-9, atol=1e-9)


def test_moment_match_batch_equals_single_calls():
    gp = random_gp(30, 25, 2, 3, mean=True)
    g = torch.Generator().manual_seed(31)
    ms, Ss = zip(*[random_gaussian(g, 2, gp.X[i], 0.7) for i in range(6)])
    m = torch.stack(ms).reshape(2, 3, 2)
    S = torch.stack(Ss).reshape(2, 3, 2, 2)
    M, Sig, V = gp.moment_match(m, S)
    assert M.shape == (2, 3, 3) and Sig.shape == (2, 3, 3, 3) and V.shape == (2, 3, 2, 3)
    for i in range(2):
        for j in range(3):
            Mi, Sigi, Vi = gp.moment_match(m[i, j], S[i, j])
            torch.testing.assert_close(M[i, j], Mi, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(Sig[i, j], Sigi, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(V[i, j], Vi, rtol=1e-12, atol=1e-12)


def test_moment_match_gradcheck():
    gp = random_gp(40, 8, 2, 2, mean=True)
    g = torch.Generator().manual_seed(41)
    m, S = random_gaussian(g, 2, gp.X[1], 0.6)
    m = m.requires_grad_(True)
    S = S.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m_, S_: gp.moment_match(m_, S_), (m, S))
    mb = torch.stack([m.detach(), m.detach() + 0.5]).requires_grad_(True)
    Sb = torch.stack([S.detach(), 0.5 * S.detach()]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m_, S_: gp.moment_match(m_, S_), (mb, Sb))


# --------------------------------------------------------------------------- the other pieces
def test_gaussian_sin_equals_monte_carlo():
    g = torch.Generator().manual_seed(50)
    U = 3
    m = torch.tensor([0.3, -1.2, 2.0], dtype=DT)
    G = torch.randn(U, U, generator=g, dtype=DT)
    S = 0.5 * G @ G.T + 0.1 * torch.eye(U, dtype=DT)
    scale = torch.tensor([1.0, 2.5, 0.7], dtype=DT)
    mean, cov, C = gaussian_sin(m, S, scale)
    n = 400_000
    x = m + torch.randn(n, U, generator=g, dtype=DT) @ torch.linalg.cholesky(S).T
    y = scale * torch.sin(x)
    ybar = y.mean(0)
    dy = y - ybar
    h_cov = dy[:, :, None] * dy[:, None, :]
    h_xy = (x - m)[:, :, None] * dy[:, None, :]
    z = [
        z_scores(ybar, mean, y).max(),
        z_scores(h_cov.mean(0), cov, h_cov).max(),
        z_scores(h_xy.mean(0), S @ C, h_xy).max(),
    ]
    print(f"gaussian_sin: max z mean {z[0]:.2f} cov {z[1]:.2f} xy {z[2]:.2f}")
    assert max(float(v) for v in z) < Z_MAX
    # a scalar scale and a batch
    mb = torch.stack([m, -m])
    Sb = torch.stack([S, 0.3 * S])
    mean_b, cov_b, C_b = gaussian_sin(mb, Sb, 2.0)
    mean1, cov1, C1 = gaussian_sin(-m, 0.3 * S, torch.full((U,), 2.0, dtype=DT))
    torch.testing.assert_close(mean_b[1], mean1)
    torch.testing.assert_close(cov_b[1], cov1)
    torch.testing.assert_close(C_b[1], C1)


def test_gaussian_sin_gradcheck():
    g = torch.Generator().manual_seed(51)
    m = torch.randn(3, generator=g, dtype=DT).requires_grad_(True)
    G = torch.randn(3, 3, generator=g, dtype=DT)
    S = (0.4 * G @ G.T + 0.1 * torch.eye(3, dtype=DT)).requires_grad_(True)
    scale = torch.tensor([1.0, 2.0, 0.5], dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(gaussian_sin, (m, S, scale))


def test_linear_gaussian_and_quadratic_cost():
    g = torch.Generator().manual_seed(60)
    D, U = 3, 2
    m = torch.randn(D, generator=g, dtype=DT)
    G = torch.randn(D, D, generator=g, dtype=DT)
    S = G @ G.T + 0.1 * torch.eye(D, dtype=DT)
    K = torch.randn(U, D, generator=g, dtype=DT)
    k = torch.randn(U, generator=g, dtype=DT)
    mean, cov = linear_gaussian(m, S, K, k)
    # reference: the affine map x -> [x, K x + k] = A x + b
    A = torch.cat([torch.eye(D, dtype=DT), K])
    b = torch.cat([torch.zeros(D, dtype=DT), k])
    torch.testing.assert_close(mean, A @ m + b)
    torch.testing.assert_close(cov, A @ S @ A.T)
    mb, cb = linear_gaussian(torch.stack([m, 2 * m]), torch.stack([S, S]), K, k)
    torch.testing.assert_close(mb[1], A @ (2 * m) + b)
    torch.testing.assert_close(cb[0], cov)
    # E[x^T Q x] vs Monte Carlo (and batched)
    Q = torch.randn(D, D, generator=g, dtype=DT)
    Q = Q @ Q.T
    c = expected_quadratic_cost(m, S, Q)
    x = m + torch.randn(200_000, D, generator=g, dtype=DT) @ torch.linalg.cholesky(S).T
    h = ((x @ Q) * x).sum(-1)
    assert float(z_scores(h.mean(), c, h)) < Z_MAX
    cb2 = expected_quadratic_cost(torch.stack([m, m]), torch.stack([S, 2 * S]), Q)
    torch.testing.assert_close(cb2[0], c)
    torch.testing.assert_close(cb2[1], m @ Q @ m + 2 * torch.trace(Q @ S))


# --------------------------------------------------------------------------- bad input
def test_bad_inputs_name_the_argument():
    X = torch.randn(10, 2, dtype=DT)
    Y = torch.randn(10, 3, dtype=DT)
    le, lf, ln = (
        torch.zeros(3, 2, dtype=DT),
        torch.zeros(3, dtype=DT),
        torch.full((3,), -3.0, dtype=DT),
    )
    with pytest.raises(ShapeError, match="^X has"):
        SEGP(X[:, 0], Y, le, lf, ln)
    with pytest.raises(ShapeError, match="^Y has"):
        SEGP(X, Y[:9], le, lf, ln)
    with pytest.raises(ShapeError, match="^log_ell has"):
        SEGP(X, Y, le.T, lf, ln)
    with pytest.raises(ShapeError, match="^log_sn2 has"):
        SEGP(X, Y, le, lf, ln[:2])
    Ybad = Y.clone()
    Ybad[3, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="^Y has"):
        SEGP(X, Ybad, le, lf, ln)
    with pytest.raises(NonFiniteError, match="^Y has"):
        SEGP.fit(X, Ybad)
    with pytest.raises(ShapeError, match="^Y has"):
        SEGP.fit(X, Y[:, 0])
    Xbad = X.clone()
    Xbad[0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match="^X has"):
        SEGP.fit(Xbad, Y)
    gp = SEGP(X, Y, le, lf, ln)
    with pytest.raises(ShapeError, match="^x has"):
        gp.predict(torch.zeros(4, 3, dtype=DT))
    with pytest.raises(ShapeError, match="^m has"):
        gp.moment_match(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT))
    with pytest.raises(ShapeError, match="^S has"):
        gp.moment_match(torch.zeros(2, dtype=DT), torch.eye(3, dtype=DT))
    with pytest.raises(ShapeError, match="^S has"):
        gp.moment_match(torch.zeros(4, 2, dtype=DT), torch.eye(2, dtype=DT))
    Sn = torch.eye(2, dtype=DT)
    Sn[0, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="^S has"):
        gp.moment_match(torch.zeros(2, dtype=DT), Sn)
    with pytest.raises(NonFiniteError, match="^m has"):
        gp.moment_match(torch.tensor([0.0, float("nan")], dtype=DT), torch.eye(2, dtype=DT))
    with pytest.raises(ShapeError, match="^scale has"):
        gaussian_sin(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT), torch.ones(2, dtype=DT))
    with pytest.raises(ShapeError, match="^S has"):
        gaussian_sin(torch.zeros(3, dtype=DT), torch.eye(2, dtype=DT))
    with pytest.raises(ShapeError, match="^K has"):
        linear_gaussian(
            torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT), torch.zeros(2, 2), torch.zeros(2)
        )
    with pytest.raises(ShapeError, match="^k has"):
        linear_gaussian(
            torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT), torch.zeros(2, 3), torch.zeros(3)
        )
    with pytest.raises(ShapeError, match="^Q has"):
        expected_quadratic_cost(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT), torch.eye(2))


def test_gaussian_sin_stays_finite_for_huge_variances():
    """A controller far outside the data gives huge input variances: sin(x) then has mean ~0
    and variance ~scale^2 / 2, with finite gradients (no inf * 0 in the covariance)."""
    m = torch.tensor([0.3, -1.0], dtype=torch.float64, requires_grad=True)
    S = torch.tensor([[1e4, 5e3], [5e3, 1e4]], dtype=torch.float64, requires_grad=True)
    mean, cov, C = gaussian_sin(m, S, torch.tensor([2.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(mean, torch.zeros(2, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(cov, torch.diag(torch.tensor([2.0, 4.5], dtype=torch.float64)))
    (cov.sum() + mean.sum() + C.sum()).backward()
    assert bool(torch.isfinite(m.grad).all()) and bool(torch.isfinite(S.grad).all())


def test_expected_saturating_cost_equals_monte_carlo_and_the_quadratic_near_zero():
    from gpreps.models.moment_matching import expected_saturating_cost

    g = torch.Generator().manual_seed(50)
    D = 4
    G = torch.randn(D, D, generator=g, dtype=DT)
    Q = G @ G.T / D + torch.diag(torch.tensor([1.0, 0.0, 0.5, 0.1], dtype=DT))
    for scale in (0.05, 0.5, 2.0):
        m = scale * torch.randn(D, generator=g, dtype=DT)
        H = scale * torch.randn(D, D, generator=g, dtype=DT)
        S = H @ H.T + 1e-3 * torch.eye(D, dtype=DT)
        x = torch.distributions.MultivariateNormal(m, S).sample((200_000,))
        c = 10.0 * (1 - torch.exp(-((x @ Q) * x).sum(-1) / 10.0))
        got = expected_saturating_cost(m, S, Q, 10.0)
        assert abs(float(got) - float(c.mean())) < 5 * float(c.std()) / 200_000**0.5
    tiny = 1e-3 * torch.ones(D, dtype=DT)
    quad = expected_quadratic_cost(tiny, 1e-8 * torch.eye(D, dtype=DT), Q)
    sat = expected_saturating_cost(tiny, 1e-8 * torch.eye(D, dtype=DT), Q, 10.0)
    torch.testing.assert_close(sat, quad, rtol=1e-5, atol=0)
