"""Tests of the contextual REPS dual solver and update (paper eqs. 3-6).

`solve_dual` is checked against an independent solver written here: the dual in a different
normalisation (returns centred on their mean and divided by their range; raw features divided
by their std, not centred or whitened), minimised jointly over (log eta, theta) with scipy's
L-BFGS-B, then mapped back to raw units.

Tolerances (where the KL bound is active): sum_i |w_i - w_ref_i| <= 1e-4, relative eta error
<= 1e-4, theta error <= 1e-4 in units std(R) / std(phi) (typical agreement is 1e-8; the
loosest cases are limited by L-BFGS-B's accuracy on heavy-tailed returns). Where the bound
is inactive (the optimum is eta -> 0) only the weights are compared, sum |w - w_ref| <= 1e-3.
Always: KL <= 1.01 eps, |sum_i w_i phi_i - phi_hat| <= 1e-6 std(phi), finite, w >= 0,
sum w = 1.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from scipy.optimize import linprog, minimize
from scipy.special import logsumexp

import gpreps.learners.reps as reps_module
from gpreps.errors import ConfigError, ShapeError
from gpreps.learners.reps import ContextFeatures, ContextualREPS, DualResult, solve_dual
from gpreps.policies.upper import LinearGaussianPolicy
from tests.toy_problem import TARGET_A, TARGET_B, toy_returns

DT = torch.float64


def reference_dual(R: np.ndarray, Phi: np.ndarray, eps: float):
    """Independent minimiser of g(eta, theta); returns raw-unit (eta, theta, weights)."""
    N, F = Phi.shape
    span = R.max() - R.min()
    r = (R - R.mean()) / span
    sd = Phi.std(axis=0)
    ph = Phi / sd
    ph_hat = ph.mean(axis=0)

    def g(x):
        eta, th = math.exp(x[0]), x[1:]
        z = (r - ph @ th) / eta
        lse = logsumexp(z)
        w = np.exp(z - lse)
        kl = w @ z - lse + math.log(N)
        value = eta * eps + th @ ph_hat + eta * (lse - math.log(N))
        grad = np.concatenate([[eta * (eps - kl)], ph_hat - ph.T @ w])  # d/dlog(eta), d/dtheta
        return value, grad

    res = minimize(
        g,
        np.zeros(1 + F),
        jac=True,
        method="L-BFGS-B",
        bounds=[(-25.0, 25.0)] + [(None, None)] * F,
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 5000, "maxcor": 30},
    )
    eta_r, th_r = math.exp(res.x[0]), res.x[1:]
    z = (r - ph @ th_r) / eta_r
    return span * eta_r, span * th_r / sd, np.exp(z - logsumexp(z))


def make_problem(N: int, F: int, scale: float, offset: float, kind: str, seed: int):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.0, 1.0, (N, F))
    if kind == "normal":
        noise = rng.normal(size=N)
    elif kind == "student_t":
        noise = rng.standard_t(1.5, size=N)
    else:  # "neg_lognormal"
        noise = -np.exp(2.0 * rng.normal(size=N))
    base = noise + (s @ rng.normal(size=F) if F else 0.0)
    return offset + scale * base, s


def check_invariants(res: DualResult, R: np.ndarray, Phi: np.ndarray, eps: float) -> np.ndarray:
    w = res.weights.numpy()
    assert res.success, res.message
    assert np.isfinite(w).all() and (w >= 0).all()
    assert abs(w.sum() - 1.0) <= 1e-12
    assert res.kl <= eps * 1.01
    kl = float(np.sum(w[w > 0] * np.log(len(w) * w[w > 0])))
    assert abs(kl - res.kl) <= 1e-9
    if Phi.shape[1]:
        err = np.abs(w @ Phi - Phi.mean(axis=0)) / Phi.std(axis=0)
        assert err.max() <= 1e-6
        assert np.isfinite(res.theta.numpy()).all()
    return w


def compare_to_reference(res: DualResult, R: np.ndarray, Phi: np.ndarray, eps: float) -> None:
    eta_ref, th_ref, w_ref = reference_dual(R, Phi, eps)
    w = res.weights.numpy()
    if "inactive" in res.message:
        assert np.abs(w - w_ref).sum() <= 1e-3
        return
    assert np.abs(w - w_ref).sum() <= 1e-4
    assert abs(res.eta / eta_ref - 1.0) <= 1e-4
    if Phi.shape[1]:
        err = np.abs(res.theta.numpy() - th_ref) * Phi.std(axis=0) / R.std()
        assert err.max() <= 1e-4


SCALES = [(1e-6, 0.0), (1.0, 0.0), (1e6, 0.0), (1.0, 1e6)]
NS = [10, 1000, 10000]
EPSILONS = [0.05, 0.5, 5.0]
FS = [0, 1, 3]
# Every (scale, N, eps) combination; F cycles so each F meets every scale, N and eps.
GRID = [
    (scale, off, N, FS[(i + j + k) % 3], eps)
    for i, (scale, off) in enumerate(SCALES)
    for j, N in enumerate(NS)
    for k, eps in enumerate(EPSILONS)
]


@pytest.mark.parametrize(("scale", "offset", "N", "F", "eps"), GRID)
def test_solve_dual_matches_independent_solver(scale, offset, N, F, eps):
    R, Phi = make_problem(N, F, scale, offset, "normal", seed=N + F)
    res = solve_dual(torch.tensor(R), torch.tensor(Phi), eps)
    check_invariants(res, R, Phi, eps)
    compare_to_reference(res, R, Phi, eps)


@pytest.mark.parametrize("kind", ["student_t", "neg_lognormal"])
@pytest.mark.parametrize(("N", "F", "eps"), [(10, 1, 0.5), (1000, 3, 0.05), (10000, 1, 5.0)])
def test_heavy_tailed_returns(kind, N, F, eps):
    R, Phi = make_problem(N, F, 1.0, 0.0, kind, seed=3)
    res = solve_dual(torch.tensor(R), torch.tensor(Phi), eps)
    check_invariants(res, R, Phi, eps)
    compare_to_reference(res, R, Phi, eps)


@pytest.mark.parametrize("eps", EPSILONS)
@pytest.mark.parametrize("F", FS)
def test_kl_bound_is_active_when_returns_vary(eps, F):
    R, Phi = make_problem(1000, F, 1.0, 0.0, "normal", seed=11)
    res = solve_dual(torch.tensor(R), torch.tensor(Phi), eps)
    check_invariants(res, R, Phi, eps)
    assert abs(res.kl - eps) <= 1e-6 * eps


def test_features_of_any_scale_are_matched():
    R, Phi = make_problem(500, 3, 1.0, 0.0, "normal", seed=5)
    Phi = Phi * np.array([1e-6, 1.0, 1e6]) + np.array([0.0, 1e6, -3.0])
    res = solve_dual(torch.tensor(R), torch.tensor(Phi), 0.5)
    check_invariants(res, R, Phi, 0.5)


def test_affine_invariance():
    R, Phi = make_problem(200, 2, 1.0, 0.0, "normal", seed=6)
    a = solve_dual(torch.tensor(R), torch.tensor(Phi), 0.3)
    b = solve_dual(torch.tensor(1e3 * R - 7.0), torch.tensor(Phi), 0.3)
    torch.testing.assert_close(a.weights, b.weights, rtol=1e-8, atol=1e-12)
    assert b.eta == pytest.approx(1e3 * a.eta, rel=1e-8)
    torch.testing.assert_close(b.theta, 1e3 * a.theta, rtol=1e-6, atol=1e-9)


def test_all_equal_returns_give_uniform_weights():
    res = solve_dual(torch.full((50,), 3.0, dtype=DT), torch.randn(50, 2, dtype=DT), 0.5)
    assert res.success
    torch.testing.assert_close(res.weights, torch.full((50,), 1 / 50, dtype=DT))
    assert res.kl == 0.0 and math.isinf(res.eta)
    assert res.theta.shape == (2,)


def test_inactive_bound_puts_all_weight_on_the_best_sample():
    R = torch.tensor([0.1, 2.0, -1.0, 0.5, 1.9, 0.0, 0.3, -0.2, 1.0, 0.7], dtype=DT)
    res = solve_dual(R, torch.zeros(10, 0, dtype=DT), 5.0)  # eps > log N: cannot be active
    assert res.success and "inactive" in res.message
    assert float(res.weights[1]) >= 1 - 1e-6
    assert res.kl == pytest.approx(math.log(10), abs=1e-5)


def test_returns_that_depend_only_on_the_context_give_uniform_weights():
    Phi = torch.rand(100, 2, dtype=DT)
    res = solve_dual(Phi @ torch.tensor([1.0, -2.0], dtype=DT) + 4.0, Phi, 0.5)
    assert res.success
    torch.testing.assert_close(res.weights, torch.full((100,), 0.01, dtype=DT), atol=1e-8, rtol=0)
    torch.testing.assert_close(res.theta, torch.tensor([1.0, -2.0], dtype=DT), atol=1e-6, rtol=0)


def test_dtype_and_shapes_follow_inputs():
    res = solve_dual(torch.randn(30), torch.randn(30, 2, dtype=DT), 0.5)
    assert res.weights.dtype == torch.float32 and res.weights.shape == (30,)
    assert res.theta.dtype == DT and res.theta.shape == (2,)


@pytest.mark.parametrize("eps", [0.0, -1.0, math.nan, math.inf])
def test_bad_epsilon(eps):
    with pytest.raises(ConfigError, match="epsilon"):
        solve_dual(torch.randn(5), torch.zeros(5, 0), eps)
    with pytest.raises(ConfigError, match="epsilon"):
        ContextualREPS(epsilon=eps)


def test_bad_shapes_and_values():
    with pytest.raises(ShapeError, match="returns"):
        solve_dual(torch.randn(5, 1), torch.zeros(5, 0), 0.5)
    with pytest.raises(ShapeError, match="returns"):
        solve_dual(torch.randn(0), torch.zeros(0, 0), 0.5)
    with pytest.raises(ShapeError, match=r"features .*\(5, \*\)"):
        solve_dual(torch.randn(5), torch.zeros(4, 1), 0.5)
    with pytest.raises(ShapeError, match="features"):
        solve_dual(torch.randn(5), torch.zeros(5), 0.5)
    R = torch.randn(6)
    R[1], R[4] = math.nan, math.inf
    with pytest.raises(ValueError, match="returns has 2 non-finite"):
        solve_dual(R, torch.zeros(6, 0), 0.5)


# ---------------------------------------------------------------------------- features
@pytest.mark.parametrize(
    ("kind", "F"), [("linear", 3), ("quadratic", 9), ("none", 0), ("rbf", 125)]
)
def test_feature_shapes(kind, F):
    feats = ContextFeatures(kind)
    s = torch.randn(4, 5, 3, dtype=DT)
    out = feats(s)
    assert out.shape == (4, 5, F) and feats.num_features(3) == F
    assert out.dtype == DT


def test_quadratic_feature_values():
    s = torch.tensor([[2.0, 3.0]], dtype=DT)
    expected = torch.tensor([[2.0, 3.0, 4.0, 6.0, 9.0]], dtype=DT)
    torch.testing.assert_close(ContextFeatures("quadratic")(s), expected)


def test_rbf_feature_values():
    """Bumps exp(-d^2 / 2) on a grid spanning the batch with unit spacing: the batch's corner
    is a grid point (feature 1 there), its neighbour one spacing away (exp(-1 / 2))."""
    s = torch.tensor([[5.0, 0.0], [15.0, 4.0], [7.5, 1.0]], dtype=DT)
    phi = ContextFeatures("rbf", centres=5)(s)  # x grid 5, 7.5, ..., 15; y grid 0, 1, ..., 4
    assert phi.shape == (3, 25)
    assert float(phi[0, 0]) == 1.0 and float(phi[1, 24]) == 1.0
    assert float(phi[0, 1]) == pytest.approx(math.exp(-0.5))  # centre (5, 1): one step in y
    assert float(phi[2, 6]) == pytest.approx(1.0)  # (7.5, 1) is centre (1, 1)
    assert float(phi[2, 0]) == pytest.approx(math.exp(-1.0))  # two unit steps away
    # a batch with no spread along a dimension keeps finite features
    assert torch.isfinite(ContextFeatures("rbf")(torch.ones(4, 2, dtype=DT))).all()
    with pytest.raises(ConfigError, match="centres"):
        ContextFeatures("rbf", centres=1)
    with pytest.raises(ConfigError, match="rbf"):
        LinearGaussianPolicy.isotropic(torch.zeros(2), 1.0, context_dim=1).with_features("rbf")


def test_rbf_value_keeps_weight_on_a_corner_a_quadratic_value_starves():
    """Returns that fall steeply towards one corner of the contexts, by an amount that varies
    with omega (log-normal here; a throw the model says passes a limit by more or less): a
    quadratic V cannot follow the drop and the corner loses its weight (below 1e-12 of its
    share over seeds 0 - 5 of this construction), a sum of bumps keeps about its share (0.54 -
    1.62 of it over the same seeds; 0.94 on seed 0, the one tested)."""
    g = torch.Generator().manual_seed(0)
    s = torch.rand(2000, 2, generator=g, dtype=DT)
    corner = (s > 0.8).all(-1)
    steep = ((s - 0.6).clamp_min(0) / 0.4).prod(-1)
    noise = torch.randn(2, 2000, generator=g, dtype=DT)
    R = noise[0] - 1e3 * steep * noise[1].exp()
    share = float(corner.double().mean())
    quad = solve_dual(R, ContextFeatures("quadratic")(s), 1.0).weights[corner].sum()
    rbf = solve_dual(R, ContextFeatures("rbf")(s), 1.0).weights[corner].sum()
    assert float(quad) < 0.01 * share
    assert float(rbf) > 0.5 * share


def test_unknown_feature_kind():
    with pytest.raises(ConfigError, match=r"'cubic'.*linear.*quadratic.*none"):
        ContextFeatures("cubic")
    with pytest.raises(ConfigError, match="cubic"):
        ContextualREPS(features="cubic")


# ---------------------------------------------------------------------------- update
def expected_return(policy: LinearGaussianPolicy) -> float:
    """E_{s ~ U(-1, 1)} E_omega[R] = -E_s |mean(s) - target(s)|^2 - tr Sigma (quadrature)."""
    s = torch.linspace(-1, 1, 2001, dtype=DT)[:, None]
    err = policy.mean(s) - TARGET_B - s @ TARGET_A.T
    return float(-(err**2).sum(-1).mean() - torch.trace(policy.Sigma))


def test_update_improves_expected_return():
    learner = ContextualREPS(epsilon=0.5, features="linear")
    init = LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, context_dim=1)
    policy = learner.init_policy(init)
    assert policy is not init
    g = torch.Generator().manual_seed(0)
    history = [expected_return(policy)]
    for _ in range(6):
        s = 2 * torch.rand(300, 1, generator=g, dtype=DT) - 1
        om = policy.sample(s, generator=g)
        stats = learner.update(policy, s, om, toy_returns(s, om))
        assert set(stats) == {
            "kl",
            "eta",
            "entropy",
            "ess",
            "dual_success",
            "dual_s",
            "policy_fit_s",
        }
        assert stats["dual_success"] == 1.0
        assert stats["kl"] == pytest.approx(0.5, rel=1e-6)
        assert 1.0 <= stats["ess"] <= 300.0
        history.append(expected_return(policy))
    assert history[-1] > history[0] + 3.0  # from about -5.4 towards 0
    assert all(b > a - 0.1 for a, b in zip(history[:-1], history[1:], strict=True))
    assert expected_return(init) == history[0]  # the initial policy was not modified


def test_failed_dual_keeps_the_policy(monkeypatch, caplog):
    def failing(returns, features, epsilon):
        n = returns.shape[0]
        w = torch.full((n,), 1.0 / n, dtype=returns.dtype)
        return DualResult(w, math.nan, torch.zeros(features.shape[1]), 0.0, False, "forced")

    monkeypatch.setattr(reps_module, "solve_dual", failing)
    learner = ContextualREPS(epsilon=0.5)
    policy = LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, context_dim=1)
    before = policy.state_dict()
    s = torch.rand(50, 1, dtype=DT)
    om = policy.sample(s, generator=torch.Generator().manual_seed(1))
    with caplog.at_level(logging.WARNING, logger="gpreps.learners.reps"):
        stats = learner.update(policy, s, om, toy_returns(s, om))
    assert stats["dual_success"] == 0.0
    assert "forced" in caplog.text
    for key, value in policy.state_dict().items():
        assert torch.equal(value, before[key])


def test_update_shape_errors_and_state():
    learner = ContextualREPS()
    policy = LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, context_dim=1)
    with pytest.raises(ShapeError, match="omegas"):
        learner.update(policy, torch.zeros(5, 1), torch.zeros(5, 3), torch.zeros(5))
    with pytest.raises(ShapeError, match="returns"):
        learner.update(policy, torch.zeros(5, 1), torch.zeros(5, 2), torch.zeros(4))
    learner.load_state_dict(learner.state_dict())


# ---------------------------------------------------------------- few samples per feature
# With N = 10-30 samples and F = 3-8 features the feature constraint alone pins the weights as
# eta -> 0 (an LP vertex, F + 1 samples) at a KL below eps, so the bound is inactive and the dual
# infimum is the LP value max {w^T R : w in the simplex, sum_i w_i phi_i = phi_hat}. KL(eta)
# reaches that limit within a decade or two; the solver used to stop there (eta 1e-5 to 1e-3
# std(R)), leaving g above its infimum by eta (eps - KL), 1e-5 to 4e-3 std(R); and at eta <= 1e-9
# its Newton solve could not match the features to 1e-7 (theta's round-off over eta).


def dual_value(R: np.ndarray, Phi: np.ndarray, eps: float, eta: float, theta: np.ndarray) -> float:
    """g(eta, theta) in raw units."""
    z = (R - Phi @ theta) / eta
    return eta * eps + theta @ Phi.mean(axis=0) + eta * (logsumexp(z) - math.log(len(R)))


def lp_limit(R: np.ndarray, Phi: np.ndarray) -> tuple[float, np.ndarray]:
    """Independent solution of the eta -> 0 limit: max w^T R over the simplex with matched
    feature averages (HiGHS, on standardised returns and features). Returns (value, w)."""
    N = len(R)
    r = (R - R.mean()) / R.std()
    ph = (Phi - Phi.mean(axis=0)) / Phi.std(axis=0)
    A = np.vstack([np.ones(N), ph.T])
    b = np.r_[1.0, np.zeros(Phi.shape[1])]
    res = linprog(-r, A_eq=A, b_eq=b, bounds=(0, None), method="highs")
    assert res.status == 0, res.message
    w = np.clip(res.x, 0.0, None)
    return R.mean() + R.std() * float(w @ r), w / w.sum()


def make_few_sample_problem(seed: int, N: int, F: int, kind: str, scale: float):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.0, 1.0, (N, F))
    if kind == "normal":
        noise = rng.normal(size=N)
    elif kind in ("t1", "t2"):
        noise = rng.standard_t(int(kind[1]), size=N)
    elif kind == "lognormal":
        noise = np.exp(2.0 * rng.normal(size=N))
    else:  # "neg_lognormal"
        noise = -np.exp(2.0 * rng.normal(size=N))
    return scale * (noise + s @ rng.normal(size=F)), s


def check_dual_minimum(R: np.ndarray, Phi: np.ndarray, eps: float) -> None:
    """solve_dual's g is at the independent minimum (to 1e-7 max(|g|, std R)), KL <= eps."""
    res = solve_dual(torch.tensor(R), torch.tensor(Phi), eps)
    w = check_invariants(res, R, Phi, eps)
    assert res.kl <= eps * (1 + 1e-6)
    assert (np.abs(w @ Phi - Phi.mean(axis=0)) / Phi.std(axis=0)).max() <= 1e-7
    g = dual_value(R, Phi, eps, res.eta, res.theta.numpy())
    # Any feasible w with KL(w) <= eps has w^T R <= inf g (weak duality), and every g(eta, theta)
    # is >= inf g, so the LP optimum is inf g whenever its KL is <= eps; otherwise use (the
    # smaller of it and) the L-BFGS-B minimiser, both upper bounds on inf g.
    best, w_lp = lp_limit(R, Phi)
    kl_lp = float(np.sum(w_lp[w_lp > 0] * np.log(len(R) * w_lp[w_lp > 0])))
    if kl_lp > eps:
        eta_ref, th_ref, _ = reference_dual(R, Phi, eps)
        best = min(best, dual_value(R, Phi, eps, eta_ref, th_ref))
    tol = 1e-7 * max(abs(best), R.std())
    assert g - best <= tol, (g - best) / R.std()
    assert g - w @ R <= tol  # our own duality gap: (eta, theta, w) certify each other
    if kl_lp <= eps:
        assert g >= best - tol  # g cannot go below its infimum: checks the LP reference itself


# (seed, N, F, eps, returns, scale): excess of g over the LP optimum before the fix, in std(R).
FEW_SAMPLE_FAILURES = [
    (5, 15, 5, 2.0, "normal", 1.0),  # 5.7e-4, stopped at eta = 1e-3 std(R), KL 1.43
    (22, 15, 5, 2.0, "t2", 1.0),  # 1.0e-3
    (32, 15, 5, 2.0, "t2", 1e-6),  # 9.1e-4 (1.3e-2 of |g|)
    (18, 15, 5, 2.0, "lognormal", 1e-6),  # 6.7e-4
    (25, 15, 5, 2.0, "normal", 1e6),  # 9.5e-4
    (24, 15, 5, 2.0, "neg_lognormal", 1.0),  # 9.2e-6
    (0, 15, 5, 2.0, "normal", 1e-6),  # 1.0e-5, KL changed by round-off only from 1e-4 down
    (1136, 11, 6, 4.74, "lognormal", 1.0),  # 4.0e-3
    (1159, 21, 3, 2.6, "t2", 1e-6),  # success=False: feature mismatch 6.9e-7 at eta = 1e-10
]


@pytest.mark.parametrize(("seed", "N", "F", "eps", "kind", "scale"), FEW_SAMPLE_FAILURES)
def test_few_samples_per_feature_reach_the_dual_minimum(seed, N, F, eps, kind, scale):
    R, Phi = make_few_sample_problem(seed, N, F, kind, scale)
    check_dual_minimum(R, Phi, eps)


def test_few_samples_per_feature_random_grid():
    rng = np.random.default_rng(20240615)
    kinds = ["normal", "t1", "t2", "lognormal", "neg_lognormal"]
    for i in range(24):
        N, F = int(rng.integers(10, 31)), int(rng.integers(3, 9))
        F = min(F, N - 2)
        eps = float(rng.uniform(1.0, 5.0))
        kind, scale = kinds[i % 5], [1e-6, 1.0, 1e6][i % 3]
        R, Phi = make_few_sample_problem(int(rng.integers(1 << 30)), N, F, kind, scale)
        check_dual_minimum(R, Phi, eps)


# ------------------------------------------------ covariance fits of the update (issue #9)
@pytest.mark.parametrize("covariance", ["ml", "old_mean", "entropy"])
def test_update_covariance_fits(covariance):
    """Each fit improves the toy problem; only `entropy` bounds the entropy loss per update."""
    g = torch.Generator().manual_seed(0)
    learner = ContextualREPS(epsilon=1.0, covariance=covariance, max_entropy_loss=0.3)
    pol = learner.init_policy(LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, 1))
    losses = []
    for _ in range(15):
        s = 2 * torch.rand(40, 1, generator=g, dtype=DT) - 1
        om = pol.sample(s, generator=g)
        h0 = float(pol.entropy(s[:1])[0])
        stats = learner.update(pol, s, om, toy_returns(s, om))
        losses.append(h0 - stats["entropy"])
    err = float((pol.a - TARGET_B).norm() + (pol.A - TARGET_A).norm())
    assert err < 1.0  # initial error 2.9
    if covariance == "entropy":
        assert max(losses) <= 0.3 + 1e-9
    else:
        assert max(losses) > 0.3


def test_covariance_fit_is_checked_at_construction():
    with pytest.raises(ConfigError, match="covariance='textbook'"):
        ContextualREPS(covariance="textbook")
    with pytest.raises(ConfigError, match="max_entropy_loss"):
        ContextualREPS(max_entropy_loss=-0.5)
    # the default (why: docs/results/upper_level_learners.md)
    assert ContextualREPS().covariance == "entropy"


def test_quadratic_policy_features_learn_a_quadratic_optimum_a_linear_policy_cannot():
    """omega*(s) = s^2 on s in [-1, 1]: REPS with a quadratic policy mean gets within 0.05 of
    it; the linear policy's best is the constant 1/3 (error ~0.3 on average)."""
    from gpreps.policies.upper import LinearGaussianPolicy

    def run(kind: str) -> float:
        g = torch.Generator().manual_seed(0)
        learner = ContextualREPS(epsilon=0.5, policy_features=kind)
        pol = learner.init_policy(
            LinearGaussianPolicy.isotropic(torch.zeros(1, dtype=torch.float64), 1.0, 1)
        )
        assert pol.features.kind == kind
        for _ in range(60):
            s = 2 * torch.rand(400, 1, generator=g, dtype=torch.float64) - 1
            om = pol.sample(s, g)
            learner.update(pol, s, om, -((om - s**2) ** 2).sum(-1))
        grid = torch.linspace(-1, 1, 41, dtype=torch.float64)[:, None]
        return float((pol.mean(grid) - grid**2).abs().mean())

    quad, lin = run("quadratic"), run("linear")
    assert quad < 0.05, quad
    assert lin > 0.2, lin
    with pytest.raises(ConfigError, match="policy_features='cubic'"):
        ContextualREPS(policy_features="cubic")


# ---------------------------------------------------------------------------- per-context value
def grouped_problem(sizes, seed, far_below=0):
    """Returns (N,) and group indices (N,) for groups of ``sizes``; the first ``far_below``
    groups' returns 1e6 lower than the rest (a context the model says is hopeless)."""
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(len(sizes)), sizes)
    R = 3.0 * rng.normal(size=len(groups)) + rng.normal(size=len(sizes))[groups]
    R[groups < far_below] -= 1e6
    return torch.tensor(R, dtype=DT), torch.tensor(groups)


@pytest.mark.parametrize(("sizes", "eps", "seed"), [([5] * 8, 1.0, 0), ([2, 7, 3, 9, 4], 0.3, 1)])
def test_per_context_dual_is_the_dual_with_an_indicator_feature_per_context(sizes, eps, seed):
    R, groups = grouped_problem(sizes, seed, far_below=1)
    res = reps_module.solve_dual_per_context(R, groups, eps)
    onehot = torch.nn.functional.one_hot(groups).to(DT)
    ref = solve_dual(R, onehot, eps)  # the general solver, tested against L-BFGS above
    assert res.success and ref.success
    torch.testing.assert_close(res.weights, ref.weights, atol=1e-9, rtol=0)
    assert res.eta == pytest.approx(ref.eta, rel=1e-6)
    assert res.kl == pytest.approx(eps, rel=1e-6)
    # V(s) is theta up to a constant: the differences between groups agree
    d, d_ref = res.theta - res.theta[0], ref.theta - ref.theta[0]
    torch.testing.assert_close(d, d_ref, atol=1e-6 * float(R.abs().max()), rtol=0)
    n = torch.bincount(groups).to(DT)
    torch.testing.assert_close(torch.bincount(groups, weights=res.weights), n / n.sum())


def test_per_context_value_keeps_a_hopeless_context_weighted_where_a_linear_one_does_not():
    R, groups = grouped_problem([5] * 20, 2, far_below=1)
    s = groups.to(DT)[:, None]  # the context: group 0 at the edge of [0, 19]
    linear = solve_dual(R, s, 1.0).weights[groups == 0].sum()
    per_context = reps_module.solve_dual_per_context(R, groups, 1.0).weights[groups == 0].sum()
    assert float(linear) < 1e-6
    assert float(per_context) == pytest.approx(1 / 20, rel=1e-9)


def test_per_context_inactive_bound_and_equal_returns():
    R = torch.tensor([1.0, 3.0, 3.0, -5.0, 0.0, 2.0], dtype=DT)
    groups = torch.tensor([0, 0, 0, 1, 1, 1])
    # epsilon above the eta -> 0 limit, 0.5 log(3 / 2) + 0.5 log 3: each group's best (ties split)
    res = reps_module.solve_dual_per_context(R, groups, 2.0)
    torch.testing.assert_close(res.weights, torch.tensor([0, 0.25, 0.25, 0, 0, 0.5], dtype=DT))
    assert res.eta == 0.0 and "inactive" in res.message
    assert res.kl == pytest.approx(0.5 * math.log(1.5) + 0.5 * math.log(3.0))
    flat = reps_module.solve_dual_per_context(torch.tensor([1.0, 1.0, 4.0, 4.0]), groups[1:5], 1.0)
    assert flat.eta == math.inf
    torch.testing.assert_close(flat.weights, torch.full((4,), 0.25))


def test_per_context_dual_bad_input():
    R = torch.zeros(4, dtype=DT)
    with pytest.raises(ShapeError, match="groups"):
        reps_module.solve_dual_per_context(R, torch.zeros(3, dtype=torch.long), 1.0)
    with pytest.raises(ShapeError, match="groups"):
        reps_module.solve_dual_per_context(R, torch.zeros(4, dtype=DT), 1.0)
    with pytest.raises(ValueError, match="returns"):
        reps_module.solve_dual_per_context(
            torch.tensor([0.0, math.nan, 1.0, 2.0]), torch.tensor([0, 0, 1, 1]), 1.0
        )
    with pytest.raises(ConfigError, match="epsilon"):
        reps_module.solve_dual_per_context(R, torch.tensor([0, 0, 1, 1]), 0.0)


def test_per_context_update_learns_and_refuses_distinct_contexts():
    learner = ContextualREPS(epsilon=0.5, features="per_context")
    policy = learner.init_policy(
        LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 1.0, context_dim=1)
    )
    g = torch.Generator().manual_seed(0)
    before = expected_return(policy)
    for _ in range(6):
        s = (2 * torch.rand(60, 1, generator=g, dtype=DT) - 1).repeat_interleave(5, 0)
        om = policy.sample(s, generator=g)
        stats = learner.update(policy, s, om, toy_returns(s, om))
        assert stats["dual_success"] == 1.0
        assert stats["kl"] == pytest.approx(0.5, rel=1e-6)
    assert expected_return(policy) > before + 3.0
    s = torch.rand(20, 1, dtype=DT)
    with pytest.raises(
        ConfigError, match=r"each of the 20 contexts occurs once.*omegas_per_context"
    ):
        learner.update(policy, s, policy.sample(s), toy_returns(s, policy.sample(s)))
