"""The demonstrated hit of the hockey task, which the DMP imitates once.

A racket path in the horizontal plane at ``demo_height`` (blade centre) along the aim line from
the shooter puck towards ``demo_aim``: start ``demo_start`` m behind the contact point (blade
face touching the puck) at rest, back swing ``demo_backswing`` m further back in
``demo_backswing_time`` s (min-jerk), then a quintic forward sweep through the puck to
``demo_follow`` m past the contact point, arriving with speed ``demo_speed`` at t =
``demo_duration`` (zero acceleration at both ends); the blade faces the aim line and the flange
axis points down throughout. Joint space by damped least-squares inverse kinematics (forward
kinematics and Jacobians from pytorch-kinematics, solved for all path points at once from the
start pose, with a null-space pull to it). :class:`~gpreps.tasks.hockey.HockeyTask` starts every
episode from the first pose and takes the initial policy's mean from the whole trajectory.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from gpreps.errors import ConfigError
from gpreps.sim.hockey_scene import HockeyScene

__all__ = ["Demonstration", "quintic_profile"]

#: joint trajectories already solved in this process, by everything the IK depends on (see
#: :meth:`Demonstration.joint_trajectory`): a sweep's evaluation, gpreps-eval and the tests
#: build the same task many times, and its IK is most of a HockeyTask's construction
_SOLVED: dict[tuple, torch.Tensor] = {}
_SOLVED_MAX = 16


def quintic_profile(
    t: torch.Tensor, duration: float, s0: float, s1: float, v1: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The quintic from ``s0`` at rest to ``s1`` with velocity ``v1`` in ``duration`` s, zero
    acceleration at both ends: ``(s, sd)`` at the times ``t`` (clamped to [0, duration])."""
    sig = (t / duration).clamp(0.0, 1.0)
    L, V = s1 - s0, v1 * duration
    c3, c4, c5 = 10 * L - 4 * V, -15 * L + 7 * V, 6 * L - 3 * V
    s = s0 + sig**3 * (c3 + sig * (c4 + sig * c5))
    sd = sig**2 * (3 * c3 + sig * (4 * c4 + sig * 5 * c5)) / duration
    return s, sd


class Demonstration:
    """The demonstration (module docstring) in ``scene``: the racket path every ``control_dt``
    and its joint trajectory. ``tau_max`` (the task's largest tau) bounds ``duration``. The
    ``demo_*`` and ``ik_*`` constants of the task YAML, without the prefix (``aim`` is
    ``demo_aim``); ConfigErrors name them as the YAML does."""

    def __init__(
        self,
        scene: HockeyScene,
        control_dt: float,
        tau_max: float,
        aim: Sequence[float],
        height: float,
        start: float,
        backswing: float,
        backswing_time: float,
        follow: float,
        speed: float,
        duration: float,
        ik_seed: Sequence[float],
        ik_iterations: int,
        ik_damping: float,
    ) -> None:
        self.scene = scene
        self.control_dt = float(control_dt)
        self.spec = dict(
            aim=[float(v) for v in aim],
            height=float(height),
            start=float(start),
            backswing=float(backswing),
            backswing_time=float(backswing_time),
            follow=float(follow),
            speed=float(speed),
            duration=float(duration),
        )
        if len(self.spec["aim"]) != 2:
            raise ConfigError(f"demo_aim={list(aim)!r} must be (x, y)")
        if not 0 < self.spec["backswing_time"] < self.spec["duration"] <= tau_max:
            raise ConfigError(
                f"demo_backswing_time={backswing_time!r} < demo_duration="
                f"{duration!r} <= tau_range max {tau_max} must hold"
            )
        if len(ik_seed) != 7:
            raise ConfigError(f"ik_seed={list(ik_seed)!r} must hold 7 joint angles")
        self.ik_seed = torch.tensor([float(v) for v in ik_seed], dtype=torch.float64)
        self.ik_iterations = int(ik_iterations)
        self.ik_damping = float(ik_damping)
        self.chain = scene.kinematic_chain(torch.float64)
        limits = self.chain.get_joint_limits()
        self.joint_lower = torch.as_tensor(limits[0], dtype=torch.float64)
        self.joint_upper = torch.as_tensor(limits[1], dtype=torch.float64)

    def aim_direction(self, aim: Sequence[float] | None = None) -> torch.Tensor:
        """The unit vector ``(2,)`` from the shooter puck's start towards ``aim`` (default
        ``demo_aim``)."""
        aim = self.spec["aim"] if aim is None else aim
        u = torch.tensor(aim, dtype=torch.float64) - torch.tensor(self.scene.shooter_start)
        return u / u.norm()

    def racket_path(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The demonstrated blade-centre path at the control steps of the demonstration:
        positions ``(S + 1, 3)``, velocities ``(S + 1, 3)`` and the blade's rotation ``(3, 3)``
        (columns: face normal = aim direction, blade width, flange axis = down)."""
        d = self.spec
        u = self.aim_direction()
        steps = int(round(d["duration"] / self.control_dt))
        t = torch.arange(steps + 1, dtype=torch.float64) * self.control_dt
        a, b, tb = d["start"], d["backswing"], d["backswing_time"]
        back, back_d = quintic_profile(t, tb, -a, -(a + b), 0.0)
        fwd, fwd_d = quintic_profile(t - tb, d["duration"] - tb, -(a + b), d["follow"], d["speed"])
        s = torch.where(t <= tb, back, fwd)
        sd = torch.where(t <= tb, back_d, fwd_d)
        contact = (
            torch.tensor(self.scene.shooter_start, dtype=torch.float64)
            - (self.scene.puck_radius + self.scene.racket_size[0] / 2) * u
        )
        pos = torch.zeros(steps + 1, 3, dtype=torch.float64)
        pos[:, :2] = contact + s[:, None] * u
        pos[:, 2] = d["height"]
        vel = torch.zeros_like(pos)
        vel[:, :2] = sd[:, None] * u
        x = torch.tensor([u[0], u[1], 0.0], dtype=torch.float64)
        z = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
        rot = torch.stack([x, torch.linalg.cross(z, x), z], 1)
        return pos, vel, rot

    def forward_kinematics(self, q: torch.Tensor) -> torch.Tensor:
        """Blade-centre poses ``(B..., 4, 4)`` of joint positions ``q (B..., 7)``."""
        shape = q.shape[:-1]
        m = self.chain.forward_kinematics(q.reshape(-1, 7).to(torch.float64)).get_matrix()
        return m.reshape(*shape, 4, 4)

    def inverse_kinematics(
        self, pos: torch.Tensor, rot: torch.Tensor, q0: torch.Tensor, rest: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Damped least squares for the blade poses ``pos (N, 3)``, ``rot (3, 3)`` from ``q0
        (N, 7)``, with a null-space pull towards ``rest (7,)``; returns ``q (N, 7)`` and the
        final pose errors ``(N,)`` (position m + orientation rad)."""
        q = q0.clone()
        eye6 = torch.eye(6, dtype=torch.float64)
        eye7 = torch.eye(7, dtype=torch.float64)
        lam2 = self.ik_damping**2
        lo, hi = self.joint_lower + 0.05, self.joint_upper - 0.05
        for _ in range(self.ik_iterations):
            J, T = self.chain.jacobian(q, ret_eef_pose=True)
            R = T[:, :3, :3]
            e_p = pos - T[:, :3, 3]
            e_o = 0.5 * torch.linalg.cross(R, rot.expand_as(R), dim=1).sum(-1)
            e = torch.cat([e_p, e_o], -1)
            JJt = J @ J.transpose(1, 2) + lam2 * eye6
            Jp = J.transpose(1, 2) @ torch.linalg.inv(JJt)
            null = eye7 - Jp @ J
            dq = (Jp @ e[..., None])[..., 0] + 0.1 * (null @ (rest - q)[..., None])[..., 0]
            q = torch.minimum(torch.maximum(q + dq, lo), hi)
        J, T = self.chain.jacobian(q, ret_eef_pose=True)
        R = T[:, :3, :3]
        err_p = (pos - T[:, :3, 3]).norm(dim=-1)
        err_o = 0.5 * torch.linalg.cross(R, rot.expand_as(R), dim=1).sum(-1).norm(dim=-1)
        return q, err_p + err_o

    def joint_trajectory(self) -> torch.Tensor:
        """The demonstrated joint trajectory ``(S + 1, 7)`` every ``control_dt`` (IK of
        :meth:`racket_path`). ConfigError if the IK does not reach the path within 1 mm.

        Solved once per process for the same robot (its URDF with the racket), path and IK
        settings; later calls return a copy of that solution."""
        pos, _, rot = self.racket_path()
        key = (
            self.scene.urdf_text,
            pos.numpy().tobytes(),
            rot.numpy().tobytes(),
            self.ik_seed.numpy().tobytes(),
            self.ik_iterations,
            self.ik_damping,
        )
        if key not in _SOLVED:
            if len(_SOLVED) >= _SOLVED_MAX:
                _SOLVED.pop(next(iter(_SOLVED)))
            _SOLVED[key] = self._solve(pos, rot)
        return _SOLVED[key].clone()

    def _solve(self, pos: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        q0, err0 = self.inverse_kinematics(pos[:1], rot, self.ik_seed[None], self.ik_seed)
        q, err = self.inverse_kinematics(pos, rot, q0.expand(pos.shape[0], 7), q0[0])
        worst = float(err.max())
        if not worst < 1e-3:
            raise ConfigError(
                f"the demonstration's racket path is out of reach: inverse kinematics is "
                f"{worst:.3g} off (shooter_start={self.scene.shooter_start}, demo_* in the task "
                "YAML)"
            )
        return q
