"""Do a run's learned models know a better omega than its policy's, context by context?

    python experiments/model_search.py RUN_DIR --contexts 2.0,1.5,1.0 [2.5,0.5,0.5 ...] \
        [--iterations 8] [--population 500] [--elites 50] [--trajectories 5] \
        [--variance 0.25] [--seed 0] [--set KEY=VALUE ...]

Refits the run's forward-model graph on all its stored episodes (as the next update would, from
scratch) and, for each context given, runs the cross-entropy method on omega through the models
alone: ``--population`` omegas per iteration drawn from a Gaussian that starts at the final
policy's mean with ``--variance`` times the task's initial exploration covariance, each scored by
the mean predicted reward over ``--trajectories`` predicted episodes; the ``--elites`` best set
the next mean and covariance. Then plays the policy's mean and the search's final mean once each
in the simulator. Printed per context: the predicted (20 predictions) and the real error of
both, and how far the search moved (in the search's initial standard deviations). A context
where the search's omega is also better in the simulator is one where the models hold a better
answer than the upper-level update found; one where only the prediction improves is model bias
that an optimiser exploits. Nothing in RUN_DIR is written; the simulator plays cost what an
evaluation costs.
"""

from __future__ import annotations

import argparse

import torch

from gpreps.sources.model import episodes_training_data


def predicted(task, graph, s: torch.Tensor, omegas: torch.Tensor, L: int, g) -> tuple:
    """Mean predicted reward and error of ``omegas (M, W)`` at the one context ``s (1, C)``."""
    S = s.expand(omegas.shape[0], -1)
    with torch.no_grad():
        p = task.rollout(graph, S.float(), omegas.float(), L, g)
    p = {k: v.double() for k, v in p.items()}
    SL = S[:, None].expand(-1, L, -1)
    return task.reward(p, SL).mean(1), task.error(p, SL).mean(1)


def search(task, graph, s, start, cov, a, g) -> torch.Tensor:
    """The cross-entropy method's final mean (module docstring) from ``start (W,)``, ``cov (W,
    W)``."""
    m, C = start.clone(), cov.clone()
    eye = torch.eye(m.numel(), dtype=torch.float64)
    for _ in range(a.iterations):
        L = torch.linalg.cholesky(C + 1e-10 * float(C.diagonal().mean()) * eye)
        om = m + torch.randn(a.population, m.numel(), generator=g, dtype=torch.float64) @ L.T
        r, _ = predicted(task, graph, s, om, a.trajectories, g)
        elite = om[torch.topk(r, a.elites).indices]
        m, C = elite.mean(0), torch.cov(elite.T) + 1e-12 * eye
    return m


def main(argv=None) -> list[dict]:
    from gpreps.config import open_run

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--contexts", nargs="+", required=True, help="comma-separated contexts")
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument("--population", type=int, default=500)
    ap.add_argument("--elites", type=int, default=50)
    ap.add_argument("--trajectories", type=int, default=5, help="predictions per omega")
    ap.add_argument(
        "--variance", type=float, default=0.25, help="x the initial exploration covariance"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE config override")
    a = ap.parse_args(argv)
    if not 0 < a.elites <= a.population or a.iterations < 1 or a.variance <= 0:
        raise SystemExit(
            "model_search: need 0 < elites <= population, iterations >= 1, variance > 0"
        )
    torch.set_num_threads(1)
    tr = open_run(a.run_dir, a.set)
    task, graph, policy = tr.task, tr.source.graph, tr.policy
    contexts = torch.tensor(
        [[float(x) for x in c.split(",")] for c in a.contexts], dtype=torch.float64
    )
    task.check_contexts(contexts)
    episodes = [e for e in tr.store.episodes if not e.failed]
    graph.fit(episodes_training_data(task, episodes))
    graph.to(dtype=torch.float32)  # as the sample source rolls out
    cov = a.variance * task.initial_policy().Sigma.to(torch.float64)
    std = cov.diagonal().sqrt()
    g = torch.Generator().manual_seed(a.seed)
    out = []
    for k in range(contexts.shape[0]):
        s = contexts[k : k + 1]
        with torch.no_grad():
            mean = policy.mean(s).to(torch.float64)[0]
        found = search(task, graph, s, mean, cov, a, g)
        both = torch.stack([mean, found])
        _, pred = predicted(task, graph, s, both, 20, g)
        real = task.error(
            task.simulate(s.expand(2, -1), both, torch.Generator().manual_seed(a.seed)),
            s.expand(2, -1),
        )
        row = {
            "context": s[0].tolist(),
            "policy_pred": float(pred[0]),
            "policy_real": float(real[0]),
            "search_pred": float(pred[1]),
            "search_real": float(real[1]),
            "moved": float(((found - mean) / std).norm()),
        }
        out.append(row)
        print(
            f"context {', '.join(f'{v:g}' for v in row['context'])}: policy mean error "
            f"{row['policy_pred']:.3f} predicted, {row['policy_real']:.3f} real; model search "
            f"{row['search_pred']:.3f} predicted, {row['search_real']:.3f} real (moved "
            f"{row['moved']:.2f} initial stds)"
        )
    return out


if __name__ == "__main__":
    main()
