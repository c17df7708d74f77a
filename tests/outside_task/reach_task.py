"""A user's own contextual task, written outside gpreps (tests/test_outside_task.py copies this
folder elsewhere and trains it with ``--config-dir conf`` and ``PYTHONPATH``; docs/own_task.md).

A cart is pushed with force ``omega[0]`` and stops at ``position = gain * omega[0]`` plus noise;
the context is the target position. The forward model has one node, ``plant``: omega -> position.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.tasks.base import ModelBasedTask, Outcome


class ReachTask(ModelBasedTask):
    outcome_depends_on_context = False  # the push does not see the target: extra context applies
    model_nodes = ("plant",)

    def __init__(
        self,
        context_names: Sequence[str] = ("target",),
        context_low: Sequence[float] = (0.5,),
        context_high: Sequence[float] = (1.5,),
        eval_grid: Sequence[int] = (5,),
        gain: float = 2.0,
        noise: float = 0.01,
        force_cost: float = 0.01,
        initial_mean: float = 0.3,
        initial_std: float = 0.2,
    ) -> None:
        super().__init__(context_names, context_low, context_high, eval_grid)
        self.gain, self.noise, self.force_cost = float(gain), float(noise), float(force_cost)
        self.initial_mean, self.initial_std = float(initial_mean), float(initial_std)

    @property
    def omega_dim(self) -> int:
        return 1

    def initial_policy(self) -> LinearGaussianPolicy:
        return LinearGaussianPolicy.isotropic(
            torch.tensor([self.initial_mean], dtype=torch.float64),
            torch.tensor([self.initial_std], dtype=torch.float64),
            context_dim=self.context_dim,
        )

    def simulate(self, contexts, omegas, generator=None) -> Outcome:
        self.check_contexts(contexts)
        self.check_omegas(omegas)
        eps = torch.randn(omegas.shape, generator=generator, dtype=omegas.dtype)
        return {"position": self.gain * omegas + self.noise * eps, "force": omegas.clone()}

    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        return (outcome["position"] - contexts).abs().sum(-1)

    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        force = outcome["force"]
        return -(self.error(outcome, contexts) ** 2) - self.force_cost * (force * force).sum(-1)

    # -- GPREPS: the forward model (conf/model/reach.yaml) --------------------------------
    def node_data(self, name, contexts, omegas, outcome):
        if name != "plant":
            raise KeyError(f"ReachTask has no forward-model node {name!r} (plant)")
        return omegas, outcome["position"]

    def rollout(self, graph, contexts, omegas, L, generator) -> Outcome:
        M = omegas.shape[0]
        eps = torch.randn(M, L, 1, generator=generator, dtype=torch.float64).to(omegas)
        force = omegas[:, None].expand(M, L, -1)
        return {"position": graph["plant"].sample(force, eps), "force": force}
