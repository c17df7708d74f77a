"""Benchmark of the upper-level learners on bolero-style contextual problems.

Run as::

    python -m gpreps.bench.contextual --problem sphere --dim 10 --context-dim 2 \\
        --samples 50 --epsilon 1 --seeds 5 --evaluations 3000 --at 500 1000 2000 3000 \\
        [--learners reps-ml reps-old_mean reps-entropy ccmaes] [--bolero PATH] [--json]

Problems (x = omega + G s, G: (W, C) ~ N(0, 1) drawn from the seed, so the optimum
omega*(s) = x* - G s is linear in the context and a linear-Gaussian policy can reach f = 0):

| problem      | f(omega, s)                                                    |
| ------------ | -------------------------------------------------------------- |
| `sphere`     | -sum_i x_i^2 (bolero's LinearContextualSphere idea)            |
| `ellipsoid`  | -sum_i 10^(6 (i - 1) / (W - 1)) x_i^2 (condition number 1e6)    |
| `rosenbrock` | -sum_i 100 (x_{i+1} - x_i^2)^2 + (1 - x_i)^2, evaluated at x + 1 |
| `rastrigin`  | -(10 W + sum_i x_i^2 - 10 cos(2 pi x_i))                        |

Protocol (as issue #9's table): contexts uniform in [-1, 1]^C; initial policy mean 0 and
covariance ``--initial-std``^2 I; each update draws ``--samples`` fresh contexts and omegas from
the current policy and updates on those only; score = mean f of the policy *mean* on 100 fixed
test contexts (the same for every seed and learner); the table shows the median over seeds of
the score after the last update with at most the given number of evaluations.

Learners: ``reps-<covariance>`` is `gpreps.learners.reps.ContextualREPS` (linear context features,
``--epsilon``) with that covariance fit (``ml`` the textbook one, ``old_mean``, ``entropy`` with
``--max-entropy-loss``); ``ccmaes`` is `gpreps.learners.ccmaes.ContextualCMAES`; ``crkr``
is `gpreps.learners.crkr.CrKR`. With ``--bolero PATH`` (a checkout of bolero,
github.com/rock-learning/bolero, whose one Cython module is built: experiments/setup_bolero.sh
makes one), ``bolero-creps`` and ``bolero-ccmaes`` run bolero's
C-REPS and C-CMA-ES on the same problems, seeds and test contexts, as a reference beside ours.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from gpreps.errors import ConfigError
from gpreps.learners.ccmaes import ContextualCMAES
from gpreps.learners.crkr import CrKR
from gpreps.learners.reps import ContextualREPS
from gpreps.policies.upper import COVARIANCE_FITS, LinearGaussianPolicy

__all__ = ["PROBLEMS", "ContextualProblem", "main", "run_learner"]

DT = torch.float64
TEST_CONTEXT_SEED = 12345
NUM_TEST_CONTEXTS = 100


def _sphere(x: Tensor) -> Tensor:
    return -(x**2).sum(-1)


def _ellipsoid(x: Tensor) -> Tensor:
    W = x.shape[-1]
    scale = 10.0 ** (6.0 * torch.arange(W, dtype=x.dtype) / max(W - 1, 1))
    return -(scale * x**2).sum(-1)


def _rosenbrock(x: Tensor) -> Tensor:
    z = x + 1.0  # optimum at x = 0
    return -(100.0 * (z[..., 1:] - z[..., :-1] ** 2) ** 2 + (1.0 - z[..., :-1]) ** 2).sum(-1)


def _rastrigin(x: Tensor) -> Tensor:
    W = x.shape[-1]
    return -(10.0 * W + (x**2 - 10.0 * torch.cos(2 * math.pi * x)).sum(-1))


PROBLEMS: dict[str, Callable[[Tensor], Tensor]] = {
    "sphere": _sphere,
    "ellipsoid": _ellipsoid,
    "rosenbrock": _rosenbrock,
    "rastrigin": _rastrigin,
}


@dataclass
class ContextualProblem:
    """f(omega, s) = base(omega + G s) for one seed.

    Attributes:
        name: a key of `PROBLEMS`.
        G: (W, C) context coupling.
    """

    name: str
    G: Tensor

    @classmethod
    def make(cls, name: str, dim: int, context_dim: int, seed: int) -> ContextualProblem:
        if name not in PROBLEMS:
            raise ConfigError(f"problem={name!r} is unknown; allowed: {sorted(PROBLEMS)}")
        gen = torch.Generator().manual_seed(int(seed))
        return cls(name, torch.randn(dim, context_dim, generator=gen, dtype=DT))

    def __call__(self, omegas: Tensor, contexts: Tensor) -> Tensor:
        """omegas (N, W), contexts (N, C) -> returns (N,)."""
        return PROBLEMS[self.name](omegas + contexts @ self.G.T)

    def optimum(self, contexts: Tensor) -> Tensor:
        """omega*(s): contexts (N, C) -> (N, W) (f = 0 there)."""
        return -contexts @ self.G.T


def evaluation_contexts(context_dim: int) -> Tensor:
    """The 100 fixed test contexts (100, C), uniform in [-1, 1]^C."""
    gen = torch.Generator().manual_seed(TEST_CONTEXT_SEED)
    return 2 * torch.rand(NUM_TEST_CONTEXTS, context_dim, generator=gen, dtype=DT) - 1


def make_learner(name: str, args: argparse.Namespace):
    """A gpreps learner by benchmark name (``reps-<covariance>``, ``ccmaes``, ``crkr``)."""
    if name.startswith("reps-"):
        cov = name[len("reps-") :]
        return ContextualREPS(
            epsilon=args.epsilon,
            features="linear",
            covariance=cov,
            max_entropy_loss=args.max_entropy_loss,
            min_variance=1e-12,
        )
    if name == "ccmaes":
        return ContextualCMAES()
    if name == "crkr":
        return CrKR()
    allowed = [f"reps-{c}" for c in COVARIANCE_FITS] + ["ccmaes", "crkr"]
    raise ConfigError(
        f"learner={name!r} is unknown; allowed: {allowed + ['bolero-creps', 'bolero-ccmaes']}"
    )


def run_learner(
    name: str, problem: ContextualProblem, seed: int, args: argparse.Namespace
) -> list[tuple[int, float]]:
    """(evaluations, score) after each update of one learner on one problem and seed."""
    W, C = problem.G.shape
    tests = evaluation_contexts(C)
    gen = torch.Generator().manual_seed(1000 + int(seed))
    if name.startswith("bolero-"):
        return _run_bolero(name, problem, seed, args, tests, gen)
    learner = make_learner(name, args)
    initial = LinearGaussianPolicy.isotropic(torch.zeros(W, dtype=DT), args.initial_std, C)
    policy = learner.init_policy(initial)
    curve, used = [], 0
    while used + args.samples <= args.evaluations:
        s = 2 * torch.rand(args.samples, C, generator=gen, dtype=DT) - 1
        om = policy.sample(s, generator=gen)
        learner.update(policy, s, om, problem(om, s))
        used += args.samples
        curve.append((used, float(problem(policy.mean(tests), tests).mean())))
    return curve


def _run_bolero(name, problem, seed, args, tests, gen) -> list[tuple[int, float]]:
    try:
        from bolero.optimizer import CCMAESOptimizer, CREPSOptimizer
    except ImportError as err:  # pragma: no cover - needs a bolero checkout
        raise ConfigError(f"{name} needs bolero importable (--bolero PATH): {err}") from None
    W, C = problem.G.shape
    common = dict(
        initial_params=np.zeros(W),
        n_samples_per_update=args.samples,  # deque of the last N samples, used by each update
        context_features="affine",  # [s, 1]: mean W [s, 1], bias last
        random_state=int(seed),
    )
    # Both accept **kwargs, so a misspelt argument would be ignored silently. C-REPS's
    # ``variance`` is a Scaling of the parameters (params = variance * N(W phi, I)), so its
    # exploration std *is* ``variance``; C-CMA-ES sets Sigma = variance * I.
    if name == "bolero-creps":
        opt = CREPSOptimizer(
            variance=args.initial_std, epsilon=args.epsilon, train_freq=args.samples, **common
        )
    else:
        opt = CCMAESOptimizer(variance=args.initial_std**2, **common)
    opt.init(W, C)
    curve = []
    for used in range(1, args.evaluations + 1):
        s = (2 * torch.rand(1, C, generator=gen, dtype=DT) - 1)[0]
        opt.set_context(s.numpy())
        params = np.empty(W)
        opt.get_next_parameters(params)
        f = problem(torch.as_tensor(params, dtype=DT)[None], s[None])
        opt.set_evaluation_feedback(f.numpy())
        if used % args.samples == 0:
            pol = opt.best_policy()
            means = torch.as_tensor(
                np.stack([pol(t.numpy(), explore=False) for t in tests]), dtype=DT
            )
            curve.append((used, float(problem(means, tests).mean())))
    return curve


def score_at(curve: Sequence[tuple[int, float]], at: int) -> float:
    """Score after the last update with at most ``at`` evaluations (nan if none)."""
    vals = [sc for used, sc in curve if used <= at]
    return vals[-1] if vals else math.nan


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m gpreps.bench.contextual", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--problem", default="sphere", choices=sorted(PROBLEMS))
    p.add_argument("--dim", type=int, default=10, help="omega dimension W")
    p.add_argument("--context-dim", type=int, default=2, help="context dimension C")
    p.add_argument("--samples", type=int, default=50, help="samples per update")
    p.add_argument("--epsilon", type=float, default=1.0, help="REPS KL bound")
    p.add_argument("--max-entropy-loss", type=float, default=1.0, help="reps-entropy, nats")
    p.add_argument("--initial-std", type=float, default=1.0)
    p.add_argument("--seeds", type=int, default=5, help="seeds 0 .. SEEDS-1")
    p.add_argument("--evaluations", type=int, default=3000)
    p.add_argument("--at", type=int, nargs="+", default=[500, 1000, 2000, 3000])
    p.add_argument(
        "--learners",
        nargs="+",
        default=[f"reps-{c}" for c in COVARIANCE_FITS] + ["ccmaes"],
    )
    p.add_argument("--bolero", default=None, help="path of a built bolero checkout")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    for key in ("dim", "context_dim", "samples", "seeds", "evaluations"):
        if getattr(args, key) < 1:
            raise SystemExit(f"--{key.replace('_', '-')}={getattr(args, key)} must be >= 1")
    if not (args.epsilon > 0 and args.initial_std > 0 and args.max_entropy_loss >= 0):
        raise SystemExit("--epsilon and --initial-std must be > 0, --max-entropy-loss >= 0")
    if args.bolero:
        sys.path.insert(0, args.bolero)
    torch.set_num_threads(1)
    rows = []
    for name in args.learners:
        scores = {at: [] for at in args.at}
        for seed in range(args.seeds):
            problem = ContextualProblem.make(args.problem, args.dim, args.context_dim, seed)
            curve = run_learner(name, problem, seed, args)
            for at in args.at:
                scores[at].append(score_at(curve, at))
        rows.append(
            {
                "learner": name,
                "median": {at: statistics.median(v) for at, v in scores.items()},
                "per_seed": scores,
            }
        )
    if args.json:
        print(json.dumps({"args": vars(args), "rows": rows}, indent=1))
        return 0
    print(
        f"# {args.problem}: W={args.dim}, C={args.context_dim}, {args.samples} samples/update, "
        f"epsilon {args.epsilon}, {args.seeds} seeds; median score of the policy mean "
        f"on {NUM_TEST_CONTEXTS} test contexts"
    )
    print("| learner | " + " | ".join(f"after {at}" for at in args.at) + " |")
    print("| --- |" + " --- |" * len(args.at))
    for row in rows:
        cells = " | ".join(f"{row['median'][at]:.3g}" for at in args.at)
        print(f"| {row['learner']} | {cells} |")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
