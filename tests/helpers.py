"""What several test modules share: the shipped config composed, the initial policy's episodes,
and gpreps-train run in the test process.

- :func:`compose_config`: ``conf/config.yaml`` (:data:`gpreps.config.CONF_DIR`) composed with
  overrides, as gpreps-train composes it (no run directory, no job);
- :func:`episodes` (real episodes one at a time, as the Trainer runs them) and :func:`rollouts`
  (one batch through ``task.simulate``): the task's initial policy on drawn contexts, all
  randomness from one generator seeded with ``seed``;
- :func:`train_in_process`: ``gpreps-train ARGS`` as :func:`gpreps.cli.train` runs it, in this
  process, with what the process keeps of a run (Hydra's logging, the torch thread count, the
  working directory, ``sys.argv``) restored after, for the tests of a command line's errors and
  the runs that tests only read or resume; the tests of what only a real process shows (the
  console scripts, a sweep, kills, an exit status) run it as one.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import subprocess
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from gpreps.config import CONF_DIR
from gpreps.data import Episode

CONF = Path(CONF_DIR)


#: the short pendulum whose contract report the test session shares (tests/conftest.py's
#: ``short_pendulum_contract``): ``(task, overrides, check_task's arguments)``
SHORT_PENDULUM = ("pendulum", ["task.duration=0.5"], {"samples": 8})


def compose_config(overrides=(), **kwargs):
    """``conf/config.yaml`` composed with ``overrides``; ``kwargs`` go to Hydra's ``compose``
    (``return_hydra_config=True``, ...)."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), **kwargs)


def episodes(task, n: int, seed: int = 0, dtype: torch.dtype | None = None) -> list[Episode]:
    """``n`` real episodes of ``task``'s initial policy, one at a time: for each, a context from
    ``task.sample_contexts``, an omega from the policy (cast to ``dtype`` if given), then
    ``task.execute``; the reward is the task's on the outcome."""
    g = torch.Generator().manual_seed(seed)
    policy, out = task.initial_policy(), []
    for i in range(n):
        c = task.sample_contexts(1, g)[0]
        w = policy.sample(c[None], g)[0]
        if dtype is not None:
            w = w.to(dtype)
        o, _ = task.execute(c, w, g)
        out.append(Episode(i, c, w, float(task.reward(o, c)), o))
    return out


def rollouts(task, n: int, seed: int = 0, contexts=None, simulator_noise: bool = True):
    """``(contexts (n, C), omegas (n, W), outcome)``: ``task``'s initial policy on ``n`` contexts
    (drawn by ``task.sample_contexts`` unless given) in one batch, simulated in one call;
    ``simulator_noise=False`` calls ``task.simulate`` without the generator."""
    g = torch.Generator().manual_seed(seed)
    if contexts is None:
        contexts = task.sample_contexts(n, g)
    omegas = task.initial_policy().sample(contexts, g)
    outcome = task.simulate(contexts, omegas, g if simulator_noise else None)
    return contexts, omegas, outcome


def train_in_process(capsys, *args: str, cwd: str | Path | None = None):
    """``gpreps-train ARGS`` (:func:`gpreps.cli.train`) in this process, in ``cwd`` if given:
    a :class:`subprocess.CompletedProcess` with its exit status (that of its ``SystemExit``, 0
    if it returns) and what it printed (read through ``capsys``, which is emptied first; with
    ``capsys=None``, as in a module-scoped fixture, through ``sys.stdout`` and ``sys.stderr``
    redirected for the call)."""
    if capsys is None:
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            done = _train_in_process(args, cwd)
        return subprocess.CompletedProcess(
            done.args, done.returncode, out.getvalue(), err.getvalue()
        )
    capsys.readouterr()
    done = _train_in_process(args, cwd)
    out = capsys.readouterr()
    return subprocess.CompletedProcess(done.args, done.returncode, out.out, out.err)


def _train_in_process(args, cwd) -> subprocess.CompletedProcess:
    """:func:`train_in_process` without reading what it printed."""
    from gpreps import cli

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    argv, old_cwd, threads = list(sys.argv), os.getcwd(), torch.get_num_threads()
    sys.argv = ["gpreps-train", *args]
    try:
        if cwd is not None:
            os.chdir(cwd)
        cli.train()
        code = 0
    except SystemExit as e:  # as the interpreter ends on one
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
            code = 1
    finally:
        sys.argv = argv
        os.chdir(old_cwd)
        torch.set_num_threads(threads)
        for h in root.handlers:  # the handlers Hydra's job logging made (cli.log, stdout)
            if h not in handlers:
                h.close()
        root.handlers[:] = handlers
        root.setLevel(level)
    return subprocess.CompletedProcess(["gpreps-train", *args], code)
