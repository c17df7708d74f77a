"""Tracked observation of the pucks, as a camera on the real robot sees them (paper: the real
robot-hockey experiment smooths the tracked puck positions with a Butterworth filter).

Pure functions on trajectories ``(B..., T+1, 4)`` (x, y, vx, vy every ``dt`` s, from t = 0):

- :func:`observe`: the positions a ``rate`` Hz camera records (times ``0, 1/rate, ...`` within
  the trajectory, linearly interpolated between the samples) plus Gaussian noise of std
  ``noise`` m drawn from ``generator`` (seeded);
- :func:`smooth`: a zero-phase Butterworth low-pass (``scipy.signal.butter`` of ``order`` at
  ``cutoff`` Hz, applied forwards and backwards with ``filtfilt``);
- :func:`track`: both, then the velocities by differentiating the smoothed positions (central
  differences) and everything resampled back to the trajectory's grid (linear interpolation;
  past the last camera frame the last one holds).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["butterworth", "camera_times", "observe", "smooth", "track"]


def camera_times(steps: int, dt: float, rate: float) -> np.ndarray:
    """The camera's frame times ``(K,)`` within a trajectory of ``steps`` intervals of ``dt``."""
    return np.arange(int(np.floor(steps * dt * rate + 1e-9)) + 1) / float(rate)


def _interp(t_new: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``y (..., K, D)`` at ``t (K,)`` to ``t_new (K',)``."""
    idx = np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, len(t) - 2)
    w = np.clip((t_new - t[idx]) / (t[idx + 1] - t[idx]), 0.0, 1.0)[:, None]
    return y[..., idx, :] * (1 - w) + y[..., idx + 1, :] * w


def observe(
    traj: torch.Tensor,
    dt: float,
    rate: float = 30.0,
    noise: float = 0.005,
    generator: torch.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Camera frames of the positions of ``traj (B..., T+1, >= 2)``: ``(times (K,), positions
    (B..., K, 2))`` with Gaussian noise of std ``noise`` m (from ``generator``)."""
    t = np.arange(traj.shape[-2]) * dt
    tc = camera_times(traj.shape[-2] - 1, dt, rate)
    pos = _interp(tc, t, traj[..., :2].detach().cpu().double().numpy())
    if noise > 0:
        eps = torch.randn(pos.shape, generator=generator, dtype=torch.float64).numpy()
        pos = pos + noise * eps
    return tc, pos


def butterworth(rate: float, cutoff: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """The digital low-pass ``(b, a)`` for frames at ``rate`` Hz."""
    from scipy.signal import butter

    if not 0 < cutoff < rate / 2:
        raise ValueError(f"cutoff={cutoff!r} Hz must be in (0, {rate / 2}) (the Nyquist rate)")
    return butter(int(order), cutoff, btype="low", fs=rate)


def smooth(pos: np.ndarray, rate: float, cutoff: float, order: int = 2) -> np.ndarray:
    """Zero-phase Butterworth low-pass of ``pos (..., K, D)`` along the frames."""
    from scipy.signal import filtfilt

    b, a = butterworth(rate, cutoff, order)
    return filtfilt(b, a, pos, axis=-2)


def track(
    traj: torch.Tensor,
    dt: float,
    rate: float = 30.0,
    noise: float = 0.005,
    cutoff: float = 5.0,
    order: int = 2,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """What the tracking sees of ``traj (B..., T+1, 4)``: the filtered camera positions and
    their derivative on the trajectory's grid ``(B..., T+1, 4)``."""
    tc, pos = observe(traj, dt, rate, noise, generator)
    pos = smooth(pos, rate, cutoff, order)
    vel = np.gradient(pos, tc, axis=-2)
    t = np.arange(traj.shape[-2]) * dt
    out = _interp(t, tc, np.concatenate([pos, vel], -1))
    return torch.as_tensor(out, dtype=traj.dtype)
