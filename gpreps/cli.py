"""Command-line entry points: ``gpreps-train`` (Hydra) and ``gpreps-eval``."""

from __future__ import annotations

import argparse
import csv
import logging
import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from gpreps.errors import ConfigError, GPREPSError, ShapeError, check_positive
from gpreps.trainer import Trainer, derive_generator, load_policy

log = logging.getLogger(__name__)

#: the top-level ``conf/`` of the checkout (gpreps is installed editable by ``make install``)
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


def _build(node: DictConfig, key: str, **kwargs):
    """``instantiate`` that surfaces gpreps' own errors (naming the config key) unwrapped."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as e:
        cause = e.__cause__
        while cause is not None and not isinstance(cause, GPREPSError):
            cause = cause.__cause__
        if cause is None:
            raise ConfigError(f"{key}: {e}") from e
        raise type(cause)(f"{key}: {cause}") from e


def build_trainer(cfg: DictConfig, run_dir: str | Path) -> Trainer:
    """Instantiate every component of ``cfg`` and wire them into a Trainer (no episode runs)."""
    task = _build(cfg.task, "task")
    algo = cfg.algorithm
    learner = _build(algo.learner, "algorithm.learner")
    source = _build(algo.source, "algorithm.source")
    logger = _build(cfg.logger, "logger", run_dir=str(run_dir))
    t = cfg.trainer
    threads = t.get("num_threads")
    if threads is not None:  # process-wide: runs repeat exactly only for the same thread count
        if isinstance(threads, bool) or not isinstance(threads, int):
            raise ConfigError(f"trainer.num_threads={threads!r} must be an int >= 1 or null")
        check_positive("trainer.num_threads", threads)
        torch.set_num_threads(int(threads))
    return Trainer(
        task=task,
        learner=learner,
        source=source,
        run_dir=run_dir,
        seed=int(cfg.seed),
        max_episodes=int(t.max_episodes),
        initial_episodes=int(algo.initial_episodes),
        episodes_per_update=int(algo.episodes_per_update),
        eval_every=int(t.eval_every),
        logger=logger,
        progress=bool(t.progress),
    )


def summary_line(row: dict, run_dir: str | Path) -> str:
    parts = [
        f"after {int(row['episode'])} real episodes",
        f"eval reward {row.get('eval_reward', float('nan')):.4g}",
        f"mean error {row.get('eval_error', float('nan')):.4g}",
        f"max error {row.get('eval_error_max', float('nan')):.4g}",
    ]
    parts += [f"{k[5:-5]} rate {v:.2f}" for k, v in row.items() if k.endswith("_rate")]
    if "wall_s" in row:
        parts.append(f"wall time {row['wall_s'] / 60:.1f} min")
    return (
        "gpreps: "
        + ", ".join(parts)
        + f"\n  run dir: {run_dir}\n  TensorBoard: tensorboard --logdir {Path(run_dir) / 'tb'}"
    )


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def train(cfg: DictConfig) -> float:
    run_dir = HydraConfig.get().runtime.output_dir
    try:
        trainer = build_trainer(cfg, run_dir)
        row = trainer.run()
    except GPREPSError as e:
        print(f"gpreps: error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    print(summary_line(row, run_dir))
    return float(row.get("eval_reward", float("nan")))


# -- gpreps-eval --------------------------------------------------------------------------
def read_contexts(path: str | Path, names: list[str]) -> torch.Tensor:
    """Read a contexts CSV whose header is exactly the task's ``context_names``: ``(E, C)``."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ConfigError(f"{path} is empty; expected a header {names}")
    header = [h.strip() for h in rows[0]]
    if header != names:
        raise ShapeError(f"{path} has columns {header}, expected the task's context_names {names}")
    values = []
    for i, r in enumerate(rows[1:], start=2):
        if not r:
            continue
        if len(r) != len(names):
            raise ShapeError(f"{path} line {i} has {len(r)} values, expected {len(names)}")
        try:
            values.append([float(x) for x in r])
        except ValueError as e:
            raise ConfigError(f"{path} line {i}: {e}") from e
    if not values:
        raise ConfigError(f"{path} holds no contexts")
    return torch.tensor(values, dtype=torch.float64)


def evaluate_run(run_dir: str | Path, contexts: torch.Tensor, seed: int = 0) -> list[dict]:
    """Run the saved policy mean of ``run_dir`` on ``contexts (E, C)``; one dict per context."""
    run_dir = Path(run_dir)
    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    task = instantiate(cfg.task)
    task.check_contexts(contexts)
    policy = load_policy(run_dir / "policy.pt")
    with torch.no_grad():
        omegas = policy.mean(contexts).to(torch.float64)
    outcome = task.simulate(contexts, omegas, derive_generator(seed, "gpreps-eval"))
    reward = task.reward(outcome, contexts)
    error = task.error(outcome, contexts)
    flags = {**task.flags(outcome, contexts), **task.metrics(outcome, contexts)}
    rows = []
    for i in range(contexts.shape[0]):
        row = {n: float(contexts[i, j]) for j, n in enumerate(task.context_names)}
        row["reward"] = float(reward[i])
        row["error"] = float(error[i])
        row.update({k: float(v[i]) for k, v in flags.items()})
        rows.append(row)
    return rows


def evaluate(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="gpreps-eval", description="Run a trained policy's mean on given contexts."
    )
    p.add_argument("run_dir", help="a gpreps-train run directory")
    p.add_argument("--contexts", required=True, help="CSV, header = the task's context_names")
    p.add_argument("--out", required=True, help="output CSV (context, reward, error, flags)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulator noise")
    a = p.parse_args(argv)
    try:
        cfg = OmegaConf.load(Path(a.run_dir) / ".hydra" / "config.yaml")
        names = list(instantiate(cfg.task).context_names)
        rows = evaluate_run(a.run_dir, read_contexts(a.contexts, names), a.seed)
    except (GPREPSError, FileNotFoundError) as e:
        print(f"gpreps-eval: error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    with open(a.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    err = sum(r["error"] for r in rows) / len(rows)
    print(f"gpreps-eval: {len(rows)} contexts, mean error {err:.4g}, written to {a.out}")


if __name__ == "__main__":
    train()
