"""The predictive cache of a fitted :class:`~gpreps.models.gp.SparseGP`, in plain torch.

What the rollout uses: a :class:`PredictiveCache` of plain tensors (no training data, no
GPyTorch object) and :func:`cached_predict` / :func:`sample_predictive`, a handful of batched
matmuls per step; this module imports only torch (and gpreps' errors). For a test input ``x*``
with ``k* = k(x*, Z): (m,)`` (symbols: :mod:`gpreps.models.gp`)::

    mean(x*) = c + k*^T alpha
    var(x*)  = k(x*, x*) - k*^T Q k* (+ sn2 with ``include_noise``)

Units: the cache stores the input and output standardisation, so :func:`cached_predict` takes
and returns raw units.

Dtypes: the cache :meth:`SparseGP.fit` builds is float64; :func:`cached_predict` runs in the
dtype and on the device of the cache it is given (``cache.to(dtype=torch.float32)`` for
rollouts). It uses the root ``R`` (``k*^T Q k* = ||R^T k*||^2``, a sum of squares) rather than
``Q`` itself: same cost, no cancellation among the large entries of ``Q`` in float32.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from functools import cached_property

import torch
from torch import Tensor

from gpreps.errors import ConfigError, ShapeError

__all__ = ["PredictWorkspace", "PredictiveCache", "cached_predict", "sample_predictive"]

_CACHE_FORMAT = 1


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
            "A": RA[..., self.num_inducing :].contiguous(),  # alpha's columns (mean only)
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


def _flat_inputs(cache: PredictiveCache, X: Tensor) -> tuple[Tensor, torch.Size]:
    """``X (B..., d)`` checked, flattened to ``(P, d)`` in the cache's dtype and device."""
    d = cache.input_dim
    if X.ndim < 1 or X.shape[-1] != d:
        raise ShapeError(f"X has shape {tuple(X.shape)}, expected (B..., {d})")
    return X.reshape(-1, d).to(dtype=cache.dtype, device=cache.device), X.shape[:-1]


def _kernel(cache: PredictiveCache, x: Tensor, ws: PredictWorkspace) -> Tensor:
    """``k(x, z): (K, n, m)`` for flat inputs ``x (n, d)``, in ``ws``'s buffers."""
    f, (n, d) = cache._fast, x.shape
    K, m = cache.num_kernels, cache.num_inducing
    xa = ws.get("sgp_xa", (K, n, d + 2), x)  # [x_l, |x_l|^2, 1]
    xl = torch.addcmul(f["b"], x.unsqueeze(0), f["w"], out=xa[..., :d])
    torch.linalg.vecdot(xl, xl, out=xa[..., d])
    xa[..., d + 1].fill_(1.0)
    kern = torch.bmm(xa, f["Za"], out=ws.get("sgp_kern", (K, n, m), x))  # log k(x, z)
    return kern.clamp_(max=f["logsf2"]).exp_()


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
    x, batch = _flat_inputs(cache, X)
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
        kern = _kernel(cache, x[start:stop], ws)  # (K, n, m): k(x, z)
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


def cached_mean(
    cache: PredictiveCache, X: Tensor, workspace: PredictWorkspace | None = None
) -> Tensor:
    """The predictive mean of :func:`cached_predict` alone, ``c + k*^T alpha`` (B..., D): its
    cost is linear in the pseudo inputs ``m``, where the variance's ``||R^T k*||^2`` is
    quadratic (a roll-out that propagates the mean needs no variance)."""
    x, batch = _flat_inputs(cache, X)
    K, D, f = cache.num_kernels, cache.output_dim, cache._fast
    ws = workspace if workspace is not None else PredictWorkspace()
    kern = _kernel(cache, x, ws)
    n = x.shape[0]
    ka = torch.bmm(kern, f["A"], out=ws.get("sgp_ka", (K, n, f["A"].shape[-1]), x))
    mean_s = ka[..., 0].T if K == D else ka[0, :, :D]
    mean = torch.addcmul(f["y_shift"], mean_s, f["y_scale"])
    return mean.reshape(*batch, D)


def sample_predictive(
    cache: PredictiveCache,
    X: Tensor,
    noise: Tensor,
    include_noise: bool = True,
    workspace: PredictWorkspace | None = None,
    scale: float = 1.0,
) -> Tensor:
    """``mean + scale * sqrt(var) * noise``: one draw of the (marginal) predictive per input
    (``scale`` < 1 a tempered draw; 0 the mean, by :func:`cached_mean`, no variance computed).

    Args:
        cache: a :class:`PredictiveCache`.
        X: (B..., d) raw inputs.
        noise: (B..., D) standard normal draws (drawn up front by the sampler).
        include_noise: sample a noisy observation (True) or the latent function value.
        workspace: see :func:`cached_predict`.
        scale: the factor on the predictive std (a node's ``sample_scale``), >= 0.

    Returns:
        (B..., D) samples in raw units.
    """
    want = (*X.shape[:-1], cache.output_dim)
    if tuple(noise.shape) != want:
        raise ShapeError(f"noise has shape {tuple(noise.shape)}, expected {want}")
    if scale == 0.0:
        return cached_mean(cache, X, workspace=workspace)
    if scale != 1.0:
        noise = noise * scale  # as GPNode did before: the same draws to the last bit
    mean, var = cached_predict(cache, X, include_noise=include_noise, workspace=workspace)
    return mean.addcmul_(var.sqrt_(), noise.to(dtype=mean.dtype, device=mean.device))
