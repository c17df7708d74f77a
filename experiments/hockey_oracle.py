"""The "best achievable" line of the hockey task: CMA-ES per evaluation context, on the simulator.

For every context of the evaluation grid (``task.eval_contexts()``, or ``--contexts 0,13,26``)
CMA-ES (``cmaes.CMA``) tunes omega (15: final joint positions, final joint velocities, tau) in
the initial policy's units, ``omega = mean + std * z`` (the demonstration's omega and the
initial exploration of ``conf/task/hockey.yaml``), starting at z = 0 with step ``--sigma``, and
maximises the task's own reward on the true simulator (``task.simulate``; the populations of
all contexts go into one call per generation). A context stops once its error is below
``--good`` m with a hit. Reported per context: the best reward, its error |d* - d| (m), hit,
travel d and the evaluations used; then the mean error and the hit rate, i.e. the eval_error a
perfect learner could reach.

    .venv/bin/python experiments/hockey_oracle.py --generations 40 \\
        --out outputs/hockey_oracle/hockey_oracle.csv [--save-omegas oracle.pt]

``--save-omegas`` keeps the contexts and best omegas for ``experiments/policy_class.py``.

``--set key=value`` overrides a constant of the task YAML (for calibration).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import torch
from cmaes import CMA

from gpreps.bench.hockey import build_task


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--contexts", default="", help="comma-separated indices into eval_contexts()")
    ap.add_argument("--generations", type=int, default=40)
    ap.add_argument("--popsize", type=int, default=12)
    ap.add_argument("--sigma", type=float, default=1.0, help="initial step, in exploration stds")
    ap.add_argument("--good", type=float, default=0.01, help="m: a context stops here")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="task constant key=value")
    ap.add_argument("--out", default="outputs/hockey_oracle/hockey_oracle.csv")  # not committed
    ap.add_argument("--save-omegas", default="", help="write the contexts and best omegas (.pt)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    task = build_task(a.set)
    contexts = task.eval_contexts()
    if a.contexts:
        contexts = contexts[[int(i) for i in a.contexts.split(",")]]
    E, W, P = contexts.shape[0], task.omega_dim, a.popsize
    mean, std = task.initial_omega().numpy(), task.initial_std.numpy()
    opt = [
        CMA(mean=np.zeros(W), sigma=a.sigma, population_size=P, seed=a.seed + e) for e in range(E)
    ]
    best = [{"reward": -np.inf, "z": np.zeros(W)} for _ in range(E)]
    evaluations = np.zeros(E, dtype=int)
    active = list(range(E))
    t0 = time.perf_counter()

    def score(zs: np.ndarray, ctx: torch.Tensor) -> dict[str, np.ndarray]:
        omegas = torch.as_tensor(mean + std * zs, dtype=torch.float64)
        out = task.simulate(ctx, omegas)
        return {
            "reward": task.reward(out, ctx).numpy(),
            "error": task.error(out, ctx).numpy(),
            "hit": task.flags(out, ctx)["hit"].numpy(),
            "travel": task.travel(out).numpy(),
        }

    first = score(np.zeros((E, W)), contexts)  # the demonstration itself
    for e in range(E):
        best[e].update({k: v[e] for k, v in first.items()})
    evaluations += 1
    for gen in range(a.generations):
        active = [e for e in active if not (best[e]["error"] < a.good and best[e]["hit"] > 0)]
        if not active:
            break
        zs = np.stack([np.stack([opt[e].ask() for _ in range(P)]) for e in active])  # (A, P, W)
        ctx = contexts[active][:, None].expand(len(active), P, -1).reshape(-1, contexts.shape[1])
        s = score(zs.reshape(-1, W), ctx)
        for i, e in enumerate(active):
            r = s["reward"][i * P : (i + 1) * P]
            opt[e].tell([(zs[i, j], -float(r[j])) for j in range(P)])
            evaluations[e] += P
            j = int(np.argmax(r))
            if r[j] > best[e]["reward"]:
                best[e] = {"z": zs[i, j]} | {k: v[i * P + j] for k, v in s.items()}
        errs = np.array([b["error"] for b in best])
        print(
            f"generation {gen + 1}: {len(active)} contexts active, mean best error "
            f"{errs.mean():.3f} m, {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
    rows = []
    for e in range(E):
        row = {n: float(contexts[e, j]) for j, n in enumerate(task.context_names)}
        row |= {k: float(best[e][k]) for k in ("reward", "error", "hit", "travel")}
        row["evaluations"] = int(evaluations[e])
        rows.append(row)
        print(", ".join(f"{k} {v:.3g}" for k, v in row.items()))
    errs = np.array([r["error"] for r in rows])
    hits = np.array([r["hit"] for r in rows])
    print(
        f"oracle: mean error {errs.mean():.4f} m, max {errs.max():.4f}, hit rate {hits.mean():.2f}"
    )
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {out}")
    if a.save_omegas:
        omegas = torch.as_tensor(mean + std * np.stack([b["z"] for b in best]))
        torch.save({"contexts": contexts, "omegas": omegas}, a.save_omegas)
        print(f"wrote {a.save_omegas}")


if __name__ == "__main__":
    main()
