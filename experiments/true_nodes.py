"""What each learned forward-model node costs: a GPREPS run with nodes replaced by the simulator.

    python experiments/true_nodes.py --task throwing --replace dynamics,release,flight \\
        --out outputs/true_nodes/all -- seed=3 trainer.max_episodes=40
    python experiments/true_nodes.py --task throwing --replace flight \\
        --out outputs/true_nodes/flight

Composes ``task=<task> algorithm=gpreps`` with the Hydra overrides after ``--``, builds the
trainer, puts ``task.true_node(name)`` (the simulator's own answer for that piece, a
:class:`~gpreps.models.graph.KnownNode`; ``ModelBasedTask.true_node``) in the graph in place of
each node named by ``--replace``, and runs, writing the run directory to ``--out``. All nodes
replaced, the samples are scored by the true system: what remains is the update's own limit (the
policy class, REPS's step per update, M and L); one node replaced, the rest learned: that node's
share of the error. The roll-out runs in float64 (the simulator's precision). Prints the final
row's eval error, limit/fall rates and the seconds.
"""

from __future__ import annotations

import argparse
import sys

import torch
from hydra import compose, initialize_config_dir

from gpreps.config import CONF_DIR, build_trainer


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    overrides = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="throwing")
    p.add_argument("--replace", required=True, help="comma-separated node names")
    p.add_argument("--out", required=True, help="the run directory to write")
    a = p.parse_args(argv)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                f"task={a.task}",
                "algorithm=gpreps",
                "algorithm.source.dtype=float64",
                "logger=none",
                *overrides,
            ],
        )
    trainer = build_trainer(cfg, a.out)
    graph = trainer.source.graph
    for name in [n for n in a.replace.split(",") if n]:
        if name not in graph.nodes:
            raise SystemExit(f"true_nodes: the graph has no node {name!r}: {sorted(graph.nodes)}")
        graph.nodes[name] = trainer.task.true_node(name)
        graph.nodes[name].name = name
    torch.set_num_threads(1)
    last = trainer.run()
    keys = [k for k in last if k.startswith("eval_") and (k.endswith("rate") or "error" in k)]
    print(f"true_nodes {a.replace}: " + ", ".join(f"{k} {last[k]:.3f}" for k in sorted(keys)))
    return last


if __name__ == "__main__":
    main()
