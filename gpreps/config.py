"""The composition root: from a composed config to a wired Trainer, and the run directory's record.

What ``gpreps-train`` (:mod:`gpreps.cli`), the benchmarks (:mod:`gpreps.bench`), the scripts in
``experiments/`` and the tests share:

- :data:`CONF_DIR`: ``conf/`` at the top of the checkout (editable install) or ``gpreps/conf/``
  in a wheel; a user's own tasks add their folder with ``--config-dir`` (docs/own_task.md);
- :func:`build_trainer`: every component of a composed config instantiated
  (:func:`build_component`) and checked (:func:`check_model_config`, :func:`check_schedule`)
  before any episode, each error a one-line :class:`~gpreps.errors.ConfigError` naming the key
  the user sets;
- the run directory's record: :func:`guard_resume` (refuse to continue a run with other
  settings), :func:`record_invocation` (the original config and each invocation), and run
  loading (:func:`check_run_dir`, :func:`load_run_task`, :func:`open_run`).

Nothing here parses a command line; :mod:`gpreps.cli` does, and imports this module.
"""

from __future__ import annotations

import datetime
import importlib
import inspect
import json
import operator
import re
import subprocess
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.utils import get_class, instantiate
from omegaconf import DictConfig, OmegaConf

from gpreps.data import atomic_write
from gpreps.errors import ConfigError, GPREPSError, check_positive
from gpreps.loggers import flatten
from gpreps.trainer import Trainer, check_trainer_arguments, derive_generator, load_policy


def _find_conf_dir() -> str:
    """``gpreps/conf`` of a wheel install, else the checkout's top-level ``conf/`` (editable)."""
    package = Path(__file__).resolve().parent
    for d in (package / "conf", package.parent / "conf"):
        if (d / "config.yaml").is_file():
            return str(d)
    raise FileNotFoundError(f"gpreps' conf/config.yaml is neither in {package} nor beside it")


#: the directory of ``config.yaml`` and its groups (task/, algorithm/, model/, logger/, ...)
CONF_DIR = _find_conf_dir()


def one_line(text) -> str:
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
        return f"{one_line(exc)} (is its module installed, or its folder on PYTHONPATH?)"
    if found is not None and not hasattr(found, name):
        return f"module {module!r} ({getattr(found, '__file__', '?')}) has no {name!r}"
    root = e
    while root.__cause__ is not None:
        root = root.__cause__
    return one_line(root)


def build_component(node: DictConfig, key: str, **kwargs):
    """``instantiate(node, **kwargs)`` that surfaces gpreps' own errors unwrapped, their
    message prefixed with the config ``key`` (``task``, ``algorithm.source``, ...), and any
    other failure as a one-line ConfigError (a ``_target_`` that cannot be imported names the
    module that is missing)."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as e:
        cause = e.__cause__
        while cause is not None and not isinstance(cause, GPREPSError):
            cause = cause.__cause__
        if cause is not None:
            raise type(cause)(f"{key}: {one_line(cause)}") from e
        if isinstance(e.__cause__, ImportError):  # Hydra could not locate the _target_
            target = node.get("_target_") if isinstance(node, DictConfig) else None
            raise ConfigError(
                f"{key}._target_={target!r} cannot be imported: {_import_failure(target, e)}"
            ) from e
        raise ConfigError(f"{key}: {one_line(e)}") from e


# -- the checks of a composed config --------------------------------------------------------
_MODEL_REF = re.compile(r"\$\{\s*model\b")
_MAX_REF = re.compile(r"\$\{\s*algorithm\.max_episodes\s*\}")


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
    if isinstance(value, bool):
        raise ConfigError(f"{key}={value!r} must be an integer")
    try:
        return operator.index(value)
    except TypeError:
        raise ConfigError(f"{key}={value!r} must be an integer") from None


def trainer_keys(cfg: DictConfig) -> dict[str, str]:
    """The config key of each :class:`~gpreps.trainer.Trainer` argument that ``cfg`` sets;
    the budget is ``algorithm.max_episodes`` where ``trainer.max_episodes`` is left at its
    default interpolation of it (the key the user would change)."""
    raw = OmegaConf.to_container(cfg.trainer, resolve=False).get("max_episodes")
    budget = "algorithm.max_episodes" if _MAX_REF.search(str(raw)) else "trainer.max_episodes"
    return {
        "max_episodes": budget,
        "initial_episodes": "algorithm.initial_episodes",
        "episodes_per_update": "algorithm.episodes_per_update",
        "model_updates": "algorithm.model_updates",
        "eval_every": "trainer.eval_every",
        "progress_every_episodes": "trainer.progress_every_episodes",
        "progress_every_s": "trainer.progress_every_s",
        "figure_every": "trainer.figure_every",
    }


def trainer_arguments(cfg: DictConfig) -> dict:
    """The Trainer's schedule, evaluation, progress and figure arguments as ``cfg`` sets them
    (unchecked: :func:`check_schedule` checks them)."""
    algo, t = cfg.algorithm, cfg.trainer
    return {
        "max_episodes": t.max_episodes,
        "initial_episodes": algo.initial_episodes,
        "episodes_per_update": algo.episodes_per_update,
        "model_updates": algo.get("model_updates", 1),
        "eval_every": t.eval_every,
        "progress_every_episodes": t.get("progress_every_episodes", 50),
        "progress_every_s": t.get("progress_every_s", 60.0),
        "figure_every": t.get("figure_every", 10),
    }


def check_schedule(cfg: DictConfig, source=None) -> None:
    """The seed and the Trainer's arguments of ``cfg`` (the schedule of real episodes and
    updates, evaluation, progress, figures; with ``source``, whether it serves
    ``algorithm.model_updates``), each error naming the key the user sets. The rules are the
    Trainer's own (:func:`gpreps.trainer.check_trainer_arguments`), so they are written once."""
    _int_value("seed", cfg.seed)
    check_trainer_arguments(**trainer_arguments(cfg), source=source, keys=trainer_keys(cfg))


def _set_threads(cfg: DictConfig) -> None:
    """``trainer.num_threads`` (null: torch's default): process-wide, so runs repeat exactly
    only for the same thread count."""
    threads = cfg.trainer.get("num_threads")
    if threads is None:
        return
    if isinstance(threads, bool) or not isinstance(threads, int):
        raise ConfigError(f"trainer.num_threads={threads!r} must be an int >= 1 or null")
    check_positive("trainer.num_threads", threads)
    torch.set_num_threads(int(threads))


def build_trainer(cfg: DictConfig, run_dir: str | Path) -> Trainer:
    """Instantiate every component of ``cfg`` and wire them into a Trainer (no episode runs):
    the task, ``algorithm.learner``, ``algorithm.source`` and the logger (``run_dir`` passed
    to it), checked before the Trainer opens its store in ``run_dir``."""
    check_model_config(cfg)
    task = build_component(cfg.task, "task")
    algo = cfg.algorithm
    learner = build_component(algo.learner, "algorithm.learner")
    source = build_component(algo.source, "algorithm.source")
    logger = build_component(cfg.logger, "logger", run_dir=str(run_dir))
    check_schedule(cfg, source)
    _set_threads(cfg)
    return Trainer(
        task=task,
        learner=learner,
        source=source,
        run_dir=run_dir,
        seed=int(cfg.seed),
        logger=logger,
        progress=bool(cfg.trainer.progress),
        progress_label=job_label(),
        **trainer_arguments(cfg),
    )


def in_multirun() -> bool:
    """Whether this runs as a job of a Hydra sweep (``-m``); False outside Hydra."""
    from hydra.types import RunMode

    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # not under Hydra (tests, scripts)
        return False


def job_label() -> str:
    """In a sweep, which job a progress line belongs to (``<num> <overrides>``), else ''."""
    if not in_multirun():
        return ""
    hc = HydraConfig.get()
    return f"{hc.job.num} {hc.job.override_dirname}".strip()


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

#: ``_target_`` paths that moved: a run started before names the old path in its
#: ``.hydra/config.yaml`` (which still instantiates: the old module keeps the name), and the
#: resume guard reads it as the new one
MOVED_TARGETS = {"gpreps.learners.pilco.PilcoDynamics": "gpreps.sources.pilco.PilcoDynamics"}


def _current_targets(flat: dict) -> dict:
    """``flat`` with each moved ``_target_`` value (:data:`MOVED_TARGETS`) replaced by its path
    now."""
    return {
        k: MOVED_TARGETS.get(v, v) if k.endswith("_target_") and isinstance(v, str) else v
        for k, v in flat.items()
    }


def _upgraded(old: dict) -> dict:
    """A run's saved config with its task section as today's YAML would write it (the task
    class's :meth:`~gpreps.tasks.base.Task.upgrade_saved_config`); unchanged where the task's
    class cannot be imported (the guard then shows the differences as they are)."""
    task = old.get("task")
    target = task.get("_target_") if isinstance(task, dict) else None
    if not isinstance(target, str):
        return old
    try:
        cls = get_class(target)
    except Exception:
        return old
    upgrade = getattr(cls, "upgrade_saved_config", None)
    return {**old, "task": upgrade(task)} if upgrade is not None else old


def _is_added_default(flat: dict, key: str, value) -> bool:
    """Whether ``key`` of a flattened config is an argument of its node's ``_target_`` whose
    default is ``value``: a setting added to the YAML after a run was started, at the value
    the run had without it."""
    node, _, name = key.rpartition(".")
    target = flat.get(f"{node}._target_" if node else "_target_")
    if not isinstance(target, str):
        return False
    try:
        parameter = inspect.signature(get_class(target)).parameters.get(name)
    except Exception:
        return False
    return (
        parameter is not None
        and parameter.default is not inspect.Parameter.empty
        and (type(parameter.default) is type(value) and parameter.default == value)
    )


def config_differences(old: dict, new: dict) -> tuple[dict, dict]:
    """``(refused, allowed)``: ``{key: (old, new)}`` of the keys whose value differs between two
    resolved configs, split by :data:`SAFE_TO_CHANGE` (a ``_target_`` that only moved,
    :data:`MOVED_TARGETS`, is no difference; nor is a key the old config lacks whose new value
    is its class's default, e.g. ``algorithm.source.omegas_per_context: 1``)."""
    fo, fn = _current_targets(flatten(old)), _current_targets(flatten(new))
    refused, allowed = {}, {}
    for k in sorted(set(fo) | set(fn)):
        a, b = fo.get(k, _MISSING), fn.get(k, _MISSING)
        if a == b or (a is _MISSING and _is_added_default(fn, k, b)):
            continue
        pair = (None if a is _MISSING else a, None if b is _MISSING else b)
        safe = any(k == p or k.startswith(p + ".") for p in SAFE_TO_CHANGE)
        (allowed if safe else refused)[k] = pair
    return refused, allowed


def run_config_path(run_dir: str | Path) -> Path:
    """``<run_dir>/.hydra/config.yaml``: the config a run was started with."""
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
        raise ConfigError(f"{path} cannot be read ({one_line(e)}); use a new run directory") from e
    old = _upgraded(old)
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
    """What made this invocation: versions, the git commit of a checkout (or, without one,
    ``GPREPS_GIT_COMMIT``: the Docker image's build argument), threads, command."""
    import os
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
    if out["git_commit"] is None and os.environ.get("GPREPS_GIT_COMMIT"):
        # no checkout (the Docker image copies none): the commit the image was built from
        out["git_commit"] = os.environ["GPREPS_GIT_COMMIT"]
    return out


def record_invocation(cfg: DictConfig, run_dir: str | Path, changed: dict, **extra) -> None:
    """Write the run's original config on its first start (``.hydra/config.yaml``, ``hydra.yaml``,
    ``overrides.yaml``: never overwritten later) and append this invocation to
    ``.hydra/invocations.jsonl`` (time, overrides, the safe keys it changed, provenance).
    Runs inside a Hydra job (its overrides and Hydra config are recorded)."""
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


# -- loading a finished (or running) run ------------------------------------------------------
def check_run_dir(run_dir: str | Path) -> Path:
    """``run_dir`` as a Path if it is a gpreps-train run directory with a policy, else a
    one-line ConfigError."""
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


def open_run(
    run_dir: str | Path, overrides: Sequence[str] = (), model: str | None = None
) -> Trainer:
    """The Trainer of an existing run directory, to inspect it (the experiment scripts' model
    diagnostics): its ``.hydra/config.yaml`` with the dotlist ``overrides`` (``KEY=VALUE``,
    YAML values) merged and the logger off; ``model``: the forward-model graph
    ``conf/model/<model>.yaml`` in place of the run's (the checkpoint's fits restored for the
    nodes the two graphs share). It opens the run's episode store and last checkpoint; nothing
    is written unless it is run."""
    cfg = OmegaConf.load(run_config_path(check_run_dir(run_dir)))
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
    if model is not None:
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
            cfg.model = compose("config", overrides=[f"model={model}"]).model
    cfg.logger = OmegaConf.create({"_target_": "gpreps.loggers.NullLogger"})
    return build_trainer(cfg, run_dir)


def load_run_task(run_dir: str | Path):
    """The task of a gpreps-train run, rebuilt from its ``.hydra/config.yaml`` (a task of the
    user's own module needs that module importable, as when training: PYTHONPATH)."""
    cfg = OmegaConf.load(run_config_path(run_dir))
    return build_component(cfg.task, "task")


def evaluate_run(
    run_dir: str | Path, contexts: torch.Tensor, seed: int = 0, task=None
) -> list[dict]:
    """Run the saved policy mean of ``run_dir`` on ``contexts (E, C)``; one dict per context
    (``task``: the run's task if already built, see :func:`gpreps.config.load_run_task`)."""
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
