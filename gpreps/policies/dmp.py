r"""Batched Dynamic Movement Primitives with a final velocity (lower-level policy).

The paper (Kupcsik et al. 2013, section "Dynamic Movement Primitives") uses the extension of
Kober et al. (2010) in which a DMP reaches a goal position ``y_f`` with a goal velocity
``yd_f``. We implement the form this extension takes in Muelling, Kober, Kroemer and Peters
(IJRR 2013, Eq. 6), which is exactly the one of ``movement_primitives.dmp.DMPWithFinalVelocity``
(the test-only reference this module is checked against): a spring-damper that follows a
*moving goal* ``g(t)``, a fifth-order polynomial from the start state to the goal state, plus
a forcing term that shapes the movement. One independent DMP per dimension (joint):

.. math::

    \tau^2 \ddot y = \alpha_y \big(\beta_y (g(t) - y) + \tau (\dot g(t) - \dot y)\big)
                     + f(z) + \tau^2 \ddot g(t),
    \qquad z(t) = \exp(-\alpha_z t / \tau),
    \qquad f(z) = z \, \frac{\sum_k \psi_k(z) v_k}{\sum_k \psi_k(z)} = \Phi(z)^T v,

with Gaussian basis functions ``psi_k(z) = exp(-h_k (z - c_k)^2)``. ``g`` is the quintic with
``g(0) = y_0``, ``g'(0) = yd_0``, ``g''(0) = 0``, ``g(tau) = y_f``, ``g'(tau) = yd_f``,
``g''(tau) = 0``; for ``t > tau`` it is held at ``y_f`` with zero velocity (the DMP then
settles at the goal). Without a forcing term ``y(t) = g(t)`` exactly, so the DMP arrives at
``y_f`` with velocity ``yd_f`` at ``t = tau``. The 2010 paper moves the goal linearly with
velocity ``yd_f`` (and scales the forcing term by the amplitude) instead; the quintic is the
refinement of the same group's IJRR 2013 paper and avoids a jump in acceleration at the start.

Basis functions (as in ``movement_primitives``): the centres ``c_k = z(k tau / (K - 1))`` are
equally spaced in time, the widths are chosen so that neighbouring Gaussians overlap at value
``overlap`` (``h_k = -log(overlap) / (c_{k+1} - c_k)^2``, last width = previous one). Because
``z`` depends on ``t / tau`` only, the same weights give the same shape for any duration.

Integration: semi-implicit Euler with ``n_sub = round(dt / int_dt)`` equal sub-steps per output
step (``movement_primitives`` uses the same scheme with step ``int_dt``; the phase, forcing term
and moving goal are evaluated at the end time of each sub-step, as there). The sub-steps of a
linear system compose into one affine map per output step, which is what we apply (same result
up to rounding; the tests find ~1e-14 against ``movement_primitives``), so a rollout costs a
few batched matmuls per output step whatever ``int_dt`` is when ``tau`` is shared by the batch
(per-item ``tau`` also evaluates the basis per item and sub-step). The Euler error is
``O(int_dt)``: a 1 s demonstration spanning ~2 is reproduced to ~4e-3 at the default
``int_dt = 1e-3``, ~3e-4 at ``1e-4``.

Use in a closed loop: the desired trajectory does not depend on the robot's state, so a
controller precomputes it once with :meth:`DMP.rollout` and reads ``y[..., t, :]``,
``yd[..., t, :]`` (and ``ydd``) at control step ``t``.

Scale of the weights: as in ``movement_primitives`` the forcing term is neither scaled by the
amplitude ``y_f - y_0`` nor divided by anything but ``tau^2``, so useful weights are in the
hundreds (a 1 s movement of ~1 rad needs ``|v| ~ 10^2 - 10^3``); choose the upper-level
policy's initial covariance accordingly.

Symbols
-------

=========  ======================================================================
``n``      number of DMP dimensions (joints)
``K``      basis functions (shape weights) per dimension (``n_weights_per_dim``)
``T``      output steps of a rollout; a trajectory has ``T + 1`` points ``t_i = i dt``
``W``      length of the flat lower-level parameter vector omega
``B...``   any leading batch shape
``tau``    duration (execution time) of the movement in seconds, ``(B...,)``
``y_f``    goal position ``goal: (B..., n)``; ``yd_f`` goal velocity ``goal_vel: (B..., n)``
``v``      shape weights ``weights: (B..., n, K)``
=========  ======================================================================
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import torch
from torch import Tensor

from gpreps.errors import ConfigError, ShapeError, check_positive

__all__ = ["DMP", "DMPParameters", "quintic_goal"]


def _as_dims(name: str, value: float | Sequence[float] | Tensor, n: int) -> Tensor:
    """A scalar or length-``n`` constant as a float64 CPU tensor of shape ``(n,)``."""
    t = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
    if t.dim() == 0:
        t = t.expand(n).clone()
    if t.shape != (n,):
        raise ConfigError(f"{name} has shape {tuple(t.shape)}, expected () or ({n},)")
    if not bool(torch.isfinite(t).all()):
        raise ConfigError(f"{name}={t.tolist()!r} must be finite")
    return t


def _quintic_normalised(
    y0: Tensor, yd0: Tensor, goal: Tensor, goal_vel: Tensor, tau: Tensor
) -> Tensor:
    """Coefficients ``b (B..., 6, n)`` of the moving goal in normalised time ``s = t / tau``:
    ``g = sum_p b_p s^p`` with zero acceleration at both ends."""
    tau_ = tau[..., None]
    v0, v1, dy = tau_ * yd0, tau_ * goal_vel, goal - y0
    b3 = 10.0 * dy - (4.0 * v1 + 6.0 * v0)
    b4 = -15.0 * dy + (7.0 * v1 + 8.0 * v0)
    b5 = 6.0 * dy - 3.0 * (v1 + v0)
    return torch.stack([y0, v0, torch.zeros_like(y0), b3, b4, b5], -2)


def quintic_goal(
    t: Tensor,
    y0: Tensor,
    yd0: Tensor,
    goal: Tensor,
    goal_vel: Tensor,
    tau: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """The moving goal ``g(t)`` of the DMP and its first two time derivatives.

    The fifth-order polynomial with ``g(0) = y0``, ``g'(0) = yd0``, ``g''(0) = 0``,
    ``g(tau) = goal``, ``g'(tau) = goal_vel``, ``g''(tau) = 0``; for ``t > tau`` it is the
    constant ``goal`` with zero velocity and acceleration.

    Args:
        t: times ``(B..., S)`` (or broadcastable to it).
        y0, yd0, goal, goal_vel: ``(B..., n)``.
        tau: durations ``(B...,)``.

    Returns:
        ``(g, gd, gdd)``, each ``(B..., S, n)``.
    """
    b = _quintic_normalised(y0, yd0, goal, goal_vel, tau)  # (B..., 6, n)
    tau_ = tau[..., None, None]
    s = (t / tau[..., None])[..., None]  # (B..., S, 1)
    b = b[..., None, :, :]  # (B..., 1, 6, n)
    g = b[..., 0, :] + s * (
        b[..., 1, :] + s * (s * (b[..., 3, :] + s * (b[..., 4, :] + s * b[..., 5, :])))
    )
    gd = b[..., 1, :] + s * s * (
        3.0 * b[..., 3, :] + s * (4.0 * b[..., 4, :] + s * 5.0 * b[..., 5, :])
    )
    gdd = s * (6.0 * b[..., 3, :] + s * (12.0 * b[..., 4, :] + s * 20.0 * b[..., 5, :]))
    gd = gd / tau_
    gdd = gdd / tau_**2
    # Past the end (small tolerance so that t == tau in floating point uses the polynomial).
    after = s > 1.0 + 1e-12
    g = torch.where(after, goal[..., None, :].expand_as(g), g)
    gd = torch.where(after, torch.zeros_like(gd), gd)
    gdd = torch.where(after, torch.zeros_like(gdd), gdd)
    return g, gd, gdd


class DMP:
    """``n`` independent DMPs with final velocity, batched over any leading shape ``B...``.

    Args:
        n_dims: number of dimensions ``n`` (one DMP per joint).
        n_weights_per_dim: basis functions ``K`` per dimension (>= 2).
        execution_time: default duration ``tau`` in seconds (used where no ``tau`` is given).
        dt: time between output points of a rollout.
        alpha_y, beta_y: spring-damper gains, scalar or ``(n,)`` (critically damped for
            ``beta_y = alpha_y / 4``).
        alpha_z: canonical-system decay; default ``-log(0.01)`` so that ``z(tau) = 0.01``.
        overlap: value at which neighbouring basis functions intersect, in ``(0, 1)``.
        int_dt: internal integration step; ``dt`` is split into ``round(dt / int_dt)`` equal
            sub-steps.
        run_time: length of a rollout in seconds (default ``execution_time``);
            ``T = round(run_time / dt)`` output steps.

    Configuration values are stored on the CPU in float64; every method computes in the dtype
    and on the device of its tensor inputs.
    """

    def __init__(
        self,
        n_dims: int,
        n_weights_per_dim: int = 10,
        execution_time: float = 1.0,
        dt: float = 0.01,
        alpha_y: float | Sequence[float] = 25.0,
        beta_y: float | Sequence[float] = 6.25,
        alpha_z: float | None = None,
        overlap: float = 0.8,
        int_dt: float = 0.001,
        run_time: float | None = None,
    ) -> None:
        if not isinstance(n_dims, int) or n_dims < 1:
            raise ConfigError(f"n_dims={n_dims!r} must be a positive integer")
        if not isinstance(n_weights_per_dim, int) or n_weights_per_dim < 2:
            raise ConfigError(f"n_weights_per_dim={n_weights_per_dim!r} must be an integer >= 2")
        check_positive("execution_time", execution_time)
        check_positive("dt", dt)
        check_positive("int_dt", int_dt)
        if int_dt > dt * (1.0 + 1e-9):
            raise ConfigError(f"int_dt={int_dt!r} must not exceed dt={dt!r}")
        if not 0.0 < overlap < 1.0:
            raise ConfigError(f"overlap={overlap!r} is out of range: it must be in (0, 1)")
        if alpha_z is None:
            alpha_z = -math.log(0.01)
        check_positive("alpha_z", alpha_z)
        if run_time is None:
            run_time = execution_time
        check_positive("run_time", run_time)
        self.n_dims = n_dims
        self.n_weights_per_dim = n_weights_per_dim
        self.execution_time = float(execution_time)
        self.dt = float(dt)
        self.alpha_y = _as_dims("alpha_y", alpha_y, n_dims)
        self.beta_y = _as_dims("beta_y", beta_y, n_dims)
        self.alpha_z = float(alpha_z)
        self.overlap = float(overlap)
        self.n_substeps = max(1, round(dt / int_dt))
        self.run_time = float(run_time)
        self.n_steps = max(1, round(run_time / dt))
        # Basis functions in phase space (independent of tau).
        k = torch.arange(n_weights_per_dim, dtype=torch.float64)
        self.centers = torch.exp(-self.alpha_z * k / (n_weights_per_dim - 1))  # (K,)
        widths = -math.log(overlap) / (self.centers[1:] - self.centers[:-1]) ** 2
        self.widths = torch.cat([widths, widths[-1:]])  # (K,)

    # ------------------------------------------------------------------ helpers
    def _const(self, ref: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        o = {"dtype": ref.dtype, "device": ref.device}
        return self.alpha_y.to(**o), self.beta_y.to(**o), self.centers.to(**o), self.widths.to(**o)

    def times(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """The output times ``t_i = i dt``, shape ``(T + 1,)``."""
        return torch.arange(self.n_steps + 1, dtype=dtype, device=device) * self.dt

    def phase(self, t: Tensor, tau: Tensor | float) -> Tensor:
        """Phase ``z = exp(-alpha_z t / tau)``; ``t`` and ``tau`` broadcast."""
        return torch.exp(-self.alpha_z * t / tau)

    def basis(self, z: Tensor) -> Tensor:
        """Forcing-term features ``Phi(z) = z psi(z) / sum psi(z)``: ``z (B...,) -> (B..., K)``."""
        _, _, c, h = self._const(z)
        psi = torch.exp(-h * (z[..., None] - c) ** 2)
        return z[..., None] * psi / psi.sum(-1, keepdim=True)

    def forcing(self, z: Tensor, weights: Tensor) -> Tensor:
        """Forcing term ``f(z) = Phi(z)^T v``: ``z (B..., S)``, ``weights (B..., n, K)`` ->
        ``(B..., S, n)``."""
        return torch.einsum("...sk,...nk->...sn", self.basis(z), weights)

    def _tau(self, tau: Tensor | float | None, ref: Tensor) -> Tensor:
        if tau is None:
            tau = self.execution_time
        tau = torch.as_tensor(tau, dtype=ref.dtype, device=ref.device)
        if not bool((tau > 0).all()) or not bool(torch.isfinite(tau).all()):
            bad = tau[~((tau > 0) & torch.isfinite(tau))].flatten()[:5].tolist()
            raise ConfigError(f"tau contains {bad!r}: every duration must be finite and > 0")
        return tau

    def _check_vec(self, name: str, x: Tensor) -> None:
        if x.dim() < 1 or x.shape[-1] != self.n_dims:
            raise ShapeError(f"{name} has shape {tuple(x.shape)}, expected (B..., {self.n_dims})")

    # ------------------------------------------------------------------ rollout
    def rollout(
        self,
        y0: Tensor,
        yd0: Tensor | None = None,
        weights: Tensor | None = None,
        goal: Tensor | None = None,
        goal_vel: Tensor | None = None,
        tau: Tensor | float | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Desired trajectory of the DMPs (open loop; it does not depend on the robot).

        Args:
            y0: start positions ``(B..., n)``; dtype and device of the result follow it.
            yd0: start velocities ``(B..., n)`` (default zeros).
            weights: shape weights ``(B..., n, K)`` (default zeros).
            goal: goal positions ``(B..., n)`` (default ``y0``).
            goal_vel: goal velocities ``(B..., n)`` (default zeros).
            tau: durations ``(B...,)`` or a scalar (default ``execution_time``).

        The batch shapes of all arguments broadcast to a common ``B...``.

        Returns:
            ``(y, yd, ydd)``, each ``(B..., T + 1, n)``, at the times :meth:`times`; ``y[..., 0,
            :] = y0`` and ``ydd`` is the DMP acceleration at the recorded state.

        Raises:
            ShapeError: a trailing dimension is not ``n`` (``(n, K)`` for weights) or the batch
                shapes do not broadcast.
            ConfigError: a duration is not positive.
        """
        n, K = self.n_dims, self.n_weights_per_dim
        self._check_vec("y0", y0)
        o = {"dtype": y0.dtype, "device": y0.device}
        yd0 = torch.zeros_like(y0) if yd0 is None else yd0.to(**o)
        goal = y0 if goal is None else goal.to(**o)
        goal_vel = torch.zeros_like(y0) if goal_vel is None else goal_vel.to(**o)
        weights = y0.new_zeros((n, K)) if weights is None else weights.to(**o)
        self._check_vec("yd0", yd0)
        self._check_vec("goal", goal)
        self._check_vec("goal_vel", goal_vel)
        if weights.dim() < 2 or tuple(weights.shape[-2:]) != (n, K):
            raise ShapeError(f"weights has shape {tuple(weights.shape)}, expected (B..., {n}, {K})")
        tau = self._tau(tau, y0)
        try:
            batch = torch.broadcast_shapes(
                y0.shape[:-1],
                yd0.shape[:-1],
                goal.shape[:-1],
                goal_vel.shape[:-1],
                weights.shape[:-2],
                tau.shape,
            )
        except RuntimeError as err:
            raise ShapeError(
                f"batch shapes do not broadcast: y0 {tuple(y0.shape)}, yd0 {tuple(yd0.shape)}, "
                f"goal {tuple(goal.shape)}, goal_vel {tuple(goal_vel.shape)}, weights "
                f"{tuple(weights.shape)}, tau {tuple(tau.shape)}"
            ) from err
        y0, yd0, goal, goal_vel = (x.expand(*batch, n) for x in (y0, yd0, goal, goal_vel))
        weights = weights.expand(*batch, n, K)
        # A tau shared by the whole batch stays a scalar: then one time grid serves all items.
        tau = tau.reshape(()) if tau.numel() == 1 else tau.expand(batch)

        coef = self._drive_coefficients(y0, yd0, weights, goal, goal_vel, tau)  # (B..., P, n)
        alpha_y, beta_y, _, _ = self._const(y0)
        ns, h = self.n_substeps, self.dt / self.n_substeps
        nb = math.prod(batch)
        P = coef.shape[-2]
        shared = tau.dim() == 0
        # Work in a (n, nb) layout: joints lead, the flattened batch is contiguous.
        tau_c = tau if shared else tau.reshape(1, nb)
        k1 = alpha_y[:, None] * beta_y[:, None] / tau_c**2  # (n, 1) or (n, nb)
        k2 = alpha_y[:, None] / tau_c
        coef = coef.reshape(nb, P, n)
        coef_t = coef.permute(2, 1, 0).contiguous()  # (n, P, nb)

        # One output step = ns semi-implicit Euler sub-steps of the linear system
        #   yd <- yd + h (a_k - k1 y - k2 yd),  y <- y + h yd,
        # i.e. x <- A x + [h^2, h] a_k with x = (y, yd). Composed over the ns sub-steps:
        #   x_{i+1} = A^ns x_i + sum_k G_k a_k,  G_k = A^(ns-1-k) [h^2, h]
        # (the same map as the sub-step loop, up to rounding).
        a11, a12, a21, a22 = 1.0 - h * h * k1, h * (1.0 - h * k2), -h * k1, 1.0 - h * k2
        g1, g2 = torch.full_like(k1, h * h), torch.full_like(k1, h)
        gs = [(g1, g2)]
        p11, p12, p21, p22 = a11, a12, a21, a22  # becomes A^ns
        for _ in range(ns - 1):
            g1, g2 = a11 * g1 + a12 * g2, a21 * g1 + a22 * g2
            gs.append((g1, g2))
            p11, p12, p21, p22 = (
                a11 * p11 + a12 * p21,
                a11 * p12 + a12 * p22,
                a21 * p11 + a22 * p21,
                a21 * p12 + a22 * p22,
            )
        gs.reverse()  # gs[k] = A^(ns-1-k) [h^2, h]
        G = torch.stack([torch.stack(g, -1) for g in gs], -2)  # (n, 1 or nb, ns, 2)

        y = y0.reshape(nb, n).T.clone()  # (n, nb)
        yd = yd0.reshape(nb, n).T.clone()
        sub = torch.arange(1, ns + 1, **o)
        if shared:
            # One time grid for the whole batch: fold the features of every step into
            # H[i] (n, 3, P) so that a step is one batched matmul (n, 3, P) @ (n, P, nb).
            t_all = (torch.arange(self.n_steps, **o)[:, None] * ns + sub) * h  # (T, ns)
            feats = self._drive_features(t_all, tau)  # (T, ns, P)
            H = torch.einsum("nkr,tkj->tnrj", G[:, 0], feats)  # (T, n, 2, P)
            last = feats[:, None, None, -1, :].expand(-1, n, 1, -1)  # (T, n, 1, P)
            H = torch.cat([H, last], -2).contiguous()
            a0 = self._drive_features(y0.new_zeros(1), tau)[0] @ coef_t  # (n, nb)
        else:
            tau_b = tau.reshape(nb, 1)
            f0 = self._drive_features(y0.new_zeros(nb, 1), tau_b)  # (nb, 1, P)
            a0 = torch.bmm(f0, coef)[:, 0, :].T
        ys, yds, ydds = [y], [yd], [a0 - k1 * y - k2 * yd]
        for i in range(self.n_steps):
            if shared:
                out = torch.bmm(H[i], coef_t)  # (n, 3, nb)
                d1, d2, a_last = out[:, 0], out[:, 1], out[:, 2]
            else:
                f = self._drive_features(((i * ns + sub) * h).expand(nb, ns), tau_b)
                a = torch.bmm(f, coef).permute(2, 0, 1)  # (n, nb, ns) drive per sub-step
                d1 = (G[..., 0] * a).sum(-1)
                d2 = (G[..., 1] * a).sum(-1)
                a_last = a[..., -1]
            y, yd = p11 * y + p12 * yd + d1, p21 * y + p22 * yd + d2
            ys.append(y)
            yds.append(yd)
            ydds.append(a_last - k1 * y - k2 * yd)

        def out_shape(xs: list[Tensor]) -> Tensor:
            return torch.stack(xs, 0).permute(2, 0, 1).reshape(*batch, self.n_steps + 1, n)

        return out_shape(ys), out_shape(yds), out_shape(ydds)

    def _drive_features(self, t: Tensor, tau: Tensor) -> Tensor:
        """Time features of the state-independent acceleration: ``t (..., S)`` with ``tau``
        broadcastable to it -> ``(..., S, 7 + K)``: ``[s^0..s^5 (s <= 1), 1 (s > 1), Phi(z)]``
        with ``s = t / tau``."""
        s = t / tau
        before = (s <= 1.0 + 1e-12).to(t.dtype)
        ones = before
        powers = [ones]
        for _ in range(5):
            powers.append(powers[-1] * s)
        powers = torch.stack(powers, -1)
        return torch.cat([powers, (1.0 - before)[..., None], self.basis(self.phase(t, tau))], -1)

    def _drive_coefficients(
        self, y0: Tensor, yd0: Tensor, weights: Tensor, goal: Tensor, goal_vel: Tensor, tau: Tensor
    ) -> Tensor:
        """Coefficients ``(B..., 7 + K, n)`` such that ``_drive_features(t) @ coef`` is the
        state-independent part ``(alpha_y (beta_y g + tau gd) + f) / tau^2 + gdd`` of the
        acceleration."""
        alpha_y, beta_y, _, _ = self._const(y0)
        b = _quintic_normalised(y0, yd0, goal, goal_vel, tau)  # (B..., 6, n)
        zero = torch.zeros_like(b[..., :1, :])
        b1 = torch.cat([b[..., 1:, :], zero], -2)  # b_{p+1}
        b2 = torch.cat([b[..., 2:, :], zero, zero], -2)  # b_{p+2}
        p = torch.arange(6, dtype=y0.dtype, device=y0.device)[:, None]
        tau2 = tau[..., None, None] ** 2
        poly = (alpha_y * beta_y * b + alpha_y * (p + 1.0) * b1 + (p + 1.0) * (p + 2.0) * b2) / tau2
        after = (alpha_y * beta_y * goal)[..., None, :] / tau2
        force = weights.transpose(-1, -2) / tau2  # (B..., K, n)
        return torch.cat([poly, after, force], -2)

    # ---------------------------------------------------------------- imitation
    @staticmethod
    def derivatives(y_demo: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """Velocity and acceleration of a sampled trajectory by second-order finite differences.

        ``y_demo (B..., T + 1, n) -> (yd, ydd)``, each ``(B..., T + 1, n)`` (central differences
        inside, second-order one-sided at the ends; ``torch.gradient`` with ``edge_order=2``).
        """
        if y_demo.shape[-2] < 3:
            raise ShapeError(
                f"y_demo has shape {tuple(y_demo.shape)}: it needs at least 3 time steps"
            )
        yd = torch.gradient(y_demo, spacing=dt, dim=-2, edge_order=2)[0]
        ydd = torch.gradient(yd, spacing=dt, dim=-2, edge_order=2)[0]
        return yd, ydd

    def boundary_conditions(self, y_demo: Tensor, dt: float) -> dict[str, Tensor]:
        """Start and goal of a demonstration, as :meth:`imitate` sees them.

        ``y_demo (B..., T + 1, n) ->`` ``{"y0", "yd0", "goal", "goal_vel"}`` each ``(B..., n)``
        and ``"tau"`` ``(B...,)`` = the demonstration's duration ``T dt``.
        """
        self._check_vec("y_demo", y_demo)
        yd, _ = self.derivatives(y_demo, dt)
        tau = y_demo.new_full(y_demo.shape[:-2], (y_demo.shape[-2] - 1) * dt)
        return {
            "y0": y_demo[..., 0, :],
            "yd0": yd[..., 0, :],
            "goal": y_demo[..., -1, :],
            "goal_vel": yd[..., -1, :],
            "tau": tau,
        }

    def imitate(self, y_demo: Tensor, dt: float, regularization: float = 1e-10) -> Tensor:
        """Shape weights that reproduce a demonstration (ridge regression on the forcing term).

        The target forcing term is ``f_t = tau^2 ydd - alpha_y (beta_y (g - y) + tau (gd - yd))
        - tau^2 gdd`` along the demonstration (``tau = T dt``, velocities and accelerations from
        :meth:`derivatives`, moving goal from :meth:`boundary_conditions`); the weights minimise
        ``sum_t ||f_t - Phi(z_t)^T v||^2 + regularization * trace(Phi^T Phi)/K * ||v||^2``
        (the ridge is relative to the mean feature energy, so it is scale free).

        To reproduce the demonstration, roll out with the entries of
        :meth:`boundary_conditions`; the weights are valid for any other duration, start and
        goal too (the shape is stored in phase space).

        Args:
            y_demo: demonstration ``(B..., T + 1, n)`` sampled every ``dt`` seconds.
            dt: its sampling interval.
            regularization: relative ridge, >= 0.

        Returns:
            weights ``(B..., n, K)``.
        """
        check_positive("dt", dt)
        check_positive("regularization", regularization, allow_zero=True)
        self._check_vec("y_demo", y_demo)
        bc = self.boundary_conditions(y_demo, dt)
        yd, ydd = self.derivatives(y_demo, dt)
        steps = y_demo.shape[-2]
        tau = bc["tau"]
        t = torch.arange(steps, dtype=y_demo.dtype, device=y_demo.device) * dt
        tb = t.expand(*tau.shape, steps)
        g, gd, gdd = quintic_goal(tb, bc["y0"], bc["yd0"], bc["goal"], bc["goal_vel"], tau)
        alpha_y, beta_y, _, _ = self._const(y_demo)
        tau_ = tau[..., None, None]
        f = tau_**2 * (ydd - gdd) - alpha_y * (beta_y * (g - y_demo) + tau_ * (gd - yd))
        X = self.basis(self.phase(tb, tau[..., None]))  # (B..., S, K)
        gram = X.transpose(-1, -2) @ X  # (B..., K, K)
        K = self.n_weights_per_dim
        scale = gram.diagonal(dim1=-2, dim2=-1).mean(-1)[..., None, None]
        eye = torch.eye(K, dtype=y_demo.dtype, device=y_demo.device)
        rhs = X.transpose(-1, -2) @ f  # (B..., K, n)
        w = torch.linalg.solve(gram + regularization * scale * eye, rhs)
        return w.transpose(-1, -2)


_DMP_PARTS = ("weights", "goal", "goal_vel", "tau")


class DMPParameters:
    """Layout of the flat lower-level parameter vector omega ``(B..., W)`` of a :class:`DMP`.

    The parts a DMP rollout needs are ``"weights" (n, K)``, ``"goal" (n,)``, ``"goal_vel"
    (n,)`` and ``"tau" ()``; a task may add named extra parts (e.g. ``"release_time"``). The
    parts named in ``free`` are stacked, in that order and each flattened row-major (weights
    are joint-major: entry ``j * K + k`` is weight ``k`` of joint ``j``), into omega; all other
    parts are fixed at their defaults.

    Args:
        dmp: the DMP the parameters drive.
        free: the parts in omega, in order (any subset of the DMP parts and the extras).
        extras: extra task parameters, name -> size (an int ``s`` gives shape ``(s,)``, a tuple
            the shape itself, ``()`` a scalar per batch item).
        defaults: name -> value for the fixed parts (and defaults of free ones, used by
            :meth:`default_omega`). Unset: weights, goal, goal velocity and extras zero, tau
            ``dmp.execution_time``.

    Example (ball throwing: 40 weights plus the release time, goal upright, zero velocity)::

        DMPParameters(DMP(4), free=("weights", "release_time"), extras={"release_time": 1})
    """

    def __init__(
        self,
        dmp: DMP,
        free: Iterable[str] = ("weights",),
        extras: Mapping[str, int | Sequence[int]] | None = None,
        defaults: Mapping[str, float | Sequence | Tensor] | None = None,
    ) -> None:
        n, K = dmp.n_dims, dmp.n_weights_per_dim
        self.dmp = dmp
        shapes: dict[str, tuple[int, ...]] = {
            "weights": (n, K),
            "goal": (n,),
            "goal_vel": (n,),
            "tau": (),
        }
        for name, size in (extras or {}).items():
            if name in shapes:
                raise ConfigError(f"extra parameter {name!r} clashes with a DMP parameter")
            shape = (size,) if isinstance(size, int) else tuple(size)
            if any((not isinstance(s, int)) or s < 1 for s in shape):
                raise ConfigError(f"extra parameter {name!r} has invalid size {size!r}")
            shapes[name] = shape
        self.shapes = shapes
        self.free = tuple(free)
        for name in self.free:
            if name not in shapes:
                raise ConfigError(
                    f"free parameter {name!r} is unknown; known: {sorted(shapes)} (declare "
                    "task parameters in extras)"
                )
        if len(set(self.free)) != len(self.free):
            raise ConfigError(f"free={self.free!r} names a parameter twice")
        self.defaults: dict[str, Tensor] = {}
        for name, shape in shapes.items():
            value = (defaults or {}).get(name)
            if value is None:
                value = dmp.execution_time if name == "tau" else 0.0
            t = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
            try:
                t = t.expand(shape).clone()
            except RuntimeError as err:
                raise ConfigError(
                    f"default of {name!r} has shape {tuple(t.shape)}, expected {shape}"
                ) from err
            self.defaults[name] = t
        for name in (defaults or {}).keys():
            if name not in shapes:
                raise ConfigError(f"default given for unknown parameter {name!r}")
        self.slices: dict[str, slice] = {}
        start = 0
        for name in self.free:
            size = math.prod(shapes[name])
            self.slices[name] = slice(start, start + size)
            start += size
        self.omega_dim = start

    @property
    def names(self) -> list[str]:
        """A readable name for each of the ``W`` omega entries, e.g. ``"weights[1,3]"``."""
        out: list[str] = []
        for name in self.free:
            shape = self.shapes[name]
            if shape == ():
                out.append(name)
                continue
            for idx in torch.cartesian_prod(*(torch.arange(s) for s in shape)).reshape(
                -1, len(shape)
            ):
                out.append(f"{name}[{','.join(str(int(i)) for i in idx)}]")
        return out

    def from_omega(self, omega: Tensor) -> dict[str, Tensor]:
        """Split omega ``(B..., W)`` into every part, each ``(B..., *shape)`` (fixed parts are
        the defaults, expanded to ``B...`` without copying), in omega's dtype and device."""
        if omega.dim() < 1 or omega.shape[-1] != self.omega_dim:
            raise ShapeError(
                f"omega has shape {tuple(omega.shape)}, expected (B..., {self.omega_dim})"
            )
        batch = omega.shape[:-1]
        out: dict[str, Tensor] = {}
        for name, shape in self.shapes.items():
            if name in self.slices:
                out[name] = omega[..., self.slices[name]].reshape(tuple(batch) + tuple(shape))
            else:
                d = self.defaults[name].to(dtype=omega.dtype, device=omega.device)
                out[name] = d.expand(*batch, *shape)
        return out

    def to_omega(self, params: Mapping[str, Tensor]) -> Tensor:
        """Stack the free parts ``params[name] (B..., *shape)`` into omega ``(B..., W)``.

        Fixed parts in ``params`` are ignored (so ``to_omega(from_omega(w)) == w``); batch
        shapes broadcast; dtype and device follow the first free part.
        """
        for name in params:
            if name not in self.shapes:
                raise ConfigError(f"unknown parameter {name!r}; known: {sorted(self.shapes)}")
        missing = [name for name in self.free if name not in params]
        if missing:
            raise ConfigError(f"to_omega needs the free parameters {missing!r}")
        if not self.free:
            raise ConfigError("the layout has no free parameters: omega is empty")
        parts, batches = [], []
        ref = torch.as_tensor(params[self.free[0]])
        for name in self.free:
            x = torch.as_tensor(params[name], dtype=ref.dtype, device=ref.device)
            shape = self.shapes[name]
            if x.dim() < len(shape) or tuple(x.shape[x.dim() - len(shape) :]) != shape:
                want = ", ".join(str(s) for s in shape)
                raise ShapeError(
                    f"{name} has shape {tuple(x.shape)}, expected (B...{', ' if want else ''}"
                    f"{want})"
                )
            batches.append(x.shape[: x.dim() - len(shape)])
            parts.append(x)
        try:
            batch = torch.broadcast_shapes(*batches)
        except RuntimeError as err:
            raise ShapeError(
                f"batch shapes {[tuple(b) for b in batches]} do not broadcast"
            ) from err
        flat = [
            x.expand(torch.Size([*batch, *self.shapes[name]])).reshape(*batch, -1)
            for name, x in zip(self.free, parts, strict=True)
        ]
        return torch.cat(flat, -1)

    def default_omega(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """omega ``(W,)`` made of the defaults of the free parts."""
        return self.to_omega(
            {n: self.defaults[n].to(dtype=dtype, device=device) for n in self.free}
        )

    def rollout(
        self, omega: Tensor, y0: Tensor, yd0: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Desired trajectory for omega ``(B..., W)`` from ``y0 (B..., n)``: see
        :meth:`DMP.rollout`; returns ``(y, yd, ydd)`` each ``(B..., T + 1, n)``."""
        p = self.from_omega(omega)
        return self.dmp.rollout(
            y0.to(dtype=omega.dtype, device=omega.device),
            None if yd0 is None else yd0.to(dtype=omega.dtype, device=omega.device),
            p["weights"],
            p["goal"],
            p["goal_vel"],
            p["tau"],
        )
