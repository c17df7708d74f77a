"""Model bias of a GPREPS throwing run: predicted vs true outcome of the policy mean on the grid.

    .venv/bin/python experiments/throwing_model_bias.py RUN_DIR [--trajectories 20] \
        [--set model.nodes.dynamics.gp.num_inducing=300 ...]

Refits the run's forward-model graph on all its stored episodes (as the next update would),
then, for the policy mean on the task's evaluation grid, prints the reward, target error,
landing x and penalty (the task's f_c term) predicted through the graph (L sampled trajectories
each, the run's ``sample_scale`` and also 0 = mean propagation for the dynamics) beside the
simulator's, with the correlation over the grid of predicted and true reward and penalty.
``--set KEY=VALUE`` changes the run's composed config first (a YAML value), e.g. to refit the
dynamics GP with more pseudo inputs. ``--samples N`` adds what the REPS update sees: N
omegas drawn from the policy at each grid target, each predicted (mean over L) and simulated;
per region (the task's ``far_region`` and the rest) it prints how the predicted returns rank the
samples against the true ones (Spearman correlation within each target, the median over the
targets) and the median largest limit excess predicted and true, with the run's real throws in
that region. Nothing in RUN_DIR is written (logger off; the trainer is only built, never run).
"""

from __future__ import annotations

import argparse
from math import nan

import torch

from gpreps.config import open_run
from gpreps.data import stack_outcomes
from gpreps.tasks.throwing import landing_x


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--trajectories", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE config override")
    ap.add_argument("--samples", type=int, default=0, help="policy samples per grid target")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    tr = open_run(a.run_dir, a.set)  # the run's store and last checkpoint; nothing written
    task, policy, source = tr.task, tr.policy, tr.source
    episodes = [e for e in tr.store.episodes if not e.failed]
    source.graph.fit(
        task.training_data(
            torch.stack([e.context for e in episodes]),
            torch.stack([e.omega for e in episodes]),
            stack_outcomes(episodes),
        )
    )
    c = task.eval_contexts()
    om = policy.mean(c).to(torch.float64)
    true = task.simulate(c, om)
    L, g = a.trajectories, torch.Generator().manual_seed(a.seed)
    cl = c[:, None].expand(-1, L, -1)
    print(f"{a.run_dir}: {len(episodes)} episodes, policy mean on {len(c)} grid targets")
    x = landing_x(true["ball"])
    pen_true = task.reward_terms(true, c)["penalty"].mean()
    print(
        f"  simulator: reward {float(task.reward(true, c).mean()):.2f}, error "
        f"{float(task.error(true, c).mean()):.2f} m, landing x {float(x.min()):.2f} .. "
        f"{float(x.max()):.2f} m, penalty ({task.penalty}) {float(pen_true):.2f}"
    )
    dyn = source.graph["dynamics"]
    for scale in dict.fromkeys((float(dyn.sample_scale), 0.0)):  # once where the run's is 0
        dyn.sample_scale = scale
        graph = source.graph.to(dtype=torch.float32)
        with torch.no_grad():
            p = task.rollout(graph, c.float(), om.float(), L, g)
        p = {k: v.double() for k, v in p.items()}
        reward = task.reward(p, cl).mean(-1)
        corr = float(torch.corrcoef(torch.stack([reward, task.reward(true, c)]))[0, 1])
        dx = landing_x(p["ball"]).nanmean(-1) - landing_x(true["ball"])
        pen = task.reward_terms(p, cl)["penalty"].mean(-1)
        pen_true_grid = task.reward_terms(true, c)["penalty"]
        both = torch.stack([pen, pen_true_grid])
        pen_corr = float(torch.corrcoef(both)[0, 1]) if bool((both.std(-1) > 0).all()) else nan
        err = float(task.error(p, cl).mean())
        print(
            f"  model (dynamics sample_scale {scale}): reward {float(reward.mean()):.2f} (corr "
            f"with the simulator's over the grid {corr:.2f}), error {err:.2f} m, landing x off "
            f"by {float(dx.abs().mean()):.2f} m, penalty {float(pen.mean()):.2f} (corr "
            f"{pen_corr:.2f}; nan: one side constant)"
        )
    if a.samples > 0:
        samples_by_region(task, policy, source.graph, episodes, a.samples, L, g)


def _ranks(x: torch.Tensor) -> torch.Tensor:
    return x.argsort(-1).argsort(-1).to(torch.float64)


def samples_by_region(task, policy, graph, episodes, n: int, L: int, g) -> None:
    """Predicted vs true returns of ``n`` policy samples per grid target, by region."""
    c = task.eval_contexts()
    cs = c.repeat_interleave(n, 0)
    om = policy.sample(cs, g).to(torch.float64)
    true = task.simulate(cs, om)
    with torch.no_grad():
        p = task.rollout(graph.to(dtype=torch.float32), cs.float(), om.float(), L, g)
    p = {k: v.double() for k, v in p.items()}
    r_true = task.reward(true, cs).view(len(c), n)
    r_pred = task.reward(p, cs[:, None].expand(-1, L, -1)).nanmean(-1).view(len(c), n)
    x_true = task.limit_excess(true).view(len(c), n)
    x_pred = task.limit_excess(p).nanmean(-1).view(len(c), n)
    both = torch.stack([_ranks(r_true), _ranks(r_pred)], 1)  # (targets, 2, n)
    rho = torch.stack([torch.corrcoef(b)[0, 1] for b in both])
    far = task.in_far_region(c)
    far_throws = task.in_far_region(torch.stack([e.context for e in episodes]))
    print(f"  {n} policy samples per grid target, predicted (mean of {L}) against simulated:")
    for name, inside, throws in (("far", far, far_throws), ("rest", ~far, ~far_throws)):
        print(
            f"    {name} ({int(inside.sum())} targets, {int(throws.sum())} real throws): return "
            f"rank correlation {float(rho[inside].nanmedian()):.2f} (median over targets), largest "
            f"limit excess {float(x_pred[inside].median()):.3f} predicted, "
            f"{float(x_true[inside].median()):.3f} true (median over samples)"
        )


if __name__ == "__main__":
    main()
