"""Independent-output sparse GP forward models with a fast cached predictive.

A :class:`SparseGP` maps inputs ``x: (d,)`` to ``D`` outputs, each an independent GP with a
squared-exponential (RBF) ARD kernel and Gaussian noise, approximated with ``m`` pseudo
(inducing) inputs (paper Sec. "Learning the forward models": sparse GPs, Snelson & Ghahramani
2006). Hyperparameters and pseudo inputs of a GPyTorch model are fitted jointly by maximising
the evidence; prediction inside the rollout sampler uses a :class:`PredictiveCache` of plain
tensors and :func:`cached_predict`, a handful of batched matmuls.

Modules:

| module       | contents                                                                   |
| ------------ | -------------------------------------------------------------------------- |
| ``kernels``  | RBF Gram matrices, jitter, strict Cholesky; GPyTorch FITC / VFE kernels    |
| ``evidence`` | :class:`SparseGPMarginalLogLikelihood` (training objective and gradient)   |
| ``cache``    | :class:`PredictiveCache`, :func:`cached_predict`, :func:`sample_predictive`|
|              | :func:`cached_mean` (the mean alone) and :class:`PredictWorkspace`, plain  |
|              | torch: what the rollout uses                                               |
| ``model``    | :class:`SparseGP`: options, ``fit``, ``predict``, ``sample``, export        |

A forward-model node (:class:`gpreps.models.graph.GPNode`) and GP direct
(:class:`gpreps.sources.GPDirect`) get their GP from the YAML, ``gp: {_target_:
gpreps.models.gp.SparseGP, _partial_: true, ...}``, checked by :func:`gp_factory`.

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

``approximation="fitc"`` (FITC / SPGP) and ``"vfe"`` (SGPR, Titsias 2009) differ in the
training prior and in the evidence (see :mod:`~gpreps.models.gp.kernels`).

``shared_kernel=True`` shares the kernel hyperparameters (``ell``, ``sf2``), the pseudo inputs
*and* the noise variance ``sn2`` (all in standardised units) among outputs; each output keeps
its own constant mean ``c``, weights ``alpha`` and standardisation, hence its own raw-unit mean,
output variance and noise. The noise must be shared for ``Sigma``, and so ``Q``, to be common to
all outputs, which is what lets the fast path compute ``k*`` and ``k*^T Q k*`` once for all
outputs.

Warm starts: ``SparseGP.fit(X, Y, init=previous)`` starts the optimisation from a previous fit's
hyper-parameters, pseudo inputs and mean constants, converted to raw units and into the new
data's standardisation (exactly: with no iteration the raw-unit parameters are the previous
ones, ``tests/models/test_warm_start.py``), and runs ``warm_iterations`` Adam steps at
``warm_lr``; :class:`~gpreps.models.graph.GPNode` (``warm_start``, ``refit_every``,
``refit_tolerance``) decides when a node refits from scratch. What the predictive cache holds
depends on every hyper-parameter and pseudo input, so it is rebuilt after each fit (one
``O(N m^2)`` pass, about the cost of one optimiser iteration); nothing else carries over.

Units: with ``standardise=True`` inputs and outputs are shifted and scaled to zero mean and unit
variance per dimension (a constant dimension gets scale 1); the cache stores the shifts and
scales so :func:`cached_predict` takes and returns raw units. Fitting and the cache
factorisation are float64; the cache can be converted for rollouts (``cache.to(float32)``).
"""

from gpreps.models.gp.cache import (
    PredictiveCache,
    PredictWorkspace,
    cached_mean,
    cached_predict,
    sample_predictive,
)
from gpreps.models.gp.evidence import SparseGPMarginalLogLikelihood
from gpreps.models.gp.kernels import FITCKernel, VFEKernel
from gpreps.models.gp.model import (
    GPFactory,
    JitterWarning,
    NonFiniteDataError,
    SparseGP,
    gp_factory,
)

__all__ = [
    "FITCKernel",
    "GPFactory",
    "JitterWarning",
    "NonFiniteDataError",
    "PredictWorkspace",
    "PredictiveCache",
    "SparseGP",
    "SparseGPMarginalLogLikelihood",
    "VFEKernel",
    "cached_mean",
    "cached_predict",
    "gp_factory",
    "sample_predictive",
]
