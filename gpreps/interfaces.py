"""The interfaces the Trainer relies on, written down once.

=================  =====================================================================
``UpperPolicy``    pi(omega | s): ``sample``, ``mean``, ``entropy``, sizes, state dict
                   (:class:`gpreps.policies.upper.LinearGaussianPolicy`, CrKR's policy)
``Learner``        improves a policy from ``(s, omega, R)`` samples, or through the fitted
                   model a source hands over (:mod:`gpreps.learners`: REPS, C-CMA-ES, CrKR,
                   PILCO)
``SampleSource``   builds an update's samples from the real episodes (:mod:`gpreps.sources`)
``Logger``         scalars and figures per real episode, the run's config and its end
                   (:mod:`gpreps.loggers`)
=================  =====================================================================

``UpperPolicy``, ``Learner`` and ``Logger`` are Protocols (duck-typed; a class need not inherit
them, but a logger that does gets the no-op defaults of its optional methods);
``SampleSource`` is a base class, since it carries default state hooks.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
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
    """Improves the upper-level policy (REPS, C-CMA-ES, CrKR, PILCO)."""

    def init_policy(self, initial: UpperPolicy) -> UpperPolicy:
        """The policy this learner updates, started from the task's ``initial``."""

    def update(
        self,
        policy: UpperPolicy,
        contexts: torch.Tensor,
        omegas: torch.Tensor,
        returns: torch.Tensor,
        model: Any = None,
    ) -> dict[str, float]:
        """Update ``policy`` in place from ``(N, C)``, ``(N, W)``, ``(N,)``; return stats.

        ``model`` is the update's :attr:`SampleSet.model`, which the Trainer always passes:
        the fitted model of a source that hands one over (PILCO's dynamics GP, which its
        learner optimises through; its sample set is empty), else None. A learner that
        learns from the samples alone accepts it and ignores it.
        """

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


#: the methods of :class:`Logger` (the Trainer calls them all but ``log_config``, which
#: gpreps-train calls)
LOGGER_METHODS = ("log_scalars", "log_figure", "set_purge_step", "log_config", "end_run", "close")


@runtime_checkable
class Logger(Protocol):
    """Where the Trainer's scalars and figures go; ``step`` = real episodes so far.

    A logger must define ``log_scalars`` and ``log_figure``; the others are hooks with no-op
    defaults here, which a logger that subclasses this class inherits (one that does not
    subclass it must define them all, :data:`LOGGER_METHODS`: the Trainer refuses it
    otherwise, before the run starts).
    """

    @abstractmethod
    def log_scalars(self, step: int, scalars: dict[str, float]) -> None:
        """Log one metrics row (``{name: value}``, metrics.csv's names) at ``step``."""

    @abstractmethod
    def log_figure(self, step: int, tag: str, figure) -> None:
        """Log a matplotlib figure under ``tag`` (the caller closes it afterwards)."""

    def set_purge_step(self, step: int | None) -> None:
        """Called on resume, before anything is logged: a logger that appends to files drops
        what a killed run logged after ``step`` (TensorBoard's purge_step); default: nothing."""

    def log_config(
        self,
        config_yaml: str,
        hparams: Mapping[str, Any],
        metrics: Iterable[str] | None = None,
    ) -> None:
        """The run's composed config (``config_yaml``), its hyper-parameters (``hparams``:
        dotted key -> scalar, e.g. :func:`gpreps.loggers.flatten_config`) and the metrics
        (metrics.csv names) to show beside them; gpreps-train calls it once the Trainer is
        built. Default: nothing."""

    def end_run(self, success: bool = True) -> None:
        """Called once at the end of :meth:`gpreps.trainer.Trainer.run` (``success``: the
        run finished its budget, False: it raised), before :meth:`close`. Default: nothing."""

    def close(self) -> None:
        """Flush and release what the logger holds (called last). Default: nothing."""


@dataclass
class SampleSet:
    """Samples for one update: ``contexts (N, C)``, ``omegas (N, W)``, ``returns (N,)``.

    ``model``: a fitted model for a learner that optimises through it (PILCO's dynamics GP);
    the Trainer passes it to ``learner.update(..., model=...)`` (None where there is none).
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
    before any real episode), ``state_dict``/``load_state_dict``, and ``resample`` (a source
    whose samples come from a learned model: fresh samples of the model the last ``draw``
    fitted, for several policy updates per draw, ``algorithm.model_updates``).
    """

    #: True where :meth:`resample` is implemented (``algorithm.model_updates > 1`` needs it).
    can_resample: bool = False

    def resample(self, policy: UpperPolicy, task: Task, generator: torch.Generator) -> SampleSet:
        """New samples of the current ``policy`` through the model the last ``draw`` fitted
        (no refit, no real episode)."""
        raise NotImplementedError(f"{type(self).__name__} cannot resample without new data")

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
