"""Speed of one robot-hockey episode (``task=hockey``): the median must stay <= 50 ms.

Run as::

    python -m gpreps.bench.hockey [--episodes 60] [--seed 0] [--set key=value ...] [--json]

Builds the task from ``conf/task/hockey.yaml`` (``--set`` overrides a constant, e.g.
``--set scene.solver_iterations=20``), then times, one by one with ``Task.execute`` as the
Trainer runs real episodes, ``--episodes`` learning-like episodes (contexts uniform in the box,
omegas sampled from the initial policy) after ``--warmup`` untimed ones, and the policy mean on
the evaluation grid. An episode is the whole ``execute``: DMP rollout, PyBullet (the full scene
during the movement, the pucks' world after it) and the conversion to tensors. Reported: the
median, mean, 90th percentile and maximum wall time and the mean CPU time per episode (ms),
the simulated share of the episode's time steps (the simulation stops once both pucks rest),
and the time to build the task and to connect the scene (s). Exit status 1 when the median
exceeds ``--limit-ms``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

__all__ = ["build_task", "main", "time_episodes"]


def build_task(overrides: Sequence[str] = ()):
    """The hockey task of ``conf/task/hockey.yaml`` with ``key=value`` overrides."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from gpreps.config import CONF_DIR

    cfg = OmegaConf.load(Path(CONF_DIR) / "task" / "hockey.yaml")
    return instantiate(OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides))))


def time_episodes(task, contexts: torch.Tensor, omegas: torch.Tensor) -> dict[str, list[float]]:
    """Wall and CPU seconds of ``task.execute`` for each ``(contexts[k], omegas[k])`` and the
    share of the time steps simulated."""
    wall, cpu, share = [], [], []
    total = task.steps * task.substeps
    scene = task.scene
    run = scene.run
    steps = []

    def counting(*args, **kwargs):  # records how far each episode simulated
        res = run(*args, **kwargs)
        steps.append(res.sim_steps)
        return res

    scene.run = counting
    try:
        for c, w in zip(contexts, omegas):
            t0, c0 = time.perf_counter(), time.process_time()
            task.execute(c, w)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            share.append(steps[-1] / total)
    finally:
        del scene.run
    return {"wall": wall, "cpu": cpu, "share": share}


def _summary(t: dict[str, list[float]]) -> dict[str, float]:
    wall = sorted(t["wall"])
    return {
        "episodes": len(wall),
        "median_ms": 1e3 * statistics.median(wall),
        "mean_ms": 1e3 * statistics.fmean(wall),
        "p90_ms": 1e3 * wall[min(len(wall) - 1, int(0.9 * len(wall)))],
        "max_ms": 1e3 * wall[-1],
        "cpu_mean_ms": 1e3 * statistics.fmean(t["cpu"]),
        "simulated_share": statistics.fmean(t["share"]),
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=60, help="timed learning-like episodes")
    ap.add_argument("--warmup", type=int, default=3, help="untimed episodes first")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--limit-ms", type=float, default=50.0, help="the median's budget")
    ap.add_argument("--set", action="append", default=[], help="task constant key=value")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.warmup < 0:
        raise SystemExit("--episodes must be >= 1 and --warmup >= 0")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    task = build_task(args.set)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    task.scene.connect()
    connect_s = time.perf_counter() - t0

    g = torch.Generator().manual_seed(args.seed)
    n = args.warmup + args.episodes
    contexts = task.sample_contexts(n, g)
    omegas = task.initial_policy().sample(contexts, g).to(torch.float64)
    for k in range(args.warmup):
        task.execute(contexts[k], omegas[k])
    learning = _summary(time_episodes(task, contexts[args.warmup :], omegas[args.warmup :]))
    ev = task.eval_contexts()
    with torch.no_grad():
        mean = task.initial_policy().mean(ev).to(torch.float64)
    evaluation = _summary(time_episodes(task, ev, mean))
    ok = learning["median_ms"] <= args.limit_ms
    result = {
        "build_s": build_s,
        "connect_s": connect_s,
        "learning": learning,
        "evaluation": evaluation,
        "limit_ms": args.limit_ms,
        "ok": ok,
        "overrides": args.set,
    }
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"hockey: task built in {build_s:.2f} s, scene connected in {connect_s:.2f} s")
        for name, s in (("sampled shots", learning), ("policy mean on the eval grid", evaluation)):
            print(
                f"  {name} ({s['episodes']} episodes): median {s['median_ms']:.1f} ms, mean "
                f"{s['mean_ms']:.1f}, p90 {s['p90_ms']:.1f}, max {s['max_ms']:.1f} ms per "
                f"episode (CPU {s['cpu_mean_ms']:.1f} ms); {100 * s['simulated_share']:.0f}% of "
                "the time steps simulated"
            )
        verdict = "ok" if ok else "TOO SLOW"
        print(f"  median {learning['median_ms']:.1f} ms <= {args.limit_ms:g} ms: {verdict}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
