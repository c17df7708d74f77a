"""Balancing a 4-link planar pendulum (paper Table 2): one context-free skill, state feedback.

The system is the planar chain of the throwing task (:class:`gpreps.sim.planar_chain.PlanarChain`)
on a free pivot: joint 1 is a revolute joint fixed to the world (no foot, no balance measure),
every joint is driven. Upright (``q = 0``) is an unstable equilibrium that needs no torque.

An episode (``conf/task/pendulum.yaml``):

* start: ``q_0 ~ N(0, start_std^2 I)`` (relative joint angles, rad; drawn from the episode's
  generator), ``qd_0 = 0``;
* every ``control_dt`` the lower-level policy, a linear state-feedback controller on
  ``x = [q, qd]`` (8), applies ``u = sat(K x (+ k))`` held for the step (RK4, ``substeps``);
  ``sat`` is ``u_max sin(v / u_max)`` (``saturation: sin``, PILCO's squashing, so every learner
  faces the controller PILCO predicts exactly), ``clip`` or ``none``;
* the pendulum has fallen (flag ``fell``) once a link's absolute angle from the vertical
  exceeds ``fall_angle``: the episode stops there (the state is frozen, no more torque, as a
  real pendulum caught by its safety stops);
* reward ``R = -sum_{t=1..T} c_t`` with ``c_t = x_t^T Q x_t`` while upright and ``fall_cost``
  for every state from the fall on (a fall then costs what a hanging, swinging chain would);
  ``error`` the RMS joint angle over the episode (rad).

omega is the gain matrix ``K (4, 8)`` row-major (32), with ``offset: true`` followed by ``k``
(4). The context is empty (C = 0): ``eval_contexts()`` holds ``eval_starts`` empty rows, and
the Trainer's fixed evaluation generator draws their start states, the same at every evaluation
of a run.

Forward model (GPREPS, ``conf/model/pendulum.yaml``): one node ``dynamics`` ``(x_t, u_t) ->
x_{t+1}`` learned from the steps before a fall. PILCO (:mod:`gpreps.learners.pilco`; its dynamics
GP: :mod:`gpreps.sources.pilco`) uses the same node data and the state-feedback attributes
below (``state_dim``, ``start_mean``, ``start_cov``, ``Q``, ``gains``).

Outcome fields (``B`` episodes, ``T`` steps): ``q``, ``qd`` ``(B, T+1, 4)``, ``u`` ``(B, T, 4)``,
``alive`` ``(B, T+1)`` (1 while every link has stayed within ``fall_angle``), ``fell`` ``(B,)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from gpreps.errors import ConfigError
from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.sim.planar_chain import PlanarChain
from gpreps.tasks.base import ModelBasedTask, Outcome

SATURATIONS = ("sin", "clip", "none")


class PendulumTask(ModelBasedTask):
    model_nodes = ("dynamics",)
    batch_execution = False  # the start state is drawn from the episode's generator

    def __init__(
        self,
        lengths: Sequence[float] = (0.5, 0.5, 0.5, 0.5),
        masses: Sequence[float] = (25.0, 20.0, 15.0, 10.0),
        gravity: float = 9.81,
        damping: float = 10.0,
        control_dt: float = 0.05,
        substeps: int = 4,
        duration: float = 3.0,
        torque_limit: Sequence[float] = (600.0, 400.0, 250.0, 100.0),
        saturation: str = "sin",
        fall_angle: float = 1.0,
        fall_cost: float = 10.0,
        start_std: float = 0.1,
        Q: Sequence = (1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 0.1),
        offset: bool = False,
        initial_gain_std: Sequence[float] = (100.0, 10.0),
        initial_offset_std: float = 10.0,
        eval_starts: int = 20,
    ) -> None:
        super().__init__([], [], [], eval_grid=[])
        self.chain = PlanarChain(lengths, masses, gravity, damping)
        self.n = self.chain.n
        for name, v in (("control_dt", control_dt), ("duration", duration)):
            if not (float(v) > 0 and math.isfinite(float(v))):
                raise ConfigError(f"{name}={v!r} must be a finite number > 0")
        self.control_dt = float(control_dt)
        self.substeps = int(substeps)
        if self.substeps < 1:
            raise ConfigError(f"substeps={substeps!r} must be an integer >= 1")
        self.steps = int(round(float(duration) / self.control_dt))
        if self.steps < 1:
            raise ConfigError(f"duration={duration!r} is shorter than control_dt={control_dt!r}")
        self.episode_duration = self.steps * self.control_dt
        self.torque_limit = torch.as_tensor([float(v) for v in torque_limit], dtype=torch.float64)
        if self.torque_limit.shape != (self.n,) or not bool((self.torque_limit > 0).all()):
            raise ConfigError(
                f"torque_limit={list(torque_limit)!r} must hold {self.n} numbers > 0 (N m)"
            )
        if saturation not in SATURATIONS:
            raise ConfigError(f"saturation={saturation!r} is unknown: use one of {SATURATIONS}")
        self.saturation = saturation
        if not 0 < float(fall_angle) <= math.pi:
            raise ConfigError(f"fall_angle={fall_angle!r} must be in (0, pi] rad")
        self.fall_angle = float(fall_angle)
        if not (float(fall_cost) >= 0 and math.isfinite(float(fall_cost))):
            raise ConfigError(f"fall_cost={fall_cost!r} must be a finite number >= 0")
        self.fall_cost = float(fall_cost)
        if not float(start_std) >= 0:
            raise ConfigError(f"start_std={start_std!r} must be >= 0 (rad)")
        self.start_std = float(start_std)
        self.Q = self._cost_matrix(Q, 2 * self.n)
        self.offset = bool(offset)
        gs = [float(v) for v in initial_gain_std]
        if len(gs) != 2 or not all(v > 0 and math.isfinite(v) for v in gs):
            raise ConfigError(
                f"initial_gain_std={list(initial_gain_std)!r} must be [angle gain std (N m/rad), "
                "velocity gain std (N m s/rad)], both > 0"
            )
        std = torch.tensor([gs[0]] * self.n + [gs[1]] * self.n, dtype=torch.float64)
        std = std.expand(self.n, 2 * self.n).reshape(-1)
        if self.offset:
            if not float(initial_offset_std) > 0:
                raise ConfigError(f"initial_offset_std={initial_offset_std!r} must be > 0 (N m)")
            std = torch.cat([std, torch.full((self.n,), float(initial_offset_std))])
        self.initial_std = std.to(torch.float64)
        if int(eval_starts) < 1:
            raise ConfigError(f"eval_starts={eval_starts!r} must be >= 1")
        self.eval_starts = int(eval_starts)

    @staticmethod
    def _cost_matrix(Q, dim: int) -> torch.Tensor:
        """Q from a diagonal (dim,) or a full (dim, dim) list; symmetric positive semi-definite."""
        try:
            Qt = torch.as_tensor(
                [list(map(float, r)) if isinstance(r, Sequence) else float(r) for r in Q],
                dtype=torch.float64,
            )
        except (TypeError, ValueError) as e:
            raise ConfigError(f"Q={Q!r} must be numbers: a diagonal ({dim}) or a matrix") from e
        if Qt.shape == (dim,):
            Qt = torch.diag(Qt)
        if Qt.shape != (dim, dim) or not bool(torch.isfinite(Qt).all()):
            raise ConfigError(
                f"Q has shape {tuple(Qt.shape)} (or non-finite entries): expected the diagonal "
                f"({dim},) or the matrix ({dim}, {dim}) of finite numbers"
            )
        if not torch.allclose(Qt, Qt.T, atol=1e-12):
            raise ConfigError(f"Q={Qt.tolist()} is not symmetric")
        low = float(torch.linalg.eigvalsh(Qt).min())
        if low < -1e-10 * max(1.0, float(Qt.abs().max())):
            raise ConfigError(
                f"Q is not positive semi-definite (smallest eigenvalue {low:.3g}): the reward "
                "-x^T Q x must never be positive"
            )
        return Qt

    # -- sizes and the controller --------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return 2 * self.n

    @property
    def action_dim(self) -> int:
        return self.n

    @property
    def omega_dim(self) -> int:
        return self.n * 2 * self.n + (self.n if self.offset else 0)

    def gains(self, omegas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``K (..., 4, 8)`` and ``k (..., 4)`` (zeros without ``offset``) of ``omegas``."""
        self.check_omegas(omegas)
        n, D = self.n, 2 * self.n
        K = omegas[..., : n * D].reshape(*omegas.shape[:-1], n, D)
        k = omegas[..., n * D :] if self.offset else omegas.new_zeros(*omegas.shape[:-1], n)
        return K, k

    def saturate(self, v: torch.Tensor) -> torch.Tensor:
        """The torque ``u = sat(v)`` actually applied (``saturation``)."""
        u_max = self.torque_limit.to(v)
        if self.saturation == "sin":
            return u_max * torch.sin(v / u_max)
        if self.saturation == "clip":
            return torch.maximum(torch.minimum(v, u_max), -u_max)
        return v

    def control(self, x: torch.Tensor, K: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """``u = sat(K x + k)``: ``x (B..., 8)``, ``K (B..., 4, 8)``, ``k (B..., 4)``."""
        return self.saturate((K @ x[..., None])[..., 0] + k)

    def initial_policy(self) -> LinearGaussianPolicy:
        """Zero gains (the pendulum falls), explored per gain in physical units: a random policy."""
        return LinearGaussianPolicy.isotropic(
            torch.zeros(self.omega_dim, dtype=torch.float64), self.initial_std, context_dim=0
        )

    # -- start states ----------------------------------------------------------------------
    @property
    def start_mean(self) -> torch.Tensor:
        return torch.zeros(self.state_dim, dtype=torch.float64)

    @property
    def start_cov(self) -> torch.Tensor:
        var = torch.tensor([self.start_std**2] * self.n + [0.0] * self.n, dtype=torch.float64)
        return torch.diag(var)

    def sample_starts(self, shape: tuple[int, ...], generator=None, dtype=torch.float64):
        """Start states ``(*shape, 8)``: angles ``N(0, start_std^2)``, velocities 0."""
        q = self.start_std * torch.randn(*shape, self.n, generator=generator, dtype=torch.float64)
        return torch.cat([q, torch.zeros_like(q)], -1).to(dtype)

    def eval_contexts(self) -> torch.Tensor:
        """``eval_starts`` empty contexts (C = 0): the evaluation averages over start states."""
        return torch.zeros(self.eval_starts, 0, dtype=torch.float64)

    # -- the system ------------------------------------------------------------------------
    def upright(self, q: torch.Tensor) -> torch.Tensor:
        """Whether every link is within ``fall_angle`` of the vertical: ``(B..., 4) -> (B...,)``."""
        return (torch.cumsum(q, -1).abs() <= self.fall_angle).all(-1)

    def _episode(self, x0, K, k, step) -> Outcome:
        """Closed loop from ``x0 (B..., 8)`` with ``step(x, u, t) -> x'``; stopped at a fall."""
        n = self.n
        x, xs, us = x0, [x0], []
        up = self.upright(x0[..., :n])
        alive = [up]
        for t in range(self.steps):
            u = torch.where(up[..., None], self.control(x, K, k), torch.zeros_like(x[..., :n]))
            x_next = step(x, u, t)
            x = torch.where(up[..., None], x_next, torch.cat([x[..., :n], 0 * x[..., n:]], -1))
            up = up & self.upright(x[..., :n])
            xs.append(x)
            us.append(u)
            alive.append(up)
        xs = torch.stack(xs, -2)
        alive_t = torch.stack(alive, -1).to(x0.dtype)
        return {
            "q": xs[..., :n],
            "qd": xs[..., n:],
            "u": torch.stack(us, -2),
            "alive": alive_t,
            "fell": 1.0 - alive_t[..., -1],
        }

    def simulate(self, contexts, omegas, generator=None) -> Outcome:
        """Episodes ``(B,)`` on the exact chain dynamics (RK4): see the module docstring."""
        self.check_contexts(contexts)
        self.check_omegas(omegas)
        omegas = omegas.to(torch.float64)
        K, k = self.gains(omegas)
        x0 = self.sample_starts((omegas.shape[0],), generator)
        n = self.n

        def step(x, u, t):
            q, qd = self.chain.step(x[..., :n], x[..., n:], u, self.control_dt, self.substeps)
            return torch.cat([q, qd], -1)

        return self._episode(x0, K, k, step)

    def execute(self, context, omega, generator=None) -> tuple[Outcome, float]:
        """One real episode; its duration is the time until the fall (a real run stops there),
        or the whole ``duration``: the seconds of experience Table 2 counts."""
        out = self.simulate(context[None], omega[None], generator)
        out = {k: v[0] for k, v in out.items()}
        return out, float(out["alive"][:-1].sum()) * self.control_dt

    # -- scoring ---------------------------------------------------------------------------
    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """``-sum_{t=1..T} c_t``: ``c_t = x_t^T Q x_t`` while upright, ``fall_cost`` from the
        fall on: ``(B...,)``."""
        x = torch.cat([outcome["q"], outcome["qd"]], -1)[..., 1:, :]
        alive = outcome["alive"][..., 1:].to(x.dtype)
        quad = ((x @ self.Q.to(x)) * x).sum(-1)
        return -(alive * quad + (1.0 - alive) * self.fall_cost).sum(-1)

    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """The RMS joint angle over the episode (rad)."""
        return outcome["q"][..., 1:, :].pow(2).mean((-1, -2)).sqrt()

    def flags(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``fell``: a link passed ``fall_angle`` during the episode."""
        return {"fell": outcome["fell"]}

    # -- the forward model (GPREPS) --------------------------------------------------------
    def node_data(self, name, contexts, omegas, outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """``dynamics``: ``(x_t, u_t) -> x_{t+1}`` over the steps that start before a fall."""
        if name != "dynamics":
            raise KeyError(f"PendulumTask has no forward-model node {name!r}")
        x = torch.cat([outcome["q"], outcome["qd"]], -1)  # (N, T+1, 8)
        X = torch.cat([x[:, :-1], outcome["u"]], -1)  # (N, T, 12)
        keep = outcome["alive"][:, :-1] > 0.5
        return X[keep], x[:, 1:][keep]

    def rollout(self, graph, contexts, omegas, L: int, generator) -> Outcome:
        """L predicted episodes per omega through the dynamics GP, the controller in the loop,
        start states drawn from the start distribution; fields ``(M, L, ...)``."""
        M = omegas.shape[0]
        o = {"dtype": omegas.dtype, "device": omegas.device}
        K, k = self.gains(omegas)
        K, k = K[:, None], k[:, None]  # (M, 1, 4, 8), (M, 1, 4)
        x0 = self.sample_starts((M, L), generator).to(**o)
        noise = torch.randn(self.steps, M, L, self.state_dim, generator=generator).to(**o)
        dyn = graph["dynamics"]
        return self._episode(x0, K, k, lambda x, u, t: dyn.sample(torch.cat([x, u], -1), noise[t]))

    # -- the figure of a policy (TensorBoard and final.png) --------------------------------
    def figure(self, policy, starts: int = 5):
        """Link angles from the vertical and torques of the policy mean from ``starts`` fixed
        start states."""
        from gpreps.tasks.figures import pendulum_figure

        contexts = torch.zeros(starts, 0, dtype=torch.float64)
        with torch.no_grad():
            omegas = policy.mean(contexts).to(torch.float64)
        outcome = self.simulate(contexts, omegas, torch.Generator().manual_seed(0))
        return pendulum_figure(self, outcome)
