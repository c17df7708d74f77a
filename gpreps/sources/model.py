"""Sampling-based long-term prediction: the artificial samples of GPREPS (paper Table 1, eq. 7).

For one update::

    fit the forward-model graph on the real episodes         (task.training_data: node_data)
    s_j ~ mu-hat(s),  omega_j ~ pi(omega | s_j)               j = 1..M
    tau_jl ~ p-hat(tau | s_j, omega_j)                        l = 1..L   (Task.rollout, batched)
    R_j = mean_l r(tau_jl, s_j)                               (Task.reward, batched)

All ``M x L`` particles are one tensor; outcome fields are ``(M, L, ...)`` (particle ``(j, l)`` is
trajectory ``l`` of sample ``j``; see docs/shapes.md). A trajectory whose predicted states go
non-finite is dropped from its sample's mean and counted (``dropped_trajectories``); a sample with
no finite trajectory gets a non-finite R, which the Trainer drops from the update.

Model quality: before refitting, each node of the previous fit predicts the node data of the
real episodes that arrived since (held out: that model never saw them); ``model_<node>_error``
in the update's info is the RMSE of its predictive mean, standardised per output dimension by
the std of the node's targets (:func:`standardised_error`), so ~0 is a perfect model and ~1 one
that knows no more than the targets' mean. GP direct reports ``model_reward_error`` likewise.
The same new episodes are also rolled out through the previous fit as a whole (their own contexts
and omegas, L trajectories each): ``model_reward_bias`` is the mean of
predicted minus true reward over them, ``model_<term>_bias`` the same for each of the task's
:meth:`reward_terms` (a cost: > 0 the model predicts more of it than the real system paid), and
``model_reward_pred`` / ``model_reward_true`` the two means themselves; over a run these say
whether the models predict the reward well enough to learn from
(``experiments/throwing_model_bias.py`` does the same for a finished run's grid).
The first update has none (nor the first after a resume, unless every node's last fit was
checkpointed: nodes with ``warm_start`` keep theirs in the run's checkpoint, so that a resumed
run's fits continue exactly as the uninterrupted run's).

Symbols: M = ``num_samples``, L = ``num_trajectories``, C context dim, W omega dim.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from typing import Any

import torch

from gpreps.data import stack_outcomes
from gpreps.errors import ConfigError, check_positive
from gpreps.interfaces import SampleSet, SampleSource
from gpreps.models.graph import ForwardModelGraph
from gpreps.tasks.base import ModelBasedTask

log = logging.getLogger(__name__)

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def standardised_error(
    predicted: torch.Tensor,
    target: torch.Tensor,
    scale: torch.Tensor,
    angle_dims=(),
) -> float:
    """sqrt(mean over rows and output dims of ((predicted - target) / scale)^2), ``(n, D)``
    against ``(n, D)`` with ``scale (D,)``; the angle dims' differences wrapped to (-pi, pi];
    dims whose scale is (numerically) zero, e.g. an output that is constant in the data, are
    left out (nothing to standardise by); all of them zero: the plain RMSE."""
    diff = (predicted - target).to(torch.float64)
    if len(angle_dims):
        idx = list(angle_dims)
        diff[:, idx] = torch.remainder(diff[:, idx] + torch.pi, 2 * torch.pi) - torch.pi
    scale = scale.to(torch.float64)
    keep = scale > 1e-9 * (1.0 + target.abs().to(torch.float64).amax(0))
    if not bool(keep.any()):
        return float(diff.pow(2).mean().sqrt())
    return float((diff[:, keep] / scale[keep]).pow(2).mean().sqrt())


def check_omegas_per_context(M: int, per_context) -> int:
    """``algorithm.source.omegas_per_context`` K: an int >= 1 that divides M."""
    check_positive("algorithm.source.omegas_per_context", per_context)
    if isinstance(per_context, bool) or int(per_context) != per_context or M % int(per_context):
        raise ConfigError(
            f"algorithm.source.omegas_per_context={per_context!r} must be an integer that "
            f"divides algorithm.source.num_samples (M)={M}"
        )
    return int(per_context)


def _sync(device: torch.device) -> None:
    """Wait for the device's queued work (timings on a GPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _dtype(name: str) -> torch.dtype:
    if name not in _DTYPES:
        raise ConfigError(f"dtype={name!r} is not one of {sorted(_DTYPES)}")
    return _DTYPES[name]


# -- context distributions mu-hat(s) ------------------------------------------------------
class TaskContexts:
    """mu-hat = the task's own context distribution (known for a simulated task)."""

    def fit(self, contexts: torch.Tensor, task) -> TaskContexts:
        self.task = task
        return self

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        return self.task.sample_contexts(n, generator)


class GaussianContexts:
    """mu-hat = a Gaussian fitted to the observed contexts (the paper's estimate)."""

    def __init__(self, jitter: float = 1e-6) -> None:
        self.jitter = jitter

    def fit(self, contexts: torch.Tensor, task) -> GaussianContexts:
        c = contexts.to(torch.float64)
        self.mean = c.mean(0)
        cov = torch.atleast_2d(torch.cov(c.T)) if c.shape[0] > 1 else torch.eye(c.shape[1])
        self.chol = torch.linalg.cholesky(cov + self.jitter * torch.eye(c.shape[1]))
        return self

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        z = torch.randn(n, self.mean.shape[0], generator=generator, dtype=torch.float64)
        return self.mean + z @ self.chol.T


def _finite_mean(x: torch.Tensor) -> torch.Tensor:
    """``(M,)``: the mean over dim 1 of ``x (M, L)``'s finite entries (the trajectories that did
    not diverge); nan where none is finite."""
    finite = torch.isfinite(x)
    n = finite.sum(1)
    mean = torch.where(finite, x, torch.zeros_like(x)).sum(1) / n
    return torch.where(n > 0, mean, torch.full_like(mean, float("nan")))


def _policy_samples(
    context_model, M: int, policy, generator, per_context: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(contexts (M, C), omegas (M, W))``: s_j ~ mu-hat, omega_j ~ pi(omega | s_j); with
    ``per_context`` K > 1, M / K contexts, each repeated K times (K omegas per context)."""
    contexts = context_model.sample(M // per_context, generator)
    if per_context > 1:
        contexts = contexts.repeat_interleave(per_context, 0)
    with torch.no_grad():
        return contexts, policy.sample(contexts, generator).to(torch.float64)


def episodes_training_data(task, episodes) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Every node's ``(X, Y)`` from stored ``episodes`` (``task.training_data`` on their
    contexts, omegas and stacked outcomes): what an update fits the graph on."""
    return task.training_data(
        torch.stack([e.context for e in episodes]),
        torch.stack([e.omega for e in episodes]),
        stack_outcomes(episodes),
    )


def held_out_errors(graph: ForwardModelGraph, task, episodes, data) -> dict[str, float]:
    """``model_<node>_error`` of the fitted ``graph`` on the node data of ``episodes`` (which
    it was not fitted on): the RMSE of each node's predictive mean of Y, standardised per output
    dim by the std over ``data`` (the node data it was fitted on) of what the node learns (the
    change, for a delta node); see :func:`standardised_error`."""
    held_out = episodes_training_data(task, episodes)
    graph = graph.to(dtype=torch.float64, device=torch.device("cpu"))
    out = {}
    with torch.no_grad():
        for name, (X, Y) in held_out.items():
            node = graph[name]
            X, Y = X.to(torch.float64), Y.to(torch.float64)
            finite = torch.isfinite(X).all(-1) & torch.isfinite(Y).all(-1)
            X, Y = X[finite], Y[finite]
            if X.shape[0] == 0:
                continue
            mean, _ = node.predict(X)  # of Y itself, also for a delta node
            # a delta node learns the change: standardise by the change's spread
            Xa, Ya = (t.to(torch.float64) for t in data[name])
            ok = torch.isfinite(Xa).all(-1) & torch.isfinite(Ya).all(-1)
            Xa, Ya = Xa[ok], Ya[ok]
            ref = Ya - node._base(Xa) if getattr(node, "delta", False) else Ya
            scale = ref.std(0) if ref.shape[0] > 1 else torch.zeros(ref.shape[-1])
            err = standardised_error(mean, Y, scale, getattr(node, "angle_dims", ()))
            out[f"model_{name}_error"] = err
    return out


class ModelRollouts(SampleSource):
    """GPREPS: artificial samples scored by trajectories sampled through the learned graph.

    Args:
        graph: the forward-model graph (from ``conf/model/<task>.yaml``).
        num_samples: M artificial (context, omega) samples per update.
        num_trajectories: L sampled trajectories per sample.
        context_model: mu-hat (``TaskContexts`` by default).
        dtype: roll-out precision (models are fitted in float64 and cast once).
        device: where the roll-out runs (``cuda`` where a GPU exists).
        omegas_per_context: K; the M samples are M / K contexts with K omegas each (1: every
            sample its own context, the paper's). K > 1 serves the learner's per-context value
            (``features: per_context``, `gpreps.learners.reps.solve_dual_per_context`).
    """

    def __init__(
        self,
        graph: ForwardModelGraph,
        num_samples: int = 500,
        num_trajectories: int = 20,
        context_model=None,
        dtype: str = "float32",
        device: str = "cpu",
        omegas_per_context: int = 1,
    ) -> None:
        check_positive("algorithm.source.num_samples (M)", num_samples)
        check_positive("algorithm.source.num_trajectories (L)", num_trajectories)
        self.graph = graph
        self.M, self.L = int(num_samples), int(num_trajectories)
        self.omegas_per_context = check_omegas_per_context(self.M, omegas_per_context)
        self.context_model = context_model if context_model is not None else TaskContexts()
        self.dtype = _dtype(dtype)
        self.device = torch.device(device)
        self._fitted_on: frozenset[int] | None = None  # episode indices of the last fit
        self.seconds: dict[str, float] = {}  # rollout_s, reward_s of the last expected_returns

    def state_dict(self) -> dict[str, Any]:
        """The graph's warm-start state (:meth:`ForwardModelGraph.state_dict`) and which
        episodes the last fit saw (the held-out model errors), checkpointed with the run."""
        fitted = sorted(self._fitted_on) if self._fitted_on is not None else None
        return {"graph": self.graph.state_dict(), "fitted_on": fitted}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not state:
            return
        self.graph.load_state_dict(state.get("graph", {}))
        fitted = state.get("fitted_on")
        # the held-out errors need the last fit's models: only where all were restored
        restored = all(getattr(n, "model", None) is not None for n in self.graph.nodes.values())
        if fitted is not None and restored:
            self._fitted_on = frozenset(int(i) for i in fitted)

    def check(self, task) -> None:
        if not isinstance(task, ModelBasedTask):
            raise ConfigError(
                f"algorithm gpreps needs a ModelBasedTask (model_nodes, node_data, rollout), but "
                f"task {type(task).__name__} is a model-free Task"
            )
        self.graph.check(task.model_nodes, f"task {type(task).__name__}'s rollout (model_nodes)")

    def reward_bias(self, task, episodes) -> dict[str, float]:
        """``model_reward_bias``, ``model_<term>_bias``, ``model_reward_pred`` and
        ``model_reward_true`` of the graph as last fitted on those ``episodes`` it was not
        fitted on (module docstring); empty before the first fit or without new episodes. Its
        trajectories' noise comes from a generator of its own, seeded by the new episodes'
        indices: the update's samples are the same with and without it."""
        if self._fitted_on is None:
            return {}
        new = [e for e in episodes if e.index not in self._fitted_on]
        if not new:
            return {}
        generator = torch.Generator().manual_seed(1_000_003 * (1 + max(e.index for e in new)))
        contexts = torch.stack([e.context for e in new]).to(torch.float64)
        omegas = torch.stack([e.omega for e in new]).to(torch.float64)
        true = stack_outcomes(new)
        graph = self.graph.to(dtype=self.dtype, device=self.device)
        with torch.no_grad():
            c = contexts.to(self.dtype).to(self.device)
            pred = task.rollout(graph, c, omegas.to(self.dtype).to(self.device), self.L, generator)
            pred = {k: v.to(torch.float64).cpu() for k, v in pred.items()}
            cl = contexts[:, None].expand(-1, self.L, -1)
            reward_pred = task.reward(pred, cl)
            reward_true = task.reward(true, contexts)
            terms_pred = task.reward_terms(pred, cl)
            terms_true = task.reward_terms(true, contexts)
        out = {}
        rp = _finite_mean(reward_pred)
        out["model_reward_pred"] = float(rp.mean())
        out["model_reward_true"] = float(reward_true.mean())
        out["model_reward_bias"] = float((rp - reward_true).mean())
        for name, value in terms_pred.items():
            out[f"model_{name}_bias"] = float((_finite_mean(value) - terms_true[name]).mean())
        return out

    def model_errors(self, task, episodes, data) -> dict[str, float]:
        """``model_<node>_error`` of the graph as last fitted, on the node data of those
        ``episodes`` it was not fitted on; ``data``: the node data of all ``episodes`` (the
        targets' std per output dim). Empty before the first fit or without new episodes."""
        if self._fitted_on is None:
            return {}
        new = [e for e in episodes if e.index not in self._fitted_on]
        if not new:
            return {}
        return held_out_errors(self.graph, task, new, data)

    def draw(self, episodes, policy, task, generator) -> SampleSet:
        t0 = time.perf_counter()
        data = episodes_training_data(task, episodes)
        t_data = time.perf_counter() - t0
        errors = self.model_errors(task, episodes, data)  # before the refit: held out
        errors.update(self.reward_bias(task, episodes))  # the same, through the whole graph
        t1 = time.perf_counter()
        self.graph.fit(data)
        self._fitted_on = frozenset(e.index for e in episodes)
        t0 = time.perf_counter()
        t_fit = t_data + t0 - t1
        self.context_model.fit(torch.stack([e.context for e in episodes]), task)
        samples = self.resample(policy, task, generator)
        samples.info.update(
            {
                "fit_s": t_fit,
                **{f"fit_{name}_s": s for name, s in self.graph.fit_seconds.items()},
                **self.graph.fit_info,
                "sample_s": time.perf_counter() - t0,  # contexts, omegas, rollout, reward
                **errors,
            }
        )
        return samples

    can_resample = True

    def resample(self, policy, task, generator) -> SampleSet:
        """M new samples of ``policy`` scored through the graph as last fitted."""
        contexts, omegas = _policy_samples(
            self.context_model, self.M, policy, generator, self.omegas_per_context
        )
        with torch.no_grad():
            returns, dropped = self.expected_returns(task, contexts, omegas, generator)
        info = {"samples": float(self.M), "dropped_trajectories": float(dropped), **self.seconds}
        return SampleSet(contexts, omegas, returns, info=info)

    def expected_returns(
        self, task, contexts: torch.Tensor, omegas: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, int]:
        """R_j = mean over L sampled trajectories of r(tau_jl, s_j): ``(M,)`` and #dropped."""
        graph = self.graph.to(dtype=self.dtype, device=self.device)
        c = contexts.to(self.dtype).to(self.device)
        w = omegas.to(self.dtype).to(self.device)
        t0 = time.perf_counter()
        outcome = task.rollout(graph, c, w, self.L, generator)
        _sync(self.device)
        t1 = time.perf_counter()
        r = task.reward(outcome, c[:, None].expand(-1, self.L, -1)).to(torch.float64).cpu()
        self.seconds = {"rollout_s": t1 - t0, "reward_s": time.perf_counter() - t1}
        finite = torch.isfinite(r)
        dropped = int((~finite).sum())
        if dropped:
            log.warning("dropped %d predicted trajectories with non-finite states", dropped)
        return _finite_mean(r), dropped


class GPDirect(SampleSource):
    """GP direct: one GP learns R(s, omega) from the real episodes; it scores M samples.

    Args:
        num_samples: M artificial samples per update.
        gp: the GP factory, ``gp(name="reward")`` a new unfitted GP, injected from the YAML
            (``{_target_: gpreps.models.gp.SparseGP, _partial_: true, ...}``); or a plain dict
            of :class:`gpreps.models.gp.SparseGP` options, or None (its defaults), as for
            :class:`gpreps.models.graph.GPNode`. Checked at construction (ConfigError).
        context_model: mu-hat (``TaskContexts`` by default).
        omegas_per_context: K omegas on each of M / K contexts, as for `ModelRollouts`.
    """

    def __init__(
        self,
        num_samples: int = 500,
        gp: Callable[..., Any] | Mapping | None = None,
        context_model=None,
        omegas_per_context: int = 1,
    ) -> None:
        from gpreps.models.gp import gp_factory

        check_positive("algorithm.source.num_samples (M)", num_samples)
        self.M = int(num_samples)
        self.omegas_per_context = check_omegas_per_context(self.M, omegas_per_context)
        self.gp_factory = gp_factory(gp, "reward")  # builds one GP: bad options fail now
        self.context_model = context_model if context_model is not None else TaskContexts()
        self._gp = None  # the last fit, and the episode indices it saw
        self._fitted_on: frozenset[int] = frozenset()

    def targets(self, episodes, task) -> torch.Tensor:
        """What the GP learns of each episode, ``(N, K)``: here the reward (K = 1)."""
        return torch.tensor([[e.reward] for e in episodes], dtype=torch.float64)

    def returns(self, predicted: torch.Tensor) -> torch.Tensor:
        """The predicted return ``(M,)`` from the GP's predictive mean ``(M, K)``."""
        return predicted[:, 0]

    def draw(self, episodes, policy, task, generator) -> SampleSet:
        X = torch.cat(
            [torch.stack([e.context for e in episodes]), torch.stack([e.omega for e in episodes])],
            -1,
        ).to(torch.float64)
        y = self.targets(episodes, task)
        info = {"samples": float(self.M)}
        new = torch.tensor([e.index not in self._fitted_on for e in episodes], dtype=torch.bool)
        if self._gp is not None and bool(new.any()):  # held out: the last fit never saw them
            with torch.no_grad():
                pred, _ = self._gp.predict(X[new])
            scale = y.std(0) if y.shape[0] > 1 else torch.zeros(y.shape[1])
            info["model_reward_error"] = standardised_error(pred, y[new], scale)
        gp = self.gp_factory(name="reward").fit(X, y)
        self._gp, self._fitted_on = gp, frozenset(e.index for e in episodes)
        self.context_model.fit(X[:, : task.context_dim], task)
        samples = self.resample(policy, task, generator)
        samples.info.update(info)
        return samples

    can_resample = True

    def resample(self, policy, task, generator) -> SampleSet:
        """M new samples of ``policy`` scored by the reward GP as last fitted."""
        contexts, omegas = _policy_samples(
            self.context_model, self.M, policy, generator, self.omegas_per_context
        )
        with torch.no_grad():
            mean, _ = self._gp.predict(torch.cat([contexts, omegas], -1))
        return SampleSet(contexts, omegas, self.returns(mean), info={"samples": float(self.M)})


class RewardDecomposition(GPDirect):
    """GPREPS (reward decomposition), the journal version's learner between GP direct and
    GPREPS: one GP per term of the task's :meth:`~gpreps.tasks.base.Task.reward_terms` learns
    that cost from (s, omega) of the real episodes (throwing: the target error, the joint-limit
    penalty and the torque cost); a sample's return is minus the sum of the predicted costs.
    ``model_reward_error`` standardises each term by its own spread. Args as
    :class:`GPDirect`; the task must have reward terms (checked before any episode) whose
    negated sum is its reward (checked on every draw against the recorded rewards)."""

    def check(self, task) -> None:
        from gpreps.tasks.base import Task

        if type(task).reward_terms is Task.reward_terms:
            raise ConfigError(
                f"algorithm gpreps_reward_decomposition needs a task with reward_terms; task "
                f"{type(task).__name__} has none"
            )

    def targets(self, episodes, task) -> torch.Tensor:
        """``(N, K)``: the K reward terms of each episode; their negated sum must be the
        episode's recorded reward (else the decomposition would learn another objective)."""
        contexts = torch.stack([e.context for e in episodes]).to(torch.float64)
        terms = task.reward_terms(stack_outcomes(episodes), contexts)
        y = torch.stack([v.to(torch.float64) for v in terms.values()], -1)
        reward = torch.tensor([e.reward for e in episodes], dtype=torch.float64)
        if not torch.allclose(-y.sum(-1), reward, rtol=1e-6, atol=1e-6):
            bad = int((-y.sum(-1) - reward).abs().argmax())
            raise ConfigError(
                f"task {type(task).__name__}'s reward_terms {list(terms)} do not sum to minus "
                f"its reward (episode {episodes[bad].index}: {float(-y[bad].sum())} vs "
                f"{float(reward[bad])})"
            )
        return y

    def returns(self, predicted: torch.Tensor) -> torch.Tensor:
        return -predicted.sum(-1)
