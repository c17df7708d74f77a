"""Linear-Gaussian upper-level policy pi(omega | s) (paper eq. 6).

    pi(omega | s) = N(omega | a + A phi(s), Sigma)

phi(s) = s (``features="linear"``, the paper's) or the quadratic features [s, s_i s_j]
(``"quadratic"``, `ContextFeatures`): the mean stays linear in its coefficients, so the weighted
ML fit below is the same least squares on phi(s) in place of s.

Symbols (see docs/shapes.md):

| symbol  | shape    | meaning                                               |
| ------- | -------- | ----------------------------------------------------- |
| `s`     | (C,)     | context                                               |
| `omega` | (W,)     | lower-level policy parameters                         |
| `a`     | (W,)     | offset of the mean                                    |
| `A`     | (W, F)   | context gain of the mean, F features phi(s) (F = C linear) |
| `Sigma` | (W, W)   | exploration covariance (symmetric positive definite)  |
| `w_i`   | (N,)     | sample weights of a weighted ML fit (REPS, paper eq. 5) |

`fit` is the weighted maximum-likelihood step of REPS ("Learning Upper-Level Policies"):
weighted least squares for [a, A], then one of three covariance fits (``covariance=``), with
normalised weights w_i and the old policy's mean mu_old(s) = a_old + A_old s:

* ``"ml"`` (the textbook weighted ML estimate, the paper's; Deisenroth et al. 2013, eq. 2.71):
  Sigma = sum_i w_i r_i r_i^T with r_i = omega_i - (a + A s_i), the residuals around the *new*
  mean. The step the mean just took is not in Sigma, so on a steady slope the exploration
  shrinks every update (it collapses long before the optimum; issue #9's sphere benchmark).
* ``"old_mean"``: Sigma = sum_i w_i d_i d_i^T / (1 - sum_i w_i^2) with d_i = omega_i -
  mu_old(s_i), around the mean the samples were *drawn* from, with the unbiased correction of a
  weighted covariance (as bolero's C-REPS). The mean step stays in Sigma, so exploration grows
  along a direction of progress (the rank-mu update of CMA-ES without its learning rate).
* ``"entropy"``: the ``"ml"`` fit, then its entropy loss is bounded: if
  H(Sigma_ml) < H(Sigma_old) - max_entropy_loss, Sigma moves back along the geodesic between
  the two SPD matrices, Sigma(t) = L (L^-1 Sigma_ml L^-T)^t L^T (Sigma_old = L L^T), whose
  log-determinant is linear in t, to the t where the loss is exactly ``max_entropy_loss``
  nats. This is MORE's entropy bound (Abdolmaleki et al. 2015, beta = H_old - max_entropy_loss)
  applied to the weighted ML fit: the shape of Sigma comes from the samples, the rate at which
  its volume shrinks is bounded.

Regularisation of `fit` (documented guard against collapse):

* ridge on A: ``ridge * Var_uniform(s_k)`` is added to the k-th diagonal entry of the weighted
  context scatter matrix, i.e. the ridge is relative to the (unweighted) spread of the contexts
  and so does not depend on their units. The offset ``a`` is never penalised. The solve uses a
  pseudo-inverse, so directions without weighted spread (std below 1e-10 max |s|) get A = 0.
* Sigma floor: every eigenvalue of the fitted Sigma is clipped from below at
  ``max(min_variance, 1e-12 * largest eigenvalue)``; ``min_variance`` is absolute (in squared
  omega units), the relative part only keeps the Cholesky factor well conditioned. With all
  weight on one sample the residual covariance is 0 and Sigma becomes ``min_variance * I``.

The policy computes in the dtype and on the device of its parameters (float64 recommended);
inputs are converted to them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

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

__all__ = [
    "COVARIANCE_FITS",
    "POLICY_FEATURES",
    "ContextFeatures",
    "LinearGaussianPolicy",
    "entropy_bounded",
    "floor_eigenvalues",
    "weighted_linear_fit",
]

_REL_EIG_FLOOR = 1e-12

COVARIANCE_FITS = ("ml", "old_mean", "entropy")
"""The covariance fits of `LinearGaussianPolicy.fit` (module docstring)."""


class ContextFeatures:
    """Context features phi(s), without a constant: of the REPS feature constraint (eq. 4) and of
    the policy mean a + A phi(s).

    Kinds: ``"linear"`` phi = s (F = C); ``"quadratic"`` phi = [s, s_i s_j for i <= j]
    (F = C + C (C + 1) / 2); ``"none"`` (F = 0, no context constraint); ``"rbf"`` (a value
    function only): Gaussian bumps exp(-|u - c|^2 / 2) on a grid of ``centres`` points per
    dimension (F = centres^C), u the context scaled so that the grid spans the batch's own range
    with unit spacing. Where the returns fall steeply towards one region of the contexts, a
    quadratic V cannot follow and that region's samples lose their weight (its policy mean is
    then what the fit to the other contexts extrapolates); a sum of bumps follows the drop and
    the region keeps about its share. Call on contexts (B..., C) -> (B..., F).
    """

    KINDS = ("linear", "quadratic", "none", "rbf")

    def __init__(self, kind: str = "linear", centres: int = 5) -> None:
        if kind not in self.KINDS:
            raise ConfigError(f"features={kind!r} is unknown; allowed kinds: {list(self.KINDS)}")
        if isinstance(centres, bool) or not isinstance(centres, int) or centres < 2:
            raise ConfigError(f"rbf centres={centres!r} must be an integer >= 2 (per dimension)")
        self.kind = kind
        self.centres = centres

    def num_features(self, context_dim: int) -> int:
        """F for contexts of dimension C."""
        C = int(context_dim)
        return {
            "linear": C,
            "quadratic": C + C * (C + 1) // 2,
            "none": 0,
            "rbf": self.centres**C,
        }[self.kind]

    def __call__(self, contexts: Tensor) -> Tensor:
        """contexts: (B..., C) -> features (B..., F)."""
        if contexts.ndim < 1:
            raise ShapeError(f"contexts has shape {tuple(contexts.shape)}, expected (B..., C)")
        if self.kind == "none":
            return contexts.new_zeros((*contexts.shape[:-1], 0))
        if self.kind == "linear":
            return contexts.clone()
        C = contexts.shape[-1]
        if self.kind == "rbf":
            flat = contexts.reshape(-1, C)
            lo, hi = flat.min(0).values, flat.max(0).values
            span = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
            u = (contexts - lo) / span * (self.centres - 1)  # grid points at 0, 1, ..., n - 1
            grid = torch.arange(self.centres, dtype=contexts.dtype, device=contexts.device)
            axes = torch.cartesian_prod(*[grid] * C).reshape(-1, C)  # (F, C)
            return torch.exp(-0.5 * ((u[..., None, :] - axes) ** 2).sum(-1))
        i, j = torch.triu_indices(C, C, device=contexts.device)
        return torch.cat([contexts, contexts[..., i] * contexts[..., j]], dim=-1)

    def __repr__(self) -> str:
        return f"ContextFeatures({self.kind!r})"


POLICY_FEATURES = ("linear", "quadratic")
"""The kinds of phi(s) a policy mean may use (`ContextFeatures`)."""


def _context_dim(features: str, F: int) -> int:
    """C from the number of features F: F = C (linear) or C + C (C + 1) / 2 (quadratic)."""
    if features == "linear":
        return F
    C = next((c for c in range(F + 1) if c + c * (c + 1) // 2 >= F), F)
    if C + C * (C + 1) // 2 != F:
        raise ShapeError(f"A has {F} columns: no context dimension has {F} quadratic features")
    return C


def check_covariance_fit(covariance: str) -> str:
    """Raise ConfigError unless ``covariance`` is one of `COVARIANCE_FITS`."""
    if covariance not in COVARIANCE_FITS:
        raise ConfigError(f"covariance={covariance!r} is unknown; allowed: {list(COVARIANCE_FITS)}")
    return covariance


def weighted_linear_fit(s: Tensor, om: Tensor, w: Tensor, ridge: float) -> tuple[Tensor, Tensor]:
    """Weighted least squares omega ~ a + A s (the mean step of the weighted ML fit).

    Args:
        s: (N, C) contexts, om: (N, W) omegas, w: (N,) non-negative weights summing to one.
        ridge: relative ridge on A (module docstring).

    Returns:
        a (W,), A (W, C).
    """
    N = s.shape[0]
    s_bar, om_bar = w @ s, w @ om
    sc, oc = s - s_bar, om - om_bar
    scatter = (sc * w[:, None]).transpose(0, 1) @ sc  # (C, C)
    cross = (oc * w[:, None]).transpose(0, 1) @ sc  # (W, C)
    if s.shape[1] > 0:
        spread = s.var(dim=0, unbiased=False) if N > 1 else torch.zeros_like(s_bar)
        scatter = scatter + torch.diag(ridge * spread)
        # directions whose weighted spread is at round-off level (std < 1e-10 |s|) get A = 0
        atol = 1e-20 * float((s**2).max()) + torch.finfo(s.dtype).tiny
        A = cross @ torch.linalg.pinv(scatter, hermitian=True, atol=atol, rtol=1e-12)
    else:
        A = cross
    return om_bar - A @ s_bar, A


def floor_eigenvalues(Sigma: Tensor, floor: float) -> Tensor:
    """Symmetric ``Sigma (W, W)`` with every eigenvalue clipped from below at
    ``max(floor, 1e-12 * largest eigenvalue, tiny)`` (module docstring, "Sigma floor")."""
    evals, evecs = torch.linalg.eigh(Sigma)
    lo = max(floor, _REL_EIG_FLOOR * float(evals.max().clamp_min(0.0)))
    lo = max(lo, torch.finfo(evals.dtype).tiny)
    out = (evecs * evals.clamp_min(lo)) @ evecs.transpose(0, 1)
    return 0.5 * (out + out.transpose(0, 1))


def entropy_bounded(Sigma_old: Tensor, Sigma_new: Tensor, max_loss: float) -> Tensor:
    """Sigma_new, moved towards Sigma_old along the SPD geodesic until the entropy loss is
    at most ``max_loss`` nats (module docstring, ``covariance="entropy"``).

    Args:
        Sigma_old: (W, W) positive definite; Sigma_new: (W, W) positive semi-definite.
        max_loss: >= 0, the largest allowed 0.5 (log det Sigma_old - log det result).

    Returns:
        (W, W) symmetric; Sigma_new itself when its entropy loss is within the bound.
    """
    L = torch.linalg.cholesky(Sigma_old)
    Li = torch.linalg.solve_triangular(
        L, torch.eye(L.shape[0], dtype=L.dtype, device=L.device), upper=False
    )
    M = Li @ Sigma_new @ Li.transpose(0, 1)
    lam, V = torch.linalg.eigh(0.5 * (M + M.transpose(0, 1)))
    lam = lam.clamp_min(torch.finfo(lam.dtype).tiny)
    loss = -0.5 * float(torch.log(lam).sum())
    if loss <= max_loss:
        return Sigma_new
    t = max_loss / loss
    LV = L @ V
    out = (LV * lam**t) @ LV.transpose(0, 1)
    return 0.5 * (out + out.transpose(0, 1))


class LinearGaussianPolicy:
    """pi(omega | s) = N(a + A phi(s), Sigma) (paper eq. 6; phi(s) = s by default).

    Args:
        a: (W,) mean offset.
        A: (W, F) context gain on the features phi(s) (F = C for ``features="linear"``).
        Sigma: (W, W) symmetric positive definite covariance (symmetrised on entry).
        min_variance: absolute eigenvalue floor used by `fit` (see module docstring).
        features: the `ContextFeatures` kind of the mean, ``"linear"`` or ``"quadratic"``.
        context_dim: C; needed only where F does not give it (``"quadratic"`` does: F = C +
            C (C + 1) / 2).
    """

    def __init__(
        self,
        a: Tensor,
        A: Tensor,
        Sigma: Tensor,
        min_variance: float = 1e-8,
        features: str = "linear",
        context_dim: int | None = None,
    ) -> None:
        check_positive("min_variance", min_variance, allow_zero=True)
        if features not in POLICY_FEATURES:
            raise ConfigError(
                f"policy features={features!r} is unknown; allowed: {list(POLICY_FEATURES)}"
            )
        self.min_variance = float(min_variance)
        self.features = ContextFeatures(features)
        if A.ndim == 2 and context_dim is None:
            context_dim = _context_dim(features, A.shape[1])
        self._context_dim = None if context_dim is None else int(context_dim)
        self._set(a, A, Sigma)

    # ------------------------------------------------------------------ construction
    def _set(self, a: Tensor, A: Tensor, Sigma: Tensor) -> None:
        if a.ndim != 1:
            raise ShapeError(f"a has shape {tuple(a.shape)}, expected (W,)")
        W = a.shape[0]
        F = None if self._context_dim is None else self.features.num_features(self._context_dim)
        if A.ndim != 2 or A.shape[0] != W or (F is not None and A.shape[1] != F):
            raise ShapeError(
                f"A has shape {tuple(A.shape)}, expected ({W}, {'F' if F is None else F}) "
                f"({self.features.kind} features)"
            )
        check_shape("Sigma", Sigma, (W, W))
        dtype = torch.promote_types(torch.promote_types(a.dtype, A.dtype), Sigma.dtype)
        if not dtype.is_floating_point:
            dtype = torch.get_default_dtype()
        device = a.device
        a, A, Sigma = (t.detach().to(device=device, dtype=dtype) for t in (a, A, Sigma))
        for name, t in (("a", a), ("A", A), ("Sigma", Sigma)):
            check_finite(name, t)
        Sigma = 0.5 * (Sigma + Sigma.transpose(-1, -2))
        L, info = torch.linalg.cholesky_ex(Sigma)
        if int(info) != 0:
            raise ConfigError("Sigma is not positive definite")
        self.a, self.A, self.Sigma, self._chol = a.clone(), A.clone(), Sigma, L

    @classmethod
    def isotropic(
        cls, mean: Tensor, std: Tensor | float, context_dim: int, min_variance: float = 1e-8
    ) -> LinearGaussianPolicy:
        """Context-independent policy: a = mean, A = 0 (W, C), Sigma = diag(std^2).

        Args:
            mean: (W,) mean.
            std: (W,) or scalar standard deviation (> 0).
            context_dim: C >= 0.
        """
        if mean.ndim != 1:
            raise ShapeError(f"mean has shape {tuple(mean.shape)}, expected (W,)")
        check_positive("context_dim", context_dim, allow_zero=True)
        dtype = mean.dtype if mean.dtype.is_floating_point else torch.float64
        mean = mean.to(dtype)
        std_t = torch.as_tensor(std, dtype=dtype, device=mean.device)
        if std_t.ndim == 0:
            std_t = std_t.expand(mean.shape[0])
        check_shape("std", std_t, (mean.shape[0],))
        if not bool((std_t > 0).all()):
            raise ConfigError(f"std={std_t.tolist()} is out of range: every entry must be > 0")
        A = torch.zeros(mean.shape[0], int(context_dim), dtype=dtype, device=mean.device)
        return cls(mean, A, torch.diag(std_t**2), min_variance=min_variance)

    # ------------------------------------------------------------------ properties
    @property
    def context_dim(self) -> int:
        """C."""
        return self._context_dim

    def with_features(self, features: str) -> LinearGaussianPolicy:
        """The same distribution with the mean over other features: a linear policy as a
        quadratic one has zero gains on the quadratic terms. Only the way up (linear to
        quadratic) keeps the mean; anything else raises ConfigError."""
        if features == self.features.kind:
            return self.copy()
        if (self.features.kind, features) != ("linear", "quadratic"):
            raise ConfigError(
                f"policy features {self.features.kind!r} -> {features!r}: only linear -> "
                "quadratic keeps the policy's mean"
            )
        C = self.context_dim
        A = torch.cat([self.A, self.A.new_zeros(self.omega_dim, C * (C + 1) // 2)], 1)
        return LinearGaussianPolicy(
            self.a, A, self.Sigma, self.min_variance, features=features, context_dim=C
        )

    @property
    def omega_dim(self) -> int:
        """W."""
        return self.a.shape[0]

    @property
    def scale_tril(self) -> Tensor:
        """(W, W) lower Cholesky factor of Sigma."""
        return self._chol

    def _contexts(self, contexts: Tensor, name: str = "contexts") -> Tensor:
        if contexts.ndim < 1 or contexts.shape[-1] != self.context_dim:
            raise ShapeError(
                f"{name} has shape {tuple(contexts.shape)}, expected (B..., {self.context_dim})"
            )
        return contexts.to(dtype=self.a.dtype, device=self.a.device)

    def phi(self, contexts: Tensor) -> Tensor:
        """The mean's features phi(s).  contexts: (B..., C) -> (B..., F)."""
        return self.features(self._contexts(contexts))

    # ------------------------------------------------------------------ distribution
    def mean(self, contexts: Tensor) -> Tensor:
        """Mean a + A phi(s).  contexts: (B..., C) -> (B..., W)."""
        return self.a + self.phi(contexts) @ self.A.transpose(0, 1)

    def sample(self, contexts: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw omega ~ pi(. | s).  contexts: (B..., C) -> (B..., W).

        Reproducible for a seeded ``generator`` (noise from ``torch.randn``).
        """
        mu = self.mean(contexts)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return mu + eps @ self._chol.transpose(0, 1)

    def log_prob(self, contexts: Tensor, omegas: Tensor) -> Tensor:
        """log pi(omega | s).  contexts: (B..., C), omegas: (B..., W) -> (B...,)."""
        if omegas.ndim < 1 or omegas.shape[-1] != self.omega_dim:
            raise ShapeError(
                f"omegas has shape {tuple(omegas.shape)}, expected (B..., {self.omega_dim})"
            )
        diff = omegas.to(self.a) - self.mean(contexts)
        flat = diff.reshape(-1, self.omega_dim).transpose(0, 1)
        white = torch.linalg.solve_triangular(self._chol, flat, upper=False)
        maha = (white**2).sum(0).reshape(diff.shape[:-1])
        return -0.5 * (maha + self.omega_dim * math.log(2 * math.pi)) - self._half_logdet()

    def _half_logdet(self) -> Tensor:
        return torch.log(torch.diagonal(self._chol)).sum()

    def entropy(self, contexts: Tensor) -> Tensor:
        """Differential entropy 0.5 log det(2 pi e Sigma).  contexts: (B..., C) -> (B...,)."""
        s = self._contexts(contexts)
        h = 0.5 * self.omega_dim * (1.0 + math.log(2 * math.pi)) + self._half_logdet()
        return h.expand(s.shape[:-1]).clone()

    # ------------------------------------------------------------------ weighted ML
    def fit(
        self,
        contexts: Tensor,
        omegas: Tensor,
        weights: Tensor,
        ridge: float = 1e-8,
        min_variance: float | None = None,
        covariance: str = "ml",
        max_entropy_loss: float = 1.0,
    ) -> LinearGaussianPolicy:
        """Weighted maximum-likelihood fit of a, A, Sigma in place; returns ``self``.

        Args:
            contexts: (N, C).
            omegas: (N, W).
            weights: (N,) non-negative, not all zero (normalised internally).
            ridge: relative ridge on A (see module docstring), >= 0.
            min_variance: eigenvalue floor for Sigma; ``None`` uses ``self.min_variance``.
            covariance: ``"ml"``, ``"old_mean"`` or ``"entropy"`` (module docstring).
            max_entropy_loss: nats per fit, for ``covariance="entropy"`` (>= 0).
        """
        N = check_samples(contexts, omegas, weights, self.context_dim, self.omega_dim, "weights")
        check_positive("ridge", ridge, allow_zero=True)
        check_covariance_fit(covariance)
        check_positive("max_entropy_loss", max_entropy_loss, allow_zero=True)
        floor = self.min_variance if min_variance is None else float(min_variance)
        check_positive("min_variance", floor, allow_zero=True)
        s, om, w = (
            t.to(dtype=self.a.dtype, device=self.a.device) for t in (contexts, omegas, weights)
        )
        for name, t in (("contexts", s), ("omegas", om), ("weights", w)):
            check_finite(name, t)
        if bool((w < 0).any()) or float(w.sum()) <= 0:
            raise ConfigError("weights must be non-negative with a positive sum")
        w = w / w.sum()

        phi = self.features(s)
        a, A = weighted_linear_fit(phi, om, w, ridge)
        if covariance == "old_mean":
            d = om - self.mean(s)
            Sigma = (d * w[:, None]).transpose(0, 1) @ d
            # unbiased weighted covariance; with all weight on one sample (N_eff = 1) there is
            # no spread to estimate and the floor below takes over
            Sigma = Sigma / max(1.0 - float((w**2).sum()), 1.0 / max(N, 1))
        else:
            resid = om - a - phi @ A.transpose(0, 1)
            Sigma = (resid * w[:, None]).transpose(0, 1) @ resid
        Sigma = 0.5 * (Sigma + Sigma.transpose(0, 1))
        if covariance == "entropy":
            Sigma = entropy_bounded(self.Sigma, Sigma, float(max_entropy_loss))
        self._set(a, A, floor_eigenvalues(Sigma, floor))
        return self

    def assign(self, a: Tensor, A: Tensor, Sigma: Tensor) -> LinearGaussianPolicy:
        """Set the parameters (checked as in the constructor); returns ``self``.

        For learners that compute the new policy themselves (e.g. contextual CMA-ES).
        """
        self._set(a, A, Sigma)
        return self

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Tensor]:
        """Plain tensors: a (W,), A (W, F), Sigma (W, W), min_variance (), context_dim () and
        features () (the index of its kind in `POLICY_FEATURES`)."""
        return {
            "a": self.a.clone(),
            "A": self.A.clone(),
            "Sigma": self.Sigma.clone(),
            "min_variance": torch.tensor(self.min_variance, dtype=torch.float64),
            "context_dim": torch.tensor(self.context_dim, dtype=torch.int64),
            "features": torch.tensor(POLICY_FEATURES.index(self.features.kind)),
        }

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        """Restore from `state_dict` (shapes may differ from the current ones)."""
        missing = {"a", "A", "Sigma"} - set(state)
        if missing:
            raise ConfigError(f"state dict lacks {sorted(missing)}")
        new = LinearGaussianPolicy.from_state_dict(state)
        self.min_variance, self.features, self._context_dim = (
            new.min_variance,
            new.features,
            new._context_dim,
        )
        self._set(new.a, new.A, new.Sigma)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Tensor]) -> LinearGaussianPolicy:
        """Build a policy from `state_dict` output (one saved before policy features is a
        linear policy)."""
        missing = {"a", "A", "Sigma"} - set(state)
        if missing:
            raise ConfigError(f"state dict lacks {sorted(missing)}")
        mv = float(state["min_variance"]) if "min_variance" in state else 1e-8
        k = int(state["features"]) if "features" in state else 0
        if not 0 <= k < len(POLICY_FEATURES):
            raise ConfigError(f"state dict's features={k} is not an index of {POLICY_FEATURES}")
        C = int(state["context_dim"]) if "context_dim" in state else None
        return cls(
            state["a"], state["A"], state["Sigma"], mv, features=POLICY_FEATURES[k], context_dim=C
        )

    def copy(self) -> LinearGaussianPolicy:
        """Independent deep copy."""
        return LinearGaussianPolicy(
            self.a,
            self.A,
            self.Sigma,
            min_variance=self.min_variance,
            features=self.features.kind,
            context_dim=self.context_dim,
        )

    def __repr__(self) -> str:
        feats = "" if self.features.kind == "linear" else f", features={self.features.kind!r}"
        return (
            f"LinearGaussianPolicy(omega_dim={self.omega_dim}, "
            f"context_dim={self.context_dim}{feats})"
        )
