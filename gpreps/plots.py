"""Figures of learned motions (TensorBoard and PNG), kept apart from the numerical code."""

from __future__ import annotations

import torch


def throwing_motion_figure(task, outcome: dict, contexts: torch.Tensor, every: int = 10):
    """Robot poses over time and the ball's path, one panel per context (paper Fig. 2).

    Args:
        task: a ThrowingTask (for its kinematics).
        outcome: its simulated outcome for ``contexts (K, C)`` (fields ``(K, ...)``).
        every: draw every this many control steps.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gpreps.tasks.base import before_landing

    K = contexts.shape[0]
    fig, axes = plt.subplots(1, K, figsize=(6 * K, 3.6), squeeze=False)
    for k, ax in enumerate(axes[0]):
        q = outcome["q"][k]
        joints = task.chain.forward_kinematics(q)  # (T+1, n+1, 2)
        release = int(outcome["release"][k])
        steps = list(range(0, release + 1, every)) + [release]
        for j, t in enumerate(steps):
            shade = 0.25 + 0.75 * j / max(len(steps) - 1, 1)
            p = joints[t].numpy()
            ax.plot(p[:, 0], p[:, 1], "-o", color=(0.1, 0.2, 0.6, shade), ms=2, lw=1.5)
        ball = outcome["ball"][k]
        n = int(before_landing(ball[:, 1]).sum()) + 1
        ax.plot(
            ball[:n, 0].numpy(), ball[:n, 1].numpy(), ".-", color="tab:orange", ms=3, label="ball"
        )
        ax.plot(*contexts[k].tolist(), "rx", ms=10, mew=2, label="target")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.plot([-task.heel, task.toe], [0, 0], color="tab:green", lw=4, label="foot")
        err = float(task.error({key: v[k] for key, v in outcome.items()}, contexts[k]))
        fell = bool(
            task.flags({key: v[k : k + 1] for key, v in outcome.items()}, contexts[k : k + 1])[
                "fell"
            ][0]
        )
        ax.set_title(
            f"target {contexts[k, 0]:.1f}, {contexts[k, 1]:.1f} m: error {err:.2f} m"
            + (", FELL" if fell else "")
        )
        ax.set_aspect("equal")
        ax.set_xlim(-1.5, max(16.0, float(contexts[k, 0]) + 1))
        ax.set_ylim(-0.5, 7.0)
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig
