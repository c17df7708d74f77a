"""Hockey runs on the paper's three context distributions: one row per run, then mean +- std.

    python experiments/hockey_distributions.py RUN_DIR [RUN_DIR ...] [--episode 100]

Each RUN_DIR is a ``gpreps-train task=hockey ...`` run directory. Read from its ``metrics.csv``
at the last evaluation at or before ``--episode`` (default: the last one): the mean error and
hit rate on the 3 x 3 x 3 grid over the square box (``eval_error``, ``eval_hit_rate``), on the
AAAI text's disc (``eval_disc_*``) and on the journal's box (``eval_journal_*``); the training
distribution (``task.context_shape``) and the seed from its ``.hydra/config.yaml``; with them how
often the blade went through the floor on each set (``*_floor_rate``, the ``floor`` flag; "-"
for a run that did not record it). Prints a Markdown table and, per training distribution, mean
+- std over the runs, how many runs meet the targets (disc error <= 0.05 m with hit rate >=
0.95; grid error <= 0.10 m) and the largest floor rate of any run on each set.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
from collections import defaultdict
from pathlib import Path

import yaml

SETS = (("grid", "eval"), ("AAAI disc", "eval_disc"), ("journal box", "eval_journal"))


def last_evaluation(run: Path, episode: float | None) -> dict:
    """The last metrics.csv row with an evaluation at or before ``episode`` (None: the last)."""
    rows = [r for r in csv.DictReader(open(run / "metrics.csv")) if r.get("eval_error")]
    if episode is not None:
        rows = [r for r in rows if float(r["episode"]) <= episode]
    if not rows:
        raise SystemExit(f"{run}: no evaluation in metrics.csv at or before episode {episode}")
    return rows[-1]


def run_row(run: Path, episode: float | None) -> dict:
    cfg = yaml.safe_load((run / ".hydra" / "config.yaml").read_text())
    row = last_evaluation(run, episode)
    out = {
        "run": run.name,
        "shape": cfg["task"].get("context_shape", "box"),
        "seed": cfg["seed"],
        "episode": int(float(row["episode"])),
    }
    for _, key in SETS:
        out[f"{key}_error"] = float(row.get(f"{key}_error") or math.nan)
        out[f"{key}_hit_rate"] = float(row.get(f"{key}_hit_rate") or math.nan)
        out[f"{key}_floor_rate"] = float(row.get(f"{key}_floor_rate") or math.nan)
    return out


def mean_std(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.3f}" if values else "-"
    return f"{statistics.mean(values):.3f} +- {statistics.stdev(values):.3f}"


def rate(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:.2f}"


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", type=Path, nargs="+")
    p.add_argument("--episode", type=float, default=None)
    a = p.parse_args(argv)
    rows = sorted((run_row(r, a.episode) for r in a.runs), key=lambda r: (r["shape"], r["seed"]))
    head = " | ".join(f"{name}: error (m) / hit" for name, _ in SETS)
    names = " / ".join(name for name, _ in SETS)
    print(f"| training contexts | seed | episodes | {head} | blade below the floor ({names}) |")
    print("| --- | --- | --- | " + " | ".join("---" for _ in SETS) + " | --- |")
    for r in rows:
        cells = " | ".join(f"{r[k + '_error']:.3f} / {r[k + '_hit_rate']:.2f}" for _, k in SETS)
        floor = " / ".join(rate(r[k + "_floor_rate"]) for _, k in SETS)
        print(f"| {r['shape']} | {r['seed']} | {r['episode']} | {cells} | {floor} |")
    groups = defaultdict(list)
    for r in rows:
        groups[r["shape"]].append(r)
    print()
    for shape, rs in groups.items():
        parts = [
            f"{name} {mean_std([r[k + '_error'] for r in rs])} m "
            f"(hit {mean_std([r[k + '_hit_rate'] for r in rs])})"
            for name, k in SETS
        ]
        disc_ok = sum(r["eval_disc_error"] <= 0.05 and r["eval_disc_hit_rate"] >= 0.95 for r in rs)
        grid_ok = sum(r["eval_error"] <= 0.10 for r in rs)
        floors = [
            [r[k + "_floor_rate"] for r in rs if not math.isnan(r[k + "_floor_rate"])]
            for _, k in SETS
        ]
        floor = " / ".join(rate(max(f)) if f else "-" for f in floors)
        print(
            f"trained on {shape}, {len(rs)} runs: " + "; ".join(parts) + f"; disc target met "
            f"{disc_ok}/{len(rs)}, grid <= 0.10 m {grid_ok}/{len(rs)}; blade below the floor "
            f"on at most {floor} ({names})"
        )
    return rows


if __name__ == "__main__":
    main()
