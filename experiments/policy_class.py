"""Can the paper's linear upper-level policy, omega = a + A s, represent accurate skills?

    python experiments/policy_class.py --task throwing              # the committed throwing oracle
    python experiments/policy_class.py --task hockey --omegas outputs/hockey_oracle/omegas.pt \\
        [--refine 40]
    python experiments/policy_class.py --task hockey --set disc --start-policy RUN/policy.pt \\
        --refine 60

Fits an oracle's per-context omegas (``experiments/throwing_oracle.py --save-omegas`` or
``experiments/hockey_oracle.py --save-omegas``) by least squares in the context features, linear
[1, s] and quadratic [1, s, s^2, cross terms], and simulates the fitted policy means on the
oracle's contexts: mean and max error and the rate of each of the task's flags. A least-squares
fit in omega space is not the best policy of its class (a learner optimises the reward, not the
distance to these omegas, which are one of many solutions per context), so these figures bound
what the class can do from above. ``--refine G`` then runs G generations of CMA-ES on the linear
policy's coefficients themselves (started at the least-squares fit or at ``--start-policy``'s
mean, step ``--sigma`` in the task's initial exploration units), maximising the mean reward
over the contexts on the true simulator: a closer estimate of the best linear policy. ``--set
NAME`` takes one of the task's evaluation sets (hockey: ``disc``, ``journal``) as the contexts
instead of an oracle's; refined on those same contexts, the result bounds the class's error on
them from below only as far as CMA-ES finds the optimum.
``--descend N`` instead runs N steps of Adam on the policy mean's coefficients through the
(differentiable, torch) simulator, on fresh uniform contexts of the box each step, linear or
(``--quadratic``) quadratic in the context, and reports the result on the oracle's contexts
(for throwing: the evaluation grid, which the descent never sees): the best policy of each
class that gradients find. ``--every K --save FILE`` reports the descent on those contexts every K
steps and writes its coefficients to FILE, for descents too long to wait for.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.config import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OMEGAS = {"throwing": ROOT / "experiments/results/throwing_oracle_omegas.pt"}


def features(S: torch.Tensor, quadratic: bool) -> torch.Tensor:
    """[1, s] or [1, s, s_i s_j for i <= j] (N, F)."""
    cols = [torch.ones(len(S), 1, dtype=S.dtype), S]
    if quadratic:
        i, j = torch.triu_indices(S.shape[1], S.shape[1])
        cols.append(S[:, i] * S[:, j])
    return torch.cat(cols, 1)


def report(task, name: str, omegas: torch.Tensor, contexts: torch.Tensor) -> float:
    out = task.simulate(contexts, omegas)
    err = task.error(out, contexts)
    flags = ", ".join(f"{k} {v.float().mean():.2f}" for k, v in task.flags(out, contexts).items())
    print(f"{name}: mean error {err.mean():.3f} m (max {err.max():.2f}), {flags}", flush=True)
    return float(err.mean())


def refine(
    task, S: torch.Tensor, coef: torch.Tensor, generations: int, seed: int, sigma: float
) -> torch.Tensor:
    """CMA-ES on the linear policy's coefficients (F, W), scaled by the initial exploration."""
    from cmaes import CMA

    X = features(S, quadratic=False)
    # (W,) one exploration std per omega dimension: the initial policy's
    scale = task.initial_policy().Sigma.diagonal().sqrt().to(coef.dtype)
    # a coefficient on a context feature moves omega by coef * s: scale by the context's spread
    spread = torch.cat([torch.ones(1, dtype=S.dtype), S.std(0).clamp_min(1e-6)])
    unit = (scale[None, :] / spread[:, None]).numpy()  # (F, W)
    opt = CMA(mean=np.zeros(coef.numel()), sigma=sigma, population_size=12, seed=seed)
    best, best_r = coef.clone(), -np.inf
    t0 = time.perf_counter()
    for g in range(generations):
        zs = [opt.ask() for _ in range(opt.population_size)]
        cands = [coef + torch.as_tensor(z.reshape(coef.shape) * unit) for z in zs]
        omegas = torch.cat([X @ c for c in cands])
        ctx = S.repeat(len(cands), 1)
        r = task.reward(task.simulate(ctx, omegas), ctx).reshape(len(cands), -1).mean(1)
        opt.tell([(z, -float(ri)) for z, ri in zip(zs, r)])
        k = int(torch.argmax(r))
        if r[k] > best_r:
            best_r, best = float(r[k]), cands[k]
        print(
            f"refine generation {g + 1}: best mean reward {best_r:.4f}, "
            f"{time.perf_counter() - t0:.0f} s",
            flush=True,
        )
    return best


def descend(
    task,
    start: torch.Tensor,
    steps: int,
    quadratic: bool,
    seed: int,
    lr: float,
    batch: int,
    held_out: torch.Tensor | None = None,
    every: int = 0,
    save: str = "",
) -> torch.Tensor:
    """Adam on the policy mean's coefficients ``(F, W)`` (started at ``start``'s linear part,
    zero on the quadratic terms), maximising the mean reward on ``batch`` fresh contexts per
    step, differentiated through the simulator. Coefficients are in units of the initial
    exploration std (per omega entry) over the context's spread (per feature). Every ``every``
    steps the current mean is reported on the ``held_out`` contexts (never descended on) and,
    with ``save``, its coefficients are written there (``{"coef", "mid", "half", "quadratic",
    "step"}``), so a long descent's progress survives it being stopped."""
    g = torch.Generator().manual_seed(seed)
    scale = task.initial_policy().Sigma.diagonal().sqrt().to(torch.float64)
    lo, hi = task.context_low.to(torch.float64), task.context_high.to(torch.float64)
    mid, half = (lo + hi) / 2, (hi - lo) / 2

    def unit(S):  # contexts scaled to [-1, 1]: the features stay O(1)
        return features((S - mid) / half, quadratic)

    # the start policy a + A s in the scaled context u = (s - mid) / half
    a0 = start[0] + mid @ start[1:]
    coef0 = torch.zeros(unit(mid[None]).shape[1], start.shape[1], dtype=torch.float64)
    coef0[0], coef0[1 : 1 + len(mid)] = a0, half[:, None] * start[1:]
    z = torch.zeros_like(coef0, requires_grad=True)
    opt = torch.optim.Adam([z], lr=lr)
    t0 = time.perf_counter()
    for k in range(steps):
        S = lo + (hi - lo) * torch.rand(batch, len(lo), generator=g, dtype=torch.float64)
        coef = coef0 + z * scale
        r = task.reward(task.simulate(S, unit(S) @ coef), S)
        opt.zero_grad()
        (-r.mean()).backward()
        opt.step()
        if (k + 1) % 25 == 0 or k == 0:
            err = task.error(task.simulate(S, unit(S) @ coef.detach()), S).mean()
            print(
                f"descent step {k + 1}: mean reward {float(r.detach().mean()):.3f}, batch error "
                f"{float(err):.3f} m, {time.perf_counter() - t0:.0f} s",
                flush=True,
            )
        if every and (k + 1) % every == 0:
            coef = (coef0 + z * scale).detach()
            if held_out is not None:
                report(task, f"held-out contexts at step {k + 1}", unit(held_out) @ coef, held_out)
            if save:
                state = {"coef": coef, "mid": mid, "half": half, "quadratic": quadratic}
                torch.save({**state, "step": k + 1}, save)
    coef = (coef0 + z * scale).detach()
    return lambda S: unit(S) @ coef


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="throwing", help="a task YAML of conf/task")
    ap.add_argument("--omegas", default="", help="saved by an oracle's --save-omegas")
    ap.add_argument(
        "--set",
        default="",
        help="contexts: this eval set of the task (e.g. disc)",
    )
    ap.add_argument("--refine", type=int, default=0, help="CMA-ES generations on the linear fit")
    ap.add_argument("--start-policy", default="", help="--refine from this policy.pt's mean")
    ap.add_argument("--sigma", type=float, default=0.1, help="--refine's initial step")
    ap.add_argument("--descend", type=int, default=0, help="Adam steps through the simulator")
    ap.add_argument("--quadratic", action="store_true", help="--descend a quadratic policy")
    ap.add_argument("--lr", type=float, default=0.05, help="--descend's step (exploration stds)")
    ap.add_argument("--batch", type=int, default=32, help="--descend's contexts per step")
    ap.add_argument(
        "--every", type=int, default=0, help="--descend: report on held-out contexts every K steps"
    )
    ap.add_argument("--save", default="", help="--descend: write the coefficients here then")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    task = instantiate(OmegaConf.load(Path(CONF_DIR) / "task" / f"{a.task}.yaml"))
    if a.set:  # a named evaluation set, no oracle: --start-policy is where --refine starts
        sets = task.eval_sets()
        if a.set not in sets:
            ap.error(f"--set {a.set!r}: task {a.task!r} has the sets {sorted(sets)}")
        if not a.start_policy:
            ap.error("--set needs --start-policy")
        S = sets[a.set].to(torch.float64)
    else:
        path = a.omegas or DEFAULT_OMEGAS.get(a.task)
        if not path:
            ap.error(f"--omegas or --set is required for task {a.task!r}")
        saved = torch.load(path, weights_only=False)
        if "contexts" in saved:
            S = saved["contexts"].to(torch.float64)
        else:  # the throwing oracle keeps indices into the evaluation grid
            S = task.eval_contexts()[torch.as_tensor(saved["targets"])]
        W = saved["omegas"].to(torch.float64)
        report(task, "oracle, one omega per context", W, S)
        fits = {}
        for name, quadratic in (("linear [1, s]", False), ("quadratic [1, s, s s^T]", True)):
            X = features(S, quadratic)
            fits[name] = torch.linalg.lstsq(X, W).solution
            report(task, f"least-squares {name} policy mean", X @ fits[name], S)
        start = fits["linear [1, s]"]
    if a.start_policy:
        from gpreps.trainer import load_policy

        pol = load_policy(a.start_policy)
        start = torch.cat([pol.a[None], pol.A.T]).to(torch.float64)  # (1 + C, W)
        report(task, f"start policy {a.start_policy}", features(S, False) @ start, S)
    if a.descend:
        if not a.start_policy:  # the initial policy: the demonstration for every context
            init = task.initial_policy()
            start = torch.cat([init.a[None], init.A.T]).to(torch.float64)
        mean = descend(
            task, start, a.descend, a.quadratic, a.seed, a.lr, a.batch, S, a.every, a.save
        )
        kind = "quadratic" if a.quadratic else "linear"
        report(task, f"{kind} policy mean after {a.descend} descent steps", mean(S), S)
    if a.refine:
        coef = refine(task, S, start, a.refine, a.seed, a.sigma)
        X = features(S, quadratic=False)
        report(task, f"linear policy mean after {a.refine} CMA-ES generations", X @ coef, S)


if __name__ == "__main__":
    main()
