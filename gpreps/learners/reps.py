"""Contextual episodic REPS: a pure dual solver and the stateful policy update around it.

Paper: Kupcsik et al. (AAAI 2013), "Contextual Episodic REPS", eqs. (2)-(5); the dual is from
Daniel et al. (2012). Symbols (shapes from docs/shapes.md):

| symbol      | shape  | meaning                                                          |
| ----------- | ------ | ---------------------------------------------------------------- |
| `R_i`       | (N,)   | return R_{s omega} of sample i                                   |
| `phi_i`     | (N, F) | context features phi(s_i) (`ContextFeatures`)                    |
| `phi_hat`   | (F,)   | mean_i phi_i, the feature average to match (eq. 4)               |
| `epsilon`   | ()     | bound on the relative entropy KL(p || q) (eq. 3)                 |
| `eta`       | () > 0 | Lagrange multiplier of the KL bound                              |
| `theta`     | (F,)   | multipliers of the feature constraint; V(s) = theta^T phi(s)     |
| `w_i`       | (N,)   | sample weights p^[i] ∝ exp((R_i - V(s_i)) / eta) (eq. 5)         |

The dual, minimised over eta > 0 and theta:

    g(eta, theta) = eta eps + theta^T phi_hat
                    + eta log( (1/N) sum_i exp((R_i - theta^T phi_i) / eta) )

Facts the solver relies on (w the weights at (eta, theta), KL(w) = sum_i w_i log(N w_i)):

* dg/dtheta = phi_hat - sum_i w_i phi_i, so the optimum matches the feature averages (eq. 4);
* dg/deta = eps - KL(w), so at an interior optimum the KL bound (eq. 3) is active;
* for fixed eta, g is convex in theta (a log-sum-exp), Hessian Cov_w(phi) / eta;
* h(eta) = min_theta g(eta, theta) is convex, hence KL(eta) = eps - h'(eta) is non-increasing.

Algorithm: returns are shifted by their max and divided by their std, features are centred and
whitened (an SVD also drops collinear or constant directions). Under this affine change
g_raw(std * eta', std * P theta') = max R + std * g'(eta', theta'), so the minimisers map back
exactly and the weights are unchanged. In normalised units theta is found by a damped Newton
method for each eta (warm-started), and eta by Brent's method on log eta for KL(eta) = eps
after a bracketing search over decades. Newton steps the offset from its start point, so the
log-weights (R_i - theta^T phi_i) / eta are exact to round-off even at small eta (stepping
theta itself would quantise them to ulp(theta) / eta, 1e-6 at eta = 1e-10). h is convex with
h' = eps - KL, so h(eta) - inf h <= eta (eps - KL(eta)): while KL < eps the walk down goes on
until this bound is below 1e-8 (or eta = 1e-10), however flat KL(eta) has become -- with few
samples per feature KL reaches its eta -> 0 limit within a decade or two while h still falls.
If KL never reaches eps (eps at least the largest KL the feature constraint allows, e.g.
eps >= log N with F = 0) the bound is inactive: the dual optimum is eta -> 0, and the solver
returns that last eta, whose dual value is within 1e-8 std(R) of the infimum (1e-10 eps std(R)
for eps > 100). Stopping there rather than at eta = 1e-10 keeps the weights from resolving
return differences of order eta, i.e. round-off, where the returns are explained by the
features. If all returns are equal the optimum is eta -> infinity with uniform weights; `eta`
is then ``inf``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.optimize import brentq
from scipy.special import logsumexp
from torch import Tensor

from gpreps.errors import ConfigError, ShapeError, check_finite, check_samples, check_shape
from gpreps.policies.upper import (
    POLICY_FEATURES,
    ContextFeatures,
    LinearGaussianPolicy,
    check_covariance_fit,
)

__all__ = [
    "ContextFeatures",
    "ContextualREPS",
    "DualResult",
    "solve_dual",
    "solve_dual_per_context",
]

log = logging.getLogger(__name__)

# All in normalised units (returns / std(R), whitened features).
_LOG_ETA_MIN = math.log(1e-10)
_LOG_ETA_MAX = math.log(1e10)
_GRAD_TOL = 1e-10  # Newton stops when max |phi_hat - sum w phi| is below this
_ACCEPT_TOL = 1e-7  # feature mismatch above this at the end means failure
_INACTIVE_TOL = 1e-8  # walk down in eta until eta (eps - KL) <= this (bound inactive)
_DECADE = math.log(10.0)


@dataclass
class DualResult:
    """Outcome of `solve_dual`.

    Attributes:
        weights: (N,) non-negative, summing to one (in the dtype/device of ``returns``).
        eta: KL multiplier in raw return units (``inf`` when all returns are equal).
        theta: (F,) value-function parameters, V(s) = theta^T phi(s), raw units.
        kl: realised KL, sum_i w_i log(N w_i).
        success: False if the optimiser failed (weights are then uniform).
        message: what happened, for logs.
    """

    weights: Tensor
    eta: float
    theta: Tensor
    kl: float
    success: bool
    message: str


# ---------------------------------------------------------------------------- validation
def _check_epsilon(epsilon: float) -> float:
    try:
        eps = float(epsilon)
    except (TypeError, ValueError):
        raise ConfigError(f"epsilon={epsilon!r} is not a number") from None
    if not (math.isfinite(eps) and eps > 0):
        raise ConfigError(f"epsilon={epsilon!r} is out of range: it must be finite and > 0")
    return eps


# ---------------------------------------------------------------------------- numerics
def _whiten(phi: np.ndarray) -> np.ndarray:
    """Map (N, F) features to P (F, k) with (phi - mean) @ P centred, uncorrelated, unit variance.

    Constant columns and collinear directions are dropped (k <= F).
    """
    N, F = phi.shape
    if F == 0 or N < 2:
        return np.zeros((F, 0))
    x = phi - phi.mean(axis=0)
    sd = x.std(axis=0)
    keep = sd > 1e-13 * np.maximum(np.abs(phi).max(axis=0), 1e-300)
    P = np.zeros((F, 0))
    if keep.any():
        xs = x[:, keep] / sd[keep]
        _, S, Vt = np.linalg.svd(xs / math.sqrt(N), full_matrices=False)
        rank = int((S > 1e-10 * S[0]).sum())
        P = np.zeros((F, rank))
        P[keep] = (Vt[:rank].T / S[:rank]) / sd[keep][:, None]
    return P


def _theta_newton(
    r: np.ndarray, phi: np.ndarray, eta: float, theta: np.ndarray, max_iter: int = 100
) -> tuple[np.ndarray, np.ndarray, float]:
    """Minimise g(eta, .) over theta for fixed eta (normalised units, phi centred).

    Newton works on the offset delta = theta' - theta from the start ``theta``: the residuals
    a = r - phi theta are formed once, and z = (a - phi delta) / eta. Stepping theta itself
    would quantise z to steps of ulp(theta) / eta (about 1e-6 at eta = 1e-10), which the
    feature match cannot get below; delta is small, so z is exact to round-off for any eta.

    Returns (theta (k,), log-weights (N,), max |feature mismatch|).
    """
    a = r - phi @ theta
    a = a - a.max()  # a constant shift changes neither the weights nor the minimiser

    def evaluate(delta: np.ndarray) -> tuple[float, np.ndarray]:
        z = (a - phi @ delta) / eta
        lse = float(logsumexp(z))
        # phi_hat is 0 up to round-off, so g(eta, theta + delta) = eta * lse + const
        return lse, z - lse

    k = phi.shape[1]
    delta = np.zeros(k)
    f, logw = evaluate(delta)
    if k == 0:
        return theta, logw, 0.0
    eye = np.eye(k)
    for _ in range(max_iter):
        w = np.exp(logw)
        m = phi.T @ w
        gmax = float(np.abs(m).max())
        if gmax <= _GRAD_TOL:
            break
        d = phi - m
        # Newton step of lse(delta): gradient -m / eta, Hessian Cov_w(phi) / eta^2 (damped)
        step = eta * np.linalg.solve((d.T * w) @ d + 1e-10 * eye, m)
        slope = -float(m @ step) / eta
        slack = 1e-14 * max(abs(f), 1.0)  # accept round-off level increases near the optimum
        t = 1.0
        while True:
            f_new, logw_new = evaluate(delta + t * step)
            if f_new <= f + 1e-4 * t * slope + slack:
                break
            t *= 0.5
            if t < 1e-12:
                return theta + delta, logw, gmax
        delta, f, logw = delta + t * step, f_new, logw_new
    w = np.exp(logw)
    return theta + delta, logw, float(np.abs(phi.T @ w).max())


class _NormalisedDual:
    """KL(eta) with theta*(eta) solved inside, warm-started from the last call."""

    def __init__(self, r: np.ndarray, phi: np.ndarray) -> None:
        self.r, self.phi = r, phi
        self.log_n = math.log(r.shape[0])
        self.theta = np.zeros(phi.shape[1])

    def solve(self, log_eta: float) -> tuple[np.ndarray, float, float]:
        """-> (log-weights (N,), KL, feature mismatch) at eta = exp(log_eta)."""
        self.theta, logw, mismatch = _theta_newton(self.r, self.phi, math.exp(log_eta), self.theta)
        kl = max(float(np.exp(logw) @ (logw + self.log_n)), 0.0)
        return logw, kl, mismatch


def _solve_normalised(
    r: np.ndarray, phi: np.ndarray, eps: float
) -> tuple[float, np.ndarray, np.ndarray, float, float, str]:
    """Solve the dual in normalised units.

    Returns (log eta, theta (k,), log-weights (N,), KL, feature mismatch, note).
    Raises RuntimeError (or a scipy/numpy error) on failure.
    """
    dual = _NormalisedDual(r, phi)
    log_eta = 0.0
    logw, kl, mismatch = dual.solve(log_eta)
    if kl == eps:
        return log_eta, dual.theta, logw, kl, mismatch, "KL bound active"
    if kl > eps:  # eta too small: walk up until KL <= eps
        while kl > eps:
            lo, log_eta = log_eta, log_eta + _DECADE
            if log_eta > _LOG_ETA_MAX:
                raise RuntimeError(f"KL={kl:.3g} > epsilon even at the largest eta")
            logw, kl, mismatch = dual.solve(log_eta)
        hi = log_eta
    else:  # walk down until KL >= eps, or until g is provably within _INACTIVE_TOL of its infimum
        # h(eta) = min_theta g is convex with h' = eps - KL, so h(eta) - inf h <= eta (eps - KL).
        # KL stalling is no stopping signal: with few samples per feature KL reaches its eta -> 0
        # limit within a decade or two while h still falls by eta (eps - KL).
        while kl < eps:
            excess = math.exp(log_eta) * (eps - kl)
            if excess <= _INACTIVE_TOL or log_eta <= _LOG_ETA_MIN:
                note = (
                    f"KL bound inactive: KL {kl:.6g} < epsilon={eps:.6g} down to "
                    f"eta={math.exp(log_eta):.0e} std(R), dual value within {excess:.1e} std(R) "
                    "of its infimum"
                )
                return log_eta, dual.theta, logw, kl, mismatch, note
            hi, log_eta = log_eta, max(log_eta - _DECADE, _LOG_ETA_MIN)
            logw, kl, mismatch = dual.solve(log_eta)
        lo = log_eta
    root = brentq(lambda x: dual.solve(x)[1] - eps, lo, hi, xtol=1e-12, rtol=1e-12, maxiter=200)
    logw, kl, mismatch = dual.solve(root)
    return float(root), dual.theta, logw, kl, mismatch, "KL bound active"


# ---------------------------------------------------------------------------- public solver
def solve_dual(returns: Tensor, features: Tensor, epsilon: float) -> DualResult:
    """Minimise the contextual REPS dual and return the sample weights (paper eq. 5).

    Args:
        returns: (N,) finite returns R_i.
        features: (N, F) context features phi(s_i); F may be 0. No constant feature needed.
        epsilon: KL bound (> 0).

    Returns:
        DualResult with weights (N,), eta, theta (F,), realised KL, success, message.
        Numerical failure gives ``success=False`` and uniform weights; it never raises.

    Raises:
        ConfigError: epsilon not finite and > 0.
        ShapeError: returns not (N,) with N >= 1, or features not (N, F).
        ValueError: non-finite returns or features (says how many).
    """
    eps = _check_epsilon(epsilon)
    if returns.ndim != 1 or returns.shape[0] < 1:
        raise ShapeError(f"returns has shape {tuple(returns.shape)}, expected (N,) with N >= 1")
    N = returns.shape[0]
    if features.ndim != 2:
        raise ShapeError(f"features has shape {tuple(features.shape)}, expected ({N}, F)")
    check_shape("features", features, (N, None))
    check_finite("returns", returns)
    check_finite("features", features)
    F = features.shape[1]
    w_dtype = returns.dtype if returns.dtype.is_floating_point else torch.float64
    t_dtype = features.dtype if features.dtype.is_floating_point else torch.float64

    def result(w: np.ndarray, eta: float, theta: np.ndarray, ok: bool, msg: str) -> DualResult:
        w = np.clip(w, 0.0, None)
        w = w / w.sum()
        kl = float(np.sum(w[w > 0] * np.log(N * w[w > 0])))
        return DualResult(
            weights=torch.as_tensor(w, dtype=w_dtype, device=returns.device),
            eta=float(eta),
            theta=torch.as_tensor(theta, dtype=t_dtype, device=features.device),
            kl=max(kl, 0.0),
            success=ok,
            message=msg,
        )

    R = returns.detach().to("cpu", torch.float64).numpy()
    Phi = features.detach().to("cpu", torch.float64).numpy()
    uniform, zeros = np.full(N, 1.0 / N), np.zeros(F)
    shift, scale = float(R.max()), float(R.std())
    if scale == 0.0 or scale <= 1e-14 * float(np.abs(R).max()):
        return result(uniform, math.inf, zeros, True, "all returns equal: uniform weights")
    r = (R - shift) / scale
    P = _whiten(Phi)
    phi = (Phi - Phi.mean(axis=0)) @ P
    try:
        log_eta, theta_n, logw, kl, mismatch, note = _solve_normalised(r, phi, eps)
    except (RuntimeError, ValueError, np.linalg.LinAlgError, FloatingPointError) as err:
        log.debug("REPS dual failed: %s", err)
        return result(uniform, math.nan, zeros, False, f"dual optimisation failed: {err}")
    w = np.exp(logw)
    if not (np.isfinite(w).all() and w.sum() > 0):
        return result(uniform, math.nan, zeros, False, "dual optimisation gave non-finite weights")
    if mismatch > _ACCEPT_TOL:
        msg = f"feature averages not matched (whitened mismatch {mismatch:.3g})"
        return result(uniform, math.nan, zeros, False, msg)
    if kl > eps * (1 + 1e-6):
        return result(uniform, math.nan, zeros, False, f"KL={kl:.6g} exceeds epsilon={eps:.6g}")
    eta = scale * math.exp(log_eta)
    theta = scale * (P @ theta_n)
    log.debug("REPS dual: eta=%.6g kl=%.6g (%s)", eta, kl, note)
    return result(w, eta, theta, True, f"{note}; KL={kl:.6g}, epsilon={eps:.6g}")


def solve_dual_per_context(returns: Tensor, groups: Tensor, epsilon: float) -> DualResult:
    """The dual with a value V free at each context: ``solve_dual`` with one indicator feature
    per group of samples that share a context, solved in closed form but for eta.

    With phi(s) the indicator of s's group g (of n_g samples), the feature constraint gives
    every group its share n_g / N of the weight, theta*(eta)_g = eta log mean_{i in g}
    exp(R_i / eta), and within a group the weights are a softmax of R / eta; eta is shared, the
    root of KL(eta) = epsilon with KL = sum_g (n_g / N) KL_g. It is the E-step of MPO
    (Abdolmaleki et al., "Maximum a Posteriori Policy Optimisation", ICLR 2018) on a sampled
    context with several omegas: a context whose returns are all far below the others' still
    weighs its share, where a V linear or quadratic in s cannot follow a sharp drop and leaves
    such a context without weight (its policy mean then follows the fit to the rest).

    Args:
        returns: (N,) finite returns.
        groups: (N,) integer group index of each sample (the context it shares).
        epsilon: KL bound (> 0).

    Returns:
        DualResult: weights (N,), eta (0.0 when the bound is inactive: epsilon at least
        sum_g (n_g / N) log(n_g / #maxima_g), weights on each group's best samples; ``inf``
        when every group's returns are constant), theta (G,) the value of each group in index
        order, realised KL, success, message.

    Raises:
        ConfigError: epsilon not finite and > 0.
        ShapeError: returns not (N,) with N >= 1, groups not (N,) of integers.
        ValueError: non-finite returns.
    """
    eps = _check_epsilon(epsilon)
    if returns.ndim != 1 or returns.shape[0] < 1:
        raise ShapeError(f"returns has shape {tuple(returns.shape)}, expected (N,) with N >= 1")
    N = returns.shape[0]
    if groups.shape != (N,) or groups.dtype.is_floating_point or groups.dtype == torch.bool:
        raise ShapeError(
            f"groups has shape {tuple(groups.shape)} and dtype {groups.dtype}, "
            f"expected ({N},) integers"
        )
    check_finite("returns", returns)
    w_dtype = returns.dtype if returns.dtype.is_floating_point else torch.float64
    R = returns.detach().to("cpu", torch.float64).numpy()
    _, g = np.unique(groups.detach().cpu().numpy(), return_inverse=True)
    G = int(g.max()) + 1
    n = np.bincount(g, minlength=G).astype(np.float64)
    top = np.full(G, -np.inf)
    np.maximum.at(top, g, R)
    z = R - top[g]  # <= 0, 0 at each group's best
    share = n[g] / N  # each sample's group share n_g / N

    def weights(eta: float) -> tuple[np.ndarray, float, np.ndarray]:
        """-> weights (N,), KL, log mean_g exp(z / eta) (G,) at eta > 0."""
        e = np.exp(z / eta)  # the group's best has e = 1: no overflow, no empty group
        total = np.bincount(g, weights=e, minlength=G)
        within = e / total[g]
        w = share * within
        pos = w > 0
        kl = float(np.sum(w[pos] * np.log(N * w[pos])))
        return w, max(kl, 0.0), np.log(total / n)

    def result(w, eta, theta, msg):
        w = w / w.sum()
        pos = w > 0
        kl = float(np.sum(w[pos] * np.log(N * w[pos])))  # sum_i w_i log(w_i / (1 / N))
        return DualResult(
            weights=torch.as_tensor(w, dtype=w_dtype, device=returns.device),
            eta=float(eta),
            theta=torch.as_tensor(theta, dtype=torch.float64),
            kl=max(kl, 0.0),
            success=True,
            message=msg,
        )

    best = z == 0.0
    ties = np.bincount(g, weights=best.astype(np.float64), minlength=G)
    if bool((ties == n).all()):
        return result(share / n[g], math.inf, top, "every group's returns equal: uniform weights")
    kl_max = float(np.sum(n / N * np.log(n / ties)))  # the eta -> 0 limit: each group's best
    if kl_max <= eps:
        w = np.where(best, share / ties[g], 0.0)
        msg = f"KL bound inactive: KL {kl_max:.6g} <= epsilon={eps:.6g} at eta -> 0"
        return result(w, 0.0, top, msg)
    scale = float(np.std(z))
    lo = hi = math.log(scale)
    while weights(math.exp(lo))[1] <= eps:  # KL is non-increasing in eta
        lo -= _DECADE
    while weights(math.exp(hi))[1] > eps:
        hi += _DECADE
    root = brentq(
        lambda x: weights(math.exp(x))[1] - eps, lo, hi, xtol=1e-12, rtol=1e-12, maxiter=200
    )
    eta = math.exp(root)
    w, kl, log_mean = weights(eta)
    return result(w, eta, top + eta * log_mean, f"KL bound active; KL={kl:.6g}, epsilon={eps:.6g}")


# ---------------------------------------------------------------------------- update
PER_CONTEXT = "per_context"
"""The value-function kind of `ContextualREPS` that is free at each context."""


def context_groups(contexts: Tensor) -> Tensor:
    """``(N,)`` group index of each row of ``contexts (N, C)``, equal rows sharing one.

    Raises:
        ConfigError: no context occurs twice (a per-context value would not learn: each
            sample would weigh 1 / N whatever its return).
    """
    _, groups = torch.unique(contexts, dim=0, return_inverse=True)
    if int(groups.max()) + 1 == contexts.shape[0] and contexts.shape[0] > 1:
        raise ConfigError(
            f"features={PER_CONTEXT!r}: each of the {contexts.shape[0]} contexts occurs once; a "
            "value free at each context needs several omegas per context "
            "(algorithm.source.omegas_per_context >= 2)"
        )
    return groups


class ContextualREPS:
    """One contextual REPS policy update: solve the dual, then weighted ML (eqs. 5, 6).

    Args:
        epsilon: KL bound (> 0).
        features: the value function's features: a `ContextFeatures` kind (``"linear"``,
            ``"quadratic"``, ``"none"``) or an instance, or ``"per_context"``: V free at each
            context (`solve_dual_per_context`), for samples that draw several omegas per
            context (``omegas_per_context`` of `gpreps.sources.ModelRollouts`). ``"rbf"``:
            Gaussian bumps on a grid over the sampled contexts (`ContextFeatures`).
        min_variance: absolute eigenvalue floor of the fitted Sigma (see
            `LinearGaussianPolicy.fit`).
        ridge: relative ridge on the context gain A in the fit.
        covariance: the covariance fit, ``"ml"`` (textbook weighted ML, the paper's),
            ``"old_mean"`` (around the sampling mean, unbiased; as bolero's C-REPS) or
            ``"entropy"`` (ML with a bounded entropy loss per update); see
            `gpreps.policies.upper`.
        max_entropy_loss: entropy loss bound per update in nats (``covariance="entropy"``).
        policy_features: the features of the policy's mean a + A phi(s), ``"linear"`` (the
            paper's) or ``"quadratic"``; `init_policy` extends a linear initial policy.
        rbf_centres: grid points per context dimension of ``features="rbf"``.
    """

    def __init__(
        self,
        epsilon: float = 1.0,
        features: str | ContextFeatures = "linear",
        min_variance: float = 1e-6,
        ridge: float = 1e-8,
        covariance: str = "entropy",
        max_entropy_loss: float = 1.0,
        policy_features: str = "linear",
        rbf_centres: int = 5,
    ) -> None:
        self.epsilon = _check_epsilon(epsilon)
        if policy_features not in POLICY_FEATURES:
            raise ConfigError(
                f"policy_features={policy_features!r} is unknown; allowed: {list(POLICY_FEATURES)}"
            )
        self.policy_features = policy_features
        self.per_context = isinstance(features, str) and features == PER_CONTEXT
        if self.per_context:
            self.features = None
        else:
            if isinstance(features, str) and features not in ContextFeatures.KINDS:
                raise ConfigError(
                    f"features={features!r} is unknown; allowed: "
                    f"{[*ContextFeatures.KINDS, PER_CONTEXT]}"
                )
            self.features = (
                features
                if isinstance(features, ContextFeatures)
                else ContextFeatures(features, centres=rbf_centres)
            )
        if not (min_variance >= 0):
            raise ConfigError(f"min_variance={min_variance!r} is out of range: it must be >= 0")
        if not (ridge >= 0):
            raise ConfigError(f"ridge={ridge!r} is out of range: it must be >= 0")
        self.min_variance = float(min_variance)
        self.ridge = float(ridge)
        self.covariance = check_covariance_fit(covariance)
        if not (max_entropy_loss >= 0 and math.isfinite(max_entropy_loss)):
            raise ConfigError(
                f"max_entropy_loss={max_entropy_loss!r} is out of range: it must be finite, >= 0"
            )
        self.max_entropy_loss = float(max_entropy_loss)

    def init_policy(self, initial: LinearGaussianPolicy) -> LinearGaussianPolicy:
        """The policy to start from: ``initial`` with ``policy_features`` (the same mean)."""
        return initial.with_features(self.policy_features)

    def dual(self, contexts: Tensor, returns: Tensor) -> DualResult:
        """The REPS weights of samples at ``contexts (N, C)`` with ``returns (N,)`` under this
        learner's value function (what `update` fits the policy to)."""
        if self.per_context:
            return solve_dual_per_context(returns, context_groups(contexts), self.epsilon)
        return solve_dual(returns, self.features(contexts), self.epsilon)

    def update(
        self,
        policy: LinearGaussianPolicy,
        contexts: Tensor,
        omegas: Tensor,
        returns: Tensor,
        model: Any = None,
    ) -> dict[str, float]:
        """Update ``policy`` in place from samples; returns statistics.

        Args:
            policy: the current policy (refitted in place unless the dual fails).
            contexts: (N, C), omegas: (N, W), returns: (N,).
            model: the sample source's fitted model (:class:`gpreps.interfaces.Learner`);
                unused: REPS learns from the samples alone.

        Returns:
            {"kl", "eta", "entropy" (mean over ``contexts``), "ess" (1 / sum w^2),
            "dual_success" (1.0 or 0.0), "dual_s" and "policy_fit_s" (seconds)}. On dual
            failure the policy is left unchanged.
        """
        check_samples(contexts, omegas, returns, policy.context_dim, policy.omega_dim, "returns")
        t0 = time.perf_counter()
        res = self.dual(contexts, returns)
        t1 = time.perf_counter()
        w = res.weights.to(torch.float64)
        ess = float(1.0 / (w**2).sum()) if bool(torch.isfinite(w).all()) else math.nan
        if res.success:
            policy.fit(
                contexts,
                omegas,
                res.weights,
                ridge=self.ridge,
                min_variance=self.min_variance,
                covariance=self.covariance,
                max_entropy_loss=self.max_entropy_loss,
            )
        else:
            log.warning("REPS dual failed, keeping the previous policy: %s", res.message)
        return {
            "kl": float(res.kl),
            "eta": float(res.eta),
            "entropy": float(policy.entropy(contexts).mean()),
            "ess": ess,
            "dual_success": 1.0 if res.success else 0.0,
            "dual_s": t1 - t0,
            "policy_fit_s": time.perf_counter() - t1,
        }

    def state_dict(self) -> dict[str, Any]:
        """No state besides the configuration: an empty dict."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Accepts what `state_dict` returned (nothing to restore)."""
        if not isinstance(state, Mapping):
            raise ConfigError(f"state={state!r} must be a mapping")
