"""Typed errors. Every error names the offending value and what was expected."""

from __future__ import annotations

import torch


class GPREPSError(Exception):
    """Base class of every error gpreps raises on purpose."""


class ConfigError(GPREPSError, ValueError):
    """A configuration value is out of range or malformed (raised before any episode runs)."""


class ShapeError(GPREPSError, ValueError):
    """A tensor has the wrong shape."""


class StoreError(GPREPSError, RuntimeError):
    """An episode file, manifest or checkpoint is corrupt, truncated or foreign."""


class NonFiniteError(GPREPSError, ValueError):
    """NaN or inf where finite numbers are needed (names the value and the count)."""


class ModelFitError(GPREPSError, RuntimeError):
    """A forward model could not be fitted (names the node)."""


def check_shape(name: str, tensor, shape: tuple) -> None:
    """Raise ShapeError unless ``tensor.shape`` matches ``shape`` (``None`` = any size)."""
    actual = tuple(tensor.shape)
    if len(actual) != len(shape) or any(e is not None and a != e for a, e in zip(actual, shape)):
        want = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
        raise ShapeError(f"{name} has shape {actual}, expected {want}")


def check_positive(name: str, value, *, allow_zero: bool = False) -> None:
    """Raise ConfigError unless ``value`` is > 0 (or >= 0 with ``allow_zero``)."""
    ok = value >= 0 if allow_zero else value > 0
    if not ok:
        rng = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{name}={value!r} is out of range: it must be {rng}")


def check_finite(name: str, tensor) -> None:
    """Raise NonFiniteError (a ValueError) naming ``name`` and how many of its entries are NaN
    or infinite."""
    bad = int((~torch.isfinite(tensor)).sum())
    if bad:
        raise NonFiniteError(f"{name} has {bad} non-finite entries (of {tensor.numel()})")


def check_samples(
    contexts, omegas, values, context_dim: int, omega_dim: int, values_name: str = "returns"
) -> int:
    """Check an update's samples: ``contexts (N, C)``, ``omegas (N, W)``, ``values (N,)``.

    Returns N; raises ShapeError naming the first argument of the wrong shape.
    """
    if contexts.ndim != 2:
        raise ShapeError(f"contexts has shape {tuple(contexts.shape)}, expected (N, C)")
    N = contexts.shape[0]
    check_shape("contexts", contexts, (N, context_dim))
    check_shape("omegas", omegas, (N, omega_dim))
    check_shape(values_name, values, (N,))
    return N
