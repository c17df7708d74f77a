"""The Task contract: the "real system" a policy is learned for.

A task is one file plus one YAML (``conf/task/<name>.yaml``, every constant there). The
contract is written whole in the docstrings of :class:`Task` (what every learner needs) and
:class:`ModelBasedTask` (what GPREPS needs besides); docs/own_task.md shows a task written to it,
docs/shapes.md the shapes, and :func:`gpreps.testing.check_task` checks what it can of it.

The contract is one-way: a task never sees the episode store; the Trainer and the sample sources
call the task with tensors.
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
    """The real system, as every learner needs it (the model-free ones need nothing more).

    Must override: ``omega_dim`` (property), ``initial_policy()``, ``simulate(contexts, omegas,
    generator)``, ``reward(outcome, contexts)``, ``error(outcome, contexts)``. May override:
    ``execute`` (one real episode: a physical robot's; it still needs ``simulate`` for the
    evaluation, docs/real_robot.md), ``episode_duration``, ``batch_execution``,
    ``item_generators``, ``outcome_depends_on_context``, ``sample_contexts``,
    ``eval_contexts``, ``eval_sets``, ``flags``, ``metrics``, ``reward_terms``, ``figure``.
    The constructor takes the context box (``context_names``, ``context_low``,
    ``context_high``) and ``eval_grid`` from the YAML.

    What a task promises; each method's docstring says more:

    Shapes, dtypes, devices
        ``simulate`` gets ``contexts (B, C)`` and ``omegas (B, W)``, float64 CPU tensors, and
        returns an outcome: a dict of CPU tensors ``(B, ...)``, the same fields and trailing
        shapes for every input (the sources stack stored episodes with ``torch.stack``);
        ``execute`` the same for one unbatched episode. ``reward``, ``error``, ``flags``,
        ``metrics`` and ``reward_terms`` score outcome fields ``(B..., ...)`` with
        ``contexts (B..., C)`` for any leading shape, none included, each item on its own, and
        return ``(B...,)`` tensors on the inputs' device: the Trainer scores one episode, the
        evaluation ``(E,)``, REPS + extra context ``(N, K)`` expanded views; GPREPS scores its
        rollouts ``(M, L)`` with ``reward`` in the roll-out's dtype (float32 by default) and
        device.
    Finite
        The outcome, its reward and its error are finite for every context in the box
        (episodes are drawn from all of it, REPS + extra context re-scores outcomes anywhere in
        it, one nan makes ``eval_error`` nan). A non-finite outcome entry or reward marks a
        failed episode instead (stored, never learned from): how a diverged simulation or a
        physical robot reports a failure.
    Inputs untouched
        No method modifies its arguments in place: the Trainer stores the contexts and omegas
        it simulated, REPS + extra context scores views of the stored outcomes.
    Randomness
        All randomness of ``simulate``, ``execute`` and ``sample_contexts`` comes from their
        ``generator``, none from the global RNG: the Trainer derives each episode's generator
        from the seed and the episode's index, so a resumed run repeats an uninterrupted one.
        Item k of a ``simulate`` batch depends on ``contexts[k]``, ``omegas[k]`` and noise drawn
        for it alone.
    Contexts
        ``sample_contexts``, ``eval_contexts`` and ``eval_sets`` give float64 ``(n, C)`` inside
        the box; the evaluation contexts are the same at every call.

    :func:`gpreps.testing.check_task` checks each of these promises (finiteness at the box's
    corners, centre and random points with the initial policy's mean); devices are the
    author's to keep. The Trainer refuses evaluation contexts that break *Contexts* before the
    first episode, and logs and stores why an episode failed (``Episode.failure``).
    """

    #: False promises that the outcome does not depend on the context (the throw does not know
    #: the target): the same omegas and generator give the same outcome under any contexts, in
    #: ``simulate`` and in a ModelBasedTask's ``rollout``. REPS + extra context, the learner
    #: that uses it, then re-scores each real outcome with the reward for other contexts (it
    #: refuses a task with True).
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
        """Draw ``n`` contexts from mu(s): float64 ``(n, C)`` inside the box, all randomness
        from ``generator`` (the Trainer draws real episode i's context, then its omega, from
        one generator derived from the seed and i). Default: uniform over the box."""
        u = torch.rand(n, self.context_dim, generator=generator, dtype=torch.float64)
        return self.context_low + u * (self.context_high - self.context_low)

    def eval_sets(self) -> dict[str, torch.Tensor]:
        """Further fixed sets of evaluation contexts, ``{name: (E_k, C)}`` float64 inside the box,
        reported beside :meth:`eval_contexts` (the Trainer's ``eval_<name>_error``, ...;
        ``gpreps-eval --set NAME``): e.g. the context distribution a paper evaluated on.
        Default none."""
        return {}

    def eval_contexts(self) -> torch.Tensor:
        """The fixed evaluation contexts, float64 ``(E, C)`` with E >= 1, inside the box and
        the same at every call: the Trainer evaluates the policy mean on them (``eval_error``,
        ...) at the start, every ``eval_every`` updates and after the last; ``gpreps-eval
        --set grid`` refuses contexts outside the box. Default: a grid spanning the box,
        ``eval_grid`` points a dimension."""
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
        """The upper-level policy the learners start from, of the task's C and W (checked
        when the Trainer is built)."""

    # -- the system ----------------------------------------------------------------------
    def simulate(
        self, contexts: torch.Tensor, omegas: torch.Tensor, generator: torch.Generator | None = None
    ) -> Outcome:
        """Run a batch of episodes on the simulator: ``contexts (B, C)``, ``omegas (B, W)``,
        float64 on the CPU -> outcome ``{field: (B, ...)}``, CPU tensors of the same fields and
        trailing shapes for every input, finite over the whole context box. The inputs are left
        as they are.

        All randomness comes from ``generator`` (the same seed repeats). Item k depends only on
        ``contexts[k]``, ``omegas[k]`` and noise drawn for it alone: a noise-free simulator's
        item k equals ``execute(contexts[k], omegas[k])``, a noisy one's has its distribution.
        The Trainer evaluates with one batch of the evaluation contexts, and runs its real
        episodes as batches where ``batch_execution`` is set.
        """
        raise NotImplementedError(f"{type(self).__name__} has no batched simulator")

    def execute(
        self, context: torch.Tensor, omega: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[Outcome, float]:
        """Run ONE real episode: ``context (C,)``, ``omega (W,)`` -> (outcome, seconds), the
        outcome's fields those of :meth:`simulate` without the batch dimension, the seconds of
        real experience it took. Without ``batch_execution`` the Trainer calls it once per real
        episode and stores each before the next starts.

        A physical robot overrides this; it reports a failed episode (tracking lost) as an
        outcome with non-finite entries, not an exception (which ends the run). The default
        runs :meth:`simulate` on a batch of one.
        """
        out = self.simulate(context[None], omega[None], generator)
        return {k: v[0] for k, v in out.items()}, self.episode_duration

    #: seconds of real experience one episode costs (for experience-based curves)
    episode_duration: float = 0.0

    #: True promises a simulator whose batch equals its items: the Trainer then runs the new
    #: episodes of an update as one ``simulate`` call, ``execute`` not called and each episode
    #: counted ``episode_duration`` seconds, and stores them one by one. Noise-free, the batch
    #: runs with the first episode's generator. A noisy task sets it only with
    #: ``item_generators`` (each episode's noise from its own generator, so a batch repeats
    #: after a resume whichever episode it starts at); otherwise it leaves it False (an instance
    #: may set it from its noise in ``__init__``), as does a physical system. The Trainer checks
    #: the promise on a run's first batch, before storing any of it: its last episode run alone
    #: with ``execute`` (on that episode's generator) must give the batch's outcome for it.
    batch_execution: bool = False

    #: True promises that ``simulate`` also takes ``generator`` as a sequence of B generators,
    #: item k drawing all its noise from ``generator[k]`` alone, so that item k equals
    #: ``execute(contexts[k], omegas[k], generator[k])`` exactly, noise included
    #: (:func:`randn_per_item` draws such noise). The Trainer then runs a noisy task's episodes
    #: as batches too (``batch_execution``), each with its own generator.
    item_generators: bool = False

    # -- scoring (batched over any leading shape) ----------------------------------------
    @abstractmethod
    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """The known reward r(tau, s): outcome fields ``(B..., ...)``, ``contexts (B..., C)``
        -> ``(B...,)`` on the inputs' device, for any leading shape (none included), each item
        on its own. It also scores a ModelBasedTask's rollouts, ``(M, L)`` in the roll-out's
        dtype and device; a non-finite reward makes a real episode a failed one."""

    @abstractmethod
    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """The task's accuracy metric (lower is better; ``eval_error``): ``(B...,)`` as
        :meth:`reward`."""

    def reward_terms(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """The reward's costs ``{name: (B...,)}`` (shapes as :meth:`reward`), minus their sum
        being the reward, where the reward is such a sum (GPREPS's model diagnostics report each
        term's predicted and true value, ``model_<name>_bias``; ``gpreps_reward_decomposition``
        learns each and checks the sum); default none."""
        return {}

    def flags(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """Task flags ``{name: (B...,)}`` in {0, 1} (e.g. ``fell``), shapes as :meth:`reward`:
        stored with each real episode, their mean over the evaluation contexts logged as
        ``eval_<name>_rate``; default none."""
        return {}

    def metrics(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """Further per-episode numbers to report (``{name: (B...,)}`` as :meth:`reward`; the
        Trainer logs the
        mean over the evaluation contexts as ``eval_<name>``, nan entries not counted, so a
        metric of a region of contexts is nan outside it); default none."""
        return {}

    def figure(self, policy):
        """A figure of the policy's behaviour for the logs (default: none). The Trainer draws
        it without gradients and restores the global RNG afterwards; one that fails is a
        warning."""
        return None

    @classmethod
    def upgrade_saved_config(cls, task_config: dict) -> dict:
        """A run's saved task config (its ``.hydra/config.yaml``'s ``task``, a plain dict) as
        today's YAML would write it: a task whose arguments moved translates the old ones here,
        so that the resume guard (:func:`gpreps.config.guard_resume`) compares like with like.
        Default: unchanged."""
        return task_config


class ModelBasedTask(Task):
    """A task whose forward model GPREPS learns in parts: the named nodes of a
    :class:`~gpreps.models.graph.ForwardModelGraph` (``conf/model/<task>.yaml``).

    Must set and override, besides :class:`Task`'s: ``model_nodes``, ``node_data(name,
    contexts, omegas, outcome)``, ``rollout(graph, contexts, omegas, L, generator)``. May
    override ``true_node``. ``training_data`` is what the sample source calls; leave it.

    What it promises, besides :class:`Task`'s:

    ``model_nodes``
        Distinct names, at least one; the graph's nodes are exactly these (checked when the
        Trainer is built).
    ``node_data``
        From the real (non-failed) episodes, stacked by the source (``contexts (N, C)``,
        ``omegas (N, W)`` float64, outcome fields ``(N, ...)`` as stored), each node's training
        data ``X (n, d)``, ``Y (n, D)``, floating point, n >= 1, d and D whatever N is. Rows
        that belong together stay together: row i of X and row i of Y are one example (the
        graph drops non-finite rows, a node may keep a subset of rows, X and Y alike). The rows
        of N episodes are those of each episode alone, concatenated in episode order: the
        held-out model errors take the node data of the newest episodes alone, PILCO's
        ``subset: recent`` the last rows.
    ``rollout``
        ``contexts (M, C)``, ``omegas (M, W)`` in the source's dtype (``float32`` by default:
        float32 roll-outs are allowed, so compute in the inputs' dtype) and on its device, and
        the fitted graph cast to the same. It returns outcome fields ``(M, L, ...)`` with
        ``simulate``'s trailing shapes, on the inputs' device, that ``reward`` scores as
        ``(M, L)``. It uses the graph it is given, every node of ``model_nodes``, each with
        inputs of the d its ``node_data`` gives; trajectory l of sample j uses ``contexts[j]``
        and ``omegas[j]`` only; and it propagates the graph's noise per trajectory: every node
        call gets standard normals drawn for each trajectory from ``generator`` (a CPU
        generator: draw on the CPU, then move them to the inputs' device), none shared by the
        L trajectories, so that their spread is the model's. A trajectory that goes non-finite
        is left out of its sample's mean.

    :func:`gpreps.testing.check_model` (run by ``check_task``) checks the names, the shapes and
    the concatenation of ``node_data``, ``rollout``'s rules but its device, and both together
    by a replay: with nodes that memorise their ``node_data`` rows (noise off), rolling out the
    recorded episodes' own contexts and omegas must give their recorded outcomes back, in
    float64 and float32 (``replay=False`` for a rollout that is by design not the simulator
    with its learned parts as nodes, as hockey's).
    """

    #: the forward-model nodes :meth:`rollout` uses, by name (``conf/model/<task>.yaml``)
    model_nodes: tuple[str, ...] = ()

    @abstractmethod
    def node_data(
        self, name: str, contexts: torch.Tensor, omegas: torch.Tensor, outcome: Outcome
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Training data ``X (n, d)``, ``Y (n, D)`` of node ``name`` from N real episodes:
        ``contexts (N, C)``, ``omegas (N, W)``, ``outcome`` fields ``(N, ...)``; row i of X
        goes with row i of Y, and the rows of N episodes are each episode's, concatenated in
        order (class docstring)."""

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
        (M, W)`` (the roll-out's dtype and device) through the fitted ``graph``: fields
        ``(M, L, ...)``. Trajectory l of sample j uses ``contexts[j]`` and ``omegas[j]`` only,
        with noise drawn per trajectory from ``generator``; every node of :attr:`model_nodes`
        is used (class docstring)."""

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


def randn_per_item(
    generator: torch.Generator | Sequence[torch.Generator] | None,
    shape: Sequence[int],
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Standard normal noise of ``shape`` ``(B, ...)`` for a ``simulate`` batch: drawn from
    ``generator`` whole, or, where it is a sequence of ``B`` generators (a task with
    ``item_generators``), item k's ``shape[1:]`` from ``generator[k]`` alone, the numbers a
    batch of one would draw from it."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(tuple(shape), generator=generator, dtype=dtype)
    gens = list(generator)
    if not shape or len(gens) != shape[0]:
        raise ShapeError(
            f"{len(gens)} generators for a batch of shape {tuple(shape)}: one per item"
        )
    return torch.stack([torch.randn((1, *shape[1:]), generator=g, dtype=dtype)[0] for g in gens])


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
