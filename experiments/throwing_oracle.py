"""The "best achievable" line of the throwing task: CMA-ES per target, on the true simulator.

For every target of the evaluation grid (``task.eval_contexts()``) CMA-ES (``cmaes.CMA``)
optimises omega (41: the 4 x 10 DMP weights and the release time) in normalised coordinates
``omega = omega0 + scale * z`` (``scale``: :meth:`ThrowingTask.omega_scale`, a unit step of a
weight moves its joint's desired trajectory by at most ``--weight-rad`` rad, of the release time
``--release-s`` s). The populations of all targets go into ONE batched call per generation;
the throw does not depend on the target, so every throw is also scored against every other
target and the best throw known for each target seeds that target's restarts.

Two phases:

1. Seeding (``--slsqp-iters``, :func:`slsqp_seed`): per target, near targets first, each
   warm-started from the nearest one solved, SLSQP on the *desired* trajectory of the DMP
   (perfect tracking: CoP from the rigid-body model along it, the ball released from the
   desired hand state, torques = its inverse dynamics). It minimises the error (+ the small
   torque term) subject to the task's penalty held at zero with a margin (the desired joint
   angles and speeds inside the limits shrunk by ``--surrogate-limit-margin``, or for a balance
   penalty the CoP inside the foot shrunk by ``--surrogate-margin``) and the torques within
   ``--torque-margin`` x the limits. The DMP is linear in its weights (start and goal upright),
   so one evaluation is one batched inverse-dynamics call, about 20x cheaper than a simulation,
   and the forward-difference Jacobian is one batched call of 41. This finds the coordinated
   whole-body motions a balanced throw needs, which random search from the demonstration or
   from standing does not find (see ``experiments/results/throwing_oracle.md``).
   ``--surrogate-generations`` optionally runs CMA-ES on the same model afterwards.
2. CMA-ES on the true simulator (``task.simulate``, ``--generations``), started from the best
   throw per target. The reported numbers are the simulator's.

Objective (minimised, Deb's feasibility rule): a throw whose penalty is zero with a margin (the
joint angles and speeds inside the limits shrunk by ``--limit-margin``, or for a balance penalty
the balance point inside the foot shrunk by ``--margin`` m at each end; in phase 1, also the
torques inside the limits) is feasible
and scores ``-reward``; every infeasible throw ranks below every feasible one, by its summed
margin violation (m per step). The margin keeps the optimum strictly inside the foot: the task's
own penalty is quadratic and flat at the border, so without it CMA-ES ends on throws that touch
the border and count as falls. With the task's ``balance_weight`` > 0 (``--set
balance_weight=...``) a throw must also keep the ``balance`` measure inside the foot shrunk by
``--margin``; phase 1 does not model that, so such runs start from ``--init-omegas`` with
``--slsqp-iters 0``. Reported: the task's own error, fall flag and reward of the best
throw per target (best = no fall first, then the highest reward), re-simulated at the end.

    .venv/bin/python experiments/throwing_oracle.py --slsqp-iters 120 --generations 100 \
        --save-omegas run1.pt
    .venv/bin/python experiments/throwing_oracle.py --init-omegas run1.pt --slsqp-iters 0 \
        --generations 250 --seed 1 --out experiments/results/throwing_oracle.csv

(the runs in ``experiments/results/throwing_oracle.md``: 14 min on one core; a target
given by ``--init-omegas`` keeps its throw and skips phase 1).

``--targets 0,4,24`` runs a subset of the grid (indices into ``eval_contexts()``);
``--set key=value`` overrides a constant of ``conf/task/throwing.yaml`` (for calibration).
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import numpy as np
import torch
from cmaes import CMA
from hydra.utils import instantiate
from omegaconf import OmegaConf
from scipy.optimize import minimize

from gpreps.config import CONF_DIR


def build_task(overrides: list[str]):
    """The throwing task of ``conf/task/throwing.yaml`` with ``key=value`` overrides."""
    cfg = OmegaConf.load(Path(CONF_DIR) / "task" / "throwing.yaml")
    return instantiate(OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides))))


class Surrogate:
    """Perfect-tracking outcome of a batch of omegas (see the module docstring, phase 1)."""

    def __init__(self, task) -> None:
        self.task = task
        K = task.dmp.n_weights_per_dim
        unit = torch.zeros(K, task.omega_dim, dtype=torch.float64)
        unit[:, :K] = torch.eye(K, dtype=torch.float64)
        y, yd, ydd = task.desired(unit)  # the response of joint 1 to each unit weight
        self.R = torch.stack([y[..., 0], yd[..., 0], ydd[..., 0]])  # (3, K, T+1)
        self.K = K

    def __call__(self, omegas: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """``(outcome, torque excess (B,))``: torques beyond the limits (in units of the limit,
        summed over steps and joints)."""
        outcome, u, _ = self.evaluate(omegas)
        lim = self.task.torque_limit.to(u)
        return outcome, torch.relu(u.abs() / lim - 1.0).sum((-1, -2))

    def evaluate(self, omegas: torch.Tensor):
        """``(outcome, u (B, T, 4) unclipped, (F_x, F_y, tau_base) each (B, T))``; the ground
        reaction of :meth:`ThrowingTask.ground_reaction` (the one the CoP is computed from)."""
        task = self.task
        w = omegas[:, :-1].reshape(-1, 4, self.K)
        q, qd, qdd = torch.einsum("bjk,skt->sbtj", w, self.R)
        u = task.chain.inverse_dynamics(q[:, :-1], qd[:, :-1], qdd[:, :-1])
        lim = task.torque_limit.to(u)
        release = task.release_step(omegas)
        x_rel = task.state_at(torch.cat([q, qd], -1), release)  # the state at exactly t_r
        b0 = task.hand_state(x_rel[:, :4], x_rel[:, 4:])
        outcome = {
            "q": q,
            "qd": qd,
            "u": torch.maximum(torch.minimum(u, lim), -lim),
            "ball": task.ball_flight(b0),
            "release": release.to(omegas.dtype),
        }
        return outcome, u, task.ground_reaction(outcome)


def slsqp_seed(surrogate, target, z0, scale, omega0, a):
    """Phase 1 for one target: SLSQP over the 40 weights (release time fixed by ``z0``) on the
    perfect-tracking model: minimise error + (c3 / c1) sum u^T u subject to, for the
    ``joint_limits`` penalty, the desired (q, qd) inside the limits shrunk by
    ``--surrogate-limit-margin`` (rad, rad/s), for a balance penalty the CoP inside the foot
    shrunk by ``--surrogate-margin`` (as ``tau_base - x F_y`` inequalities, which also keep
    ``F_y > 0``), and the inverse-dynamics torques inside ``--torque-margin`` x the limits.
    Jacobians by forward differences, all 41 points in one batched call. Returns ``z (W,)``."""
    task = surrogate.task
    mg = task.chain.total_mass * task.gravity
    lim = task.torque_limit
    toe, heel = task.toe - a.surrogate_margin, task.heel - a.surrogate_margin
    release_z = float(z0[-1])

    def evaluate(Z: np.ndarray):
        Zt = torch.from_numpy(np.concatenate([Z, np.full((len(Z), 1), release_z)], 1))
        omegas = torch.from_numpy(omega0) + torch.from_numpy(scale) * Zt
        outcome, u, (_, fy, tau) = surrogate.evaluate(omegas)
        err = task.error(outcome, target.expand(len(Z), 2))
        f = err + task.torque_cost / task.error_weight * task.energy(outcome)
        ulim = a.torque_margin * lim
        if task.penalty == "joint_limits":  # the desired (q, qd) inside the shrunk limits
            x = torch.cat([outcome["q"][:, 1:], outcome["qd"][:, 1:]], -1)
            shrink = a.surrogate_limit_margin
            keep = [(task.x_upper - shrink - x).flatten(1), (x - task.x_lower - shrink).flatten(1)]
        else:  # the CoP inside the shrunk foot
            keep = [(toe * fy - tau) / mg, (tau + heel * fy) / mg]
        c = torch.cat([*keep, (1 - u / ulim).flatten(1), (1 + u / ulim).flatten(1)], -1)
        return f.numpy(), c.numpy(), err.numpy()

    cache: dict = {}

    def fd(z: np.ndarray):
        key = z.tobytes()
        if key not in cache:
            h = 1e-6
            f, c, _ = evaluate(np.vstack([z[None], z[None] + h * np.eye(len(z))]))
            cache.clear()
            cache[key] = (f[0], (f[1:] - f[0]) / h, c[0], (c[1:] - c[0]).T / h)
        return cache[key]

    r = minimize(
        lambda z: fd(z)[0],
        z0[:-1].copy(),
        jac=lambda z: fd(z)[1],
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda z: fd(z)[2], "jac": lambda z: fd(z)[3]}],
        options={"maxiter": a.slsqp_iters, "ftol": 1e-7},
    )
    f, c, err = evaluate(r.x[None])
    return np.concatenate([r.x, [release_z]]), float(err[0]), float(c.min()), int(r.nit)


def infeasible(task, outcome) -> torch.Tensor:
    """``(B,)`` bool: the throw pays the task's penalty at some step (and, with the task's
    ``balance_weight`` > 0, its balance term too)."""
    bad = (task.penalty_violation(outcome) > 0).any(-1)
    if task.balance_weight > 0:
        bad = bad | (task.balance_violation(outcome) > 0).any(-1)
    return bad


def margin_violation(task, outcome, margin: float, limit_margin: float) -> torch.Tensor:
    """``(B,)``: for the ``joint_limits`` penalty, ``sum_t`` of the distance (rad, rad/s) of
    (q, qd) beyond the limits shrunk by ``limit_margin``; for a balance penalty, ``sum_t`` of the
    distance (m) of the task's balance point outside ``[-heel + margin, toe - margin]``; with
    ``balance_weight`` > 0 both (the ``balance`` measure's)."""

    def outside_foot(measure):
        x = task.balance_point(outcome, measure).clamp(-10.0, 10.0)
        return (torch.relu(x - (task.toe - margin)) + torch.relu((-task.heel + margin) - x)).sum(-1)

    if task.penalty != "joint_limits":
        return outside_foot(task.penalty)
    out = task.limit_distance(outcome, limit_margin).sum((-1, -2))
    return out + outside_foot(task.balance) if task.balance_weight > 0 else out


def cross_error(task, outcome, targets):
    """The error of every throw ``(B,)`` for every target ``(E, 2)``: ``(E, B)``."""
    B, E = outcome["ball"].shape[0], targets.shape[0]
    ctx = targets[:, None, :].expand(E, B, 2)
    return task.error({"ball": outcome["ball"][None].expand(E, *outcome["ball"].shape)}, ctx)


class Oracle:
    """One CMA-ES per target over ``z``; the best throw known per target."""

    def __init__(self, a, task, targets, idx, omega0, scale) -> None:
        self.a, self.task, self.targets, self.idx = a, task, targets, idx
        self.E, self.P, self.D = len(idx), a.popsize, task.omega_dim
        self.omega0, self.scale = omega0.numpy(), scale.numpy()
        self.best_z = np.zeros((self.E, self.D))
        self.evaluations = {"surrogate": [0] * self.E, "simulator": [0] * self.E}
        self.restarts = [0] * self.E

    def to_omega(self, z: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.omega0 + self.scale * z)

    def new_cma(self, e: int, mean: np.ndarray, sigma: float) -> CMA:
        seed = self.a.seed * 100003 + self.idx[e] * 1009 + self.restarts[e]
        return CMA(mean=mean.copy(), sigma=sigma, population_size=self.P, seed=seed)

    def run(self, phase: str, generations: int, sigma0: float, evaluate) -> None:
        """``evaluate(omegas (B, W)) -> (outcome, extra infeasibility (B,))``."""
        a, E, P, D = self.a, self.E, self.P, self.D
        # the throws to beat: the best so far, scored by this phase's evaluator
        outcome, extra = evaluate(self.to_omega(self.best_z), self.targets)
        task = self.task
        bad0 = (infeasible(task, outcome) | (extra > 0)).numpy()
        err0 = task.error(outcome, self.targets).numpy()
        reward0 = task.reward(outcome, self.targets).numpy()
        best_key = np.where(bad0, -1e9, 0.0) + reward0  # -1e9 * infeasible + reward
        stats = [dict(error=float(err0[e]), fell=bool(bad0[e])) for e in range(E)]
        cmas = [self.new_cma(e, self.best_z[e], sigma0) for e in range(E)]
        stale, cma_best = [0] * E, [math.inf] * E
        ctx = self.targets.repeat_interleave(P, 0)
        own = torch.arange(E).repeat_interleave(P)
        t0 = time.time()
        for gen in range(generations):
            zs = np.stack([np.stack([c.ask() for _ in range(P)]) for c in cmas])  # (E, P, D)
            zf = zs.reshape(E * P, D)
            outcome, extra = evaluate(self.to_omega(zf), ctx)
            task = self.task
            terms = task.reward_terms(outcome, ctx)
            penalty = sum(v for k, v in terms.items() if k != "error")
            bad = infeasible(task, outcome) | (extra > 0)
            mv = (margin_violation(task, outcome, a.margin, a.limit_margin) + extra).numpy()
            own_err = task.error(outcome, ctx).numpy()
            r_own = -task.error_weight * own_err - penalty.numpy()
            objective = np.where(mv > 0, 1e3 + mv, -r_own)
            objective = np.where(np.isfinite(objective), objective, 1e12)
            # every target's score of the feasible throws (the others rank last anyway)
            key = np.full((E, E * P), -np.inf)
            error = np.full((E, E * P), np.inf)
            ok = torch.nonzero(~bad)[:, 0]
            if len(ok):
                sub = {k: v[ok] for k, v in outcome.items()}
                err = cross_error(task, sub, self.targets)  # (E, n_ok)
                error[:, ok.numpy()] = err.numpy()
                key[:, ok.numpy()] = (-task.error_weight * err - penalty[ok]).numpy()
            own_bad = bad.numpy()
            key[own.numpy(), np.arange(E * P)] = np.where(
                own_bad, -1e9 + r_own, key[own.numpy(), np.arange(E * P)]
            )
            error[own.numpy(), np.arange(E * P)] = np.where(
                own_bad, own_err, error[own.numpy(), np.arange(E * P)]
            )
            key = np.where(np.isfinite(key), key, -np.inf)
            for e in range(E):
                self.evaluations[phase][e] += P
                j = int(np.argmax(key[e]))
                if key[e, j] > best_key[e]:
                    best_key[e] = key[e, j]
                    self.best_z[e] = zf[j]
                    stats[e] = dict(error=float(error[e, j]), fell=bool(bad[j]))
                obj_e = objective[e * P : (e + 1) * P]
                cmas[e].tell([(zs[e, p], float(obj_e[p])) for p in range(P)])
                if obj_e.min() < cma_best[e] - 1e-4:
                    cma_best[e], stale[e] = float(obj_e.min()), 0
                else:
                    stale[e] += 1
                if cmas[e].should_stop() or stale[e] >= a.patience:
                    self.restarts[e] += 1
                    cmas[e] = self.new_cma(
                        e, self.best_z[e], sigma0 * 0.5 ** (self.restarts[e] % 3)
                    )
                    stale[e], cma_best[e] = 0, math.inf
            if gen % a.print_every == 0 or gen == generations - 1:
                errs = np.array([s["error"] for s in stats])
                print(
                    f"{phase} gen {gen:5d} {time.time() - t0:7.0f}s  error mean {errs.mean():.3f}"
                    f" max {errs.max():.3f}  infeasible {sum(s['fell'] for s in stats)}/{E}"
                    f"  restarts {sum(self.restarts)}",
                    flush=True,
                )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--generations", type=int, default=150, help="on the true simulator")
    ap.add_argument("--slsqp-iters", type=int, default=150, help="phase 1, per target")
    ap.add_argument(
        "--release-times",
        type=float,
        nargs="+",
        default=[1.2, 1.0],
        help="phase 1 tries these release times (s) in turn until the error is < --good",
    )
    ap.add_argument("--good", type=float, default=0.02, help="m: phase 1 stops trying here")
    ap.add_argument("--torque-margin", type=float, default=0.9, help="phase 1: |u| <= this x limit")
    ap.add_argument(
        "--surrogate-generations", type=int, default=0, help="CMA-ES on the surrogate (phase 1b)"
    )
    ap.add_argument("--popsize", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="outputs/throwing_oracle/throwing_oracle.csv")  # not committed
    ap.add_argument("--targets", default="", help="comma-separated indices into eval_contexts()")
    ap.add_argument("--sigma", type=float, default=1.0, help="phase 1 CMA-ES step size (in z)")
    ap.add_argument("--sim-sigma", type=float, default=0.1, help="phase 2 CMA-ES step size")
    ap.add_argument("--weight-rad", type=float, default=0.1)
    ap.add_argument("--release-s", type=float, default=0.05)
    ap.add_argument("--start", choices=["initial", "zero"], default="zero")
    ap.add_argument("--margin", type=float, default=0.01, help="m, on the true simulator")
    ap.add_argument("--surrogate-margin", type=float, default=0.02, help="m, in phase 1")
    ap.add_argument(
        "--limit-margin", type=float, default=0.02, help="rad, rad/s: joint limits, simulator"
    )
    ap.add_argument(
        "--surrogate-limit-margin",
        type=float,
        default=0.05,
        help="rad, rad/s: joint limits, phase 1",
    )
    ap.add_argument("--patience", type=int, default=60, help="generations without gain -> restart")
    ap.add_argument("--print-every", type=int, default=10)
    ap.add_argument("--save-omegas", default="", help="write the best omegas (.pt) here")
    ap.add_argument(
        "--init-omegas",
        action="append",
        default=[],
        help="start from the omegas saved by --save-omegas (repeatable: the best per target)",
    )
    ap.add_argument("--set", action="append", default=[], help="task constant key=value")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)

    task = build_task(a.set)
    all_targets = task.eval_contexts()
    idx = [int(i) for i in a.targets.split(",")] if a.targets else list(range(len(all_targets)))
    targets = all_targets[idx]
    omega0 = task.initial_omega()
    if a.start == "zero":  # standing still (balanced), the demonstration's release time
        omega0 = torch.cat([torch.zeros_like(omega0[:-1]), omega0[-1:]])
    scale = task.omega_scale(a.weight_rad, a.release_s)
    oracle = Oracle(a, task, targets, idx, omega0, scale)
    loaded: set[int] = set()
    if a.init_omegas:
        # every saved throw for a target is simulated; the best (no fall, then reward) is kept
        cands = {e: [] for e in range(len(idx))}
        for path in a.init_omegas:
            saved = torch.load(path)
            for e, i in enumerate(idx):
                if i in saved["targets"]:
                    j = saved["targets"].index(i)
                    counts = {k: v[j] for k, v in saved.get("evaluations", {}).items()}
                    cands[e].append((saved["omegas"][j], counts))
        for e, cs in cands.items():
            if not cs:
                continue
            oms = torch.stack([c[0] for c in cs])
            ctx = targets[e].expand(len(cs), 2)
            out = task.simulate(ctx, oms)
            bad = infeasible(task, out).to(torch.float64)
            key = -1e9 * bad + task.reward(out, ctx)
            best = int(key.argmax())
            oracle.best_z[e] = ((oms[best] - omega0) / scale).numpy()
            loaded.add(e)
            for phase in oracle.evaluations:  # the runs before, all of them
                oracle.evaluations[phase][e] += sum(c[1].get(phase, 0) for c in cs)
    t0 = time.time()
    surrogate = Surrogate(task)
    if a.slsqp_iters > 0:
        # near targets first; each starts from the nearest target solved so far
        order = sorted(range(len(idx)), key=lambda e: (float(targets[e, 0]), float(targets[e, 1])))
        # targets with a throw from --init-omegas keep it (and seed their neighbours)
        done: list[int] = [e for e in order if e in loaded]
        for e in order:
            if e in loaded:
                continue
            starts = []
            if done:
                near = min(done, key=lambda d: float((targets[d] - targets[e]).norm()))
                starts.append(oracle.best_z[near].copy())
            for t_r in a.release_times:
                z = np.zeros(oracle.D) if not starts else starts[0].copy()
                z[-1] = (t_r - float(omega0[-1])) / float(scale[-1])
                starts.append(z)
            best = None
            for z0 in starts:
                t1 = time.time()
                z, err, cmin, nit = slsqp_seed(
                    surrogate, targets[e], z0, oracle.scale, oracle.omega0, a
                )
                t_r = float(omega0[-1] + scale[-1] * z[-1])
                print(
                    f"slsqp target {targets[e].tolist()} t_r {t_r:.2f}: error {err:.4f} "
                    f"min constraint {cmin:.5f} ({nit} it, {time.time() - t1:.0f}s)",
                    flush=True,
                )
                oracle.evaluations["surrogate"][e] += nit * oracle.D
                if cmin > -1e-3 and (best is None or err < best[0]):
                    best = (err, z)
                if best is not None and best[0] < a.good:
                    break
            if best is not None:
                oracle.best_z[e] = best[1]
                done.append(e)
    if a.surrogate_generations > 0:
        margin = a.margin
        a.margin = a.surrogate_margin

        def fast(omegas, ctx):
            return surrogate(omegas)

        oracle.run("surrogate", a.surrogate_generations, a.sigma, fast)
        a.margin = margin
    if a.generations > 0:

        def simulate(omegas, ctx):
            return task.simulate(ctx, omegas), torch.zeros(len(omegas), dtype=torch.float64)

        oracle.run("simulator", a.generations, a.sim_sigma, simulate)
    wall = time.time() - t0

    # re-simulate the best throws: the reported numbers are the true simulator's
    best_omegas = oracle.to_omega(oracle.best_z)
    out = task.simulate(targets, best_omegas)
    err = task.error(out, targets)
    rew = task.reward(out, targets)
    flags = task.flags(out, targets)
    fell, limits = flags["fell"].bool(), flags["limits"].bool()
    rows = []
    print("target_x target_y  error(m)  limits  fell  reward  evaluations")
    for e in range(len(idx)):
        row = dict(
            target_x=float(targets[e, 0]),
            target_y=float(targets[e, 1]),
            error=float(err[e]),
            limits=int(limits[e]),
            fell=int(fell[e]),
            reward=float(rew[e]),
            evaluations=oracle.evaluations["simulator"][e],
        )
        rows.append(row)
        print(
            f"{row['target_x']:8.2f} {row['target_y']:8.2f}  {row['error']:8.4f}  "
            f"{row['limits']:6d}  {row['fell']:4d}"
            f"  {row['reward']:7.3f}  {row['evaluations']}"
        )
    print(
        f"mean error {err.mean():.4f} m, max {err.max():.4f} m, limit violations "
        f"{int(limits.sum())}/{len(idx)}, CoM falls {int(fell.sum())}/{len(idx)},"
        f" {sum(oracle.evaluations['simulator'])} simulator and "
        f"{sum(oracle.evaluations['surrogate'])} surrogate evaluations, {wall:.0f} s"
    )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    if a.save_omegas:
        torch.save(
            {"targets": idx, "omegas": best_omegas, "evaluations": oracle.evaluations},
            a.save_omegas,
        )


if __name__ == "__main__":
    main()
