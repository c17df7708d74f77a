"""Command-line entry points: ``gpreps-train`` (Hydra) and ``gpreps-eval``.

The config is ``conf/`` at the top of the checkout (editable install) or ``gpreps/conf/`` in a
wheel (:data:`CONF_DIR`); a user's own tasks add their folder with ``--config-dir`` (see
docs/own_task.md). Errors a user can make (a bad value, a missing forward-model YAML, a task
``_target_`` that cannot be imported) end the command with one ``gpreps: error: ...`` line.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import logging
import re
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


def _find_conf_dir() -> str:
    """``gpreps/conf`` of a wheel install, else the checkout's top-level ``conf/`` (editable)."""
    package = Path(__file__).resolve().parent
    for d in (package / "conf", package.parent / "conf"):
        if (d / "config.yaml").is_file():
            return str(d)
    raise FileNotFoundError(f"gpreps' conf/config.yaml is neither in {package} nor beside it")


#: the directory of ``config.yaml`` and its groups (task/, algorithm/, model/, logger/, ...)
CONF_DIR = _find_conf_dir()


def _one_line(text: str) -> str:
    """A Hydra/OmegaConf message on one line (its ``full_key`` line and env-var hint dropped)."""
    text = str(text).replace(", set env var HYDRA_FULL_ERROR=1 to see chained exception.", "")
    lines = [s.strip() for s in text.splitlines()]
    return " ".join(s for s in lines if s and not s.startswith("full_key:"))


def _import_failure(target, e: InstantiationException) -> str:
    """Why Hydra could not locate ``target``: the module that is missing, or the name the
    module lacks."""
    module, _, name = str(target).rpartition(".")
    try:
        found = importlib.import_module(module) if module else None
    except Exception as exc:  # the module (or one it imports) is missing or broken
        return f"{_one_line(exc)} (is its module installed, or its folder on PYTHONPATH?)"
    if found is not None and not hasattr(found, name):
        return f"module {module!r} ({getattr(found, '__file__', '?')}) has no {name!r}"
    root = e
    while root.__cause__ is not None:
        root = root.__cause__
    return _one_line(root)


def _build(node: DictConfig, key: str, **kwargs):
    """``instantiate`` that surfaces gpreps' own errors (naming the config key) unwrapped, and
    any other failure as a one-line ConfigError (a ``_target_`` that cannot be imported names
    the module that is missing)."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as e:
        cause = e.__cause__
        while cause is not None and not isinstance(cause, GPREPSError):
            cause = cause.__cause__
        if cause is not None:
            raise type(cause)(f"{key}: {_one_line(cause)}") from e
        if isinstance(e.__cause__, ImportError):  # Hydra could not locate the _target_
            target = node.get("_target_") if isinstance(node, DictConfig) else None
            raise ConfigError(
                f"{key}._target_={target!r} cannot be imported: {_import_failure(target, e)}"
            ) from e
        raise ConfigError(f"{key}: {_one_line(e)}") from e


_MODEL_REF = re.compile(r"\$\{\s*model\b")


def _references_model(node) -> bool:
    """Whether an (unresolved) config subtree interpolates ``${model}`` (e.g. ModelRollouts)."""
    if isinstance(node, dict):
        return any(_references_model(v) for v in node.values())
    if isinstance(node, list):
        return any(_references_model(v) for v in node)
    return isinstance(node, str) and bool(_MODEL_REF.search(node))


def _model_choice(cfg: DictConfig) -> tuple[str | None, bool, str | None]:
    """(the model group's choice, whether the command line named it, the algorithm's choice),
    from the Hydra config of the run (or ``cfg.hydra`` of a ``compose(return_hydra_config=True)``);
    ``(None, False, None)`` where neither is there."""
    try:
        hydra_cfg = HydraConfig.get()
    except ValueError:
        hydra_cfg = cfg.get("hydra")
    if hydra_cfg is None:
        return None, False, None
    choices = hydra_cfg.runtime.choices
    given = any(
        re.fullmatch(r"[~+]*model(@[^=]*)?(=.*)?", str(o)) for o in hydra_cfg.overrides.task
    )
    return choices.get("model"), given, choices.get("algorithm")


def check_model_config(cfg: DictConfig) -> None:
    """One-line ConfigError where the algorithm needs a forward-model graph (``${model}``) and
    the config has none, or where ``model=<name>`` was given and ``conf/model/<name>.yaml`` was
    not found. The model group is optional (``conf/config.yaml``): model-free algorithms run
    for a task without a model YAML."""
    if cfg.get("model") is not None:
        return
    choice, given, algorithm = _model_choice(cfg)
    needs = _references_model(OmegaConf.to_container(cfg.algorithm, resolve=False))
    if not (needs or (given and choice is not None)):
        return
    who = f"algorithm={algorithm}" if algorithm else "the algorithm"
    if choice is None and given:  # model=null / ~model
        raise ConfigError(
            f"{who} samples from a forward model but model=null removed it; pick one with "
            "model=<name> (conf/model/<name>.yaml)"
        )
    where = f"conf/model/{choice}.yaml" if choice else "conf/model/<task>.yaml"
    if needs:
        raise ConfigError(
            f"{who} samples from a forward model, but {where} is not on the config search path "
            "(add it to your --config-dir folder, or pick a graph with model=<name>)"
        )
    raise ConfigError(f"model={choice}: {where} is not on the config search path")


def build_trainer(cfg: DictConfig, run_dir: str | Path) -> Trainer:
    """Instantiate every component of ``cfg`` and wire them into a Trainer (no episode runs)."""
    check_model_config(cfg)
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
def train_job(cfg: DictConfig) -> float:
    """One Hydra job: build the Trainer of ``cfg``, run it, print the summary line."""
    run_dir = HydraConfig.get().runtime.output_dir
    try:
        trainer = build_trainer(cfg, run_dir)
        row = trainer.run()
    except GPREPSError as e:
        print(f"gpreps: error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    print(summary_line(row, run_dir))
    return float(row.get("eval_reward", float("nan")))


def train() -> None:
    """``gpreps-train [--config-dir DIR] [overrides]``: Hydra's command line.

    ``model=null`` (Hydra cannot set a config group to null) is read as ``~model``: no forward
    model, which model-free algorithms do not need (and GPREPS reports in one line).
    """
    sys.argv[1:] = ["~model" if a == "model=null" else a for a in sys.argv[1:]]
    train_job()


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


def load_run_task(run_dir: str | Path):
    """The task of a gpreps-train run, rebuilt from its ``.hydra/config.yaml`` (a task of the
    user's own module needs that module importable, as when training: PYTHONPATH)."""
    cfg = OmegaConf.load(Path(run_dir) / ".hydra" / "config.yaml")
    return _build(cfg.task, "task")


def evaluate_run(
    run_dir: str | Path, contexts: torch.Tensor, seed: int = 0, task=None
) -> list[dict]:
    """Run the saved policy mean of ``run_dir`` on ``contexts (E, C)``; one dict per context
    (``task``: the run's task if already built, see :func:`load_run_task`)."""
    run_dir = Path(run_dir)
    if task is None:
        task = load_run_task(run_dir)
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
        task = load_run_task(a.run_dir)
        contexts = read_contexts(a.contexts, list(task.context_names))
        rows = evaluate_run(a.run_dir, contexts, a.seed, task=task)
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
