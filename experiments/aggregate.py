"""Aggregate a Hydra multirun into learning curves: mean +- std over seeds per algorithm.

    python experiments/aggregate.py multirun/cannon_model_free --name cannon_model_free
    python experiments/aggregate.py multirun/cannon_model_free multirun/cannon_gpreps \
        --name cannon_all

Reads every ``<sweep>/*/metrics.csv`` (the job's algorithm and seed from its
``.hydra/overrides.yaml``), writes ``experiments/results/<name>.csv`` (algorithm, episode, mean
and std of eval_reward and eval_error, number of seeds) and ``<name>.png`` (log x-axis), and prints
a table of the final values and of the real episodes each algorithm needed to reach thresholds.

    python experiments/aggregate.py multirun/fig3_throwing_model_based \
        multirun/fig3_throwing_reps multirun/fig3_throwing_extra_context --name fig3_throwing \
        --at 40 60 --no-falls --best-achievable experiments/results/throwing_oracle.csv

Output goes to the first sweep's folder unless ``--out`` names another (committed results are
written only on purpose). A job whose overrides set ``algorithm.learner.covariance`` is labelled
``<algorithm>[<covariance>]``. ``--error-keys``: the per-seed thresholds for these error columns
(e.g. ``eval_error_near eval_error_far``, throwing's target regions).

``--at-least KEY=VALUE``: per seed, the first episode where an eval column reaches a level
(e.g. ``eval_hit_rate=0.8``: hockey's "hits reliably").

``--at``: the mean +- std eval reward, eval error and fall rate at these episodes (the last
evaluation at or before each); ``--no-falls``: a threshold counts only where the eval fall rate
is 0 too (per seed: the first episode where that seed's own evaluation meets it; median and how
many seeds got there); ``--best-achievable``: a per-target CSV (``error``, ``reward`` columns,
e.g. the throwing oracle) drawn as a horizontal line.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
from collections import defaultdict
from pathlib import Path

import yaml


def load_runs(
    sweeps: list[Path], labels: list[str] | None = None
) -> tuple[dict[str, list[list[dict]]], dict]:
    """Per algorithm: each seed's evaluated rows, and each job's (update seconds, wall seconds).
    ``labels`` (one per sweep): appended to its jobs' algorithm names, ``gpreps[<label>]``."""
    runs: dict[str, list[list[dict]]] = defaultdict(list)
    timing: dict[str, list[tuple[list[float], float]]] = defaultdict(list)
    tag = dict(zip(sweeps, labels)) if labels else {}
    found = sorted((m, sweep) for sweep in sweeps for m in sweep.glob("*/metrics.csv"))
    for metrics, sweep in found:
        overrides = yaml.safe_load((metrics.parent / ".hydra" / "overrides.yaml").read_text())
        kv = dict(o.split("=", 1) for o in overrides)
        algorithm = kv.get("algorithm", "reps")
        hydra_yaml = metrics.parent / ".hydra" / "hydra.yaml"
        if hydra_yaml.exists():  # the algorithm chosen, also where an experiment set it
            choices = yaml.safe_load(hydra_yaml.read_text())["hydra"]["runtime"]["choices"]
            algorithm = choices.get("algorithm", algorithm)
        covariance = kv.get("algorithm.learner.covariance")
        if covariance:  # a covariance fit other than the algorithm's default, e.g. gpreps[ml]
            algorithm = f"{algorithm}[{covariance}]"
        if tag.get(sweep):
            algorithm = f"{algorithm}[{tag[sweep]}]"
        with open(metrics) as f:
            rows = [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]
        runs[algorithm].append([r for r in rows if "eval_reward" in r])
        updates = [r["update_s"] for r in rows if "update_s" in r]
        wall = rows[-1].get("wall_s") if rows else None
        if wall is None:  # runs from before the wall_s column: the job's file times
            start = (metrics.parent / ".hydra" / "overrides.yaml").stat().st_mtime
            wall = metrics.stat().st_mtime - start
        timing[algorithm].append((updates, wall))
    return runs, timing


def median(v: list[float]) -> float:
    return statistics.median(v) if v else float("nan")


def curve(rows_per_seed: list[list[dict]], key: str) -> list[tuple[float, float, float, int]]:
    by_episode: dict[float, list[float]] = defaultdict(list)
    for rows in rows_per_seed:
        for r in rows:
            by_episode[r["episode"]].append(r[key])
    out = []
    for ep in sorted(by_episode):
        v = by_episode[ep]
        out.append((ep, statistics.fmean(v), statistics.pstdev(v), len(v)))
    return out


def episodes_to_reach(points, threshold: float) -> float:
    """First episode where the mean error is at most ``threshold`` (nan: never)."""
    for ep, m, _, _ in points:
        if m <= threshold:
            return ep
    return float("nan")


def value_at(rows: list[dict], episode: float, key: str) -> float:
    """The last evaluation at or before ``episode`` of one seed (nan: none)."""
    if not rows or max(r["episode"] for r in rows) < episode:
        return float("nan")  # this seed's run has not got that far
    before = [r for r in rows if r["episode"] <= episode and key in r]
    return before[-1][key] if before else float("nan")


def seed_reach(
    rows: list[dict], threshold: float, zero: list[str] = (), key: str = "eval_error"
) -> float:
    """First episode where this seed's ``key`` (eval error) <= threshold with every rate in
    ``zero`` (e.g. ``eval_fell_rate``) at 0."""
    for r in rows:
        if key not in r:
            continue
        if r[key] <= threshold and all(r.get(z, 0.0) == 0 for z in zero):
            return r["episode"]
    return float("nan")


def mean_std(values: list[float]) -> tuple[float, float]:
    v = [x for x in values if not math.isnan(x)]
    if not v:
        return float("nan"), float("nan")
    return statistics.fmean(v), statistics.pstdev(v)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sweep", type=Path, nargs="+", help="one or more multirun directories")
    p.add_argument("--name", required=True)
    p.add_argument(
        "--labels",
        nargs="*",
        help="one per sweep, appended to its algorithm names (gpreps[<label>]): compare "
        "variants of one algorithm",
    )
    p.add_argument("--out", type=Path, help="output folder (default: the first sweep's)")
    p.add_argument("--thresholds", type=float, nargs="*", default=[1.0, 0.5, 0.3])
    p.add_argument("--at", type=float, nargs="*", default=[], help="episodes to report")
    p.add_argument(
        "--reward-thresholds", type=float, nargs="*", default=[], help="mean eval reward levels"
    )
    p.add_argument("--no-falls", action="store_true", help="thresholds need fall rate 0")
    p.add_argument(
        "--zero",
        action="append",
        default=[],
        metavar="FLAG",
        help="thresholds need eval_<FLAG>_rate 0 too (repeatable; e.g. --zero limits)",
    )
    p.add_argument("--best-achievable", type=Path, help="per-target CSV with error, reward")
    p.add_argument(
        "--error-keys",
        nargs="*",
        default=["eval_error"],
        help="error columns for the per-seed thresholds (e.g. eval_error_near eval_error_far)",
    )
    p.add_argument(
        "--at-least",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="per seed, episodes until an eval column reaches a level (e.g. eval_hit_rate=0.8)",
    )
    a = p.parse_args(argv)
    if a.out is None:
        a.out = a.sweep[0]
    best = None
    if a.best_achievable:
        with open(a.best_achievable) as f:
            rows = list(csv.DictReader(f))
        best = {k: sum(float(r[k]) for r in rows) / len(rows) for k in ("reward", "error")}
    if a.labels and len(a.labels) != len(a.sweep):
        p.error(f"--labels has {len(a.labels)} entries for {len(a.sweep)} sweeps")
    runs, timing = load_runs(a.sweep, a.labels)
    if not runs:
        raise SystemExit(f"no */metrics.csv under {[str(x) for x in a.sweep]}")
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / f"{a.name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "algorithm",
                "episode",
                "reward_mean",
                "reward_std",
                "error_mean",
                "error_std",
                "seeds",
            ]
        )
        for algo, seeds in sorted(runs.items()):
            for (ep, rm, rs, n), (_, em, es, _) in zip(
                curve(seeds, "eval_reward"), curve(seeds, "eval_error")
            ):
                w.writerow([algo, int(ep), f"{rm:.5g}", f"{rs:.5g}", f"{em:.5g}", f"{es:.5g}", n])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["eval_reward", "eval_error"]
    for rate in ("eval_limits_rate", "eval_fell_rate", "eval_hit_rate"):
        if any(rate in r for seeds in runs.values() for rows in seeds for r in rows):
            keys.append(rate)
    fig, axes = plt.subplots(1, len(keys), figsize=(5.5 * len(keys), 4))
    for algo, seeds in sorted(runs.items()):
        for ax, key in zip(axes, keys):
            pts = curve(seeds, key)
            ep = [max(x[0], 1) for x in pts]
            m = [x[1] for x in pts]
            s = [x[2] for x in pts]
            ax.plot(ep, m, label=f"{algo} ({len(seeds)} seeds)")
            ax.fill_between(
                ep, [a_ - b for a_, b in zip(m, s)], [a_ + b for a_, b in zip(m, s)], alpha=0.2
            )
            ax.set_xscale("log")
            ax.set_xlabel("real episodes")
            ax.set_ylabel(key.replace("_", " "))
    if best is not None:
        for ax, key in zip(axes, ("reward", "error")):
            ax.axhline(best[key], color="k", ls="--", lw=1, label="best achievable (oracle)")
    for ax in axes[2:]:
        ax.set_ylim(-0.05, 1.05)
    axes[0].set_yscale("symlog", linthresh=1.0)
    axes[0].legend(fontsize=8)
    axes[1].set_yscale("log")
    fig.suptitle(a.name)
    fig.tight_layout()
    fig.savefig(a.out / f"{a.name}.png", dpi=110)

    head = (
        "| algorithm | seeds | final episode | final eval reward | final eval error (m) | "
        + " | ".join(f"episodes to error <= {t}" for t in a.thresholds)
        + " |"
    )
    print(head)
    print("|" + " --- |" * (5 + len(a.thresholds)))
    for algo, seeds in sorted(runs.items()):
        rew, err = curve(seeds, "eval_reward"), curve(seeds, "eval_error")
        reach = " | ".join(f"{episodes_to_reach(err, t):.0f}" for t in a.thresholds)
        print(
            f"| {algo} | {len(seeds)} | {rew[-1][0]:.0f} | {rew[-1][1]:.3f} +- {rew[-1][2]:.3f} | "
            f"{err[-1][1]:.3f} +- {err[-1][2]:.3f} | {reach} |"
        )
    if a.reward_thresholds:
        print()
        print("Real episodes until the seeds' mean eval reward >= level:")
        for algo, seeds in sorted(runs.items()):
            rew = curve(seeds, "eval_reward")
            hits = []
            for level in a.reward_thresholds:
                ep = next((e for e, m, _, _ in rew if m >= level), float("nan"))
                hits.append(f"{level:g}: {'never' if math.isnan(ep) else f'{ep:.0f}'}")
            print(f"  {algo}: " + "; ".join(hits))
    if a.at:
        print()
        flags = [
            k
            for k in ("limits", "fell")
            if any(f"eval_{k}_rate" in r for seeds in runs.values() for rows in seeds for r in rows)
        ]
        cols = " | ".join(
            f"reward @ {e:.0f} | error @ {e:.0f} (m)" + "".join(f" | {k} @ {e:.0f}" for k in flags)
            for e in a.at
        )
        print(f"| algorithm | {cols} |")
        print("|" + " --- |" * (1 + (2 + len(flags)) * len(a.at)))
        for algo, seeds in sorted(runs.items()):
            cells = []
            for e in a.at:
                rm, rs = mean_std([value_at(rows, e, "eval_reward") for rows in seeds])
                em, es = mean_std([value_at(rows, e, "eval_error") for rows in seeds])
                cells += [f"{rm:.2f} +- {rs:.2f}", f"{em:.3f} +- {es:.3f}"]
                for k in flags:
                    fm, _ = mean_std([value_at(rows, e, f"eval_{k}_rate") for rows in seeds])
                    cells.append(f"{fm:.2f}")
            print(f"| {algo} | " + " | ".join(cells) + " |")
    zero = (["eval_fell_rate"] if a.no_falls else []) + [f"eval_{f}_rate" for f in a.zero]
    if zero or a.at:
        print()
        cond = f" with {' and '.join(z[5:-5] + ' rate 0' for z in zero)}" if zero else ""
        for key in a.error_keys:
            print(f"Per seed, real episodes until {key} <= threshold{cond}")
            print("(median [min, max], seeds that got there; final value mean +- std):")
            for algo, seeds in sorted(runs.items()):
                parts = []
                for t in a.thresholds:
                    reach = [seed_reach(r, t, zero, key) for r in seeds]
                    reach = sorted(x for x in reach if not math.isnan(x))
                    if reach:
                        got = f"({len(reach)}/{len(seeds)})"
                        parts.append(
                            f"{t} m: {median(reach):.0f} [{reach[0]:.0f}, {reach[-1]:.0f}] {got}"
                        )
                    else:
                        parts.append(f"{t} m: never (0/{len(seeds)})")
                fm, fs = mean_std([r[-1].get(key, float("nan")) for r in seeds if r])
                print(f"  {algo}: " + "; ".join(parts) + f"; final {fm:.3f} +- {fs:.3f}")
    for spec in a.at_least:
        key, _, level = spec.partition("=")
        level = float(level)
        print()
        print(f"Per seed, real episodes until {key} >= {level:g} (median [min, max], seeds):")
        for algo, seeds in sorted(runs.items()):
            reach = [
                next((r["episode"] for r in rows if r.get(key, -math.inf) >= level), math.nan)
                for rows in seeds
            ]
            got = sorted(x for x in reach if not math.isnan(x))
            text = (
                f"{median(got):.0f} [{got[0]:.0f}, {got[-1]:.0f}] ({len(got)}/{len(seeds)})"
                if got
                else f"never (0/{len(seeds)})"
            )
            print(f"  {algo}: {text}")
    print()
    print("Wall time (this machine): median seconds per policy update, median minutes per run")
    for algo, jobs in sorted(timing.items()):
        ups = [u for updates, _ in jobs for u in updates]
        print(
            f"  {algo}: {median(ups):.2f} s per update ({len(ups)} updates), "
            f"{median([w for _, w in jobs]) / 60:.1f} min per run ({len(jobs)} runs)"
        )
    print(f"wrote {a.out / (a.name + '.csv')} and {a.out / (a.name + '.png')}")


if __name__ == "__main__":
    main()
