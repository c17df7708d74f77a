"""The cannon: a toy contextual task with an analytic flight (fast, for tests and models).

A projectile is launched from ``launch_height`` at angle ``omega[0]`` (rad, from the horizontal)
with speed ``omega[1]`` (m/s) and flies without drag. The context is the target
``s = [distance, height]``; the reward is

    r(tau, s) = -min_t ||b_t - s|| - speed_cost * |v_0|^2

with the minimum over the path until it lands (segments, not only samples). The "real system"
adds launch noise (angle std ``angle_noise`` rad, relative speed std ``speed_noise``). The outcome
does not depend on the context, so REPS + extra context applies.

Forward-model structure (GPREPS): release ``omega -> b_0`` then free flight ``b_t -> b_{t+1}``,
with ``b = [x, y, vx, vy]`` — the same shape as the throwing task's release and ball flight.

Symbols: ``C = 2`` (distance, height), ``W = 2`` (angle, speed), ``T = duration / dt`` steps.
Every constant is in ``conf/task/cannon.yaml``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.tasks.base import ModelBasedTask, Outcome, ball_path_error


class CannonTask(ModelBasedTask):
    outcome_depends_on_context = False
    model_nodes = ("release", "flight")

    def __init__(
        self,
        context_names: Sequence[str] = ("distance", "height"),
        context_low: Sequence[float] = (3.0, 0.0),
        context_high: Sequence[float] = (8.0, 2.0),
        eval_grid: Sequence[int] = (5, 5),
        dt: float = 0.05,
        duration: float = 2.0,
        gravity: float = 9.81,
        launch_height: float = 0.0,
        speed_cost: float = 0.002,
        angle_noise: float = 0.01,
        speed_noise: float = 0.02,
        initial_mean: Sequence[float] = (0.6, 6.0),
        initial_std: Sequence[float] = (0.15, 1.5),
    ) -> None:
        super().__init__(context_names, context_low, context_high, eval_grid)
        self.dt = float(dt)
        self.steps = int(round(duration / dt))
        self.gravity = float(gravity)
        self.launch_height = float(launch_height)
        self.speed_cost = float(speed_cost)
        self.angle_noise = float(angle_noise)
        self.speed_noise = float(speed_noise)
        self.initial_mean = list(initial_mean)
        self.initial_std = list(initial_std)
        self.episode_duration = float(duration)

    @property
    def omega_dim(self) -> int:
        return 2

    @property
    def omega_names(self) -> list[str]:
        return ["angle", "speed"]

    def initial_policy(self) -> LinearGaussianPolicy:
        return LinearGaussianPolicy.isotropic(
            torch.tensor(self.initial_mean, dtype=torch.float64),
            torch.tensor(self.initial_std, dtype=torch.float64),
            context_dim=self.context_dim,
        )

    def launch_state(self, omegas: torch.Tensor) -> torch.Tensor:
        """Noise-free ball state at launch ``(B..., 4)`` for ``omegas (B..., 2)``."""
        angle, speed = omegas[..., 0], omegas[..., 1]
        x0 = torch.zeros_like(angle)
        y0 = torch.full_like(angle, self.launch_height)
        return torch.stack([x0, y0, speed * torch.cos(angle), speed * torch.sin(angle)], -1)

    def flight(self, b0: torch.Tensor) -> torch.Tensor:
        """Analytic drag-free flight from ``b0 (B..., 4)``: ``(B..., T+1, 4)``."""
        t = torch.arange(self.steps + 1, dtype=b0.dtype, device=b0.device) * self.dt
        x0, y0, vx, vy = (b0[..., i, None] for i in range(4))
        x = x0 + vx * t
        y = y0 + vy * t - 0.5 * self.gravity * t**2
        return torch.stack([x, y, vx.expand_as(x), vy - self.gravity * t], -1)

    def simulate(
        self, contexts: torch.Tensor, omegas: torch.Tensor, generator: torch.Generator | None = None
    ) -> Outcome:
        self.check_contexts(contexts)
        self.check_omegas(omegas)
        noise = torch.randn(omegas.shape, generator=generator, dtype=omegas.dtype)
        angle = omegas[..., 0] + self.angle_noise * noise[..., 0]
        speed = omegas[..., 1] * (1.0 + self.speed_noise * noise[..., 1])
        b0 = self.launch_state(torch.stack([angle, speed], -1))
        return {"ball": self.flight(b0)}

    def reward_terms(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``error`` (m) and ``speed`` (speed_cost |v_0|^2); the reward is minus their sum."""
        v0 = outcome["ball"][..., 0, 2:4]
        return {
            "error": self.error(outcome, contexts),
            "speed": self.speed_cost * (v0 * v0).sum(-1),
        }

    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        terms = self.reward_terms(outcome, contexts)
        return -terms["error"] - terms["speed"]

    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        return ball_path_error(outcome["ball"], contexts)

    # -- forward models (GPREPS) -----------------------------------------------------
    def node_data(self, name, contexts, omegas, outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """Training data of node ``name``: ``release`` omega -> b_0, ``flight`` b_t -> b_{t+1}."""
        ball = outcome["ball"]  # (N, T+1, 4)
        if name == "release":
            return omegas, ball[:, 0]
        if name == "flight":
            return ball[:, :-1].reshape(-1, 4), ball[:, 1:].reshape(-1, 4)
        raise KeyError(f"CannonTask has no forward-model node {name!r} (release, flight)")

    def true_node(self, name: str):
        """The simulator's answer: ``release`` the noise-free launch state of omega,
        ``flight`` one ``dt`` of the drag-free flight."""
        from gpreps.models.graph import KnownNode

        task = self

        class TrueNode(KnownNode):
            def function(self, X: torch.Tensor) -> torch.Tensor:
                if name == "release":
                    return task.launch_state(X)
                return task.flight(X)[..., 1, :]

        if name not in self.model_nodes:
            raise KeyError(f"CannonTask has no forward-model node {name!r} (release, flight)")
        return TrueNode(name)

    def rollout(self, graph, contexts, omegas, L: int, generator) -> Outcome:
        """Sample L ball paths per (context, omega) through the graph: ``ball (M, L, T+1, 4)``."""
        M = omegas.shape[0]
        noise = torch.randn(self.steps + 1, M, L, 4, generator=generator, dtype=torch.float64)
        noise = noise.to(dtype=omegas.dtype, device=omegas.device)
        b = graph["release"].sample(omegas[:, None].expand(M, L, -1), noise[0])
        path = [b]
        for t in range(self.steps):
            b = graph["flight"].sample(b, noise[t + 1])
            path.append(b)
        return {"ball": torch.stack(path, -2)}

    def figure(self, policy, targets: int = 5):
        """The policy mean's ball paths (noise-free launch) for ``targets`` evaluation
        contexts spread over the grid, with the targets marked."""
        from gpreps.tasks.figures import cannon_figure

        grid = self.eval_contexts()
        idx = torch.linspace(0, grid.shape[0] - 1, min(int(targets), grid.shape[0]))
        contexts = grid[idx.round().long().unique()]
        with torch.no_grad():
            omegas = policy.mean(contexts).to(torch.float64)
        return cannon_figure(self, self.flight(self.launch_state(omegas)), contexts)

    @staticmethod
    def aim(distance: float, height: float, speed: float) -> float:
        """Launch angle hitting (distance, height) at ``speed`` (low solution), for tests."""
        g = 9.81
        disc = speed**4 - g * (g * distance**2 + 2 * height * speed**2)
        return math.atan((speed**2 - math.sqrt(disc)) / (g * distance))
