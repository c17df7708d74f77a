"""Kernels of :class:`~gpreps.models.gp.SparseGP`: the RBF Gram matrices and GPyTorch's FITC / VFE.

* :func:`_rbf`, :func:`_add_jitter`, :func:`_cholesky`: the squared-exponential kernel on
  lengthscale-scaled inputs, the relative jitter on ``K_uu`` and a strict Cholesky (raises
  :class:`_CholeskyFailure` instead of silently adding jitter), used by the evidence and the
  cache factorisation.
* The GPyTorch model :meth:`SparseGP.fit` builds (the reference for prediction and the tests):

  * ``approximation="fitc"`` (FITC / SPGP): the training prior is
    ``Q_ff + diag(K_ff - Q_ff)``; GPyTorch has no FITC model, so :class:`FITCKernel` supplies
    it as a kernel (train-train covariance ``Q_ff + diag(K_ff - Q_ff)``, cross covariance
    ``Q_*f``, test variance ``k**``) inside an ``ExactGP`` with a ``GaussianLikelihood``:
    GPyTorch's exact marginal likelihood of that model is the FITC evidence and its
    predictive is the FITC predictive.
  * ``approximation="vfe"`` (VFE / SGPR, Titsias 2009): GPyTorch's ``InducingPointKernel`` (its
    collapsed bound, trace term included). :class:`VFEKernel` fixes its *predictive* to
    Titsias's (the one GPflow and GPy compute): training prior ``Q_ff``, exact test variances
    ``k**``. GPyTorch's own ``sgpr_diagonal_correction`` gives either the FITC training prior
    (on; GPyTorch issue #1715) or ``Q**`` test variances (off, GPyTorch 1.15).

Both kernel classes add ``jitter * mean(diag K_uu)`` to ``K_uu`` (and the cache and the
training objective use the same matrix) and raise on a failed Cholesky, so that
:meth:`SparseGP.fit` can escalate the jitter itself (x10 steps up to ``max_jitter``). Symbols:
:mod:`gpreps.models.gp`.
"""

from __future__ import annotations

import copy
import math

import gpytorch
import torch
from gpytorch.kernels import InducingPointKernel
from gpytorch.mlls import InducingPointKernelAddedLossTerm
from linear_operator import to_dense
from linear_operator.operators import (
    DiagLinearOperator,
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
    MatmulLinearOperator,
)
from torch import Tensor

__all__ = ["FITCKernel", "VFEKernel"]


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
