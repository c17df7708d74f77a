"""Cost-regularized kernel regression (CrKR; Kober et al. 2010) with a linear kernel.

A model-free contextual policy search baseline of the paper (Fig. 6), used beside
`ContextualREPS` with the same learner interface. Symbols (shapes from docs/shapes.md):

| symbol     | shape  | meaning                                                           |
| ---------- | ------ | ----------------------------------------------------------------- |
| `s`        | (C,)   | context; `s~ = (s - loc) / scale` standardised with fixed scales  |
| `psi(s)`   | (P,)   | [1, s~], P = C + 1; the linear kernel k(s, s') = psi(s)^T psi(s')  |
| `Psi`      | (N, P) | psi of the N stored samples; K = Psi Psi^T (N, N)                 |
| `c_i`      | (N,)   | costs of the samples (`costs_from_returns`); Cm = diag(c)         |
| `lambda`   | () > 0 | regulariser; also the floor of the exploration variance           |
| `mu0(s)`   | (W,)   | mean of the initial policy, a0 + A0 s (prior mean)                |
| `sigma0`   | (W,)   | per-dimension std of the initial policy, sqrt(diag Sigma0)        |
| `Gamma`    | (N, W) | regression targets (omega_i - mu0(s_i)) / sigma0                  |

CrKR in its kernel (dual) form, with k(s) = Psi psi(s) (N,):

    mean(s) = mu0(s) + sigma0 * k(s)^T (K + lambda Cm)^{-1} Gamma
    var(s)  = k(s, s) + lambda - k(s)^T (K + lambda Cm)^{-1} k(s)

For the linear kernel we use the equivalent primal form (push-through and Woodbury
identities), with M = Psi^T Cm^{-1} Psi + lambda I (P, P):

    mean(s) = mu0(s) + sigma0 * psi^T M^{-1} Psi^T Cm^{-1} Gamma
    var(s)  = lambda + lambda psi^T M^{-1} psi

Exploration: omega ~ N(mean(s), var(s) * diag(sigma0^2)). Raw CrKR explores isotropically
with one scalar variance per context (the "uncorrelated exploration" the paper blames); we
apply it in omega coordinates normalised by the initial policy's std, and regress the
residual from the initial mean mu0(s), so the kernel prior shrinks towards the initial policy
rather than towards omega = 0. Before the first update the policy *is* the initial policy.

Costs from returns (`costs_from_returns`): c_i = (max R - R_i) / (max R - min R) + c_min, so
the best sample costs c_min, the worst 1 + c_min; invariant to shifting and scaling returns.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from gpreps.errors import (
    ConfigError,
    ShapeError,
    check_finite,
    check_positive,
    check_samples,
    check_shape,
)
from gpreps.policies.upper import LinearGaussianPolicy

__all__ = ["CrKR", "CrKRPolicy", "costs_from_returns"]


def costs_from_returns(returns: Tensor, c_min: float = 0.01) -> Tensor:
    """c_i = (max R - R_i) / (max R - min R) + c_min (all c_min if returns are equal).

    returns: (N,) -> costs (N,) in [c_min, 1 + c_min].
    """
    if returns.ndim != 1:
        raise ShapeError(f"returns has shape {tuple(returns.shape)}, expected (N,)")
    check_positive("c_min", c_min)
    check_finite("returns", returns)
    if returns.shape[0] == 0:
        return returns.clone()
    top, span = returns.max(), returns.max() - returns.min()
    span = span if float(span) > 0 else torch.ones_like(span)
    return (top - returns) / span + c_min


class CrKRPolicy:
    """CrKR upper-level policy with a linear kernel (same protocol as `LinearGaussianPolicy`).

    Args:
        initial: the initial linear-Gaussian policy (prior mean mu0 and scales sigma0).
        lam: lambda > 0.
        context_loc, context_scale: (C,) fixed context standardisation; ``None`` sets them from
            the contexts of the first `set_data` call (mean and std) and keeps them after.
    """

    def __init__(
        self,
        initial: LinearGaussianPolicy,
        lam: float = 0.5,
        context_loc: Tensor | None = None,
        context_scale: Tensor | None = None,
    ) -> None:
        check_positive("lam", lam)
        self.initial = initial.copy()
        self.lam = float(lam)
        ref = self.initial.a
        C, W = self.initial.context_dim, self.initial.omega_dim
        self.sigma0 = torch.sqrt(torch.diagonal(self.initial.Sigma))
        self.scales_fixed = context_loc is not None or context_scale is not None
        self.context_loc = torch.zeros(C, dtype=ref.dtype, device=ref.device)
        self.context_scale = torch.ones(C, dtype=ref.dtype, device=ref.device)
        if context_loc is not None:
            check_shape("context_loc", context_loc, (C,))
            self.context_loc = context_loc.to(ref).clone()
        if context_scale is not None:
            check_shape("context_scale", context_scale, (C,))
            if not bool((context_scale > 0).all()):
                raise ConfigError(f"context_scale={context_scale.tolist()} must be > 0")
            self.context_scale = context_scale.to(ref).clone()
        self.contexts = ref.new_zeros(0, C)
        self.omegas = ref.new_zeros(0, W)
        self.costs = ref.new_zeros(0)
        self._refresh()

    # ------------------------------------------------------------------ properties
    @property
    def context_dim(self) -> int:
        """C."""
        return self.initial.context_dim

    @property
    def omega_dim(self) -> int:
        """W."""
        return self.initial.omega_dim

    @property
    def num_samples(self) -> int:
        """N, the number of stored training samples (0 before the first update)."""
        return self.contexts.shape[0]

    # ------------------------------------------------------------------ data
    def set_data(self, contexts: Tensor, omegas: Tensor, costs: Tensor) -> None:
        """Replace the training samples.  contexts: (N, C), omegas: (N, W), costs: (N,) > 0."""
        N = check_samples(contexts, omegas, costs, self.context_dim, self.omega_dim, "costs")
        ref = self.initial.a
        s, om, c = (t.detach().to(ref).clone() for t in (contexts, omegas, costs))
        for name, t in (("contexts", s), ("omegas", om), ("costs", c)):
            check_finite(name, t)
        if N and not bool((c > 0).all()):
            raise ConfigError(f"costs must be > 0; min is {float(c.min())}")
        if N and not self.scales_fixed:
            self.context_loc = s.mean(0)
            sd = s.std(0, unbiased=False) if N > 1 else torch.ones_like(self.context_loc)
            self.context_scale = torch.where(sd > 0, sd, torch.ones_like(sd))
            self.scales_fixed = True
        self.contexts, self.omegas, self.costs = s, om, c
        self._refresh()

    def features(self, contexts: Tensor) -> Tensor:
        """psi(s) = [1, (s - loc) / scale].  contexts: (B..., C) -> (B..., C + 1)."""
        s = self._contexts(contexts)
        st = (s - self.context_loc) / self.context_scale
        return torch.cat([torch.ones_like(st[..., :1]), st], dim=-1)

    def _refresh(self) -> None:
        """Factorise M = Psi^T Cm^{-1} Psi + lambda I and solve for the mean weights."""
        P = self.context_dim + 1
        ref = self.initial.a
        psi = self.features(self.contexts)  # (N, P)
        gamma = (self.omegas - self.initial.mean(self.contexts)) / self.sigma0  # (N, W)
        scaled = psi / self.costs[:, None]  # Cm^{-1} Psi
        M = psi.transpose(0, 1) @ scaled + self.lam * torch.eye(
            P, dtype=ref.dtype, device=ref.device
        )
        self._chol = torch.linalg.cholesky(M)
        self._beta = torch.cholesky_solve(scaled.transpose(0, 1) @ gamma, self._chol)  # (P, W)

    def _contexts(self, contexts: Tensor) -> Tensor:
        if contexts.ndim < 1 or contexts.shape[-1] != self.context_dim:
            raise ShapeError(
                f"contexts has shape {tuple(contexts.shape)}, expected (B..., {self.context_dim})"
            )
        return contexts.to(self.initial.a)

    # ------------------------------------------------------------------ distribution
    def mean(self, contexts: Tensor) -> Tensor:
        """mean(s).  contexts: (B..., C) -> (B..., W)."""
        psi = self.features(contexts)
        return self.initial.mean(contexts) + self.sigma0 * (psi @ self._beta)

    def variance(self, contexts: Tensor) -> Tensor:
        """CrKR scalar variance var(s) = lambda + lambda psi^T M^{-1} psi.  (B..., C) -> (B...,).

        With no samples this is the prior k(s, s) + lambda (sampling then uses the initial
        policy instead).
        """
        psi = self.features(contexts)
        flat = psi.reshape(-1, psi.shape[-1]).transpose(0, 1)
        half = torch.linalg.solve_triangular(self._chol, flat, upper=False)
        quad = (half**2).sum(0).reshape(psi.shape[:-1])
        return self.lam + self.lam * quad

    def sample(self, contexts: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """omega ~ N(mean(s), var(s) diag(sigma0^2)).  contexts: (B..., C) -> (B..., W)."""
        if self.num_samples == 0:
            return self.initial.sample(contexts, generator=generator)
        mu = self.mean(contexts)
        std = torch.sqrt(self.variance(contexts))[..., None] * self.sigma0
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return mu + std * eps

    def log_prob(self, contexts: Tensor, omegas: Tensor) -> Tensor:
        """log density.  contexts: (B..., C), omegas: (B..., W) -> (B...,)."""
        if self.num_samples == 0:
            return self.initial.log_prob(contexts, omegas)
        if omegas.ndim < 1 or omegas.shape[-1] != self.omega_dim:
            raise ShapeError(
                f"omegas has shape {tuple(omegas.shape)}, expected (B..., {self.omega_dim})"
            )
        var = self.variance(contexts)[..., None] * self.sigma0**2
        diff = omegas.to(var) - self.mean(contexts)
        return -0.5 * (diff**2 / var + torch.log(2 * math.pi * var)).sum(-1)

    def entropy(self, contexts: Tensor) -> Tensor:
        """Differential entropy.  contexts: (B..., C) -> (B...,)."""
        if self.num_samples == 0:
            return self.initial.entropy(contexts)
        var = self.variance(contexts)
        const = 0.5 * self.omega_dim * (1.0 + math.log(2 * math.pi)) + torch.log(self.sigma0).sum()
        return const + 0.5 * self.omega_dim * torch.log(var)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Tensor]:
        """Plain tensors (round-trips through ``torch.load(weights_only=True)``)."""
        init = self.initial.state_dict()
        return {
            "a0": init["a"],
            "A0": init["A"],
            "Sigma0": init["Sigma"],
            "lam": torch.tensor(self.lam, dtype=torch.float64),
            "context_loc": self.context_loc.clone(),
            "context_scale": self.context_scale.clone(),
            "scales_fixed": torch.tensor(self.scales_fixed),
            "contexts": self.contexts.clone(),
            "omegas": self.omegas.clone(),
            "costs": self.costs.clone(),
        }

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        """Restore from `state_dict`."""
        other = CrKRPolicy.from_state_dict(state)
        self.__dict__.update(other.__dict__)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Tensor]) -> CrKRPolicy:
        """Build a policy from `state_dict` output."""
        keys = {"a0", "A0", "Sigma0", "lam", "context_loc", "context_scale", "scales_fixed"}
        keys |= {"contexts", "omegas", "costs"}
        missing = keys - set(state)
        if missing:
            raise ConfigError(f"state dict lacks {sorted(missing)}")
        initial = LinearGaussianPolicy(state["a0"], state["A0"], state["Sigma0"])
        policy = cls(initial, lam=float(state["lam"]))
        policy.context_loc = state["context_loc"].to(initial.a).clone()
        policy.context_scale = state["context_scale"].to(initial.a).clone()
        policy.scales_fixed = bool(state["scales_fixed"])
        policy.set_data(state["contexts"], state["omegas"], state["costs"])
        return policy

    def copy(self) -> CrKRPolicy:
        """Independent deep copy."""
        return CrKRPolicy.from_state_dict(self.state_dict())

    def __repr__(self) -> str:
        return (
            f"CrKRPolicy(omega_dim={self.omega_dim}, context_dim={self.context_dim}, "
            f"num_samples={self.num_samples}, lam={self.lam})"
        )


class CrKR:
    """CrKR policy improvement step (learner interface of `ContextualREPS`).

    Args:
        lam: lambda > 0 of `CrKRPolicy`.
        c_min: cost of the best sample in `costs_from_returns` (> 0).
        accumulate: if True, keep every sample passed to `update` and regress on all of them
            (costs recomputed over all returns each time); if False, each update uses only the
            samples it is given.
    """

    def __init__(self, lam: float = 0.5, c_min: float = 0.01, accumulate: bool = False) -> None:
        check_positive("lam", lam)
        check_positive("c_min", c_min)
        self.lam, self.c_min, self.accumulate = float(lam), float(c_min), bool(accumulate)
        self._contexts: Tensor | None = None
        self._omegas: Tensor | None = None
        self._returns: Tensor | None = None

    def init_policy(self, initial: LinearGaussianPolicy) -> CrKRPolicy:
        """A CrKR policy that behaves as ``initial`` until the first update."""
        return CrKRPolicy(initial, lam=self.lam)

    def update(
        self,
        policy: CrKRPolicy,
        contexts: Tensor,
        omegas: Tensor,
        returns: Tensor,
        model: Any = None,
    ) -> dict[str, float]:
        """Refit ``policy`` in place.  contexts: (N, C), omegas: (N, W), returns: (N,);
        ``model`` (the sample source's fitted model, :class:`gpreps.interfaces.Learner`) is
        unused: CrKR learns from the samples alone.

        Returns {"num_samples", "mean_cost", "mean_variance", "entropy"} (means over
        ``contexts``).
        """
        if not isinstance(policy, CrKRPolicy):
            raise ConfigError(f"policy must be a CrKRPolicy (from init_policy), got {policy!r}")
        check_samples(contexts, omegas, returns, policy.context_dim, policy.omega_dim, "returns")
        check_finite("returns", returns)
        if self.accumulate and self._contexts is not None:
            contexts = torch.cat([self._contexts, contexts.to(self._contexts)])
            omegas = torch.cat([self._omegas, omegas.to(self._omegas)])
            returns = torch.cat([self._returns, returns.to(self._returns)])
        if self.accumulate:
            self._contexts, self._omegas, self._returns = contexts, omegas, returns
        costs = costs_from_returns(returns.to(torch.float64), self.c_min)
        policy.set_data(contexts, omegas, costs)
        return {
            "num_samples": float(policy.num_samples),
            "mean_cost": float(costs.mean()),
            "mean_variance": float(policy.variance(contexts).mean()),
            "entropy": float(policy.entropy(contexts).mean()),
        }

    def state_dict(self) -> dict[str, Any]:
        """The accumulated samples (empty when ``accumulate`` is False or before any update)."""
        if self._contexts is None:
            return {}
        return {"contexts": self._contexts, "omegas": self._omegas, "returns": self._returns}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from `state_dict`."""
        if not state:
            self._contexts = self._omegas = self._returns = None
            return
        missing = {"contexts", "omegas", "returns"} - set(state)
        if missing:
            raise ConfigError(f"state dict lacks {sorted(missing)}")
        self._contexts, self._omegas, self._returns = (
            state["contexts"].clone(),
            state["omegas"].clone(),
            state["returns"].clone(),
        )
