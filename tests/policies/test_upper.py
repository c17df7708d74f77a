"""Tests of the linear-Gaussian upper-level policy (paper eq. 6)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal

from gpreps.errors import ConfigError, ShapeError
from gpreps.policies.upper import LinearGaussianPolicy

DT = torch.float64


def random_policy(W: int = 3, C: int = 2, seed: int = 0) -> LinearGaussianPolicy:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(W, generator=g, dtype=DT)
    A = torch.randn(W, C, generator=g, dtype=DT)
    B = torch.randn(W, W, generator=g, dtype=DT)
    return LinearGaussianPolicy(a, A, B @ B.T + 0.5 * torch.eye(W, dtype=DT))


def weighted_data(N: int = 60, C: int = 2, W: int = 3, seed: int = 1):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-2, 2, (N, C))
    om = s @ rng.normal(size=(C, W)) + rng.normal(size=W) + 0.3 * rng.normal(size=(N, W))
    w = rng.dirichlet(np.ones(N))
    return s, om, w


def test_fit_matches_closed_form_weighted_least_squares():
    s, om, w = weighted_data()
    pol = random_policy()
    pol.fit(torch.tensor(s), torch.tensor(om), torch.tensor(w), ridge=0.0, min_variance=0.0)

    X = np.hstack([np.ones((len(s), 1)), s])
    sw = np.sqrt(w)[:, None]
    beta, *_ = np.linalg.lstsq(X * sw, om * sw, rcond=None)
    resid = om - X @ beta
    Sigma = (resid * w[:, None]).T @ resid / w.sum()
    np.testing.assert_allclose(pol.a.numpy(), beta[0], atol=1e-10)
    np.testing.assert_allclose(pol.A.numpy(), beta[1:].T, atol=1e-10)
    np.testing.assert_allclose(pol.Sigma.numpy(), Sigma, atol=1e-10)


def test_fit_default_ridge_is_negligible_and_weights_are_normalised():
    s, om, w = weighted_data(seed=3)
    exact = random_policy().fit(torch.tensor(s), torch.tensor(om), torch.tensor(w), ridge=0.0)
    ridged = random_policy().fit(torch.tensor(s), torch.tensor(om), torch.tensor(7.0 * w))
    torch.testing.assert_close(ridged.A, exact.A, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(ridged.Sigma, exact.Sigma, rtol=1e-6, atol=1e-8)


def test_collapse_guard_keeps_sigma_positive_definite():
    s, om, _ = weighted_data(N=20)
    w = torch.zeros(20, dtype=DT)
    w[4] = 1.0
    pol = random_policy().fit(torch.tensor(s), torch.tensor(om), w, min_variance=1e-6)
    evals = torch.linalg.eigvalsh(pol.Sigma)
    assert bool((evals >= 1e-6 * (1 - 1e-9)).all())
    torch.linalg.cholesky(pol.Sigma)  # does not raise
    torch.testing.assert_close(pol.mean(torch.tensor(s[4])), torch.tensor(om[4]))
    assert torch.isfinite(pol.log_prob(torch.tensor(s), torch.tensor(om))).all()


def test_fit_with_constant_contexts_gives_zero_gain():
    _, om, w = weighted_data(N=30)
    s = torch.ones(30, 2, dtype=DT)
    pol = random_policy().fit(s, torch.tensor(om), torch.tensor(w))
    assert torch.allclose(pol.A, torch.zeros_like(pol.A))
    torch.testing.assert_close(pol.a, torch.tensor(w @ om))


def test_sample_statistics_match_mean_and_covariance():
    pol = random_policy()
    n = 200_000
    s = torch.tensor([0.5, -1.0], dtype=DT).expand(n, 2)
    x = pol.sample(s, generator=torch.Generator().manual_seed(0))
    assert x.shape == (n, 3)
    mu = pol.mean(s[0])
    sd = torch.sqrt(torch.diagonal(pol.Sigma))
    # 5 standard errors for the mean; covariance within 2 % of the variance scale
    assert bool(((x.mean(0) - mu).abs() <= 5 * sd / math.sqrt(n)).all())
    cov = torch.cov(x.T)
    assert float((cov - pol.Sigma).abs().max()) <= 0.02 * float(torch.diagonal(pol.Sigma).max())


def test_seeded_samples_repeat():
    pol = random_policy()
    s = torch.randn(4, 5, 2, dtype=DT)
    x1 = pol.sample(s, generator=torch.Generator().manual_seed(7))
    x2 = pol.sample(s, generator=torch.Generator().manual_seed(7))
    x3 = pol.sample(s, generator=torch.Generator().manual_seed(8))
    assert x1.shape == (4, 5, 3)
    assert torch.equal(x1, x2)
    assert not torch.equal(x1, x3)


def test_log_prob_and_entropy_match_torch_distributions():
    pol = random_policy()
    s = torch.randn(4, 5, 2, dtype=DT)
    om = torch.randn(4, 5, 3, dtype=DT)
    ref = MultivariateNormal(pol.mean(s), covariance_matrix=pol.Sigma)
    torch.testing.assert_close(pol.log_prob(s, om), ref.log_prob(om), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(pol.entropy(s), ref.entropy(), rtol=1e-12, atol=1e-12)
    closed = 0.5 * torch.logdet(2 * math.pi * math.e * pol.Sigma)
    torch.testing.assert_close(pol.entropy(s[0, 0]), closed)


def test_state_dict_round_trip_through_torch_save(tmp_path):
    pol = random_policy()
    path = tmp_path / "policy.pt"
    torch.save(pol.state_dict(), path)
    state = torch.load(path, weights_only=True)
    back = LinearGaussianPolicy.from_state_dict(state)
    s = torch.randn(6, 2, dtype=DT)
    torch.testing.assert_close(back.mean(s), pol.mean(s), rtol=0, atol=0)
    torch.testing.assert_close(back.Sigma, pol.Sigma, rtol=0, atol=0)
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(back.sample(s, g1), pol.sample(s, g2))

    other = LinearGaussianPolicy.isotropic(torch.zeros(1, dtype=DT), 1.0, context_dim=5)
    buf = io.BytesIO()
    torch.save(pol.state_dict(), buf)
    buf.seek(0)
    other.load_state_dict(torch.load(buf, weights_only=True))
    assert (other.omega_dim, other.context_dim) == (3, 2)
    torch.testing.assert_close(other.A, pol.A)


def test_copy_is_independent():
    pol = random_policy()
    dup = pol.copy()
    s, om, w = weighted_data()
    dup.fit(torch.tensor(s), torch.tensor(om), torch.tensor(w))
    assert not torch.allclose(dup.a, pol.a)


def test_isotropic():
    pol = LinearGaussianPolicy.isotropic(
        torch.tensor([1.0, 2.0], dtype=DT), torch.tensor([0.5, 2.0], dtype=DT), 3
    )
    assert (pol.omega_dim, pol.context_dim) == (2, 3)
    torch.testing.assert_close(pol.Sigma, torch.diag(torch.tensor([0.25, 4.0], dtype=DT)))
    torch.testing.assert_close(
        pol.mean(torch.randn(7, 3, dtype=DT)), torch.tensor([[1.0, 2.0]] * 7, dtype=DT)
    )
    with pytest.raises(ConfigError, match="std"):
        LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 0.0, 1)


@pytest.mark.parametrize(
    ("a", "A", "Sigma", "name"),
    [
        (torch.zeros(2, 1), torch.zeros(2, 1), torch.eye(2), "a"),
        (torch.zeros(2), torch.zeros(3, 1), torch.eye(2), "A"),
        (torch.zeros(2), torch.zeros(2, 1), torch.eye(3), "Sigma"),
    ],
)
def test_constructor_shape_errors_name_the_argument(a, A, Sigma, name):
    with pytest.raises(ShapeError, match=f"^{name} has shape"):
        LinearGaussianPolicy(a, A, Sigma)


def test_non_positive_definite_sigma_is_rejected():
    with pytest.raises(ConfigError, match="Sigma"):
        LinearGaussianPolicy(
            torch.zeros(2), torch.zeros(2, 1), torch.diag(torch.tensor([1.0, -1.0]))
        )


def test_method_shape_errors_name_the_argument():
    pol = random_policy()
    with pytest.raises(ShapeError, match=r"contexts .*\(B\.\.\., 2\)"):
        pol.mean(torch.zeros(4, 3, dtype=DT))
    with pytest.raises(ShapeError, match=r"omegas .*\(B\.\.\., 3\)"):
        pol.log_prob(torch.zeros(4, 2, dtype=DT), torch.zeros(4, 2, dtype=DT))
    with pytest.raises(ShapeError, match="omegas"):
        pol.fit(torch.zeros(4, 2, dtype=DT), torch.zeros(5, 3, dtype=DT), torch.ones(4, dtype=DT))
    with pytest.raises(ShapeError, match="weights"):
        pol.fit(torch.zeros(4, 2, dtype=DT), torch.zeros(4, 3, dtype=DT), torch.ones(5, dtype=DT))
    with pytest.raises(ConfigError, match="weights"):
        pol.fit(torch.zeros(4, 2, dtype=DT), torch.zeros(4, 3, dtype=DT), -torch.ones(4, dtype=DT))


# ---------------------------------------------------------------- covariance fits (issue #9)
def _spd(W: int, seed: int, scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(W, W))
    return scale * (B @ B.T + 0.3 * np.eye(W))


def test_old_mean_covariance_matches_numpy_formula():
    s, om, w = weighted_data(N=40)
    pol = random_policy()
    mu_old = pol.a.numpy() + s @ pol.A.numpy().T
    pol.fit(
        torch.tensor(s),
        torch.tensor(om),
        torch.tensor(3.0 * w),  # unnormalised on purpose
        ridge=0.0,
        min_variance=0.0,
        covariance="old_mean",
    )
    d = om - mu_old
    expected = np.einsum("n,ni,nj->ij", w, d, d) / (1.0 - np.sum(w**2))
    np.testing.assert_allclose(pol.Sigma.numpy(), expected, rtol=1e-10, atol=1e-12)
    # the mean is the same weighted least squares as the textbook fit
    ref = random_policy().fit(torch.tensor(s), torch.tensor(om), torch.tensor(w), ridge=0.0)
    torch.testing.assert_close(pol.a, ref.a)
    torch.testing.assert_close(pol.A, ref.A)


def test_old_mean_covariance_keeps_the_mean_step():
    """Samples shifted away from the old mean: the old-mean fit's Sigma contains the step."""
    rng = np.random.default_rng(3)
    N, W = 400, 2
    om = rng.normal(size=(N, W)) * 0.1 + np.array([2.0, 0.0])
    s = np.zeros((N, 0))
    pol = LinearGaussianPolicy.isotropic(torch.zeros(W, dtype=DT), 1.0, 0)
    w = torch.full((N,), 1.0 / N, dtype=DT)
    ml = pol.copy().fit(torch.tensor(s), torch.tensor(om), w, covariance="ml")
    old = pol.copy().fit(torch.tensor(s), torch.tensor(om), w, covariance="old_mean")
    assert float(ml.Sigma[0, 0]) < 0.02  # ~0.01: the residual spread only
    assert float(old.Sigma[0, 0]) > 3.9  # ~4.01: the squared step along the progress direction


def _geodesic_reference(S0: np.ndarray, S1: np.ndarray, t: float) -> np.ndarray:
    from scipy.linalg import fractional_matrix_power, sqrtm

    R = np.real(sqrtm(S0))
    Ri = np.linalg.inv(R)
    return R @ np.real(fractional_matrix_power(Ri @ S1 @ Ri, t)) @ R


def test_entropy_bound_is_the_spd_geodesic_with_the_exact_loss():
    from gpreps.policies.upper import entropy_bounded

    S0, S1 = _spd(4, 0), _spd(4, 1, scale=0.01)
    loss = 0.5 * (np.linalg.slogdet(S0)[1] - np.linalg.slogdet(S1)[1])
    assert loss > 3.0
    out = entropy_bounded(torch.tensor(S0), torch.tensor(S1), 1.0).numpy()
    assert 0.5 * (np.linalg.slogdet(S0)[1] - np.linalg.slogdet(out)[1]) == pytest.approx(1.0)
    np.testing.assert_allclose(out, _geodesic_reference(S0, S1, 1.0 / loss), rtol=1e-8)
    # within the bound: unchanged
    same = entropy_bounded(torch.tensor(S0), torch.tensor(S1), loss + 0.1).numpy()
    np.testing.assert_allclose(same, S1, rtol=1e-12)


def test_entropy_fit_bounds_the_loss_per_update():
    s, om, w = weighted_data(N=60)
    pol = random_policy()
    h0 = float(pol.entropy(torch.zeros(1, 2))[0])
    ml = pol.copy().fit(torch.tensor(s), torch.tensor(om), torch.tensor(w), covariance="ml")
    ent = pol.copy().fit(
        torch.tensor(s),
        torch.tensor(om),
        torch.tensor(w),
        covariance="entropy",
        max_entropy_loss=0.5,
    )
    h_ml = float(ml.entropy(torch.zeros(1, 2))[0])
    h_ent = float(ent.entropy(torch.zeros(1, 2))[0])
    assert h0 - h_ml > 0.5  # the textbook fit loses more than the bound
    assert h0 - h_ent == pytest.approx(0.5, abs=1e-9)
    torch.testing.assert_close(ent.a, ml.a)  # the mean is the same fit


def test_unknown_covariance_fit_is_named():
    s, om, w = weighted_data(N=10)
    with pytest.raises(ConfigError, match="covariance='textbook'"):
        random_policy().fit(
            torch.tensor(s), torch.tensor(om), torch.tensor(w), covariance="textbook"
        )
    with pytest.raises(ConfigError, match="max_entropy_loss"):
        random_policy().fit(
            torch.tensor(s),
            torch.tensor(om),
            torch.tensor(w),
            covariance="entropy",
            max_entropy_loss=-1.0,
        )


# -- quadratic features of the mean ------------------------------------------------------
def test_quadratic_fit_matches_least_squares_on_explicit_features():
    """The quadratic policy's weighted ML mean is numpy's weighted least squares on [1, s1, s2,
    s1^2, s1 s2, s2^2], and it recovers a quadratic mean that a linear policy cannot."""
    rng = np.random.default_rng(3)
    N, W = 200, 3
    s = rng.uniform(-2, 2, (N, 2))
    X = np.column_stack([np.ones(N), s, s[:, 0] ** 2, s[:, 0] * s[:, 1], s[:, 1] ** 2])
    B = rng.normal(size=(6, W))
    om = X @ B + 0.01 * rng.normal(size=(N, W))
    w = rng.dirichlet(np.ones(N))
    pol = random_policy().with_features("quadratic")
    pol.fit(torch.tensor(s), torch.tensor(om), torch.tensor(w), ridge=0.0, min_variance=0.0)
    sw = np.sqrt(w)[:, None]
    beta, *_ = np.linalg.lstsq(X * sw, om * sw, rcond=None)
    np.testing.assert_allclose(pol.a.numpy(), beta[0], atol=1e-9)
    np.testing.assert_allclose(pol.A.numpy(), beta[1:].T, atol=1e-9)
    np.testing.assert_allclose(pol.mean(torch.tensor(s)).numpy(), X @ beta, atol=1e-9)
    assert np.abs(beta[1:] - B[1:]).max() < 0.01  # the quadratic terms are found
    lin = random_policy()
    lin.fit(torch.tensor(s), torch.tensor(om), torch.tensor(w), ridge=0.0, min_variance=0.0)
    assert float(lin.Sigma.diagonal().max()) > 100 * float(pol.Sigma.diagonal().max())


def test_with_features_keeps_the_distribution_and_round_trips():
    pol = random_policy()
    quad = pol.with_features("quadratic")
    s = torch.randn(7, 2, dtype=DT)
    om = torch.randn(7, 3, dtype=DT)
    assert quad.A.shape == (3, 5) and quad.context_dim == 2
    torch.testing.assert_close(quad.mean(s), pol.mean(s), rtol=0, atol=0)
    torch.testing.assert_close(quad.log_prob(s, om), pol.log_prob(s, om))
    buf = io.BytesIO()
    torch.save(quad.state_dict(), buf)
    buf.seek(0)
    back = LinearGaussianPolicy.from_state_dict(torch.load(buf, weights_only=True))
    assert back.features.kind == "quadratic" and back.context_dim == 2
    torch.testing.assert_close(back.mean(s), quad.mean(s), rtol=0, atol=0)
    other = random_policy()
    other.load_state_dict(quad.state_dict())
    assert other.features.kind == "quadratic" and other.A.shape == (3, 5)
    old = {k: v for k, v in pol.state_dict().items() if k in ("a", "A", "Sigma")}
    assert LinearGaussianPolicy.from_state_dict(old).features.kind == "linear"  # older files
    with pytest.raises(ConfigError, match="only linear -> quadratic"):
        quad.with_features("linear")
    with pytest.raises(ShapeError, match="no context dimension has 4 quadratic"):
        LinearGaussianPolicy(pol.a, torch.zeros(3, 4, dtype=DT), pol.Sigma, features="quadratic")
    with pytest.raises(ConfigError, match="'cubic'"):
        LinearGaussianPolicy(pol.a, pol.A, pol.Sigma, features="cubic")
