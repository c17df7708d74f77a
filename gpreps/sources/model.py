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


class ModelRollouts(SampleSource):
    """GPREPS: artificial samples scored by trajectories sampled through the learned graph.

    Args:
        graph: the forward-model graph (from ``conf/model/<task>.yaml``).
        num_samples: M artificial (context, omega) samples per update.
        num_trajectories: L sampled trajectories per sample.
        context_model: mu-hat (``TaskContexts`` by default).
        dtype: roll-out precision (models are fitted in float64 and cast once).
        device: where the roll-out runs (``cuda`` where a GPU exists).
    """

    def __init__(
        self,
        graph: ForwardModelGraph,
        num_samples: int = 500,
        num_trajectories: int = 20,
        context_model=None,
        dtype: str = "float32",
        device: str = "cpu",
    ) -> None:
        check_positive("algorithm.source.num_samples (M)", num_samples)
        check_positive("algorithm.source.num_trajectories (L)", num_trajectories)
        self.graph = graph
        self.M, self.L = int(num_samples), int(num_trajectories)
        self.context_model = context_model if context_model is not None else TaskContexts()
        self.dtype = _dtype(dtype)
        self.device = torch.device(device)

    def check(self, task) -> None:
        if not isinstance(task, ModelBasedTask):
            raise ConfigError(
                f"algorithm gpreps needs a ModelBasedTask (model_nodes, node_data, rollout), but "
                f"task {type(task).__name__} is a model-free Task"
            )
        self.graph.check(task.model_nodes, f"task {type(task).__name__}'s rollout (model_nodes)")

    def draw(self, episodes, policy, task, generator) -> SampleSet:
        t0 = time.perf_counter()
        self.graph.fit(
            task.training_data(
                torch.stack([e.context for e in episodes]),
                torch.stack([e.omega for e in episodes]),
                stack_outcomes(episodes),
            )
        )
        t_fit = time.perf_counter() - t0
        self.context_model.fit(torch.stack([e.context for e in episodes]), task)
        contexts = self.context_model.sample(self.M, generator)
        with torch.no_grad():
            omegas = policy.sample(contexts, generator).to(torch.float64)
            returns, dropped = self.expected_returns(task, contexts, omegas, generator)
        return SampleSet(
            contexts,
            omegas,
            returns,
            info={
                "samples": float(self.M),
                "dropped_trajectories": float(dropped),
                "fit_s": t_fit,
                "rollout_s": time.perf_counter() - t0 - t_fit,
            },
        )

    def expected_returns(
        self, task, contexts: torch.Tensor, omegas: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, int]:
        """R_j = mean over L sampled trajectories of r(tau_jl, s_j): ``(M,)`` and #dropped."""
        graph = self.graph.to(dtype=self.dtype, device=self.device)
        c = contexts.to(self.dtype).to(self.device)
        w = omegas.to(self.dtype).to(self.device)
        outcome = task.rollout(graph, c, w, self.L, generator)
        r = task.reward(outcome, c[:, None].expand(-1, self.L, -1)).to(torch.float64).cpu()
        finite = torch.isfinite(r)
        dropped = int((~finite).sum())
        if dropped:
            log.warning("dropped %d predicted trajectories with non-finite states", dropped)
        n = finite.sum(1)
        returns = torch.where(finite, r, torch.zeros_like(r)).sum(1) / n
        returns = torch.where(n > 0, returns, torch.full_like(returns, float("nan")))
        return returns, dropped


class GPDirect(SampleSource):
    """GP direct: one GP learns R(s, omega) from the real episodes; it scores M samples.

    Args:
        num_samples: M artificial samples per update.
        gp: the GP factory, ``gp(name="reward")`` a new unfitted GP, injected from the YAML
            (``{_target_: gpreps.models.gp.SparseGP, _partial_: true, ...}``); or a plain dict
            of :class:`gpreps.models.gp.SparseGP` options, or None (its defaults), as for
            :class:`gpreps.models.graph.GPNode`. Checked at construction (ConfigError).
        context_model: mu-hat (``TaskContexts`` by default).
    """

    def __init__(
        self,
        num_samples: int = 500,
        gp: Callable[..., Any] | Mapping | None = None,
        context_model=None,
    ) -> None:
        from gpreps.models.gp import gp_factory

        check_positive("algorithm.source.num_samples (M)", num_samples)
        self.M = int(num_samples)
        self.gp_factory = gp_factory(gp, "reward")  # builds one GP: bad options fail now
        self.context_model = context_model if context_model is not None else TaskContexts()

    def draw(self, episodes, policy, task, generator) -> SampleSet:
        X = torch.cat(
            [torch.stack([e.context for e in episodes]), torch.stack([e.omega for e in episodes])],
            -1,
        ).to(torch.float64)
        y = torch.tensor([[e.reward] for e in episodes], dtype=torch.float64)
        gp = self.gp_factory(name="reward").fit(X, y)
        self.context_model.fit(X[:, : task.context_dim], task)
        contexts = self.context_model.sample(self.M, generator)
        with torch.no_grad():
            omegas = policy.sample(contexts, generator).to(torch.float64)
            mean, _ = gp.predict(torch.cat([contexts, omegas], -1))
        return SampleSet(contexts, omegas, mean[:, 0], info={"samples": float(self.M)})
