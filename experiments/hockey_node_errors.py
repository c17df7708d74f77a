"""What each forward-model node of hockey costs in prediction: real plays the models never saw,
predicted with each node in turn answered by the recording.

    .venv/bin/python experiments/hockey_node_errors.py RUN_DIR [--fit 40,80] [--heldout 20] \
        [--trajectories 10] [--seed 0] [--set KEY=VALUE ...] [--model NAME]

For each number F in ``--fit``, refits the run's forward-model graph on its first F stored
episodes (as the update after episode F did, from scratch) and predicts the next ``--heldout``
real plays (their contexts and omegas: what the run really did next), L times each, three ways:

- ``learned``: every node as fitted;
- ``strike recorded``: the strike node answers with the recorded shooter state after
  ``strike_distance`` m and its time (``HockeyForwardModel.strike_states``, what
  ``node_data('strike')`` learns from), the rest learned;
- ``strike + collision recorded``: also the collision node answers with the recorded velocities
  after the first puck-puck contact (in its contact frame; the learned node where the real play
  had no contact): what is left is the slide node and the geometry between the nodes. With the
  journal's displacement node (``--set task.contact_model=displacement`` and the graph of
  ``conf/model/hockey_displacement.yaml``, ``--model hockey_displacement``): ``strike +
  displacement recorded``, the recorded displacement where the shooter came within
  ``read_distance`` of the target.

Printed per fit: how many of the held-out plays hit, judged on the true pucks and on the
recorded track the models learn from (they differ where the pucks are tracked). Printed per
variant: the travel error ``|d_pred - d|`` (m, d the recorded travel of the target
puck, averaged over the L predictions and the plays), the model's own error ``|d* - d_pred|``
beside the real ``|d* - d|``, how often the predicted hit agrees with the real one, and the
travel error on the plays that really missed d* by more than 0.3 m. The difference between two
rows is that node's share of the prediction error. ``--set`` changes the run's composed config
first (e.g. ``model.nodes.strike.gp.num_inducing=80``). Nothing in RUN_DIR is written.
"""

from __future__ import annotations

import argparse

import torch

from gpreps.data import stack_outcomes
from gpreps.models.graph import KnownNode, Node

#: the plays counted as badly missed in the last column (m)
FAR_MISS = 0.3


class Recorded(KnownNode):
    """A node that answers row m of a rollout's ``(M, L, ...)`` batch with the recording ``Y[m]``
    where ``use[m]``, and with ``fallback`` (the learned node) elsewhere."""

    def __init__(self, name: str, Y: torch.Tensor, use: torch.Tensor, fallback: Node) -> None:
        super().__init__(name)
        self.Y, self.use, self.fallback = Y, use, fallback

    def sample(self, X: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        learned = self.fallback.sample(X, noise)
        rec = self.Y.to(learned)[:, None].expand_as(learned)
        return torch.where(self.use[:, None, None].to(learned.device), rec, learned)


def hit_rates(task, contexts, outcome) -> tuple[float, float]:
    """How many recorded plays hit (the task's ``hit`` flag), judged on the true pucks and on
    what the models learn from (the recorded ``shooter``/``target``: the camera's smoothed
    track where the pucks are tracked, otherwise the same pucks)."""
    seen = {"shooter": outcome["shooter"], "target": outcome["target"]}
    true_hit, seen_hit = (task.flags(o, contexts)["hit"].mean() for o in (outcome, seen))
    return float(true_hit), float(seen_hit)


def node_errors(task, graph, contexts, omegas, outcome, L: int, seed: int) -> dict[str, dict]:
    """The three variants (module docstring) on the recorded plays ``contexts (H, C)``,
    ``omegas (H, W)``, ``outcome`` ``(H, ...)``, through the fitted ``graph``: ``{variant:
    {travel_error, model_error, real_error, hit_agreement, far_miss_travel_error, far_misses}}``
    (plain floats; ``far_miss_travel_error`` nan where no play missed by more than
    ``FAR_MISS``)."""
    fm = task.forward_model
    d_real = task.travel(outcome)
    err_real = (contexts[:, 2].to(d_real) - d_real).abs()
    hit_real = task.flags(outcome, contexts)["hit"] > 0
    far = err_real > FAR_MISS
    strike = Recorded(
        "strike", fm.strike_states(outcome)[0], torch.ones_like(hit_real), graph["strike"]
    )
    if fm.contact_model == "displacement":  # the target's displacement where it was read
        ev = fm.approach_events(contexts, outcome)
        contact = Recorded("displacement", ev["Y"], ev["read"], graph["displacement"])
    else:
        ev = fm.collision_events(outcome)
        contact = Recorded("collision", ev["Y"], ev["hit"], graph["collision"])
    variants = {
        "learned": {},
        "strike recorded": {"strike": strike},
        f"strike + {contact.name} recorded": {"strike": strike, contact.name: contact},
    }
    cl = contexts[:, None].expand(-1, L, -1)
    graph.to(dtype=torch.float32)  # as the sample source rolls out
    out = {}
    for label, replaced in variants.items():
        nodes = dict(graph.nodes)
        graph.nodes.update(replaced)
        try:
            g = torch.Generator().manual_seed(seed)
            with torch.no_grad():
                p = task.rollout(graph, contexts.float(), omegas.float(), L, g)
        finally:
            graph.nodes.clear()
            graph.nodes.update(nodes)
        p = {k: v.double() for k, v in p.items()}
        d_pred = task.travel(p)  # (H, L)
        travel_err = (d_pred - d_real[:, None].double()).abs()
        hit_pred = task.flags(p, cl)["hit"] > 0
        out[label] = {
            "travel_error": float(travel_err.mean()),
            "model_error": float((cl[..., 2].double() - d_pred).abs().mean()),
            "real_error": float(err_real.mean()),
            "hit_agreement": float((hit_pred == hit_real[:, None]).double().mean()),
            "far_miss_travel_error": float(travel_err[far].mean())
            if bool(far.any())
            else float("nan"),
            "far_misses": int(far.sum()),
        }
    return out


def main(argv=None) -> dict[int, dict[str, dict]]:
    from gpreps.config import open_run

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE config override")
    ap.add_argument("--fit", default="40,80", help="comma-separated episode counts to fit on")
    ap.add_argument("--heldout", type=int, default=20, help="real plays predicted per fit")
    ap.add_argument("--trajectories", type=int, default=10, help="predictions per play")
    ap.add_argument("--seed", type=int, default=0, help="of the predictions' noise")
    ap.add_argument("--model", help="another forward-model graph: conf/model/NAME.yaml")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    tr = open_run(a.run_dir, a.set, model=a.model)  # the run's store; nothing written
    task, graph = tr.task, tr.source.graph
    if "strike" not in getattr(task, "model_nodes", ()):
        raise SystemExit(f"hockey_node_errors: {a.run_dir} is not a hockey run")
    episodes = [e for e in tr.store.episodes if not e.failed]
    results = {}
    for F in [int(x) for x in a.fit.split(",") if x]:
        held = episodes[F : F + a.heldout]
        if F < 1 or not held:
            raise SystemExit(
                f"hockey_node_errors: --fit {F} leaves no held-out play ({len(episodes)} episodes)"
            )
        fit = episodes[:F]
        graph.fit(
            task.training_data(
                torch.stack([e.context for e in fit]),
                torch.stack([e.omega for e in fit]),
                stack_outcomes(fit),
            )
        )
        c = torch.stack([e.context for e in held])
        om = torch.stack([e.omega for e in held])
        out = stack_outcomes(held)
        res = node_errors(task, graph, c, om, out, a.trajectories, a.seed)
        results[F] = res
        true_hit, seen_hit = hit_rates(task, c, out)
        print(
            f"{a.run_dir}: fitted on episodes 1-{F}, predicting {F + 1}-{F + len(held)} "
            f"({a.trajectories} predictions each); real hits {true_hit:.2f} on the true pucks, "
            f"{seen_hit:.2f} on the recorded track"
        )
        print(
            "| nodes | travel error (m) | model's |d* - d| (m) | real |d* - d| (m) | hit agreement "
            f"| travel error on misses > {FAR_MISS} m |"
        )
        print("| --- | --- | --- | --- | --- | --- |")
        for label, r in res.items():
            print(
                f"| {label} | {r['travel_error']:.3f} | {r['model_error']:.3f} | "
                f"{r['real_error']:.3f} | {r['hit_agreement']:.2f} | "
                f"{r['far_miss_travel_error']:.3f} ({r['far_misses']} plays) |"
            )
    return results


if __name__ == "__main__":
    main()
