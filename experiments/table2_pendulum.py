"""Paper Table 2: seconds of real experience until the pendulum's reward limits are first reached.

    python experiments/table2_pendulum.py multirun/table2_pendulum_pilco \\
        multirun/table2_pendulum_gpreps multirun/table2_pendulum_reps [--out DIR]

Reads every ``<sweep>/*/metrics.csv`` (the algorithm from the job's ``.hydra/hydra.yaml``, the
seed from its config). Per seed: the first ``experience_s`` (the seconds of real interaction so
far: an episode lasts until the pendulum falls) at which the evaluated ``eval_reward`` (the
policy mean from the run's fixed start states) is at least -100, -10 and -1.5. Printed and
written (``table2_pendulum.md``, ``.csv``, and ``table2_pendulum.png``, the reward over the
experience): per algorithm the median and the range over the seeds that got there, how many
did, beside the paper's numbers; and how many evaluations after a seed's first -1.5 fell below
-1.5 again, of how many (summed over the seeds). Output goes to the first sweep's folder unless
``--out``.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
from collections import defaultdict
from pathlib import Path

import yaml

LIMITS = (-100.0, -10.0, -1.5)
PAPER = {  # seconds of experience (paper, Table 2)
    "pilco": (10.18, 11.46, 12.18),
    "gpreps": (10.68, 20.52, 38.50),
    "reps": (1425.0, 2300.0, 4075.0),
}


def load(sweeps: list[Path]) -> dict[str, list[list[tuple[float, float]]]]:
    """Per algorithm, per seed: the (experience_s, eval_reward) of the evaluated rows."""
    runs: dict[str, list[list[tuple[float, float]]]] = defaultdict(list)
    for metrics in sorted(m for s in sweeps for m in s.glob("*/metrics.csv")):
        hydra = yaml.safe_load((metrics.parent / ".hydra" / "hydra.yaml").read_text())
        algorithm = hydra["hydra"]["runtime"]["choices"]["algorithm"]
        rows = []
        with open(metrics) as f:
            for r in csv.DictReader(f):
                if r.get("eval_reward") not in (None, ""):
                    rows.append((float(r["experience_s"]), float(r["eval_reward"])))
        runs[algorithm].append(rows)
    return runs


def first_reached(rows: list[tuple[float, float]], limit: float) -> float:
    return next((s for s, r in rows if r >= limit), math.nan)


def relapses(rows: list[tuple[float, float]], limit: float = LIMITS[-1]) -> tuple[int, int]:
    """``(k, n)``: of the ``n`` evaluations after the first at ``limit`` or better, ``k`` fell
    below it again (``(0, 0)`` where the limit was never reached)."""
    i = next((i for i, (_, r) in enumerate(rows) if r >= limit), None)
    later = [] if i is None else [r for _, r in rows[i + 1 :]]
    return sum(r < limit for r in later), len(later)


def table(runs) -> list[dict]:
    out = []
    for algorithm, seeds in sorted(runs.items()):
        row = {"algorithm": algorithm, "seeds": len(seeds)}
        for limit in LIMITS:
            t = [first_reached(rows, limit) for rows in seeds]
            got = [x for x in t if math.isfinite(x)]
            row[f"{limit:g}_median_s"] = statistics.median(got) if got else math.nan
            row[f"{limit:g}_min_s"] = min(got) if got else math.nan
            row[f"{limit:g}_max_s"] = max(got) if got else math.nan
            row[f"{limit:g}_reached"] = len(got)
        k, n = (sum(x) for x in zip(*(relapses(rows) for rows in seeds)))
        row["relapses"], row["after_balance"] = k, n
        row["final_reward_median"] = statistics.median(rows[-1][1] for rows in seeds)
        row["experience_max_s"] = max(rows[-1][0] for rows in seeds)
        out.append(row)
    return out


def markdown(rows: list[dict]) -> str:
    head = "| algorithm | seeds | " + " | ".join(f"R >= {x:g}: s (paper)" for x in LIMITS)
    tail = f" | later evaluations below {LIMITS[-1]:g} | final R (median) |"
    lines = [head + tail, "|" + " --- |" * (len(LIMITS) + 4)]
    for r in rows:
        cells = []
        for i, x in enumerate(LIMITS):
            paper = PAPER.get(r["algorithm"], (math.nan,) * 3)[i]
            n, med = r[f"{x:g}_reached"], r[f"{x:g}_median_s"]
            if n:
                lo, hi = r[f"{x:g}_min_s"], r[f"{x:g}_max_s"]
                cells.append(f"{med:.1f} [{lo:.1f}, {hi:.1f}], {n}/{r['seeds']} ({paper:g})")
            else:
                cells.append(f"not in {r['experience_max_s']:.0f} s, 0/{r['seeds']} ({paper:g})")
        lines.append(
            f"| {r['algorithm']} | {r['seeds']} | "
            + " | ".join(cells)
            + f" | {r['relapses']} of {r['after_balance']} | {r['final_reward_median']:.3g} |"
        )
    return "\n".join(lines)


def plot(runs, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (algorithm, seeds) in enumerate(sorted(runs.items())):
        for k, rows in enumerate(seeds):
            s = [max(x, 0.05) for x, _ in rows]
            ax.plot(
                s,
                [-r for _, r in rows],
                color=f"C{i}",
                alpha=0.6,
                lw=1,
                label=algorithm if k == 0 else None,
            )
    for x in LIMITS:
        ax.axhline(-x, color="k", ls=":", lw=0.8)
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="real experience (s)",
        ylabel="-eval reward (policy mean)",
        title="4-link pendulum (paper Table 2)",
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweeps", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="default: the first sweep's folder")
    a = ap.parse_args(argv)
    runs = load(a.sweeps)
    if not runs:
        raise SystemExit(f"no metrics.csv under {[str(s) for s in a.sweeps]}")
    rows = table(runs)
    out = a.out or a.sweeps[0]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "table2_pendulum.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    text = markdown(rows)
    (out / "table2_pendulum.md").write_text(text + "\n")
    plot(runs, out / "table2_pendulum.png")
    print(text)
    print(f"wrote {out}/table2_pendulum.{{md,csv,png}}")


if __name__ == "__main__":
    main()
