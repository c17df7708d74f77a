"""Tests of cost-regularized kernel regression (CrKR) with a linear kernel."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gpreps.errors import ConfigError, ShapeError
from gpreps.learners.crkr import CrKR, CrKRPolicy, costs_from_returns
from gpreps.policies.upper import LinearGaussianPolicy
from tests.toy_problem import TARGET_A, TARGET_B, toy_returns

DT = torch.float64


def initial_policy(W: int = 2, C: int = 1) -> LinearGaussianPolicy:
    a = torch.linspace(-0.5, 0.5, W, dtype=DT)
    A = 0.1 * torch.ones(W, C, dtype=DT)
    return LinearGaussianPolicy(a, A, torch.diag(torch.linspace(0.5, 2.0, W, dtype=DT) ** 2))


def fitted_policy(N: int = 40, C: int = 2, W: int = 3, lam: float = 0.7, seed: int = 0):
    rng = np.random.default_rng(seed)
    pol = CrKRPolicy(initial_policy(W, C), lam=lam)
    s = torch.tensor(rng.uniform(-3, 5, (N, C)))
    om = torch.tensor(rng.normal(size=(N, W)))
    costs = torch.tensor(rng.uniform(0.01, 2.0, N))
    pol.set_data(s, om, costs)
    return pol, s, om, costs


def test_primal_matches_kernel_form():
    """mean/var of the primal implementation vs the kernel formulas of Kober et al. (2010)."""
    pol, s, om, costs = fitted_policy()
    lam = pol.lam
    loc, scale = pol.context_loc.numpy(), pol.context_scale.numpy()

    def psi(x):
        return np.hstack([np.ones((len(x), 1)), (x - loc) / scale])

    S, Om, c = s.numpy(), om.numpy(), costs.numpy()
    mu0 = pol.initial.mean(s).numpy()
    sigma0 = np.sqrt(np.diag(pol.initial.Sigma.numpy()))
    gamma = (Om - mu0) / sigma0
    K = psi(S) @ psi(S).T
    inv = np.linalg.inv(K + lam * np.diag(c))

    query = np.random.default_rng(9).uniform(-4, 6, (25, 2))
    k = psi(S) @ psi(query).T  # (N, 25)
    mean = pol.initial.mean(torch.tensor(query)).numpy() + sigma0 * (k.T @ inv @ gamma)
    var = (psi(query) ** 2).sum(1) + lam - np.einsum("nq,nm,mq->q", k, inv, k)
    np.testing.assert_allclose(pol.mean(torch.tensor(query)).numpy(), mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(pol.variance(torch.tensor(query)).numpy(), var, rtol=1e-9)


def test_mean_interpolates_low_cost_samples():
    init = LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, context_dim=1)
    pol = CrKRPolicy(init, lam=1e-3)
    rng = np.random.default_rng(1)
    s = torch.tensor(np.concatenate([[-1.0, 1.0], rng.uniform(-1, 1, 20)]))[:, None]
    good = torch.tensor([[2.0, -1.0], [0.0, 3.0]], dtype=DT)
    om = torch.cat([good, torch.tensor(rng.normal(size=(20, 2)))])
    costs = torch.cat([torch.full((2,), 1e-6, dtype=DT), torch.ones(20, dtype=DT)])
    pol.set_data(s, om, costs)
    torch.testing.assert_close(pol.mean(s[:2]), good, atol=1e-3, rtol=0)
    # low costs shrink the exploration variance towards its floor lambda
    assert float(pol.variance(s[:2]).max()) <= 1.01 * pol.lam
    # and high costs leave it large (near the prior k(s, s) + lambda)
    pol.set_data(s, om, torch.full((22,), 10.0, dtype=DT))
    assert float(pol.variance(s[:2]).min()) > 2 * pol.lam


def test_costs_from_returns():
    c = costs_from_returns(torch.tensor([0.0, 1.0, 2.0], dtype=DT), c_min=0.01)
    torch.testing.assert_close(c, torch.tensor([1.01, 0.51, 0.01], dtype=DT))
    R = torch.randn(50, dtype=DT)
    torch.testing.assert_close(costs_from_returns(1e6 * R - 3e6), costs_from_returns(R))
    torch.testing.assert_close(costs_from_returns(torch.full((4,), 7.0)), torch.full((4,), 0.01))
    with pytest.raises(ConfigError, match="c_min"):
        costs_from_returns(R, c_min=0.0)
    with pytest.raises(ShapeError, match="returns"):
        costs_from_returns(R[:, None])


def test_behaves_as_initial_policy_before_the_first_update():
    init = initial_policy(3, 2)
    pol = CrKR().init_policy(init)
    s = torch.randn(10, 2, dtype=DT)
    om = torch.randn(10, 3, dtype=DT)
    torch.testing.assert_close(pol.mean(s), init.mean(s))
    torch.testing.assert_close(pol.log_prob(s, om), init.log_prob(s, om))
    torch.testing.assert_close(pol.entropy(s), init.entropy(s))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(pol.sample(s, g1), init.sample(s, g2))


def test_sample_log_prob_entropy_are_consistent():
    pol, *_ = fitted_policy()
    s = torch.tensor([[0.5, 1.0]], dtype=DT).expand(100_000, 2)
    x = pol.sample(s, generator=torch.Generator().manual_seed(0))
    var = float(pol.variance(s[:1])) * torch.diagonal(pol.initial.Sigma)
    torch.testing.assert_close(x.var(0), var, rtol=0.02, atol=0)
    # E[-log p] = entropy (Monte Carlo, 4 standard errors)
    nlp = -pol.log_prob(s, x)
    assert abs(float(nlp.mean() - pol.entropy(s[:1])[0])) <= 4 * float(nlp.std()) / math.sqrt(
        len(nlp)
    )
    x1 = pol.sample(s[:5], generator=torch.Generator().manual_seed(4))
    x2 = pol.sample(s[:5], generator=torch.Generator().manual_seed(4))
    assert torch.equal(x1, x2)


@pytest.mark.parametrize("fitted", [False, True])
def test_state_round_trip(tmp_path, fitted):
    pol = fitted_policy()[0] if fitted else CrKRPolicy(initial_policy(3, 2))
    torch.save(pol.state_dict(), tmp_path / "p.pt")
    back = CrKRPolicy.from_state_dict(torch.load(tmp_path / "p.pt", weights_only=True))
    s = torch.randn(7, 2, dtype=DT)
    torch.testing.assert_close(back.mean(s), pol.mean(s), rtol=0, atol=0)
    torch.testing.assert_close(back.variance(s), pol.variance(s), rtol=0, atol=0)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(back.sample(s, g1), pol.sample(s, g2))
    other = CrKRPolicy(initial_policy(1, 4))
    other.load_state_dict(pol.state_dict())
    assert (other.context_dim, other.omega_dim, other.num_samples) == (2, 3, pol.num_samples)
    torch.testing.assert_close(other.mean(s), pol.mean(s))


def test_learner_state_round_trip(tmp_path):
    learner = CrKR(accumulate=True)
    pol = learner.init_policy(initial_policy())
    for n in (5, 7):
        learner.update(
            pol, torch.randn(n, 1, dtype=DT), torch.randn(n, 2, dtype=DT), torch.randn(n, dtype=DT)
        )
    assert pol.num_samples == 12
    torch.save(learner.state_dict(), tmp_path / "l.pt")
    fresh = CrKR(accumulate=True)
    fresh.load_state_dict(torch.load(tmp_path / "l.pt", weights_only=True))
    assert fresh.state_dict()["returns"].shape == (12,)
    assert CrKR().state_dict() == {}


def expected_return(pol: CrKRPolicy) -> float:
    """E_{s ~ U(-1, 1)}[-|mean(s) - target(s)|^2 - var(s) sum sigma0^2] (quadrature)."""
    s = torch.linspace(-1, 1, 2001, dtype=DT)[:, None]
    err = pol.mean(s) - TARGET_B - s @ TARGET_A.T
    spread = pol.variance(s) * torch.diagonal(pol.initial.Sigma).sum()
    return float((-(err**2).sum(-1) - spread).mean())


def test_update_improves_expected_return_on_a_toy():
    init = LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, context_dim=1)
    j0 = float(-(TARGET_B**2).sum() - (TARGET_A**2).sum() / 3 - 2.0)  # E_s[-|target|^2] - tr
    learner = CrKR(lam=0.25)
    pol = learner.init_policy(init)
    g = torch.Generator().manual_seed(0)
    history = [j0]
    for _ in range(4):
        s = 2 * torch.rand(200, 1, generator=g, dtype=DT) - 1
        om = pol.sample(s, generator=g)
        stats = learner.update(pol, s, om, toy_returns(s, om))
        assert set(stats) == {"num_samples", "mean_cost", "mean_variance", "entropy"}
        history.append(expected_return(pol))
    assert history[1] > history[0] + 1.0
    assert history[-1] > history[0] + 2.5


def test_errors():
    with pytest.raises(ConfigError, match="lam"):
        CrKR(lam=0.0)
    pol = CrKRPolicy(initial_policy())
    with pytest.raises(ShapeError, match="omegas"):
        pol.set_data(torch.zeros(3, 1), torch.zeros(3, 5), torch.ones(3))
    with pytest.raises(ConfigError, match="costs"):
        pol.set_data(torch.zeros(3, 1), torch.zeros(3, 2), torch.zeros(3))
    with pytest.raises(ShapeError, match="contexts"):
        pol.mean(torch.zeros(3, 2))
    with pytest.raises(ConfigError, match="CrKRPolicy"):
        CrKR().update(initial_policy(), torch.zeros(3, 1), torch.zeros(3, 2), torch.zeros(3))
