"""Why throwing is hard to learn: exploration spread and forward-model fidelity vs settings.

    python experiments/throwing_diagnostics.py [--stds 0.02 0.1] [--scales 1 0.3 0]

1. For each ``initial_weight_std`` (rad): the initial policy's exploratory throws on the
   simulator (200 throws): quantiles of the landing x, the median balance penalty
   (c1 sum f_c), the median over throws of the worst per-joint tracking error, and the share
   of control steps at which the ankle torque is at its limit.
2. Forward-model fidelity: fit the throwing graph (``conf/model/throwing.yaml``) on 10
   exploratory throws, then for 100 new (context, omega) pairs compare the true reward terms
   with the mean over L = 20 predicted throws, for each dynamics ``sample_scale``: the means
   and the correlation across the 100 pairs (REPS weighs samples by their predicted return,
   so the correlation is what matters). Also the dynamics GP's one-step error on the new
   throws' transitions, per output (q, qd), as a fraction of the state change's variance.
"""

from __future__ import annotations

import argparse

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from gpreps.config import CONF_DIR
from gpreps.tasks.throwing import landing_x


def compose_cfg(overrides: list[str]):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=["task=throwing", "algorithm=gpreps", *overrides])


def terms(task, outcome, contexts) -> dict[str, torch.Tensor]:
    return {**task.reward_terms(outcome, contexts), "reward": task.reward(outcome, contexts)}


def exploration(std: float, n: int = 200) -> None:
    task = instantiate(compose_cfg([f"task.initial_weight_std={std}"]).task)
    g = torch.Generator().manual_seed(0)
    contexts = task.sample_contexts(n, g)
    omegas = task.initial_policy().sample(contexts, g)
    out = task.simulate(contexts, omegas)
    q = torch.tensor([0.05, 0.25, 0.5, 0.75, 0.95], dtype=torch.float64)
    x = torch.nanquantile(landing_x(out["ball"]), q)
    bal = terms(task, out, contexts)["penalty"].median()
    track = (out["q"] - task.desired(omegas)[0]).abs().amax(-2).median(0).values
    ankle = out["u"][..., 0].abs() >= task.torque_limit[0] * (1 - 1e-9)
    print(
        f"initial_weight_std {std}: landing x 5/25/50/75/95% {[round(v, 2) for v in x.tolist()]}"
        f" m, median penalty ({task.penalty}) {bal:.0f}, worst tracking error per joint (median) "
        f"{[round(v, 2) for v in track.tolist()]} rad, ankle at its torque limit on "
        f"{float(ankle.double().mean()):.0%} of the steps"
    )


def fidelity(std: float, scale: float, train: int = 10, test: int = 100, L: int = 20) -> None:
    cfg = compose_cfg(
        [f"task.initial_weight_std={std}", f"model.nodes.dynamics.sample_scale={scale}"]
    )
    task, graph = instantiate(cfg.task), instantiate(cfg.model)
    policy = task.initial_policy()
    g = torch.Generator().manual_seed(1)
    c = task.sample_contexts(train, g)
    w_train = policy.sample(c, g)
    out = task.simulate(c, w_train)
    graph.fit(task.training_data(c, w_train, out))
    graph.to(dtype=torch.float64)
    c = task.sample_contexts(test, g)
    w = policy.sample(c, g)
    truth = task.simulate(c, w)
    if scale == 1.0:
        X, Y = task.node_data("dynamics", c, w, truth)
        mean, _ = graph["dynamics"].predict(X)
        change = Y - X[:, :8]
        nmse = ((mean - Y) ** 2).mean(0) / change.var(0)
        print(f"dynamics GP one-step error / change variance: {[f'{v:.3f}' for v in nmse]}")
    real = terms(task, truth, c)
    pred = terms(task, task.rollout(graph, c, w, L, g), c[:, None].expand(-1, L, -1))
    parts = []
    for k in real:
        p = pred[k].mean(1)
        corr = float(torch.corrcoef(torch.stack([p, real[k]]))[0, 1])
        parts.append(f"{k} true {real[k].mean():.2f} predicted {p.mean():.2f} corr {corr:.2f}")
    print(f"std {std}, dynamics sample_scale {scale}: " + "; ".join(parts))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stds", type=float, nargs="*", default=[0.02, 0.05, 0.1])
    p.add_argument("--fidelity-std", type=float, default=0.02)
    p.add_argument("--scales", type=float, nargs="*", default=[1.0, 0.3, 0.0])
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    for std in a.stds:
        exploration(std)
    for scale in a.scales:
        fidelity(a.fidelity_std, scale)


if __name__ == "__main__":
    main()
