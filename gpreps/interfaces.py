"""The interfaces the Trainer relies on, written down once.

=================  =====================================================================
``UpperPolicy``    pi(omega | s): ``sample``, ``mean``, ``entropy``, sizes, state dict
                   (:class:`gpreps.policies.upper.LinearGaussianPolicy`, CrKR's policy)
``Learner``        improves a policy from ``(s, omega, R)`` samples (:mod:`gpreps.learners`)
``SampleSource``   builds an update's samples from the real episodes (:mod:`gpreps.sources`)
``Logger``         scalars and figures per real episode (:mod:`gpreps.loggers`)
=================  =====================================================================

``UpperPolicy``, ``Learner`` and ``Logger`` are Protocols (duck-typed; a class need not inherit
them); ``SampleSource`` is a base class, since it carries default state hooks.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import torch

if TYPE_CHECKING:  # annotations only: the interfaces import nothing of the library at run time
    from gpreps.data import Episode
    from gpreps.tasks.base import Task


@runtime_checkable
class UpperPolicy(Protocol):
    """The upper-level policy pi(omega | s); shapes ``contexts (B..., C)``, ``omegas (B..., W)``."""

    context_dim: int
    omega_dim: int

    def sample(self, contexts: torch.Tensor, generator: torch.Generator | None = None):
        """One omega per context: ``(B..., W)``."""

    def mean(self, contexts: torch.Tensor) -> torch.Tensor:
        """The mean (greedy) omega per context: ``(B..., W)``."""

    def entropy(self, contexts: torch.Tensor) -> torch.Tensor:
        """The policy's entropy per context (nats): ``(B...,)``."""

    def state_dict(self) -> dict[str, torch.Tensor]: ...

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None: ...


@runtime_checkable
class Learner(Protocol):
    """Improves the upper-level policy (REPS, C-CMA-ES, CrKR)."""

    def init_policy(self, initial: UpperPolicy) -> UpperPolicy:
        """The policy this learner updates, started from the task's ``initial``."""

    def update(
        self,
        policy: UpperPolicy,
        contexts: torch.Tensor,
        omegas: torch.Tensor,
        returns: torch.Tensor,
    ) -> dict[str, float]:
        """Update ``policy`` in place from ``(N, C)``, ``(N, W)``, ``(N,)``; return stats."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


@runtime_checkable
class Logger(Protocol):
    """Where the Trainer's scalars and figures go; ``step`` = real episodes so far.

    ``set_purge_step(step)`` is called on resume: a logger that appends to files drops what a
    killed run logged after ``step`` (TensorBoard's purge_step); others ignore it.
    """

    def log_scalars(self, step: int, scalars: dict[str, float]) -> None: ...

    def log_figure(self, step: int, tag: str, figure) -> None: ...

    def set_purge_step(self, step: int | None) -> None: ...

    def close(self) -> None: ...


@dataclass
class SampleSet:
    """Samples for one update: ``contexts (N, C)``, ``omegas (N, W)``, ``returns (N,)``.

    ``model``: a fitted model for a learner that optimises through it (PILCO's dynamics GP);
    when set, the Trainer passes it to ``learner.update(..., model=...)``.
    """

    contexts: torch.Tensor
    omegas: torch.Tensor
    returns: torch.Tensor
    info: dict[str, float] = field(default_factory=dict)
    model: Any = None

    def __len__(self) -> int:
        return int(self.returns.shape[0])


class SampleSource(ABC):
    """Where an update's ``(s, omega, R)`` samples come from.

    Must override ``draw``; may override ``check`` (called once, when the Trainer is built,
    before any real episode), ``state_dict``/``load_state_dict``.
    """

    def check(self, task: Task) -> None:  # noqa: B027 - optional hook
        """Raise ConfigError if this source cannot serve ``task`` (default: any task)."""

    @abstractmethod
    def draw(
        self,
        episodes: list[Episode],
        policy: UpperPolicy,
        task: Task,
        generator: torch.Generator,
    ) -> SampleSet:
        """Build the update's sample set from the usable real ``episodes`` and the ``policy``."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:  # noqa: B027 - optional hook
        pass
