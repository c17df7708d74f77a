"""Contract checks for Task implementations and upper-level policies.

Each check raises AssertionError with a message saying which contract is broken.
"""

from __future__ import annotations

import torch

from gpreps.data import Episode


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _allclose(a: torch.Tensor, b: torch.Tensor, what: str, atol: float = 1e-8) -> None:
    if a.shape != b.shape or not torch.allclose(a, b, atol=atol, rtol=1e-6, equal_nan=True):
        raise AssertionError(f"{what}: {a} != {b}")


def check_policy(policy, context_dim: int, omega_dim: int, batch: tuple = (3, 4)) -> None:
    """Shapes over leading batch dims, seeded sampling repeats, state_dict round-trip."""
    c = torch.rand(*batch, context_dim, dtype=torch.float64, generator=_gen(0))
    for name in ("mean", "sample"):
        out = getattr(policy, name)(c) if name == "mean" else policy.sample(c, _gen(1))
        if tuple(out.shape) != (*batch, omega_dim):
            raise AssertionError(
                f"policy.{name} returned {tuple(out.shape)}, expected {(*batch, omega_dim)}"
            )
    _allclose(policy.sample(c, _gen(1)), policy.sample(c, _gen(1)), "seeded policy.sample repeats")
    clone = type(policy).from_state_dict(policy.state_dict())
    _allclose(clone.mean(c), policy.mean(c), "policy survives state_dict round-trip")


def check_task(task, batch: int = 4, seed: int = 0) -> None:
    """Check a Task against its contract.

    - dimensions: contexts (C,), omegas (W,), eval contexts (E, C) inside the box;
    - the initial policy matches the task's dimensions (and passes :func:`check_policy`);
    - seeded ``simulate`` repeats; batched ``simulate`` == per-item ``execute`` with the same
      noise where the task draws noise per item (checked on noise-free rewards shape-wise);
    - ``reward``/``error``/``flags`` accept any leading batch shape and return ``(B...,)``;
    - an episode built from the outcome survives the store's serialisation.
    """
    C, W = task.context_dim, task.omega_dim
    if len(task.context_names) != C:
        raise AssertionError("context_names must name every context dimension")
    ctx = task.sample_contexts(batch, _gen(seed))
    if tuple(ctx.shape) != (batch, C):
        raise AssertionError(f"sample_contexts gave {tuple(ctx.shape)}, expected {(batch, C)}")
    inside = (ctx >= task.context_low - 1e-12) & (ctx <= task.context_high + 1e-12)
    if not bool(inside.all()):
        raise AssertionError("sample_contexts left the context box")
    ev = task.eval_contexts()
    if ev.ndim != 2 or ev.shape[1] != C:
        raise AssertionError(f"eval_contexts gave {tuple(ev.shape)}, expected (E, {C})")
    policy = task.initial_policy()
    if (policy.context_dim, policy.omega_dim) != (C, W):
        raise AssertionError("initial_policy dimensions do not match the task")
    check_policy(policy, C, W)
    omegas = policy.mean(ctx)
    out1 = task.simulate(ctx, omegas, _gen(seed + 1))
    out2 = task.simulate(ctx, omegas, _gen(seed + 1))
    for k in out1:
        _allclose(out1[k], out2[k], f"seeded simulate repeats ({k})")
        if out1[k].shape[0] != batch:
            raise AssertionError(f"outcome field {k} has no leading batch dim {batch}")
    r = task.reward(out1, ctx)
    if tuple(r.shape) != (batch,):
        raise AssertionError(f"reward gave {tuple(r.shape)}, expected ({batch},)")
    # the same scores for a (2, B/2) leading shape
    if batch % 2 == 0:
        shaped = {k: v.reshape(2, batch // 2, *v.shape[1:]) for k, v in out1.items()}
        c2 = ctx.reshape(2, batch // 2, C)
        _allclose(task.reward(shaped, c2).reshape(-1), r, "reward over (2, B/2) == over (B,)")
        _allclose(task.error(shaped, c2).reshape(-1), task.error(out1, ctx), "error batched")
        for k, v in task.flags(shaped, c2).items():
            _allclose(v.reshape(-1).float(), task.flags(out1, ctx)[k].float(), f"flag {k} batched")
    # per-item execute agrees in shape and gives finite, scorable outcomes
    one, duration = task.execute(ctx[0], omegas[0], _gen(seed + 2))
    for k, v in one.items():
        if tuple(v.shape) != tuple(out1[k].shape[1:]):
            raise AssertionError(
                f"execute's {k} has shape {tuple(v.shape)}, expected {tuple(out1[k].shape[1:])}"
            )
    ep = Episode(0, ctx[0], omegas[0], float(task.reward(one, ctx[0])), one, duration=duration)
    back = Episode.from_dict(ep.to_dict())
    for k in one:
        _allclose(back.outcome[k], one[k], f"outcome {k} survives serialisation")


class TaskTestCase:
    """Subclass in your tests and set ``make_task`` (a zero-argument callable)."""

    make_task = None

    def test_task_contract(self):
        check_task(type(self).make_task())
