"""The toy contextual problem the learner tests share: the best omega is b + A s (C=1, W=2)."""

import torch

TARGET_B = torch.tensor([1.0, -1.0], dtype=torch.float64)
TARGET_A = torch.tensor([[2.0], [0.5]], dtype=torch.float64)


def toy_returns(s: torch.Tensor, om: torch.Tensor) -> torch.Tensor:
    """R(s, omega) = -|omega - b - A s|^2: ``s (N, 1)``, ``om (N, 2)`` -> ``(N,)``."""
    return -((om - TARGET_B - s @ TARGET_A.T) ** 2).sum(-1)
