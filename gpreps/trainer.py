"""The Trainer: the paper's Table 1 loop, with crash-safe storage and resume.

One iteration::

    for each new real episode i:   s ~ mu(s), omega ~ pi(omega|s), tau = task.execute(s, omega)
                                   -> EpisodeStore (on disk before the next one starts)
    samples = source.draw(episodes, policy, task)         # real, re-scored, or model rollouts
    stats   = learner.update(policy, samples...)          # REPS, C-CMA-ES, CrKR or PILCO
    evaluate the policy mean on task.eval_contexts(); log; checkpoint (atomic)

Randomness is derived from ``(seed, purpose, index)`` (``derive_generator``), never from a
running RNG, so a resumed run repeats exactly what an uninterrupted run does: the episode ``i``
of a seed always uses the same generator, and update ``k`` the same one.

Run directory (``run_dir``)::

    episodes/        the EpisodeStore (one file per real episode + manifest)
    checkpoint.pt    trainer state after the last update (policy, learner, source, metrics)
    policy.pt        the current upper-level policy (torch.load(..., weights_only=True))
    metrics.csv      one row per policy update
    tb/              TensorBoard events (scalars grouped eval/ update/ model/ time/ train/, the
                     task's figure of the policy every ``figure_every`` updates)
    final.png        the task's figure of the final policy

Progress (``progress=True``): ``gpreps: run dir <path>`` on stdout when the run starts; on
stderr a tqdm bar where stderr is a terminal (or a notebook), else (Slurm, joblib, CI logs) one
plain line every ``progress_every_episodes`` real episodes or ``progress_every_s`` seconds,
``[job <progress_label>] 120/1000 episodes, reward -0.31, eval error 0.42, 2.1 min``.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import importlib
import io
import logging
import math
import operator
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from gpreps.data import (
    Episode,
    EpisodeStore,
    atomic_torch_save,
    atomic_write,
    safe_torch_load,
    set_aside,
    tensor_difference,
)
from gpreps.errors import ConfigError, ShapeError, StoreError, check_positive
from gpreps.interfaces import LOGGER_METHODS, Learner, Logger, SampleSource
from gpreps.loggers import NullLogger
from gpreps.tasks.base import Task

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "gpreps-checkpoint-v1"
POLICY_FORMAT = "gpreps-policy-v1"


def derive_seed(seed: int, purpose: str, index: int = 0) -> int:
    """A 63-bit seed from ``(seed, purpose, index)``, stable across runs and platforms."""
    h = hashlib.sha256(f"{int(seed)}/{purpose}/{int(index)}".encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def derive_generator(seed: int, purpose: str, index: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(derive_seed(seed, purpose, index))


def _count(key: str, value, allow_zero: bool = False) -> int:
    """``value`` as an int (a bool or a non-integer is refused), checked > 0 (>= 0)."""
    if isinstance(value, bool):
        raise ConfigError(f"{key}={value!r} must be an integer")
    try:
        value = operator.index(value)
    except TypeError:
        raise ConfigError(f"{key}={value!r} must be an integer") from None
    check_positive(key, value, allow_zero=allow_zero)
    return value


def check_trainer_arguments(
    *,
    max_episodes,
    initial_episodes,
    episodes_per_update,
    model_updates,
    eval_every,
    progress_every_episodes,
    progress_every_s,
    figure_every,
    source: SampleSource | None = None,
    keys: Mapping[str, str] | None = None,
) -> None:
    """Raise ConfigError unless the :class:`Trainer`'s arguments of the same names are valid:
    the counts integers >= 1 (``figure_every`` >= 0), ``progress_every_s`` a number > 0,
    ``initial_episodes <= max_episodes``, and ``model_updates > 1`` only with a ``source``
    that can resample (when one is given).

    Each message names a value by ``keys[argument]`` where given (gpreps-train passes the
    config keys the user sets, :func:`gpreps.config.check_schedule`), else by the Trainer's
    argument name. The Trainer checks its arguments with this function, so the rules are
    written once.
    """
    keys = dict(keys or {})

    def name(argument: str) -> str:
        return keys.get(argument, argument)

    counts = {
        "initial_episodes": initial_episodes,
        "episodes_per_update": episodes_per_update,
        "max_episodes": max_episodes,
        "model_updates": model_updates,
        "eval_every": eval_every,
        "progress_every_episodes": progress_every_episodes,
    }
    for argument, value in counts.items():
        _count(name(argument), value)
    _count(name("figure_every"), figure_every, allow_zero=True)
    every_s = progress_every_s
    if isinstance(every_s, bool) or not isinstance(every_s, (int, float)):
        raise ConfigError(f"{name('progress_every_s')}={every_s!r} must be a number")
    check_positive(name("progress_every_s"), every_s)
    if initial_episodes > max_episodes:
        raise ConfigError(
            f"{name('initial_episodes')}={initial_episodes} exceeds the budget "
            f"{name('max_episodes')}={max_episodes}"
        )
    if model_updates > 1 and source is not None and not getattr(source, "can_resample", False):
        raise ConfigError(
            f"{name('model_updates')}={model_updates} needs a sample source with a learned "
            f"model (ModelRollouts, GPDirect), not {type(source).__name__}: without one, "
            "more updates per draw would reuse the same samples"
        )


def check_task_before_episodes(task: Task) -> None:
    """Refuse a task that breaks a promise checkable for free, before the first episode: its
    ``eval_contexts()`` (float64 ``(E, C)``, E >= 1, finite, inside the box) and each of its
    ``eval_sets()``. Free means no simulator call, no robot time and no random number: the
    run's generators are derived from its seed alone, so a run with the check repeats one
    without it. Raises ShapeError (the shape) or ConfigError (the rest), naming the method and
    the promise; the rest of the contract is :func:`gpreps.testing.check_task`'s."""
    sets = [("eval_contexts()", task.eval_contexts())]
    sets += [(f"eval_sets()[{k!r}]", v) for k, v in task.eval_sets().items()]
    C = task.context_dim
    for what, c in sets:
        where = f"{type(task).__name__}.{what}"
        if not torch.is_tensor(c) or c.ndim != 2 or c.shape[1] != C or len(c) < 1:
            shape = tuple(c.shape) if torch.is_tensor(c) else type(c).__name__
            raise ShapeError(
                f"{where} gave {shape}, expected float64 (E, {C}) with E >= 1, one column "
                f"per context {task.context_names} (the task contract: Contexts)"
            )
        if c.dtype != torch.float64:
            raise ConfigError(
                f"{where} gave {c.dtype} contexts, expected torch.float64 (the task contract: "
                "Contexts)"
            )
        bad = ~torch.isfinite(c).all(-1)
        if C:
            bad |= ((c < task.context_low) | (c > task.context_high)).any(-1)
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            box = ", ".join(
                f"{n} in [{lo:g}, {hi:g}]"
                for n, lo, hi in zip(
                    task.context_names, task.context_low.tolist(), task.context_high.tolist()
                )
            )
            raise ConfigError(
                f"{where} has {int(bad.sum())} of {len(c)} contexts outside the context box "
                f"({box}), e.g. row {i}: {c[i].tolist()} (the task contract: Contexts, the "
                "evaluation contexts lie inside the box)"
            )


def failure_reason(outcome: Mapping[str, torch.Tensor], reward: float | None) -> str:
    """Why an episode is a failed one ("" if it is not): the first outcome field with
    non-finite entries (how many, the first one's index and value), else a non-finite
    reward."""
    for k, v in outcome.items():
        bad = ~torch.isfinite(v) if (v.is_floating_point() or v.is_complex()) else None
        if bad is not None and bool(bad.any()):
            i = tuple(int(j) for j in bad.nonzero()[0])
            return (
                f"outcome field {k!r} has {int(bad.sum())} non-finite entries (of {v.numel()}), "
                f"the first at {i}: {float(v[i])!r}"
            )
    if reward is not None and not math.isfinite(reward):
        return f"the reward is {reward!r} (the outcome is finite)"
    return ""


# -- policies on disk ----------------------------------------------------------------------
#: modules that moved, for policy files written before (the class path is stored in the file)
MOVED_MODULES = {"gpreps.crkr": "gpreps.learners.crkr"}


def policy_to_dict(policy) -> dict[str, Any]:
    cls = type(policy)
    return {
        "format": POLICY_FORMAT,
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "state": policy.state_dict(),
    }


def policy_from_dict(d: Any, source: str = "<dict>"):
    """Rebuild a policy saved by :func:`policy_to_dict` (only gpreps classes are accepted)."""
    if not isinstance(d, dict) or d.get("format") != POLICY_FORMAT:
        raise StoreError(f"{source} is not a gpreps policy (format tag missing or foreign)")
    module, _, name = str(d["class"]).rpartition(".")
    if not module.startswith("gpreps."):
        raise StoreError(f"{source} names policy class {d['class']!r} outside gpreps")
    module = MOVED_MODULES.get(module, module)  # files written before a module moved
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise StoreError(f"{source} names policy class {d['class']!r}, which gpreps lacks") from e
    return cls.from_state_dict(d["state"])


def load_policy(path: str | Path):
    """Load ``policy.pt`` (or a checkpoint) written by the Trainer, without executing code."""
    d = safe_torch_load(Path(path), "policy file")
    if isinstance(d, dict) and d.get("format") == CHECKPOINT_FORMAT:
        d = d["policy"]
    return policy_from_dict(d, str(path))


def _in_notebook() -> bool:
    """Whether this runs in a Jupyter kernel (where tqdm.auto draws a widget)."""
    ipython = sys.modules.get("IPython")
    if ipython is None:
        return False
    try:
        shell = ipython.get_ipython()
    except Exception:  # noqa: BLE001 - an odd IPython: no notebook
        return False
    return shell is not None and hasattr(shell, "kernel")


def _interactive(stream) -> bool:
    """A terminal (or a notebook) redraws a progress bar in place; a log file does not."""
    try:
        if stream.isatty():
            return True
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False
    return _in_notebook()


class Progress:
    """Progress over real episodes: a tqdm bar where ``stream`` (default: ``sys.stderr``) is a
    terminal, else one plain line (no carriage returns) every ``every_episodes`` real episodes
    or ``every_s`` seconds since the previous line, whichever comes first, each starting with
    ``[job <label>]`` (``gpreps:`` without a label); nothing when ``enabled`` is False.

    A run of E episodes lasting T seconds writes at most about ``E / every_episodes + T /
    every_s + 2`` lines (the start, the checks at each episode, the heartbeat lines of long
    updates (:meth:`working`), the end).
    """

    def __init__(
        self,
        total: int,
        done: int,
        *,
        label: str = "",
        every_episodes: int = 50,
        every_s: float = 60.0,
        elapsed=None,
        enabled: bool = True,
        stream=None,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.total, self.done = int(total), int(done)
        self.label = str(label)
        self.every_episodes, self.every_s = int(every_episodes), float(every_s)
        start = time.perf_counter()
        self.elapsed = elapsed if elapsed is not None else (lambda: time.perf_counter() - start)
        self.prefix = f"[job {self.label}]" if self.label else "gpreps:"
        self.bar = None
        self.mode = "off"
        if enabled:
            self.mode = "bar" if _interactive(self.stream) else "lines"
        if self.mode == "bar":
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=self.total,
                initial=self.done,
                desc=f"{self.prefix} real episodes" if self.label else "real episodes",
                unit="ep",
                dynamic_ncols=True,
                file=self.stream,
            )
        self._since = 0  # episodes since the last line
        self._rewards: list[float] = []
        self._last_line = self.elapsed()
        self._eval_error: float | None = None

    def _line(self, text: str) -> None:
        print(text, file=self.stream, flush=True)
        self._since, self._rewards = 0, []
        self._last_line = self.elapsed()

    def _status(self) -> str:
        parts = [f"{self.prefix} {self.done}/{self.total} episodes"]
        finite = [r for r in self._rewards if math.isfinite(r)]
        if finite:
            parts.append(f"reward {sum(finite) / len(finite):.3g}")
        if self._eval_error is not None:
            parts.append(f"eval error {self._eval_error:.3g}")
        t = self.elapsed()
        parts.append(f"{t:.0f} s" if t < 60 else f"{t / 60:.1f} min")
        return ", ".join(parts)

    def start(self, update: int = 0) -> None:
        if self.mode == "lines":
            how = f"resuming after update {update}" if update else "starting"
            self._line(f"{self._status()}, {how}")

    def episodes(self, episodes: list[Episode]) -> None:
        """Real episodes just stored."""
        if not episodes:
            return
        self.done += len(episodes)
        if self.bar is not None:
            self.bar.update(len(episodes))
            self.bar.set_postfix(reward=f"{episodes[-1].reward:.3g}")
        elif self.mode == "lines":
            self._since += len(episodes)
            self._rewards += [float(e.reward) for e in episodes]
            due = (
                self._since >= self.every_episodes
                or self.elapsed() - self._last_line >= self.every_s
            )
            if due and self.done < self.total:  # the last one: finish() says it
                self._line(self._status())

    def row(self, row: dict) -> None:
        """A metrics row (its evaluation, if any, goes into the next lines)."""
        if "eval_error" in row and math.isfinite(float(row["eval_error"])):
            self._eval_error = float(row["eval_error"])

    @contextlib.contextmanager
    def working(self, what: str):
        """Long work between episodes (an update: model fits, roll-outs, the learner's
        optimiser): in ``lines`` mode a line ``..., <what> running for N s`` every
        ``every_s`` seconds while the block runs; with a bar, ``<what> N s`` as its postfix,
        refreshed every second. Nothing once the block has ended."""
        if self.mode == "off":
            yield
            return
        stop = threading.Event()
        start = time.perf_counter()

        def beat() -> None:
            wait = self.every_s if self.mode == "lines" else 1.0
            while not stop.wait(wait):
                t = time.perf_counter() - start
                if self.mode == "lines":
                    took = f"{t:.0f} s" if t < 60 else f"{t / 60:.1f} min"
                    self._line(f"{self._status()}, {what} running for {took}")
                elif self.bar is not None:
                    self.bar.set_postfix_str(f"{what} {t:.0f} s")

        thread = threading.Thread(target=beat, name="gpreps-progress", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    def finish(self) -> None:
        if self.mode == "lines":
            self._line(f"{self._status()}, done")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _close_figure(fig) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)


class Trainer:
    """Runs the loop for any (task, learner, source); see the module docstring.

    Args:
        task: the real system.
        learner: the policy update (:class:`~gpreps.interfaces.Learner`: ``ContextualREPS``,
            ``ContextualCMAES``, ``CrKR`` or ``PILCO``, :mod:`gpreps.learners`).
        source: where the update samples come from (:mod:`gpreps.sources`).
        run_dir: where everything is written (the Hydra run directory).
        seed: the root of all randomness.
        max_episodes: budget of real episodes.
        initial_episodes: real episodes before the first update (the paper's random start).
        episodes_per_update: real episodes between updates (the paper's N).
        eval_every: evaluate the policy mean every this many updates (and at the end).
        logger: where scalars and figures go (:class:`~gpreps.interfaces.Logger`, e.g. the
            ``TensorBoardLogger``); None: the ``NullLogger``.
        progress: progress output (see the module docstring); False: none at all.
        progress_label: which job this is, at the start of each progress line (e.g. Hydra's
            job number and override dirname in a sweep); "" for none.
        progress_every_episodes: without a terminal, a progress line every this many real
            episodes ...
        progress_every_s: ... or every this many seconds, whichever comes first.
        figure_every: log the task's figure of the policy every this many updates (and of
            the initial policy); 0: only the final one (``final.png``, tag ``final_policy``).
        model_updates: policy updates per draw of the sample source (``algorithm.model_updates``):
            after the first, each further one scores new samples of the updated policy through
            the same fitted model (:meth:`SampleSource.resample`), so the policy moves further
            per real episode; 1 is the paper's one update per draw.
    """

    def __init__(
        self,
        task: Task,
        learner: Learner,
        source: SampleSource,
        run_dir: str | Path = ".",
        seed: int = 0,
        max_episodes: int = 200,
        initial_episodes: int = 10,
        episodes_per_update: int = 10,
        eval_every: int = 1,
        logger: Logger | None = None,
        progress: bool = True,
        progress_label: str = "",
        progress_every_episodes: int = 50,
        progress_every_s: float = 60.0,
        figure_every: int = 10,
        model_updates: int = 1,
    ) -> None:
        check_trainer_arguments(
            max_episodes=max_episodes,
            initial_episodes=initial_episodes,
            episodes_per_update=episodes_per_update,
            model_updates=model_updates,
            eval_every=eval_every,
            progress_every_episodes=progress_every_episodes,
            progress_every_s=progress_every_s,
            figure_every=figure_every,
            source=source,
        )
        self.task, self.learner, self.source = task, learner, source
        self.run_dir = Path(run_dir)
        self.seed = int(seed)
        self.max_episodes = int(max_episodes)
        self.initial_episodes = int(initial_episodes)
        self.episodes_per_update = int(episodes_per_update)
        self.eval_every = int(eval_every)
        self.logger = logger if logger is not None else NullLogger()
        if not isinstance(self.logger, Logger):  # before the run, not at its end
            missing = [m for m in LOGGER_METHODS if not callable(getattr(self.logger, m, None))]
            raise ConfigError(
                f"logger {type(self.logger).__name__} lacks {missing} of the Logger protocol "
                "(gpreps.interfaces.Logger: subclass it for the no-op defaults)"
            )
        self.progress = progress
        self.progress_label = str(progress_label)
        self.progress_every_episodes = int(progress_every_episodes)
        self.progress_every_s = float(progress_every_s)
        self.figure_every = int(figure_every)
        self.model_updates = int(model_updates)

        self.policy = learner.init_policy(task.initial_policy())
        if (self.policy.context_dim, self.policy.omega_dim) != (task.context_dim, task.omega_dim):
            raise ConfigError(
                f"policy dimensions (context {self.policy.context_dim}, omega "
                f"{self.policy.omega_dim}) do not match task {type(task).__name__} "
                f"(context {task.context_dim}, omega {task.omega_dim})"
            )
        source.check(task)  # e.g. the forward-model nodes against the task's, before any episode
        if getattr(learner, "per_context", False) and getattr(source, "omegas_per_context", 1) < 2:
            raise ConfigError(
                "algorithm.learner.features=per_context needs several omegas per context: "
                f"algorithm.source.omegas_per_context >= 2 ({type(source).__name__} has "
                f"{getattr(source, 'omegas_per_context', 'no such setting')})"
            )
        check_task_before_episodes(task)  # what is free to check: no episode, no random number
        self.iteration = 0
        self.metrics: list[dict[str, float]] = []
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.store = EpisodeStore(self.run_dir / "episodes")
        self._batch_checked = False  # batch_execution's promise, on the run's first batch
        self._resume()
        # wall_s: seconds of work on this run so far, carried over a resume
        done = float(self.metrics[-1].get("wall_s", 0.0)) if self.metrics else 0.0
        self._wall_start = time.perf_counter() - done

    # -- persistence -----------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def _resume(self) -> None:
        for tmp in self.run_dir.glob(".*.tmp-*"):
            set_aside(tmp, self.run_dir / "quarantine", "half-written temporary file")
        path = self.checkpoint_path
        if not path.exists():
            if len(self.store) > self.initial_episodes:
                raise StoreError(
                    f"{self.run_dir} holds {len(self.store)} episodes but no {path.name}; "
                    "refusing to start from scratch over recorded data"
                )
            return
        state = safe_torch_load(path, "checkpoint")
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise StoreError(f"{path} is not a gpreps checkpoint (format tag missing or foreign)")
        if int(state["seed"]) != self.seed:
            raise ConfigError(
                f"seed={self.seed} differs from the seed {state['seed']} of the run in "
                f"{self.run_dir}; resume with the same seed or use a new run directory"
            )
        if int(state["episodes"]) > len(self.store):
            raise StoreError(
                f"{path} was written after {state['episodes']} episodes but the store holds "
                f"only {len(self.store)}"
            )
        self.policy = policy_from_dict(state["policy"], str(path))
        self.learner.load_state_dict(state["learner"])
        self.source.load_state_dict(state["source"])
        self.iteration = int(state["iteration"])
        self.metrics = [dict(r) for r in state["metrics"]]
        self.logger.set_purge_step(int(state["episodes"]) + 1)
        log.info(
            "resumed %s at update %d with %d stored episodes",
            self.run_dir,
            self.iteration,
            len(self.store),
        )

    def _checkpoint(self, episodes: int) -> None:
        state = {
            "format": CHECKPOINT_FORMAT,
            "seed": self.seed,
            "iteration": self.iteration,
            "episodes": episodes,
            "policy": policy_to_dict(self.policy),
            "learner": self.learner.state_dict(),
            "source": self.source.state_dict(),
            "metrics": self.metrics,
        }
        atomic_torch_save(state, self.checkpoint_path)
        atomic_torch_save(policy_to_dict(self.policy), self.run_dir / "policy.pt")
        self._write_metrics_csv()

    #: metrics.csv's first columns, in this order, wherever some row has them (row 0 has no
    #: train_reward: no episode yet; its cell is empty)
    CSV_LEAD = ("update", "episode", "experience_s", "train_reward", "failed_episodes")

    def _write_metrics_csv(self) -> None:
        if not self.metrics:
            return
        keys = [k for k in self.CSV_LEAD if any(k in row for row in self.metrics)]
        for row in self.metrics:
            keys += [k for k in row if k not in keys]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(self.metrics)
        atomic_write(self.run_dir / "metrics.csv", lambda f: f.write(buf.getvalue().encode()))

    # -- the loop --------------------------------------------------------------------------
    def episodes_after(self, iteration: int) -> int:
        """Real episodes stored when update ``iteration`` (1-based) runs."""
        n = self.initial_episodes + (iteration - 1) * self.episodes_per_update
        return min(n, self.max_episodes)

    def _draw(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Generator]:
        """Context and omega of real episode ``index`` (randomness from seed and index)."""
        gen = derive_generator(self.seed, "episode", index)
        context = self.task.sample_contexts(1, gen)[0]
        with torch.no_grad():
            omega = self.policy.sample(context[None], gen)[0].to(torch.float64)
        return context, omega, gen

    def _store(self, index, context, omega, outcome, duration) -> Episode:
        failure = failure_reason(outcome, None)
        if not failure:
            c = context.to(next(iter(outcome.values())).dtype)
            reward = float(self.task.reward(outcome, c))
            error = float(self.task.error(outcome, c))
            flags = {k: float(v) for k, v in self.task.flags(outcome, c).items()}
            failure = failure_reason(outcome, reward)
        else:
            reward, error, flags = float("nan"), float("nan"), {}
        if failure:
            log.warning(
                "episode %d (context %s) failed: %s; stored as failed, never learned from",
                index,
                [round(float(x), 6) for x in context.reshape(-1)],
                failure,
            )
        ep = Episode(
            index, context, omega, reward, outcome, error, flags, bool(failure), duration, failure
        )
        self.store.append(ep)
        return ep

    def collect(self, indices: range) -> list[Episode]:
        """Run and store the real episodes ``indices``, each on disk before the next starts.

        A task with ``batch_execution`` (a simulator) runs them as one batch (with
        ``item_generators`` each episode on its own generator, else on the first episode's),
        then stores them one by one; a physical system runs one at a time.
        """
        if not getattr(self.task, "batch_execution", False) or len(indices) < 2:
            out = []
            for i in indices:
                context, omega, gen = self._draw(i)
                outcome, duration = self.task.execute(context, omega, gen)
                out.append(self._store(i, context, omega, outcome, duration))
            return out
        draws = [self._draw(i) for i in indices]
        contexts = torch.stack([d[0] for d in draws])
        omegas = torch.stack([d[1] for d in draws])
        gens = [d[2] for d in draws]
        per_item = getattr(self.task, "item_generators", False)
        check = None  # the last episode's generator as the batch finds it, for the check
        if not self._batch_checked:
            check = torch.Generator().set_state(gens[-1].get_state()) if per_item else gens[-1]
        outcome = self.task.simulate(contexts, omegas, gens if per_item else gens[0])
        if check is not None:
            self._check_batch(contexts[-1], omegas[-1], check, outcome)
        return [
            self._store(
                i,
                contexts[k],
                omegas[k],
                {f: v[k] for f, v in outcome.items()},
                self.task.episode_duration,
            )
            for k, i in enumerate(indices)
        ]

    def _check_batch(self, context, omega, gen, outcome: Mapping) -> None:
        """``batch_execution``'s promise, checked on the run's first batch before any of it is
        stored: its last episode run alone (``execute``, on that episode's own generator as the
        batch found it) gives the batch's outcome for it. One more simulated episode
        per run; a broken promise is a ConfigError naming the field, and nothing is stored."""
        one, _ = self.task.execute(context, omega, gen)
        name = type(self.task).__name__
        for field, v in outcome.items():
            alone = one.get(field)
            detail = (
                "missing from execute's outcome"
                if alone is None
                else tensor_difference(alone, v[-1])
            )
            if detail is None:
                continue
            raise ConfigError(
                f"{name}.batch_execution is True, but its batch differs from its items: "
                f"outcome field {field!r} of the first batch's last episode run alone: {detail} "
                "(the task contract: batch_execution). Nothing of this batch was stored; make "
                "simulate's batch equal its items, or set batch_execution = False"
            )
        self._batch_checked = True

    def evaluate(self) -> dict[str, float]:
        """The policy mean on the task's fixed evaluation contexts (simulator, fixed noise),
        and on each of its named :meth:`~gpreps.tasks.base.Task.eval_sets` (``eval_<name>_*``:
        error, max error, flag rates)."""
        out = self._evaluate_on(
            self.task.eval_contexts(), "eval_", derive_generator(self.seed, "eval"), scores=True
        )
        for name, extra in self.task.eval_sets().items():  # beside the grid, one noise seed
            generator = derive_generator(self.seed, "eval", 1)
            out.update(self._evaluate_on(extra, f"eval_{name}_", generator))
        return out

    def _evaluate_on(self, contexts, prefix: str, generator, scores: bool = False) -> dict:
        """``<prefix>error``, ``<prefix>error_max`` and ``<prefix><flag>_rate`` of the policy
        mean on ``contexts``; ``scores``: also ``<prefix>reward`` and the task's metrics
        (``<prefix><metric>``, their nan-mean)."""
        with torch.no_grad():
            omegas = self.policy.mean(contexts).to(torch.float64)
        outcome = self.task.simulate(contexts, omegas, generator)
        error = self.task.error(outcome, contexts)
        out = {}
        if scores:
            out[f"{prefix}reward"] = float(self.task.reward(outcome, contexts).mean())
        out[f"{prefix}error"] = float(error.mean())
        out[f"{prefix}error_max"] = float(error.max())
        for k, v in self.task.flags(outcome, contexts).items():
            out[f"{prefix}{k}_rate"] = float(v.float().mean())
        if scores:
            for k, v in self.task.metrics(outcome, contexts).items():
                out[f"{prefix}{k}"] = float(v.float().nanmean())
        return out

    def _row(self, episodes: int, stats: dict[str, float], evaluation: dict[str, float]) -> dict:
        done = self.store.episodes[:episodes]
        usable = [e for e in done if not e.failed]
        recent = [e.reward for e in usable[-self.episodes_per_update :]]
        row: dict[str, float] = {
            "update": self.iteration,
            "episode": episodes,
            "experience_s": sum(e.duration for e in done),
        }
        if recent:  # none before the first episode: no made-up value
            row["train_reward"] = sum(recent) / len(recent)
        row["failed_episodes"] = sum(e.failed for e in done)
        row.update(evaluation)
        row.update(stats)
        ent = self.policy.entropy(self.task.eval_contexts())
        row["entropy"] = float(ent.mean())
        row["wall_s"] = time.perf_counter() - self._wall_start
        return row

    def run(self) -> dict[str, float]:
        """Run until ``max_episodes`` real episodes are stored and used; return the last row."""
        if self.progress:
            print(f"gpreps: run dir {self.run_dir.absolute()}", flush=True)
        progress = Progress(
            self.max_episodes,
            len(self.store),
            label=self.progress_label,
            every_episodes=self.progress_every_episodes,
            every_s=self.progress_every_s,
            elapsed=lambda: time.perf_counter() - self._wall_start,
            enabled=self.progress,
        )
        success = False
        try:
            if self.metrics:
                progress.row(self.metrics[-1])
            progress.start(self.iteration)
            if not self.metrics:
                row = self._row(0, {}, self.evaluate())
                self.metrics.append(row)
                self.logger.log_scalars(0, row)
                progress.row(row)
                if self.figure_every:
                    self._policy_figure(0)
            while True:
                target = self.episodes_after(self.iteration + 1)
                if self.iteration > 0 and target <= self.metrics[-1]["episode"]:
                    break  # budget used
                new = range(len(self.store), target)
                step = 1 if not getattr(self.task, "batch_execution", False) else len(new)
                for start in range(new.start, new.stop, max(step, 1)):
                    progress.episodes(self.collect(range(start, min(start + step, new.stop))))
                with progress.working(f"update {self.iteration + 1}"):
                    row = self.update(target)
                progress.row(row)
            self._final_figure()
            progress.finish()
            success = True
            return dict(self.metrics[-1])
        finally:
            progress.close()
            try:
                self.logger.end_run(success)
            finally:
                self.logger.close()

    def _figure(self, what: str = "the policy"):
        """The task's figure of the current policy (None: the task has none, or drawing it
        failed, which is a warning: a figure is for the eye, the run goes on); the global
        RNG is left as it was (a task may draw its figure's noise from it)."""
        try:
            with torch.no_grad(), torch.random.fork_rng(devices=[]):
                return self.task.figure(self.policy)
        except Exception:  # noqa: BLE001 - a figure is for the eye; training goes on
            log.warning("the task's figure of %s failed", what, exc_info=True)
            return None

    def _policy_figure(self, step: int) -> None:
        """The task's figure of the policy now, to the logger as ``policy`` (skipped for the
        NullLogger)."""
        if isinstance(self.logger, NullLogger):
            return
        fig = self._figure(f"the policy at step {step}")
        if fig is None:
            return
        try:
            self.logger.log_figure(step, "policy", fig)
        finally:
            _close_figure(fig)

    def _final_figure(self) -> None:
        """The task's figure of the final policy: TensorBoard (``final_policy``, and the last
        ``policy`` image where the last update drew none) and ``<run_dir>/final.png``. A figure
        that fails is a warning: the run's episodes, policy and metrics are already written."""
        fig = self._figure("the final policy")
        if fig is None:
            return
        try:
            fig.savefig(self.run_dir / "final.png", dpi=110)
            step = int(self.metrics[-1]["episode"])
            self.logger.log_figure(step, "final_policy", fig)
            if self.figure_every and self.iteration % self.figure_every:
                self.logger.log_figure(step, "policy", fig)
        finally:
            _close_figure(fig)

    def update(self, episodes: int) -> dict[str, float]:
        """One policy update using the first ``episodes`` stored episodes."""
        t0 = time.perf_counter()
        usable = [e for e in self.store.episodes[:episodes] if not e.failed]
        if not usable:
            raise StoreError(f"no usable (non-failed) episodes among the first {episodes}")
        gen = derive_generator(self.seed, "update", self.iteration + 1)
        samples = self.source.draw(usable, self.policy, self.task, gen)
        keep = torch.isfinite(samples.returns)
        dropped = int((~keep).sum())
        if dropped:
            log.warning("dropping %d samples with non-finite predicted returns", dropped)
        c, w, r = samples.contexts[keep], samples.omegas[keep], samples.returns[keep]
        stats = self.learner.update(self.policy, c, w, r, model=samples.model)
        info = dict(samples.info)
        for _ in range(1, self.model_updates):  # more updates on the same fitted model
            more = self.source.resample(self.policy, self.task, gen)
            keep = torch.isfinite(more.returns)
            dropped += int((~keep).sum())
            c, w, r = more.contexts[keep], more.omegas[keep], more.returns[keep]
            stats = self.learner.update(self.policy, c, w, r, model=more.model)
            for key in ("rollout_s", "reward_s", "dropped_trajectories"):
                if key in more.info:
                    info[key] = info.get(key, 0.0) + more.info[key]
        stats = {**info, **stats, "dropped_samples": float(dropped)}
        stats["update_s"] = time.perf_counter() - t0
        self.iteration += 1
        last = self.episodes_after(self.iteration + 1) <= episodes
        evaluation = self.evaluate() if (self.iteration % self.eval_every == 0 or last) else {}
        row = self._row(episodes, stats, evaluation)
        self.metrics.append(row)
        # Log before the checkpoint: on resume, events after the checkpoint are purged.
        self.logger.log_scalars(episodes, row)
        if self.figure_every and self.iteration % self.figure_every == 0:
            self._policy_figure(episodes)
        self._checkpoint(episodes)
        log.debug("update %d after %d episodes: %s", self.iteration, episodes, row)
        return row
