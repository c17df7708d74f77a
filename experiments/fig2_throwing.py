"""Paper Fig. 2: the throwing motion (robot poses, ball path) of a learned policy for two targets,
beside the oracle's throws for the same targets (the best achievable).

    python experiments/fig2_throwing.py RUN_DIR --out experiments/results/fig2_throwing.png

RUN_DIR is a ``gpreps-train task=throwing`` run (its ``.hydra/config.yaml`` and ``policy.pt``);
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
from gpreps.trainer import load_policy

RESULTS = Path(__file__).parent / "results"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--targets", type=float, nargs=4, default=[6.0, 1.1, 14.5, 1.2])
    p.add_argument("--oracle", type=Path, default=RESULTS / "throwing_oracle_omegas.pt")
    p.add_argument("--out", type=Path, default=RESULTS / "fig2_throwing.png")
    a = p.parse_args(argv)
    task = instantiate(OmegaConf.load(a.run_dir / ".hydra" / "config.yaml").task)
    policy = load_policy(a.run_dir / "policy.pt")
    targets = torch.tensor(a.targets, dtype=torch.float64).reshape(2, 2)
    with torch.no_grad():
        learned = task.simulate(targets, policy.mean(targets).to(torch.float64))
    fig = throwing_motion_figure(task, learned, targets)
    fig.suptitle(f"learned policy ({a.run_dir.name})", y=1.02)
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
