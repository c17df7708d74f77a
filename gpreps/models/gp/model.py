"""The :class:`SparseGP` facade: validated options, :meth:`SparseGP.fit`, prediction.

Fitting (float64): inputs and outputs are standardised, the pseudo inputs initialised by a
seeded k-means (:func:`_init_inducing`), and the hyperparameters and pseudo inputs of the
GPyTorch model (:mod:`~gpreps.models.gp.kernels`) maximise the evidence
(:class:`~gpreps.models.gp.evidence.SparseGPMarginalLogLikelihood`) with ``torch.optim.Adam``
(or L-BFGS); a failed Cholesky refits with a x10 jitter up to ``max_jitter``. The fit ends
with the closed-form :class:`~gpreps.models.gp.cache.PredictiveCache` that
:meth:`SparseGP.predict` / :meth:`SparseGP.sample` (and the rollout, through
:func:`~gpreps.models.gp.cache.cached_predict`) use. Symbols: :mod:`gpreps.models.gp`.
"""

from __future__ import annotations

import copy
import logging
import math
import warnings
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import gpytorch
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from linear_operator.utils.errors import NanError, NotPSDError
from torch import Tensor

from gpreps.errors import ConfigError, ModelFitError, NonFiniteError, ShapeError
from gpreps.models.gp.cache import (
    PredictiveCache,
    PredictWorkspace,
    cached_predict,
    sample_predictive,
)
from gpreps.models.gp.evidence import SparseGPMarginalLogLikelihood
from gpreps.models.gp.kernels import (
    FITCKernel,
    VFEKernel,
    _add_jitter,
    _cholesky,
    _CholeskyFailure,
    _rbf,
    _SparseGPModel,
)
from gpreps.runtime import torch_threads

__all__ = ["GPFactory", "JitterWarning", "NonFiniteDataError", "SparseGP", "gp_factory"]

log = logging.getLogger(__name__)

_APPROXIMATIONS = ("fitc", "vfe")
_OPTIMIZERS = ("adam", "lbfgs")


class NonFiniteDataError(NonFiniteError):
    """Training data contain NaN or inf (names the node and the count; a ValueError)."""


class JitterWarning(RuntimeWarning):
    """A Cholesky factorisation failed and the fit is retried with a larger jitter."""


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

    Not ``scipy.cluster.vq.kmeans2(minit="++")``: that draws its seeds with NumPy's generator
    from all rows (duplicates weighted), so its centres, and every seeded fit, would differ.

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


_FIT_FAILURES = (_CholeskyFailure, NotPSDError, NanError, torch.linalg.LinAlgError)


class SparseGP:
    """Independent-output sparse GP regression ``x: (d,) -> y: (D,)`` (:mod:`gpreps.models.gp`).

    Args:
        num_inducing: pseudo inputs ``m`` per kernel (>= 1; capped at the number of unique
            training inputs).
        approximation: ``"fitc"`` (FITC/SPGP) or ``"vfe"`` (SGPR/Titsias).
        ard: one lengthscale per input dimension (True) or one per kernel (False).
        shared_kernel: one kernel, one set of pseudo inputs and one (standardised) noise
            variance for all outputs; each output keeps its own mean constant, ``alpha`` and
            standardisation (see :mod:`gpreps.models.gp`).
        standardise: standardise inputs and outputs per dimension before fitting (None, the
            default: True).
        standardize: the same option in its former (US) spelling, accepted for configs and
            code written with it (None: not given; given with a different ``standardise``: a
            ConfigError).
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
            a free core, so more threads can make a fit much slower (measured:
            docs/design/hockey.md, "Measurements moved from the code").
        tol: stop the optimisation early once the loss fell by less than ``tol`` (relative)
            over the last 10 iterations (Adam; L-BFGS: its ``tolerance_change``); 0 (the
            default): always run every iteration.
        warm_iterations: iterations of a warm-started fit (``fit(X, Y, init=...)``).
        warm_lr: Adam's step size in a warm-started fit (None: ``lr``). Adam's first steps
            are about ``lr`` in every parameter whatever the gradient, so a fit that starts
            near the optimum is best continued with a smaller step.

    Attributes (after :meth:`fit`):
        cache: the :class:`PredictiveCache` (float64, on the training data's device).
        jitter_used: the jitter the successful fit used.
        final_loss: negative evidence per data point, summed over outputs.
        iterations_run: optimiser iterations the fit ran (fewer than asked where ``tol``
            stopped it).
        warm_started: the fit started from ``init``'s hyper-parameters and pseudo inputs.
    """

    def __init__(
        self,
        *,
        num_inducing: int = 50,
        approximation: str = "fitc",
        ard: bool = True,
        shared_kernel: bool = False,
        standardise: bool | None = None,
        standardize: bool | None = None,
        iterations: int = 200,
        lr: float = 0.05,
        jitter: float = 1e-6,
        max_jitter: float = 1e-1,
        optimizer: str = "adam",
        seed: int = 0,
        name: str = "gp",
        num_threads: int | None = 1,
        tol: float = 0.0,
        warm_iterations: int = 30,
        warm_lr: float | None = None,
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ConfigError(f"name={name!r} must be a non-empty string")
        self.name = name
        if standardize is not None:  # the former spelling of the argument
            if standardise is not None and standardise != standardize:
                raise ConfigError(
                    f"{name}: standardise={standardise!r} and standardize={standardize!r} "
                    "contradict each other (standardize is its former spelling: give one)"
                )
            standardise = standardize
        if standardise is None:
            standardise = True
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
            ("standardise", standardise),
        ):
            if not isinstance(value, bool):
                raise ConfigError(f"{name}: {key}={value!r} must be a bool")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"{name}: seed={seed!r} must be an int")
        if num_threads is not None and (
            isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
        ):
            raise ConfigError(f"{name}: num_threads={num_threads!r} must be an int >= 1 or None")
        if not isinstance(tol, (int, float)) or not math.isfinite(tol) or not 0 <= tol < 1:
            raise ConfigError(f"{name}: tol={tol!r} must be a number in [0, 1)")
        if (
            isinstance(warm_iterations, bool)
            or not isinstance(warm_iterations, int)
            or warm_iterations < 0
        ):
            raise ConfigError(f"{name}: warm_iterations={warm_iterations!r} must be an int >= 0")
        if warm_lr is not None and (
            not isinstance(warm_lr, (int, float)) or not math.isfinite(warm_lr) or warm_lr <= 0
        ):
            raise ConfigError(f"{name}: warm_lr={warm_lr!r} must be a finite number > 0 or None")
        self.num_inducing = num_inducing
        self.approximation = approximation
        self.ard = ard
        self.shared_kernel = shared_kernel
        self.standardise = standardise
        self.iterations = iterations
        self.lr = float(lr)
        self.jitter = float(jitter)
        self.max_jitter = float(max_jitter)
        self.optimizer = optimizer
        self.seed = seed
        self.num_threads = num_threads
        self.tol = float(tol)
        self.warm_iterations = warm_iterations
        self.warm_lr = float(warm_lr) if warm_lr is not None else self.lr

        self.cache: PredictiveCache | None = None
        self.jitter_used: float | None = None
        self.final_loss: float | None = None
        self.iterations_run: int | None = None
        self.warm_started: bool = False
        self._model: _SparseGPModel | None = None
        self._casts: dict[tuple[torch.dtype, torch.device], PredictiveCache] = {}
        self._model_casts: dict[torch.dtype, _SparseGPModel] = {}

    # ------------------------------------------------------------------ properties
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

    def fit(self, X: Tensor, Y: Tensor, init: SparseGP | PredictiveCache | None = None) -> SparseGP:
        """Fit hyperparameters and pseudo inputs by evidence maximisation, then build the cache.

        Args:
            X: (N, d) inputs (raw units, any float dtype; fitted in float64 on X's device).
            Y: (N, D) outputs.
            init: a warm start: a fitted GP (or its cache) of the same shape (d, D, kernels,
                pseudo inputs); its hyper-parameters, pseudo inputs and mean constants,
                converted to raw units and into this data's standardisation, start the
                optimisation, which runs ``warm_iterations`` iterations at ``warm_lr``. An
                ``init`` that does not fit (other dimensions, or another number of pseudo inputs,
                as while the data have fewer unique inputs than ``num_inducing``) is ignored:
                the fit starts from scratch (``warm_started`` says which).

        Returns:
            self.

        Raises:
            ShapeError: malformed X / Y.
            NonFiniteDataError: NaN or inf in X or Y (a ``ValueError``, names the count).
            ModelFitError: no jitter up to ``max_jitter`` gave a stable fit (names the node).
        """
        X64, Y64 = self._validate_data(X, Y)
        if isinstance(init, SparseGP):
            init = init.cache
        if init is not None and not isinstance(init, PredictiveCache):
            raise ConfigError(
                f"{self.name}: init is a {type(init).__name__}, expected a fitted SparseGP or a "
                "PredictiveCache"
            )
        with torch_threads(self.num_threads):
            return self._fit(X64, Y64, init)

    def _warm_start(
        self, init: PredictiveCache, m: int, d: int, D: int, standardisation
    ) -> dict[str, Tensor] | None:
        """``init``'s parameters in this fit's standardised units (``Z``, ``ls``, ``sf2``,
        ``sn2`` shaped for :meth:`_build_model`, ``c (D,)``), or None where its shape differs
        from this fit's (input/output dims, kernels, ``m`` pseudo inputs)."""
        K = 1 if self.shared_kernel else D
        if (init.input_dim, init.output_dim, init.num_kernels, init.num_inducing) != (d, D, K, m):
            return None
        x_shift, x_scale, y_shift, y_scale = standardisation
        c = init.to(dtype=torch.float64, device=x_shift.device)
        ell_raw = c.lengthscale * c.x_scale  # (K, d)
        Z_raw = c.Zs * c.lengthscale.unsqueeze(1) * c.x_scale + c.x_shift  # (K, m, d)
        Z = (Z_raw - x_shift) / x_scale
        ell = ell_raw / x_scale
        if not self.ard:
            ell = ell.mean(-1, keepdim=True)
        if self.shared_kernel:  # one scale for outputs of different raw scales: keep it as is
            sf2, sn2 = c.outputscale[:1], c.noise[:1]
        else:
            ratio = (c.y_scale / y_scale).square()
            sf2, sn2 = c.outputscale * ratio, c.noise * ratio
        start = {
            "Z": Z[0] if self.shared_kernel else Z,
            "ls": ell.reshape(K, 1, -1) if not self.shared_kernel else ell.reshape(1, -1),
            "sf2": sf2,
            "sn2": sn2,
            "c": (c.y_shift - y_shift) / y_scale,  # the cache's y_shift is c in raw units
        }
        if not all(bool(torch.isfinite(t).all()) for t in start.values()):
            return None
        return start

    def _fit(self, X64: Tensor, Y64: Tensor, init: PredictiveCache | None = None) -> SparseGP:
        """:meth:`fit` on validated float64 data."""
        N, d = X64.shape
        D = Y64.shape[1]
        x_shift, x_scale = _standardisation(X64, self.standardise)
        y_shift, y_scale = _standardisation(Y64, self.standardise)
        Xs = (X64 - x_shift) / x_scale
        Ys = (Y64 - y_shift) / y_scale
        Z0 = _init_inducing(Xs, self.num_inducing, self.seed)
        start = None
        if init is not None:
            std = (x_shift, x_scale, y_shift, y_scale)
            start = self._warm_start(init, Z0.shape[0], d, D, std)
            if start is None:
                log.debug(
                    "%s: the warm start does not fit this data; fitting from scratch", self.name
                )
        if Z0.shape[0] < self.num_inducing:
            log.debug(
                "%s: %d unique training inputs, using m=%d pseudo inputs instead of %d",
                self.name,
                Z0.shape[0],
                Z0.shape[0],
                self.num_inducing,
            )

        jitter = self.jitter
        while True:
            try:
                model = self._build_model(Xs, Ys, Z0, jitter, start)
                if start is None:
                    loss, its = self._train(model, self.iterations, self.lr)
                else:
                    loss, its = self._train(model, self.warm_iterations, self.warm_lr)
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
        self.iterations_run = its
        self.warm_started = start is not None
        self._casts = {}
        self._model_casts = {}
        log.debug(
            "%s: fitted (%s), loss %.4g, jitter %.1e", self.name, self.approximation, loss, jitter
        )
        return self

    def _build_model(
        self, Xs: Tensor, Ys: Tensor, Z0: Tensor, jitter: float, start: dict | None = None
    ) -> _SparseGPModel:
        """The batched GPyTorch model, initialised deterministically (float64): from the
        data, or from ``start`` (:meth:`_warm_start`)."""
        N, d = Xs.shape
        D = Ys.shape[1]
        kb = torch.Size() if self.shared_kernel else torch.Size([D])
        noise_b = torch.Size() if self.shared_kernel else torch.Size([D])
        y_var = Ys.var(0, unbiased=False).clamp(min=1e-3) if N > 1 else Ys.new_ones(D)
        sf2_0 = y_var.mean() if self.shared_kernel else y_var
        x_spread = Xs.std(0, unbiased=False) if N > 1 else Xs.new_ones(d)
        x_spread = torch.where(x_spread > 1e-12, x_spread, torch.ones_like(x_spread))
        ls0 = math.sqrt(d) * (x_spread if self.ard else x_spread.mean().reshape(1))

        noise_floor = 1e-6 * float(sf2_0.min())
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=noise_b,
            noise_constraint=gpytorch.constraints.GreaterThan(noise_floor),
        ).to(Xs)
        rbf = RBFKernel(ard_num_dims=d if self.ard else None, batch_shape=kb).to(Xs)
        base = ScaleKernel(rbf, batch_shape=kb).to(Xs)
        if start is None:
            rbf.lengthscale = ls0.expand(*kb, 1, ls0.shape[-1]).clone()
            base.outputscale = sf2_0.reshape(kb).clone()
            likelihood.noise = (0.05 * sf2_0).reshape(*noise_b, 1).clone()
            Z = Z0.clone() if self.shared_kernel else Z0.expand(D, *Z0.shape).clone()
        else:
            rbf.lengthscale = start["ls"].reshape(*kb, 1, -1).clamp(min=1e-4).clone()
            base.outputscale = start["sf2"].reshape(kb).clamp(min=1e-6).clone()
            likelihood.noise = start["sn2"].reshape(*noise_b, 1).clamp(min=2 * noise_floor)
            Z = start["Z"].clone()
        kernel_cls = FITCKernel if self.approximation == "fitc" else VFEKernel
        covar = kernel_cls(base, Z, likelihood, jitter=jitter).to(Xs)
        mean = gpytorch.means.ConstantMean(batch_shape=torch.Size([D])).to(Xs)
        with torch.no_grad():
            mean.constant.copy_(Ys.mean(0) if start is None else start["c"])
        train_x = Xs.expand(D, N, d).contiguous()
        train_y = Ys.T.contiguous()
        return _SparseGPModel(train_x, train_y, likelihood, mean, covar)

    def _train(self, model: _SparseGPModel, iterations: int, lr: float) -> tuple[float, int]:
        """Maximise the evidence for at most ``iterations`` iterations (Adam at step ``lr``);
        returns the final loss and the iterations run (raises a fit failure on NaN).

        The objective is :class:`SparseGPMarginalLogLikelihood` (direct O(N m^2) evidence, the
        same value as GPyTorch's exact marginal likelihood of ``model``). Adam is
        ``torch.optim.Adam`` with ``foreach=False`` (the per-tensor update on every device;
        on CPU it is the default); its first construction in a process imports
        ``torch._dynamo``, about 1 s once.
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
        run = 0
        window = 10
        if iterations == 0:
            with torch.no_grad():
                loss_value = float(objective())
        elif self.optimizer == "adam":
            opt = torch.optim.Adam(params, lr=lr, foreach=False)
            history: list[float] = []
            for _ in range(iterations):
                opt.zero_grad(set_to_none=True)
                loss = objective()
                loss.backward()
                opt.step()
                loss_value = float(loss.detach())
                history.append(loss_value)
                run += 1
                if self.tol > 0 and len(history) > window:
                    before = history[-1 - window]
                    if before - loss_value <= self.tol * max(abs(before), 1.0):
                        break
            with torch.no_grad():  # the loss at the final parameters (after the last step)
                loss_value = float(objective())
        else:
            opt = torch.optim.LBFGS(
                params,
                lr=1.0,
                max_iter=iterations,
                line_search_fn="strong_wolfe",
                **({"tolerance_change": self.tol} if self.tol > 0 else {}),
            )
            run = iterations

            def closure() -> Tensor:
                opt.zero_grad(set_to_none=True)
                loss = objective()
                loss.backward()
                return loss

            loss_value = float(opt.step(closure).detach())
            run = int(opt.state[opt._params[0]].get("n_iter", iterations))
        for p in params:
            if not bool(torch.isfinite(p).all()):
                raise _CholeskyFailure("non-finite hyperparameters after optimisation")
        return loss_value, run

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


#: what a node fits with: ``factory(name=...)`` returns a new, unfitted GP
GPFactory = Callable[..., SparseGP]


def gp_factory(gp: GPFactory | Mapping[str, Any] | None, name: str) -> GPFactory:
    """The GP factory of a node or source, checked by building one GP now (before any episode).

    Args:
        gp: a callable ``gp(name=...)`` returning an unfitted GP with SparseGP's interface
            (``fit(X, Y)`` returns it, then ``cache``, a :class:`PredictiveCache`, and
            ``predict``), e.g. a subclass of SparseGP, as Hydra makes it of
            ``{_target_: gpreps.models.gp.SparseGP, _partial_: true, num_inducing: 40, ...}``;
            or a plain mapping of :class:`SparseGP` options (no ``_target_``: Python code, and
            run configs saved before the GP was injected); or None (SparseGP's defaults).
        name: the ``name`` of the GP built now (it starts the errors; a node passes its own).

    Returns:
        The factory (``functools.partial(SparseGP, **gp)`` for a mapping).

    Raises:
        ConfigError: bad options (the GP's own message), an unknown option, or ``gp`` neither
            a factory nor a mapping (e.g. a YAML ``_target_`` without ``_partial_: true``
            gives a GP instead of a factory).
    """
    if gp is None:
        factory: GPFactory = SparseGP
    elif isinstance(gp, Mapping):
        if "_target_" in gp:
            raise ConfigError(
                f"{name}: gp has a _target_ but was not instantiated; pass the config through "
                "hydra.utils.instantiate, or give a plain dict of SparseGP options"
            )
        factory = partial(SparseGP, **gp)
    elif callable(gp):
        factory = gp
    else:
        raise ConfigError(
            f"{name}: gp is a {type(gp).__name__}, not a GP factory; in YAML write "
            "{_target_: gpreps.models.gp.SparseGP, _partial_: true, ...}"
        )
    try:
        probe = factory(name=name)
    except TypeError as e:  # an unknown option
        raise ConfigError(f"{name}: gp: {e}") from e
    if not callable(getattr(probe, "fit", None)):
        raise ConfigError(f"{name}: gp builds a {type(probe).__name__}, which has no fit(X, Y)")
    return factory
