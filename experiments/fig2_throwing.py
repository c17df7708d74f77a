"""Paper Fig. 2: the throwing motion (robot poses, ball path) of a learned policy for two targets,
beside the oracle's throws for the same targets (the best achievable).

    python experiments/fig2_throwing.py RUN_DIR [RUN_DIR ...] [--out PNG]

RUN_DIR is a ``gpreps-train task=throwing`` run (its ``.hydra/config.yaml`` and ``policy.pt``);
the figure is of the first (written into it unless ``--out`` says where); for every run it
prints, over the 5 x 5 evaluation grid, where the policy mean's throws land and how far the
task's balance point and the centre of pressure leave the foot;
the oracle row is optimised on the nearest evaluation-grid targets
(``experiments/results/throwing_oracle_omegas.pt``, from ``throwing_oracle.py --save-omegas``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.tasks.figures import throwing_motion_figure
from gpreps.tasks.throwing import landing_x
from gpreps.trainer import load_policy

RESULTS = Path(__file__).parent / "results"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path, nargs="+")
    p.add_argument("--targets", type=float, nargs=4, default=[6.0, 1.1, 14.5, 1.2])
    p.add_argument("--oracle", type=Path, default=RESULTS / "throwing_oracle_omegas.pt")
    p.add_argument("--out", type=Path, help="PNG (default: fig2_throwing.png in the first RUN_DIR)")
    a = p.parse_args(argv)
    for run in a.run_dir:
        task = instantiate(OmegaConf.load(run / ".hydra" / "config.yaml").task)
        grid = task.eval_contexts()
        with torch.no_grad():
            out = task.simulate(grid, load_policy(run / "policy.pt").mean(grid).to(torch.float64))
        cop = task.cop_excess(out).amax(-1)
        balance = task.balance_excess(out).amax(-1)
        x = landing_x(out["ball"])
        limits = task.metrics(out, grid)["limit_violation"]
        print(
            f"{run.name}: lands at {float(x.min()):.2f} .. {float(x.max()):.2f} m; beyond the "
            f"foot: {task.balance} up to {float(balance.min()):.3f} .. {float(balance.max()):.3f}"
            f" m, CoP up to {float(cop.min()):.3f} .. {float(cop.max()):.3f} m; joint limits "
            f"violated on {int((limits > 0).sum())}/{len(grid)} targets (sum f_c up to "
            f"{float(limits.max()):.3f})"
        )
    run = a.run_dir[0]
    if a.out is None:
        a.out = run / "fig2_throwing.png"
    task = instantiate(OmegaConf.load(run / ".hydra" / "config.yaml").task)
    policy = load_policy(run / "policy.pt")
    targets = torch.tensor(a.targets, dtype=torch.float64).reshape(2, 2)
    with torch.no_grad():
        learned = task.simulate(targets, policy.mean(targets).to(torch.float64))
    fig = throwing_motion_figure(task, learned, targets)
    fig.suptitle(f"learned policy ({run.name})", y=1.02)
    fig.savefig(a.out, dpi=110, bbox_inches="tight")
    print(f"wrote {a.out}")
    if a.oracle.exists():
        saved = torch.load(a.oracle, weights_only=True)
        grid = task.eval_contexts()[torch.as_tensor(saved["targets"])]
        nearest = torch.cdist(targets, grid).argmin(-1)
        ctx, omegas = grid[nearest], saved["omegas"].to(torch.float64)[nearest]
        fig = throwing_motion_figure(task, task.simulate(ctx, omegas), ctx)
        fig.suptitle("oracle (omega optimised per target on the simulator)", y=1.02)
        out = a.out.with_name(a.out.stem + "_oracle.png")
        fig.savefig(out, dpi=110, bbox_inches="tight")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
