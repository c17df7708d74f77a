"""Benchmark of the training objective: our sparse-GP evidence vs GPyTorch's, value + gradient.

Run as::

    python -m gpreps.bench.evidence --num-train 2000 --inducing 100 --input-dim 12 \\
        --output-dim 8 --repeats 7 [--approximation vfe] [--shared-kernel] [--json]

Workload: the GPyTorch model :meth:`SparseGP.fit` builds (standardised random data
``X: (N, d)``, ``Y = sin(2 X W) + noise: (N, D)``, k-means pseudo inputs), in training mode.

* ours: :class:`~gpreps.models.gp.SparseGPMarginalLogLikelihood` (what ``fit`` maximises);
* GPyTorch: ``ExactMarginalLogLikelihood(likelihood, model)(model(x), y)`` of the same model.

Each timed call is the summed evidence and ``torch.autograd.grad`` of it with respect to every
parameter (one Adam step's work); ``*_forward_s`` is the value alone under ``no_grad``. The two
are run alternately, ``--repeats`` times after one warm-up each, on ``--threads`` intra-op
threads (default 1, as ``fit``); the result holds the medians, their ratio and the largest
relative difference of the values and gradients (the objectives agree to round-off).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence

import gpytorch
import torch

from gpreps.models.gp import SparseGP, SparseGPMarginalLogLikelihood
from gpreps.models.gp.model import _init_inducing, _standardisation
from gpreps.runtime import torch_threads

__all__ = ["build_model", "main", "run_benchmark"]


def build_model(
    num_train: int,
    inducing: int,
    input_dim: int,
    output_dim: int,
    *,
    approximation: str = "fitc",
    shared_kernel: bool = False,
    seed: int = 0,
):
    """The GPyTorch model ``SparseGP.fit`` would train on random data (training mode)."""
    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(num_train, input_dim, generator=gen, dtype=torch.float64)
    W = torch.randn(input_dim, output_dim, generator=gen, dtype=torch.float64)
    Y = torch.sin(2.0 * X @ W / math.sqrt(input_dim))
    Y = Y + 0.05 * torch.randn(num_train, output_dim, generator=gen, dtype=torch.float64)
    gp = SparseGP(
        num_inducing=inducing, approximation=approximation, shared_kernel=shared_kernel, seed=seed
    )
    (xs, xc), (ys, yc) = _standardisation(X, True), _standardisation(Y, True)
    Xs, Ys = (X - xs) / xc, (Y - ys) / yc
    return gp._build_model(Xs, Ys, _init_inducing(Xs, inducing, seed), gp.jitter).train()


def run_benchmark(
    num_train: int = 2000,
    inducing: int = 100,
    input_dim: int = 12,
    output_dim: int = 8,
    *,
    approximation: str = "fitc",
    shared_kernel: bool = False,
    repeats: int = 7,
    threads: int | None = 1,
    seed: int = 0,
) -> dict[str, object]:
    """Time both objectives (value + gradient, and value only); see the module docstring."""
    with torch_threads(threads):
        model = build_model(
            num_train,
            inducing,
            input_dim,
            output_dim,
            approximation=approximation,
            shared_kernel=shared_kernel,
            seed=seed,
        )
        params = [p for p in model.parameters() if p.requires_grad]
        x, y = model.train_inputs[0], model.train_targets
        ours = SparseGPMarginalLogLikelihood(model.likelihood, model)
        theirs = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        calls: dict[str, Callable[[], torch.Tensor]] = {
            "ours": lambda: ours(x[0], y).sum(),
            "gpytorch": lambda: theirs(model(x), y).sum(),
        }

        def with_grad(name: str):
            value = calls[name]()
            return value.detach(), torch.autograd.grad(value, params)

        def forward(name: str) -> torch.Tensor:
            with torch.no_grad():
                return calls[name]()

        (v_ours, g_ours), (v_ref, g_ref) = with_grad("ours"), with_grad("gpytorch")
        times: dict[str, list[float]] = {}
        for label, fn in (("", with_grad), ("_forward", forward)):
            for name in calls:  # warm-up
                fn(name)
            for _ in range(repeats):
                for name in calls:
                    t0 = time.perf_counter()
                    fn(name)
                    times.setdefault(f"{name}{label}_s", []).append(time.perf_counter() - t0)
    med = {key: statistics.median(ts) for key, ts in times.items()}
    return {
        "num_train": num_train,
        "inducing": inducing,
        "input_dim": input_dim,
        "output_dim": output_dim,
        "approximation": approximation,
        "shared_kernel": shared_kernel,
        "repeats": repeats,
        "threads": threads if threads is not None else torch.get_num_threads(),
        **med,
        "speedup": med["gpytorch_s"] / med["ours_s"],
        "speedup_forward": med["gpytorch_forward_s"] / med["ours_forward_s"],
        "max_rel_diff_value": float((v_ours - v_ref).abs() / v_ref.abs()),
        "max_rel_diff_grad": max(
            float((a - b).abs().max() / b.abs().max().clamp(min=1e-300))
            for a, b in zip(g_ours, g_ref, strict=True)
        ),
        "torch": torch.__version__,
        "gpytorch": gpytorch.__version__,
    }


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gpreps.bench.evidence", description=__doc__)
    p.add_argument("--num-train", type=int, default=2000, help="N")
    p.add_argument("--inducing", type=int, default=100, help="m")
    p.add_argument("--input-dim", type=int, default=12, help="d")
    p.add_argument("--output-dim", type=int, default=8, help="D")
    p.add_argument("--approximation", choices=("fitc", "vfe"), default="fitc")
    p.add_argument("--shared-kernel", action="store_true")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=1, help="intra-op threads (0: leave torch's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="one JSON line instead of key: value")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, object]:
    """CLI entry point: parse ``argv``, run, print the result; returns the result dict."""
    a = _parser().parse_args(argv)
    result = run_benchmark(
        a.num_train,
        a.inducing,
        a.input_dim,
        a.output_dim,
        approximation=a.approximation,
        shared_kernel=a.shared_kernel,
        repeats=a.repeats,
        threads=a.threads or None,
        seed=a.seed,
    )
    if a.json:
        sys.stdout.write(json.dumps(result) + "\n")
    else:
        for key, value in result.items():
            sys.stdout.write(f"{key}: {value}\n")
    return result


if __name__ == "__main__":
    main()
