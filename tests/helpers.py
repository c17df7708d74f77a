"""What several test modules share: the shipped config composed and the initial policy's
episodes.

- :func:`compose_config`: ``conf/config.yaml`` (:data:`gpreps.config.CONF_DIR`) composed with
  overrides, as gpreps-train composes it (no run directory, no job);
- :func:`episodes` (real episodes one at a time, as the Trainer runs them) and :func:`rollouts`
  (one batch through ``task.simulate``): the task's initial policy on drawn contexts, all
  randomness from one generator seeded with ``seed``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from gpreps.config import CONF_DIR
from gpreps.data import Episode

CONF = Path(CONF_DIR)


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
