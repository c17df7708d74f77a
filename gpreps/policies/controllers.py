r"""Feedback controllers that track a desired joint trajectory (the lower-level control policy).

The paper: "After obtaining a desired trajectory through the DMPs, the trajectory is followed by
a feedback controller". Our controller is a joint-space PD law with optional feed-forward
terms, saturated at the joint torque limits:

.. math::

    u = \mathrm{clamp}\big(K_p (q_d - q) + K_d (\dot q_d - \dot q) + u_{ff},
    \; -u_{max}, \; u_{max}\big)

``u_ff`` is supplied by the caller (e.g. gravity compensation
``PlanarChain.gravity_torques(q)`` or the full inverse dynamics of the desired motion).

Symbols
-------

==========  ==================================================================
``n``       number of joints
``B...``    any leading batch shape
``q, qd``   measured joint positions / velocities ``(B..., n)``
``q_des``   desired positions ``(B..., n)``; ``qd_des`` velocities
``u``       joint torques ``(B..., n)``
==========  ==================================================================
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from gpreps.errors import ConfigError, ShapeError

__all__ = ["PDController"]


def _gain(name: str, value: float | Sequence[float] | Tensor) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
    if t.dim() > 1:
        raise ConfigError(f"{name} has shape {tuple(t.shape)}, expected (n,) or a scalar")
    if bool(torch.isnan(t).any()) or not bool((t >= 0).all()):
        raise ConfigError(f"{name}={t.tolist()!r} must be >= 0 (inf allowed for limits)")
    return t


class PDController:
    """Saturated joint-space PD controller with optional feed-forward.

    Args:
        kp: proportional gains ``(n,)`` or a scalar [N m / rad], >= 0.
        kd: derivative gains ``(n,)`` or a scalar [N m s / rad], >= 0.
        torque_limit: symmetric torque limits ``(n,)`` or a scalar [N m], > 0 (``inf`` = none).

    Gains live on the CPU in float64; :meth:`__call__` computes in the dtype and device of
    ``q``.
    """

    def __init__(
        self,
        kp: float | Sequence[float] | Tensor,
        kd: float | Sequence[float] | Tensor,
        torque_limit: float | Sequence[float] | Tensor = float("inf"),
    ) -> None:
        gains = {
            "kp": _gain("kp", kp),
            "kd": _gain("kd", kd),
            "torque_limit": _gain("torque_limit", torque_limit),
        }
        sizes = {name: t.numel() for name, t in gains.items() if t.dim() == 1}
        if len(set(sizes.values())) > 1:
            raise ConfigError(f"gain vectors have different lengths: {sizes!r}")
        if not bool((gains["torque_limit"] > 0).all()):
            raise ConfigError(f"torque_limit={gains['torque_limit'].tolist()!r} must be > 0")
        n = next(iter(sizes.values()), None)
        self.n = n
        self.kp, self.kd = gains["kp"], gains["kd"]
        self.torque_limit = gains["torque_limit"]

    def _check(self, name: str, x: Tensor) -> None:
        if not isinstance(x, Tensor) or x.dim() < 1:
            raise ShapeError(f"{name} must be a tensor of shape (B..., n)")
        if self.n is not None and x.shape[-1] != self.n:
            raise ShapeError(f"{name} has shape {tuple(x.shape)}, expected (B..., {self.n})")

    def __call__(
        self,
        q: Tensor,
        qd: Tensor,
        q_des: Tensor,
        qd_des: Tensor | None = None,
        feedforward: Tensor | None = None,
    ) -> Tensor:
        """Torques ``u (B..., n)`` for the measured and desired states (all ``(B..., n)``,
        broadcast); ``qd_des`` defaults to zero; ``feedforward`` is added before clamping to
        ``[-torque_limit, torque_limit]``."""
        o = {"dtype": q.dtype, "device": q.device}
        for name, x in (("q", q), ("qd", qd), ("q_des", q_des)):
            self._check(name, x)
        u = self.kp.to(**o) * (q_des - q)
        if qd_des is None:
            u = u - self.kd.to(**o) * qd
        else:
            self._check("qd_des", qd_des)
            u = u + self.kd.to(**o) * (qd_des - qd)
        if feedforward is not None:
            self._check("feedforward", feedforward)
            u = u + feedforward
        lim = self.torque_limit.to(**o)
        return torch.maximum(torch.minimum(u, lim), -lim)
