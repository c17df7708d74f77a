"""Benchmark of the rollout hot path: cached sparse-GP predictive vs calling GPyTorch per step.

Run as::

    python -m gpreps.bench.rollout --particles 10000 --inducing 200 --input-dim 15 \\
        --output-dim 10 --steps 20 --json [--shared-kernel] [--dtype float32] [--device cpu]

Workload: a :class:`~gpreps.models.gp.SparseGP` with ``m`` pseudo inputs is fitted
briefly (a few Adam steps) on small random data ``X: (N, d)``, ``Y = sin(X W) + noise: (N, D)``,
so both paths use the same fitted parameters. A rollout of ``T`` steps on ``P`` particles then
feeds each sampled output back as the next input: ``x_{t+1} = [y_t, x_t][..., :d]``, with the
standard normal noise ``(T, P, D)`` drawn up front.

* fast path: :func:`~gpreps.models.gp.sample_predictive` on the cache converted once to
  ``--dtype`` / ``--device``;
* naive path: ``SparseGP.gpytorch_predict`` (``likelihood(model(x))`` of the fitted GPyTorch
  model in eval mode under ``torch.no_grad()``, in the same dtype) per step, then the same
  sampling; ``--gpytorch-steps`` of them (it is slow). ``--fast-pred-var`` adds
  ``gpytorch.settings.fast_pred_var()``.

Accuracy: on every input of the naive rollout, the fast path (in ``--dtype``) is compared with
GPyTorch's float64 predictive: ``max_rel_err_mean = max |dmean| / max(|mean|, std)`` (the error
relative to the larger of the value and its predictive standard deviation, so that means
near zero do not inflate it) and ``max_rel_err_var = max |dvar| / var``.

Speed: medians over ``--repeats`` timed runs (after one warm-up run). ``matmul_gflops`` is the
median rate of ``(P, m) @ (m, m)`` float32 matmuls measured in the same process;
``fast_gflops`` counts ``D * P * (2 m d + 2 m^2 + 2 m)`` flops per step for independent kernels
(cross kernel, ``[R | alpha]`` product, quadratic form) and ``P * (2 m d + 2 m^2 + 2 m D)`` for a
shared kernel (``flops_per_step`` reports the count used).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence

import gpytorch
import torch
from torch import Tensor

from gpreps.errors import ConfigError
from gpreps.models.gp import (
    PredictiveCache,
    PredictWorkspace,
    SparseGP,
    cached_predict,
    sample_predictive,
)
from gpreps.runtime import torch_threads

__all__ = ["build_workload", "main", "run_benchmark"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_time(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Median wall time of ``fn`` over ``repeats`` runs after one warm-up run."""
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def next_input(y: Tensor, x: Tensor) -> Tensor:
    """``[y, x][..., :d]``: the next rollout input from the sampled output ``y: (P, D)`` and
    the current input ``x: (P, d)``."""
    d = x.shape[-1]
    return torch.cat([y, x], dim=-1)[..., :d]


def build_workload(
    input_dim: int,
    output_dim: int,
    inducing: int,
    *,
    shared_kernel: bool = False,
    approximation: str = "fitc",
    num_train: int | None = None,
    fit_iterations: int = 25,
    seed: int = 0,
) -> SparseGP:
    """A SparseGP fitted briefly on random data of the benchmark's shape (float64, CPU).

    Args:
        input_dim, output_dim, inducing: ``d``, ``D``, ``m``.
        num_train: ``N`` (default ``max(2 m, 50)``).
        fit_iterations: Adam steps (the fit only has to give realistic parameter shapes).
    """
    gen = torch.Generator().manual_seed(seed)
    N = num_train if num_train is not None else max(2 * inducing, 50)
    X = torch.randn(N, input_dim, generator=gen, dtype=torch.float64)
    W = torch.randn(input_dim, output_dim, generator=gen, dtype=torch.float64)
    W /= math.sqrt(input_dim)
    Y = torch.sin(2.0 * X @ W) + 0.05 * torch.randn(
        N, output_dim, generator=gen, dtype=torch.float64
    )
    gp = SparseGP(
        num_inducing=inducing,
        approximation=approximation,
        shared_kernel=shared_kernel,
        iterations=fit_iterations,
        lr=0.05,
        seed=seed,
        name="bench",
    )
    # The fit is many small ops: one thread avoids oversubscription overheads.
    with torch_threads(1):
        gp.fit(X, Y)
    return gp


def fast_rollout(
    cache: PredictiveCache, x0: Tensor, noise: Tensor, workspace: PredictWorkspace | None = None
) -> Tensor:
    """``T`` steps of cached predictive + sampling; returns the last input ``(P, d)``.

    Args:
        cache: the cache, already in the rollout dtype / device.
        x0: (P, d) initial inputs.
        noise: (T, P, D) standard normals.
        workspace: scratch buffers reused across steps (a fresh one when ``None``).
    """
    ws = workspace if workspace is not None else PredictWorkspace()
    x = x0
    for t in range(noise.shape[0]):
        y = sample_predictive(cache, x, noise[t], workspace=ws)
        x = next_input(y, x)
    return x


def gpytorch_rollout(
    gp: SparseGP, x0: Tensor, noise: Tensor, fast_pred_var: bool = False
) -> list[Tensor]:
    """The naive rollout through GPyTorch; returns the input of every step, ``T x (P, d)``."""
    x = x0
    inputs = []
    ctx = gpytorch.settings.fast_pred_var() if fast_pred_var else contextlib.nullcontext()
    with torch.no_grad(), ctx:
        for t in range(noise.shape[0]):
            inputs.append(x)
            mean, var = gp.gpytorch_predict(x)
            y = mean + var.sqrt() * noise[t]
            x = next_input(y, x)
    return inputs


def matmul_gflops(P: int, m: int, device: torch.device, repeats: int = 9) -> float:
    """Median float32 rate of ``(P, m) @ (m, m)`` matmuls on ``device`` (GFLOP/s)."""
    gen = torch.Generator(device="cpu").manual_seed(1)
    A = torch.randn(P, m, generator=gen).to(device)
    B = torch.randn(m, m, generator=gen).to(device)
    out = torch.empty(P, m, device=device)
    t = _median_time(lambda: torch.mm(A, B, out=out), repeats, device)
    return 2.0 * P * m * m / t / 1e9


def run_benchmark(
    particles: int = 10000,
    inducing: int = 200,
    input_dim: int = 15,
    output_dim: int = 10,
    steps: int = 20,
    *,
    shared_kernel: bool = False,
    approximation: str = "fitc",
    dtype: str = "float32",
    device: str = "cpu",
    gpytorch_steps: int = 3,
    repeats: int = 3,
    fast_pred_var: bool = False,
    fit_iterations: int = 25,
    seed: int = 0,
    threads: int | None = None,
) -> dict[str, object]:
    """Run the benchmark and return the result dict (see module docstring for the keys).

    ``threads``: torch intra-op threads for the timed parts (``None``: torch's default).
    """
    if threads is not None and (
        isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
    ):
        raise ConfigError(f"threads={threads!r} must be an int >= 1 or None")
    with torch_threads(threads):
        return _run(
            particles,
            inducing,
            input_dim,
            output_dim,
            steps,
            shared_kernel,
            approximation,
            dtype,
            device,
            gpytorch_steps,
            repeats,
            fast_pred_var,
            fit_iterations,
            seed,
        )


def _run(
    particles: int,
    inducing: int,
    input_dim: int,
    output_dim: int,
    steps: int,
    shared_kernel: bool,
    approximation: str,
    dtype: str,
    device: str,
    gpytorch_steps: int,
    repeats: int,
    fast_pred_var: bool,
    fit_iterations: int,
    seed: int,
) -> dict[str, object]:
    for key, value in (
        ("particles", particles),
        ("inducing", inducing),
        ("input_dim", input_dim),
        ("output_dim", output_dim),
        ("steps", steps),
        ("gpytorch_steps", gpytorch_steps),
        ("repeats", repeats),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"{key}={value!r} must be an int >= 1")
    dtypes = {"float32": torch.float32, "float64": torch.float64}
    if dtype not in dtypes:
        raise ConfigError(f"dtype={dtype!r}, expected one of {sorted(dtypes)}")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={device!r} requested but CUDA is not available")
    tdtype = dtypes[dtype]
    P, m, d, D = particles, inducing, input_dim, output_dim

    t0 = time.perf_counter()
    gp = build_workload(
        d,
        D,
        m,
        shared_kernel=shared_kernel,
        approximation=approximation,
        fit_iterations=fit_iterations,
        seed=seed,
    )
    fit_s = time.perf_counter() - t0
    cache = gp.cache.to(dtype=tdtype, device=dev)

    gen = torch.Generator(device="cpu").manual_seed(seed + 1)
    x0 = torch.randn(P, d, generator=gen, dtype=torch.float64)
    T_naive = min(gpytorch_steps, steps)
    noise = torch.randn(steps, P, D, generator=gen, dtype=torch.float64)
    x0_fast, noise_fast = x0.to(tdtype).to(dev), noise.to(tdtype).to(dev)

    # fast path
    ws = PredictWorkspace()
    fast_s = _median_time(lambda: fast_rollout(cache, x0_fast, noise_fast, ws), repeats, dev)
    fast_rate = P * steps / fast_s

    # naive GPyTorch path (same parameters, same dtype, on the cache's device)
    if dev.type != "cpu" or tdtype != torch.float64:
        gp.gpytorch_model(tdtype)  # build the converted copy outside the timing
    model = gp.gpytorch_model(tdtype)
    model.to(dev)
    x0_naive, noise_naive = x0.to(tdtype).to(dev), noise[:T_naive].to(tdtype).to(dev)
    naive_s = _median_time(
        lambda: gpytorch_rollout(gp, x0_naive, noise_naive, fast_pred_var), max(1, repeats - 1), dev
    )
    naive_rate = P * T_naive / naive_s

    # accuracy: fast path (tdtype) vs GPyTorch float64 on the naive rollout's inputs
    inputs = gpytorch_rollout(gp, x0_naive, noise_naive, fast_pred_var)
    model.to("cpu")
    err_mean, err_var = 0.0, 0.0
    for x in inputs:
        ref_mean, ref_var = gp.gpytorch_predict(x.to(device="cpu", dtype=torch.float64))
        with torch.no_grad():
            mean, var = cached_predict(cache, x)
        mean, var = mean.double().cpu(), var.double().cpu()
        denom = torch.maximum(ref_mean.abs(), ref_var.sqrt())
        err_mean = max(err_mean, float(((mean - ref_mean).abs() / denom).max()))
        err_var = max(err_var, float(((var - ref_var).abs() / ref_var).max()))

    mm = matmul_gflops(P, m, dev)
    K = 1 if shared_kernel else D
    if K == 1 and D > 1:
        flops = P * (2 * m * d + 2 * m * m + 2 * m * D)
        formula = "P*(2*m*d + 2*m^2 + 2*m*D)"
    else:
        flops = D * P * (2 * m * d + 2 * m * m + 2 * m)
        formula = "D*P*(2*m*d + 2*m^2 + 2*m)"
    fast_gflops = flops * steps / fast_s / 1e9
    result: dict[str, object] = {
        "particles": P,
        "inducing": m,
        "input_dim": d,
        "output_dim": D,
        "steps": steps,
        "gpytorch_steps": T_naive,
        "shared_kernel": shared_kernel,
        "approximation": approximation,
        "dtype": dtype,
        "device": str(dev),
        "num_threads": torch.get_num_threads(),
        "fast_particle_steps_per_s": fast_rate,
        "gpytorch_particle_steps_per_s": naive_rate,
        "speedup": fast_rate / naive_rate,
        "fast_step_ms": 1e3 * fast_s / steps,
        "gpytorch_step_ms": 1e3 * naive_s / T_naive,
        "matmul_gflops": mm,
        "fast_gflops": fast_gflops,
        "fast_gflops_fraction_of_matmul": fast_gflops / mm,
        "flops_per_step": flops,
        "flop_formula": formula,
        "max_rel_err_mean": err_mean,
        "max_rel_err_var": err_var,
        "fit_s": fit_s,
        "repeats": repeats,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    if shared_kernel:
        result["fast_shared_particle_steps_per_s"] = fast_rate
    return result


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m gpreps.bench.rollout", description=__doc__.split("\n")[0]
    )
    p.add_argument("--particles", type=int, default=10000, help="P")
    p.add_argument("--inducing", type=int, default=200, help="m")
    p.add_argument("--input-dim", type=int, default=15, help="d")
    p.add_argument("--output-dim", type=int, default=10, help="D")
    p.add_argument("--steps", type=int, default=20, help="T (fast path)")
    p.add_argument("--gpytorch-steps", type=int, default=3, help="steps of the slow GPyTorch path")
    p.add_argument("--shared-kernel", action="store_true", help="one kernel for all outputs")
    p.add_argument("--approximation", choices=("fitc", "vfe"), default="fitc")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats (median)")
    p.add_argument("--fast-pred-var", action="store_true", help="gpytorch.settings.fast_pred_var")
    p.add_argument("--fit-iterations", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument(
        "--json", action="store_true", help="print one JSON object (else key: value lines)"
    )
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, object]:
    """CLI entry point: parse ``argv``, run, print the result; returns the result dict."""
    args = _parser().parse_args(argv)
    result = run_benchmark(
        args.particles,
        args.inducing,
        args.input_dim,
        args.output_dim,
        args.steps,
        shared_kernel=args.shared_kernel,
        approximation=args.approximation,
        dtype=args.dtype,
        device=args.device,
        gpytorch_steps=args.gpytorch_steps,
        repeats=args.repeats,
        fast_pred_var=args.fast_pred_var,
        fit_iterations=args.fit_iterations,
        seed=args.seed,
        threads=args.threads,
    )
    if args.json:
        sys.stdout.write(json.dumps(result) + "\n")
    else:
        for key, value in result.items():
            sys.stdout.write(f"{key}: {value}\n")
    return result


if __name__ == "__main__":
    main()
