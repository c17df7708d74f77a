"""The training objective of :class:`~gpreps.models.gp.SparseGP`: FITC / VFE log evidence.

:class:`SparseGPMarginalLogLikelihood` computes the value and its gradient directly, in
O(N m^2) with ``m x m`` Cholesky factors (Woodbury identity and determinant lemma), the data
processed in cache-sized chunks and a closed-form backward (:class:`_SparseLogEvidence`). It
equals GPyTorch's ``ExactMarginalLogLikelihood`` of the same model up to round-off (the tests
hold value and gradients to ``rtol 1e-8``); the GPyTorch model stays the reference.

Why not GPyTorch's own: not for the algebra. GPyTorch's ``LowRankRootAddedDiagLinearOperator``
(the training covariance of both models) already solves with the Woodbury identity and takes
the log determinant with the determinant lemma from an ``m x m`` Cholesky factor: O(N m^2), no
CG / Lanczos and no N x N matrix, whatever ``max_cholesky_size`` (the same time with it at 0 or
10^6). The gain is in how ``K_fu`` and the gradient are formed. GPyTorch builds
``K_fu: (D, N, m)`` through the RBF kernel's autograd graph (distances, exp, scale, then
``K_fu L_u^{-T}``), and its backward runs elementwise ops and batched matmuls on whole
``(D, N, m)`` arrays (12.8 MB each at the sizes below, beyond the cache; about 70% of its time
in a profile, most of it in the backward). Here ``K_fu`` is one GEMM of features plus an
``exp`` per cache-sized chunk of the data, recomputed chunk by chunk in a closed-form
backward, so no ``(D, N, m)`` array and no autograd graph over one exists.

How much faster, with the command that measures it (``python -m gpreps.bench.evidence``):
docs/results/speed.md, "The sparse GP's evidence".
"""

from __future__ import annotations

import math

import gpytorch
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from torch import Tensor

from gpreps.errors import ConfigError, ShapeError
from gpreps.models.gp.kernels import (
    FITCKernel,
    VFEKernel,
    _add_jitter,
    _cholesky,
    _rbf,
    _SparseGPModel,
)

__all__ = ["SparseGPMarginalLogLikelihood"]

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
    ``raw_constant``), but without GPyTorch's linear operators and kernel autograd graph (the
    same algebra, about 2.5x faster with its gradient: see the module docstring): ``m x m``
    Cholesky factors, batched over kernels. Per output, with ``r = y - c``,
    ``V = L_u^{-1} K_uf`` (``L_u L_u^T = K_uu``, jittered as in the kernel) and ``Lam`` as in
    the symbol table of :mod:`gpreps.models.gp`::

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
