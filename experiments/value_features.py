"""Replay a run's next model-based updates under several REPS value functions.

    .venv/bin/python experiments/value_features.py RUN_DIR [--updates 9] \
        [--features quadratic rbf per_context] [--per-context 5] [--region 13,3]

From the run's last checkpoint, refits its forward models on the stored episodes (as its next
update would), then, for each value-function kind (``algorithm.learner.features``), performs
``--updates`` model-based updates of a copy of the policy on that fixed model (fresh model
samples each, nothing real executed) and prints after each: the weight the REPS dual gives the
samples whose context lies beyond ``--region`` (x >= 13 and y >= 3 m by default: the far
corner of the throwing box) against their share of the samples, the policy mean's move there
(in exploration standard deviations) against the grid's median, and the simulator's verdict on
the updated policy mean over the task's grid (mean / max error, where the max is, limits
rate). ``per_context`` draws ``--per-context`` omegas on each context (the same M samples).
Every kind replays the same sequence of generators. Nothing in RUN_DIR is written.
"""

from __future__ import annotations

import argparse
import copy

import torch

from gpreps.config import open_run
from gpreps.learners.reps import ContextualREPS
from gpreps.sources.model import check_omegas_per_context, episodes_training_data
from gpreps.trainer import derive_generator


def replay(tr, features: str, updates: int, per_context: int, region) -> list[dict]:
    task, source, base = tr.task, tr.source, tr.learner
    learner = ContextualREPS(
        epsilon=base.epsilon,
        features=features,
        min_variance=base.min_variance,
        ridge=base.ridge,
        covariance=base.covariance,
        max_entropy_loss=base.max_entropy_loss,
        policy_features=base.policy_features,
    )
    source.omegas_per_context = check_omegas_per_context(
        source.M, per_context if features == "per_context" else 1
    )
    policy = copy.deepcopy(tr.policy)
    gen = derive_generator(tr.seed, "update", tr.iteration + 1)
    grid = task.eval_contexts()
    far = torch.tensor(region, dtype=grid.dtype)
    rows = []
    for k in range(updates):
        samples = source.resample(policy, task, gen)
        keep = torch.isfinite(samples.returns)
        c, w, r = samples.contexts[keep], samples.omegas[keep], samples.returns[keep]
        old = copy.deepcopy(policy)
        weights = learner.dual(c, r).weights.to(torch.float64)  # what the update fits to
        stats = learner.update(policy, c, w, r)
        inside = (c >= far).all(-1)
        sd = old.Sigma.diagonal().sqrt()
        mean = policy.mean(grid)
        moved = ((mean - old.mean(grid)) / sd).norm(dim=-1)
        in_grid = (grid >= far).all(-1)
        out = task.simulate(grid, mean.to(torch.float64))
        err = task.error(out, grid)
        flags = task.flags(out, grid)
        rows.append(
            {
                "update": k + 1,
                "share": float(inside.double().mean()),
                "weight": float(weights[inside].sum()),
                "moved_far": float(moved[in_grid].mean()) if bool(in_grid.any()) else float("nan"),
                "moved_median": float(moved.median()),
                "error": float(err.mean()),
                "error_max": float(err.max()),
                "argmax": grid[err.argmax()].tolist(),
                "limits": float(flags["limits"].mean()) if "limits" in flags else None,
                "ess": stats["ess"],
            }
        )
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--updates", type=int, default=9)
    ap.add_argument("--features", nargs="+", default=["quadratic", "rbf", "per_context"])
    ap.add_argument("--per-context", type=int, default=5)
    ap.add_argument("--region", default="13,3", help="lower corner of the region to watch")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    tr = open_run(a.run_dir)  # the run's store and last checkpoint; nothing written
    episodes = [e for e in tr.store.episodes if not e.failed]
    tr.source.graph.fit(episodes_training_data(tr.task, episodes))
    tr.source.context_model.fit(torch.stack([e.context for e in episodes]), tr.task)
    region = [float(x) for x in a.region.split(",")]
    grid = tr.task.eval_contexts()
    out = tr.task.simulate(grid, tr.policy.mean(grid).to(torch.float64))
    err = tr.task.error(out, grid)
    print(
        f"{a.run_dir}: {len(episodes)} episodes; the policy mean on the grid: "
        f"{float(err.mean()):.3f} m, max {float(err.max()):.2f} m at "
        f"{grid[err.argmax()].tolist()}; region s >= {region}"
    )
    for features in a.features:
        print(
            f"features={features}"
            + (f" ({a.per_context} omegas per context)" if features == "per_context" else "")
        )
        for row in replay(tr, features, a.updates, a.per_context, region):
            limits = "" if row["limits"] is None else f", limits {row['limits']:.2f}"
            print(
                f"  update {row['update']}: region weight {row['weight']:.3f} of share "
                f"{row['share']:.3f}; mean moved {row['moved_far']:.2f} stds there, median "
                f"{row['moved_median']:.2f}; grid {row['error']:.3f} m, max {row['error_max']:.2f}"
                f" at {row['argmax']}{limits}; ess {row['ess']:.0f}"
            )


if __name__ == "__main__":
    main()
