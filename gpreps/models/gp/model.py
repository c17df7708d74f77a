"""Independent-output sparse GP forward models with a fast cached predictive.

A :class:`SparseGP` maps inputs ``x: (d,)`` to ``D`` outputs, each an independent GP with a
squared-exponential (RBF) ARD kernel and Gaussian noise, approximated with ``m`` pseudo
(inducing) inputs (paper Sec. "Learning the forward models": sparse GPs, Snelson & Ghahramani
2006). Hyperparameters and pseudo inputs of a GPyTorch model are fitted jointly by maximising
the evidence, computed directly in O(N m^2) by :class:`SparseGPMarginalLogLikelihood` (the same
value and gradient as GPyTorch's exact marginal likelihood of the model, without its linear
operators); prediction inside the rollout sampler uses a :class:`PredictiveCache` of plain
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

Both kernel classes add ``jitter * mean(diag K_uu)`` to ``K_uu`` (and the cache and the
training objective use the same matrix) and raise on a failed Cholesky instead of silently
adding jitter, so that :meth:`SparseGP.fit` can escalate the jitter itself (x10 steps up to
``max_jitter``).

Training: GPyTorch's ``ExactMarginalLogLikelihood`` of these models is exact but, above
``max_cholesky_size`` (800), goes through CG / Lanczos and N x N products; its backward dominated
fits (~0.3 s per Adam step at N=2000, m=50, D=4). :meth:`SparseGP.fit` instead maximises
:class:`SparseGPMarginalLogLikelihood` (Woodbury identity and determinant lemma with ``m x m``
Cholesky factors, data processed in cache-sized chunks, closed-form backward) with the same
parameters, and steps them with :class:`_Adam`, ``torch.optim.Adam``'s update without its
``torch._dynamo`` import (seconds on the first optimiser of a process). The GPyTorch model stays
the reference for prediction (``gpytorch_predict``) and for the tests.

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
    "SparseGPMarginalLogLikelihood",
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


# ---------------------------------------------------------------------------- training objective
_LOG_2PI = math.log(2.0 * math.pi)
_CHUNK_ELEMENTS = 1 << 16  # (K, n, m) blocks of ~512 KB, so that the working set stays in cache


def _chunk_kfu(xfeat: Tensor, zfeat_flat: Tensor, K: int) -> Tensor:
    """``K_fu`` of ``n`` training points, ``(K, n, m)`` (a strided view of an ``(n, K, m)`` array).

    ``xfeat: (n, F)`` input features, ``zfeat_flat: (F, K m)`` pseudo-input features (see
    :class:`SparseGPMarginalLogLikelihood`): one GEMM and one ``exp``.
    """
    return torch.mm(xfeat, zfeat_flat).exp_().view(xfeat.shape[0], K, -1).transpose(0, 1)


class _SparseLogEvidence(torch.autograd.Function):
    """Sum of the FITC / VFE log evidences, chunked over the data, with a closed-form backward.

    ``forward(zfeat, Kuu, Li, sf2, sn2, R, xfeat, fitc, chunk)``: kernel features
    ``zfeat: (K, m, F)`` (``log K_fu = xfeat @ zfeat^T``), the jittered ``Kuu: (K, m, m)`` and
    ``Li = L_u^{-1}`` (``L_u L_u^T = K_uu``; constant, its gradient goes to ``Kuu``),
    ``sf2, sn2: (K, 1)``, residuals ``R = y - c: (K, N, P)`` (``P = 1`` output per kernel, or
    ``K = 1`` and ``P = D`` outputs as columns), ``xfeat: (N, F)`` (constant). Returns
    ``(K, P)``: ``log p(y)`` of each output (VFE: plus Titsias's trace term), not divided by
    ``N``.

    ``K_fu`` and ``V^T = K_fu L_u^{-T}`` (one GEMM, as GPyTorch's ``K_fu L_u^{-T}``) are formed
    ``chunk`` training points at a time (``K_fu`` again in the backward), so no ``(K, N, m)``
    array is ever stored and the working set stays in cache; only ``m x m`` and ``(K, N)``
    quantities are kept. The backward needs no N x N matrix (``C = Q_ff + Lam``,
    ``alpha = C^{-1} r``, ``B = I + V Lam^{-1} V^T``, ``W = alpha alpha^T - C^{-1}``,
    ``Vs = V Lam^{-1/2}``)::

        dlogp/dV     = V W (+ FITC: -2 V diag(dlogp/dLam); + VFE trace term: V / sn2)
        V alpha      = B^{-1} V Lam^{-1} r,   V C^{-1} = B^{-1} V Lam^{-1}
        diag C^{-1}  = (1 - diag(Vs^T B^{-1} Vs)) / Lam,   dlogp/dLam = diag(W) / 2
        dlogp/dK_uf  = L_u^{-T} dlogp/dV,   dlogp/dr = -alpha
        dlogp/dK_uu  = -1/2 dlogp/dK_uf K_fu K_uu^{-1}   (logp depends on them through Q_ff)
        dlogp/dzfeat = (dlogp/dK_fu * K_fu)^T xfeat

    so per chunk it is ``K_fu`` times ``m x m`` matrices (``L_u^{-T} B^{-1} L_u^{-1}``,
    ``K_uu^{-1}``) and one ``K_uf K_fu``-shaped product; autograd takes ``K_uu`` and ``zfeat``
    back to the kernel parameters.
    """

    @staticmethod
    def forward(ctx, zfeat, Kuu, Li, sf2, sn2, R, xfeat, fitc, chunk):  # noqa: D102
        K, m, _ = zfeat.shape
        N, P = R.shape[-2:]
        zfeat_flat = zfeat.reshape(K * m, -1).T
        LiT = Li.transpose(-1, -2)
        A = zfeat.new_zeros(K, m, m)  # FITC: V Lam^-1 V^T; VFE: V V^T
        beta = zfeat.new_zeros(K, m, P)  # FITC: V Lam^-1 r; VFE: V r
        resid = zfeat.new_empty(K, N) if fitc else None  # FITC: diag(K_ff - Q_ff)
        for lo in range(0, N, chunk):
            hi = min(lo + chunk, N)
            vt = _chunk_kfu(xfeat[lo:hi], zfeat_flat, K) @ LiT  # (K, n, m): rows of V^T
            Rc = R[:, lo:hi]
            if fitc:
                q = torch.linalg.vector_norm(vt, dim=-1).square_()  # diag(Q_ff)
                res = torch.sub(sf2, q, out=resid[:, lo:hi])
                isl = (res.clamp(min=0.0) + sn2).rsqrt_().unsqueeze(-1)
                vt.mul_(isl)  # rows of Vs = V Lam^{-1/2}
                Rc = Rc * isl
            A.baddbmm_(vt.transpose(-1, -2), vt)
            beta.baddbmm_(vt.transpose(-1, -2), Rc)
        eye = torch.eye(m, dtype=A.dtype, device=A.device)
        if fitc:
            lam = resid.clamp(min=0.0) + sn2  # (K, N)
            rr = (R.square() / lam.unsqueeze(-1)).sum(-2)  # (K, P)
            logdet = lam.log().sum(-1)
            trace = None
        else:
            trace = N * sf2 - A.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True)  # tr(K - Q)
            s3 = sn2.unsqueeze(-1)
            A = A / s3
            beta = beta / s3
            rr = R.square().sum(-2) / sn2
            logdet = N * sn2.log().squeeze(-1)
        LB = _cholesky(A + eye, "I + V Lam^-1 V^T")
        gamma = torch.linalg.solve_triangular(LB, beta, upper=False)  # (K, m, P)
        quad = rr - gamma.square().sum(-2)  # (K, P)
        logdet = logdet + 2.0 * LB.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (K,)
        logp = -0.5 * (quad + logdet.unsqueeze(-1) + N * _LOG_2PI)
        if not fitc:
            logp = logp - 0.5 * trace / sn2
        ctx.fitc, ctx.chunk = fitc, chunk
        ctx.save_for_backward(zfeat, Li, sf2, sn2, R, xfeat, resid, A, LB, gamma, trace)
        return logp

    @staticmethod
    def backward(ctx, go):  # noqa: D102
        zfeat, Li, sf2, sn2, R, xfeat, resid, A, LB, gamma, trace = ctx.saved_tensors
        fitc, chunk = ctx.fitc, ctx.chunk
        K, m, _ = zfeat.shape
        N = R.shape[-2]
        zfeat_flat = zfeat.reshape(K * m, -1).T
        LiT = Li.transpose(-1, -2)
        gsum = go.sum(-1).view(K, 1, 1)
        U = torch.linalg.solve_triangular(LB.transpose(-1, -2), gamma, upper=True)  # V alpha
        LiTU = LiT @ U  # (K, m, P): V^T U = K_fu L_u^{-T} U
        UgLi = (U * go.unsqueeze(-2)).transpose(-1, -2) @ Li  # (K, P, m)
        Binv = torch.cholesky_inverse(LB)
        Kinv = LiT @ Li  # K_uu^{-1}
        dzfeat = torch.zeros_like(zfeat)
        G = torch.zeros_like(Li)  # dlogp/dK_uf K_fu
        dR = torch.empty_like(R)
        if fitc:
            lam = resid.clamp(min=0.0) + sn2
            isl2 = lam.reciprocal()
            M = LiT @ (Binv * -gsum) @ Li  # -gsum L_u^{-T} B^{-1} L_u^{-1}
            wsum = torch.empty_like(lam)  # sum_j go_j diag(W_j) = 2 dlogp/dLam
        else:
            s3 = sn2.unsqueeze(-1)
            eye = torch.eye(m, dtype=A.dtype, device=A.device)
            M = LiT @ ((eye - Binv) * (gsum / s3)) @ Li  # L^-T (I - B^-1) L^-1 / sn2 per go
            a2 = torch.zeros_like(go)  # |alpha_j|^2
        for lo in range(0, N, chunk):
            hi = min(lo + chunk, N)
            kf = _chunk_kfu(xfeat[lo:hi], zfeat_flat, K)  # (K, n, m)
            if fitc:
                l2 = isl2[:, lo:hi]  # (K, n): 1 / Lam
                alpha = l2.unsqueeze(-1) * (R[:, lo:hi] - kf @ LiTU)  # (K, n, P)
                Y1 = kf @ M
                Y2 = kf @ Kinv
                gcinv = (gsum.view(K, 1) + l2 * torch.linalg.vecdot(kf, Y1)) * l2  # gsum diag C^-1
                w = (alpha.square() * go.unsqueeze(-2)).sum(-1) - gcinv  # (K, n)
                wsum[:, lo:hi] = w
                dk = Y1.mul_(l2.unsqueeze(-1))  # dlogp/dK_fu: -gsum Lam^-1 K_fu L^-T B^-1 L^-1
                dk.addcmul_(Y2, (w * (resid[:, lo:hi] >= 0)).unsqueeze(-1), value=-1.0)
            else:
                alpha = (R[:, lo:hi] - kf @ LiTU) / s3
                a2 += alpha.square().sum(-2)
                dk = kf @ M
            if alpha.shape[-1] == 1:  # + alpha (U go)^T L_u^{-1}
                dk.addcmul_(alpha, UgLi)
            else:
                dk.baddbmm_(alpha, UgLi)
            G.baddbmm_(dk.transpose(-1, -2), kf)
            dzfeat.baddbmm_(dk.mul_(kf).transpose(-1, -2), xfeat[lo:hi].expand(K, -1, -1))
            dR[:, lo:hi] = alpha * -go.unsqueeze(-2)
        dKuu = G @ Kinv
        dKuu = -0.25 * (dKuu + dKuu.transpose(-1, -2))
        if fitc:
            dsf2 = 0.5 * (wsum * (resid >= 0)).sum(-1, keepdim=True)
            dsn2 = 0.5 * wsum.sum(-1, keepdim=True)
        else:
            tr_cinv = (N - (Binv * A).sum((-2, -1))).unsqueeze(-1) / sn2  # (K, 1): tr C^{-1}
            dlogp_dsn2 = 0.5 * (a2 - tr_cinv) + 0.5 * trace / sn2.square()
            dsn2 = (dlogp_dsn2 * go).sum(-1, keepdim=True)
            dsf2 = (-0.5 * N) * gsum.view(K, 1) / sn2
        return dzfeat, dKuu, None, dsf2, dsn2, dR, None, None, None


class SparseGPMarginalLogLikelihood(gpytorch.mlls.MarginalLogLikelihood):
    """FITC / VFE log evidence of a :class:`SparseGP` model, computed directly in O(N m^2).

    The training objective of :meth:`SparseGP.fit`. Equal, up to round-off, to
    ``ExactMarginalLogLikelihood(likelihood, model)(model(x), y)`` in training mode (VFE's
    added trace term included), and differentiable with respect to the same GPyTorch
    parameters (``raw_lengthscale``, ``raw_outputscale``, ``inducing_points``, ``raw_noise``,
    ``raw_constant``), but without GPyTorch's linear operators (which fall back to CG / Lanczos
    or dense N x N work above ``max_cholesky_size``): only ``m x m`` Cholesky factors, batched
    over kernels. Per output, with ``r = y - c``, ``V = L_u^{-1} K_uf`` (``L_u L_u^T = K_uu``,
    jittered as in the kernel) and ``Lam`` as in the module's symbol table::

        log p = -1/2 [r^T (V^T V + Lam)^{-1} r + log det(V^T V + Lam) + N log 2 pi]
        (V^T V + Lam)^{-1} = Lam^{-1} - Lam^{-1} V^T B^{-1} V Lam^{-1},  B = I + V Lam^{-1} V^T
        log det(V^T V + Lam) = log det B + sum(log Lam)                  (Woodbury, det lemma)
        VFE adds -1/2 tr(K_ff - Q_ff) / sn2 = -1/2 (N sf2 - ||V||_F^2) / sn2   (Titsias 2009)

    FITC's ``Lam = clamp(sf2 - diag(V^T V), 0) + sn2`` (the clamp is :class:`FITCKernel`'s);
    VFE's ``Lam = sn2``. ``K_uf`` is one matmul of features,
    ``log k(z, x) = [x^2, x, 1] . [-w/2, w z, log sf2 - w.z^2/2]`` with ``w = 1 / ell^2``
    (inputs centred first). With a shared kernel (one kernel and one noise, ``K = 1``) the
    factorisation is done once and all ``D`` outputs are solved as columns. The heavy part,
    chunked over the data and with a closed-form backward, is :class:`_SparseLogEvidence`.

    Args:
        likelihood: the model's ``GaussianLikelihood``.
        model: a model built by :class:`SparseGP` (a :class:`FITCKernel` or :class:`VFEKernel`
            over ``ScaleKernel(RBFKernel)``, a batch ``ConstantMean`` over the ``D`` outputs,
            as many noise variances as kernels).
        chunk_size: training points per chunk (default: ``(K, chunk, m)`` blocks of ~512 KB).

    Call with ``(x, y)``: ``x: (N, d)`` training inputs, shared by the outputs (or the model's
    ``(D, N, d)`` ``train_inputs[0]``; default the model's), ``y: (D, N)`` targets (default the
    model's). Returns ``(D,)``: the log evidence of each output divided by ``N``, as
    GPyTorch's. A Cholesky failure of ``K_uu`` or ``B`` raises the internal
    ``_CholeskyFailure`` that :meth:`SparseGP.fit` answers with a larger jitter.
    """

    def __init__(
        self,
        likelihood: gpytorch.likelihoods.GaussianLikelihood,
        model: _SparseGPModel,
        chunk_size: int | None = None,
    ) -> None:
        super().__init__(likelihood, model)
        kernel = model.covar_module
        if not isinstance(kernel, (FITCKernel, VFEKernel)):
            raise TypeError(f"covar_module is {type(kernel).__name__}, expected FITC/VFEKernel")
        scale = kernel.base_kernel
        if not isinstance(scale, ScaleKernel) or type(scale.base_kernel) is not RBFKernel:
            raise TypeError("the inducing-point kernel must wrap ScaleKernel(RBFKernel)")
        if not isinstance(model.mean_module, gpytorch.means.ConstantMean):
            raise TypeError("mean_module must be a ConstantMean")
        if chunk_size is not None and (
            isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1
        ):
            raise ConfigError(f"chunk_size={chunk_size!r} must be an int >= 1 or None")
        self.chunk_size = chunk_size

    def forward(self, x: Tensor | None = None, target: Tensor | None = None) -> Tensor:
        model = self.model
        kernel = model.covar_module
        scale = kernel.base_kernel
        x = model.train_inputs[0] if x is None else x
        target = model.train_targets if target is None else target
        if x.ndim == 3 and (x.shape[0] == 1 or bool((x == x[:1]).all())):
            x = x[0]  # the same inputs for every output
        if x.ndim != 2:
            raise ShapeError(f"x has shape {tuple(x.shape)}, expected (N, d) shared by outputs")
        D, N = target.shape
        d = x.shape[-1]

        sf2 = scale.outputscale.reshape(-1, 1)  # (K, 1)
        K = sf2.shape[0]
        ell = scale.base_kernel.lengthscale.reshape(K, 1, -1)  # (K, 1, d) or (K, 1, 1)
        Z = kernel.inducing_points.reshape(K, -1, d)  # (K, m, d)
        sn2 = self.likelihood.noise.reshape(-1, 1)  # (K, 1)
        c = model.mean_module.constant.reshape(D, 1)
        if sn2.shape[0] != K or K not in (1, D):
            raise ShapeError(f"{K} kernel(s) and {sn2.shape[0]} noise variance(s) for {D} outputs")

        Zs = Z / ell
        Kuu = _add_jitter(_rbf(Zs, Zs, sf2.reshape(K)), kernel.jitter)  # (K, m, m)
        with torch.no_grad():  # constants: K_uu's gradient comes from _SparseLogEvidence
            Lu = _cholesky(Kuu, "K_uu")
            eye = torch.eye(Lu.shape[-1], dtype=Lu.dtype, device=Lu.device)
            Li = torch.linalg.solve_triangular(Lu, eye, upper=False)  # L_u^{-1}
            shift = x.mean(0)
            xc = x - shift
            xfeat = torch.cat([xc.square(), xc, torch.ones_like(xc[:, :1])], -1)  # (N, 2d+1)
        w = ell.square().reciprocal().expand(K, 1, d)
        wz = w * (Z - shift)  # (K, m, d)
        bias = sf2.log() - 0.5 * (wz * (Z - shift)).sum(-1)  # (K, m)
        zfeat = torch.cat([(-0.5 * w).expand_as(wz), wz, bias.unsqueeze(-1)], -1)  # (K, m, 2d+1)

        r = target - c  # (D, N)
        R = r.T.unsqueeze(0) if K == 1 else r.unsqueeze(-1)  # (1, N, D) or (D, N, 1)
        fitc = isinstance(kernel, FITCKernel)
        chunk = self.chunk_size or max(8, _CHUNK_ELEMENTS // (K * Z.shape[-2]))
        logp = _SparseLogEvidence.apply(zfeat, Kuu, Li, sf2, sn2, R, xfeat, fitc, chunk)
        return logp.reshape(D) / N  # (1, D) columns or (D, 1)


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


class _Adam:
    """Adam (Kingma & Ba 2015) with ``torch.optim.Adam``'s defaults and update, bit for bit.

    ``torch.optim`` optimisers import ``torch._dynamo`` on construction (seconds, once per
    process); this loop of in-place tensor ops does not. ``step`` takes the gradients (e.g.
    from ``torch.autograd.grad``) in the order of ``params``; a ``None`` gradient skips its
    parameter, as ``torch.optim.Adam`` skips a parameter without ``.grad``.
    """

    def __init__(
        self,
        params: list[Tensor],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        self.lr, (self.beta1, self.beta2), self.eps = float(lr), betas, float(eps)
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.steps = [0] * len(self.params)

    @torch.no_grad()
    def step(self, grads: tuple[Tensor | None, ...] | list[Tensor | None]) -> None:
        if len(grads) != len(self.params):
            raise ValueError(f"{len(grads)} gradients for {len(self.params)} parameters")
        for i, (p, g) in enumerate(zip(self.params, grads, strict=True)):
            if g is None:
                continue
            self.steps[i] += 1
            step = float(self.steps[i])
            step_size = self.lr / (1 - self.beta1**step)
            bias_correction2_sqrt = (1 - self.beta2**step) ** 0.5
            m1, m2 = self.exp_avg[i], self.exp_avg_sq[i]
            m1.lerp_(g, 1 - self.beta1)
            m2.mul_(self.beta2).addcmul_(g, g, value=1 - self.beta2)
            denom = (m2.sqrt() / bias_correction2_sqrt).add_(self.eps)
            p.addcdiv_(m1, denom, value=-step_size)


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
        num_threads: torch intra-op threads during :meth:`fit` (restored afterwards); ``None``
            leaves torch's setting. Default 1: a fit is a few hundred small ops per
            iteration, and with several threads on a busy machine every parallel op waits for
            a free core (on the shared 2-core development VM, 2 threads made fits 6-50x
            slower, with the former GPyTorch objective as with this one).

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
        num_threads: int | None = 1,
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
        if num_threads is not None and (
            isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
        ):
            raise ConfigError(f"{name}: num_threads={num_threads!r} must be an int >= 1 or None")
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
        self.num_threads = num_threads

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
        old_threads = torch.get_num_threads()
        if self.num_threads is None or self.num_threads == old_threads:
            return self._fit(X64, Y64)
        torch.set_num_threads(self.num_threads)
        try:
            return self._fit(X64, Y64)
        finally:
            torch.set_num_threads(old_threads)

    def _fit(self, X64: Tensor, Y64: Tensor) -> SparseGP:
        """:meth:`fit` on validated float64 data."""
        N, d = X64.shape
        D = Y64.shape[1]
        x_shift, x_scale = _standardisation(X64, self.standardize)
        y_shift, y_scale = _standardisation(Y64, self.standardize)
        Xs = (X64 - x_shift) / x_scale
        Ys = (Y64 - y_shift) / y_scale
        Z0 = _init_inducing(Xs, self.num_inducing, self.seed)
        if Z0.shape[0] < self.num_inducing:
            logger.debug(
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
                    stacklevel=3,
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
        """Maximise the evidence; returns the final loss (raises a fit failure on NaN).

        The objective is :class:`SparseGPMarginalLogLikelihood` (direct O(N m^2) evidence, the
        same value as GPyTorch's exact marginal likelihood of ``model``); Adam is
        :class:`_Adam` (``torch.optim.Adam``'s update, without its ``torch._dynamo`` import).
        """
        model.train()
        mll = SparseGPMarginalLogLikelihood(model.likelihood, model)
        train_x = model.train_inputs[0][0]  # (N, d): the same inputs for every output
        train_y = model.train_targets  # (D, N)
        params = [p for p in model.parameters() if p.requires_grad]

        def objective() -> Tensor:
            loss = -mll(train_x, train_y).sum()
            if not bool(torch.isfinite(loss)):
                raise _CholeskyFailure(f"non-finite negative evidence ({float(loss)})")
            return loss

        loss_value = float("nan")
        if self.iterations == 0:
            with torch.no_grad():
                loss_value = float(objective())
        elif self.optimizer == "adam":
            opt = _Adam(params, lr=self.lr)
            for _ in range(self.iterations):
                loss = objective()
                opt.step(torch.autograd.grad(loss, params, allow_unused=True))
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
