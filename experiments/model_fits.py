"""Forward-model fits along a run: time and quality of GP-fit variants (warm starts, kernels).

For store sizes E = --from .. --to (one new episode each, as between two GPREPS updates), each
variant fits the task's forward-model graph on the first E episodes, carrying its nodes from
one E to the next exactly as a run does (so a warm-started node continues its previous fit),
and is scored on the next --held-out episodes, which no fit has seen:

* ``fit_<node>_s``, ``fit_<node>_iterations``, ``fit_<node>_warm``: the fit;
* ``loss_<node>``: the fit's negative evidence per data point (lower is better);
* ``model_<node>_error``: one-step error, the RMSE of the node's predictive mean standardised
  by the spread of its targets (the TensorBoard ``model/`` curves; 0 perfect, 1 no better
  than the mean);
* long horizon: the held-out episodes' (context, omega) rolled out through the whole graph
  (L trajectories each, float32 as in GPREPS): ``reward_rmse`` of the predicted mean reward
  against the real one, and ``error_mae`` of the predicted task error (m).

The episodes are a run's own (``--run <run dir>``: what GPREPS saw, in order), or fresh ones
of the task's initial policy (``--episodes N``, seeded). Variants are Hydra overrides of
``gpreps-train task=<task> algorithm=gpreps``::

    python experiments/model_fits.py --task throwing \\
        --run multirun/i10_fig3/model_based_entropy/<seed 0 dir> --from 10 --to 40 \\
        --variant scratch=model.nodes.dynamics.warm_start=false \\
        --variant warm=model.nodes.dynamics.warm_start=true

Writes ``model_fits.csv`` (one row per variant and E) and prints the medians over E per variant
to ``--out`` (default ``outputs/model_fits/<time>``).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra.utils import instantiate

from gpreps.bench.update import build, compose
from gpreps.data import EpisodeStore
from gpreps.sources.model import episodes_training_data, held_out_errors


def long_horizon(task, graph, episodes, L: int, seed: int) -> dict[str, float]:
    """The held-out ``episodes`` rolled out through ``graph``: RMSE of the predicted mean
    reward and MAE of the predicted mean error against the real ones."""
    c = torch.stack([e.context for e in episodes]).to(torch.float32)
    w = torch.stack([e.omega for e in episodes]).to(torch.float32)
    g = graph.to(dtype=torch.float32)
    with torch.no_grad():
        out = task.rollout(g, c, w, L, torch.Generator().manual_seed(seed))
        cl = c[:, None].expand(-1, L, -1)
        r = task.reward(out, cl).to(torch.float64)
        err = task.error(out, cl).to(torch.float64)
    true_r = torch.tensor([e.reward for e in episodes], dtype=torch.float64)
    true_e = torch.tensor([e.error for e in episodes], dtype=torch.float64)
    r_mean = torch.nanmean(torch.where(torch.isfinite(r), r, torch.nan), 1)
    e_mean = torch.nanmean(torch.where(torch.isfinite(err), err, torch.nan), 1)
    return {
        "reward_rmse": float((r_mean - true_r).pow(2).mean().sqrt()),
        "error_mae": float((e_mean - true_e).abs().mean()),
    }


def fit_along(task, cfg, episodes, sizes, held_out: int, L: int) -> list[dict[str, float]]:
    graph = instantiate(cfg.model)
    rows = []
    for E in sizes:
        seen, new = episodes[:E], episodes[E : E + held_out]
        data = episodes_training_data(task, seen)
        t0 = time.perf_counter()
        graph.fit(data)
        row = {"E": E, "fit_s": time.perf_counter() - t0}
        row.update({f"fit_{k}_s": v for k, v in graph.fit_seconds.items()})
        row.update(graph.fit_info)
        for name, node in graph.nodes.items():
            loss = getattr(getattr(node, "model", None), "final_loss", None)
            if loss is not None:
                row[f"loss_{name}"] = float(loss)
        if new:
            row.update(held_out_errors(graph, task, new, data))
            row.update(long_horizon(task, graph, new, L, seed=E))
        rows.append(row)
        print(
            f"  E = {E:3d}  fit {row['fit_s']:.2f} s  "
            + "  ".join(f"{k} {v:.4g}" for k, v in row.items() if k.startswith(("model_", "rew"))),
            flush=True,
        )
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="throwing")
    p.add_argument("--run", help="a run directory whose episodes to use (its episodes/)")
    p.add_argument(
        "--episodes", type=int, default=45, help="without --run: initial-policy episodes"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--from", dest="start", type=int, default=10)
    p.add_argument("--to", dest="stop", type=int, default=40)
    p.add_argument("--every", type=int, default=1, help="score every this many store sizes")
    p.add_argument("--held-out", type=int, default=5)
    p.add_argument("--trajectories", type=int, default=20, help="L of the long-horizon check")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=OVERRIDE[,OVERRIDE]")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="OVERRIDE",
        help="an override of the task and of every variant (e.g. experiment=... or task.X=...)",
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    variants = {}
    for v in args.variant or ["defaults="]:
        name, _, rest = v.partition("=")
        variants[name] = [o for o in rest.split(",") if o]
    out = Path(args.out or f"outputs/model_fits/{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    common = [f"seed={args.seed}", *args.set]  # of the task and every variant
    base = compose(args.task, common)
    task = instantiate(base.task)
    if args.run:
        episodes = [e for e in EpisodeStore(Path(args.run) / "episodes").episodes if not e.failed]
    else:
        with tempfile.TemporaryDirectory() as tmp:
            trainer = build(base, Path(tmp) / "run", args.episodes)
            episodes = [e for e in trainer.store.episodes if not e.failed]
    stop = min(args.stop, len(episodes) - 1)
    sizes = list(range(args.start, stop + 1, args.every))
    print(
        f"{args.task}: {len(episodes)} episodes, store sizes {sizes[0]}..{sizes[-1]}, "
        f"held out {args.held_out}, torch threads {torch.get_num_threads()}",
        flush=True,
    )
    cfgs = {n: compose(args.task, [*common, *o]) for n, o in variants.items()}
    rows = []
    for name, overrides in variants.items():
        print(f"variant {name}: {' '.join(overrides) or '(the defaults)'}", flush=True)
        for row in fit_along(task, cfgs[name], episodes, sizes, args.held_out, args.trajectories):
            rows.append({"variant": name, **row})
        keys = list(dict.fromkeys(k for r in rows for k in r))
        with open(out / "model_fits.csv", "w", newline="") as f:  # after each variant
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    print(f"\nmedians over store sizes ({out / 'model_fits.csv'}):")
    cols = [k for k in keys if k not in ("variant", "E")]
    print("| variant | " + " | ".join(cols) + " |")
    print("| --- " * (len(cols) + 1) + "|")
    for name in variants:
        rs = [r for r in rows if r["variant"] == name]
        med = [
            statistics.median(r[k] for r in rs if k in r)
            if any(k in r for r in rs)
            else float("nan")
            for k in cols
        ]
        print(f"| {name} | " + " | ".join(f"{v:.4g}" for v in med) + " |")


if __name__ == "__main__":
    sys.exit(main())
