r"""PILCO (Deisenroth & Rasmussen, ICML 2011): analytic policy search through a GP dynamics model.

The paper's Table 2 baseline, on a single-context state-feedback task (``task=pendulum``). Two
parts, wired like every algorithm (``conf/algorithm/pilco.yaml``): the sample source
:class:`gpreps.sources.pilco.PilcoDynamics` fits the dynamics GP and hands it over as
``SampleSet.model`` (a :class:`gpreps.sources.pilco.PilcoModel`, whose moment-matching
prediction that module describes); the learner :class:`PILCO` here optimises the controller
through it.

:class:`PILCO` minimises the expected cost ``J(omega) = sum_{t=1..T} E[c(x_t)]`` of the
predicted state distributions (``c`` saturating at the task's ``fall_cost``, or ``x^T Q x``)
over the controller's parameters with L-BFGS (the gradient by autograd through the moment
matching), started at the current controller. The policy's mean becomes the optimised omega;
its covariance ``exploration_std^2 I`` (PILCO's controller is deterministic).

Where the model cannot predict the start (the moment matching breaks down, e.g. negative
predicted variances under a high-gain controller): for the task's initial random policy the
optimisation starts over from zero gains; for a controller PILCO chose itself, which the real
system has just run, the update keeps it (``kept_unpredictable`` 1 in the stats) and the next
episode's data refit the model. Starting over from zero gains there sent a balancing
controller to an unrelated optimum that fell on the real system (docs/results/table2_pendulum.md).
Likewise, with ``keep_if_disputed`` = c set, where the controller PILCO chose last cost less
than c on its real episode and the refit model predicts it to cost more than that by over c (the
model contradicts what the real system has just shown), the update keeps it (``kept_disputed``
1): an optimum of such a model sent balancing controllers back to falling. A controller whose
episode cost c or more (it fell) is optimised as ever.
"""

from __future__ import annotations

import time

import torch

from gpreps.errors import ConfigError, NonFiniteError, check_positive
from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.sources.pilco import PilcoDynamics, PilcoModel

# PilcoDynamics is re-exported for old run directories only: those written before the source
# moved to gpreps.sources.pilco store ``_target_: gpreps.learners.pilco.PilcoDynamics`` in
# their .hydra/config.yaml, and this name keeps them loadable (a resume, gpreps-eval). New
# configs name gpreps.sources.pilco.PilcoDynamics.
__all__ = ["PILCO", "PilcoDynamics"]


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
        keep_if_disputed: keep PILCO's own last controller where its last real episode cost
            less than this and the refit model's predicted cost of it exceeds that by more than
            this (module docstring); None: never.
    """

    def __init__(
        self,
        iterations: int = 50,
        exploration_std: float = 1e-3,
        max_gain_step: float = 1e4,
        cost: str = "saturating",
        keep_if_disputed: float | None = None,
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
        if keep_if_disputed is not None:
            check_positive("algorithm.learner.keep_if_disputed", keep_if_disputed)
        self.keep_if_disputed = None if keep_if_disputed is None else float(keep_if_disputed)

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
        """Optimise ``policy``'s mean through ``model`` (the source's fitted dynamics GP,
        :class:`gpreps.sources.pilco.PilcoModel`); the samples are unused (the source draws
        none). ConfigError without a model."""
        if model is None:
            raise ConfigError(
                "learner PILCO needs the dynamics model of source "
                "gpreps.sources.pilco.PilcoDynamics (algorithm=pilco)"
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
        seconds = {"cost_forward_s": 0.0, "cost_backward_s": 0.0}  # the optimiser's split

        def closure():
            opt.zero_grad()
            evaluations[0] += 1
            theta = start + scale * z
            t = time.perf_counter()
            try:
                cost = model.expected_cost(theta, self.cost)
            except (NonFiniteError, torch.linalg.LinAlgError):  # a step into a diverging
                cost = None  # prediction (the state covariance lost positive definiteness)
            finally:
                seconds["cost_forward_s"] += time.perf_counter() - t
            if cost is None or not bool(torch.isfinite(cost)):
                z.grad = torch.zeros_like(z)
                return torch.tensor(float("inf"), dtype=torch.float64)
            if float(cost.detach()) < best["cost"]:
                best.update(cost=float(cost.detach()), theta=theta.detach().clone())
            t = time.perf_counter()
            cost.backward()
            seconds["cost_backward_s"] += time.perf_counter() - t
            return cost.detach()

        with torch.no_grad():
            try:
                initial_cost = float(model.expected_cost(start, self.cost))
            except (NonFiniteError, torch.linalg.LinAlgError):
                initial_cost = float("inf")
        if initial_cost == float("inf") and self._own(policy):
            # the refit model cannot predict the controller PILCO chose last (the moment
            # matching breaks down: negative variances), though the real system ran it: keep it
            # for this episode rather than start over from zero gains, whose optimum the real
            # system had not seen (module docstring)
            return self._stats(initial_cost, float("inf"), 0.0, evaluations, seconds, t0, 1.0)
        last = getattr(model, "last_cost", None)
        if (
            self.keep_if_disputed is not None
            and last is not None
            and self._own(policy)
            and last < self.keep_if_disputed
            and initial_cost > last + self.keep_if_disputed
        ):  # the refit model contradicts the good real episode the current controller just ran
            return self._stats(
                initial_cost, initial_cost, 0.0, evaluations, seconds, t0, 0.0, disputed=1.0
            )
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
            self._covariance(W, policy.a.dtype),
        )
        return self._stats(initial_cost, best["cost"], step, evaluations, seconds, t0, 0.0)

    def _covariance(self, W: int, dtype: torch.dtype) -> torch.Tensor:
        """The covariance of every policy this learner sets: ``exploration_std^2 I``."""
        return torch.eye(W, dtype=dtype) * self.exploration_std**2

    def _own(self, policy: LinearGaussianPolicy) -> bool:
        """Whether ``policy`` is one this learner set (:meth:`_covariance`), not the task's
        random initial policy."""
        own = self._covariance(policy.omega_dim, policy.Sigma.dtype)
        return bool(torch.equal(policy.Sigma.detach().cpu(), own))

    @staticmethod
    def _stats(before, after, step, evaluations, seconds, t0, kept, disputed=0.0) -> dict:
        return {
            "predicted_cost_before": before,
            "predicted_cost": after,
            "omega_step": step,
            "cost_evaluations": float(evaluations[0]),
            **seconds,
            "opt_s": time.perf_counter() - t0,
            "kept_unpredictable": kept,
            "kept_disputed": disputed,
        }

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state) -> None:
        pass
