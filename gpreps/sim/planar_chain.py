r"""Rigid-body dynamics of an n-link planar chain, batched in torch (the throwing robot).

The chain stands on a fixed base: joint 1 (the ankle) is a revolute joint fixed to the world
at the origin, joint ``i + 1`` joins link ``i`` and link ``i + 1``. Link ``i`` is a uniform rod
of length ``l_i`` and mass ``m_i`` (centroidal inertia ``m_i l_i^2 / 12``). Gravity ``g`` acts
along ``-y``.

Conventions
-----------
* Frame: ``x`` forward (horizontal), ``y`` up; angles and torques counter-clockwise positive
  (rotation about ``+z`` = out of the page). This is the frame of a URDF chain with revolute
  joints about ``z`` (``tests/sim/urdf.py`` writes one; PyBullet checks this module against it).
* ``q`` are *relative* joint angles; the absolute angle of link ``i`` from the vertical is
  ``theta_i = q_1 + ... + q_i``; ``q = 0`` is the chain standing straight up. Link ``i``
  points along ``u_i = (-sin theta_i, cos theta_i)``, so a positive ``q_1`` leans the chain
  towards ``-x``.
* ``tau_i`` is the torque joint ``i`` applies to link ``i`` (and ``-tau_i`` to link
  ``i - 1``; for ``i = 1`` the reaction goes into the foot / ground).

Equations of motion ``M(q) qdd + C(q, qd) qd + g(q) + d qd = tau`` with

.. math::

    M = \sum_i m_i J_{v,i}^T J_{v,i} + I_i J_{\omega,i}^T J_{\omega,i}, \qquad
    C qd + g = \sum_i m_i J_{v,i}^T (\dot J_{v,i} qd - \mathbf g),

``J_{v,i}`` the Jacobian of link ``i``'s centre of mass, ``J_{omega,i} = [1 .. 1 0 .. 0]``
(``i`` ones) and ``\mathbf g = (0, -g)``.

Ground reaction and centre of pressure
--------------------------------------
The foot is massless and fixed to the ground with the ankle at ``(0, 0)``. Newton-Euler for the
whole chain gives the force ``F = sum_i m_i (a_i - g)`` and the moment about the ankle
``tau_base = sum_i [m_i r_i x (a_i - g) + I_i alpha_i]`` that the foot (hence the ground)
exerts on link 1 (``a_i``, ``r_i`` the CoM acceleration and position, ``alpha_i`` the angular
acceleration of link ``i``). ``tau_base`` is the first joint torque without damping: the
torque the foot must supply at the ankle. The ground's pressure on the sole is equivalent to
the force ``F`` acting at the centre of pressure ``(x_cop, -h)`` (``h`` = ankle height above the
sole) with no moment; its moment about the ankle is ``x_cop F_y + h F_x = tau_base``, so

.. math::

    x_{cop} = (\tau_{base} - h F_x) / F_y \quad (= \tau_{ankle} / F_y \text{ for } h = 0).

Its common 3-D form ``x_cop = -tau_ankle / F_z`` is written in the 3-D convention (``z`` up,
torque about the lateral axis ``y``, which points *into* the page for ``x`` forward and ``z``
up, i.e. clockwise-positive in our plane), and it is the same number. Check: a chain held
still with its centre of mass at ``x_com > 0`` needs ``tau_ankle = +W x_com`` (counter-
clockwise, against gravity's clockwise moment) and has its CoP under the CoM,
``x_cop = x_com``.

Integration
-----------
:meth:`PlanarChain.step` holds the torque over ``dt`` and integrates with ``substeps`` classical
RK4 steps (default) or semi-implicit Euler steps. For the throwing chain (lengths [0.5, 0.5,
1, 1] m, masses [17.5, 17.5, 26.5, 8.5] kg) falling freely (no torque) from slightly off
upright for 2 s, RK4 with ``dt = 0.01`` keeps the total energy within 0.1 % of its initial
value (769 J) with 3 substeps (0.07 %) and with the default 4 substeps (0.02 %, i.e. 0.15 J,
0.01 % of the 1460 J peak kinetic energy); semi-implicit Euler drifts by tens of percent at
these step sizes and is only there for cheap, slow motions.

Symbols
-------

=========  =============================================================
``n``      number of links / joints
``B...``   any leading batch shape
``q``      joint angles ``(B..., n)`` [rad]; ``qd``, ``qdd`` rates
``tau``    joint torques ``(B..., n)`` [N m]
``M``      joint-space mass matrix ``(B..., n, n)``
=========  =============================================================
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from gpreps.errors import ConfigError, ShapeError

__all__ = ["PlanarChain"]


def _spd_solve(M: Tensor, b: Tensor) -> Tensor:
    """Solve ``M x = b`` for symmetric positive definite ``M (B..., n, n)``, ``b (B..., n)``.

    On the CPU and for small ``n`` an unrolled Cholesky factorisation in elementwise ops (a
    loop over the ``n`` joints, vectorised over the batch): batched LAPACK calls on 4 x 4
    systems are slower for large batches and, on a busy machine, their OpenMP threads can
    stall single calls by milliseconds. Elsewhere ``torch.linalg.solve_ex`` (no error-check
    sync; ``M`` is positive definite).
    """
    n = M.shape[-1]
    if n > 6 or M.device.type != "cpu":
        return torch.linalg.solve_ex(M, b[..., None])[0][..., 0]
    L: list[list[Tensor]] = [[M[..., 0, 0]] * n for _ in range(n)]
    inv_d: list[Tensor] = []
    for j in range(n):
        s = M[..., j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        inv_d.append(torch.rsqrt(s))
        for i in range(j + 1, n):
            s = M[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv_d[j]
    y: list[Tensor] = []
    for i in range(n):  # L y = b
        s = b[..., i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y.append(s * inv_d[i])
    x: list[Tensor] = [y[0]] * n
    for i in reversed(range(n)):  # L^T x = y
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s * inv_d[i]
    return torch.stack(x, -1)


def _cross2(r: Tensor, f: Tensor) -> Tensor:
    """z-component of the planar cross product ``r x f``: ``(..., 2), (..., 2) -> (...)``."""
    return r[..., 0] * f[..., 1] - r[..., 1] * f[..., 0]


class PlanarChain:
    """An n-link planar chain on a fixed base (see the module docstring for conventions).

    Args:
        lengths: link lengths ``(n,)`` [m], > 0.
        masses: link masses ``(n,)`` [kg], > 0.
        gravity: gravitational acceleration [m/s^2] along ``-y``, >= 0.
        damping: viscous joint damping, scalar or ``(n,)`` [N m s/rad], >= 0.

    Parameters are stored on the CPU in float64; every method computes in the dtype and on the
    device of its ``q`` argument.
    """

    def __init__(
        self,
        lengths: Sequence[float] | Tensor,
        masses: Sequence[float] | Tensor,
        gravity: float = 9.81,
        damping: float | Sequence[float] | Tensor = 0.0,
    ) -> None:
        lengths = torch.as_tensor(lengths, dtype=torch.float64).detach().cpu().flatten()
        masses = torch.as_tensor(masses, dtype=torch.float64).detach().cpu().flatten()
        n = lengths.numel()
        if n < 1:
            raise ConfigError("lengths is empty: a chain needs at least one link")
        if masses.numel() != n:
            raise ConfigError(f"masses has {masses.numel()} entries, lengths has {n}")
        if not bool((lengths > 0).all()) or not bool(torch.isfinite(lengths).all()):
            raise ConfigError(f"lengths={lengths.tolist()!r} must all be finite and > 0")
        if not bool((masses > 0).all()) or not bool(torch.isfinite(masses).all()):
            raise ConfigError(f"masses={masses.tolist()!r} must all be finite and > 0")
        if not gravity >= 0:
            raise ConfigError(f"gravity={gravity!r} is out of range: it must be >= 0")
        damping_t = torch.as_tensor(damping, dtype=torch.float64).detach().cpu()
        if damping_t.dim() == 0:
            damping_t = damping_t.expand(n).clone()
        if damping_t.shape != (n,) or not bool((damping_t >= 0).all()):
            raise ConfigError(f"damping={damping!r} must be a scalar or ({n},) and >= 0")
        self.n = n
        self.lengths = lengths
        self.masses = masses
        self.gravity = float(gravity)
        self.damping = damping_t
        self.inertias = masses * lengths**2 / 12.0  # about each link's centre of mass
        # W[i, j]: distance along link j of link i's centre of mass chain (l_j for j < i,
        # l_i / 2 for j = i, 0 for j > i), so that r_i = sum_j W[i, j] u_j.
        W = torch.tril(lengths.expand(n, n), diagonal=-1) + torch.diag(lengths / 2)
        self._W = W
        # Wk[i, j, k] = W[i, j] [j >= k]: the CoM Jacobian of link i is
        # Jv[i, :, k] = sum_j Wk[i, j, k] du_j (du_j = d u_j / d theta_j).
        self._Wk = W[:, :, None] * torch.tril(torch.ones(n, n, dtype=torch.float64))[None]
        # Mass-weighted stack for the hot path: Wm[k * n + i, j] = sqrt(m_i) Wk[i, j, k], so
        # X = (Wm @ du).reshape(n, 2 n) has rows sqrt(m_i) Jv_i[:, k] and M = X X^T + M_rot.
        self._Wm = (masses.sqrt()[:, None, None] * self._Wk).permute(2, 0, 1).reshape(n * n, n)
        # Rotational part of M: sum over links i >= max(k, l) of I_i.
        rev = torch.flip(torch.cumsum(torch.flip(self.inertias, [0]), 0), [0])  # sum_{i>=k}
        idx = torch.arange(n)
        self._M_rot = rev[torch.maximum(idx[:, None], idx[None, :])]
        self._cache: dict = {}

    @property
    def total_mass(self) -> float:
        """Sum of the link masses [kg]."""
        return float(self.masses.sum())

    # ------------------------------------------------------------------ helpers
    def _p(self, ref: Tensor) -> dict[str, Tensor]:
        """Parameters in ``ref``'s dtype and device (cached)."""
        key = (ref.dtype, ref.device)
        if key not in self._cache:
            o = {"dtype": ref.dtype, "device": ref.device}
            self._cache[key] = {
                "l": self.lengths.to(**o),
                "m": self.masses.to(**o),
                "I": self.inertias.to(**o),
                "W": self._W.to(**o),
                "Wk": self._Wk.to(**o),
                "Wm": self._Wm.to(**o),
                "sqrt_m": self.masses.sqrt().to(**o),
                "g_up": torch.tensor([0.0, self.gravity], **o),
                "M_rot": self._M_rot.to(**o),
                "d": self.damping.to(**o),
            }
        return self._cache[key]

    def _check(self, name: str, x: Tensor) -> None:
        if not isinstance(x, Tensor):
            raise ShapeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() < 1 or x.shape[-1] != self.n:
            raise ShapeError(f"{name} has shape {tuple(x.shape)}, expected (B..., {self.n})")

    def _dirs(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Link directions ``u_i`` and their derivatives ``du_i / dtheta_i``: ``(B..., n, 2)``."""
        theta = torch.cumsum(q, -1)
        s, c = torch.sin(theta), torch.cos(theta)
        return torch.stack([-s, c], -1), torch.stack([-c, -s], -1)

    def _com_jacobians(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(Jv (B..., n_link, 2, n_joint), u (B..., n, 2))``."""
        u, du = self._dirs(q)
        return torch.einsum("ijk,...ja->...iak", self._p(q)["Wk"], du), u

    @staticmethod
    def _left(W: Tensor, A: Tensor) -> Tensor:
        """``W @ A`` for a constant ``W (r, n)`` and a batch ``A (B..., n, 2)``, as one large
        matrix product (``A^T W^T``, whose batch torch folds into the rows) rather than a
        batch of tiny ones, which is several times slower on the rollout's 10^4 particles."""
        n = A.shape[-2]
        out = A.transpose(-1, -2).reshape(-1, n) @ W.T  # (B * 2, r)
        return out.reshape(*A.shape[:-2], A.shape[-1], W.shape[0]).transpose(-1, -2)

    def _centripetal(self, u: Tensor, qd: Tensor) -> Tensor:
        """CoM accelerations at ``qdd = 0``: ``-sum_j W[i, j] u_j omega_j^2``, ``(B..., n, 2)``."""
        omega = torch.cumsum(qd, -1)
        return -self._left(self._p(u)["W"], u * (omega * omega)[..., None])

    def _weighted_jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``X (B..., n_joint, 2 n_link)`` with ``X[..., k, 2 i + a] = sqrt(m_i) Jv_i[a, k]``
        and the link directions ``u (B..., n, 2)``; ``M = X X^T + M_rot``."""
        u, du = self._dirs(q)
        X = self._left(self._p(q)["Wm"], du).reshape(*q.shape[:-1], self.n, 2 * self.n)
        return X, u

    def _bias_acc(self, u: Tensor, qd: Tensor) -> Tensor:
        """``a (B..., 2 n_link)``: ``sqrt(m_i) (a_i - g)`` at ``qdd = 0``, so that the bias
        torques ``C qd + g = X a``."""
        p = self._p(u)
        acc = self._centripetal(u, qd) + p["g_up"]  # a_i - g at qdd = 0
        return (p["sqrt_m"][:, None] * acc).reshape(*acc.shape[:-2], 2 * self.n)

    def _mass_and_bias(self, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(M (B..., n, n), C qd + g (B..., n), X)`` in a few batched matmuls."""
        X, u = self._weighted_jacobian(q)
        M = X @ X.transpose(-1, -2) + self._p(q)["M_rot"]
        bias = (self._bias_acc(u, qd)[..., None, :] @ X.transpose(-1, -2))[..., 0, :]
        return M, bias, X

    # --------------------------------------------------------------- kinematics
    def forward_kinematics(self, q: Tensor) -> Tensor:
        """Joint and tip positions: ``q (B..., n) -> (B..., n + 1, 2)``; row 0 is the base
        joint (origin), row ``i`` the joint at the top of link ``i``, row ``n`` the tip."""
        self._check("q", q)
        u, _ = self._dirs(q)
        seg = self._p(q)["l"][:, None] * u
        pts = torch.cumsum(seg, -2)
        return torch.cat([torch.zeros_like(pts[..., :1, :]), pts], -2)

    def com_positions(self, q: Tensor) -> Tensor:
        """Centre of mass of every link: ``q (B..., n) -> (B..., n, 2)``."""
        self._check("q", q)
        u, _ = self._dirs(q)
        return torch.einsum("ij,...ja->...ia", self._p(q)["W"], u)

    def centre_of_mass(self, q: Tensor) -> Tensor:
        """Centre of mass of the whole chain: ``q (B..., n) -> (B..., 2)``."""
        m = self._p(q)["m"]
        return torch.einsum("i,...ia->...a", m, self.com_positions(q)) / m.sum()

    def tip_position(self, q: Tensor) -> Tensor:
        """Tip (end of the last link, the hand): ``(B..., n) -> (B..., 2)``."""
        return self.forward_kinematics(q)[..., -1, :]

    def tip_velocity(self, q: Tensor, qd: Tensor) -> Tensor:
        """Tip velocity: ``q, qd (B..., n) -> (B..., 2)``."""
        self._check("q", q)
        self._check("qd", qd)
        _, du = self._dirs(q)
        omega = torch.cumsum(qd, -1)
        return torch.einsum("j,...ja->...a", self._p(q)["l"], du * omega[..., None])

    def com_velocities(self, q: Tensor, qd: Tensor) -> Tensor:
        """CoM velocity of every link: ``(B..., n), (B..., n) -> (B..., n, 2)``."""
        self._check("qd", qd)
        Jv, _ = self._com_jacobians(q)
        return torch.einsum("...iak,...k->...ia", Jv, qd)

    def com_jacobians(self, q: Tensor) -> Tensor:
        """Jacobians of the link centres of mass: ``q (B..., n) -> (B..., n_link, 2, n)``."""
        self._check("q", q)
        return self._com_jacobians(q)[0]

    # ------------------------------------------------------------------ dynamics
    def mass_matrix(self, q: Tensor) -> Tensor:
        """Joint-space inertia ``M(q) = sum_i m_i Jv_i^T Jv_i + I_i Jw_i^T Jw_i``: ``(B..., n)
        -> (B..., n, n)`` (symmetric positive definite)."""
        self._check("q", q)
        X, _ = self._weighted_jacobian(q)
        return X @ X.transpose(-1, -2) + self._p(q)["M_rot"]

    def bias_forces(self, q: Tensor, qd: Tensor) -> Tensor:
        """Coriolis, centrifugal and gravity torques ``C(q, qd) qd + g(q) = sum_i m_i Jv_i^T
        (Jvdot_i qd - g)``: ``(B..., n) x 2 -> (B..., n)``."""
        self._check("q", q)
        self._check("qd", qd)
        return self._mass_and_bias(q, qd)[1]

    def gravity_torques(self, q: Tensor) -> Tensor:
        """Gravity torques ``g(q) = dV/dq`` (the torques that hold the chain still):
        ``(B..., n) -> (B..., n)``."""
        self._check("q", q)
        Jv, _ = self._com_jacobians(q)
        m = self._p(q)["m"]
        return self.gravity * torch.einsum("i,...ik->...k", m, Jv[..., 1, :])

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Joint torques ``tau = M qdd + C qd + g + d qd`` for an acceleration ``qdd``:
        ``(B..., n) x 3 -> (B..., n)``."""
        self._check("q", q)
        self._check("qd", qd)
        self._check("qdd", qdd)
        # tau = X (X^T qdd + a) + M_rot qdd + d qd with M = X X^T + M_rot, bias = X a: two
        # matrix-vector products per particle instead of forming M (the rollout's hot path)
        p = self._p(q)
        X, u = self._weighted_jacobian(q)
        v = (X * qdd[..., None]).sum(-2) + self._bias_acc(u, qd)  # (B..., 2 n), elementwise
        tau = (X * v[..., None, :]).sum(-1)
        return tau + qdd @ p["M_rot"].T + p["d"] * qd

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """Joint accelerations ``qdd = M^{-1} (tau - C qd - g - d qd)``: ``(B..., n) -> (B...,
        n)`` (``q``, ``qd`` and ``tau`` broadcast)."""
        self._check("q", q)
        self._check("qd", qd)
        self._check("tau", tau)
        M, bias, _ = self._mass_and_bias(q, qd)
        rhs = tau - bias - self._p(q)["d"] * qd
        M, rhs = torch.broadcast_tensors(M, rhs[..., None])
        return _spd_solve(M, rhs[..., 0])

    def step(
        self,
        q: Tensor,
        qd: Tensor,
        tau: Tensor,
        dt: float,
        substeps: int = 4,
        method: str = "rk4",
    ) -> tuple[Tensor, Tensor]:
        """Advance the state by ``dt`` with the torque ``tau`` held constant.

        Args:
            q, qd: state ``(B..., n)``.
            tau: joint torques ``(B..., n)``.
            dt: time step [s], > 0.
            substeps: integration steps of ``dt / substeps`` each, >= 1.
            method: ``"rk4"`` (classical Runge-Kutta) or ``"semi_implicit_euler"``
                (``qd += h qdd; q += h qd``).

        Returns:
            ``(q, qd)`` after ``dt``, each ``(B..., n)``.
        """
        if not dt > 0:
            raise ConfigError(f"dt={dt!r} is out of range: it must be > 0")
        if not isinstance(substeps, int) or substeps < 1:
            raise ConfigError(f"substeps={substeps!r} must be an integer >= 1")
        if method not in ("rk4", "semi_implicit_euler"):
            raise ConfigError(f"method={method!r} is unknown: use 'rk4' or 'semi_implicit_euler'")
        h = dt / substeps
        fd = self.forward_dynamics
        for _ in range(substeps):
            if method == "rk4":
                a1 = fd(q, qd, tau)
                q2, v2 = q + 0.5 * h * qd, qd + 0.5 * h * a1
                a2 = fd(q2, v2, tau)
                q3, v3 = q + 0.5 * h * v2, qd + 0.5 * h * a2
                a3 = fd(q3, v3, tau)
                q4, v4 = q + h * v3, qd + h * a3
                a4 = fd(q4, v4, tau)
                q = q + (h / 6.0) * (qd + 2.0 * v2 + 2.0 * v3 + v4)
                qd = qd + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            else:
                qd = qd + h * fd(q, qd, tau)
                q = q + h * qd
        return q, qd

    # ------------------------------------------------------------------- energy
    def kinetic_energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """``0.5 qd^T M qd``: ``(B..., n) x 2 -> (B...,)``."""
        self._check("qd", qd)
        M = self.mass_matrix(q)
        return 0.5 * torch.einsum("...k,...kl,...l->...", qd, M, qd)

    def potential_energy(self, q: Tensor) -> Tensor:
        """``sum_i m_i g y_i`` (zero at the height of the base joint): ``(B..., n) -> (B...,)``."""
        m = self._p(q)["m"]
        return self.gravity * torch.einsum("i,...i->...", m, self.com_positions(q)[..., 1])

    def energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """Total mechanical energy, kinetic + potential: ``(B..., n) x 2 -> (B...,)``."""
        return self.kinetic_energy(q, qd) + self.potential_energy(q)

    # ------------------------------------------------------ ground reaction / CoP
    def ground_reaction(self, q: Tensor, qd: Tensor, qdd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Force and moment the ground (through the fixed foot) exerts on link 1 at the ankle.

        Newton-Euler on the whole chain: ``F = sum_i m_i (a_i - g)``, ``tau_base = sum_i
        [m_i r_i x (a_i - g) + I_i alpha_i]`` about the ankle (counter-clockwise positive).
        ``tau_base`` equals the first joint torque of :meth:`inverse_dynamics` without damping.

        Args:
            q, qd, qdd: ``(B..., n)``.

        Returns:
            ``(F_x, F_y, tau_base)``, each ``(B...,)``.
        """
        self._check("q", q)
        self._check("qd", qd)
        self._check("qdd", qdd)
        p = self._p(q)
        X, u = self._weighted_jacobian(q)
        n = self.n
        # sqrt(m_i) (a_i - g): CoM accelerations Jv_i qdd + centripetal, minus gravity
        acc = (qdd[..., None, :] @ X).reshape(*X.shape[:-2], n, 2)
        acc = acc + p["sqrt_m"][:, None] * (self._centripetal(u, qd) + p["g_up"])
        force = (p["sqrt_m"][:, None] * acc).sum(-2)
        r = p["W"] @ u  # CoM positions
        alpha = torch.cumsum(qdd, -1)
        moment = (p["sqrt_m"] * _cross2(r, acc)).sum(-1) + (p["I"] * alpha).sum(-1)
        return force[..., 0], force[..., 1], moment

    def centre_of_pressure(
        self, q: Tensor, qd: Tensor, qdd: Tensor, ankle_height: float = 0.0
    ) -> Tensor:
        """x-coordinate of the centre of pressure under the foot, relative to the ankle.

        ``x_cop = (tau_base - h F_x) / F_y`` (``h`` = ``ankle_height`` above the sole); with
        ``h = 0`` this is the 3-D form ``-tau_ankle / F_z`` (see the module docstring for the sign
        conventions). Positive is forward (``+x``). Where ``F_y <= 0`` the foot would lift off
        and the value is meaningless (``inf`` at ``F_y = 0``); callers treat that as a fall.

        Args:
            q, qd, qdd: ``(B..., n)``.
            ankle_height: height of the ankle joint above the sole [m].

        Returns:
            ``(B...,)``.
        """
        fx, fy, tau = self.ground_reaction(q, qd, qdd)
        return (tau - ankle_height * fx) / fy
