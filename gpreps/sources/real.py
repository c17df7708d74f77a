"""Model-free sample sources: the real episodes, as they are or re-scored for other contexts."""

from __future__ import annotations

import torch

from gpreps.data import Episode, stack_outcomes
from gpreps.errors import ConfigError, check_positive
from gpreps.interfaces import SampleSet, SampleSource


class RealEpisodes(SampleSource):
    """Model-free REPS: the ``window`` most recent real episodes (``None``: all of them)."""

    def __init__(self, window: int | None = None) -> None:
        if window is not None:
            check_positive("algorithm.source.window", window)
        self.window = window

    def recent(self, episodes: list[Episode]) -> list[Episode]:
        return episodes[-self.window :] if self.window else list(episodes)

    def draw(self, episodes, policy, task, generator) -> SampleSet:
        recent = self.recent(episodes)
        return SampleSet(
            contexts=torch.stack([e.context for e in recent]),
            omegas=torch.stack([e.omega for e in recent]),
            returns=torch.tensor([e.reward for e in recent], dtype=torch.float64),
            info={"samples": float(len(recent))},
        )


class ExtraContext(RealEpisodes):
    """REPS + extra context: each real outcome re-scored with the known reward for
    ``contexts_per_episode`` contexts drawn from mu(s) (plus its own context).

    Valid only where the outcome does not depend on the context (``task.outcome_depends_on_context``
    is False), e.g. a throw does not know its target.
    """

    def __init__(self, window: int | None = None, contexts_per_episode: int = 10) -> None:
        super().__init__(window)
        check_positive("algorithm.source.contexts_per_episode", contexts_per_episode)
        self.contexts_per_episode = int(contexts_per_episode)

    def check(self, task) -> None:
        if task.outcome_depends_on_context:
            raise ConfigError(
                f"algorithm reps_extra_context needs an outcome that does not depend on the "
                f"context, but task {type(task).__name__} has outcome_depends_on_context=True"
            )

    def draw(self, episodes, policy, task, generator) -> SampleSet:
        self.check(task)
        recent = self.recent(episodes)
        n, k = len(recent), self.contexts_per_episode
        outcome = stack_outcomes(recent)
        extra = task.sample_contexts(n * k, generator).reshape(n, k, -1)
        own = torch.stack([e.context for e in recent])[:, None]
        contexts = torch.cat([own, extra], 1)  # (n, k+1, C)
        expanded = {key: v[:, None].expand(n, k + 1, *v.shape[1:]) for key, v in outcome.items()}
        returns = task.reward(expanded, contexts)  # (n, k+1)
        omegas = torch.stack([e.omega for e in recent])[:, None].expand(n, k + 1, -1)
        return SampleSet(
            contexts=contexts.reshape(n * (k + 1), -1),
            omegas=omegas.reshape(n * (k + 1), -1),
            returns=returns.reshape(-1).to(torch.float64),
            info={"samples": float(n * (k + 1))},
        )
