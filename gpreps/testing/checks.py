"""Contract checks for tasks, forward-model nodes and graphs, and upper-level policies.

Each check raises AssertionError whose message starts with the rule that is broken (the bugs
below all trained silently to a much worse policy before these checks existed). Exceptions the
task raises inside a check are reported the same way, naming the call.

The contract :func:`check_task` checks, without knowing the task:

Randomness
    All of ``simulate``'s and ``execute``'s randomness comes from the ``generator`` argument:
    the same inputs and generator seed give the same outcome (*seeded*). A task is *noisy* when
    two generator seeds give different outcomes, *noise-free* otherwise. A noisy task draws the
    noise of every item of a batch apart: two identical ``(context, omega)`` items in one batch
    get different outcomes (*noise per item*, not one draw shared by the batch).
Batched == per item
    Item ``k`` of ``simulate(contexts, omegas, g)`` depends on ``contexts[k]``, ``omegas[k]``
    and its own noise only. Noise-free: it equals ``execute(contexts[k], omegas[k], g')`` for any
    ``g'``. Noisy: it has the distribution of ``execute(contexts[k], omegas[k], g')`` over
    seeds ``g'`` (checked on ``samples`` draws of each: every outcome entry's mean agrees
    within 6 standard errors). The Trainer relies on both: it runs real episodes one by one with
    ``execute`` (or, with ``batch_execution``, as one ``simulate`` batch) and evaluates with a
    batched ``simulate``.
``batch_execution``
    Only for a noise-free simulator: the Trainer runs the batch with the first episode's
    generator, so a noisy batch would not repeat after a resume.
``outcome_depends_on_context = False``
    The same omegas and generator give the same outcome under other contexts (REPS + extra
    context re-scores one real outcome for many contexts).
Scoring
    ``reward``/``error``/``flags``/``metrics`` accept any leading shape, no batch dimension
    included: ``(B,)``, ``(2, B/2)`` and one unbatched item score the same; an episode built from
    an outcome survives the store's serialisation.
Model-based (:class:`~gpreps.tasks.base.ModelBasedTask`)
    ``model_nodes`` names at least one node, once each; ``node_data(name, ...)`` gives every
    node ``X (n, d)``, ``Y (n, D)`` with ``n >= 1`` and the same ``d``, ``D`` from one episode as
    from several; and :func:`check_model` (run by ``check_task`` with the given graph, or a
    small least-squares graph) holds. A plain :class:`~gpreps.tasks.base.Task` that defines
    ``node_data``/``rollout``/``model_nodes`` is refused (GPREPS needs a ModelBasedTask).

:func:`check_model` (the rollout through a graph fitted on the task's own ``node_data``):
``rollout`` returns fields ``(M, L, ...)`` (the trailing shape of ``simulate``'s) that
``reward`` scores as ``(M, L)``; uses every node of ``model_nodes`` with inputs of the ``d``
its ``node_data`` gives; is seeded; does not share one noise draw across the ``L``
trajectories; and keeps each sample's context and omega: with every node replaced by its
predictive mean (a deterministic graph), the ``L`` trajectories of a sample agree and permuting
the ``(context, omega)`` samples permutes the outcome the same way (and, with
``outcome_depends_on_context = False``, the outcome does not change with the contexts).

:func:`check_node`: a node fitted on ``X (n, d)``, ``Y (n, D)`` predicts ``mean``, ``var``
``(B..., D)`` (var >= 0) over any leading shape and samples ``(B..., D)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch

from gpreps.data import Episode
from gpreps.models.graph import ForwardModelGraph, Node
from gpreps.tasks.base import ModelBasedTask

#: standard errors two sample means may differ by in the statistical comparisons
Z_TOLERANCE = 6.0
_MODEL_METHODS = ("model_nodes", "node_data", "rollout")


# -- helpers --------------------------------------------------------------------------------
def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _call(what: str, fn: Callable, *args, **kwargs):
    """``fn(*args)``; an exception becomes an AssertionError naming ``what``."""
    try:
        return fn(*args, **kwargs)
    except AssertionError:
        raise
    except Exception as e:
        raise AssertionError(f"{what} raised {type(e).__name__}: {e}") from e


def _rtol(*ts: torch.Tensor) -> float:
    """Round-off tolerance of the least precise of ``ts`` (1e-6 in float64, 1e-3 below)."""
    low = any(t.is_floating_point() and torch.finfo(t.dtype).bits <= 32 for t in ts)
    return 1e-3 if low else 1e-6


def _diff(a: torch.Tensor, b: torch.Tensor) -> str | None:
    """None if ``a`` and ``b`` agree (shape, values up to round-off, nan where nan), else why."""
    if tuple(a.shape) != tuple(b.shape):
        return f"shape {tuple(a.shape)} != {tuple(b.shape)}"
    if a.numel() == 0:
        return None
    rtol = _rtol(a, b)
    a, b = a.detach().to(torch.float64), b.detach().to(torch.float64)
    finite = torch.isfinite(a) & torch.isfinite(b)
    same_special = (a == b) | (torch.isnan(a) & torch.isnan(b))
    scale = float(b[finite].abs().max()) if bool(finite.any()) else 1.0
    tol = rtol * (1.0 + scale)
    bad = ~(same_special | (finite & ((a - b).abs() <= tol)))
    if not bool(bad.any()):
        return None
    i = tuple(int(j) for j in torch.nonzero(bad)[0])
    n = f"{int(bad.sum())} of {bad.numel()} entries differ"
    return f"{n}, e.g. at {i}: {float(a[i])!r} != {float(b[i])!r}"


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return _diff(a, b) is None


def _outcome_diff(a: Mapping, b: Mapping) -> str | None:
    if set(a) != set(b):
        return f"fields {sorted(a)} != {sorted(b)}"
    for k in a:
        d = _diff(a[k], b[k])
        if d is not None:
            return f"field {k!r}: {d}"
    return None


def _expect_same(a: Mapping, b: Mapping, rule: str) -> None:
    d = _outcome_diff(a, b)
    if d is not None:
        raise AssertionError(f"{rule} ({d})")


def _item(outcome: Mapping, k) -> dict[str, torch.Tensor]:
    return {f: v[k] for f, v in outcome.items()}


def _distribution_diff(a: Mapping, b: Mapping) -> str | None:
    """Why the draws ``a[f] (n, ...)`` and ``b[f] (n', ...)`` do not look alike: some entry's
    means differ by more than ``Z_TOLERANCE`` standard errors (entries non-finite in any draw
    are skipped)."""
    for f in a:
        x, y = a[f].detach().to(torch.float64), b[f].detach().to(torch.float64)
        if tuple(x.shape[1:]) != tuple(y.shape[1:]):
            return f"field {f!r}: shape {tuple(x.shape[1:])} != {tuple(y.shape[1:])}"
        ok = torch.isfinite(x).all(0) & torch.isfinite(y).all(0)
        x, y = torch.where(ok, x, 0.0), torch.where(ok, y, 0.0)
        mx, my = x.mean(0), y.mean(0)
        se = (x.var(0) / x.shape[0] + y.var(0) / y.shape[0]).sqrt()
        scale = float(torch.maximum(mx.abs(), my.abs()).max()) if mx.numel() else 0.0
        tol = Z_TOLERANCE * se + 1e-9 * (1.0 + scale)
        bad = ok & ((mx - my).abs() > tol)
        if bool(bad.any()):
            i = tuple(int(j) for j in torch.nonzero(bad)[0])
            return (
                f"field {f!r} at {i}: mean {float(mx[i]):.6g} != {float(my[i]):.6g} "
                f"(standard error {float(se[i]):.3g})"
            )
    return None


# -- policies -------------------------------------------------------------------------------
def check_policy(policy, context_dim: int, omega_dim: int, batch: tuple = (3, 4)) -> None:
    """Shapes over leading batch dims, seeded sampling repeats, state_dict round-trip."""
    c = torch.rand(*batch, context_dim, dtype=torch.float64, generator=_gen(0))
    for name in ("mean", "sample"):
        out = getattr(policy, name)(c) if name == "mean" else policy.sample(c, _gen(1))
        if tuple(out.shape) != (*batch, omega_dim):
            raise AssertionError(
                f"policy.{name} returned {tuple(out.shape)}, expected {(*batch, omega_dim)}"
            )
    d = _diff(policy.sample(c, _gen(1)), policy.sample(c, _gen(1)))
    if d is not None:
        raise AssertionError(f"seeded policy.sample must repeat ({d})")
    clone = type(policy).from_state_dict(policy.state_dict())
    d = _diff(clone.mean(c), policy.mean(c))
    if d is not None:
        raise AssertionError(f"the policy must survive a state_dict round-trip ({d})")


# -- tasks ----------------------------------------------------------------------------------
def check_task(task, batch: int = 4, seed: int = 0, graph=None, samples: int = 32) -> None:
    """Check a Task against its contract (see the module docstring for the rules).

    Args:
        task: the task.
        batch: items per simulated batch (even, >= 2, for the ``(2, B/2)`` scoring check).
        seed: the root of the checks' generators.
        graph: for a ModelBasedTask, the forward-model graph :func:`check_model` fits (default:
            one least-squares node per ``model_nodes`` entry); for a plain Task, a graph means
            "this task is meant for GPREPS" and is refused.
        samples: draws per item for a noisy task's batched == per-item comparison (``batch *
            samples`` calls of ``execute``).
    """
    if batch < 2 or batch % 2:
        raise ValueError(f"check_task: batch={batch} must be even and >= 2")
    if samples < 2:
        raise ValueError(f"check_task: samples={samples} must be >= 2")
    C, W = task.context_dim, task.omega_dim
    if len(task.context_names) != C:
        raise AssertionError("context_names must name every context dimension")
    ctx = _call("sample_contexts", task.sample_contexts, batch, _gen(seed))
    if tuple(ctx.shape) != (batch, C):
        raise AssertionError(f"sample_contexts gave {tuple(ctx.shape)}, expected {(batch, C)}")
    inside = (ctx >= task.context_low - 1e-12) & (ctx <= task.context_high + 1e-12)
    if not bool(inside.all()):
        raise AssertionError("sample_contexts left the context box")
    ev = _call("eval_contexts", task.eval_contexts)
    if ev.ndim != 2 or ev.shape[1] != C:
        raise AssertionError(f"eval_contexts gave {tuple(ev.shape)}, expected (E, {C})")
    policy = task.initial_policy()
    if (policy.context_dim, policy.omega_dim) != (C, W):
        raise AssertionError("initial_policy dimensions do not match the task")
    check_policy(policy, C, W)
    # distinct items: an isotropic initial policy has the same mean omega for every context
    omegas = policy.sample(ctx, _gen(seed + 9)).to(torch.float64)

    # randomness: seeded, noisy or not
    def simulate(c, w, s, what="simulate"):
        return _call(what, task.simulate, c, w, _gen(s))

    out1 = simulate(ctx, omegas, seed + 1)
    if not isinstance(out1, Mapping) or not out1:
        raise AssertionError(f"simulate must return a dict of tensors, got {type(out1).__name__}")
    for k, v in out1.items():
        if not torch.is_tensor(v) or v.ndim < 1 or v.shape[0] != batch:
            shape = tuple(v.shape) if torch.is_tensor(v) else type(v).__name__
            raise AssertionError(f"outcome field {k!r} has no leading batch dim {batch}: {shape}")
    # one call first: another seed (and, for a context-free outcome, other contexts) giving the
    # same outcome shows a seeded, noise-free (context-free) simulator; otherwise find out which
    free = not task.outcome_depends_on_context
    other = _call("sample_contexts", task.sample_contexts, batch, _gen(seed + 5))
    noisy, context_diff = False, None
    if _outcome_diff(simulate(other if free else ctx, omegas, seed + 2), out1) is not None:
        _expect_same(
            simulate(ctx, omegas, seed + 1),
            out1,
            "seeded simulate must repeat: all randomness must come from the generator argument",
        )
        noisy = not free or _outcome_diff(simulate(ctx, omegas, seed + 2), out1) is not None
        if free:
            context_diff = _outcome_diff(simulate(other, omegas, seed + 1), out1)
    if noisy and getattr(task, "batch_execution", False):
        raise AssertionError(
            "batch_execution=True needs a noise-free simulator (simulate changed with the "
            "generator): the Trainer runs the batch with the first episode's generator, so a "
            "resumed run would not repeat it; set batch_execution = False"
        )

    # batched == per item
    def execute(k, s):
        one, duration = _call("execute", task.execute, ctx[k], omegas[k], _gen(s))
        if set(one) != set(out1):
            raise AssertionError(f"execute's fields {sorted(one)} != simulate's {sorted(out1)}")
        return one, duration

    if not noisy:
        for k in reversed(range(batch)):
            one, duration = execute(k, seed + 100 + k)
            _expect_same(
                one,
                _item(out1, k),
                f"batched simulate must equal per-item execute (item {k} of a noise-free task)",
            )
    else:
        one, duration = execute(0, seed + 3)
        _expect_same(
            execute(0, seed + 3)[0],
            one,
            "seeded execute must repeat: all randomness must come from the generator argument",
        )
        rep = simulate(ctx.repeat(samples, 1), omegas.repeat(samples, 1), seed + 4)
        for k in range(batch):
            copies = {f: v[k::batch] for f, v in rep.items()}  # item k at k, k + B, ...
            draws = [execute(k, seed + 1000 + samples * k + i)[0] for i in range(samples)]
            alone = {f: torch.stack([d[f] for d in draws]) for f in out1}
            varies = any(not _same(v, v[:1].expand_as(v)) for v in alone.values())
            shared = all(_same(v, v[:1].expand_as(v)) for v in copies.values())
            if varies and shared:
                raise AssertionError(
                    f"noise must be drawn per item, not shared by the batch: {samples} copies "
                    f"of item {k} in one simulate batch got the same outcome, though execute "
                    "with other generators differs"
                )
            d = _distribution_diff(copies, alone)
            if d is not None:
                raise AssertionError(
                    f"batched simulate must equal per-item execute in distribution (item {k}, "
                    f"{samples} draws each; {d})"
                )

    if context_diff is not None:
        raise AssertionError(
            "outcome_depends_on_context=False, but the outcome changed with the context for the "
            f"same omegas and generator ({context_diff}); set outcome_depends_on_context = True"
        )

    _check_scores(task, out1, ctx)

    # an episode (``one``: item 0 executed alone) survives the store
    ep = Episode(0, ctx[0], omegas[0], float(task.reward(one, ctx[0])), one, duration=duration)
    back = Episode.from_dict(ep.to_dict())
    _expect_same(back.outcome, one, "an outcome must survive the store's serialisation")

    # the forward-model contract
    if isinstance(task, ModelBasedTask):
        _check_model(task, graph, ctx, omegas, out1, seed=seed)
    else:
        _refuse_plain(task, graph is not None)


def _check_scores(task, out: Mapping, ctx: torch.Tensor) -> None:
    """reward/error/flags/metrics over (B,), (2, B/2) and one unbatched item."""
    B, C = ctx.shape
    half = {k: v.reshape(2, B // 2, *v.shape[1:]) for k, v in out.items()}
    c2 = ctx.reshape(2, B // 2, C)
    for name in ("error", "reward", "flags", "metrics"):  # reward often calls error
        fn = getattr(task, name)
        full = _call(f"{name} over leading shape ({B},)", fn, out, ctx)
        shaped = _call(f"{name} over leading shape (2, {B // 2})", fn, half, c2)
        single = _call(f"{name} of one unbatched item", fn, _item(out, 0), ctx[0])
        if name in ("reward", "error"):
            full, shaped, single = {name: full}, {name: shaped}, {name: single}
        elif set(shaped) != set(full) or set(single) != set(full):
            raise AssertionError(f"{name} must give the same keys for any leading shape")
        for k, v in full.items():
            what = name if name in ("reward", "error") else f"{name}[{k!r}]"
            if not torch.is_tensor(v) or tuple(v.shape) != (B,):
                shape = tuple(v.shape) if torch.is_tensor(v) else type(v).__name__
                raise AssertionError(f"{what} gave {shape}, expected ({B},)")
            d = _diff(shaped[k].reshape(-1).to(v.dtype), v) if shaped[k].numel() == B else "size"
            if d is not None or tuple(shaped[k].shape) != (2, B // 2):
                raise AssertionError(
                    f"{what} must score each item on its own: over leading shape (2, {B // 2}) "
                    f"it gave {tuple(shaped[k].shape)} and not the values over ({B},) ({d})"
                )
            if tuple(single[k].shape) != () or not _same(single[k].to(v.dtype), v[0]):
                raise AssertionError(
                    f"{what} must score each item on its own: one unbatched item gave "
                    f"{single[k].tolist()!r}, the batch {v[0].tolist()!r}"
                )


def _refuse_plain(task, asked: bool) -> None:
    """A plain Task may not look like (or be used as) a model-based one."""
    defined = [m for m in _MODEL_METHODS if hasattr(task, m)]
    if asked or defined:
        what = f"defines {', '.join(defined)}" if defined else "was given a forward-model graph"
        raise AssertionError(
            f"{type(task).__name__} {what}, but is a plain Task, not a ModelBasedTask: GPREPS "
            "(the model source) needs model_nodes, node_data(name, contexts, omegas, outcome) and "
            "rollout(graph, contexts, omegas, L, generator); subclass "
            "gpreps.tasks.base.ModelBasedTask"
        )


# -- forward models -------------------------------------------------------------------------
class _LeastSquaresNode(Node):
    """The default node of :func:`check_model`: affine least squares, residual variance."""

    def fit(self, X: torch.Tensor, Y: torch.Tensor) -> _LeastSquaresNode:
        A = torch.cat([X, torch.ones_like(X[:, :1])], -1).to(torch.float64)
        Y = Y.to(torch.float64)
        self.coef = torch.linalg.lstsq(A, Y, driver="gelsd").solution
        self.var = ((A @ self.coef - Y) ** 2).mean(0) + 1e-12
        return self

    def to(self, dtype=None, device=None) -> _LeastSquaresNode:
        if dtype is not None:
            self.coef, self.var = self.coef.to(dtype), self.var.to(dtype)
        return self

    def predict(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        coef = self.coef.to(X)
        mean = X @ coef[:-1] + coef[-1]
        return mean, self.var.to(X).expand_as(mean)


class _Probe(Node):
    """Wraps a fitted node: checks the inputs have the ``d`` columns of its training data and
    counts the calls; ``mean_only`` samples the predictive mean (a deterministic node)."""

    def __init__(self, name: str, node: Node, d: int, mean_only: bool) -> None:
        self.node, self.d, self.mean_only, self.calls = node, d, mean_only, 0
        self.name = name

    def __getattr__(self, name):
        if name in ("node", "d", "mean_only", "calls"):
            raise AttributeError(name)
        return getattr(self.node, name)

    def _input(self, X) -> None:
        self.calls += 1
        if not torch.is_tensor(X) or X.ndim < 1 or X.shape[-1] != self.d:
            shape = tuple(X.shape) if torch.is_tensor(X) else type(X).__name__
            raise AssertionError(
                f"rollout feeds node {self.name!r} inputs {shape}, but its node_data X has "
                f"d = {self.d} columns"
            )

    def fit(self, X, Y):
        self.node.fit(X, Y)
        return self

    def to(self, dtype=None, device=None):
        self.node.to(dtype=dtype, device=device)
        return self

    def predict(self, X):
        self._input(X)
        return self.node.predict(X)

    def sample(self, X, noise):
        self._input(X)
        return self.node.predict(X)[0] if self.mean_only else self.node.sample(X, noise)


def default_graph(task) -> ForwardModelGraph:
    """One affine least-squares node per ``task.model_nodes`` (fast, for the checks)."""
    return ForwardModelGraph({name: _LeastSquaresNode() for name in task.model_nodes})


def check_node(node: Node, X: torch.Tensor, Y: torch.Tensor) -> None:
    """Fit ``node`` on ``X (n, d)``, ``Y (n, D)`` and check what it predicts and samples."""
    _call(f"node {getattr(node, 'name', '?')!r}: fit", node.fit, X, Y)
    _check_fitted_node(getattr(node, "name", "node"), node, X, Y.shape[-1])


def _check_fitted_node(name: str, node: Node, X: torch.Tensor, D: int) -> None:
    x = X[: min(len(X), 6)]
    k, d = x.shape
    mean, var = _call(f"node {name!r}: predict", node.predict, x)
    for what, t in (("mean", mean), ("variance", var)):
        if tuple(t.shape) != (k, D):
            raise AssertionError(
                f"node {name!r}: predict's {what} for X ({k}, {d}) is {tuple(t.shape)}, "
                f"expected ({k}, {D})"
            )
    if bool((var < 0).any()):
        raise AssertionError(f"node {name!r}: predict gave a negative variance")
    if k >= 2:
        k2 = k - k % 2
        m2, _ = _call(f"node {name!r}: predict", node.predict, x[:k2].reshape(2, k2 // 2, d))
        d2 = _diff(m2.reshape(k2, -1), mean[:k2])
        if d2 is not None:
            raise AssertionError(
                f"node {name!r}: predict over leading shape (2, {k2 // 2}) must equal predict "
                f"over ({k2},) ({d2})"
            )
    noise = torch.randn(k, D, generator=_gen(0), dtype=x.dtype)
    y = _call(f"node {name!r}: sample", node.sample, x, noise)
    if tuple(y.shape) != (k, D):
        raise AssertionError(f"node {name!r}: sample gave {tuple(y.shape)}, expected ({k}, {D})")


def _check_model_nodes(task) -> tuple[str, ...]:
    nodes = tuple(task.model_nodes)
    if not nodes:
        raise AssertionError(
            f"{type(task).__name__}.model_nodes is empty: a ModelBasedTask names the nodes its "
            "rollout uses (conf/model/<task>.yaml defines exactly these)"
        )
    if len(set(nodes)) != len(nodes) or not all(isinstance(n, str) for n in nodes):
        raise AssertionError(f"model_nodes {nodes} must be distinct names")
    return nodes


def _node_data(task, contexts, omegas, outcome) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{node: (X, Y)}`` from ``node_data``, each checked to be ``(n, d)``, ``(n, D)``."""
    data = {}
    for name in _check_model_nodes(task):
        what = f"node_data({name!r}, contexts, omegas, outcome)"
        res = _call(what, task.node_data, name, contexts, omegas, outcome)
        if not (
            isinstance(res, (tuple, list)) and len(res) == 2 and all(map(torch.is_tensor, res))
        ):
            raise AssertionError(f"{what} returned {type(res).__name__}, expected (X, Y)")
        X, Y = res
        if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0] or X.shape[0] == 0:
            raise AssertionError(
                f"{what} gave X {tuple(X.shape)}, Y {tuple(Y.shape)}: expected X (n, d) and "
                "Y (n, D) with the same n >= 1"
            )
        if not (X.is_floating_point() and Y.is_floating_point()):
            raise AssertionError(f"{what} must give floating-point X and Y")
        finite = torch.isfinite(X).all(-1) & torch.isfinite(Y).all(-1)
        if not bool(finite.any()):
            raise AssertionError(f"{what} has no finite row")
        data[name] = (X, Y)
    return data


def check_model(task, graph=None, episodes: int = 4, seed: int = 0, M: int = 4, L: int = 3):
    """Fit ``graph`` (default: :func:`default_graph`) on ``episodes`` simulated episodes of the
    task's initial policy and check ``node_data`` and ``rollout`` (module docstring)."""
    if not isinstance(task, ModelBasedTask):
        _refuse_plain(task, True)
    ctx = _call("sample_contexts", task.sample_contexts, episodes, _gen(seed))
    omegas = task.initial_policy().sample(ctx, _gen(seed + 1)).to(torch.float64)
    out = _call("simulate", task.simulate, ctx, omegas, _gen(seed + 2))
    _check_model(task, graph, ctx, omegas, out, seed=seed, M=M, L=L)


def _check_model(task, graph, ctx, omegas, out, seed: int, M: int = 4, L: int = 3) -> None:
    if M < 3 or L < 2:
        raise ValueError(f"check_model: M={M} must be >= 3 and L={L} >= 2")
    nodes = _check_model_nodes(task)
    data = _node_data(task, ctx, omegas, out)
    first = _node_data(task, ctx[:1], omegas[:1], _item(out, slice(0, 1)))
    for name in nodes:
        (X, Y), (X1, Y1) = data[name], first[name]
        if X1.shape[1:] != X.shape[1:] or Y1.shape[1:] != Y.shape[1:] or len(X1) > len(X):
            raise AssertionError(
                f"node_data({name!r}) gave X {tuple(X1.shape)}, Y {tuple(Y1.shape)} from one "
                f"episode but X {tuple(X.shape)}, Y {tuple(Y.shape)} from {len(ctx)}: the "
                "columns d, D must not depend on the number of episodes"
            )
    td = _call("training_data", task.training_data, ctx, omegas, out)
    if set(td) != set(nodes):
        raise AssertionError(f"training_data gave nodes {sorted(td)}, model_nodes {list(nodes)}")
    graph = default_graph(task) if graph is None else graph
    _call("graph.check(model_nodes)", graph.check, nodes, f"{type(task).__name__}.model_nodes")
    _call("graph.fit(task.training_data(...))", graph.fit, td)
    graph.to(dtype=torch.float64)
    for name in nodes:
        _check_fitted_node(
            name, graph[name], data[name][0].to(torch.float64), data[name][1].shape[1]
        )

    # rollout inputs: M distinct (context, omega) samples
    c = _call("sample_contexts", task.sample_contexts, M, _gen(seed + 7))
    w = task.initial_policy().sample(c, _gen(seed + 8)).to(torch.float64)

    def rollout(mean_only: bool, s: int, contexts=c, omegas=w, n=L):
        probes = {n: _Probe(n, graph[n], data[n][0].shape[1], mean_only) for n in nodes}
        res = _call(
            "rollout", task.rollout, ForwardModelGraph(probes), contexts, omegas, n, _gen(s)
        )
        return res, probes

    pred, probes = rollout(False, seed + 9)
    if not isinstance(pred, Mapping) or not pred:
        raise AssertionError(f"rollout must return a dict of tensors, got {type(pred).__name__}")
    for k, v in pred.items():
        if k not in out:
            raise AssertionError(f"rollout's field {k!r} is not an outcome field {sorted(out)}")
        want = (M, L, *out[k].shape[1:])
        if not torch.is_tensor(v) or tuple(v.shape) != want:
            shape = tuple(v.shape) if torch.is_tensor(v) else type(v).__name__
            raise AssertionError(f"rollout's field {k!r} is {shape}, expected (M, L, ...) = {want}")
    r = _call("reward of the rollout's outcome", task.reward, pred, c[:, None].expand(M, L, -1))
    if tuple(r.shape) != (M, L):
        raise AssertionError(
            f"reward of the rollout's outcome is {tuple(r.shape)}, expected {(M, L)}"
        )
    for name, p in probes.items():
        if not p.calls:
            raise AssertionError(f"rollout never uses node {name!r} of model_nodes {list(nodes)}")
    _expect_same(
        rollout(False, seed + 9)[0],
        pred,
        "seeded rollout must repeat: all randomness must come from the generator argument",
    )
    if _outcome_diff(rollout(False, seed + 10)[0], pred) is not None:  # noisy nodes
        if all(_same(v, v[:, :1].expand_as(v)) for v in pred.values()):
            raise AssertionError(
                "rollout must draw noise per trajectory: the L trajectories of every sample "
                "are identical though the rollout changes with the generator"
            )

    # each sample keeps its context and omega: nodes replaced by their predictive means
    mean_a = rollout(True, seed + 9)[0]
    for k, v in mean_a.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).any()):
            raise AssertionError(
                f"rollout through the fitted nodes' means gave no finite entry of {k!r}, so the "
                "samples cannot be compared: pass a graph that fits the task (graph=...)"
            )
    perm = torch.cat([torch.arange(2, M), torch.tensor([1, 0])])
    rule = "rollout mixes up the samples: trajectory l of sample j must use contexts[j], omegas[j]"
    if _outcome_diff(rollout(True, seed + 10)[0], mean_a) is None:  # deterministic
        for k, v in mean_a.items():
            d = _diff(v, v[:, :1].expand_as(v))
            if d is not None:
                raise AssertionError(
                    f"{rule} (with noise-free nodes the L trajectories of one sample differ: "
                    f"field {k!r}: {d})"
                )
        _expect_same(
            rollout(True, seed + 9, c[perm], w[perm])[0],
            _item(mean_a, perm),
            f"{rule} (permuting the samples did not permute the outcome, noise-free nodes)",
        )
        if not task.outcome_depends_on_context:
            other = _call("sample_contexts", task.sample_contexts, M, _gen(seed + 11))
            d = _outcome_diff(rollout(True, seed + 9, other)[0], mean_a)
            if d is not None:
                raise AssertionError(
                    "outcome_depends_on_context=False, but rollout's outcome changed with the "
                    f"context for the same omegas (noise-free nodes; {d})"
                )
    else:  # the rollout adds noise of its own: compare distributions over many trajectories
        n = 32
        a = rollout(True, seed + 12, n=n)[0]
        b = rollout(True, seed + 13, c[perm], w[perm], n=n)[0]
        for j in range(M):
            d = _distribution_diff(
                {k: v[perm[j]] for k, v in a.items()}, {k: v[j] for k, v in b.items()}
            )
            if d is not None:
                raise AssertionError(f"{rule} (permuting the samples changed sample {j}; {d})")


class TaskTestCase:
    """Subclass in your tests and set ``make_task`` (a zero-argument callable) and, for a
    ModelBasedTask, optionally ``make_graph`` (the forward-model graph to check it with)."""

    make_task = None
    make_graph = None

    def test_task_contract(self):
        graph = type(self).make_graph() if type(self).make_graph is not None else None
        check_task(type(self).make_task(), graph=graph)
