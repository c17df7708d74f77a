"""Tests of contextual CMA-ES (Abdolmaleki et al. 2017), `gpreps.learners.ccmaes`.

Independent reference: the `cmaes` package (CyberAgent's CMA-ES). Without a context (C = 0)
contextual CMA-ES is plain CMA-ES, so one generation from the same mean, step size, covariance
and samples must give `cmaes.CMA`'s mean, step size and evolution paths, and the learning rates
must equal its defaults. (The covariance itself is not compared: `cmaes` adds negative weights,
the "active" CMA update, which the contextual paper does not use.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from cmaes import CMA

from gpreps.bench.contextual import ContextualProblem, evaluation_contexts
from gpreps.errors import ConfigError, ShapeError
from gpreps.learners.ccmaes import ContextualCMAES, cmaes_constants
from gpreps.policies.upper import LinearGaussianPolicy
from tests.toy_problem import TARGET_A, TARGET_B, toy_returns

DT = torch.float64


@pytest.mark.parametrize("n, popsize", [(2, 6), (10, 50), (41, 500)])
def test_learning_rates_equal_the_cmaes_package_defaults(n, popsize):
    ref = CMA(mean=np.zeros(n), sigma=1.0, population_size=popsize, seed=0)
    mu = popsize // 2
    raw = math.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    mu_eff = 1.0 / np.sum((raw / raw.sum()) ** 2)
    assert mu_eff == pytest.approx(ref._mu_eff, rel=1e-12)
    k = cmaes_constants(n, mu_eff)
    assert k["c_c"] == pytest.approx(ref._cc, rel=1e-12)
    assert k["c_s"] == pytest.approx(ref._c_sigma, rel=1e-12)
    assert k["c_1"] == pytest.approx(ref._c1, rel=1e-12)
    assert k["c_mu"] == pytest.approx(ref._cmu, rel=1e-9)
    assert k["d_s"] == pytest.approx(ref._d_sigma, rel=1e-12)
    assert k["chi_n"] == pytest.approx(ref._chi_n, rel=1e-12)


def test_one_generation_without_context_equals_cmaes():
    n, lam = 5, 12
    rng = np.random.default_rng(0)
    mean0 = rng.normal(size=n)
    ref = CMA(mean=mean0.copy(), sigma=0.7, population_size=lam, seed=1)
    learner = ContextualCMAES(baseline_degree=0)
    pol = learner.init_policy(
        LinearGaussianPolicy(
            torch.tensor(mean0), torch.zeros(n, 0, dtype=DT), 0.49 * torch.eye(n, dtype=DT)
        )
    )
    assert float(learner.state_dict()["sigma"]) == pytest.approx(0.7)
    for _generation in range(3):  # three generations: the paths accumulate
        xs = np.stack([ref.ask() for _ in range(lam)])
        f = np.sum((xs - 1.0) ** 2 * np.arange(1, n + 1), axis=1)
        ref.tell(list(zip(xs, f)))
        learner.update(pol, torch.zeros(lam, 0, dtype=DT), torch.tensor(xs), -torch.tensor(f))
        st = learner.state_dict()
        np.testing.assert_allclose(pol.a.numpy(), ref._mean, rtol=1e-10, atol=1e-12)
        assert float(st["sigma"]) == pytest.approx(ref._sigma, rel=1e-10)
        np.testing.assert_allclose(st["p_s"].numpy(), ref._p_sigma, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(st["p_c"].numpy(), ref._pc, rtol=1e-8, atol=1e-12)
        # keep both covariances equal, so the next generation starts from the same state
        C = torch.tensor(ref._C)
        learner.load_state_dict({**st, "C": C})
        pol.assign(pol.a, pol.A, float(st["sigma"]) ** 2 * C)


def test_converges_on_the_contextual_sphere():
    """W = 4, C = 2: the policy mean reaches the context-dependent optimum."""
    problem = ContextualProblem.make("sphere", 4, 2, seed=0)
    tests = evaluation_contexts(2)
    learner = ContextualCMAES()
    pol = learner.init_policy(LinearGaussianPolicy.isotropic(torch.zeros(4, dtype=DT), 1.0, 2))
    gen = torch.Generator().manual_seed(0)
    for _ in range(60):
        s = 2 * torch.rand(30, 2, generator=gen, dtype=DT) - 1
        om = pol.sample(s, generator=gen)
        learner.update(pol, s, om, problem(om, s))
    score = float(problem(pol.mean(tests), tests).mean())
    assert score > -1e-5  # initial: about -2.5
    torch.testing.assert_close(pol.A, -problem.G, atol=3e-3, rtol=0)


def test_improves_the_shared_toy_problem():
    learner = ContextualCMAES()
    pol = learner.init_policy(LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, 1))
    gen = torch.Generator().manual_seed(1)
    for _ in range(40):
        s = torch.rand(20, 1, generator=gen, dtype=DT) * 2 - 1
        om = pol.sample(s, generator=gen)
        learner.update(pol, s, om, toy_returns(s, om))
    torch.testing.assert_close(pol.a, TARGET_B, atol=1e-2, rtol=0)
    torch.testing.assert_close(pol.A, TARGET_A, atol=1e-2, rtol=0)


def test_state_round_trip_continues_identically():
    problem = ContextualProblem.make("sphere", 3, 1, seed=2)

    def run(learner, pol, gen, updates):
        for _ in range(updates):
            s = 2 * torch.rand(12, 1, generator=gen, dtype=DT) - 1
            om = pol.sample(s, generator=gen)
            learner.update(pol, s, om, problem(om, s))

    init = LinearGaussianPolicy.isotropic(torch.zeros(3, dtype=DT), 0.5, 1)
    a = ContextualCMAES()
    pa = a.init_policy(init)
    ga = torch.Generator().manual_seed(5)
    run(a, pa, ga, 4)
    b = ContextualCMAES()
    pb = b.init_policy(init)
    b.load_state_dict(a.state_dict())
    pb = LinearGaussianPolicy.from_state_dict(pa.state_dict())
    gb = torch.Generator().manual_seed(0)
    gb.set_state(ga.get_state())
    run(a, pa, ga, 3)
    run(b, pb, gb, 3)
    torch.testing.assert_close(pa.Sigma, pb.Sigma, rtol=0, atol=0)
    torch.testing.assert_close(pa.A, pb.A, rtol=0, atol=0)


def test_bad_input_is_named():
    with pytest.raises(ConfigError, match="mu_fraction"):
        ContextualCMAES(mu_fraction=0.0)
    with pytest.raises(ConfigError, match="baseline_degree"):
        ContextualCMAES(baseline_degree=3)
    learner = ContextualCMAES()
    pol = learner.init_policy(LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, 1))
    s, om = torch.zeros(5, 1, dtype=DT), torch.zeros(5, 2, dtype=DT)
    with pytest.raises(ShapeError, match="returns"):
        learner.update(pol, s, om, torch.zeros(4, dtype=DT))
    with pytest.raises(ValueError, match="returns has 1 non-finite"):
        learner.update(pol, s, om, torch.tensor([0.0, 1.0, math.nan, 2.0, 3.0], dtype=DT))
    with pytest.raises(ConfigError, match="lacks"):
        learner.load_state_dict({"sigma": torch.tensor(1.0)})
