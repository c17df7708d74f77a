r"""PILCO's sample source (Deisenroth & Rasmussen, ICML 2011): the fitted dynamics GP.

``algorithm=pilco`` (``conf/algorithm/pilco.yaml``) pairs :class:`PilcoDynamics` with the
learner :class:`gpreps.learners.pilco.PILCO`, which optimises the controller through the
:class:`PilcoModel` this source fits.

:class:`PilcoDynamics` fits an exact GP with SE-ARD kernels
(:class:`gpreps.models.moment_matching.SEGP`) to the task's ``dynamics`` node data,
``(x_t, u_t) -> x_{t+1} - x_t``, at most ``max_points`` of them (a subset-of-data GP, since the
moment matching costs ``O(E^2 N^2)`` per step: a uniform random subset of all transitions by
default; the most recent ones let the random policy's data drop out and PILCO oscillated
between balancing and falling), each output's signal-to-noise ratio bounded softly by
``max_snr`` where set (:meth:`SEGP.fit <gpreps.models.moment_matching.SEGP.fit>`). It hands
the fitted model to the learner as ``SampleSet.model``; it draws no ``(s, omega, R)`` samples.

:class:`PilcoModel` predicts the state distribution over the task's horizon by moment matching,
from the start Gaussian ``N(start_mean, start_cov)``. One step:

.. math::

    v = K x + k, \quad u = u_{max} \sin(v / u_{max}) \;\text{(the task's ``sin``
    saturation; ``none`` skips it)}, \\
    p(x, u) \approx N(\mu, \Sigma) \text{ (exact moments of the squashing)}, \quad
    \Delta \approx N(M, \Sigma_\Delta + \mathrm{diag}(sn2)), \\
    x' = x + \Delta: \quad m' = m + M, \quad
    S' = S + \Sigma_\Delta + \mathrm{diag}(sn2) + C + C^T, \quad
    C = \mathrm{Cov}[x, \Delta] = (\Sigma V)_{1..D,:}.

What the task provides (``PendulumTask``, checked by :func:`check_task`): ``context_dim == 0``,
``state_dim``, ``action_dim``, ``steps``, ``start_mean``, ``start_cov``, ``Q``,
``gains(omega) -> (K, k)``, ``saturation``, ``torque_limit``, ``fall_cost`` and the node
``dynamics``.

Shapes: ``D`` state, ``U`` action, ``T`` steps, ``W`` omega, ``N`` GP training points.
"""

from __future__ import annotations

import math
import time

import torch

from gpreps.data import stack_outcomes
from gpreps.errors import ConfigError, NonFiniteError, check_positive
from gpreps.interfaces import SampleSet, SampleSource
from gpreps.models.moment_matching import (
    SEGP,
    expected_quadratic_cost,
    expected_saturating_cost,
    gaussian_sin,
    linear_gaussian,
)

__all__ = ["SUBSETS", "TASK_ATTRIBUTES", "PilcoDynamics", "PilcoModel", "check_task"]

#: which transitions the GP keeps when there are more than ``max_points``: a uniform random
#: subset of all (``random``), the most recent (``recent``), or the last episode's (at most half
#: of ``max_points``) with a uniform random subset of all the others (``last_and_random``: the
#: controller that ran last is predicted from its own data)
SUBSETS = ("random", "recent", "last_and_random")

#: what PILCO needs of a task besides the Task contract
TASK_ATTRIBUTES = (
    "state_dim",
    "action_dim",
    "steps",
    "start_mean",
    "start_cov",
    "Q",
    "gains",
    "saturation",
    "torque_limit",
    "fall_cost",
)


def check_task(task) -> None:
    """Raise ConfigError unless PILCO can serve ``task`` (see the module docstring)."""
    name = type(task).__name__
    if task.context_dim != 0:
        raise ConfigError(
            f"algorithm pilco is single-context: it optimises one controller for one start "
            f"distribution, but task {name} has {task.context_dim} context dimensions "
            f"{task.context_names}; use gpreps or reps for contextual tasks"
        )
    missing = [a for a in TASK_ATTRIBUTES if not hasattr(task, a)]
    if missing or "dynamics" not in getattr(task, "model_nodes", ()):
        raise ConfigError(
            f"algorithm pilco needs a state-feedback task with a 'dynamics' node and "
            f"{list(TASK_ATTRIBUTES)}; task {name} lacks {missing or ['the dynamics node']}"
        )
    if task.saturation not in ("sin", "none"):
        raise ConfigError(
            f"algorithm pilco predicts the saturation 'sin' or 'none' exactly, not "
            f"task.saturation={task.saturation!r}"
        )


class PilcoModel:
    """A fitted dynamics GP and the task it predicts: what :class:`PILCO` optimises through."""

    def __init__(self, gp: SEGP, task, last_cost: float | None = None) -> None:
        self.gp, self.task = gp, task
        #: the task's cost (minus the reward) of the last real episode the model learned from:
        #: what the controller that ran it really cost
        self.last_cost = last_cost

    def predict(self, omega: torch.Tensor, steps: int | None = None):
        """Moment-matching prediction of the state Gaussians under the controller ``omega``
        ``(W,)``: means ``(T+1, D)``, covariances ``(T+1, D, D)`` (start first)."""
        task, gp = self.task, self.gp
        D = task.state_dim
        K, k = task.gains(omega.to(torch.float64))
        u_max = task.torque_limit.to(torch.float64)
        sn2 = torch.diag(gp.sn2)
        m, S = task.start_mean.to(torch.float64), task.start_cov.to(torch.float64)
        means, covs = [m], [S]
        for _ in range(task.steps if steps is None else steps):
            mj, Sj = linear_gaussian(m, S, K, k)  # the joint of (x, v = K x + k)
            if task.saturation == "sin":
                mv, Sv, Cxv = mj[D:], Sj[D:, D:], Sj[:D, D:]
                mu, Su, C = gaussian_sin(mv / u_max, Sv / torch.outer(u_max, u_max), u_max)
                # Cov[x, u] = Cov[x, v / u_max] C, C = (S_v')^-1 Cov[v', u]
                Cxu = (Cxv / u_max) @ C
                mj = torch.cat([m, mu])
                Sj = torch.cat([torch.cat([S, Cxu], 1), torch.cat([Cxu.T, Su], 1)], 0)
            M, Sd, V = gp.moment_match(mj, Sj)
            C = (Sj @ V)[:D]  # Cov[x, Delta] (D, D)
            m = m + M
            S = S + Sd + sn2 + C + C.T
            S = 0.5 * (S + S.T)
            if bool((S.diagonal() < 0).any()):  # the approximation broke down (a wild omega)
                raise NonFiniteError(
                    f"predicted state covariance has negative variances: {S.diagonal().tolist()}"
                )
            means.append(m)
            covs.append(S)
        return torch.stack(means), torch.stack(covs)

    def expected_cost(self, omega: torch.Tensor, cost: str = "quadratic") -> torch.Tensor:
        """``J(omega) = sum_{t=1..T} E[c(x_t)]`` (a scalar, differentiable in omega):
        ``quadratic`` ``c = x^T Q x``; ``saturating`` ``c = fall_cost (1 - exp(-x^T Q x /
        fall_cost))``, the task's cost near upright and its fall cost far away."""
        means, covs = self.predict(omega)
        Q = self.task.Q.to(means)
        if cost == "saturating":
            return expected_saturating_cost(means[1:], covs[1:], Q, self.task.fall_cost).sum()
        return expected_quadratic_cost(means[1:], covs[1:], Q).sum()


class PilcoDynamics(SampleSource):
    """Fits PILCO's dynamics GP to at most ``max_points`` transitions (``subset``, one of
    :data:`SUBSETS`) and hands it over as ``SampleSet.model``
    (see the module docstring)."""

    def __init__(
        self,
        max_points: int = 200,
        iterations: int = 100,
        subset: str = "random",
        max_snr: float | None = None,
    ):
        check_positive("algorithm.source.max_points", max_points)
        check_positive("algorithm.source.iterations", iterations)
        if subset not in SUBSETS:
            raise ConfigError(f"algorithm.source.subset={subset!r}: use one of {list(SUBSETS)}")
        if max_snr is not None and not (math.isfinite(float(max_snr)) and float(max_snr) > 1):
            raise ConfigError(
                f"algorithm.source.max_snr={max_snr!r}: it must be a number > 1 (or null)"
            )
        self.max_points, self.iterations, self.subset = int(max_points), int(iterations), subset
        self.max_snr = None if max_snr is None else float(max_snr)

    def check(self, task) -> None:
        check_task(task)

    def draw(self, episodes, policy, task, generator) -> SampleSet:
        t0 = time.perf_counter()
        outcome = stack_outcomes(episodes)
        contexts = torch.stack([e.context for e in episodes])
        omegas = torch.stack([e.omega for e in episodes])
        X, Y = task.node_data("dynamics", contexts, omegas, outcome)
        if X.shape[0] > self.max_points:
            if self.subset == "random":  # a uniform subset of every transition so far
                keep = torch.randperm(X.shape[0], generator=generator)[: self.max_points]
                keep = keep.sort().values
            elif self.subset == "last_and_random":  # the last episode's, then uniform
                last = stack_outcomes(episodes[-1:])
                n = task.node_data("dynamics", contexts[-1:], omegas[-1:], last)[0].shape[0]
                n = min(n, self.max_points // 2)  # its last n rows (rows in episode order)
                rest = X.shape[0] - n
                pick = torch.randperm(rest, generator=generator)[: self.max_points - n]
                keep = torch.cat([pick.sort().values, torch.arange(rest, X.shape[0])])
            else:  # the most recent
                keep = torch.arange(X.shape[0] - self.max_points, X.shape[0])
            X, Y = X[keep], Y[keep]
        X, Y = X.to(torch.float64), Y.to(torch.float64)
        gp = SEGP.fit(
            X, Y - X[:, : task.state_dim], iterations=self.iterations, max_snr=self.max_snr
        )
        W = task.omega_dim
        return SampleSet(
            contexts=torch.zeros(0, 0, dtype=torch.float64),
            omegas=torch.zeros(0, W, dtype=torch.float64),
            returns=torch.zeros(0, dtype=torch.float64),
            info={"gp_points": float(X.shape[0]), "fit_s": time.perf_counter() - t0},
            model=PilcoModel(gp, task, last_cost=-float(episodes[-1].reward)),
        )
