"""Contract checks for tasks, forward-model nodes and graphs, and upper-level policies.

Each check raises AssertionError whose message names the promise that is broken and the
method that broke it (the bugs below all trained silently to a much worse policy, or failed
episodes without a reason, before these checks existed). Exceptions the task raises inside a
check are reported the same way, naming the call. ``check_task`` and ``check_model`` return a
:class:`ContractReport`, ``{promise: "ok" | "not checked: why" | "warning: what"}``; what a
check cannot decide for a task is said there and as a :class:`ContractNotChecked` warning,
never passed silently.

The contract (:class:`~gpreps.tasks.base.Task`, :class:`~gpreps.tasks.base.ModelBasedTask`)
that :func:`check_task` checks, without knowing the task:

Every call of a task's method
    leaves its arguments as they were (*Inputs untouched*: compared with copies taken before)
    and no global RNG (``torch``'s, ``numpy``'s, ``random``'s) moved (*Randomness*).
Contexts
    ``sample_contexts`` gives float64 ``(n, C)`` inside the box and repeats for the same
    generator seed; ``eval_contexts`` (E >= 1) and every ``eval_sets`` entry are float64
    ``(n, C)`` inside the box and the same at a second call.
Shapes, dtypes
    ``simulate`` of float64 CPU inputs returns float64 CPU floating-point fields, the same
    fields and trailing shapes for other inputs (a batch spanning the box).
Finite
    The outcome, its reward and its error are finite at every corner of the context box (16
    drawn at random beyond C = 4), its centre and ``batch`` uniform points, with the initial
    policy's mean omegas.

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
    Only for a noise-free simulator, or a noisy one with ``item_generators``: the Trainer runs a
    plain batch with the first episode's generator, so a noisy batch would not repeat after a
    resume.
``item_generators``
    ``simulate`` with a list of generators, one per item, gives item k exactly what
    ``execute(contexts[k], omegas[k], generator[k])`` gives (a generator of the same seed).
``outcome_depends_on_context = False``
    The same omegas and generator give the same outcome under other contexts (REPS + extra
    context re-scores one real outcome for many contexts).
Scoring
    ``reward``/``error``/``flags``/``metrics``/``reward_terms`` accept any leading shape, no
    batch dimension included: ``(B,)``, ``(2, B/2)`` and one unbatched item score the same;
    an episode built from an outcome survives the store's serialisation.
Model-based (:class:`~gpreps.tasks.base.ModelBasedTask`)
    ``model_nodes`` names at least one node, once each; ``node_data(name, ...)`` gives every
    node ``X (n, d)``, ``Y (n, D)`` with ``n >= 1`` and the same ``d``, ``D`` from one episode as
    from several, and the rows of N episodes are those of each episode alone, concatenated in
    episode order (other rows fail; the same distinct rows in another order or number, as a
    placeholder row standing for "no data", are a warning); and :func:`check_model` (run by
    ``check_task`` with the given graph, or a small least-squares graph) holds. A plain
    :class:`~gpreps.tasks.base.Task` that defines ``node_data``/``rollout``/``model_nodes`` is
    refused (GPREPS needs a ModelBasedTask).

:func:`check_model` (the rollout through a graph fitted on the task's own ``node_data``):
``rollout`` returns fields ``(M, L, ...)`` (the trailing shape of ``simulate``'s) that
``reward`` scores as ``(M, L)``; uses every node of ``model_nodes`` with inputs of the ``d``
its ``node_data`` gives; is seeded; does not share one noise draw across the ``L``
trajectories; and keeps each sample's context and omega: with every node replaced by its
predictive mean (a deterministic graph), the ``L`` trajectories of a sample agree and permuting
the ``(context, omega)`` samples permutes the outcome the same way (and, with
``outcome_depends_on_context = False``, the outcome does not change with the contexts); and,
with the graph and the inputs cast to float32, gives float32 fields that ``reward`` scores as
float32 ``(M, L)`` (the roll-out's dtype).

The replay (``node_data`` and ``rollout`` together, which covers whole families of mistakes:
rows of X and Y paired wrongly, a node fed another node's inputs or answer): every node is
replaced by one that memorises its ``node_data`` rows and answers a query with the recorded
``Y`` of the recorded ``X`` it matches, noise off; rolling out the recorded episodes' own
contexts and omegas must then give back their recorded outcome fields, rewards and errors, in
float64 and in float32 (where the fields, the reward ``(M, L)`` and its dtype must be float32
too). A query no recorded row matches is
answered with nan, so the entries computed before any such miss are compared (a shifted row
pairing shows at once, though its tail misses). It cannot decide, and says so, for a rollout
with randomness of its own (start states drawn in the rollout) or one whose every entry
follows a miss; ``replay=False`` turns it off for a rollout that by design is not
the simulator with its learned parts as nodes (hockey's strike ramp and geometric contact).

Not checked: devices (a CUDA rollout), and finiteness for omegas other than the initial
policy's mean.

:func:`check_node`: a node fitted on ``X (n, d)``, ``Y (n, D)`` predicts ``mean``, ``var``
``(B..., D)`` (var >= 0) over any leading shape and samples ``(B..., D)``.
"""

from __future__ import annotations

import itertools
import random
import sys
import warnings
from collections.abc import Callable, Mapping

import torch

from gpreps.data import Episode
from gpreps.data import roundoff_rtol as _rtol
from gpreps.data import tensor_difference as _diff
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


def _global_rng() -> dict:
    """The state of every global RNG a task could draw from (torch's, numpy's, ``random``'s)."""
    state = {"torch.random": torch.random.get_rng_state(), "random": random.getstate()}
    np = sys.modules.get("numpy")
    if np is not None:
        state["numpy.random"] = np.random.get_state()
    return state


def _rng_moved(before: dict, after: dict) -> list[str]:
    moved = []
    for name, a in before.items():
        b = after[name]
        if name == "torch.random":
            same = torch.equal(a, b)
        elif name == "numpy.random":
            same = a[0] == b[0] and (a[1] == b[1]).all() and a[2:] == b[2:]
        else:
            same = a == b
        if not same:
            moved.append(name)
    return moved


def _snapshot(args) -> list:
    """Copies of the tensors in ``args`` (in dicts too), to compare after a call."""
    out = []
    for i, a in enumerate(args):
        if torch.is_tensor(a):
            out.append((f"argument {i + 1}", a, a.detach().clone()))
        elif isinstance(a, Mapping):
            for k, v in a.items():
                if torch.is_tensor(v):
                    out.append((f"argument {i + 1}[{k!r}]", v, v.detach().clone()))
    return out


def _unchanged(now: torch.Tensor, before: torch.Tensor) -> bool:
    if now.shape != before.shape:
        return False
    if now.is_floating_point():
        return bool(((now == before) | (now.isnan() & before.isnan())).all())
    return torch.equal(now, before)


def _task_call(what: str, fn: Callable, *args):
    """``fn(*args)`` for a method of the task: as :func:`_call`, and then its arguments must be
    as they were (*Inputs untouched*) and no global RNG may have moved (*Randomness*)."""
    copies = _snapshot(args)
    rng = _global_rng()
    res = _call(what, fn, *args)
    for name, now, before in copies:
        if not _unchanged(now, before):
            raise AssertionError(
                f"Inputs untouched: {what} modified its {name} in place (the Trainer stores the "
                "contexts and omegas it ran, REPS + extra context scores views of stored "
                "outcomes): work on a copy (x = x.clone(), or out-of-place operations)"
            )
    moved = _rng_moved(rng, _global_rng())
    if moved:
        raise AssertionError(
            f"Randomness: {what} drew from the global RNG ({', '.join(moved)}): seeded {what} "
            "must repeat, so all randomness must come from the generator argument (a resumed "
            "run repeats an uninterrupted one)"
        )
    return res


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
class ContractReport(dict):
    """What :func:`check_task` / :func:`check_model` checked: ``{promise: "ok"}``, or
    ``"not checked: <why>"`` where a check could not decide, or ``"warning: <what>"`` where a
    task keeps the letter of a promise but not all of it (both are also
    :class:`ContractNotChecked` warnings); a broken promise raises AssertionError instead."""

    @property
    def not_checked(self) -> dict[str, str]:
        return {k: v for k, v in self.items() if v != "ok"}

    def skip(self, promise: str, why: str) -> None:
        self[promise] = f"not checked: {why}"
        warnings.warn(f"{promise}: not checked: {why}", ContractNotChecked, stacklevel=3)

    def warn(self, promise: str, what: str) -> None:
        self[promise] = f"warning: {what}"
        warnings.warn(f"{promise}: {what}", ContractNotChecked, stacklevel=3)


class ContractNotChecked(UserWarning):
    """A promise of the task contract that a check could not decide for this task."""


def _box_points(task, n_random: int, seed: int) -> torch.Tensor:
    """Contexts spanning the box: its corners (all of them up to 16, else 16 drawn at random),
    its centre and ``n_random`` uniform points, float64 ``(n, C)``."""
    lo, hi = task.context_low, task.context_high
    C = task.context_dim
    if C == 0:
        return torch.zeros(1, 0, dtype=torch.float64)
    if C <= 4:
        bits = torch.tensor(list(itertools.product([0.0, 1.0], repeat=C)), dtype=torch.float64)
    else:
        bits = torch.randint(0, 2, (16, C), generator=_gen(seed), dtype=torch.float64)
    u = torch.rand(n_random, C, generator=_gen(seed + 1), dtype=torch.float64)
    unit = torch.cat([bits, torch.full((1, C), 0.5, dtype=torch.float64), u])
    return lo + unit * (hi - lo)


def _check_contexts(task, what: str, c, n: int | None = None) -> None:
    """*Contexts*: float64 ``(n, C)`` inside the box."""
    C = task.context_dim
    if not torch.is_tensor(c) or c.ndim != 2 or c.shape[1] != C or (n is not None and len(c) != n):
        shape = tuple(c.shape) if torch.is_tensor(c) else type(c).__name__
        want = f"({n if n is not None else 'n'}, {C})"
        raise AssertionError(f"Contexts: {what} gave {shape}, expected {want}")
    if c.dtype != torch.float64:
        raise AssertionError(f"Contexts: {what} gave {c.dtype}, expected torch.float64")
    if C and len(c):
        tol = 1e-12 * (1.0 + float(torch.cat([task.context_low, task.context_high]).abs().max()))
        inside = (c >= task.context_low - tol) & (c <= task.context_high + tol)
        if not bool(inside.all()):
            i = int(torch.nonzero(~inside.all(-1))[0])
            raise AssertionError(
                f"Contexts: {what} left the context box: row {i} is {c[i].tolist()}, the box "
                f"{task.context_low.tolist()} .. {task.context_high.tolist()}"
            )


def _check_outcome_dtypes(what: str, out: Mapping, dtype: torch.dtype) -> None:
    """*Shapes, dtypes*: every floating-point field in ``dtype``, on the CPU for float64."""
    for k, v in out.items():
        if v.is_floating_point() and v.dtype != dtype:
            raise AssertionError(
                f"Shapes, dtypes: {what} got {dtype} inputs but returned field {k!r} as "
                f"{v.dtype}: compute in the inputs' dtype"
            )
        if dtype == torch.float64 and v.device.type != "cpu":
            raise AssertionError(
                f"Shapes, dtypes: {what} must return CPU tensors; field {k!r} is on {v.device}"
            )


def _check_finite(task, what: str, out: Mapping, contexts: torch.Tensor) -> None:
    """*Finite*: the outcome, its reward and its error at every one of ``contexts``."""
    for k, v in out.items():
        if v.is_floating_point() or v.is_complex():
            bad = ~torch.isfinite(v).reshape(len(v), -1).all(-1)
            if bool(bad.any()):
                i = int(torch.nonzero(bad)[0])
                raise AssertionError(
                    f"Finite: {what}'s outcome field {k!r} is non-finite for {int(bad.sum())} of "
                    f"{len(v)} contexts spanning the box (corners, centre, random points), e.g. "
                    f"context {contexts[i].tolist()}: the outcome must be finite over the whole "
                    "box (the Trainer stores a non-finite episode as failed, never learned from)"
                )
    for name in ("reward", "error"):
        r = _task_call(f"{name} of {what}'s outcome", getattr(task, name), out, contexts)
        bad = ~torch.isfinite(r)
        if bool(bad.any()):
            i = int(torch.nonzero(bad.reshape(-1))[0])
            raise AssertionError(
                f"Finite: {name} of {what}'s outcome is {float(r.reshape(-1)[i])!r} at context "
                f"{contexts[i].tolist()} ({int(bad.sum())} of {r.numel()} contexts spanning the "
                f"box): {name} must be finite over the whole box"
            )


def check_task(
    task, batch: int = 4, seed: int = 0, graph=None, samples: int = 32, replay: bool = True
) -> ContractReport:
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
        replay: run the replay of :func:`check_model` (module docstring); False for a rollout
            that by design is not the simulator with its learned parts as nodes (hockey's
            strike ramp and geometric contact, a tracked observation's noise): the replay is
            then reported not checked.

    Returns:
        a :class:`ContractReport`, ``{promise: "ok" | "not checked: why"}``; a broken promise
        raises AssertionError naming it and the method.
    """
    if batch < 2 or batch % 2:
        raise ValueError(f"check_task: batch={batch} must be even and >= 2")
    if samples < 2:
        raise ValueError(f"check_task: samples={samples} must be >= 2")
    report = ContractReport()
    C, W = task.context_dim, task.omega_dim
    if len(task.context_names) != C:
        raise AssertionError("context_names must name every context dimension")
    ctx = _task_call("sample_contexts", task.sample_contexts, batch, _gen(seed))
    if tuple(ctx.shape) != (batch, C):
        raise AssertionError(f"sample_contexts gave {tuple(ctx.shape)}, expected {(batch, C)}")
    _check_contexts(task, "sample_contexts", ctx, batch)
    again = _task_call("sample_contexts", task.sample_contexts, batch, _gen(seed))
    d = _diff(again, ctx)
    if d is not None:
        raise AssertionError(
            "Randomness: seeded sample_contexts must repeat: all randomness must come from the "
            f"generator argument ({d})"
        )
    ev = _task_call("eval_contexts", task.eval_contexts)
    if ev.ndim != 2 or ev.shape[1] != C:
        raise AssertionError(f"eval_contexts gave {tuple(ev.shape)}, expected (E, {C})")
    _check_contexts(task, "eval_contexts", ev)
    if len(ev) < 1:
        raise AssertionError("Contexts: eval_contexts gave no context (E >= 1)")
    d = _diff(_task_call("eval_contexts", task.eval_contexts), ev)
    if d is not None:
        raise AssertionError(f"Contexts: eval_contexts must be the same at every call ({d})")
    sets = _task_call("eval_sets", task.eval_sets)
    for name, c in sets.items():
        _check_contexts(task, f"eval_sets()[{name!r}]", c)
        d = _diff(_task_call("eval_sets", task.eval_sets)[name], c)
        if d is not None:
            raise AssertionError(f"Contexts: eval_sets()[{name!r}] must be the same at every call")
    report["contexts"] = "ok"
    policy = task.initial_policy()
    if (policy.context_dim, policy.omega_dim) != (C, W):
        raise AssertionError("initial_policy dimensions do not match the task")
    check_policy(policy, C, W)
    # distinct items: an isotropic initial policy has the same mean omega for every context
    omegas = policy.sample(ctx, _gen(seed + 9)).to(torch.float64)

    # randomness: seeded, noisy or not
    def simulate(c, w, s, what="simulate"):
        return _task_call(what, task.simulate, c, w, _gen(s))

    out1 = simulate(ctx, omegas, seed + 1)
    if not isinstance(out1, Mapping) or not out1:
        raise AssertionError(f"simulate must return a dict of tensors, got {type(out1).__name__}")
    for k, v in out1.items():
        if not torch.is_tensor(v) or v.ndim < 1 or v.shape[0] != batch:
            shape = tuple(v.shape) if torch.is_tensor(v) else type(v).__name__
            raise AssertionError(f"outcome field {k!r} has no leading batch dim {batch}: {shape}")
    _check_outcome_dtypes("simulate", out1, torch.float64)
    # one call first: another seed (and, for a context-free outcome, other contexts) giving the
    # same outcome shows a seeded, noise-free (context-free) simulator; otherwise find out which
    free = not task.outcome_depends_on_context
    other = _task_call("sample_contexts", task.sample_contexts, batch, _gen(seed + 5))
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
    per_item = bool(getattr(task, "item_generators", False))
    if noisy and getattr(task, "batch_execution", False) and not per_item:
        raise AssertionError(
            "batch_execution=True needs a noise-free simulator (simulate changed with the "
            "generator): the Trainer runs the batch with the first episode's generator, so a "
            "resumed run would not repeat it; set batch_execution = False (or draw each item's "
            "noise from its own generator: item_generators = True)"
        )
    report["randomness"] = "ok"
    report["batch_execution"] = "ok"

    # batched == per item
    def execute(k, s):
        one, duration = _task_call("execute", task.execute, ctx[k], omegas[k], _gen(s))
        if set(one) != set(out1):
            raise AssertionError(f"execute's fields {sorted(one)} != simulate's {sorted(out1)}")
        return one, duration

    def each_item_alone(outcome, first_seed: int, rule):
        """Every item executed alone on a generator of seed ``first_seed + k`` equals item k of
        ``outcome`` (``rule(k)``: the message where not); item 0's outcome and duration."""
        for k in reversed(range(batch)):
            one, duration = execute(k, first_seed + k)
            _expect_same(one, _item(outcome, k), rule(k))
        return one, duration

    if not noisy:
        batched = "; batch_execution=True: the Trainer runs the real episodes as one batch"
        one, duration = each_item_alone(
            out1,
            seed + 100,
            lambda k: (
                f"batched simulate must equal per-item execute (item {k} of a noise-free "
                f"task{batched if getattr(task, 'batch_execution', False) else ''})"
            ),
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
    report["batched simulate == per-item execute"] = "ok"

    if per_item:  # item k of a batch on B generators == execute on a generator of k's seed
        gens = [_gen(seed + 200 + k) for k in range(batch)]
        out_items = _task_call("simulate with item_generators", task.simulate, ctx, omegas, gens)
        each_item_alone(
            out_items,
            seed + 200,
            lambda k: (
                f"item_generators=True: item {k} of simulate on one generator per item "
                f"must equal execute on a generator of the same seed (its noise from "
                f"generator[{k}] alone: gpreps.tasks.base.randn_per_item)"
            ),
        )
        report["item_generators"] = "ok"

    if context_diff is not None:
        raise AssertionError(
            "outcome_depends_on_context=False, but the outcome changed with the context for the "
            f"same omegas and generator ({context_diff}); set outcome_depends_on_context = True"
        )
    report["outcome_depends_on_context"] = "ok"

    _check_scores(task, out1, ctx)
    report["scoring shapes"] = "ok"

    # finite over the whole box: the initial policy's mean at the corners, centre, random points
    box = _box_points(task, batch, seed + 20)
    with torch.no_grad():
        w_box = policy.mean(box).to(torch.float64)
    out_box = simulate(box, w_box, seed + 21, "simulate over the box")
    if set(out_box) != set(out1) or any(
        tuple(out_box[k].shape[1:]) != tuple(out1[k].shape[1:]) for k in out1
    ):
        shapes = {k: tuple(v.shape[1:]) for k, v in out_box.items()}
        raise AssertionError(
            "Shapes, dtypes: simulate must give the same fields and trailing shapes for every "
            f"input (stored episodes are stacked): {shapes} != "
            f"{ {k: tuple(v.shape[1:]) for k, v in out1.items()} }"
        )
    _check_outcome_dtypes("simulate", out_box, torch.float64)
    report["shapes, dtypes"] = "ok"
    _check_finite(task, "simulate", out_box, box)
    report["finite"] = "ok"

    # an episode (``one``: item 0 executed alone) survives the store
    r0 = _task_call("reward", task.reward, one, ctx[0])
    ep = Episode(0, ctx[0], omegas[0], float(r0), one, duration=duration)
    back = Episode.from_dict(ep.to_dict())
    _expect_same(back.outcome, one, "an outcome must survive the store's serialisation")
    report["inputs untouched"] = "ok"

    # the forward-model contract
    if isinstance(task, ModelBasedTask):
        report.update(_check_model(task, graph, ctx, omegas, out1, seed=seed, replay=replay))
    else:
        _refuse_plain(task, graph is not None)
        report["node_data, rollout"] = "not checked: a plain Task has no forward model"
    return report


def _check_scores(task, out: Mapping, ctx: torch.Tensor) -> None:
    """reward/error/flags/metrics over (B,), (2, B/2) and one unbatched item."""
    B, C = ctx.shape
    half = {k: v.reshape(2, B // 2, *v.shape[1:]) for k, v in out.items()}
    c2 = ctx.reshape(2, B // 2, C)
    for name in ("error", "reward", "flags", "metrics", "reward_terms"):  # reward calls error
        fn = getattr(task, name)
        full = _task_call(f"{name} over leading shape ({B},)", fn, out, ctx)
        shaped = _task_call(f"{name} over leading shape (2, {B // 2})", fn, half, c2)
        single = _task_call(f"{name} of one unbatched item", fn, _item(out, 0), ctx[0])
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


class _Replay(Node):
    """A node that memorises its training rows: it answers a query with the ``Y`` of the
    recorded ``X`` it matches (noise off); a query no recorded row matches (up to round-off) is
    counted and answered with nan, so that whatever the rollout computes from it is nan."""

    def fit(self, X: torch.Tensor, Y: torch.Tensor) -> _Replay:
        self.X, self.Y = X.detach().to(torch.float64), Y.detach().to(torch.float64)
        self.scale = 1.0 + float(self.X.abs().max()) if self.X.numel() else 1.0
        self.queries, self.missed = 0, 0
        return self

    def predict(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = X.detach().reshape(-1, X.shape[-1]).to(torch.float64)
        dist, idx = ((q[:, None] - self.X[None]) ** 2).sum(-1).min(-1)
        dist = dist.sqrt()
        miss = ~(dist <= _rtol(X) * self.scale)
        self.queries += len(q)
        self.missed += int(miss.sum())
        Y = torch.where(miss[:, None], torch.nan, self.Y[idx])  # what follows a miss is nan
        mean = Y.reshape(*X.shape[:-1], self.Y.shape[-1]).to(X)
        return mean, torch.zeros_like(mean)

    def sample(self, X: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        mean, var = self.predict(X)
        return mean + var * noise  # noise off, but its dtype and shape count as a real node's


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
        res = _task_call(what, task.node_data, name, contexts, omegas, outcome)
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


def check_model(
    task,
    graph=None,
    episodes: int = 4,
    seed: int = 0,
    M: int = 4,
    L: int = 3,
    replay: bool = True,
) -> ContractReport:
    """Fit ``graph`` (default: :func:`default_graph`) on ``episodes`` simulated episodes of the
    task's initial policy and check ``node_data`` and ``rollout`` (module docstring); returns
    a :class:`ContractReport`."""
    if not isinstance(task, ModelBasedTask):
        _refuse_plain(task, True)
    ctx = _task_call("sample_contexts", task.sample_contexts, episodes, _gen(seed))
    omegas = task.initial_policy().sample(ctx, _gen(seed + 1)).to(torch.float64)
    out = _task_call("simulate", task.simulate, ctx, omegas, _gen(seed + 2))
    return _check_model(task, graph, ctx, omegas, out, seed=seed, M=M, L=L, replay=replay)


def _sorted_rows(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """The rows ``[X | Y]`` in lexicographic order (to compare two sets of rows)."""
    R = torch.cat([X, Y], -1).detach().to(torch.float64)
    order = torch.arange(len(R))
    for j in reversed(range(R.shape[1])):  # a stable sort per column, the last first
        order = order[torch.sort(R[order, j], stable=True).indices]
    return R[order]


def _distinct_rows(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """The distinct rows ``[X | Y]`` (equal up to round-off counted once), sorted."""
    R = _sorted_rows(X, Y)
    if len(R) < 2:
        return R
    a, b = R[1:], R[:-1]
    tol = _rtol(X, Y) * (1.0 + b.abs())
    same = (((a - b).abs() <= tol) | (a.isnan() & b.isnan())).all(-1)
    return R[torch.cat([torch.tensor([True]), ~same])]


def _check_concatenation(task, data, ctx, omegas, out, report: ContractReport) -> None:
    """*node_data*: the rows of N episodes are those of each episode alone, concatenated in
    episode order. Other rows fail; the same rows in another order are a warning."""
    alone = [
        _node_data(task, ctx[i : i + 1], omegas[i : i + 1], _item(out, slice(i, i + 1)))
        for i in range(len(ctx))
    ]
    for name, (X, Y) in data.items():
        Xs, Ys = torch.cat([a[name][0] for a in alone]), torch.cat([a[name][1] for a in alone])
        if _diff(X, Xs) is None and _diff(Y, Ys) is None:
            continue
        d = _diff(_distinct_rows(X, Y), _distinct_rows(Xs, Ys))
        if d is not None:
            raise AssertionError(
                f"node_data: the rows of N episodes must be those of each episode alone, "
                f"concatenated in episode order (node {name!r}: the rows [X | Y] of "
                f"{len(ctx)} episodes against theirs one by one: {d}); rows of one episode "
                "paired with another's, or built from the batch as a whole"
            )
        report.warn(
            f"node_data {name!r} order",
            f"node_data({name!r}) gives the rows of {len(ctx)} episodes ({len(X)}) in another "
            f"order or number than each episode's rows concatenated in episode order "
            f"({len(Xs)}), though the same distinct rows: the contract wants episode order "
            "(PILCO's subset: recent and a node's max_points subsampling take rows by position)",
        )


def _check_rollout_dtype(task, what: str, pred: Mapping, contexts: torch.Tensor, dtype):
    """*rollout* in the roll-out's dtype: its fields and their reward ``(M, L)`` in ``dtype``;
    returns the reward."""
    for k, v in pred.items():
        if v.is_floating_point() and v.dtype != dtype:
            raise AssertionError(
                f"rollout: {what} gave field {k!r} as {v.dtype}: float32 roll-outs are "
                "allowed, so compute in the inputs' dtype"
            )
    M, L = next(iter(pred.values())).shape[:2]
    r = _task_call(
        f"reward of the {what}'s outcome", task.reward, pred, contexts[:, None].expand(M, L, -1)
    )
    if r.dtype != dtype or tuple(r.shape) != (M, L):
        raise AssertionError(
            f"Shapes, dtypes: reward of the {what}'s outcome is {r.dtype} "
            f"{tuple(r.shape)}, expected {dtype} {(M, L)} (the roll-out's dtype)"
        )
    return r


def _replay(task, ctx, omegas, out, seed: int, report: ContractReport) -> None:
    """*node_data* and *rollout* together: with nodes that memorise their node_data rows (the
    recorded next values, noise off), rolling out the recorded episodes' own contexts and
    omegas must give back their recorded outcome fields, rewards and errors (each entry that
    does not follow a query no recorded row matches: those are nan); in float64 and float32."""
    promise = "node_data + rollout replay"
    finite = torch.ones(len(ctx), dtype=torch.bool)
    for v in out.values():
        if v.is_floating_point():
            finite &= torch.isfinite(v).reshape(len(v), -1).all(-1)
    if not bool(finite.any()):
        report.skip(promise, "no recorded episode is finite")
        return
    ctx, omegas, out = ctx[finite], omegas[finite], _item(out, finite)
    n = len(ctx)
    nodes = tuple(task.model_nodes)
    reward = _task_call("reward", task.reward, out, ctx).to(torch.float64)
    error = _task_call("error", task.error, out, ctx).to(torch.float64)
    td = _task_call("training_data", task.training_data, ctx, omegas, out)
    rule = (
        "node_data and rollout must agree: with nodes that memorise their node_data rows and "
        "answer the recorded next values (noise off), rollout of the recorded episodes' own "
        "contexts and omegas must give back their recorded "
    )
    hint = (
        "; node_data pairs rows of X and Y wrongly, or rollout wires a node wrongly (feeds it "
        "other inputs than its node_data X, or takes another node's answer)"
    )
    for dtype in (torch.float64, torch.float32):
        replay = {name: _Replay() for name in nodes}
        graph = ForwardModelGraph(replay)
        _call("graph.fit(task.training_data(...))", graph.fit, td)
        graph.to(dtype=dtype)
        c, w = ctx.to(dtype), omegas.to(dtype)
        what = f"rollout ({str(dtype).replace('torch.', '')})"
        pred = _task_call(what, task.rollout, graph, c, w, 2, _gen(seed + 30))
        r = _check_rollout_dtype(task, what, pred, c, dtype)
        c2 = c[:, None].expand(n, 2, -1)
        e = _task_call(f"error of the {what}'s outcome", task.error, pred, c2)
        own_noise = dtype == torch.float64 and (
            _outcome_diff(_task_call(what, task.rollout, graph, c, w, 2, _gen(seed + 31)), pred)
            is not None
        )
        if own_noise:
            report.skip(
                promise,
                "the rollout draws randomness of its own besides the nodes' noise (e.g. start "
                "states), so it cannot replay the recorded episodes",
            )
            return
        missed = {name: (p.missed, p.queries) for name, p in replay.items() if p.missed}
        # the entries computed before any miss (finite) must be the recorded ones
        recorded = {k: out[k][:, None].expand_as(v) for k, v in pred.items() if k in out}
        recorded["reward"], pred["reward"] = reward[:, None].expand(n, 2), r.to(torch.float64)
        recorded["error"], pred["error"] = error[:, None].expand(n, 2), e.to(torch.float64)
        decided = 0
        for k, want in recorded.items():
            got = pred[k]
            if not got.is_floating_point():
                continue
            want = want.to(got.dtype)
            ok = torch.isfinite(got)
            decided += int(ok.sum())
            d = _diff(torch.where(ok, got, want), want)
            if d is not None:
                where = f"outcomes ({what}: field {k!r}" if k in out else f"{k}s ({what}"
                raise AssertionError(f"{rule}{where}: {d}){hint}")
        if not decided:
            queries = ", ".join(f"{m} of {q} for {k!r}" for k, (m, q) in missed.items())
            report.skip(
                promise,
                f"the {what} fed nodes inputs that no recorded row has ({queries}) before any "
                "outcome entry could be compared: the rollout approximates the simulator "
                "beyond its nodes, or wires a node wrongly; the replay cannot tell",
            )
            return
    report[promise] = "ok"


def _check_model(
    task, graph, ctx, omegas, out, seed: int, M: int = 4, L: int = 3, replay: bool = True
) -> ContractReport:
    if M < 3 or L < 2:
        raise ValueError(f"check_model: M={M} must be >= 3 and L={L} >= 2")
    report = ContractReport()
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
    _check_concatenation(task, data, ctx, omegas, out, report)
    report["node_data"] = "ok"
    td = _task_call("training_data", task.training_data, ctx, omegas, out)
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
    c = _task_call("sample_contexts", task.sample_contexts, M, _gen(seed + 7))
    w = task.initial_policy().sample(c, _gen(seed + 8)).to(torch.float64)

    def rollout(mean_only: bool, s: int, contexts=c, omegas=w, n=L):
        probes = {n: _Probe(n, graph[n], data[n][0].shape[1], mean_only) for n in nodes}
        res = _task_call(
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
    cM = c[:, None].expand(M, L, -1)
    r = _task_call("reward of the rollout's outcome", task.reward, pred, cM)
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
            other = _task_call("sample_contexts", task.sample_contexts, M, _gen(seed + 11))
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
    # the roll-out's dtype (last: casting the graph to float32 and back rounds its nodes)
    graph.to(dtype=torch.float32)
    try:
        p32 = _task_call(
            "rollout (float32)", task.rollout, graph, c.float(), w.float(), L, _gen(seed + 14)
        )
        _check_rollout_dtype(task, "rollout (float32)", p32, c.float(), torch.float32)
    finally:
        graph.to(dtype=torch.float64)
    report["rollout"] = "ok"
    if replay:
        _replay(task, ctx, omegas, out, seed, report)
    else:
        report.skip(
            "node_data + rollout replay",
            "replay=False (the rollout is not the simulator with its learned parts as nodes)",
        )
    return report


class TaskTestCase:
    """Subclass in your tests and set ``make_task`` (a zero-argument callable) and, for a
    ModelBasedTask, optionally ``make_graph`` (the forward-model graph to check it with) and
    ``replay`` (see :func:`check_task`)."""

    make_task = None
    make_graph = None
    #: False for a rollout that is not the simulator with its learned parts as nodes
    replay = True

    def test_task_contract(self):
        graph = type(self).make_graph() if type(self).make_graph is not None else None
        check_task(type(self).make_task(), graph=graph, replay=type(self).replay)
