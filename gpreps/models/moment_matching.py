r"""Exact GP moment matching for PILCO (Deisenroth & Rasmussen, ICML 2011), batched in torch.

The analytic core of PILCO: an exact full GP with independent squared-exponential (SE-ARD)
outputs, :class:`SEGP`, whose predictive distribution at a *Gaussian* input ``x ~ N(m, S)`` is
approximated by its first two moments in closed form (:meth:`SEGP.moment_match`), plus the
closed-form moments of the pieces a PILCO rollout chains with it: a squashing
``scale * sin(x)`` (:func:`gaussian_sin`), a linear controller (:func:`linear_gaussian`) and a
quadratic cost (:func:`expected_quadratic_cost`). Every function is float64, differentiable
w.r.t. its Gaussian's ``m`` and ``S`` (that is the policy gradient), and broadcasts over any
leading batch shape ``B...`` of input Gaussians (no Python loop over the batch, the outputs or
the training points).

Model
-----
Output ``a`` of the GP is ``f_a ~ GP(c_a, k_a)`` with

.. math::

    k_a(x, x') = sf2_a \exp(-\tfrac12 (x - x')^T \Lambda_a^{-1} (x - x')), \qquad
    \Lambda_a = \mathrm{diag}(ell_a^2),

observed with Gaussian noise of variance ``sn2_a``; the ``E`` outputs share the training
inputs ``X`` and are independent given ``x``. The prior mean ``c`` is a constant per output,
zero by default (PILCO's original; with targets that are state differences this predicts "no
change" far from the data) or the target mean (``SEGP.fit(..., prior_mean="data")``).

Units: the hyper-parameters are stored and used in *raw* units of ``X`` and ``Y``; nothing is
standardised at prediction time. :meth:`SEGP.fit` standardises internally, for the optimiser
only (inputs to zero mean and unit variance per dimension, targets divided by their root mean
square about ``c``; a constant column gets scale 1), and converts the optimum back
(``ell *= x_scale``, ``sf2 *= y_scale^2``, ``sn2 *= y_scale^2``). That is exact: the SE
kernel is shift invariant and the evidence of scaled data is the evidence of the raw data up to
a constant, so the fit is equivariant under a change of units.

Predictions at a Gaussian input (``nu_i = X_i - m``; Deisenroth 2010, Sec. 2.3.2)
--------------------------------------------------------------------------------

.. math::

    q_{ai} &= sf2_a |S\Lambda_a^{-1} + I|^{-1/2}
              \exp(-\tfrac12 \nu_i^T (S + \Lambda_a)^{-1} \nu_i), \qquad
    M_a = c_a + \beta_a^T q_a, \\
    V_{:,a} &= S^{-1}\mathrm{Cov}[x, f_a] = (S + \Lambda_a)^{-1} \textstyle\sum_i
              \beta_{ai} q_{ai} \nu_i, \\
    Q_{ab,ij} &= \frac{k_a(X_i, m) k_b(X_j, m)}{\sqrt{|R_{ab}|}}
              \exp(\tfrac12 z_{ij}^T R_{ab}^{-1} S z_{ij}), \quad
              R_{ab} = S(\Lambda_a^{-1} + \Lambda_b^{-1}) + I, \quad
              z_{ij} = \Lambda_a^{-1}\nu_i + \Lambda_b^{-1}\nu_j, \\
    \Sigma_{ab} &= \beta_a^T Q_{ab} \beta_b - (M_a - c_a)(M_b - c_b)
              + \delta_{ab}\,(sf2_a - \mathrm{tr}((K_a + sn2_a I)^{-1} Q_{aa})).

``Sig`` is the covariance of the *latent* ``f(x)`` by the law of total variance,
``Cov[mu(x)] + diag(E[var(x)])``; no noise ``sn2`` is added (as in PILCO, which predicts the
latent). Add ``diag(sn2)`` for the law of a noisy observation.

Numerics: nothing inverts ``S`` (``S = 0`` is allowed: then ``M = mean(m)``, ``V`` is the
gradient of the predictive mean). With ``P = diag(p)`` a positive diagonal and
``A = P S P`` (SPD-plus-identity ``A + I``), the code uses
``|S P^2 + I| = |A + I|``, ``(S + P^{-2})^{-1} = P (A + I)^{-1} P`` and
``R^{-1} S = P^{-1} (A + I)^{-1} A P^{-1}`` with ``p = ell_a^{-1}`` resp.
``p = (ell_a^{-2} + ell_b^{-2})^{1/2}``, all through Cholesky factors of ``A + I`` (whose
eigenvalues are >= 1). Each ``Q_{ab,ij}`` is evaluated as one exponent in log space (as in
the GPflow PILCO), so no factor over- or underflows on its own. ``S`` is symmetrised,
``(S + S^T)/2``, before use.

Cost: one ``moment_match`` builds ``Q`` of shape ``(B..., E, E, N, N)``: ``8 B E^2 N^2``
bytes (e.g. ``B=1, E=4, N=400``: 20 MB).

Symbols
-------

=============  ==================  ======================================================
symbol         shape               meaning
=============  ==================  ======================================================
``N``          -                   training points
``D``          -                   GP input dimension
``E``          -                   GP outputs (independent, one kernel each)
``U``          -                   dimension of a squashed / controlled vector
``B...``       -                   any leading batch shape of input Gaussians
``X``, ``Y``   (N, D), (N, E)      training inputs, targets (raw units)
``log_ell``    (E, D)              log ARD lengthscales ``ell`` (raw input units)
``log_sf2``    (E,)                log signal variances ``sf2`` (raw target units^2)
``log_sn2``    (E,)                log noise variances ``sn2`` (raw target units^2)
``mean``       (E,)                constant prior mean ``c``
``L``          (E, N, N)           Cholesky factor of ``K_a + sn2_a I``
``iK``         (E, N, N)           ``(K_a + sn2_a I)^{-1}``
``beta``       (E, N)              ``(K_a + sn2_a I)^{-1} (y_a - c_a)``
``m``, ``S``   (B..., D), (B..., D, D)  input Gaussian ``x ~ N(m, S)``
``M``          (B..., E)           ``E[f(x)]``
``Sig``        (B..., E, E)        ``Cov[f(x)]`` (latent, no noise)
``V``          (B..., D, E)        ``S^{-1} Cov[x, f(x)]``, so ``Cov[x, f] = S V``
``C``          (B..., U, U)        ``S^{-1} Cov[x, y]`` of :func:`gaussian_sin`
``K``, ``k``   (B..., U, D), (B..., U)  linear controller ``u = K x + k``
``Q``          (B..., D, D)        cost weight of :func:`expected_quadratic_cost`
=============  ==================  ======================================================
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gpreps.errors import ConfigError, ModelFitError, ShapeError, check_finite

__all__ = ["SEGP", "expected_quadratic_cost", "gaussian_sin", "linear_gaussian"]

DTYPE = torch.float64


# --------------------------------------------------------------------------- validation
def _as64(name: str, value, device=None) -> Tensor:
    if not isinstance(value, Tensor):
        value = torch.as_tensor(value)
    if not (value.is_floating_point() or value.dtype in (torch.int32, torch.int64)):
        raise ShapeError(f"{name} has dtype {value.dtype}, expected a real floating tensor")
    return value.to(dtype=DTYPE, device=device)


def _fmt(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _check_gaussian(m: Tensor, S: Tensor, D: int | None = None) -> tuple[Tensor, Tensor]:
    """Check ``m (B..., D)`` and ``S (B..., D, D)``; return them (``S`` symmetrised)."""
    if m.ndim < 1:
        raise ShapeError(f"m has shape {tuple(m.shape)}, expected (B..., D)")
    d = m.shape[-1] if D is None else D
    if m.shape[-1] != d:
        raise ShapeError(f"m has shape {tuple(m.shape)}, expected (B..., {d})")
    want = (*m.shape[:-1], d, d)
    if tuple(S.shape) != want:
        raise ShapeError(
            f"S has shape {tuple(S.shape)}, expected {_fmt(want)} (m is {_fmt(m.shape)})"
        )
    check_finite("m", m)
    check_finite("S", S)
    return m, 0.5 * (S + S.transpose(-1, -2))


def _gaussian(m, S) -> tuple[Tensor, Tensor]:
    """``m``, ``S`` as float64 tensors on ``m``'s device, checked (:func:`_check_gaussian`)."""
    dev = m.device if isinstance(m, Tensor) else None
    m = _as64("m", m, dev)
    return _check_gaussian(m, _as64("S", S, m.device))


def _chol_logdet(L: Tensor) -> Tensor:
    return 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


# --------------------------------------------------------------------------- kernel algebra
def _se_gram(X: Tensor, Z: Tensor, ell: Tensor, sf2: Tensor) -> Tensor:
    """SE-ARD cross-covariances ``k_a(X_i, Z_j)``: X (N, D), Z (..., M, D) -> (..., E, N, M)."""
    Xs = X / ell[:, None, :]  # (E, N, D)
    Zs = Z.unsqueeze(-3) / ell[:, None, :]  # (..., E, M, D)
    sq = (
        (Xs * Xs).sum(-1)[..., :, None]
        + (Zs * Zs).sum(-1)[..., None, :]
        - 2.0 * Xs @ Zs.transpose(-1, -2)
    ).clamp_min(0.0)
    return sf2[:, None, None] * torch.exp(-0.5 * sq)


def _factorise(X, Y, mean, log_ell, log_sf2, log_sn2, name="log_sn2"):
    """Cholesky ``L (E, N, N)`` of ``K + sn2 I``, ``alpha (E, N)``; raises if not PD."""
    ell, sf2, sn2 = log_ell.exp(), log_sf2.exp(), log_sn2.exp()
    N = X.shape[0]
    K = _se_gram(X, X, ell, sf2)
    K = 0.5 * (K + K.transpose(-1, -2))
    K = K + sn2[:, None, None] * torch.eye(N, dtype=X.dtype, device=X.device)
    L, info = torch.linalg.cholesky_ex(K)
    if bool((info != 0).any()):
        raise ModelFitError(
            f"K + sn2 I is not positive definite for outputs {info.nonzero().flatten().tolist()}"
            f" ({name}={log_sn2.tolist()} too small for the data)"
        )
    r = (Y - mean).T.unsqueeze(-1)  # (E, N, 1)
    alpha = torch.cholesky_solve(r, L).squeeze(-1)
    return L, alpha


def _lml(X, Y, mean, log_ell, log_sf2, log_sn2) -> Tensor:
    """Exact log marginal likelihood per output, (E,)."""
    L, alpha = _factorise(X, Y, mean, log_ell, log_sf2, log_sn2)
    r = (Y - mean).T
    N = X.shape[0]
    return -0.5 * (r * alpha).sum(-1) - 0.5 * _chol_logdet(L) - 0.5 * N * math.log(2.0 * math.pi)


# --------------------------------------------------------------------------- the GP
class SEGP:
    """Exact GP, ``E`` independent SE-ARD outputs on shared inputs, with PILCO moment matching.

    ``SEGP(X, Y, log_ell, log_sf2, log_sn2, mean=None)`` holds fixed hyper-parameters (raw
    units, see the module docstring) and precomputes the factorisation; :meth:`fit` fits them
    by maximising the exact evidence. Everything stored is detached: predictions are
    differentiable w.r.t. their inputs (``x``, ``m``, ``S``) only.

    Attributes: ``X (N, D)``, ``Y (N, E)``, ``log_ell (E, D)``, ``log_sf2 (E,)``,
    ``log_sn2 (E,)``, ``mean (E,)``, ``ell``, ``sf2``, ``sn2`` (their exponentials),
    ``L (E, N, N)`` Cholesky of ``K + sn2 I``, ``iK (E, N, N)`` its inverse,
    ``beta (E, N) = iK (y - c)``.
    """

    def __init__(self, X, Y, log_ell, log_sf2, log_sn2, mean=None):
        X = _as64("X", X)
        dev = X.device
        Y = _as64("Y", Y, dev)
        if X.ndim != 2 or X.shape[0] < 1 or X.shape[1] < 1:
            raise ShapeError(f"X has shape {tuple(X.shape)}, expected (N, D)")
        N, D = X.shape
        if Y.ndim != 2 or Y.shape[0] != N or Y.shape[1] < 1:
            raise ShapeError(
                f"Y has shape {tuple(Y.shape)}, expected ({N}, E) (X is {_fmt(X.shape)})"
            )
        E = Y.shape[1]
        check_finite("X", X)
        check_finite("Y", Y)
        log_ell = _as64("log_ell", log_ell, dev)
        log_sf2 = _as64("log_sf2", log_sf2, dev)
        log_sn2 = _as64("log_sn2", log_sn2, dev)
        mean = torch.zeros(E, dtype=DTYPE, device=dev) if mean is None else _as64("mean", mean, dev)
        for name, t, shape in (
            ("log_ell", log_ell, (E, D)),
            ("log_sf2", log_sf2, (E,)),
            ("log_sn2", log_sn2, (E,)),
            ("mean", mean, (E,)),
        ):
            if tuple(t.shape) != shape:
                raise ShapeError(f"{name} has shape {tuple(t.shape)}, expected {_fmt(shape)}")
            check_finite(name, t)
        self.X, self.Y = X.detach(), Y.detach()
        self.log_ell, self.log_sf2 = log_ell.detach(), log_sf2.detach()
        self.log_sn2, self.mean = log_sn2.detach(), mean.detach()
        with torch.no_grad():
            self.L, self.beta = _factorise(
                self.X, self.Y, self.mean, self.log_ell, self.log_sf2, self.log_sn2
            )
            self.iK = torch.cholesky_inverse(self.L)

    # -- sizes and natural parameters
    @property
    def N(self) -> int:
        return self.X.shape[0]

    @property
    def D(self) -> int:
        return self.X.shape[1]

    @property
    def E(self) -> int:
        return self.Y.shape[1]

    @property
    def ell(self) -> Tensor:
        return self.log_ell.exp()

    @property
    def sf2(self) -> Tensor:
        return self.log_sf2.exp()

    @property
    def sn2(self) -> Tensor:
        return self.log_sn2.exp()

    def log_marginal_likelihood(self) -> Tensor:
        """Exact log evidence of each output at the held hyper-parameters, ``(E,)``."""
        with torch.no_grad():
            r = (self.Y - self.mean).T
            return (
                -0.5 * (r * self.beta).sum(-1)
                - 0.5 * _chol_logdet(self.L)
                - 0.5 * self.N * math.log(2.0 * math.pi)
            )

    # -- fitting
    @staticmethod
    def _standardisation(X: Tensor, Y: Tensor, prior_mean: str):
        if prior_mean == "zero":
            mean = torch.zeros(Y.shape[1], dtype=DTYPE, device=Y.device)
        elif prior_mean == "data":
            mean = Y.mean(0)
        else:
            raise ConfigError(f"prior_mean={prior_mean!r} is out of range: 'zero' or 'data'")
        x_shift = X.mean(0)
        x_scale = X.std(0, unbiased=False) if X.shape[0] > 1 else torch.ones_like(x_shift)
        x_scale = torch.where(x_scale > 0, x_scale, torch.ones_like(x_scale))
        y_scale = ((Y - mean) ** 2).mean(0).sqrt()
        y_scale = torch.where(y_scale > 0, y_scale, torch.ones_like(y_scale))
        return mean, x_shift, x_scale, y_scale

    @classmethod
    def initial_hyperparameters(cls, X, Y, prior_mean: str = "zero"):
        """The starting point of :meth:`fit` in raw units: ``(log_ell, log_sf2, log_sn2, mean)``.

        ``ell_a = std(X)`` per input dimension, ``sf2_a`` = the mean square of ``y_a - c_a``
        (its variance for ``prior_mean="data"``), ``sn2_a = sf2_a / 100``.
        """
        gp_x = _as64("X", X)
        gp_y = _as64("Y", Y, gp_x.device)
        cls._check_data(gp_x, gp_y)
        mean, _, x_scale, y_scale = cls._standardisation(gp_x, gp_y, prior_mean)
        E = gp_y.shape[1]
        log_ell = x_scale.log().expand(E, -1).clone()
        log_sf2 = 2.0 * y_scale.log()
        log_sn2 = log_sf2 + math.log(0.01)
        return log_ell, log_sf2, log_sn2, mean

    @staticmethod
    def _check_data(X: Tensor, Y: Tensor) -> None:
        if X.ndim != 2 or X.shape[0] < 1 or X.shape[1] < 1:
            raise ShapeError(f"X has shape {tuple(X.shape)}, expected (N, D)")
        if Y.ndim != 2 or Y.shape[0] != X.shape[0] or Y.shape[1] < 1:
            raise ShapeError(
                f"Y has shape {tuple(Y.shape)}, expected ({X.shape[0]}, E) (X is {_fmt(X.shape)})"
            )
        check_finite("X", X)
        check_finite("Y", Y)

    @classmethod
    def fit(
        cls,
        X,
        Y,
        iterations: int = 100,
        *,
        prior_mean: str = "zero",
        noise_floor: float = 1e-6,
        max_snr: float | None = None,
        init: tuple | None = None,
    ) -> SEGP:
        """Fit all outputs at once by maximising ``sum_a log p(y_a | X)`` with L-BFGS.

        ``X (N, D)``, ``Y (N, E)`` in raw units; ``iterations``: L-BFGS iterations (strong
        Wolfe line search). ``prior_mean``: ``"zero"`` (PILCO) or ``"data"`` (the target mean,
        fixed). The noise variance is kept ``>= noise_floor * y_scale_a^2`` (``y_scale^2``: the
        mean square of ``y_a - c_a``) so the Cholesky of ``K + sn2 I`` cannot fail.
        ``max_snr``: a soft bound on each output's signal-to-noise ratio ``sf_a / sn_a`` (the
        penalty ``sum_a (log(sf_a / sn_a) / log(max_snr))^30`` added to the negative evidence,
        as in the PILCO reference code's hyper-parameter curb): the evidence of near noise-free
        data (a simulator) drives ``sn2`` to the floor, ``K + sn2 I`` towards singular and
        ``beta`` to large alternating weights, and the moment matching's ``E[g g^T] - M M^T``
        then cancels to round-off (negative predicted variances); None: no bound. ``init``:
        raw-unit ``(log_ell, log_sf2, log_sn2)`` to start from instead of
        :meth:`initial_hyperparameters`. Returns the fitted :class:`SEGP` (detached).
        """
        X = _as64("X", X)
        Y = _as64("Y", Y, X.device)
        cls._check_data(X, Y)
        if int(iterations) < 0:
            raise ConfigError(f"iterations={iterations!r} is out of range: it must be >= 0")
        if not noise_floor > 0:
            raise ConfigError(f"noise_floor={noise_floor!r} is out of range: it must be > 0")
        if max_snr is not None and not (math.isfinite(max_snr) and max_snr > 1):
            raise ConfigError(f"max_snr={max_snr!r} is out of range: it must be > 1 (or None)")
        mean, x_shift, x_scale, y_scale = cls._standardisation(X, Y, prior_mean)
        Xs = (X - x_shift) / x_scale
        Ys = (Y - mean) / y_scale
        N, D = X.shape
        E = Y.shape[1]
        zero = torch.zeros(E, dtype=DTYPE, device=X.device)
        if init is None:
            l0 = torch.zeros(E, D, dtype=DTYPE, device=X.device)
            f0 = zero.clone()
            n0 = zero + math.log(0.01)
        else:
            if len(init) != 3:
                raise ShapeError(
                    f"init has {len(init)} entries, expected (log_ell, log_sf2, log_sn2)"
                )
            l0 = _as64("init log_ell", init[0], X.device)
            f0 = _as64("init log_sf2", init[1], X.device)
            n0 = _as64("init log_sn2", init[2], X.device)
            for name, t, shape in (
                ("log_ell", l0, (E, D)),
                ("log_sf2", f0, (E,)),
                ("log_sn2", n0, (E,)),
            ):
                if tuple(t.shape) != shape:
                    raise ShapeError(
                        f"init {name} has shape {tuple(t.shape)}, expected {_fmt(shape)}"
                    )
                check_finite(f"init {name}", t)
            l0 = l0 - x_scale.log()
            f0 = f0 - 2.0 * y_scale.log()
            n0 = n0 - 2.0 * y_scale.log()
        # sn2 = floor + exp(theta): the bound is built into the parameterisation
        n0 = torch.log((n0.exp() - noise_floor).clamp_min(noise_floor))
        log_ell = l0.clone().requires_grad_(True)
        log_sf2 = f0.clone().requires_grad_(True)
        theta = n0.clone().requires_grad_(True)
        params = [log_ell, log_sf2, theta]

        def objective():
            log_sn2 = torch.log(noise_floor + theta.exp())
            loss = -_lml(Xs, Ys, zero, log_ell, log_sf2, log_sn2).sum()
            if max_snr is not None:  # log(sf / sn) = (log sf2 - log sn2) / 2
                loss = loss + ((0.5 * (log_sf2 - log_sn2) / math.log(max_snr)) ** 30).sum()
            return loss / N

        best = {"loss": math.inf, "values": [p.detach().clone() for p in params]}

        def closure():
            opt.zero_grad()
            try:
                loss = objective()
            except ModelFitError:
                return torch.tensor(math.inf, dtype=DTYPE)
            if torch.isfinite(loss) and float(loss.detach()) < best["loss"]:
                best["loss"] = float(loss.detach())
                best["values"] = [p.detach().clone() for p in params]
            loss.backward()
            return loss

        if iterations > 0:
            opt = torch.optim.LBFGS(
                params,
                lr=1.0,
                max_iter=int(iterations),
                max_eval=int(iterations * 1.25) + 1,
                tolerance_grad=1e-9,
                tolerance_change=1e-12,
                history_size=20,
                line_search_fn="strong_wolfe",
            )
            opt.step(closure)
            with torch.no_grad():  # the last iterate may be a failed line-search point
                try:
                    final = float(objective())
                except ModelFitError:
                    final = math.inf
                if not (math.isfinite(final) and final <= best["loss"]):
                    for p, v in zip(params, best["values"]):
                        p.copy_(v)
        with torch.no_grad():
            log_ell_raw = log_ell.detach() + x_scale.log()
            log_sf2_raw = log_sf2.detach() + 2.0 * y_scale.log()
            log_sn2_raw = torch.log(noise_floor + theta.detach().exp()) + 2.0 * y_scale.log()
        return cls(X, Y, log_ell_raw, log_sf2_raw, log_sn2_raw, mean)

    # -- prediction at deterministic inputs
    def predict(self, x: Tensor, *, noise: bool = False) -> tuple[Tensor, Tensor]:
        """Predictive mean and variance of the latent ``f`` at ``x (B..., D)``: ``(B..., E)`` each.

        ``noise=True`` adds ``sn2`` (the law of a new observation). Differentiable w.r.t. ``x``.
        """
        x = _as64("x", x, self.X.device)
        if x.ndim < 1 or x.shape[-1] != self.D:
            raise ShapeError(f"x has shape {tuple(x.shape)}, expected (B..., {self.D})")
        check_finite("x", x)
        batch = x.shape[:-1]
        xf = x.reshape(-1, self.D)  # (B, D)
        Ks = _se_gram(self.X, xf, self.ell, self.sf2)  # (E, N, B)
        mu = (self.beta.unsqueeze(-1) * Ks).sum(-2).T + self.mean  # (B, E)
        v = torch.linalg.solve_triangular(self.L, Ks, upper=False)  # (E, N, B)
        var = (self.sf2[:, None] - (v * v).sum(-2)).T.clamp_min(0.0)
        if noise:
            var = var + self.sn2
        return mu.reshape(*batch, self.E), var.reshape(*batch, self.E)

    # -- prediction at Gaussian inputs
    def moment_match(self, m: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments of ``f(x)`` for ``x ~ N(m, S)``: ``m (B..., D)``, ``S (B..., D, D)``.

        Returns ``M (B..., E)`` = ``E[f(x)]``, ``Sig (B..., E, E)`` = ``Cov[f(x)]`` (latent:
        ``Cov[mu(x)] + diag(E[var(x)])``, no ``sn2``) and ``V (B..., D, E)`` =
        ``S^{-1} Cov[x, f(x)]``. Differentiable w.r.t. ``m`` and ``S`` (symmetrised first).
        """
        m = _as64("m", m, self.X.device)
        S = _as64("S", S, self.X.device)
        m, S = _check_gaussian(m, S, self.D)
        D, E, N = self.D, self.E, self.N
        batch = m.shape[:-1]
        m = m.reshape(-1, D)  # (B, D)
        S = S.reshape(-1, D, D)  # (B, D, D)
        eyeD = torch.eye(D, dtype=DTYPE, device=m.device)
        ell, sf2, beta = self.ell, self.sf2, self.beta
        iell = 1.0 / ell  # (E, D)

        nu = self.X.unsqueeze(0) - m.unsqueeze(1)  # (B, N, D)
        nus = nu.unsqueeze(1) * iell[None, :, None, :]  # (B, E, N, D)  Lambda_a^{-1/2} nu

        # ---- mean and input-output covariance: A_a = iell S iell
        A = iell[None, :, :, None] * S.unsqueeze(1) * iell[None, :, None, :]  # (B, E, D, D)
        La = torch.linalg.cholesky(A + eyeD)
        sol = torch.cholesky_solve(nus.transpose(-1, -2), La)  # (B, E, D, N)
        quad = (nus.transpose(-1, -2) * sol).sum(-2)  # (B, E, N)
        logq = self.log_sf2[None, :, None] - 0.5 * _chol_logdet(La)[..., None] - 0.5 * quad
        q = logq.exp()  # (B, E, N)
        bq = beta.unsqueeze(0) * q  # (B, E, N)
        M0 = bq.sum(-1)  # (B, E)   zero-mean part
        t = torch.einsum("ben,bend->bed", bq, nus)  # Lambda^{-1/2} sum_i b q nu_i
        V = iell * torch.cholesky_solve(t.unsqueeze(-1), La).squeeze(-1)  # (B, E, D)
        V = V.transpose(-1, -2)  # (B, D, E)

        # ---- output covariance over the P = E (E + 1) / 2 pairs a <= b (Q_ba = Q_ab^T);
        # p = (ell_a^-2 + ell_b^-2)^1/2
        ia, ib = torch.triu_indices(E, E, device=m.device)  # (P,)
        ia2 = iell**2  # (E, D)
        p = (ia2[ia] + ia2[ib]).sqrt()  # (P, D)
        Aab = p[None, :, :, None] * S[:, None] * p[None, :, None, :]  # (B, P, D, D)
        Lr = torch.linalg.cholesky(Aab + eyeD)
        Tab = torch.cholesky_solve(Aab, Lr)  # (A + I)^-1 A, symmetric
        Tab = 0.5 * (Tab + Tab.transpose(-1, -2))
        ua = nu[:, None] * (ia2[ia] / p)[None, :, None, :]  # (B, P, N, D): w = ua_i + ub_j
        ub = nu[:, None] * (ia2[ib] / p)[None, :, None, :]
        Tua = ua @ Tab  # (B, P, N, D)
        qa = (Tua * ua).sum(-1)  # (B, P, N)
        qb = ((ub @ Tab) * ub).sum(-1)
        ka = -0.5 * (nus * nus).sum(-1)  # (B, E, N)  log k_a(X_i, m) - log sf2_a
        la = self.log_sf2[ia][None, :, None] + ka[:, ia] + 0.5 * qa  # (B, P, N)
        lb = (
            self.log_sf2[ib][None, :, None]
            + ka[:, ib]
            + 0.5 * qb
            - 0.5 * _chol_logdet(Lr)[..., None]
        )
        # log Q_ab = la_i + lb_j + ua_i^T T ub_j, built in place on the (B, P, N, N) product
        logQ = torch.baddbmm(
            la.reshape(-1, N, 1) + lb.reshape(-1, 1, N),
            Tua.reshape(-1, N, D),
            ub.reshape(-1, N, D).transpose(-1, -2),
        )
        Q = logQ.exp_().reshape(-1, len(ia), N, N)  # (B, P, N, N)
        # E[g_a g_b] = beta_a^T Q_ab beta_b
        eff = ((Q @ beta[ib][None, :, :, None])[..., 0] * beta[ia][None]).sum(-1)  # (B, P)
        pair = torch.empty(E, E, dtype=torch.long, device=m.device)  # (a, b) -> its pair
        pair[ia, ib] = torch.arange(len(ia), device=m.device)
        pair[ib, ia] = pair[ia, ib]
        EFF = eff[:, pair]  # (B, E, E)
        # E[var_a(x)] = sf2_a - tr((K_a + sn2_a I)^-1 Q_aa)
        diag = (ia == ib).nonzero()[:, 0]  # the pairs (a, a), in the order a = 0..E-1
        evar = sf2 - (Q[:, diag] * self.iK[None]).sum((-1, -2))  # (B, E)
        Sig = EFF - M0.unsqueeze(-1) * M0.unsqueeze(-2) + torch.diag_embed(evar)
        Sig = 0.5 * (Sig + Sig.transpose(-1, -2))
        M = M0 + self.mean
        return (
            M.reshape(*batch, E),
            Sig.reshape(*batch, E, E),
            V.reshape(*batch, D, E),
        )


# --------------------------------------------------------------------------- other pieces
#: |S_ij| above which gaussian_sin's covariance uses exp(a +- S) - exp(a) rather than expm1
_EXPM1_SWITCH = 1.0


def gaussian_sin(m: Tensor, S: Tensor, scale=1.0) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``y = scale * sin(x)`` (elementwise) for ``x ~ N(m, S)``.

    ``m (B..., U)``, ``S (B..., U, U)``, ``scale`` scalar or ``(U,)``. Returns the mean
    ``(B..., U)``, the covariance ``(B..., U, U)`` and ``C (B..., U, U) = S^{-1} Cov[x, y]``
    (diagonal: ``diag(scale * exp(-S_ii / 2) cos m_i)``, by Stein's lemma; so
    ``Cov[x, y] = S C``). With ``e_i = exp(-S_ii / 2)`` the covariance is evaluated as
    ``scale_i scale_j e_i e_j [expm1(S_ij) cos(m_i - m_j) - expm1(-S_ij) cos(m_i + m_j)] / 2``,
    an exact rewriting of ``E[sin x_i sin x_j] - E[sin x_i] E[sin x_j]`` without cancellation
    for small ``S``.
    """
    m, S = _gaussian(m, S)
    U = m.shape[-1]
    scale = _as64("scale", scale, m.device)
    if scale.ndim == 0:
        scale = scale.expand(U)
    if tuple(scale.shape) != (U,):
        raise ShapeError(f"scale has shape {tuple(scale.shape)}, expected () or ({U},)")
    check_finite("scale", scale)
    d = torch.diagonal(S, dim1=-2, dim2=-1)  # (B..., U)
    e = torch.exp(-0.5 * d)
    mean = scale * e * torch.sin(m)
    mi, mj = m.unsqueeze(-1), m.unsqueeze(-2)
    # e_i e_j expm1(+-S_ij) = exp(a) expm1(+-S_ij), a = -(S_ii + S_jj) / 2 <= -|S_ij|: for
    # large variances as exp(a +- S_ij) - exp(a) (both <= 1), else in the expm1 form (exact for
    # small S). Both branches stay finite, so the gradient does too.
    a = -0.5 * (d.unsqueeze(-1) + d.unsqueeze(-2))

    def e2expm1(x: Tensor) -> Tensor:
        small = torch.exp(a) * torch.expm1(x.clamp(max=_EXPM1_SWITCH))
        large = torch.exp((a + x).clamp(max=0.0)) - torch.exp(a)
        return torch.where(x.abs() <= _EXPM1_SWITCH, small, large)

    cov = 0.5 * (e2expm1(S) * torch.cos(mi - mj) - e2expm1(-S) * torch.cos(mi + mj))
    cov = cov * (scale.unsqueeze(-1) * scale.unsqueeze(-2))
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    C = torch.diag_embed(scale * e * torch.cos(m))
    return mean, cov, C


def linear_gaussian(m: Tensor, S: Tensor, K: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
    """Joint Gaussian of ``(x, u)`` with ``u = K x + k`` and ``x ~ N(m, S)``.

    ``m (B..., D)``, ``S (B..., D, D)``, ``K (U, D)`` or ``(B..., U, D)``, ``k (U,)`` or
    ``(B..., U)``. Returns the joint mean ``(B..., D + U)`` = ``[m, K m + k]`` and covariance
    ``(B..., D + U, D + U)`` = ``[[S, S K^T], [K S, K S K^T]]``. (``S^{-1} Cov[x, u] = K^T``.)
    """
    m, S = _gaussian(m, S)
    D = m.shape[-1]
    K = _as64("K", K, m.device)
    k = _as64("k", k, m.device)
    if K.ndim < 2 or K.shape[-1] != D:
        raise ShapeError(f"K has shape {tuple(K.shape)}, expected (U, {D}) or (B..., U, {D})")
    U = K.shape[-2]
    if k.ndim < 1 or k.shape[-1] != U:
        raise ShapeError(f"k has shape {tuple(k.shape)}, expected ({U},) or (B..., {U})")
    check_finite("K", K)
    check_finite("k", k)
    mu = (K @ m.unsqueeze(-1)).squeeze(-1) + k  # (B..., U)
    SKt = S @ K.transpose(-1, -2)  # (B..., D, U)
    Suu = K @ SKt
    Suu = 0.5 * (Suu + Suu.transpose(-1, -2))
    batch = torch.broadcast_shapes(m.shape[:-1], mu.shape[:-1], SKt.shape[:-2])
    mean = torch.cat([m.expand(*batch, D), mu.expand(*batch, U)], -1)
    top = torch.cat([S.expand(*batch, D, D), SKt.expand(*batch, D, U)], -1)
    bottom = torch.cat([SKt.transpose(-1, -2).expand(*batch, U, D), Suu.expand(*batch, U, U)], -1)
    return mean, torch.cat([top, bottom], -2)


def expected_quadratic_cost(m: Tensor, S: Tensor, Q: Tensor) -> Tensor:
    """``E[x^T Q x] = m^T Q m + tr(Q S)`` for ``x ~ N(m, S)``: ``m (B..., D)``,
    ``S (B..., D, D)``, ``Q (D, D)`` or ``(B..., D, D)`` -> ``(B...,)``."""
    m, S = _gaussian(m, S)
    D = m.shape[-1]
    Q = _as64("Q", Q, m.device)
    if Q.ndim < 2 or Q.shape[-2:] != (D, D):
        raise ShapeError(f"Q has shape {tuple(Q.shape)}, expected ({D}, {D}) or (B..., {D}, {D})")
    check_finite("Q", Q)
    Qm = (Q @ m.unsqueeze(-1)).squeeze(-1)
    return (m * Qm).sum(-1) + (Q * S.transpose(-1, -2)).sum((-2, -1))


def expected_saturating_cost(m: Tensor, S: Tensor, Q: Tensor, ceiling: float) -> Tensor:
    """``E[c(x)]`` of the saturating cost ``c(x) = ceiling (1 - exp(-x^T Q x / ceiling))``
    (``~ x^T Q x`` near 0, ``ceiling`` far away: PILCO's saturating cost, Deisenroth 2010) for
    ``x ~ N(m, S)``. With ``W = 2 Q / ceiling``:

    .. math::

        E[\\exp(-\\tfrac12 x^T W x)] = |I + S W|^{-1/2}
            \\exp(-\\tfrac12 m^T W (I + S W)^{-1} m).

    ``m (B..., D)``, ``S (B..., D, D)``, ``Q (D, D)`` (symmetric PSD) -> ``(B...,)``.
    """
    m, S = _gaussian(m, S)
    D = m.shape[-1]
    Q = _as64("Q", Q, m.device)
    if tuple(Q.shape) != (D, D):
        raise ShapeError(f"Q has shape {tuple(Q.shape)}, expected ({D}, {D})")
    check_finite("Q", Q)
    if not float(ceiling) > 0:
        raise ConfigError(f"ceiling={ceiling!r} must be > 0")
    # W = R^T R (Q PSD: R from its eigendecomposition); |I + S W| = |I + R S R^T|, and
    # m^T W (I + S W)^-1 m = (R m)^T (I + R S R^T)^-1 (R m): symmetric, positive definite
    lam, U = torch.linalg.eigh(0.5 * (Q + Q.T) * (2.0 / float(ceiling)))
    R = (U * lam.clamp_min(0.0).sqrt()).T  # (D, D)
    B = torch.eye(D, dtype=DTYPE, device=m.device) + R @ S @ R.T
    L = torch.linalg.cholesky(B)
    z = torch.cholesky_solve((m @ R.T).unsqueeze(-1), L).squeeze(-1)
    quad = ((m @ R.T) * z).sum(-1)
    expected = torch.exp(-0.5 * _chol_logdet(L) - 0.5 * quad)
    return float(ceiling) * (1.0 - expected)
