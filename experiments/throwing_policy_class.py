"""Can the paper's linear upper-level policy, omega = a + A s, represent accurate throws?

    python experiments/throwing_policy_class.py [--omegas PATH]   # default: the committed oracle

Fits the oracle's per-target omegas (``experiments/throwing_oracle.py --save-omegas``) by least
squares in the context features, linear [1, s] and quadratic [1, s, s^2, s_x s_y], and simulates
the fitted policy means on the oracle's targets: mean and max error, fall rate (the task's balance
measure) and mean CoM excess. A least-squares fit in omega space is not the best policy of its
class (a learner optimises the reward, not the distance to these omegas, which are one of many
solutions per target), so the figures bound what the class can do from above, not exactly.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.cli import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]


def report(task, name: str, omegas: torch.Tensor, contexts: torch.Tensor) -> None:
    out = task.simulate(contexts, omegas)
    err = task.error(out, contexts)
    fell = task.flags(out, contexts)["fell"].float().mean()
    excess = task.balance_excess(out).amax(-1).mean()
    print(
        f"{name}: mean error {err.mean():.3f} m (max {err.max():.2f}), fell {fell:.2f}, "
        f"mean CoM excess {excess:.3f} m"
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--omegas", default=str(ROOT / "experiments/results/throwing_oracle_omegas.pt"))
    a = ap.parse_args(argv)
    task = instantiate(OmegaConf.load(Path(CONF_DIR) / "task" / "throwing.yaml"))
    saved = torch.load(a.omegas, weights_only=False)
    S = task.eval_contexts()[torch.as_tensor(saved["targets"])]
    W = saved["omegas"].to(torch.float64)
    report(task, "oracle, one omega per target", W, S)
    one = torch.ones(len(S), 1, dtype=S.dtype)
    features = {
        "linear [1, s]": torch.cat([one, S], 1),
        "quadratic [1, s, s^2, s_x s_y]": torch.cat([one, S, S**2, S[:, :1] * S[:, 1:]], 1),
    }
    for name, X in features.items():
        coef = torch.linalg.lstsq(X, W).solution
        report(task, f"least-squares {name} policy mean", X @ coef, S)


if __name__ == "__main__":
    main()
