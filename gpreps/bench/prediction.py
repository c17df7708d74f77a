"""Sampled trajectories vs one moment-matching prediction, through the same GP (paper: 300).

Run as::

    python -m gpreps.bench.prediction [--points 200] [--trajectories 1000] [--repeats 5]
        [--threads 1] [--json]

The paper's compute claim on the pendulum: GPREPS predicts about 300 sampled trajectories in the
time PILCO needs for one moment-matching long-term prediction of the same horizon. Workload: the
pendulum task (``conf/task/pendulum.yaml``, horizon T = 60 steps), an exact SE-ARD GP
(:class:`gpreps.models.moment_matching.SEGP`) fitted on ``--points`` transitions of random-policy
and LQR-like episodes, a fixed random controller omega, both under ``torch.no_grad``:

* moment matching: :meth:`PilcoModel.predict` over T steps (one Gaussian state per step, the
  sin squashing, the joint state-action Gaussian, ``SEGP.moment_match``);
* sampling: ``--trajectories`` particles in one batch through the same GP: per step the
  saturated controller, ``SEGP.predict`` at every particle and a draw from the predictive
  (mean + latent and noise variance).

Both are timed alternately, ``--repeats`` times after a warm-up, on ``--threads`` threads;
printed: the medians, the time per sampled trajectory and the ratio ``t_mm / t_per_trajectory``
(how many sampled trajectories fit in one moment-matching prediction). Beside them the
moment matching's arithmetic floor (``floor_s``): per step, the ``P = E (E + 1) / 2`` output
pairs' ``(N, N)`` exponents as one batched product of ``(N, D + 2)`` factors, their
exponentials and the ``P`` products with ``beta`` (what ``SEGP.moment_match`` cannot do without),
times the horizon: how much of a prediction is that arithmetic and how much the rest.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence

import torch

__all__ = ["main", "measure", "report"]


def _setup(points: int, seed: int):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from gpreps.config import CONF_DIR
    from gpreps.models.moment_matching import SEGP
    from gpreps.sources.pilco import PilcoModel

    task = instantiate(OmegaConf.load(f"{CONF_DIR}/task/pendulum.yaml"))
    g = torch.Generator().manual_seed(seed)
    pol = task.initial_policy()
    X, Y = [], []
    while sum(len(x) for x in X) < points:
        c = torch.zeros(8, 0, dtype=torch.float64)
        w = pol.sample(c, g) * 0.2  # softer random controllers: longer episodes before a fall
        out = task.simulate(c, w, g)
        x, y = task.node_data("dynamics", c, w, out)
        X.append(x)
        Y.append(y)
    X, Y = torch.cat(X)[:points], torch.cat(Y)[:points]
    gp = SEGP.fit(X, Y - X[:, : task.state_dim], iterations=50)
    omega = pol.sample(torch.zeros(1, 0, dtype=torch.float64), g)[0] * 0.2
    return task, PilcoModel(gp, task), omega


def _sample(task, gp, omega: torch.Tensor, n: int, g: torch.Generator) -> torch.Tensor:
    K, k = task.gains(omega)
    x = task.sample_starts((n,), g)
    noise = torch.randn(task.steps, n, task.state_dim, generator=g, dtype=torch.float64)
    for t in range(task.steps):
        u = task.control(x, K, k)
        mean, var = gp.predict(torch.cat([x, u], -1), noise=True)
        x = x + mean + var.sqrt() * noise[t]
    return x


def _floor(gp, steps: int, g: torch.Generator) -> float:
    """Seconds of ``steps`` times the moment matching's core arithmetic at ``gp``'s sizes (the
    module docstring), once."""
    P, N, D = gp.E * (gp.E + 1) // 2, gp.N, gp.D
    left = torch.randn(P, N, D + 2, generator=g, dtype=torch.float64) * 0.3
    right = torch.randn(P, N, D + 2, generator=g, dtype=torch.float64) * 0.3
    beta = torch.randn(P, N, 1, generator=g, dtype=torch.float64)
    t0 = time.perf_counter()
    for _ in range(steps):
        torch.bmm(left, right.transpose(-1, -2)).exp_() @ beta
    return time.perf_counter() - t0


def measure(points=200, trajectories=1000, repeats=5, threads=1, seed=0) -> dict:
    torch.set_num_threads(threads)
    task, model, omega = _setup(points, seed)
    g = torch.Generator().manual_seed(seed + 1)
    mm, smp, floor = [], [], []
    with torch.no_grad():
        model.predict(omega)
        _sample(task, model.gp, omega, trajectories, g)
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.predict(omega)
            mm.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            _sample(task, model.gp, omega, trajectories, g)
            smp.append(time.perf_counter() - t0)
            floor.append(_floor(model.gp, task.steps, g))
    t_mm, t_s = statistics.median(mm), statistics.median(smp)
    return {
        "points": points,
        "horizon": task.steps,
        "trajectories": trajectories,
        "threads": torch.get_num_threads(),
        "moment_matching_s": t_mm,
        "sampling_s": t_s,
        "per_trajectory_s": t_s / trajectories,
        "trajectories_per_moment_matching": t_mm / (t_s / trajectories),
        "floor_s": statistics.median(floor),
    }


def report(r: dict, repeats: int) -> str:
    """The printed lines of :func:`measure`'s result ``r`` (medians of ``repeats``)."""
    return (
        f"GP with N = {r['points']} points, horizon {r['horizon']} steps, {r['threads']} "
        f"thread(s); medians of {repeats}:\n"
        f"  one moment-matching prediction: {r['moment_matching_s'] * 1e3:.1f} ms\n"
        f"  {r['trajectories']} sampled trajectories: {r['sampling_s'] * 1e3:.1f} ms "
        f"({r['per_trajectory_s'] * 1e6:.1f} us each)\n"
        f"  sampled trajectories in the time of one moment-matching prediction: "
        f"{r['trajectories_per_moment_matching']:.0f} (paper: 300 on a CPU)\n"
        f"  of one prediction, the output pairs' exponentials and their products with beta "
        f"alone: {r['floor_s'] * 1e3:.1f} ms ({r['floor_s'] / r['moment_matching_s']:.0%})"
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=200, help="GP training points N")
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    r = measure(a.points, a.trajectories, a.repeats, a.threads, a.seed)
    if a.json:
        print(json.dumps(r))
        return 0
    print(report(r, a.repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
