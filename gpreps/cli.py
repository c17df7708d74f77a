"""Command-line entry points: ``gpreps-train`` (Hydra) and ``gpreps-eval``.

The config is ``conf/`` at the top of the checkout (editable install) or ``gpreps/conf/`` in a
wheel (:data:`CONF_DIR`); a user's own tasks add their folder with ``--config-dir`` (see
docs/own_task.md). Errors a user can make (a bad value, a missing forward-model YAML, a task
``_target_`` that cannot be imported) end the command with one ``gpreps: error: ...`` line.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import importlib
import json
import logging
import math
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from gpreps.data import atomic_write
from gpreps.errors import ConfigError, GPREPSError, ShapeError, check_positive
from gpreps.loggers import flatten, flatten_config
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


def _int_value(key: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key}={value!r} must be an integer")
    return value


def check_schedule(cfg: DictConfig) -> None:
    """The seed and the schedule of real episodes, each error naming the key the user sets."""
    _int_value("seed", cfg.seed)
    algo, t = cfg.algorithm, cfg.trainer
    for key in ("initial_episodes", "episodes_per_update"):
        check_positive(f"algorithm.{key}", _int_value(f"algorithm.{key}", algo[key]))
    raw = OmegaConf.to_container(t, resolve=False).get("max_episodes")
    budget = "algorithm.max_episodes" if _MAX_REF.search(str(raw)) else "trainer.max_episodes"
    check_positive(budget, _int_value(budget, t.max_episodes))
    if algo.initial_episodes > t.max_episodes:
        raise ConfigError(
            f"algorithm.initial_episodes={algo.initial_episodes} exceeds the budget "
            f"{budget}={t.max_episodes}"
        )


_MAX_REF = re.compile(r"\$\{\s*algorithm\.max_episodes\s*\}")


def build_trainer(cfg: DictConfig, run_dir: str | Path) -> Trainer:
    """Instantiate every component of ``cfg`` and wire them into a Trainer (no episode runs)."""
    check_model_config(cfg)
    task = _build(cfg.task, "task")
    algo = cfg.algorithm
    learner = _build(algo.learner, "algorithm.learner")
    source = _build(algo.source, "algorithm.source")
    logger = _build(cfg.logger, "logger", run_dir=str(run_dir))
    t = cfg.trainer
    check_schedule(cfg)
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
        progress_label=_job_label(),
        progress_every_episodes=int(t.get("progress_every_episodes", 50)),
        progress_every_s=float(t.get("progress_every_s", 60.0)),
        figure_every=int(t.get("figure_every", 10)),
    )


def _job_label() -> str:
    """In a sweep, which job a progress line belongs to (``<num> <overrides>``), else ''."""
    try:
        hc = HydraConfig.get()
    except ValueError:  # not under Hydra (tests, scripts)
        return ""
    if not _multirun():
        return ""
    return f"{hc.job.num} {hc.job.override_dirname}".strip()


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


# -- the run directory's record: the original config, the invocations, the guard -----------
#: config keys a resumed run may change (they do not change what the run learns); any other
#: difference from the config the run was started with refuses the resume
SAFE_TO_CHANGE = (
    "trainer.max_episodes",
    "algorithm.max_episodes",
    "trainer.progress",
    "trainer.progress_every_episodes",
    "trainer.progress_every_s",
    "trainer.num_threads",
    "trainer.eval_every",
    "trainer.figure_every",
    "logger",
)
_MISSING = object()


def config_differences(old: dict, new: dict) -> tuple[dict, dict]:
    """``(refused, allowed)``: ``{key: (old, new)}`` of the keys whose value differs between two
    resolved configs, split by :data:`SAFE_TO_CHANGE`."""
    fo, fn = flatten(old), flatten(new)
    refused, allowed = {}, {}
    for k in sorted(set(fo) | set(fn)):
        a, b = fo.get(k, _MISSING), fn.get(k, _MISSING)
        if a == b:
            continue
        pair = (None if a is _MISSING else a, None if b is _MISSING else b)
        safe = any(k == p or k.startswith(p + ".") for p in SAFE_TO_CHANGE)
        (allowed if safe else refused)[k] = pair
    return refused, allowed


def run_config_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / ".hydra" / "config.yaml"


def guard_resume(cfg: DictConfig, run_dir: str | Path) -> dict:
    """Refuse (one-line ConfigError, nothing written) to continue the run in ``run_dir`` with a
    config that differs from the one it was started with in anything that defines the run (the
    task and its constants, the algorithm, the model, the seed, the schedule); return the
    differences that are safe (:data:`SAFE_TO_CHANGE`), ``{}`` for a new run."""
    path = run_config_path(run_dir)
    if not path.exists():
        return {}
    try:
        old = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception as e:
        raise ConfigError(f"{path} cannot be read ({_one_line(e)}); use a new run directory") from e
    refused, allowed = config_differences(old, OmegaConf.to_container(cfg, resolve=True))
    if refused:
        rank = {"seed": 0, "task": 1, "algorithm": 2, "model": 3, "trainer": 4}

        def importance(k: str):
            return (rank.get(k.split(".")[0], 5), not k.endswith("_target_"), k)

        shown = [
            f"{k} ({refused[k][0]!r} -> {refused[k][1]!r})"
            for k in sorted(refused, key=importance)[:6]
        ]
        more = f" and {len(refused) - 6} more" if len(refused) > 6 else ""
        raise ConfigError(
            f"{run_dir} holds a run started with other settings: {', '.join(shown)}{more}; "
            f"resume it with the settings of {path}, or start a new run (hydra.run.dir=...); "
            f"only {', '.join(SAFE_TO_CHANGE)} may change"
        )
    return allowed


def provenance() -> dict:
    """What made this invocation: versions, the git commit of a checkout, threads, command."""
    import platform

    import gpreps

    out = {
        "gpreps": gpreps.__version__,
        "python": platform.python_version(),
        "host": platform.node(),
        "command": list(sys.argv),
        "torch_threads": torch.get_num_threads(),
    }
    for pkg in ("torch", "gpytorch", "pybullet", "hydra-core", "pytorch-kinematics"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    root = Path(gpreps.__file__).resolve().parent.parent
    out["git_commit"] = out["git_dirty"] = None
    if (root / ".git").exists():
        try:
            git = ["git", "-C", str(root)]
            run = dict(capture_output=True, text=True, timeout=10, check=True)
            out["git_commit"] = subprocess.run([*git, "rev-parse", "HEAD"], **run).stdout.strip()
            status = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], **run)
            out["git_dirty"] = bool(status.stdout.strip())
        except (OSError, subprocess.SubprocessError):
            pass
    return out


def record_invocation(cfg: DictConfig, run_dir: str | Path, changed: dict, **extra) -> None:
    """Write the run's original config on its first start (``.hydra/config.yaml``, ``hydra.yaml``,
    ``overrides.yaml``: never overwritten later) and append this invocation to
    ``.hydra/invocations.jsonl`` (time, overrides, the safe keys it changed, provenance)."""
    hydra_dir = Path(run_dir) / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    hc = HydraConfig.get()
    overrides = list(hc.overrides.task)
    if not run_config_path(run_dir).exists():
        files = {
            "hydra.yaml": OmegaConf.to_yaml(OmegaConf.create({"hydra": hc})),
            "overrides.yaml": OmegaConf.to_yaml(OmegaConf.create(overrides)),
            "config.yaml": OmegaConf.to_yaml(cfg),  # last: its presence marks a started run
        }
        for name, text in files.items():
            atomic_write(hydra_dir / name, lambda f, t=text: f.write(t.encode()))
    entry = {
        "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "overrides": overrides,
        "changed": {k: list(v) for k, v in changed.items()},
        **provenance(),
        **extra,
    }
    with open(hydra_dir / "invocations.jsonl", "a") as f:
        f.write(json.dumps(entry, default=str) + "\n")


def _multirun() -> bool:
    from hydra.types import RunMode

    return HydraConfig.get().mode == RunMode.MULTIRUN


#: in a sweep, a failed job leaves its error here (and the sweep goes on); see SweepSummary
ERROR_FILE = "error.txt"


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def train_job(cfg: DictConfig) -> float:
    """One Hydra job: check the run dir, build the Trainer of ``cfg``, run it, print the summary.

    In a sweep (``-m``) a job that fails writes its error to ``<job dir>/error.txt`` and returns
    NaN, so the other jobs finish; :class:`SweepSummary` lists the failed jobs at the end."""
    run_dir = HydraConfig.get().runtime.output_dir
    multirun = _multirun()
    (Path(run_dir) / ERROR_FILE).unlink(missing_ok=True)  # a previous attempt's (recorded) error
    try:
        changed = guard_resume(cfg, run_dir)
        trainer = build_trainer(cfg, run_dir)
        record_invocation(cfg, run_dir, changed)
        log_config = getattr(trainer.logger, "log_config", None)  # TensorBoard: text + HParams
        if log_config is not None:
            log_config(OmegaConf.to_yaml(cfg, resolve=True), flatten_config(cfg))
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
        print(message, file=sys.stderr)
        raise SystemExit(2) from e
    print(summary_line(row, run_dir))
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


def check_run_dir(run_dir: str | Path) -> Path:
    """``run_dir`` as a Path if it is a gpreps-train run directory, else a one-line error."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise ConfigError(f"run directory {run_dir} does not exist")
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir} is a file, not a gpreps-train run directory")
    if not run_config_path(run_dir).is_file():
        raise ConfigError(
            f"{run_dir} has no .hydra/config.yaml: not a gpreps-train run directory (or one "
            "whose first start failed before any episode)"
        )
    if not (run_dir / "policy.pt").is_file():
        raise ConfigError(f"{run_dir} has no policy.pt yet (no update has finished)")
    return run_dir


def load_run_task(run_dir: str | Path):
    """The task of a gpreps-train run, rebuilt from its ``.hydra/config.yaml`` (a task of the
    user's own module needs that module importable, as when training: PYTHONPATH)."""
    cfg = OmegaConf.load(run_config_path(run_dir))
    return _build(cfg.task, "task")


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
        row.update({f"omega_{j}": float(omegas[i, j]) for j in range(omegas.shape[1])})
        rows.append(row)
    return rows


def evaluate(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="gpreps-eval", description="Run a trained policy's mean on given contexts."
    )
    p.add_argument("run_dir", help="a gpreps-train run directory")
    p.add_argument("--contexts", required=True, help="CSV, header = the task's context_names")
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
