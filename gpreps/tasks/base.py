"""The Task contract: the "real system" a policy is learned for.

A task is one file plus one YAML (``conf/task/<name>.yaml``, every constant there). Subclasses of
:class:`Task` (all the model-free learners need)

must override:
    ``omega_dim`` (property), ``initial_policy()``, ``simulate(contexts, omegas, generator)``
    (or ``execute`` alone for a physical robot), ``reward(outcome, contexts)``,
    ``error(outcome, contexts)``;
may override:
    ``execute`` (one real episode; default: ``simulate`` with a batch of one),
    ``flags`` (task flags such as ``fell``), ``metrics`` (further per-episode numbers),
    ``reward_terms`` (the reward's costs, for the model diagnostics),
    ``sample_contexts`` (default: uniform in the box),
    ``eval_contexts`` (default: a grid over the box), ``eval_sets`` (further named sets of
    evaluation contexts, default none), ``outcome_depends_on_context`` (False
    allows REPS + extra context).

A task GPREPS can learn forward models of subclasses :class:`ModelBasedTask` and also

must set and override:
    ``model_nodes`` (the node names its rollout uses; ``conf/model/<task>.yaml`` defines
    exactly these), ``node_data(name, contexts, omegas, outcome)`` (what each node learns
    from), ``rollout(graph, contexts, omegas, L, generator)`` (how the nodes chain into
    predicted outcomes).

The contract is one-way: a task never sees the episode store; the sample source stacks the real
episodes into tensors and hands them to ``node_data``.

Shapes (see docs/shapes.md): ``contexts: (B..., C)``, ``omegas: (B..., W)``; an outcome is a dict of
tensors with the same leading ``B...``; ``reward``/``error`` return ``(B...,)``.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch

from gpreps.errors import ConfigError, ShapeError
from gpreps.policies.upper import LinearGaussianPolicy

Outcome = dict[str, torch.Tensor]


class Task(ABC):
    """Base class of every task. See the module docstring for what to override."""

    #: False when the outcome tau does not depend on the context (the throw does not know the
    #: target), so one real outcome can be re-scored for many contexts (REPS + extra context):
    #: only if the same omegas and generator give the same outcome under any contexts.
    outcome_depends_on_context: bool = True

    def __init__(
        self,
        context_names: Sequence[str],
        context_low: Sequence[float],
        context_high: Sequence[float],
        eval_grid: Sequence[int] | None = None,
    ) -> None:
        names = list(context_names)
        low = torch.as_tensor(list(context_low), dtype=torch.float64)
        high = torch.as_tensor(list(context_high), dtype=torch.float64)
        if not (len(names) == low.numel() == high.numel()):
            raise ConfigError(
                f"context_names {names} (len {len(names)}), context_low {low.tolist()} and "
                f"context_high {high.tolist()} must have the same length"
            )
        bad = [n for n, lo, hi in zip(names, low.tolist(), high.tolist()) if not lo <= hi]
        if bad:
            raise ConfigError(
                f"context box has min > max for {bad}: low={low.tolist()}, high={high.tolist()}"
            )
        self.context_names = names
        self.context_low = low
        self.context_high = high
        grid = list(eval_grid) if eval_grid is not None else [5] * len(names)
        if len(grid) != len(names) or any(int(g) < 1 for g in grid):
            raise ConfigError(f"eval_grid={grid} must hold one count >= 1 per context dimension")
        self.eval_grid = [int(g) for g in grid]

    # -- sizes ---------------------------------------------------------------------------
    @property
    def context_dim(self) -> int:
        return len(self.context_names)

    @property
    @abstractmethod
    def omega_dim(self) -> int:
        """W, the size of the lower-level policy parameter vector."""

    # -- contexts ------------------------------------------------------------------------
    def sample_contexts(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``n`` contexts from mu(s): ``(n, C)`` (default: uniform over the box)."""
        u = torch.rand(n, self.context_dim, generator=generator, dtype=torch.float64)
        return self.context_low + u * (self.context_high - self.context_low)

    def eval_sets(self) -> dict[str, torch.Tensor]:
        """Further fixed sets of evaluation contexts, ``{name: (E_k, C)}`` inside the box,
        reported beside :meth:`eval_contexts` (the Trainer's ``eval_<name>_error``, ...;
        ``gpreps-eval --set NAME``): e.g. the context distribution a paper evaluated on.
        Default none."""
        return {}

    def eval_contexts(self) -> torch.Tensor:
        """The fixed evaluation contexts ``(E, C)``: a grid spanning the context box."""
        axes = [
            torch.linspace(float(lo), float(hi), g, dtype=torch.float64)
            if g > 1
            else torch.tensor([(float(lo) + float(hi)) / 2], dtype=torch.float64)
            for lo, hi, g in zip(self.context_low, self.context_high, self.eval_grid)
        ]
        return torch.tensor(
            list(itertools.product(*[a.tolist() for a in axes])), dtype=torch.float64
        )

    def check_contexts(self, contexts: torch.Tensor, name: str = "contexts") -> None:
        if contexts.ndim < 1 or contexts.shape[-1] != self.context_dim:
            raise ShapeError(
                f"{name} has shape {tuple(contexts.shape)}, expected (..., {self.context_dim}) "
                f"with columns {self.context_names}"
            )

    def check_omegas(self, omegas: torch.Tensor, name: str = "omegas") -> None:
        if omegas.ndim < 1 or omegas.shape[-1] != self.omega_dim:
            raise ShapeError(
                f"{name} has shape {tuple(omegas.shape)}, expected (..., {self.omega_dim})"
            )

    # -- policy --------------------------------------------------------------------------
    @abstractmethod
    def initial_policy(self) -> LinearGaussianPolicy:
        """The upper-level policy the learners start from."""

    # -- the system ----------------------------------------------------------------------
    def simulate(
        self, contexts: torch.Tensor, omegas: torch.Tensor, generator: torch.Generator | None = None
    ) -> Outcome:
        """Run a batch of episodes on the simulator: ``contexts (B, C)``, ``omegas (B, W)``.

        All randomness comes from ``generator`` (the same seed repeats). Item k depends only on
        ``contexts[k]``, ``omegas[k]`` and noise drawn for it alone: a noise-free simulator's
        item k equals ``execute(contexts[k], omegas[k])``, a noisy one's has its distribution.
        """
        raise NotImplementedError(f"{type(self).__name__} has no batched simulator")

    def execute(
        self, context: torch.Tensor, omega: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[Outcome, float]:
        """Run ONE real episode: ``context (C,)``, ``omega (W,)`` -> (outcome, seconds).

        A physical robot overrides this. The default runs :meth:`simulate` on a batch of one.
        """
        out = self.simulate(context[None], omega[None], generator)
        return {k: v[0] for k, v in out.items()}, self.episode_duration

    #: seconds of real experience one episode costs (for experience-based curves)
    episode_duration: float = 0.0

    #: True only for a noise-free simulator: the Trainer may run the new episodes of an update
    #: as one batched ``simulate`` call with the first episode's generator (then stores them one
    #: by one). Never set it for a physical system.
    batch_execution: bool = False

    # -- scoring (batched over any leading shape) ----------------------------------------
    @abstractmethod
    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """The known reward r(tau, s): ``(B...,)``."""

    @abstractmethod
    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """The task's accuracy metric (lower is better): ``(B...,)``."""

    def reward_terms(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """The reward's costs ``{name: (B...,)}``, minus their sum being the reward, where the
        reward is such a sum (GPREPS's model diagnostics report each term's predicted and true
        value, ``model_<name>_bias``); default none."""
        return {}

    def flags(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """Task flags (e.g. ``{"fell": (B...,)}`` in {0, 1}); default none."""
        return {}

    def metrics(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """Further per-episode numbers to report (``{name: (B...,)}``; the Trainer logs the
        mean over the evaluation contexts as ``eval_<name>``, nan entries not counted, so a
        metric of a region of contexts is nan outside it); default none."""
        return {}

    def figure(self, policy):
        """A figure of the policy's behaviour for the logs (default: none)."""
        return None


class ModelBasedTask(Task):
    """A task with a decomposed forward model (GPREPS); see the module docstring."""

    #: the forward-model nodes :meth:`rollout` uses, by name (``conf/model/<task>.yaml``)
    model_nodes: tuple[str, ...] = ()

    @abstractmethod
    def node_data(
        self, name: str, contexts: torch.Tensor, omegas: torch.Tensor, outcome: Outcome
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Training data ``X (n, d)``, ``Y (n, D)`` of node ``name`` from N real episodes:
        ``contexts (N, C)``, ``omegas (N, W)``, ``outcome`` fields ``(N, ...)``."""

    @abstractmethod
    def rollout(
        self,
        graph,
        contexts: torch.Tensor,
        omegas: torch.Tensor,
        L: int,
        generator: torch.Generator,
    ) -> Outcome:
        """L predicted outcomes per ``(context, omega)`` of ``contexts (M, C)``, ``omegas
        (M, W)`` through the fitted ``graph``: fields ``(M, L, ...)``. Trajectory l of sample j
        uses ``contexts[j]`` and ``omegas[j]`` only, with noise drawn per trajectory from
        ``generator``; every node of :attr:`model_nodes` is used."""

    def true_node(self, name: str):
        """The simulator's own answer for node ``name``, as a
        :class:`~gpreps.models.graph.KnownNode` of the same inputs and outputs as the learned
        one: put in the graph in place of the learned node, it measures what learning that
        piece costs (``experiments/true_nodes.py``). Optional; default: not available."""
        raise NotImplementedError(f"{type(self).__name__} gives no simulator node {name!r}")

    def training_data(
        self, contexts: torch.Tensor, omegas: torch.Tensor, outcome: Outcome
    ) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """``{node: (X, Y)}`` for every node of :attr:`model_nodes` (``graph.fit``'s input)."""
        return {name: self.node_data(name, contexts, omegas, outcome) for name in self.model_nodes}


# ---------------------------------------------------------------------------------------
# helpers shared by tasks


def min_distance_to_path(
    points: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Minimum distance from ``target`` to the polyline through ``points``.

    Args:
        points: ``(B..., T+1, P)`` a path (e.g. the ball's positions).
        target: ``(B..., P)``.
        valid: ``(B..., T)`` bool, which segments count (default all).

    Returns:
        ``(B...,)`` the distance to the closest point on any valid segment.
    """
    a, b = points[..., :-1, :], points[..., 1:, :]
    ab = b - a
    t = ((target.unsqueeze(-2) - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
    closest = a + t.clamp(0.0, 1.0).unsqueeze(-1) * ab
    dist = (closest - target.unsqueeze(-2)).norm(dim=-1)
    if valid is not None:
        dist = torch.where(valid, dist, torch.full_like(dist, float("inf")))
    return dist.min(dim=-1).values


def ball_path_error(ball: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """The distance (m) from each target to the ball's path until it lands (the error of the
    cannon and of throwing): ``ball (B..., T+1, >= 2)`` with x, y first, ``targets (B..., 2)``
    -> ``(B...,)``."""
    valid = before_landing(ball[..., 1])
    return min_distance_to_path(ball[..., :2], targets.to(ball.dtype), valid)


def before_landing(height: torch.Tensor, ground: float = 0.0) -> torch.Tensor:
    """Which path segments happen before the ball has landed.

    Args:
        height: ``(B..., T+1)`` the ball's height at each sample.

    Returns:
        ``(B..., T)`` bool: segment t (from sample t to t+1) starts above ``ground``; the segment
        that crosses the ground is included, so the landing point can be reached, and the first
        segment always counts (a ball released, or predicted, just below the ground still has
        a path).
    """
    above = height[..., :-1] >= ground
    above[..., 0] = True
    return torch.cumprod(above.to(torch.uint8), dim=-1).bool()
