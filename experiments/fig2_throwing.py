"""Paper Fig. 2: the throwing motion (robot poses, ball path) of a learned policy for two targets,
beside the oracle's throws for the same targets (the best achievable).

    python experiments/fig2_throwing.py RUN_DIR [RUN_DIR ...] [--out PNG]

RUN_DIR is a ``gpreps-train task=throwing`` run (its ``.hydra/config.yaml`` and ``policy.pt``);
the figure is of the first; for every run it prints, over the 5 x 5 evaluation grid, where the
policy mean's throws land and how far the centre of pressure leaves the foot;
the oracle row is optimised on the nearest evaluation-grid targets
(``experiments/results/throwing_oracle_omegas.pt``, from ``throwing_oracle.py --save-omegas``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.plots import throwing_motion_figure
from gpreps.tasks.throwing import landing_x
from gpreps.trainer import load_policy

RESULTS = Path(__file__).parent / "results"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path, nargs="+")
    p.add_argument("--targets", type=float, nargs=4, default=[6.0, 1.1, 14.5, 1.2])
    p.add_argument("--oracle", type=Path, default=RESULTS / "throwing_oracle_omegas.pt")
    p.add_argument("--out", type=Path, default=RESULTS / "fig2_throwing.png")
    a = p.parse_args(argv)
    for run in a.run_dir:
        task = instantiate(OmegaConf.load(run / ".hydra" / "config.yaml").task)
        grid = task.eval_contexts()
        with torch.no_grad():
            out = task.simulate(grid, load_policy(run / "policy.pt").mean(grid).to(torch.float64))
        cop = task.centre_of_pressure(out)
        beyond = (torch.relu(cop - task.toe) + torch.relu(-task.heel - cop)).amax(-1)
        x = landing_x(out["ball"])
        print(
            f"{run.name}: lands at {float(x.min()):.2f} .. {float(x.max()):.2f} m, CoP up to "
            f"{float(beyond.min()):.3f} .. {float(beyond.max()):.3f} m beyond the foot"
        )
    run = a.run_dir[0]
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
