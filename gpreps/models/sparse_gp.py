"""Independent-output sparse GP forward models with a fast cached predictive.

A :class:`SparseGP` maps inputs ``x: (d,)`` to ``D`` outputs, each an independent GP with a
squared-exponential (RBF) ARD kernel and Gaussian noise, approximated with ``m`` pseudo
(inducing) inputs (paper Sec. "Learning the forward models": sparse GPs, Snelson & Ghahramani
2006). Hyperparameters and pseudo inputs are fitted jointly by maximising the evidence with
GPyTorch; prediction inside the rollout sampler uses a :class:`PredictiveCache` of plain
tensors and :func:`cached_predict`, a handful of batched matmuls.

Symbols (see docs/shapes.md):

| symbol            | shape          | meaning                                                  |
| ----------------- | -------------- | -------------------------------------------------------- |
| `N`               | -              | training points                                          |
| `d`, `D`          | -              | input and output dimension                               |
| `m`               | -              | pseudo (inducing) inputs                                 |
| `K`               | -              | kernels: `D` (independent) or `1` (``shared_kernel``)    |
| `X`, `Y`          | (N, d), (N, D) | training data (raw units)                                |
| `Z`               | (K, m, d)      | pseudo inputs (standardised input units)                 |
| `ell`             | (K, d)         | ARD lengthscales (standardised input units)              |
| `sf2`             | (D,)           | kernel output scale (standardised output units)          |
| `sn2`             | (D,)           | noise variance (standardised output units)               |
| `c`               | (D,)           | constant prior mean (standardised output units)          |
| `k(x, z)`         | -              | ``sf2 * exp(-0.5 * ||(x - z) / ell||^2)``                |
| `K_uu`, `K_uf`    | (m, m), (m, N) | kernel among pseudo inputs / pseudo vs training inputs   |
| `Q_ff`            | (N, N)         | Nystrom ``K_fu K_uu^{-1} K_uf``                          |
| `Lam`             | (N,)           | FITC: ``diag(K_ff - Q_ff) + sn2``; VFE: ``sn2``          |
| `Sigma`           | (m, m)         | ``(K_uu + K_uf Lam^{-1} K_fu)^{-1}``                     |
| `alpha`           | (D, m)         | mean weights ``Sigma K_uf Lam^{-1} (y - c)``             |
| `Q`               | (K, m, m)      | variance factor ``K_uu^{-1} - Sigma`` (PSD)              |
| `R`               | (K, m, m)      | a root of it, ``Q = R R^T``                              |

Both approximations share one predictive form (Snelson & Ghahramani 2006 eq. 8; Titsias 2009
eq. 6), for a test input ``x*`` with ``k* = k(x*, Z): (m,)``::

    mean(x*) = c + k*^T alpha
    var(x*)  = k(x*, x*) - k*^T Q k* (+ sn2 with ``include_noise``)

* ``approximation="fitc"`` (FITC / SPGP): the training prior is
  ``Q_ff + diag(K_ff - Q_ff)``; GPyTorch has no FITC model, so :class:`FITCKernel` supplies it
  as a kernel (train-train covariance ``Q_ff + diag(K_ff - Q_ff)``, cross covariance ``Q_*f``,
  test variance ``k**``) inside an ``ExactGP`` with a ``GaussianLikelihood``: GPyTorch's exact
  marginal likelihood of that model is the FITC evidence and its predictive is the FITC
  predictive.
* ``approximation="vfe"`` (VFE / SGPR, Titsias 2009): GPyTorch's ``InducingPointKernel`` (its
  collapsed bound, trace term included). :class:`VFEKernel` fixes its *predictive* to
  Titsias's (the one GPflow and GPy compute): training prior ``Q_ff``, exact test variances
  ``k**``. GPyTorch's own ``sgpr_diagonal_correction`` gives either the FITC training prior
  (on; GPyTorch issue #1715) or ``Q**`` test variances (off, GPyTorch 1.15).

Both kernel classes add ``jitter * mean(diag K_uu)`` to ``K_uu`` (and the cache uses the same
matrix) and raise on a failed Cholesky instead of silently adding jitter, so that
:meth:`SparseGP.fit` can escalate the jitter itself (x10 steps up to ``max_jitter``).

``shared_kernel=True`` shares the kernel hyperparameters (``ell``, ``sf2``), the pseudo inputs
*and* the noise variance ``sn2`` (all in standardised units) among outputs; each output keeps
its own constant mean ``c``, weights ``alpha`` and standardisation, hence its own raw-unit mean,
output variance and noise. The noise must be shared for ``Sigma``, and so ``Q``, to be common to
all outputs, which is what lets the fast path compute ``k*`` and ``k*^T Q k*`` once for all
outputs.

Units: with ``standardize=True`` inputs and outputs are shifted and scaled to zero mean and unit
variance per dimension (a constant dimension gets scale 1); the cache stores the shifts and
scales so :func:`cached_predict` takes and returns raw units.

Dtypes: fitting and the cache factorisation are float64; :func:`cached_predict` runs in the
dtype and on the device of the cache it is given (``cache.to(dtype=torch.float32)`` for
rollouts). It uses the root ``R`` (``k*^T Q k* = ||R^T k*||^2``, a sum of squares) rather than
``Q`` itself: same cost, no cancellation among the large entries of ``Q`` in float32.
"""

from __future__ import annotations

import copy
import logging
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, fields
from functools import cached_property

import gpytorch
import torch
from gpytorch.kernels import InducingPointKernel, RBFKernel, ScaleKernel
from gpytorch.mlls import InducingPointKernelAddedLossTerm
from linear_operator import to_dense
from linear_operator.operators import (
    DiagLinearOperator,
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
    MatmulLinearOperator,
)
from linear_operator.utils.errors import NanError, NotPSDError
from torch import Tensor

from gpreps.errors import ConfigError, GPREPSError, ModelFitError, ShapeError

__all__ = [
    "FITCKernel",
    "JitterWarning",
    "NonFiniteDataError",
    "PredictWorkspace",
    "PredictiveCache",
    "SparseGP",
    "VFEKernel",
    "cached_predict",
    "sample_predictive",
]

logger = logging.getLogger(__name__)

_APPROXIMATIONS = ("fitc", "vfe")
_OPTIMIZERS = ("adam", "lbfgs")
_CACHE_FORMAT = 1


class NonFiniteDataError(GPREPSError, ValueError):
    """Training data contain NaN or inf (names the node and the count)."""


class JitterWarning(RuntimeWarning):
    """A Cholesky factorisation failed and the fit is retried with a larger jitter."""


class _CholeskyFailure(RuntimeError):
    """Internal: a Cholesky factorisation of the current jitter level failed."""


def _add_jitter(K: Tensor, jitter: float) -> Tensor:
    """``K + jitter * mean(diag K) * I`` for a batch of square matrices ``K: (..., m, m)``."""
    scale = K.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True).unsqueeze(-1)
    eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
    return K + (jitter * scale) * eye


def _cholesky(A: Tensor, what: str, upper: bool = False) -> Tensor:
    """Cholesky factor of ``A: (..., m, m)``; raise :class:`_CholeskyFailure` if not PD."""
    L, info = torch.linalg.cholesky_ex(A, upper=upper)
    if bool((info > 0).any()) or not bool(torch.isfinite(L).all()):
        raise _CholeskyFailure(f"Cholesky of {what} failed")
    return L


# ---------------------------------------------------------------------------- GPyTorch kernels
class _JitteredInducingPointKernel(InducingPointKernel):
    """``InducingPointKernel`` with a relative jitter on ``K_uu`` and a strict Cholesky.

    Subclasses decide in ``forward`` when the covariance of a point set with itself gets the
    exact diagonal, ``Q + diag(K - Q)``, instead of ``Q``, independent of
    ``gpytorch.settings.sgpr_diagonal_correction``.

    Args:
        base_kernel: kernel ``k`` (here ``ScaleKernel(RBFKernel)``), batch shape ``(K,)`` or ``()``.
        inducing_points: ``(K, m, d)`` or ``(m, d)`` initial pseudo inputs.
        likelihood: the model's ``GaussianLikelihood`` (VFE's trace term needs its noise).
        jitter: relative jitter: ``K_uu + jitter * mean(diag K_uu) * I``.
    """

    def __init__(
        self,
        base_kernel: gpytorch.kernels.Kernel,
        inducing_points: Tensor,
        likelihood: gpytorch.likelihoods.Likelihood,
        jitter: float = 1e-6,
        active_dims: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__(base_kernel, inducing_points, likelihood, active_dims=active_dims)
        self.jitter = float(jitter)

    @property
    def _inducing_mat(self) -> Tensor:
        if not self.training and hasattr(self, "_cached_kernel_mat"):
            return self._cached_kernel_mat
        res = to_dense(self.base_kernel(self.inducing_points, self.inducing_points))
        res = _add_jitter(res, self.jitter)
        if not self.training:
            self._cached_kernel_mat = res
        return res

    @property
    def _inducing_inv_root(self) -> Tensor:
        if not self.training and hasattr(self, "_cached_kernel_inv_root"):
            return self._cached_kernel_inv_root
        chol = _cholesky(self._inducing_mat, "K_uu", upper=True)
        eye = torch.eye(chol.shape[-1], device=chol.device, dtype=chol.dtype)
        res = torch.linalg.solve_triangular(chol, eye, upper=True)
        if not self.training:
            self._cached_kernel_inv_root = res
        return res

    def _get_covariance(self, x1: Tensor, x2: Tensor, correct: bool = False):
        """``Q(x1, x2)``; for ``x1 == x2`` with ``correct`` ``Q + diag(K - Q)`` (exact diagonal)."""
        k_ux1 = to_dense(self.base_kernel(x1, self.inducing_points))
        if torch.equal(x1, x2):
            covar = LowRankRootLinearOperator(k_ux1.matmul(self._inducing_inv_root))
            if correct:
                exact = to_dense(self.base_kernel(x1, x2, diag=True))
                correction = (exact - covar.diagonal(dim1=-1, dim2=-2)).clamp(0, math.inf)
                covar = LowRankRootAddedDiagLinearOperator(covar, DiagLinearOperator(correction))
            return covar
        k_ux2 = to_dense(self.base_kernel(x2, self.inducing_points))
        inv_root = self._inducing_inv_root
        return MatmulLinearOperator(
            k_ux1.matmul(inv_root), k_ux2.matmul(inv_root).transpose(-1, -2)
        )

    def __deepcopy__(self, memo: dict) -> _JitteredInducingPointKernel:
        # InducingPointKernel.__deepcopy__ shares the likelihood with the copy; a plain deep
        # copy keeps the copy independent (needed for float32 copies of a fitted model).
        self._clear_cache()
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        for key, value in self.__dict__.items():
            new.__dict__[key] = copy.deepcopy(value, memo)
        return new


class VFEKernel(_JitteredInducingPointKernel):
    """SGPR / VFE (Titsias 2009): ``Q_ff`` prior plus GPyTorch's trace term; Titsias predictive.

    In evaluation the covariance of a point set with itself is ``Q + diag(K - Q)`` (exact test
    variances ``k**``) except for the training prior (``train_prior=True``, passed by the
    model), which stays ``Q_ff``: exactly Titsias's predictive. GPyTorch's stock switch
    (``sgpr_diagonal_correction``) cannot give this in GPyTorch 1.15: on, the training prior
    becomes FITC's; off, the test variances use ``Q**`` (``SGPRPredictionStrategy`` swaps in the
    base kernel only for a lazy test covariance, which ``ExactGP`` no longer passes).
    """

    def forward(
        self, x1: Tensor, x2: Tensor, diag: bool = False, train_prior: bool = False, **params
    ):
        covar = self._get_covariance(x1, x2, correct=not self.training and not train_prior)
        if self.training:
            if not torch.equal(x1, x2):
                raise RuntimeError("x1 should equal x2 in training mode")
            zero_mean = torch.zeros_like(x1.select(-1, 0))
            self.update_added_loss_term(
                "inducing_point_loss_term",
                InducingPointKernelAddedLossTerm(
                    gpytorch.distributions.MultivariateNormal(zero_mean, self._covar_diag(x1)),
                    gpytorch.distributions.MultivariateNormal(zero_mean, covar),
                    self.likelihood,
                ),
            )
        if diag:
            return covar.diagonal(dim1=-1, dim2=-2)
        return covar


class FITCKernel(_JitteredInducingPointKernel):
    """FITC / SPGP (Snelson & Ghahramani 2006) as a GPyTorch kernel.

    ``K(x, x) = Q_xx + diag(K_xx - Q_xx)``, ``K(x, x') = Q_xx'`` for different point sets. Inside
    an ``ExactGP`` with a ``GaussianLikelihood`` the exact marginal likelihood is the FITC
    evidence (computed in O(N m^2) by the low-rank-plus-diagonal operator) and GPyTorch's
    predictive is the FITC predictive. No added loss term (that is VFE's).
    """

    def forward(
        self, x1: Tensor, x2: Tensor, diag: bool = False, train_prior: bool = False, **params
    ):
        covar = self._get_covariance(x1, x2, correct=True)
        if diag:
            return covar.diagonal(dim1=-1, dim2=-2)
        return covar


class _SparseGPModel(gpytorch.models.ExactGP):
    """Batched ExactGP over outputs: ``train_x: (D, N, d)``, ``train_y: (D, N)``."""

    def __init__(
        self,
        train_x: Tensor,
        train_y: Tensor,
        likelihood: gpytorch.likelihoods.GaussianLikelihood,
        mean_module: gpytorch.means.Mean,
        covar_module: gpytorch.kernels.Kernel,
    ) -> None:
        super().__init__(train_x, train_y, likelihood)
        self.mean_module = mean_module
        self.covar_module = covar_module

    def forward(self, x: Tensor) -> gpytorch.distributions.MultivariateNormal:
        # The training prior is requested with the stored training-input tensor itself; every
        # other call (training-plus-test joint, test blocks) gets a new tensor.
        train_prior = any(x is t for t in (self.train_inputs or ()))
        covar = self.covar_module(x, train_prior=train_prior)
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), covar)


# ---------------------------------------------------------------------------- the cache
@dataclass(frozen=True, eq=False)
class PredictiveCache:
    """Everything prediction needs, as plain tensors (no training data).

    Units: ``Zs``, ``lengthscale`` act on standardised inputs ``(x - x_shift) / x_scale``;
    ``outputscale``, ``alpha``, ``Q``, ``Q_root``, ``noise`` are in standardised output units;
    raw outputs are ``y_shift + y_scale * standardised`` (``y_shift`` includes the prior mean
    constant ``c``). ``K`` is ``D`` or ``1`` (shared kernel).

    Attributes:
        Zs: (K, m, d) pseudo inputs divided by the lengthscales, ``Z / ell``.
        zsq: (K, m) ``||Zs||^2`` (precomputed for the kernel expansion).
        lengthscale: (K, d) ARD lengthscales ``ell``.
        outputscale: (D,) ``sf2`` (equal entries with a shared kernel).
        alpha: (D, m) mean weights.
        Q: (K, m, m) variance factor ``K_uu^{-1} - Sigma``.
        Q_root: (K, m, m) ``R`` with ``Q = R R^T`` (what the fast path multiplies by).
        noise: (D,) noise variances ``sn2``.
        x_shift, x_scale: (d,) input standardisation.
        y_shift, y_scale: (D,) output de-standardisation.
    """

    Zs: Tensor
    zsq: Tensor
    lengthscale: Tensor
    outputscale: Tensor
    alpha: Tensor
    Q: Tensor
    Q_root: Tensor
    noise: Tensor
    x_shift: Tensor
    x_scale: Tensor
    y_shift: Tensor
    y_scale: Tensor

    def __post_init__(self) -> None:
        if self.Zs.ndim != 3:
            raise ShapeError(f"Zs has shape {tuple(self.Zs.shape)}, expected (K, m, d)")
        K, m, d = self.Zs.shape
        if self.alpha.ndim != 2 or self.alpha.shape[1] != m:
            raise ShapeError(f"alpha has shape {tuple(self.alpha.shape)}, expected (D, {m})")
        D = self.alpha.shape[0]
        if K not in (1, D):
            raise ShapeError(f"Zs has {K} kernels, expected 1 (shared) or D={D}")
        expected = {
            "zsq": (K, m),
            "lengthscale": (K, d),
            "outputscale": (D,),
            "Q": (K, m, m),
            "Q_root": (K, m, m),
            "noise": (D,),
            "x_shift": (d,),
            "x_scale": (d,),
            "y_shift": (D,),
            "y_scale": (D,),
        }
        for name, shape in expected.items():
            t = getattr(self, name)
            if not isinstance(t, Tensor) or tuple(t.shape) != shape:
                got = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
                raise ShapeError(f"PredictiveCache.{name} has shape {got}, expected {shape}")

    # -- sizes
    @property
    def num_kernels(self) -> int:
        """``K``: ``D`` for independent kernels, 1 for a shared kernel."""
        return self.Zs.shape[0]

    @property
    def num_inducing(self) -> int:
        """``m``."""
        return self.Zs.shape[1]

    @property
    def input_dim(self) -> int:
        """``d``."""
        return self.Zs.shape[2]

    @property
    def output_dim(self) -> int:
        """``D``."""
        return self.alpha.shape[0]

    @property
    def shared(self) -> bool:
        """True when one kernel serves all outputs (and ``D > 1``)."""
        return self.num_kernels == 1 and self.output_dim > 1

    @property
    def dtype(self) -> torch.dtype:
        return self.Zs.dtype

    @property
    def device(self) -> torch.device:
        return self.Zs.device

    # -- conversion and export
    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> PredictiveCache:
        """A copy with every tensor converted (``self`` when nothing changes)."""
        if (dtype is None or dtype == self.dtype) and (
            device is None or torch.device(device) == self.device
        ):
            return self
        return PredictiveCache(
            **{f.name: getattr(self, f.name).to(dtype=dtype, device=device) for f in fields(self)}
        )

    def as_dict(self) -> dict[str, Tensor]:
        """The fields as a dict of tensors (``torch.save``-able, ``weights_only``-loadable)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["format_version"] = torch.tensor(_CACHE_FORMAT)
        return out

    @classmethod
    def from_dict(cls, state: Mapping[str, Tensor]) -> PredictiveCache:
        """Inverse of :meth:`as_dict`; raises ``ShapeError`` on a missing or malformed entry."""
        version = int(state.get("format_version", torch.tensor(_CACHE_FORMAT)))
        if version != _CACHE_FORMAT:
            raise ShapeError(f"cache format_version={version}, expected {_CACHE_FORMAT}")
        missing = [f.name for f in fields(cls) if f.name not in state]
        if missing:
            raise ShapeError(f"cache dict lacks entries {missing}")
        return cls(**{f.name: state[f.name] for f in fields(cls)})

    # -- derived tensors for the fast path (computed once per cache object)
    @cached_property
    def _fast(self) -> dict[str, Tensor]:
        """Constants of :func:`cached_predict`, folded so that each step is few, large ops.

        * ``w: (K, 1, d)`` raw-input to lengthscale-unit scale ``1 / (x_scale * ell)`` and
          ``b: (K, 1, d) = -x_shift * w``, so ``x_l = b + x * w``;
        * ``Za: (K, d + 2, m) = [Zs^T; -1/2; log sf2 - zsq / 2]``, so that
          ``[x_l, |x_l|^2, 1] @ Za = log sf2 - |x_l - z|^2 / 2`` (expanded form);
        * ``logsf2: (K, 1, 1)`` (the clamp: distance >= 0);
        * ``RA``: ``[R | alpha]: (D, m, m + 1)`` for independent kernels,
          ``[R | alpha^T]: (1, m, m + D)`` for a shared one, zero-padded to a width divisible
          by 8;
        * raw-unit output constants ``(D,)``: ``y_shift``, ``y_scale``, ``neg_ys2 = -y_scale^2``,
          ``var0 = y_scale^2 sf2`` (latent prior variance), ``noise = y_scale^2 sn2``.
        """
        K = self.num_kernels
        w = (1.0 / (self.x_scale * self.lengthscale)).unsqueeze(1)
        logsf2 = self.outputscale[:K].log() if K == 1 else self.outputscale.log()
        bias = logsf2.unsqueeze(-1) - 0.5 * self.zsq  # (K, m)
        Za = torch.cat(
            [
                self.Zs.transpose(-1, -2),
                torch.full_like(bias, -0.5).unsqueeze(1),
                bias.unsqueeze(1),
            ],
            dim=1,
        )
        if K == self.output_dim:
            RA = torch.cat([self.Q_root, self.alpha.unsqueeze(-1)], dim=-1)
        else:
            RA = torch.cat([self.Q_root[0], self.alpha.T], dim=-1).unsqueeze(0)
        pad = -RA.shape[-1] % 8  # zero columns: GEMM kernels prefer widths divisible by 8
        RA = torch.nn.functional.pad(RA, (0, pad))
        ys2 = self.y_scale.square()
        return {
            "w": w.contiguous(),
            "b": (-self.x_shift * w).contiguous(),
            "Za": Za.contiguous(),
            "logsf2": logsf2.view(K, 1, 1),
            "RA": RA.contiguous(),
            "y_shift": self.y_shift,
            "y_scale": self.y_scale,
            "neg_ys2": -ys2,
            "var0": ys2 * self.outputscale,
            "noise": ys2 * self.noise,
        }


class PredictWorkspace:
    """Reusable scratch buffers for :func:`cached_predict` (one per thread; not thread-safe).

    Saves the allocation of the per-chunk intermediates between calls (on CPU these are
    chunk-sized, a few MB; with ``chunk_size=P`` they are ``(K, P, m)``, 80 MB at ``D=10,
    P=10^4, m=200`` in float32, and fresh allocations of that size cost page faults comparable
    to the arithmetic). The tensors :func:`cached_predict` returns never alias it.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: Tensor) -> Tensor:
        """An uninitialised contiguous ``shape`` view of buffer ``name`` (``like``'s dtype and
        device), grown as needed."""
        numel = math.prod(shape)
        buf = self._buffers.get(name)
        if (
            buf is None
            or buf.numel() < numel
            or buf.dtype != like.dtype
            or buf.device != like.device
        ):
            buf = torch.empty(numel, dtype=like.dtype, device=like.device)
            self._buffers[name] = buf
        return buf[:numel].view(shape)

    def clear(self) -> None:
        """Free the buffers."""
        self._buffers.clear()


def cached_predict(
    cache: PredictiveCache,
    X: Tensor,
    include_noise: bool = True,
    workspace: PredictWorkspace | None = None,
    chunk_size: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Sparse-GP predictive mean and variance from the cache alone (the rollout hot path).

    Per chunk of particles, two batched matmuls over kernels, in the cache's dtype and on its
    device: ``log k* = [x_l, |x_l|^2, 1] @ [Zs^T; -1/2; log sf2 - |z|^2/2]`` (the expanded
    ``||x||^2 + ||z||^2 - 2 x.z`` form, clamped at ``log sf2``, i.e. distance >= 0), then
    ``k* @ [R | alpha]``: ``mean = c + k*^T alpha``, ``var = sf2 - ||R^T k*||^2 (+ sn2)``
    (latent part clamped at 0), both written straight into raw-unit ``(P, D)`` outputs.

    Args:
        cache: a :class:`PredictiveCache` (convert it once with ``cache.to(dtype, device)``).
        X: (B..., d) raw inputs; converted to the cache's dtype and device.
        include_noise: add the noise variance (the predictive of a new observation).
        workspace: reusable scratch buffers (see :class:`PredictWorkspace`); ``None``
            allocates them per call.
        chunk_size: particles per chunk (default: all ``P`` at once). On one CPU thread,
            chunks whose ``(K, chunk, m)`` intermediates fit in L2 (about 2 MB, e.g. 256 at
            ``D=10, m=200``) are 10-25% faster; with several threads on oversubscribed cores
            the many small parallel ops of a chunked call are up to 10x slower, so the default
            is one chunk.

    Returns:
        mean: (B..., D); var: (B..., D), clamped to ``>= finfo.tiny``.
    """
    d = cache.input_dim
    if X.ndim < 1 or X.shape[-1] != d:
        raise ShapeError(f"X has shape {tuple(X.shape)}, expected (B..., {d})")
    batch = X.shape[:-1]
    x = X.reshape(-1, d).to(dtype=cache.dtype, device=cache.device)
    P = x.shape[0]
    K, m, D = cache.num_kernels, cache.num_inducing, cache.output_dim
    f = cache._fast
    RA = f["RA"]
    W = RA.shape[-1]
    if chunk_size is None:
        chunk_size = max(P, 1)
    elif isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ConfigError(f"chunk_size={chunk_size!r} must be an int >= 1")
    ws = workspace if workspace is not None else PredictWorkspace()
    mean = torch.empty(P, D, dtype=x.dtype, device=x.device)
    var = torch.empty(P, D, dtype=x.dtype, device=x.device)
    var_offset = f["var0"] + f["noise"] if include_noise else f["var0"]

    for start in range(0, P, chunk_size):
        stop = min(start + chunk_size, P)
        n = stop - start
        xa = ws.get("sgp_xa", (K, n, d + 2), x)  # [x_l, |x_l|^2, 1]
        xl = torch.addcmul(f["b"], x[start:stop].unsqueeze(0), f["w"], out=xa[..., :d])
        torch.linalg.vecdot(xl, xl, out=xa[..., d])
        xa[..., d + 1].fill_(1.0)
        kern = torch.bmm(xa, f["Za"], out=ws.get("sgp_kern", (K, n, m), x))  # log k(x, z)
        kern.clamp_(max=f["logsf2"]).exp_()  # (K, n, m): k(x, z)
        kr = torch.bmm(kern, RA, out=ws.get("sgp_kr", (K, n, W), x))
        quad = torch.linalg.vector_norm(kr[..., :m], dim=-1, out=ws.get("sgp_q", (K, n), x))
        quad.square_()  # (K, n): k^T Q k
        mean_s = kr[..., m].T if K == D else kr[0, :, m : m + D]  # (n, D) view
        torch.addcmul(f["y_shift"], mean_s, f["y_scale"], out=mean[start:stop])
        torch.addcmul(var_offset, quad.T, f["neg_ys2"], out=var[start:stop])
    if include_noise:  # latent part >= 0
        torch.maximum(var, f["noise"], out=var)
    else:
        var.clamp_(min=0.0)
    var.clamp_(min=torch.finfo(x.dtype).tiny)
    return mean.reshape(*batch, D), var.reshape(*batch, D)


def sample_predictive(
    cache: PredictiveCache,
    X: Tensor,
    noise: Tensor,
    include_noise: bool = True,
    workspace: PredictWorkspace | None = None,
) -> Tensor:
    """``mean + sqrt(var) * noise``: one draw of the (marginal) predictive per input.

    Args:
        cache: a :class:`PredictiveCache`.
        X: (B..., d) raw inputs.
        noise: (B..., D) standard normal draws (drawn up front by the sampler).
        include_noise: sample a noisy observation (True) or the latent function value.
        workspace: see :func:`cached_predict`.

    Returns:
        (B..., D) samples in raw units.
    """
    want = (*X.shape[:-1], cache.output_dim)
    if tuple(noise.shape) != want:
        raise ShapeError(f"noise has shape {tuple(noise.shape)}, expected {want}")
    mean, var = cached_predict(cache, X, include_noise=include_noise, workspace=workspace)
    return mean.addcmul_(var.sqrt_(), noise.to(dtype=mean.dtype, device=mean.device))


# ---------------------------------------------------------------------------- helpers for fit
def _standardisation(A: Tensor, enabled: bool) -> tuple[Tensor, Tensor]:
    """Per-column (shift, scale) of ``A: (N, k)``; scale 1 for (near-)constant columns."""
    if not enabled:
        k = A.shape[-1]
        return A.new_zeros(k), A.new_ones(k)
    shift = A.mean(0)
    scale = A.std(0, unbiased=False) if A.shape[0] > 1 else torch.zeros_like(shift)
    tiny = 1e-12 * shift.abs().clamp(min=1.0)
    scale = torch.where(scale > tiny, scale, torch.ones_like(scale))
    return shift, scale


def _init_inducing(Xs: Tensor, m: int, seed: int, lloyd_iters: int = 10) -> Tensor:
    """Deterministic k-means (k-means++ seeding, seeded, + Lloyd steps) on the unique rows.

    Args:
        Xs: (N, d) standardised training inputs.
        m: number of centres, at most the number of unique rows.

    Returns:
        (m, d) centres.
    """
    U = torch.unique(Xs, dim=0)
    if U.shape[0] <= m:
        return U.clone()
    gen = torch.Generator(device="cpu").manual_seed(seed)
    Uc = U.cpu()
    first = int(torch.randint(Uc.shape[0], (1,), generator=gen))
    centres = [Uc[first]]
    d2 = (Uc - Uc[first]).square().sum(-1)
    for _ in range(1, m):
        total = float(d2.sum())
        if total <= 0.0:
            idx = int(torch.randint(Uc.shape[0], (1,), generator=gen))
        else:
            idx = int(torch.multinomial(d2 / total, 1, generator=gen))
        centres.append(Uc[idx])
        d2 = torch.minimum(d2, (Uc - Uc[idx]).square().sum(-1))
    C = torch.stack(centres).to(Xs.device)
    for _ in range(lloyd_iters):
        assign = torch.cdist(Xs, C).argmin(-1)
        counts = torch.bincount(assign, minlength=m).to(Xs.dtype)
        sums = torch.zeros_like(C).index_add_(0, assign, Xs)
        C = torch.where(counts.unsqueeze(-1) > 0, sums / counts.clamp(min=1).unsqueeze(-1), C)
    return C


def _rbf(A: Tensor, B: Tensor, sf2: Tensor) -> Tensor:
    """``sf2 * exp(-0.5 * ||a - b||^2)`` for lengthscale-scaled ``A: (K, n, d)``, ``B: (K, p, d)``.

    ``sf2: (K,)``. Returns (K, n, p).
    """
    sq = (
        A.square().sum(-1, keepdim=True)
        + B.square().sum(-1).unsqueeze(-2)
        - 2.0 * A @ B.transpose(-1, -2)
    )
    return sf2.view(-1, 1, 1) * torch.exp(-0.5 * sq.clamp(min=0.0))


_FIT_FAILURES = (_CholeskyFailure, NotPSDError, NanError, torch.linalg.LinAlgError)


# ---------------------------------------------------------------------------- the model
class SparseGP:
    """Independent-output sparse GP regression ``x: (d,) -> y: (D,)`` (see module docstring).

    Args:
        num_inducing: pseudo inputs ``m`` per kernel (>= 1; capped at the number of unique
            training inputs).
        approximation: ``"fitc"`` (FITC/SPGP) or ``"vfe"`` (SGPR/Titsias).
        ard: one lengthscale per input dimension (True) or one per kernel (False).
        shared_kernel: one kernel, one set of pseudo inputs and one (standardised) noise
            variance for all outputs; each output keeps its own mean constant, ``alpha`` and
            standardisation (see module docstring).
        standardize: standardise inputs and outputs per dimension before fitting.
        iterations: optimiser iterations (Adam steps, or L-BFGS iterations).
        lr: Adam step size (L-BFGS uses step 1 with a strong-Wolfe line search).
        jitter: relative jitter on ``K_uu`` (> 0), escalated x10 on Cholesky failure.
        max_jitter: the largest jitter tried before :class:`ModelFitError`.
        optimizer: ``"adam"`` or ``"lbfgs"``.
        seed: seed of the pseudo-input initialisation (the fit is deterministic given data).
        name: node name used in errors and warnings.

    Attributes (after :meth:`fit`):
        cache: the :class:`PredictiveCache` (float64, on the training data's device).
        jitter_used: the jitter the successful fit used.
        final_loss: negative evidence per data point, summed over outputs.
    """

    def __init__(
        self,
        *,
        num_inducing: int = 50,
        approximation: str = "fitc",
        ard: bool = True,
        shared_kernel: bool = False,
        standardize: bool = True,
        iterations: int = 200,
        lr: float = 0.05,
        jitter: float = 1e-6,
        max_jitter: float = 1e-1,
        optimizer: str = "adam",
        seed: int = 0,
        name: str = "gp",
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ConfigError(f"name={name!r} must be a non-empty string")
        self.name = name
        if isinstance(num_inducing, bool) or not isinstance(num_inducing, int) or num_inducing < 1:
            raise ConfigError(f"{name}: num_inducing={num_inducing!r} must be an int >= 1")
        if approximation not in _APPROXIMATIONS:
            raise ConfigError(
                f"{name}: approximation={approximation!r}, expected one of {_APPROXIMATIONS}"
            )
        if optimizer not in _OPTIMIZERS:
            raise ConfigError(f"{name}: optimizer={optimizer!r}, expected one of {_OPTIMIZERS}")
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
            raise ConfigError(f"{name}: iterations={iterations!r} must be an int >= 0")
        for key, value in (("lr", lr), ("jitter", jitter), ("max_jitter", max_jitter)):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"{name}: {key}={value!r} must be a finite number > 0")
        if max_jitter < jitter:
            raise ConfigError(f"{name}: max_jitter={max_jitter!r} must be >= jitter={jitter!r}")
        for key, value in (
            ("ard", ard),
            ("shared_kernel", shared_kernel),
            ("standardize", standardize),
        ):
            if not isinstance(value, bool):
                raise ConfigError(f"{name}: {key}={value!r} must be a bool")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"{name}: seed={seed!r} must be an int")
        self.num_inducing = num_inducing
        self.approximation = approximation
        self.ard = ard
        self.shared_kernel = shared_kernel
        self.standardize = standardize
        self.iterations = iterations
        self.lr = float(lr)
        self.jitter = float(jitter)
        self.max_jitter = float(max_jitter)
        self.optimizer = optimizer
        self.seed = seed

        self.cache: PredictiveCache | None = None
        self.jitter_used: float | None = None
        self.final_loss: float | None = None
        self._model: _SparseGPModel | None = None
        self._casts: dict[tuple[torch.dtype, torch.device], PredictiveCache] = {}
        self._model_casts: dict[torch.dtype, _SparseGPModel] = {}

    # ------------------------------------------------------------------ properties
    @property
    def is_fitted(self) -> bool:
        return self.cache is not None

    def _require_cache(self) -> PredictiveCache:
        if self.cache is None:
            raise ModelFitError(f"{self.name}: predict called before fit (no predictive cache)")
        return self.cache

    @property
    def input_dim(self) -> int:
        """``d``."""
        return self._require_cache().input_dim

    @property
    def output_dim(self) -> int:
        """``D``."""
        return self._require_cache().output_dim

    # ------------------------------------------------------------------ fitting
    def _validate_data(self, X: Tensor, Y: Tensor) -> tuple[Tensor, Tensor]:
        if not isinstance(X, Tensor) or X.ndim != 2:
            raise ShapeError(
                f"{self.name}: X has shape {tuple(getattr(X, 'shape', ()))}, expected (N, d)"
            )
        if not isinstance(Y, Tensor) or Y.ndim != 2 or Y.shape[0] != X.shape[0]:
            raise ShapeError(
                f"{self.name}: Y has shape {tuple(getattr(Y, 'shape', ()))}, "
                f"expected ({X.shape[0]}, D)"
            )
        if X.shape[0] < 1 or X.shape[1] < 1 or Y.shape[1] < 1:
            raise ShapeError(
                f"{self.name}: X {tuple(X.shape)} / Y {tuple(Y.shape)} must be non-empty"
            )
        for label, T in (("X", X), ("Y", Y)):
            if not (T.dtype.is_floating_point or T.dtype in (torch.int32, torch.int64)):
                raise ShapeError(
                    f"{self.name}: {label} has dtype {T.dtype}, expected a float dtype"
                )
            bad = int((~torch.isfinite(T)).sum()) if T.dtype.is_floating_point else 0
            if bad:
                raise NonFiniteDataError(
                    f"{self.name}: {label} contains {bad} non-finite value(s) (NaN or inf) "
                    f"out of {T.numel()}"
                )
        return X.detach().to(torch.float64), Y.detach().to(torch.float64)

    def fit(self, X: Tensor, Y: Tensor) -> SparseGP:
        """Fit hyperparameters and pseudo inputs by evidence maximisation, then build the cache.

        Args:
            X: (N, d) inputs (raw units, any float dtype; fitted in float64 on X's device).
            Y: (N, D) outputs.

        Returns:
            self.

        Raises:
            ShapeError: malformed X / Y.
            NonFiniteDataError: NaN or inf in X or Y (a ``ValueError``, names the count).
            ModelFitError: no jitter up to ``max_jitter`` gave a stable fit (names the node).
        """
        X64, Y64 = self._validate_data(X, Y)
        N, d = X64.shape
        D = Y64.shape[1]
        x_shift, x_scale = _standardisation(X64, self.standardize)
        y_shift, y_scale = _standardisation(Y64, self.standardize)
        Xs = (X64 - x_shift) / x_scale
        Ys = (Y64 - y_shift) / y_scale
        Z0 = _init_inducing(Xs, self.num_inducing, self.seed)
        if Z0.shape[0] < self.num_inducing:
            logger.info(
                "%s: %d unique training inputs, using m=%d pseudo inputs instead of %d",
                self.name,
                Z0.shape[0],
                Z0.shape[0],
                self.num_inducing,
            )

        jitter = self.jitter
        while True:
            try:
                model = self._build_model(Xs, Ys, Z0, jitter)
                loss = self._train(model)
                cache = self._build_cache(model, Xs, Ys, x_shift, x_scale, y_shift, y_scale, jitter)
                break
            except _FIT_FAILURES as exc:
                nxt = jitter * 10.0
                if nxt > self.max_jitter * (1 + 1e-9):
                    raise ModelFitError(
                        f"{self.name}: sparse GP fit failed at jitter {jitter:.1e} "
                        f"(max_jitter={self.max_jitter:.1e}, N={N}, d={d}, D={D}): {exc}"
                    ) from exc
                warnings.warn(
                    f"{self.name}: {exc} at jitter {jitter:.1e}; refitting with jitter {nxt:.1e}",
                    JitterWarning,
                    stacklevel=2,
                )
                jitter = nxt

        model.eval()
        for _, module in model.named_modules():  # drop training graphs (VFE trace term)
            for key in getattr(module, "_added_loss_terms", {}):
                module._added_loss_terms[key] = None
        self._model = model
        self.cache = cache
        self.jitter_used = jitter
        self.final_loss = loss
        self._casts = {}
        self._model_casts = {}
        logger.debug(
            "%s: fitted (%s), loss %.4g, jitter %.1e", self.name, self.approximation, loss, jitter
        )
        return self

    def _build_model(self, Xs: Tensor, Ys: Tensor, Z0: Tensor, jitter: float) -> _SparseGPModel:
        """The batched GPyTorch model, initialised deterministically (float64)."""
        N, d = Xs.shape
        D = Ys.shape[1]
        kb = torch.Size() if self.shared_kernel else torch.Size([D])
        noise_b = torch.Size() if self.shared_kernel else torch.Size([D])
        y_var = Ys.var(0, unbiased=False).clamp(min=1e-3) if N > 1 else Ys.new_ones(D)
        sf2_0 = y_var.mean() if self.shared_kernel else y_var
        x_spread = Xs.std(0, unbiased=False) if N > 1 else Xs.new_ones(d)
        x_spread = torch.where(x_spread > 1e-12, x_spread, torch.ones_like(x_spread))
        ls0 = math.sqrt(d) * (x_spread if self.ard else x_spread.mean().reshape(1))

        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=noise_b,
            noise_constraint=gpytorch.constraints.GreaterThan(1e-6 * float(sf2_0.min())),
        ).to(Xs)
        rbf = RBFKernel(ard_num_dims=d if self.ard else None, batch_shape=kb).to(Xs)
        base = ScaleKernel(rbf, batch_shape=kb).to(Xs)
        rbf.lengthscale = ls0.expand(*kb, 1, ls0.shape[-1]).clone()
        base.outputscale = sf2_0.reshape(kb).clone()
        likelihood.noise = (0.05 * sf2_0).reshape(*noise_b, 1).clone()
        Z = Z0.clone() if self.shared_kernel else Z0.expand(D, *Z0.shape).clone()
        kernel_cls = FITCKernel if self.approximation == "fitc" else VFEKernel
        covar = kernel_cls(base, Z, likelihood, jitter=jitter).to(Xs)
        mean = gpytorch.means.ConstantMean(batch_shape=torch.Size([D])).to(Xs)
        with torch.no_grad():
            mean.constant.copy_(Ys.mean(0))
        train_x = Xs.expand(D, N, d).contiguous()
        train_y = Ys.T.contiguous()
        return _SparseGPModel(train_x, train_y, likelihood, mean, covar)

    def _train(self, model: _SparseGPModel) -> float:
        """Maximise the evidence; returns the final loss (raises a fit failure on NaN)."""
        model.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        train_x, train_y = model.train_inputs[0], model.train_targets
        params = [p for p in model.parameters() if p.requires_grad]

        def objective() -> Tensor:
            loss = -mll(model(train_x), train_y).sum()
            if not bool(torch.isfinite(loss)):
                raise _CholeskyFailure(f"non-finite negative evidence ({float(loss)})")
            return loss

        loss_value = float("nan")
        with gpytorch.settings.cholesky_max_tries(0):
            if self.iterations == 0:
                with torch.no_grad():
                    loss_value = float(objective())
            elif self.optimizer == "adam":
                opt = torch.optim.Adam(params, lr=self.lr)
                for _ in range(self.iterations):
                    opt.zero_grad(set_to_none=True)
                    loss = objective()
                    loss.backward()
                    opt.step()
                    loss_value = float(loss.detach())
            else:
                opt = torch.optim.LBFGS(
                    params, lr=1.0, max_iter=self.iterations, line_search_fn="strong_wolfe"
                )

                def closure() -> Tensor:
                    opt.zero_grad(set_to_none=True)
                    loss = objective()
                    loss.backward()
                    return loss

                loss_value = float(opt.step(closure).detach())
            for p in params:
                if not bool(torch.isfinite(p).all()):
                    raise _CholeskyFailure("non-finite hyperparameters after optimisation")
        return loss_value

    @torch.no_grad()
    def _build_cache(
        self,
        model: _SparseGPModel,
        Xs: Tensor,
        Ys: Tensor,
        x_shift: Tensor,
        x_scale: Tensor,
        y_shift: Tensor,
        y_scale: Tensor,
        jitter: float,
    ) -> PredictiveCache:
        """Closed-form float64 factorisation of the fitted model (see symbol table)."""
        N, d = Xs.shape
        D = Ys.shape[1]
        kernel = model.covar_module
        base = kernel.base_kernel
        K = 1 if self.shared_kernel else D
        Z = kernel.inducing_points.detach().reshape(K, -1, d)
        m = Z.shape[1]
        ell = base.base_kernel.lengthscale.detach().reshape(K, -1).expand(K, d)
        sf2 = base.outputscale.detach().reshape(K)
        sn2 = model.likelihood.noise.detach().reshape(-1)  # (K,)
        c = model.mean_module.constant.detach().reshape(D)

        Zs = Z / ell.unsqueeze(1)  # (K, m, d)
        Xl = Xs.unsqueeze(0) / ell.unsqueeze(1)  # (K, N, d)
        Kuu = _add_jitter(_rbf(Zs, Zs, sf2), jitter)
        Kuf = _rbf(Zs, Xl, sf2)  # (K, m, N)
        Lu = _cholesky(Kuu, "K_uu")
        V = torch.linalg.solve_triangular(Lu, Kuf, upper=False)  # (K, m, N)
        if self.approximation == "fitc":
            lam = (sf2.unsqueeze(-1) - V.square().sum(-2)).clamp(min=0.0) + sn2.unsqueeze(-1)
        else:
            lam = sn2.unsqueeze(-1).expand(K, N)
        Vs = V / lam.sqrt().unsqueeze(1)
        eye = torch.eye(m, dtype=Xs.dtype, device=Xs.device)
        B = eye + Vs @ Vs.transpose(-1, -2)
        LB = _cholesky(B, "I + V Lam^-1 V^T")
        r = (Ys - c).T.unsqueeze(-1) if K == D else (Ys - c).unsqueeze(0)  # (K, N, 1 or D)
        beta = V @ (r / lam.unsqueeze(-1))  # (K, m, R)
        alpha = torch.linalg.solve_triangular(
            Lu.transpose(-1, -2), torch.cholesky_solve(beta, LB), upper=True
        )  # (K, m, R)
        alpha = alpha.squeeze(-1) if K == D else alpha[0].T  # (D, m)
        Li = torch.linalg.solve_triangular(Lu, eye.expand(K, m, m), upper=False)
        W = eye - torch.cholesky_inverse(LB)
        W = 0.5 * (W + W.transpose(-1, -2))
        evals, evecs = torch.linalg.eigh(W)
        R = Li.transpose(-1, -2) @ (evecs * evals.clamp(min=0.0).sqrt().unsqueeze(-2))
        Q = Li.transpose(-1, -2) @ W @ Li
        Q = 0.5 * (Q + Q.transpose(-1, -2))
        out_sf2 = sf2.expand(D) if K == 1 else sf2
        out_sn2 = sn2.expand(D) if sn2.shape[0] == 1 else sn2
        for label, t in (("alpha", alpha), ("Q", Q), ("Q_root", R)):
            if not bool(torch.isfinite(t).all()):
                raise _CholeskyFailure(f"non-finite {label} in the predictive cache")
        return PredictiveCache(
            Zs=Zs.contiguous(),
            zsq=Zs.square().sum(-1),
            lengthscale=ell.contiguous(),
            outputscale=out_sf2.contiguous(),
            alpha=alpha.contiguous(),
            Q=Q.contiguous(),
            Q_root=R.contiguous(),
            noise=out_sn2.contiguous(),
            x_shift=x_shift.clone(),
            x_scale=x_scale.clone(),
            y_shift=(y_shift + y_scale * c).contiguous(),
            y_scale=y_scale.clone(),
        )

    # ------------------------------------------------------------------ prediction
    def _cache_for(self, X: Tensor) -> PredictiveCache:
        cache = self._require_cache()
        dtype = X.dtype if X.dtype.is_floating_point else torch.float64
        key = (dtype, X.device)
        if key not in self._casts:
            self._casts[key] = cache.to(dtype=dtype, device=X.device)
        return self._casts[key]

    def predict(
        self, X: Tensor, include_noise: bool = True, workspace: PredictWorkspace | None = None
    ) -> tuple[Tensor, Tensor]:
        """Predictive mean and variance from the cache only (in X's float dtype and device).

        Args:
            X: (B..., d) raw inputs.
            include_noise: include the observation noise in the variance.
            workspace: reusable scratch buffers (see :class:`PredictWorkspace`).

        Returns:
            mean: (B..., D); var: (B..., D), raw units.
        """
        return cached_predict(self._cache_for(X), X, include_noise, workspace)

    def sample(
        self,
        X: Tensor,
        noise: Tensor,
        include_noise: bool = True,
        workspace: PredictWorkspace | None = None,
    ) -> Tensor:
        """``mean + sqrt(var) * noise`` with ``noise: (B..., D)`` standard normals.

        Args:
            X: (B..., d) raw inputs.
            noise: (B..., D) standard normal draws.
            include_noise: sample an observation (True) or the latent function.
            workspace: reusable scratch buffers (see :class:`PredictWorkspace`).

        Returns:
            (B..., D) samples, raw units.
        """
        return sample_predictive(self._cache_for(X), X, noise, include_noise, workspace)

    def gpytorch_model(self, dtype: torch.dtype = torch.float64) -> _SparseGPModel:
        """The fitted GPyTorch model (eval mode); a converted deep copy for another dtype."""
        if self._model is None:
            raise ModelFitError(
                f"{self.name}: no GPyTorch model (not fitted, or loaded from a cache)"
            )
        if dtype == torch.float64:
            return self._model
        if dtype not in self._model_casts:
            src = self._model
            saved, src.prediction_strategy = src.prediction_strategy, None  # holds caches
            try:
                self._model_casts[dtype] = copy.deepcopy(src).to(dtype).eval()
            finally:
                src.prediction_strategy = saved
        return self._model_casts[dtype]

    def gpytorch_predict(self, X: Tensor, include_noise: bool = True) -> tuple[Tensor, Tensor]:
        """Predictive through GPyTorch itself: ``likelihood(model(x))`` in eval mode.

        The reference the cache is tested against (and the benchmark's naive baseline). Runs in
        X's float dtype (float64 model, or a float32 deep copy of it).

        Args:
            X: (B..., d) raw inputs.
            include_noise: ``likelihood(model(x))`` (True) or ``model(x)`` (False).

        Returns:
            mean: (B..., D); var: (B..., D), raw units.
        """
        cache = self._require_cache()
        d, D = cache.input_dim, cache.output_dim
        if X.ndim < 1 or X.shape[-1] != d:
            raise ShapeError(f"{self.name}: X has shape {tuple(X.shape)}, expected (B..., {d})")
        dtype = X.dtype if X.dtype.is_floating_point else torch.float64
        model = self.gpytorch_model(dtype)
        c = self._cache_for(X.to(dtype))
        batch = X.shape[:-1]
        # x_shift/x_scale are the standardisation; y_shift in the cache includes the prior
        # mean constant, which GPyTorch adds itself, so it is taken out again here.
        xs = (X.reshape(-1, d).to(dtype) - c.x_shift) / c.x_scale
        xs = xs.expand(D, *xs.shape).contiguous()
        with torch.no_grad(), gpytorch.settings.debug(False):  # X may be the training inputs
            out = model(xs)
            if include_noise:
                out = model.likelihood(out)
            mean_s, var_s = out.mean, out.variance  # (D, P)
        const = model.mean_module.constant.detach().reshape(D, 1)
        y_scale = c.y_scale.unsqueeze(-1)
        y_shift = c.y_shift.unsqueeze(-1) - y_scale * const
        mean = y_shift + y_scale * mean_s
        var = var_s * y_scale.square()
        return mean.T.reshape(*batch, D), var.T.reshape(*batch, D)

    # ------------------------------------------------------------------ export / import
    def state_dict(self) -> dict[str, Tensor]:
        """The predictive cache as a dict of tensors (``torch.save``-able; see ``from_cache``)."""
        return self._require_cache().as_dict()

    @classmethod
    def from_cache(
        cls, cache: PredictiveCache | Mapping[str, Tensor], *, name: str = "gp"
    ) -> SparseGP:
        """A predict-only SparseGP from a cache or a :meth:`state_dict` dict.

        ``gpytorch_predict`` is unavailable on it (there is no training data).
        """
        if not isinstance(cache, PredictiveCache):
            cache = PredictiveCache.from_dict(cache)
        gp = cls(num_inducing=cache.num_inducing, shared_kernel=cache.shared, name=name)
        gp.cache = cache
        return gp

    def load_cache(self, cache: PredictiveCache | Mapping[str, Tensor]) -> SparseGP:
        """Replace this model's cache (drops the GPyTorch model); returns self."""
        self.cache = (
            cache if isinstance(cache, PredictiveCache) else PredictiveCache.from_dict(cache)
        )
        self._model = None
        self._casts = {}
        self._model_casts = {}
        return self
