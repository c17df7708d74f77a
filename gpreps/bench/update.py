"""End-to-end benchmark of one GPREPS update: fit every node, sample M x L, score, REPS.

Run as::

    python -m gpreps.bench.update --task throwing --episodes 10,20,40 [--repeats 3] \\
        [--threads 1] [--set algorithm.source.num_samples=500 ...] [--json]
    python -m gpreps.bench.update --task pendulum --algorithm pilco --episodes 16,20

The store is realistic: ``max(--episodes)`` real episodes of the task's initial policy, seeded
(``--seed``), run and stored by the :class:`~gpreps.trainer.Trainer` as in a run. For each
store size E, an update is timed as it happens in a run, after one new episode: the source
is first drawn on the first E - 1 episodes (not timed: the previous update, which a warm
start continues from), then the update on all E is timed: ``source.draw`` (node data, the fit
of every node, M contexts and omegas, the rollout, the reward) and ``learner.update`` (the
dual, the policy's weighted fit). Each repeat starts from a fresh source (built from the same
config) and the same store; medians over ``--repeats``.

The config is the one ``gpreps-train task=<task> algorithm=<--algorithm, default gpreps>``
composes; ``--set``
takes Hydra overrides of it, e.g. ``model.nodes.dynamics.gp.shared_kernel=true`` or
``algorithm.source.warm_start=false`` (the fits from scratch, as before warm starts existed).
``--compare KEY=VALUE`` times a second variant of every update, interleaved with the first
(repeat by repeat, so that both see the same machine load), and prints the ratio.

Printed: per store size the median seconds of the update and its split (``fit_<node>_s``,
``rollout_s``, ``reward_s``, ``dual_s``, ``policy_fit_s``, the rest as ``other_s``), the
rollout's own split (``rollout.<node>_s``: the seconds in each node's sampling,
``rollout.task_s``: the task's per-step work around them, e.g. controller and inverse dynamics),
with the torch thread count and the machine's load average (a benchmark on a busy machine says
so). For PILCO (``--algorithm pilco``): ``fit_s`` (the dynamics GP's evidence), the policy
optimisation's ``cost_forward_s`` (the moment-matching predictions of the expected cost) and
``cost_backward_s`` (their gradients), the L-BFGS rest in ``other_s``; ``cost_evaluations``
beside it.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from gpreps.errors import ConfigError

__all__ = ["build", "main", "time_update"]


def compose(task: str, overrides: Sequence[str] = (), algorithm: str = "gpreps"):
    """The config of ``gpreps-train task=<task> algorithm=<algorithm> <overrides>``, logger
    none."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from gpreps.config import CONF_DIR  # the source tree's conf/, or the wheel's gpreps/conf

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        return hydra_compose(
            "config",
            overrides=[f"task={task}", f"algorithm={algorithm}", "logger=none", *overrides],
        )


def build(cfg, run_dir: Path, episodes: int):
    """A Trainer of ``cfg`` in ``run_dir`` with ``episodes`` real episodes of the initial
    policy stored (its store, task, learner and policy are what the updates use)."""
    from gpreps.config import build_trainer

    trainer = build_trainer(cfg, run_dir)
    trainer.collect(range(episodes))
    return trainer


def _source(cfg):
    from gpreps.config import build_component

    return build_component(cfg.algorithm.source, "algorithm.source")


def time_update(cfg, trainer, episodes: int, seed: int = 0) -> dict[str, float]:
    """Seconds of one update on the first ``episodes`` stored episodes, after a draw on the
    first ``episodes - 1`` (untimed; what a warm start continues from): the split and
    ``update_s``. The trainer's policy is left unchanged (the update works on a copy)."""
    from gpreps.trainer import derive_generator

    usable = [e for e in trainer.store.episodes[:episodes] if not e.failed]
    source = _source(cfg)
    policy = copy.deepcopy(trainer.policy)
    if len(usable) > 1:
        source.draw(usable[:-1], policy, trainer.task, derive_generator(seed, "update", 0))
    gen = derive_generator(seed, "update", 1)
    node_s = _time_node_samples(source)
    t0 = time.perf_counter()
    samples = source.draw(usable, policy, trainer.task, gen)
    t1 = time.perf_counter()
    keep = torch.isfinite(samples.returns)
    c, w, r = samples.contexts[keep], samples.omegas[keep], samples.returns[keep]
    stats = trainer.learner.update(policy, c, w, r, model=samples.model)
    t2 = time.perf_counter()
    info = {**samples.info, **stats}
    node_fits = any(k.startswith("fit_") and k != "fit_s" for k in info)
    out = {k: float(v) for k, v in info.items() if k.endswith("_s")}
    if node_fits:  # fit_s is the sum of the nodes' fit_<node>_s
        out.pop("fit_s", None)
    out.pop("sample_s", None)
    if "opt_s" in out and "cost_forward_s" in out:  # PILCO: opt_s = forward + backward + rest
        out.pop("opt_s")
    out["draw_s"] = t1 - t0
    out["update_s"] = t2 - t0
    parts = [v for k, v in out.items() if k not in ("draw_s", "update_s")]  # no rollout.*
    out["other_s"] = out["update_s"] - sum(parts)
    if "cost_evaluations" in info:  # a count, not seconds: not a part of update_s
        out["cost_evaluations"] = float(info["cost_evaluations"])
    if node_s and "rollout_s" in out:  # the rollout's own split: each node's sampling, the rest
        for name, s in node_s.items():
            out[f"rollout.{name}_s"] = s
        out["rollout.task_s"] = out["rollout_s"] - sum(node_s.values())
    return out


def _time_node_samples(source) -> dict[str, float]:
    """Wrap the ``sample`` of each node of ``source``'s graph (if it has one) so that the
    seconds spent in it add up in the returned dict (by node name): the rollout's time in the
    forward models, apart from the task's own per-step work (controller, kinematics, ...)."""
    graph = getattr(source, "graph", None)
    if graph is None:
        return {}
    seconds = {name: 0.0 for name in graph.nodes}

    def timed(name, sample):
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            try:
                return sample(*args, **kwargs)
            finally:
                seconds[name] += time.perf_counter() - t

        return wrapper

    for name, node in graph.nodes.items():
        node.sample = timed(name, node.sample)  # an instance attribute: this source only
    return seconds


def _median(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    return {k: statistics.median(row[k] for row in rows if k in row) for k in keys}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m gpreps.bench.update",
        description="Time one full GPREPS update (fit, rollout, reward, REPS) with its split.",
    )
    p.add_argument("--task", default="throwing", help="a task with a conf/model/<task>.yaml")
    p.add_argument(
        "--algorithm", default="gpreps", help="gpreps (or its variants) or pilco (task=pendulum)"
    )
    p.add_argument("--episodes", default="10,20,40", help="store sizes E, comma-separated")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per size (median)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--seed", type=int, default=0, help="seed of the store and the updates")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a Hydra override of the config (repeatable)",
    )
    p.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="time a second variant with these overrides too, interleaved",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    return p


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--episodes={text!r} must be comma-separated integers") from None
    if not sizes or min(sizes) < 2:
        raise ConfigError(f"--episodes={text!r}: every store size must be >= 2")
    return sizes


def _fmt(row: dict[str, float]) -> str:
    lead = ("update_s", "draw_s")
    keys = [k for k in lead if k in row] + sorted(k for k in row if k not in lead)
    return "  ".join(
        f"{k[:-2]} {row[k]:.3f}" if k.endswith("_s") else f"{k} {row[k]:g}" for k in keys
    )


def main(argv: Sequence[str] | None = None) -> dict[str, object]:
    args = _parser().parse_args(argv)
    sizes = _sizes(args.episodes)
    if args.repeats < 1:
        raise ConfigError(f"--repeats={args.repeats} must be >= 1")
    torch.set_num_threads(args.threads)
    variants = {"base": list(args.set)}
    if args.compare:
        variants["compare"] = [*args.set, *args.compare]
    cfgs = {
        name: compose(args.task, [f"seed={args.seed}", *o], args.algorithm)
        for name, o in variants.items()
    }
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    source = cfgs["base"].algorithm.source
    sizes_text = (
        f"M = {source.num_samples}, L = {source.num_trajectories}"
        if "num_samples" in source
        else f"GP points <= {source.get('max_points')}"
    )
    head = (
        f"gpreps.bench.update: task {args.task}, algorithm {args.algorithm}, {sizes_text}, "
        f"torch threads {torch.get_num_threads()}, load average {load:.2f}, repeats "
        f"{args.repeats}"
    )
    print(head, flush=True)
    for name, o in variants.items():
        print(f"  {name}: {' '.join(o) or '(the defaults)'}", flush=True)
    result: dict[str, object] = {
        "task": args.task,
        "threads": torch.get_num_threads(),
        "load_before": load,
        "variants": variants,
        "sizes": {},
    }
    with tempfile.TemporaryDirectory(prefix="gpreps_bench_update_") as tmp:
        trainer = build(cfgs["base"], Path(tmp) / "run", max(sizes))
        for E in sizes:
            rows: dict[str, list[dict[str, float]]] = {name: [] for name in variants}
            for k in range(args.repeats):
                for name, cfg in cfgs.items():
                    rows[name].append(time_update(cfg, trainer, E, seed=args.seed + k))
            med = {name: _median(r) for name, r in rows.items()}
            result["sizes"][E] = med
            for name in variants:
                print(f"E = {E:3d} {name:8s} {_fmt(med[name])}", flush=True)
            if "compare" in med:
                ratio = med["base"]["update_s"] / med["compare"]["update_s"]
                print(f"E = {E:3d} base / compare update time: {ratio:.2f}x", flush=True)
    result["load_after"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":  # pragma: no cover
    try:
        main()
    except ConfigError as e:
        print(f"gpreps.bench.update: error: {e}", file=sys.stderr)
        sys.exit(2)
