"""The tasks' figures of a policy's behaviour (TensorBoard and ``final.png``), apart from their
numerical code: each task's ``figure`` imports its function from here when it draws one, so
that matplotlib is imported only then. The hockey task draws its own (:meth:`HockeyTask.figure
<gpreps.tasks.hockey.HockeyTask.figure>`, PyBullet frames).

No backend is chosen here: the entry points choose one (``gpreps-train``: Agg unless
``MPLBACKEND`` says otherwise), and a script or notebook keeps its own.
"""

from __future__ import annotations

import torch

from gpreps.tasks.base import before_landing

__all__ = ["cannon_figure", "pendulum_figure", "throwing_motion_figure"]


def throwing_motion_figure(task, outcome: dict, contexts: torch.Tensor, every: int = 10):
    """Robot poses over time and the ball's path, one panel per context (paper Fig. 2).

    Args:
        task: a ThrowingTask (for its kinematics).
        outcome: its simulated outcome for ``contexts (K, C)`` (fields ``(K, ...)``).
        every: draw every this many control steps.
    """
    import matplotlib.pyplot as plt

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


def pendulum_figure(task, outcome: dict):
    """The pendulum's link angles from the vertical and its joint torques over time, one line
    per start state (a PendulumTask's ``simulate`` outcome, fields ``(K, ...)``)."""
    import matplotlib.pyplot as plt

    t = torch.arange(task.steps + 1, dtype=torch.float64) * task.control_dt
    theta = torch.cumsum(outcome["q"], -1)  # absolute link angles (K, T+1, n)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for k in range(theta.shape[0]):
        for i in range(task.n):
            axes[0].plot(t, theta[k, :, i], color=f"C{i}", lw=1, alpha=0.8)
            axes[1].step(t[:-1], outcome["u"][k, :, i], color=f"C{i}", lw=1, alpha=0.8)
    for i in range(task.n):
        axes[0].plot([], [], color=f"C{i}", label=f"link {i + 1}")
    axes[0].axhline(task.fall_angle, color="k", ls=":", lw=0.8)
    axes[0].axhline(-task.fall_angle, color="k", ls=":", lw=0.8)
    axes[0].set(xlabel="t (s)", ylabel="angle from vertical (rad)", title="policy mean")
    axes[1].set(xlabel="t (s)", ylabel="joint torque (N m)")
    axes[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


def cannon_figure(task, ball: torch.Tensor, contexts: torch.Tensor):
    """The cannon's ball paths until they land, one per target, each target marked (a cross
    in its path's colour) with its error (m) in the legend: ``ball (K, T+1, 4)`` for
    ``contexts (K, 2)`` (distance, height) of a CannonTask."""
    import matplotlib.pyplot as plt

    errors = task.error({"ball": ball}, contexts)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for k in range(contexts.shape[0]):
        n = int(before_landing(ball[k, :, 1]).sum()) + 1
        color = f"C{k % 10}"
        ax.plot(ball[k, :n, 0].numpy(), ball[k, :n, 1].numpy(), ".-", color=color, ms=3, lw=1)
        ax.plot(
            float(contexts[k, 0]),
            float(contexts[k, 1]),
            "x",
            color=color,
            ms=10,
            mew=2,
            label=f"({contexts[k, 0]:.1f}, {contexts[k, 1]:.1f}) m: error {errors[k]:.2f} m",
        )
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set(
        xlabel="distance (m)",
        ylabel="height (m)",
        title=f"policy mean: mean error {float(errors.mean()):.2f} m",
    )
    ax.set_xlim(-0.3, max(float(task.context_high[0]) + 1.0, 1.0))
    top = max(float(task.context_high[1]), float(ball[..., 1].max())) + 0.5
    ax.set_ylim(-0.3, min(top, 3.0 * float(task.context_high[1]) + 3.0))
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig
