r"""PILCO (Deisenroth & Rasmussen, ICML 2011): analytic policy search through a GP dynamics model.

The paper's Table 2 baseline, on a single-context state-feedback task (``task=pendulum``). Two
parts, wired like every algorithm (``conf/algorithm/pilco.yaml``):

``PilcoDynamics`` (the sample source)
    fits an exact GP with SE-ARD kernels (:class:`gpreps.models.moment_matching.SEGP`) to the
    task's ``dynamics`` node data, ``(x_t, u_t) -> x_{t+1} - x_t``, at most ``max_points`` of
    them (a subset-of-data GP, since the moment matching costs ``O(E^2 N^2)`` per step: a
    uniform random subset of all transitions by default; the most recent ones let the random
    policy's data drop out and PILCO oscillated between balancing and falling). It hands the
    fitted model to the learner as ``SampleSet.model``; it draws no ``(s, omega, R)`` samples.

``PILCO`` (the learner)
    predicts the state distribution over the task's horizon by moment matching, from the start
    Gaussian ``N(start_mean, start_cov)``, and minimises the expected cost
    ``J(omega) = sum_{t=1..T} E[c(x_t)]`` (``c`` saturating at the task's ``fall_cost``, or
    ``x^T Q x``) over the controller's parameters with L-BFGS
    (the gradient by autograd through the moment matching). One step of the prediction:

    .. math::

        v = K x + k, \quad u = u_{max} \sin(v / u_{max}) \;\text{(the task's ``sin``
        saturation; ``none`` skips it)}, \\
        p(x, u) \approx N(\mu, \Sigma) \text{ (exact moments of the squashing)}, \quad
        \Delta \approx N(M, \Sigma_\Delta + \mathrm{diag}(sn2)), \\
        x' = x + \Delta: \quad m' = m + M, \quad
        S' = S + \Sigma_\Delta + \mathrm{diag}(sn2) + C + C^T, \quad
        C = \mathrm{Cov}[x, \Delta] = (\Sigma V)_{1..D,:}.

    The policy's mean becomes the optimised omega; its covariance ``exploration_std^2 I``
    (PILCO's controller is deterministic).

What the task provides (``PendulumTask``): ``context_dim == 0``, ``state_dim``, ``action_dim``,
``steps``, ``start_mean``, ``start_cov``, ``Q``, ``gains(omega) -> (K, k)``, ``saturation``,
``torque_limit`` and the node ``dynamics``.

Shapes: ``D`` state, ``U`` action, ``T`` steps, ``W`` omega, ``N`` GP training points.
"""

from __future__ import annotations

import logging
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
from gpreps.policies.upper import LinearGaussianPolicy

log = logging.getLogger(__name__)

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

    def __init__(self, gp: SEGP, task) -> None:
        self.gp, self.task = gp, task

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
    """Fits PILCO's dynamics GP to the ``max_points`` most recent transitions (see module)."""

    def __init__(self, max_points: int = 200, iterations: int = 100, subset: str = "random"):
        check_positive("algorithm.source.max_points", max_points)
        check_positive("algorithm.source.iterations", iterations)
        if subset not in ("recent", "random"):
            raise ConfigError(f"algorithm.source.subset={subset!r}: use 'recent' or 'random'")
        self.max_points, self.iterations, self.subset = int(max_points), int(iterations), subset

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
            else:  # the most recent
                keep = torch.arange(X.shape[0] - self.max_points, X.shape[0])
            X, Y = X[keep], Y[keep]
        X, Y = X.to(torch.float64), Y.to(torch.float64)
        gp = SEGP.fit(X, Y - X[:, : task.state_dim], iterations=self.iterations)
        W = task.omega_dim
        return SampleSet(
            contexts=torch.zeros(0, 0, dtype=torch.float64),
            omegas=torch.zeros(0, W, dtype=torch.float64),
            returns=torch.zeros(0, dtype=torch.float64),
            info={"gp_points": float(X.shape[0]), "fit_s": time.perf_counter() - t0},
            model=PilcoModel(gp, task),
        )


class PILCO:
    """The PILCO policy update (see the module docstring).

    Args:
        iterations: L-BFGS iterations per update.
        cost: what the prediction is scored with: ``saturating`` (default; PILCO's saturating
            cost with the task's ``fall_cost`` as its ceiling: the quadratic cost alone made a
            spread of 0.4 rad cost 0.2 per step, so PILCO settled for controllers under which
            most start states fall) or ``quadratic`` (the task's ``x^T Q x``).
        exploration_std: the policy's std after an update (PILCO's controller is deterministic).
        max_gain_step: an update moves omega by at most this (L2 norm, in omega units): a guard
            against a step into a region the model has never seen.
    """

    def __init__(
        self,
        iterations: int = 50,
        exploration_std: float = 1e-3,
        max_gain_step: float = 1e4,
        cost: str = "saturating",
    ) -> None:
        if cost not in ("saturating", "quadratic"):
            raise ConfigError(
                f"algorithm.learner.cost={cost!r} is unknown: use 'saturating' or 'quadratic'"
            )
        self.cost = cost
        check_positive("algorithm.learner.iterations", iterations)
        check_positive("algorithm.learner.exploration_std", exploration_std)
        check_positive("algorithm.learner.max_gain_step", max_gain_step)
        self.iterations = int(iterations)
        self.exploration_std = float(exploration_std)
        self.max_gain_step = float(max_gain_step)

    def init_policy(self, initial: LinearGaussianPolicy) -> LinearGaussianPolicy:
        if initial.context_dim != 0:
            raise ConfigError(
                f"algorithm pilco is single-context (one controller for one start "
                f"distribution), but the task's policy has {initial.context_dim} context "
                "dimensions; use gpreps or reps for contextual tasks"
            )
        # L-BFGS works on z = (omega - start) / scale, scale the initial exploration std per
        # entry (gains in N m/rad and N m s/rad differ by orders of magnitude)
        self.scale = initial.Sigma.diagonal().sqrt().detach().to(torch.float64)
        return initial  # the random policy of the first episodes

    def update(self, policy, contexts, omegas, returns, model: PilcoModel | None = None):
        if model is None:
            raise ConfigError(
                "learner PILCO needs the dynamics model of source "
                "gpreps.learners.pilco.PilcoDynamics (algorithm=pilco)"
            )
        t0 = time.perf_counter()
        start = policy.a.detach().to(torch.float64).clone()
        scale = self.scale if hasattr(self, "scale") else torch.ones_like(start)
        z = torch.zeros_like(start, requires_grad=True)
        opt = torch.optim.LBFGS(
            [z], max_iter=self.iterations, line_search_fn="strong_wolfe", history_size=20
        )
        best = {"cost": float("inf"), "theta": start.clone()}
        evaluations = [0]

        def closure():
            opt.zero_grad()
            evaluations[0] += 1
            theta = start + scale * z
            try:
                cost = model.expected_cost(theta, self.cost)
            except (NonFiniteError, torch.linalg.LinAlgError):  # a step into a diverging
                cost = None  # prediction (the state covariance lost positive definiteness)
            if cost is None or not bool(torch.isfinite(cost)):
                z.grad = torch.zeros_like(z)
                return torch.tensor(float("inf"), dtype=torch.float64)
            if float(cost.detach()) < best["cost"]:
                best.update(cost=float(cost.detach()), theta=theta.detach().clone())
            cost.backward()
            return cost.detach()

        with torch.no_grad():
            try:
                initial_cost = float(model.expected_cost(start, self.cost))
            except (NonFiniteError, torch.linalg.LinAlgError):
                initial_cost = float("inf")
        opt.step(closure)
        if best["cost"] == float("inf") and bool(start.abs().sum() > 0):
            # the current controller's prediction already diverges: start over from zero gains
            start = torch.zeros_like(start)
            z.data.zero_()
            opt = torch.optim.LBFGS(
                [z], max_iter=self.iterations, line_search_fn="strong_wolfe", history_size=20
            )
            opt.step(closure)
        new = best["theta"]
        step = float((new - start).norm())
        if step > self.max_gain_step:
            new = start + (new - start) * (self.max_gain_step / step)
        W = policy.omega_dim
        policy._set(
            new.to(policy.a.dtype),
            torch.zeros(W, 0, dtype=policy.a.dtype),
            torch.eye(W, dtype=policy.a.dtype) * self.exploration_std**2,
        )
        return {
            "predicted_cost_before": initial_cost,
            "predicted_cost": best["cost"],
            "omega_step": step,
            "cost_evaluations": float(evaluations[0]),
            "opt_s": time.perf_counter() - t0,
        }

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state) -> None:
        pass
