"""The decomposed forward model: a small graph of named nodes, each learned or known.

GPREPS does not learn one monolithic ``y_{t+1} = f(y_t, u_t)``; it uses the task's structure
(paper, "Learning GP Forward Models"): e.g. for throwing robot dynamics ``(x_t, u_t) -> x_{t+1}``,
release ``x(t_r) -> b_0`` and ball flight ``b_t -> b_{t+1}``; for the cannon release
``omega -> b_0`` and flight ``b_t -> b_{t+1}``.

Who does what:

- the **YAML** (``conf/model/<task>.yaml``) says which node types and hyper-parameters, and
  which GP class and options each :class:`GPNode` fits (``gp: {_target_: ..., _partial_: true}``);
- the **task** (a :class:`gpreps.tasks.base.ModelBasedTask`) names its nodes (``model_nodes``),
  says what each learns from (``node_data``) and how they chain into a trajectory
  (``rollout(graph, contexts, omegas, L, generator)``);
- the **sample source** (:class:`gpreps.sources.ModelRollouts`) hands the graph the task's
  training data (``graph.fit(task.training_data(...))``): the graph never calls the task;
- a **node** learns ``X (N, d) -> Y (N, D)`` and samples ``Y`` for batched ``X (B..., d)``.

Add a node type by subclassing :class:`Node` (must override ``fit`` and ``predict``; may
override ``sample``).
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from gpreps.errors import ConfigError, ModelFitError

log = logging.getLogger(__name__)


class Node(ABC):
    """A forward-model component ``X (B..., d) -> Y (B..., D)``."""

    name: str = "node"

    @abstractmethod
    def fit(self, X: torch.Tensor, Y: torch.Tensor) -> Node:
        """Learn from ``X (N, d)``, ``Y (N, D)``."""

    @abstractmethod
    def predict(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive ``mean (B..., D)`` and ``variance (B..., D)`` of Y (noise included)."""

    def sample(self, X: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """One draw of Y per row of X given standard normals ``noise (B..., D)``."""
        mean, var = self.predict(X)
        return mean + var.sqrt() * noise

    def to(self, dtype: torch.dtype | None = None, device=None) -> Node:
        """Cast what prediction needs (called once per rollout, not per step)."""
        return self

    def state_dict(self) -> dict[str, Any]:
        """What the next fit builds on (checkpointed with the run; default: nothing)."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:  # noqa: B027 - optional hook
        """Restore :meth:`state_dict` (on a resume)."""


class KnownNode(Node):
    """A node whose function is known (no learning): subclass and override ``function``.

    It predicts ``function(X)`` with variance ``noise_var`` (default 0: deterministic).
    """

    def __init__(self, name: str = "known", noise_var: float = 0.0) -> None:
        self.name = name
        self.noise_var = float(noise_var)

    def function(self, X: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} must override function(X)")

    def fit(self, X: torch.Tensor, Y: torch.Tensor) -> KnownNode:
        return self

    def predict(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.function(X)
        return y, torch.full_like(y, self.noise_var)


class GPNode(Node):
    """A sparse GP node (:class:`gpreps.models.gp.SparseGP` by default, one GP per output).

    The GP is injected: ``gp`` is a factory, ``gp(name=...)`` giving a new unfitted GP, called
    once per :meth:`fit`. In YAML (``conf/model/<task>.yaml``)::

        gp: {_target_: gpreps.models.gp.SparseGP, _partial_: true, num_inducing: 40, ...}

    so another class (a subclass of SparseGP, or any GP whose ``fit(X, Y)`` returns it with a
    ``cache``, a :class:`~gpreps.models.gp.PredictiveCache`) or other options need no code.
    For convenience ``gp`` may also be a plain dict of SparseGP options (no ``_target_``), as in
    Python code and in the configs of runs saved before the injection, or None (the defaults).
    One GP is built at construction, so bad options fail before any episode (ConfigError).

    Args:
        name: used in error messages and logs.
        delta: learn ``Y - X[..., delta_dims]`` (the change) instead of ``Y``; ``delta_dims``
            are the input columns the outputs continue (default: the first D).
        angle_dims: output columns that are angles; their predictions are wrapped to (-pi, pi].
        max_points: subsample (deterministically, evenly) to at most this many training points.
        gp: the GP factory (see above), a dict of SparseGP options, or None.
        sample_scale: sampled transitions are ``mean + sample_scale * std * noise``; 1 (the
            default) draws from the GP's predictive as the paper does, 0 propagates the mean.
            Values below 1 temper the independent per-step draws, which a feedback controller in
            the loop turns into jittery torques (see ``conf/model/throwing.yaml``).
        warm_start: start each fit from the previous fit's hyper-parameters and pseudo inputs
            (``SparseGP.fit(..., init=previous)``: its ``warm_iterations``), since one more
            episode changes the model little. The first fit is from scratch; every
            ``refit_every``-th fit, and wherever the warm fit's evidence per data point fell
            by more than ``refit_tolerance`` nats below the previous fit's, a fit from scratch
            is made as well and the one with the higher evidence is kept (a warm start could
            otherwise stay in a local optimum the data have left).
        refit_every: with ``warm_start``, every this many fits one is also from scratch.
        refit_tolerance: see ``warm_start`` (nats per data point, summed over outputs).

    After :meth:`fit`: ``last_fit`` is ``"scratch"``, ``"warm"`` or ``"warm+scratch"`` (both
    were fitted, the better kept).
    """

    def __init__(
        self,
        name: str = "gp",
        delta: bool = False,
        delta_dims: Sequence[int] | None = None,
        angle_dims: Sequence[int] = (),
        max_points: int | None = None,
        gp: Callable[..., Any] | Mapping | None = None,
        sample_scale: float = 1.0,
        warm_start: bool = False,
        refit_every: int = 10,
        refit_tolerance: float = 0.1,
    ) -> None:
        self.name = name
        if not isinstance(warm_start, bool):
            raise ConfigError(f"node {name!r}: warm_start={warm_start!r} must be a bool")
        if isinstance(refit_every, bool) or not isinstance(refit_every, int) or refit_every < 1:
            raise ConfigError(f"node {name!r}: refit_every={refit_every!r} must be an int >= 1")
        if not 0.0 <= float(refit_tolerance) < float("inf"):
            raise ConfigError(f"node {name!r}: refit_tolerance={refit_tolerance!r} must be >= 0")
        self.warm_start = warm_start
        self.refit_every = refit_every
        self.refit_tolerance = float(refit_tolerance)
        self._fits = 0
        self.last_fit: str | None = None
        if not 0.0 <= float(sample_scale) < float("inf"):
            raise ConfigError(f"node {name!r}: sample_scale={sample_scale!r} must be >= 0")
        self.sample_scale = float(sample_scale)
        self.delta = bool(delta)
        self.delta_dims = list(delta_dims) if delta_dims is not None else None
        self.angle_dims = list(angle_dims)
        self.max_points = max_points
        if max_points is not None and int(max_points) < 1:
            raise ConfigError(f"node {name!r}: max_points={max_points!r} must be >= 1")
        from gpreps.models.gp import gp_factory

        self.gp_factory = gp_factory(gp, name)  # builds one GP: bad options fail now
        self.model = None
        self._cache = None
        self._workspace = None
        self._D = None

    def _base(self, X: torch.Tensor) -> torch.Tensor:
        idx = self.delta_dims if self.delta_dims is not None else list(range(self._D))
        return X[..., idx]

    def fit(self, X: torch.Tensor, Y: torch.Tensor) -> GPNode:
        X, Y = X.to(torch.float64), Y.to(torch.float64)
        self._D = Y.shape[-1]
        if self.max_points and X.shape[0] > self.max_points:
            keep = torch.linspace(0, X.shape[0] - 1, self.max_points).round().long()
            X, Y = X[keep], Y[keep]
        target = Y - self._base(X) if self.delta else Y
        previous = self.model if self.warm_start else None
        if previous is None:
            model, kind = self.gp_factory(name=self.name).fit(X, target), "scratch"
        else:
            model = self.gp_factory(name=self.name).fit(X, target, init=previous)
            kind = "warm" if getattr(model, "warm_started", False) else "scratch"
            prev_loss = getattr(previous, "final_loss", None)
            periodic = self._fits % self.refit_every == 0
            dropped = prev_loss is not None and model.final_loss > prev_loss + self.refit_tolerance
            if kind == "warm" and (periodic or dropped):
                cold = self.gp_factory(name=self.name).fit(X, target)
                kind = "warm+scratch"
                if cold.final_loss < model.final_loss:
                    model = cold
        self._fits += 1
        self.model, self.last_fit = model, kind
        self._cache = self.model.cache
        return self

    def state_dict(self) -> dict[str, Any]:
        """With ``warm_start``: the last fit's predictive cache, evidence and the fit count, so
        that a resumed run's next fit warm-starts (and refits from scratch) exactly as the
        uninterrupted run's would; without it nothing (every fit starts from scratch)."""
        if not self.warm_start or self.model is None:
            return {}
        return {
            "cache": self.model.state_dict(),
            "final_loss": float(self.model.final_loss),
            "fits": int(self._fits),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not state or not self.warm_start:
            return
        from gpreps.models.gp import SparseGP

        try:
            model = SparseGP.from_cache(state["cache"], name=self.name)
            model.final_loss = float(state["final_loss"])
            fits = int(state["fits"])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelFitError(f"node {self.name!r}: a malformed checkpointed model ({e})") from e
        self.model, self._fits, self.last_fit = model, fits, None
        self._cache, self._workspace = model.cache, None
        self._D = model.cache.output_dim

    def to(self, dtype=None, device=None) -> GPNode:
        if self.model is None:
            raise ModelFitError(f"node {self.name!r} is used before it was fitted")
        self._cache = self.model.cache.to(dtype=dtype, device=device)
        self._workspace = None
        return self

    def predict(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from gpreps.models.gp.cache import cached_predict

        if self._cache is None:
            raise ModelFitError(f"node {self.name!r} is used before it was fitted")
        mean, var = cached_predict(self._cache, X)
        if self.delta:
            mean = mean + self._base(X)
        return mean, var

    def sample(self, X: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        from gpreps.models.gp.cache import PredictWorkspace, sample_predictive

        if self._cache is None:
            raise ModelFitError(f"node {self.name!r} is used before it was fitted")
        if self._workspace is None:
            self._workspace = PredictWorkspace()  # scratch buffers reused across steps
        y = sample_predictive(
            self._cache, X, noise, workspace=self._workspace, scale=self.sample_scale
        )  # sample_scale 0: the mean alone, no variance computed
        if self.delta:
            y = y + self._base(X)
        if self.angle_dims:
            a = y[..., self.angle_dims]
            y = y.clone()
            y[..., self.angle_dims] = torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi
        return y


class ForwardModelGraph:
    """Named nodes fitted together from the episode store.

    Args:
        nodes: name -> Node (from YAML; each key must be a node the task's rollout uses). A
            node set to None (``null`` in YAML) is left out, so that a graph's YAML can derive
            from another's and drop one of its nodes (``conf/model/hockey_displacement.yaml``).
    """

    def __init__(self, nodes: Mapping[str, Node]) -> None:
        self.nodes = {name: node for name, node in nodes.items() if node is not None}
        for name, node in self.nodes.items():
            node.name = name
        self.fit_seconds: dict[str, float] = {}  # of the last fit, per node
        #: of the last fit: fit_<node>_iterations (optimiser iterations run) and, for
        #: GPNodes, fit_<node>_warm (1: warm-started, 0: from scratch)
        self.fit_info: dict[str, float] = {}

    def __getitem__(self, name: str) -> Node:
        try:
            return self.nodes[name]
        except KeyError:
            raise ModelFitError(
                f"the forward-model graph has no node {name!r}; it has {sorted(self.nodes)}"
            ) from None

    def check(self, names, owner: str = "the task") -> None:
        """ConfigError unless the graph's nodes are exactly ``names`` (the task's
        ``model_nodes``)."""
        if set(self.nodes) != set(names):
            raise ConfigError(
                f"the forward-model graph (conf/model/) has nodes {sorted(self.nodes)}, but "
                f"{owner} uses {sorted(names)}"
            )

    def fit(self, data: Mapping[str, tuple[torch.Tensor, torch.Tensor]]) -> ForwardModelGraph:
        """Fit every node on its ``data[name] = (X (N, d), Y (N, D))``; the seconds each took
        are in ``fit_seconds``."""
        self.check(data.keys(), "the training data")
        for name, node in self.nodes.items():
            X, Y = data[name]
            finite = torch.isfinite(X).all(-1) & torch.isfinite(Y).all(-1)
            if not bool(finite.all()):
                log.warning("node %s: dropping %d non-finite rows", name, int((~finite).sum()))
                X, Y = X[finite], Y[finite]
            if X.shape[0] == 0:
                raise ModelFitError(f"node {name!r} has no finite training data")
            t0 = time.perf_counter()
            node.fit(X, Y)
            self.fit_seconds[name] = time.perf_counter() - t0
            model = getattr(node, "model", None)
            if getattr(model, "iterations_run", None) is not None:
                self.fit_info[f"fit_{name}_iterations"] = float(model.iterations_run)
            if getattr(node, "last_fit", None) is not None:
                self.fit_info[f"fit_{name}_warm"] = float(node.last_fit == "warm")
        return self

    def state_dict(self) -> dict[str, Any]:
        """Per node, what its next fit builds on (:meth:`Node.state_dict`)."""
        return {name: node.state_dict() for name, node in self.nodes.items()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for name, node_state in state.items():
            if name in self.nodes:
                self.nodes[name].load_state_dict(node_state)

    def to(self, dtype=None, device=None) -> ForwardModelGraph:
        for node in self.nodes.values():
            node.to(dtype=dtype, device=device)
        return self
