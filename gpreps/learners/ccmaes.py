"""Contextual CMA-ES (Abdolmaleki, Price, Lau, Reis, Neumann; IJCAI 2017).

A contextual policy search learner beside `ContextualREPS` and `CrKR`, with the same small
interface (`init_policy`, `update`, `state_dict`, `load_state_dict`). It keeps the policy
linear-Gaussian, pi(omega | s) = N(a + A s, sigma^2 C), and adapts it as CMA-ES does, with the
mean replaced by a weighted linear regression on the context and every mean shift averaged over
the sampled contexts. Symbols (shapes from docs/shapes.md):

| symbol      | shape  | meaning                                                           |
| ----------- | ------ | ----------------------------------------------------------------- |
| `N`, `n`    | ()     | samples in the update, omega dimension W                          |
| `mu`        | ()     | number of selected samples, floor(N * mu_fraction)                |
| `w_k`       | (N,)   | recombination weights by rank: ln(mu + 1/2) - ln k for k <= mu, 0 |
| `mu_eff`    | ()     | 1 / sum w_k^2                                                     |
| `V(s)`      | ()     | baseline: least squares of the returns on polynomial features of s |
| `m(s)`      | (W,)   | policy mean a + A s; `m_old`, `m_new` before and after the update |
| `sigma`     | ()     | step size                                                         |
| `C`         | (W, W) | covariance shape                                                  |
| `p_c`,`p_s` | (W,)   | evolution paths of C and of sigma                                 |

One update (generation g, samples (s_k, omega_k, R_k) drawn from the current policy):

1. advantages R_k - V(s_k) (the baseline removes what only depends on the context), ranked;
   the k-th best sample gets weight w_k.
2. mean: weighted least squares omega ~ a + A s with the weights w (`weighted_linear_fit`).
3. y_k = (omega_k - m_old(s_k)) / sigma, and the mean shift
   y_w = (1/N) sum_k (m_new(s_k) - m_old(s_k)) / sigma, averaged over the sampled contexts.
4. p_s <- (1 - c_s) p_s + sqrt(c_s (2 - c_s) mu_eff) C^{-1/2} y_w
   h_s = [ |p_s| / sqrt(1 - (1 - c_s)^(2 (g + 1))) < (1.4 + 2 / (n + 1)) E|N(0, I)| ]
   p_c <- (1 - c_c) p_c + h_s sqrt(c_c (2 - c_c) mu_eff) y_w
5. C <- (1 - c_1 - c_mu) C + c_1 (p_c p_c^T + (1 - h_s) c_c (2 - c_c) C) + c_mu sum_k w_k y_k y_k^T
6. sigma <- sigma exp((c_s / d_s) (|p_s| / E|N(0, I)| - 1))

with the default learning rates of CMA-ES (Hansen, "The CMA Evolution Strategy: A Tutorial",
2016, eqs. 53-58): c_c = (4 + mu_eff/n) / (n + 4 + 2 mu_eff/n), c_s = (mu_eff + 2) /
(n + mu_eff + 5), c_1 = 2 / ((n + 1.3)^2 + mu_eff), c_mu = min(1 - c_1, 2 (mu_eff - 2 +
1/mu_eff) / ((n + 2)^2 + mu_eff)), d_s = 1 + 2 max(0, sqrt((mu_eff - 1)/(n + 1)) - 1) + c_s.

The samples of an update must come from the current policy (fresh samples each update: the
model-based sources draw M new ones; for real episodes use a window equal to the episodes per
update). The learner's state (sigma, C, the paths, g) is in `state_dict`, so a resumed run
continues exactly. The policy's Sigma is sigma^2 C after each update, with the eigenvalue floor
``min_variance``; `init_policy` splits the initial Sigma into sigma = det(Sigma)^(1/2n) and C.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from gpreps.errors import ConfigError, check_finite, check_samples
from gpreps.policies.upper import LinearGaussianPolicy, floor_eigenvalues, weighted_linear_fit

__all__ = ["ContextualCMAES", "cmaes_constants", "polynomial_features"]


def polynomial_features(contexts: Tensor, degree: int) -> Tensor:
    """[1, s, s_i s_j (i <= j) if degree 2]: contexts (N, C) -> (N, P)."""
    ones = contexts.new_ones((contexts.shape[0], 1))
    if degree == 0:
        return ones
    parts = [ones, contexts]
    if degree == 2:
        C = contexts.shape[1]
        i, j = torch.triu_indices(C, C, device=contexts.device)
        parts.append(contexts[:, i] * contexts[:, j])
    return torch.cat(parts, dim=1)


def cmaes_constants(n: int, mu_eff: float) -> dict[str, float]:
    """CMA-ES's default learning rates for dimension n (module docstring)."""
    c_c = (4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n)
    c_s = (mu_eff + 2) / (n + mu_eff + 5)
    c_1 = 2 / ((n + 1.3) ** 2 + mu_eff)
    c_mu = min(1 - c_1, 2 * (mu_eff - 2 + 1 / mu_eff) / ((n + 2) ** 2 + mu_eff))
    d_s = 1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (n + 1)) - 1) + c_s
    chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
    return {"c_c": c_c, "c_s": c_s, "c_1": c_1, "c_mu": c_mu, "d_s": d_s, "chi_n": chi_n}


class ContextualCMAES:
    """Contextual CMA-ES policy update (module docstring).

    Args:
        mu_fraction: share of the samples that get a positive weight, in (0, 1].
        baseline_degree: degree (0, 1 or 2) of the polynomial baseline V(s) on the context;
            lowered automatically when there are too few samples to fit it.
        ridge: relative ridge of the mean regression (see `gpreps.policies.upper`) and of the
            baseline's least squares.
        min_variance: absolute eigenvalue floor of the policy's Sigma.
    """

    def __init__(
        self,
        mu_fraction: float = 0.5,
        baseline_degree: int = 2,
        ridge: float = 1e-8,
        min_variance: float = 1e-12,
    ) -> None:
        if not (0 < mu_fraction <= 1):
            raise ConfigError(f"mu_fraction={mu_fraction!r} is out of range: it must be in (0, 1]")
        if baseline_degree not in (0, 1, 2):
            raise ConfigError(f"baseline_degree={baseline_degree!r} must be 0, 1 or 2")
        if not (ridge >= 0):
            raise ConfigError(f"ridge={ridge!r} is out of range: it must be >= 0")
        if not (min_variance >= 0):
            raise ConfigError(f"min_variance={min_variance!r} is out of range: it must be >= 0")
        self.mu_fraction = float(mu_fraction)
        self.baseline_degree = int(baseline_degree)
        self.ridge = float(ridge)
        self.min_variance = float(min_variance)
        self._state: dict[str, Tensor] | None = None

    # ------------------------------------------------------------------ state
    def init_policy(self, initial: LinearGaussianPolicy) -> LinearGaussianPolicy:
        """A copy of ``initial``; sigma and C are taken from its Sigma, paths start at 0."""
        policy = initial.copy()
        W = policy.omega_dim
        logdet = 2.0 * float(torch.log(torch.diagonal(policy.scale_tril)).sum())
        sigma = math.exp(logdet / (2 * W))
        self._state = {
            "sigma": torch.tensor(sigma, dtype=torch.float64),
            "C": (policy.Sigma / sigma**2).to(torch.float64).clone(),
            "p_c": torch.zeros(W, dtype=torch.float64),
            "p_s": torch.zeros(W, dtype=torch.float64),
            "generation": torch.tensor(0, dtype=torch.int64),
        }
        return policy

    def state_dict(self) -> dict[str, Any]:
        """sigma, C, p_c, p_s, generation (empty before `init_policy`)."""
        return {} if self._state is None else {k: v.clone() for k, v in self._state.items()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what `state_dict` returned."""
        if not isinstance(state, Mapping):
            raise ConfigError(f"state={state!r} must be a mapping")
        if not state:
            self._state = None
            return
        missing = {"sigma", "C", "p_c", "p_s", "generation"} - set(state)
        if missing:
            raise ConfigError(f"contextual CMA-ES state lacks {sorted(missing)}")
        self._state = {k: torch.as_tensor(state[k]).clone() for k in state}

    # ------------------------------------------------------------------ update
    def _advantages(self, s: Tensor, R: Tensor) -> Tensor:
        N = s.shape[0]
        degree = self.baseline_degree
        while degree > 0 and polynomial_features(s[:1], degree).shape[1] >= N:
            degree -= 1  # too few samples for this baseline
        X = polynomial_features(s, degree)
        G = X.T @ X
        G = G + self.ridge * torch.diag(torch.diagonal(G)).clamp_min(1e-300)
        beta = torch.linalg.lstsq(G, X.T @ R.unsqueeze(-1)).solution.squeeze(-1)
        return R - X @ beta

    def update(
        self,
        policy: LinearGaussianPolicy,
        contexts: Tensor,
        omegas: Tensor,
        returns: Tensor,
        model: Any = None,
    ) -> dict[str, float]:
        """Update ``policy`` in place from samples of the current policy; returns statistics.

        Args:
            policy: the current policy (the one the samples were drawn from).
            contexts: (N, C), omegas: (N, W), returns: (N,) finite, N >= 2.
            model: the sample source's fitted model (:class:`gpreps.interfaces.Learner`);
                unused: C-CMA-ES learns from the samples alone.

        Returns:
            {"sigma", "entropy" (mean over ``contexts``), "mu_eff", "h_sigma",
            "mean_shift" (|y_w|, in units of sigma)}.
        """
        N = check_samples(contexts, omegas, returns, policy.context_dim, policy.omega_dim)
        if N < 2:
            raise ConfigError(f"contextual CMA-ES needs N >= 2 samples per update, got {N}")
        for name, t in (("contexts", contexts), ("omegas", omegas), ("returns", returns)):
            check_finite(name, t)
        if self._state is None:
            self.init_policy(policy)
        st = self._state
        dt = torch.float64
        s, om, R = (t.detach().to("cpu", dt) for t in (contexts, omegas, returns))
        n = policy.omega_dim
        sigma = float(st["sigma"])
        Cm, p_c, p_s = st["C"].to(dt), st["p_c"].to(dt), st["p_s"].to(dt)
        g = int(st["generation"])

        # 1. rank-based weights on the advantages
        mu = max(1, int(N * self.mu_fraction))
        order = torch.argsort(self._advantages(s, R), descending=True)
        raw = math.log(mu + 0.5) - torch.log(torch.arange(1, mu + 1, dtype=dt))
        w = torch.zeros(N, dtype=dt)
        w[order[:mu]] = raw / raw.sum()
        mu_eff = 1.0 / float((w**2).sum())
        k = cmaes_constants(n, mu_eff)

        # 2.-3. mean regression and the averaged mean shift
        m_old = policy.mean(s).to(dt)
        phi = policy.phi(s).to(dt)
        a, A = weighted_linear_fit(phi, om, w, self.ridge)
        m_new = a + phi @ A.T
        y = (om - m_old) / sigma  # (N, W)
        y_w = (m_new - m_old).mean(0) / sigma

        # 4. evolution paths
        evals, evecs = torch.linalg.eigh(0.5 * (Cm + Cm.T))
        evals = evals.clamp_min(torch.finfo(dt).tiny)
        C_isqrt = (evecs / evals.sqrt()) @ evecs.T
        p_s = (1 - k["c_s"]) * p_s + math.sqrt(k["c_s"] * (2 - k["c_s"]) * mu_eff) * (C_isqrt @ y_w)
        ps_norm = float(p_s.norm())
        h_s = (
            ps_norm / math.sqrt(1 - (1 - k["c_s"]) ** (2 * (g + 1)))
            < (1.4 + 2 / (n + 1)) * k["chi_n"]
        )
        p_c = (1 - k["c_c"]) * p_c + float(h_s) * math.sqrt(
            k["c_c"] * (2 - k["c_c"]) * mu_eff
        ) * y_w

        # 5. covariance: rank-one (path) and rank-mu (selected steps from the old mean)
        rank_mu = (y * w[:, None]).T @ y
        delta = (1 - float(h_s)) * k["c_c"] * (2 - k["c_c"])
        Cm = (1 - k["c_1"] - k["c_mu"]) * Cm + k["c_1"] * (torch.outer(p_c, p_c) + delta * Cm)
        Cm = Cm + k["c_mu"] * rank_mu
        Cm = 0.5 * (Cm + Cm.T)

        # 6. step size
        sigma = sigma * math.exp((k["c_s"] / k["d_s"]) * (ps_norm / k["chi_n"] - 1))
        if not (math.isfinite(sigma) and sigma > 0 and bool(torch.isfinite(Cm).all())):
            raise FloatingPointError(f"contextual CMA-ES diverged (sigma={sigma!r})")

        Sigma = floor_eigenvalues(sigma**2 * Cm, self.min_variance)
        pdt, dev = policy.a.dtype, policy.a.device
        policy.assign(*(t.to(device=dev, dtype=pdt) for t in (a, A, Sigma)))
        self._state = {
            "sigma": torch.tensor(sigma, dtype=dt),
            "C": Cm,
            "p_c": p_c,
            "p_s": p_s,
            "generation": torch.tensor(g + 1, dtype=torch.int64),
        }
        return {
            "sigma": sigma,
            "entropy": float(policy.entropy(contexts).mean()),
            "mu_eff": mu_eff,
            "h_sigma": float(h_s),
            "mean_shift": float(y_w.norm()),
        }
