"""Where a hockey policy's grid error is, and whether its own models see it coming.

    python experiments/hockey_grid_cells.py RUN_DIR [RUN_DIR ...] [--trajectories 20] [--seed 0] \
        [--set KEY=VALUE ...]

For each run: plays the final policy's mean on the task's 3 x 3 x 3 evaluation grid in the
simulator (as ``gpreps-eval RUN --set grid`` does), refits the run's forward-model graph on all
its stored episodes (as the next update would, from scratch) and predicts the same plays L times
each through it. Prints one row per (target_y, d*) cell, pooled over the runs and the grid's
three target_x: the real mean error |d* - d| and miss rate, the cell's share of the whole grid
error, and the models' predicted error and miss rate for the same omegas. ``--set`` changes
each run's config before the refit (e.g. ``model.nodes.collision.sample_scale=0``: that node's
mean in place of its draws). A cell where the real and the predicted error agree is one the
models know the policy fails at (what limits it there is the update, not model bias); one where
the prediction is far lower is model bias. Nothing in RUN_DIR is written.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import torch

from gpreps.sources.model import episodes_training_data


def run_cells(run_dir: str, L: int, seed: int, overrides=()) -> list[dict]:
    """One dict per grid context of ``run_dir``'s final policy: context, real error and hit,
    the models' predicted error and hit rate (mean over L predictions)."""
    from gpreps.config import evaluate_run, open_run

    tr = open_run(run_dir, list(overrides))
    task, graph = tr.task, tr.source.graph
    if "strike" not in getattr(task, "model_nodes", ()):
        raise SystemExit(f"hockey_grid_cells: {run_dir} is not a hockey run")
    contexts = task.eval_contexts().to(torch.float64)
    real = evaluate_run(run_dir, contexts, seed, task=task)  # what gpreps-eval --set grid plays
    W = sum(k.startswith("omega_") for k in real[0])
    omegas = torch.tensor([[r[f"omega_{j}"] for j in range(W)] for r in real], dtype=torch.float64)
    episodes = [e for e in tr.store.episodes if not e.failed]
    graph.fit(episodes_training_data(task, episodes))
    graph.to(dtype=torch.float32)  # as the sample source rolls out
    with torch.no_grad():
        p = task.rollout(
            graph, contexts.float(), omegas.float(), L, torch.Generator().manual_seed(seed)
        )
    p = {k: v.double() for k, v in p.items()}
    cl = contexts[:, None].expand(-1, L, -1)
    pred_err = task.error(p, cl).mean(1)
    pred_hit = (task.flags(p, cl)["hit"] > 0).double().mean(1)
    return [
        {
            "context": contexts[k].tolist(),
            "real_error": real[k]["error"],
            "real_hit": real[k]["hit"] > 0,
            "pred_error": float(pred_err[k]),
            "pred_hit": float(pred_hit[k]),
        }
        for k in range(contexts.shape[0])
    ]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+")
    ap.add_argument("--trajectories", type=int, default=20, help="predictions per play")
    ap.add_argument("--seed", type=int, default=0, help="of the simulator and the predictions")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE config override")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cells: dict[tuple, list[dict]] = defaultdict(list)
    total = []
    for run in a.run_dirs:
        rows = run_cells(run, a.trajectories, a.seed, a.set)
        err = sum(r["real_error"] for r in rows) / len(rows)
        pred = sum(r["pred_error"] for r in rows) / len(rows)
        print(f"{run}: grid error {err:.3f} m real, {pred:.3f} m predicted by its models")
        for r in rows:
            cells[(round(r["context"][1], 3), round(r["context"][2], 3))].append(r)
            total.append(r["real_error"])
    whole = sum(total)
    print(
        "| target_y (m) | d* (m) | real error (m) | real miss rate | share of the grid error "
        "| predicted error (m) | predicted miss rate |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    out = {}
    for key in sorted(cells):
        rs = cells[key]
        n = len(rs)
        row = {
            "real_error": sum(r["real_error"] for r in rs) / n,
            "real_miss": sum(not r["real_hit"] for r in rs) / n,
            "share": sum(r["real_error"] for r in rs) / whole if whole > 0 else float("nan"),
            "pred_error": sum(r["pred_error"] for r in rs) / n,
            "pred_miss": sum(1.0 - r["pred_hit"] for r in rs) / n,
        }
        out[key] = row
        print(
            f"| {key[0]:.2f} | {key[1]:.2f} | {row['real_error']:.3f} | {row['real_miss']:.2f} "
            f"| {row['share']:.2f} | {row['pred_error']:.3f} | {row['pred_miss']:.2f} |"
        )
    return out


if __name__ == "__main__":
    main()
