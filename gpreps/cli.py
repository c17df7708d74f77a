"""Command-line entry points: ``gpreps-train`` (Hydra) and ``gpreps-eval``.

This module parses the command line and reports; what it runs is composed in
:mod:`gpreps.config` (:data:`~gpreps.config.CONF_DIR`, the config checks,
:func:`~gpreps.config.build_trainer`, the resume guard, run loading), which the benchmarks,
the experiments' scripts and the tests use too. Errors a user can make (a bad value, a missing
forward-model YAML, a task ``_target_`` that cannot be imported) end the command with one
``gpreps: error: ...`` line.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from gpreps.config import (
    CONF_DIR,
    build_trainer,
    check_run_dir,
    evaluate_run,
    guard_resume,
    in_multirun,
    load_run_task,
    record_invocation,
)
from gpreps.data import atomic_write
from gpreps.errors import ConfigError, GPREPSError, ShapeError
from gpreps.loggers import flatten_config


def run_hparams(cfg: DictConfig) -> dict:
    """The HParams table's columns for this run: what defines it, not the whole config (which
    TensorBoard shows as text): ``task``, ``algorithm``, ``seed``, each key the command line
    set (its composed value), and ``run``, the overrides in one string, which tells the jobs of a
    sweep apart."""
    hc = HydraConfig.get()
    choices = hc.runtime.choices
    flat = flatten_config(cfg)
    out = {"task": str(choices.get("task")), "algorithm": str(choices.get("algorithm"))}
    out["seed"] = cfg.seed
    overrides = [o for o in hc.overrides.task if not o.startswith("hydra.")]
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        if key in flat:
            out[key] = flat[key]
    out["run"] = " ".join(overrides) or "(defaults)"
    return out


def summary_line(row: dict, run_dir: str | Path, tensorboard: bool = True) -> str:
    """What gpreps-train prints at the end of a run: the last metrics ``row``'s evaluation,
    its rates, the wall time, the run directory and (``tensorboard``: the run logs there) the
    TensorBoard command."""
    parts = [
        f"after {int(row['episode'])} real episodes",
        f"eval reward {row.get('eval_reward', float('nan')):.4g}",
        f"mean error {row.get('eval_error', float('nan')):.4g}",
        f"max error {row.get('eval_error_max', float('nan')):.4g}",
    ]
    parts += [f"{k[5:-5]} rate {v:.2f}" for k, v in row.items() if k.endswith("_rate")]
    if "wall_s" in row:
        parts.append(f"wall time {row['wall_s'] / 60:.1f} min")
    tb = f"\n  TensorBoard: tensorboard --logdir {Path(run_dir) / 'tb'}" if tensorboard else ""
    return "gpreps: " + ", ".join(parts) + f"\n  run dir: {run_dir}" + tb


#: in a sweep, a failed job leaves its error here (and the sweep goes on); see SweepSummary
ERROR_FILE = "error.txt"


def _untouched(run_dir: Path) -> bool:
    """True if ``run_dir`` holds nothing but Hydra's empty job log (``<job>.log``): a folder
    Hydra just made for this run."""
    if not run_dir.is_dir():
        return True
    return all(
        p.is_file() and p.suffix == ".log" and p.stat().st_size == 0 for p in run_dir.iterdir()
    )


def _remove_untouched(run_dir: Path) -> None:
    """Remove a refused new run's folder (if still :func:`_untouched`) and the parents it
    leaves empty, up to the working directory (``outputs/<task>/<algorithm>/``)."""
    if not run_dir.is_dir() or not _untouched(run_dir):
        return
    for p in run_dir.iterdir():
        p.unlink()
    cwd = Path.cwd().resolve()
    d = run_dir.resolve()
    while d != cwd and cwd in d.parents and not any(d.iterdir()):
        d.rmdir()
        d = d.parent


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def train_job(cfg: DictConfig) -> float:
    """One Hydra job: check the run dir, build the Trainer of ``cfg``, run it, print the summary.

    In a sweep (``-m``) a job that fails writes its error to ``<job dir>/error.txt`` and returns
    NaN, so the other jobs finish; :class:`SweepSummary` lists the failed jobs at the end."""
    run_dir = HydraConfig.get().runtime.output_dir
    multirun = in_multirun()
    fresh = _untouched(Path(run_dir))  # Hydra made it for this run: nothing of ours in it yet
    (Path(run_dir) / ERROR_FILE).unlink(missing_ok=True)  # a previous attempt's (recorded) error
    try:
        changed = guard_resume(cfg, run_dir)
        trainer = build_trainer(cfg, run_dir)
        record_invocation(cfg, run_dir, changed)
        trainer.logger.log_config(OmegaConf.to_yaml(cfg, resolve=True), run_hparams(cfg))
        row = trainer.run()
    except Exception as e:
        gpreps_error = isinstance(e, GPREPSError)
        message = f"gpreps: error: {e}" if gpreps_error else f"gpreps: {type(e).__name__}: {e}"
        if multirun:
            import traceback

            print(f"{message} (job {run_dir})", file=sys.stderr)
            Path(run_dir).mkdir(parents=True, exist_ok=True)
            text = message + "\n" + ("" if gpreps_error else traceback.format_exc())
            atomic_write(Path(run_dir) / ERROR_FILE, lambda f: f.write(text.encode()))
            return float("nan")
        if not gpreps_error:
            raise
        if fresh:  # a refused new run leaves nothing behind
            _remove_untouched(Path(run_dir))
        print(message, file=sys.stderr)
        raise SystemExit(2) from e
    logs_tb = "TensorBoard" in str(cfg.logger.get("_target_", ""))
    print(summary_line(row, run_dir, tensorboard=logs_tb))
    return float(row.get("eval_reward", float("nan")))


try:
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover - hydra-core < 1.1
    _HydraCallback = object


class SweepSummary(_HydraCallback):
    """Hydra callback (``conf/config.yaml``): after a sweep, the jobs that failed, with their
    errors; exit status 2 if any did."""

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        import time

        self.start = time.time()

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        sweep = Path(config.hydra.sweep.dir)
        start = getattr(self, "start", 0.0)
        failed = sorted(
            p for p in sweep.glob(f"*/{ERROR_FILE}") if p.stat().st_mtime >= start - 1.0
        )
        if not failed:
            return
        lines = [f"gpreps: {len(failed)} job(s) of the sweep in {sweep} failed:"]
        for p in failed:
            first = p.read_text().splitlines()[0] if p.read_text() else "?"
            lines.append(f"  {p.parent.name}: {first}")
        print("\n".join(lines), file=sys.stderr)
        raise SystemExit(2)


def train() -> None:
    """``gpreps-train [--config-dir DIR] [overrides]``: Hydra's command line.

    ``model=null`` (Hydra cannot set a config group to null) is read as ``~model``: no forward
    model, which model-free algorithms do not need (and GPREPS reports in one line).

    Figures (TensorBoard, ``final.png``) are drawn with matplotlib's Agg backend unless
    ``MPLBACKEND`` names another: a run opens no window.
    """
    os.environ.setdefault("MPLBACKEND", "Agg")
    sys.argv[1:] = ["~model" if a == "model=null" else a for a in sys.argv[1:]]
    _check_overrides(sys.argv[1:])
    train_job()


def _check_overrides(args: list[str]) -> None:
    """A plain run's command line (overrides only: no ``-m``, no flags) composed once before
    Hydra starts, so that a misspelt key or an unknown option is one line and exit 2, like
    gpreps's own errors (Hydra's own report is several lines and exit 1). Sweeps and flags
    (``--config-dir``, ``--cfg``, ``-m``, ...) go to Hydra unchecked."""
    if any(a.startswith("-") for a in args) or any("," in a for a in args):
        return
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    overrides = [a for a in args if not a.startswith(("hydra.", "+hydra.", "hydra/"))]
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            compose(config_name="config", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as e:
        lines = [x.strip() for x in str(e).splitlines() if x.strip()]
        if "Available options" in str(e):  # name them on the one line
            i = next(k for k, x in enumerate(lines) if x.startswith("Available options"))
            options = [
                x for x in lines[i + 1 :] if not x.startswith(("Config search", "provider="))
            ]
            lines = [lines[0], f"{lines[i].rstrip(':')}: {', '.join(options)}"]
        print(f"gpreps: error: {'; '.join(lines[:2])}", file=sys.stderr)
        raise SystemExit(2) from None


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


def check_eval_contexts(task, contexts: torch.Tensor, allow_extrapolation: bool) -> None:
    """NaN contexts are refused; contexts outside the task's box too, unless allowed (then a
    warning names them)."""
    bad = ~torch.isfinite(contexts).all(-1)
    if bool(bad.any()):
        rows = (bad.nonzero()[:, 0] + 1).tolist()
        raise ConfigError(f"contexts {rows[:5]} (1-based rows) are not finite numbers")
    low, high = task.context_low.to(contexts), task.context_high.to(contexts)
    out = ((contexts < low) | (contexts > high)).any(-1)
    if not bool(out.any()):
        return
    rows = (out.nonzero()[:, 0] + 1).tolist()
    box = ", ".join(
        f"{n} in [{lo:g}, {hi:g}]"
        for n, lo, hi in zip(task.context_names, low.tolist(), high.tolist())
    )
    text = f"{len(rows)} contexts (rows {rows[:5]}) lie outside the task's box ({box})"
    if not allow_extrapolation:
        raise ConfigError(f"{text}; pass --allow-extrapolation to evaluate them anyway")
    print(f"gpreps-eval: warning: {text}: the policy extrapolates", file=sys.stderr)


def evaluate(argv: list[str] | None = None) -> None:
    """``gpreps-eval RUN_DIR (--contexts CSV | --set NAME) --out CSV [--seed N]
    [--allow-extrapolation]``; ``--set``: ``grid`` (the task's evaluation grid) or one of the
    task's named :meth:`~gpreps.tasks.base.Task.eval_sets` (hockey: ``disc``, ``journal``)."""
    p = argparse.ArgumentParser(
        prog="gpreps-eval", description="Run a trained policy's mean on given contexts."
    )
    p.add_argument("run_dir", help="a gpreps-train run directory")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--contexts", help="CSV, header = the task's context_names")
    which.add_argument(
        "--set",
        metavar="NAME",
        help="a set of the task's own: grid (its evaluation grid) or one of its eval_sets",
    )
    p.add_argument(
        "--out", required=True, help="output CSV (context, reward, error, flags, omega_0...)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the simulator noise")
    p.add_argument(
        "--allow-extrapolation",
        action="store_true",
        help="evaluate contexts outside the task's box too (with a warning)",
    )
    a = p.parse_args(argv)
    out = Path(a.out)
    try:
        if out.is_dir():
            raise ConfigError(f"--out {out} is a directory; give a CSV file's path")
        run_dir = check_run_dir(a.run_dir)
        task = load_run_task(run_dir)
        if a.set is not None:
            sets = {"grid": task.eval_contexts(), **task.eval_sets()}
            if a.set not in sets:
                raise ConfigError(
                    f"--set {a.set!r}: task {type(task).__name__} has the sets {sorted(sets)}"
                )
            contexts = sets[a.set]
        else:
            contexts = read_contexts(a.contexts, list(task.context_names))
        check_eval_contexts(task, contexts, a.allow_extrapolation)
        out.parent.mkdir(parents=True, exist_ok=True)  # before the evaluation, not after
        rows = evaluate_run(run_dir, contexts, a.seed, task=task)
    except (GPREPSError, OSError) as e:
        print(f"gpreps-eval: error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    err = math.fsum(r["error"] for r in rows) / len(rows)
    print(f"gpreps-eval: {len(rows)} contexts, mean error {err:.4g}, written to {out}")


if __name__ == "__main__":
    train()
