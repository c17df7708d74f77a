"""The "best achievable" line of the throwing task: CMA-ES on the true simulator, per target.

For every target of the evaluation grid (``task.eval_contexts()``) CMA-ES (``cmaes.CMA``)
optimises omega (41: the 4 x 10 DMP weights and the release time) directly on the simulator,
in normalised coordinates ``omega = omega0 + scale * z``. ``scale`` makes a unit step of every
entry comparable: a DMP weight's scale moves its joint's desired trajectory by at most
``--weight-rad`` rad (see :meth:`ThrowingTask.weight_scale`), the release time's is
``--release-s`` s. The populations of all targets go into ONE batched ``task.simulate`` call per
generation; since the throw does not depend on the target, every simulated throw is also
scored against every other target and the best throw known for each target is kept (that
throw seeds the target's restarts).

CMA-ES minimises ``-reward + margin_weight * sum_t m_t`` where ``m_t`` is the distance of the
CoP outside the foot shrunk by ``--margin`` m at each end (linear, so that the optimum lies
strictly inside the foot: the task's own penalty is quadratic and flat at the border, so
without it CMA-ES ends on throws that touch the border and count as falls). Reported are the
task's own error, fall flag and reward of the best throw per target (best = no fall first,
then the highest reward).

    .venv/bin/python experiments/throwing_oracle.py --generations 400 --popsize 16 \
        --out experiments/results/throwing_oracle.csv

``--targets 0,4,24`` runs a subset of the grid (indices into ``eval_contexts()``);
``--set key=value`` overrides a task constant of ``conf/task/throwing.yaml`` (calibration).
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from cmaes import CMA
from hydra.utils import instantiate
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]


def build_task(overrides: list[str]):
    cfg = OmegaConf.load(ROOT / "conf" / "task" / "throwing.yaml")
    for item in overrides:
        key, value = item.split("=", 1)
        cfg[key] = yaml.safe_load(value)
    return instantiate(cfg)


def margin_violation(task, outcome, margin: float) -> torch.Tensor:
    """``sum_t`` distance (m) of the CoP outside ``[-heel + margin, toe - margin]``: ``(B,)``."""
    cop = task.centre_of_pressure(outcome).clamp(-10.0, 10.0)
    out = torch.relu(cop - (task.toe - margin)) + torch.relu((-task.heel + margin) - cop)
    return out.sum(-1)


def score_all(task, outcome, targets):
    """reward, error, fell of every throw ``(B,)`` against every target ``(E, 2)``: ``(E, B)``."""
    B, E = outcome["q"].shape[0], targets.shape[0]
    ctx = targets[:, None, :].expand(E, B, 2)
    shaped = {k: v[None].expand(E, *v.shape) for k, v in outcome.items()}
    error = task.error(shaped, ctx)
    penalty = task.fall_penalty * task.balance_violation(outcome).sum(-1)
    energy = task.energy_cost * task.energy(outcome)
    reward = -error - penalty - energy
    fell = task.flags(outcome, targets[:1].expand(B, 2))["fell"].bool()
    return reward, error, fell.expand(E, B)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--generations", type=int, default=400)
    ap.add_argument("--popsize", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "experiments/results/throwing_oracle.csv"))
    ap.add_argument("--targets", default="", help="comma-separated indices into eval_contexts()")
    ap.add_argument("--sigma", type=float, default=1.0, help="initial CMA-ES step size (in z)")
    ap.add_argument("--weight-rad", type=float, default=0.1)
    ap.add_argument("--release-s", type=float, default=0.05)
    ap.add_argument("--start", choices=["initial", "zero"], default="initial")
    ap.add_argument("--margin", type=float, default=0.01)
    ap.add_argument("--margin-weight", type=float, default=10.0)
    ap.add_argument("--patience", type=int, default=60, help="generations without gain -> restart")
    ap.add_argument("--print-every", type=int, default=10)
    ap.add_argument("--save-omegas", default="", help="write the best omegas (.pt) here")
    ap.add_argument("--init-omegas", default="", help="start from omegas saved by --save-omegas")
    ap.add_argument("--set", action="append", default=[], help="task constant key=value")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)

    task = build_task(a.set)
    all_targets = task.eval_contexts()
    idx = [int(i) for i in a.targets.split(",")] if a.targets else list(range(len(all_targets)))
    targets = all_targets[idx]
    E, P, D = len(idx), a.popsize, task.omega_dim
    if a.start == "initial":
        omega0 = task.initial_omega()
    else:
        omega0 = task.initial_omega() * 0.0
        omega0[-1] = task.initial_omega()[-1]
    scale = task.omega_scale(a.weight_rad, a.release_s)
    omega0_np, scale_np = omega0.numpy(), scale.numpy()

    def to_omega(z: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(omega0_np + scale_np * z)

    # best known throw per target (over every throw simulated, for any target)
    best_key = np.full(E, -np.inf)  # -fell * 1e9 + reward
    best_z = np.zeros((E, D))
    best_stats = [dict(error=math.inf, fell=True, reward=-math.inf) for _ in range(E)]
    start_means = [np.zeros(D) for _ in range(E)]
    if a.init_omegas:
        saved = torch.load(a.init_omegas)
        for e, i in enumerate(idx):
            om = saved["omegas"][saved["targets"].index(i)] if i in saved["targets"] else None
            if om is not None:
                start_means[e] = ((om - omega0) / scale).numpy()

    def new_cma(e: int, mean: np.ndarray, sigma: float, restart: int) -> CMA:
        return CMA(
            mean=mean.copy(),
            sigma=sigma,
            population_size=P,
            seed=a.seed * 100003 + idx[e] * 1009 + restart,
        )

    cmas = [new_cma(e, start_means[e], a.sigma, 0) for e in range(E)]
    restarts = [0] * E
    stale = [0] * E
    cma_best = [math.inf] * E
    evaluations = [0] * E
    t0 = time.time()
    for gen in range(a.generations):
        zs = np.stack([np.stack([c.ask() for _ in range(P)]) for c in cmas])  # (E, P, D)
        omegas = to_omega(zs.reshape(E * P, D))
        out = task.simulate(targets.repeat_interleave(P, 0), omegas)
        reward, error, fell = score_all(task, out, targets)  # (E, E*P)
        mv = margin_violation(task, out, a.margin)  # (E*P,)
        own = torch.arange(E).repeat_interleave(P)
        r_own = reward[own, torch.arange(E * P)]
        objective = (-r_own + a.margin_weight * mv).numpy()
        objective = np.where(np.isfinite(objective), objective, 1e12)
        key = (-1e9 * fell.double() + reward).numpy()
        key = np.where(np.isfinite(key), key, -np.inf)
        zf = zs.reshape(E * P, D)
        for e in range(E):
            evaluations[e] += P
            j = int(np.argmax(key[e]))
            if key[e, j] > best_key[e]:
                best_key[e] = key[e, j]
                best_z[e] = zf[j]
                best_stats[e] = dict(
                    error=float(error[e, j]), fell=bool(fell[e, j]), reward=float(reward[e, j])
                )
            obj_e = objective[e * P : (e + 1) * P]
            cmas[e].tell([(zs[e, p], float(obj_e[p])) for p in range(P)])
            if obj_e.min() < cma_best[e] - 1e-4:
                cma_best[e], stale[e] = float(obj_e.min()), 0
            else:
                stale[e] += 1
            if cmas[e].should_stop() or stale[e] >= a.patience:
                restarts[e] += 1
                sigma = a.sigma * 0.5 ** min(restarts[e], 4)
                cmas[e] = new_cma(e, best_z[e], sigma, restarts[e])
                stale[e], cma_best[e] = 0, math.inf
        if gen % a.print_every == 0 or gen == a.generations - 1:
            errs = np.array([s["error"] for s in best_stats])
            falls = sum(s["fell"] for s in best_stats)
            print(
                f"gen {gen:4d} {time.time() - t0:7.0f}s  error mean {errs.mean():.3f} "
                f"max {errs.max():.3f}  falls {falls}/{E}  restarts {sum(restarts)}",
                flush=True,
            )

    wall = time.time() - t0
    # re-simulate the best throws (a clean check of the reported numbers)
    best_omegas = to_omega(best_z)
    out = task.simulate(targets, best_omegas)
    err = task.error(out, targets)
    rew = task.reward(out, targets)
    fell = task.flags(out, targets)["fell"].bool()
    rows = []
    print("target_x target_y  error(m)  fell  reward  evaluations")
    for e in range(E):
        row = dict(
            target_x=float(targets[e, 0]),
            target_y=float(targets[e, 1]),
            error=float(err[e]),
            fell=int(fell[e]),
            reward=float(rew[e]),
            evaluations=evaluations[e],
        )
        rows.append(row)
        print(
            f"{row['target_x']:8.2f} {row['target_y']:8.2f}  {row['error']:8.4f}  {row['fell']:4d}"
            f"  {row['reward']:7.3f}  {row['evaluations']}"
        )
    print(
        f"mean error {err.mean():.4f} m, max {err.max():.4f} m, falls {int(fell.sum())}/{E}, "
        f"{sum(evaluations)} simulator calls, {wall:.0f} s"
    )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    if a.save_omegas:
        torch.save({"targets": idx, "omegas": best_omegas}, a.save_omegas)


if __name__ == "__main__":
    main()
