"""How a throwing run's policy mean tracks its DMP reference on the grid, target by target.

    .venv/bin/python experiments/throwing_tracking.py RUN_DIR [--all] [--set KEY=VALUE ...]
    .venv/bin/python experiments/throwing_tracking.py --omegas EVAL.csv --experiment NAME [--all]

For each grid target at or beyond x = the task's ``far_region[0]`` (``--all``: every target) it
prints the largest distance beyond a joint limit (rad or rad/s, the task's ``limit_excess``) of
the DMP reference itself (exact from omega, no robot involved) and of the simulated throw, and
per joint how many of the control steps saturate the torque. A throw whose reference stays
inside the limits while the throw leaves them, with most steps saturated, is a collapse of the
tracking: the torques cannot follow the reference, and the chain falls away from it.
``--omegas``: the targets and omegas of a ``gpreps-eval --out`` file in place of a run's policy
mean, the task composed from ``--experiment`` (its ``conf/experiment/`` name; for a committed
result whose run directory is gone). ``--set KEY=VALUE`` changes the composed config first (a
value, e.g. ``task.torque_limit=[...]``). Returns the rows printed, one dict per target.
Nothing is written.
"""

from __future__ import annotations

import argparse
import csv

import torch

from gpreps.config import CONF_DIR, build_component, open_run


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", nargs="?")
    ap.add_argument("--omegas", help="a gpreps-eval --out CSV: its targets and omegas")
    ap.add_argument("--experiment", help="with --omegas: the experiment whose task to compose")
    ap.add_argument("--all", action="store_true", help="every grid target, not only the far x")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE config override")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    if (a.run_dir is None) == (a.omegas is None):
        ap.error("give a RUN_DIR or --omegas CSV (with --experiment), not both")
    if a.omegas is None:
        tr = open_run(a.run_dir, a.set)  # the run's last checkpoint; nothing written
        task = tr.task
        c = task.eval_contexts()
        omegas = tr.policy.mean(c).to(torch.float64)
        source = a.run_dir
    else:
        if a.experiment is None:
            ap.error("--omegas needs --experiment NAME to compose the task")
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
            cfg = compose("config", overrides=[f"experiment={a.experiment}", *a.set])
        task = build_component(cfg.task, "task")
        with open(a.omegas) as f:
            table = list(csv.DictReader(f))
        c = torch.tensor([[float(r[n]) for n in task.context_names] for r in table])
        omegas = torch.tensor(
            [[float(r[f"omega_{i}"]) for i in range(task.omega_dim)] for r in table]
        )
        c, omegas = c.to(torch.float64), omegas.to(torch.float64)
        source = a.omegas
    q_des, qd_des, _ = task.desired(omegas)
    reference = {"q": q_des, "qd": qd_des}
    throw = task.simulate(c, omegas)
    lim = task.torque_limit.to(throw["u"])
    saturated = (throw["u"].abs() >= lim * (1 - 1e-6)).sum(-2)  # (E, 4) steps per joint
    ref_excess, excess = task.limit_excess(reference), task.limit_excess(throw)
    error = task.error(throw, c)
    keep = torch.ones(len(c), dtype=torch.bool) if a.all else c[:, 0] >= task.far_region[0]
    what = "the policy mean on" if a.omegas is None else "the omegas of"
    print(f"{source}: {what} {len(c)} targets, {task.steps} control steps")
    print("target (m)     error (m)  reference excess  throw excess  saturated steps per joint")
    rows = []
    for i in keep.nonzero()[:, 0].tolist():
        target = ", ".join(f"{v:g}" for v in c[i].tolist())
        sat = " ".join(f"{int(n):3d}" for n in saturated[i].tolist())
        print(
            f"({target:>9})  {float(error[i]):9.3f}  {float(ref_excess[i]):16.3f}  "
            f"{float(excess[i]):12.3f}  {sat}"
        )
        rows.append(
            {
                "target": c[i].tolist(),
                "error": float(error[i]),
                "reference_excess": float(ref_excess[i]),
                "excess": float(excess[i]),
                "saturated": [int(n) for n in saturated[i].tolist()],
            }
        )
    return rows


if __name__ == "__main__":
    main()
