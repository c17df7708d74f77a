"""Robot hockey with a KUKA iiwa in PyBullet (paper: "Robot Hockey with Simulated Environment").

The robot (:class:`gpreps.sim.hockey_scene.HockeyScene`: base at the origin, a racket on the
flange) shoots the *shooter* puck, which starts at ``shooter_start`` in reach, at the *target*
puck, out of reach, so that the target moves a desired distance. Context ``s = [b_x, b_y, d*]``:
the target puck's start (within 0.5 m of [2, 1] m in each coordinate: the box
``context_low``/``context_high``) and the desired travel ``d*`` in [0, 1] m.

Lower-level policy: one DMP per joint (``dmp_weights`` basis functions) whose shape weights are
learned once by imitation of a demonstrated hit and then kept fixed; omega (15) = final joint
positions (7, rad), final joint velocities (7, rad/s) and the time scaling tau (s), so the
movement reaches y_f with velocity yd_f at t = tau and then settles at y_f (the DMP's goal is
held after tau). The DMP starts from ``q_start`` (the demonstration's first pose) at rest and
runs for ``movement_time`` s at ``control_dt``; the scene interpolates it to its time step
(cubic Hermite on positions and velocities) and tracks it with joint position/velocity control.
tau outside ``tau_range``, or a desired trajectory outside the joint limits, is clipped and
flagged (``clipped``), never an error.

The demonstration (:meth:`HockeyTask.demonstration`): a racket path in the horizontal plane at
``demo_height`` (blade centre) along the aim line from the shooter puck towards ``demo_aim``:
start ``demo_start`` m behind the contact point (blade face touching the puck) at rest, back
swing ``demo_backswing`` m further back in ``demo_backswing_time`` s (min-jerk), then a quintic
forward sweep through the puck to ``demo_follow`` m past the contact point, arriving with speed
``demo_speed`` at t = ``demo_duration`` (zero acceleration at both ends); the blade faces the
aim line and the flange axis points down throughout. Joint space by damped least-squares
inverse kinematics (forward kinematics and Jacobians from pytorch-kinematics, solved for all
path points at once from the start pose, with a null-space pull to it). The initial policy's
mean is the omega that reproduces it (its final pose, final velocity and duration).

Exploration (:meth:`HockeyTask.initial_policy`), per omega entry in physical units:
``initial_goal_std`` (rad), ``initial_goal_vel_std`` (rad/s), ``initial_tau_std`` (a fraction
of ``demo_duration``). At the final pose joints 1 and 7 (and 5) turn the blade, i.e. the aim, by
1 rad/rad, joint 2 lifts the blade by 0.62 m/rad and joint 1's velocity sets the racket's speed
along the aim (0.63 m/s per rad/s); the defaults are scaled to these, so that shots sampled
from the initial policy fan out over the directions of the target starts while the blade stays
between the floor and the puck's top and no trajectory is clipped (what sampled shots, the
initial mean and CMA-ES per evaluation context, ``experiments/hockey_oracle.py``, achieve:
docs/design/hockey.md).

Reward (paper): ``r = -distance_weight * min_t ||p_shooter(t) - p_target(t)||^2 -
travel_weight * (d* - d)^2`` (:meth:`HockeyTask.min_distance`: the closest approach between
the recorded samples, at least ``2 puck_radius``) with ``d = ||p_target(T) - p_target(0)||``;
``error = |d* - d|`` (m); flag ``hit``: the minimum centre distance is at most ``2 puck_radius
+ hit_tolerance``; flag ``clipped`` (above). Episode: ``duration`` s (``episode_duration``),
pucks recorded every ``control_dt``.

Forward models (GPREPS, ``conf/model/hockey.yaml``; :meth:`HockeyTask.node_data`,
:meth:`HockeyTask.rollout`): ``strike`` (omega -> the shooter's state after ``strike_distance``
m and its time), ``slide`` (a puck's free motion over ``model_stride`` control steps, both
pucks) and ``collision`` (the first puck-puck contact in its contact frame). The outcome depends
on the context (the target starts at (b_x, b_y)).

Tracking (``tracking`` in the YAML, ``conf/task/hockey_tracked.yaml``;
:mod:`gpreps.sim.tracking`): the recorded ``shooter``/``target`` are what a 30 Hz camera sees,
Butterworth-smoothed (what the models and the reward see); ``shooter_true``/``target_true``
keep the true pucks, and ``error``, the ``hit`` flag and the metrics are of those.

Symbols: ``T = duration / control_dt`` recording intervals, ``Ta = movement_time /
control_dt`` control steps; outcome fields ``shooter, target: (B..., T+1, 4)`` (x, y, vx, vy),
``contact: (B..., T, 2)`` (interval k: [robot touched the shooter, pucks touched]), ``q, qd:
(B..., Ta+1, 7)``, ``racket: (B..., Ta+1, 6)`` (blade centre position and velocity),
``clipped: (B...,)``, ``tilt: (B...,)`` (largest puck tilt, rad), ``blade_low: (B...,)`` (the
blade's lowest point during the movement, m; flag ``floor`` where < 0). Every constant is in
``conf/task/hockey.yaml``; pybullet and pytorch-kinematics (``gpreps[hockey]``) are imported
when the task is built, not with ``gpreps``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType

import torch

from gpreps.errors import ConfigError, NonFiniteError
from gpreps.policies.dmp import DMP, DMPParameters
from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.sim.hockey_scene import HockeyScene
from gpreps.tasks.base import ModelBasedTask, Outcome

__all__ = ["HockeyTask", "hermite_upsample", "quintic_profile"]

#: the tracking option's defaults (off): conf/task/hockey.yaml
_TRACKING = MappingProxyType(
    {"enabled": False, "rate": 30.0, "noise": 0.005, "cutoff": 5.0, "order": 2}
)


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


def hermite_upsample(y: torch.Tensor, yd: torch.Tensor, dt: float, n: int) -> torch.Tensor:
    """``(S + 1, D)`` samples every ``dt`` with velocities -> ``(n S + 1, D)`` every ``dt / n``
    (cubic Hermite: positions and velocities match at the samples)."""
    if n == 1:
        return y
    s = torch.arange(n, dtype=y.dtype) / n  # (n,)
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    y0, y1, v0, v1 = y[:-1, None], y[1:, None], yd[:-1, None] * dt, yd[1:, None] * dt
    fine = h00[:, None] * y0 + h10[:, None] * v0 + h01[:, None] * y1 + h11[:, None] * v1
    return torch.cat([fine.reshape(-1, y.shape[-1]), y[-1:]], 0)


CONTEXT_SHAPES = ("box", "disc")
"""The training context distributions of hockey (``context_shape``)."""


class HockeyTask(ModelBasedTask):
    """Robot hockey (module docstring). A noise-free simulator (``batch_execution``) unless
    ``tracking`` is enabled (then the observation noise is drawn from the generator)."""

    batch_execution = True
    model_nodes = ("strike", "slide", "collision")

    def __init__(
        self,
        context_names: Sequence[str] = ("target_x", "target_y", "distance"),
        context_low: Sequence[float] = (1.5, 0.5, 0.0),
        context_high: Sequence[float] = (2.5, 1.5, 1.0),
        eval_grid: Sequence[int] = (3, 3, 3),
        # the scene
        robot_urdf: str = "kuka_iiwa/model.urdf",
        flange_link: str = "lbr_iiwa_link_7",
        racket_offset: float = 0.17,
        racket_size: Sequence[float] = (0.02, 0.16, 0.06),
        racket_mass: float = 0.3,
        racket_friction: float = 0.5,
        racket_restitution: float = 0.8,
        puck_radius: float = 0.04,
        puck_height: float = 0.03,
        puck_mass: float = 0.17,
        puck_friction: float = 0.1,
        puck_contact_friction: float = 0.2,
        puck_restitution: float = 0.9,
        puck_angular_damping: float = 0.5,
        puck_tilt_inertia: float = 1000.0,
        floor_restitution: float = 0.0,
        shooter_start: Sequence[float] = (0.5, -0.4),
        gravity: float = 9.81,
        control_dt: float = 0.01,
        substeps: int = 2,
        solver_iterations: int = 30,
        position_gain: float = 0.3,
        velocity_gain: float = 1.0,
        joint_margin: float = 0.02,
        rest_speed: float = 1e-3,
        settle_steps: int = 100,
        handoff_clearance: float = 0.05,
        # the episode and the DMP
        duration: float = 4.0,
        movement_time: float = 1.2,
        dmp_weights: int = 10,
        tau_range: Sequence[float] = (0.5, 1.0),
        # the demonstration
        demo_aim: Sequence[float] = (2.0, 1.0),
        demo_height: float = 0.045,
        demo_start: float = 0.25,
        demo_backswing: float = 0.1,
        demo_backswing_time: float = 0.3,
        demo_follow: float = 0.05,
        demo_speed: float = 1.4,
        demo_duration: float = 0.8,
        ik_seed: Sequence[float] = (-0.4, 1.1, -0.45, -1.35, 0.55, 0.85, 1.35),
        ik_iterations: int = 200,
        ik_damping: float = 0.01,
        # exploration of the initial policy
        initial_goal_std: Sequence[float] = (0.08, 0.005, 0.02, 0.01, 0.03, 0.02, 0.12),
        initial_goal_vel_std: Sequence[float] = (0.3, 0.05, 0.1, 0.05, 0.1, 0.1, 0.3),
        initial_tau_std: float = 0.05,
        # scoring
        distance_weight: float = 1.0,
        travel_weight: float = 1.0,
        hit_tolerance: float = 0.001,
        # the context distribution and the paper's evaluation sets
        context_shape: str = "box",
        disc_centre: Sequence[float] = (2.0, 1.0),
        disc_radius: float = 0.5,
        journal_box: Sequence[Sequence[float]] = ((1.5, 0.5, 0.0), (2.5, 1.0, 1.0)),
        eval_set_size: int = 24,
        # the forward models (GPREPS)
        model_stride: int = 5,
        strike_distance: float = 0.2,
        strike_min_speed: float = 0.05,
        contact_margin: float = 0.0,
        # the tracked observation (the real-robot pipeline)
        tracking: Mapping = _TRACKING,
    ) -> None:
        super().__init__(context_names, context_low, context_high, eval_grid)
        if self.context_dim != 3:
            raise ConfigError(f"context_names={list(context_names)} must name [b_x, b_y, d*]")
        self._set_context_distribution(
            context_shape, disc_centre, disc_radius, journal_box, eval_set_size
        )
        self.control_dt = float(control_dt)
        if int(substeps) < 1:
            raise ConfigError(f"substeps={substeps!r} must be >= 1")
        self.substeps = int(substeps)
        for name, v in (("control_dt", control_dt), ("duration", duration)):
            if not (float(v) > 0 and math.isfinite(float(v))):
                raise ConfigError(f"{name}={v!r} must be a finite number > 0")
        self.steps = int(round(duration / control_dt))  # recording intervals T
        self.arm_steps = int(round(movement_time / control_dt))  # control steps Ta
        if not 2 <= self.arm_steps <= self.steps:
            raise ConfigError(
                f"movement_time={movement_time!r} must be at least 2 control steps and at most "
                f"duration={duration!r}"
            )
        self.movement_time = self.arm_steps * self.control_dt
        lo, hi = (float(v) for v in tau_range)
        if not (0 < lo <= hi <= self.movement_time):
            raise ConfigError(
                f"tau_range={list(tau_range)!r} must satisfy 0 < min <= max <= movement_time="
                f"{self.movement_time}"
            )
        self.tau_range = (lo, hi)
        self.episode_duration = self.steps * self.control_dt
        self.scene = HockeyScene(
            robot_urdf=robot_urdf,
            flange_link=flange_link,
            racket_offset=racket_offset,
            racket_size=racket_size,
            racket_mass=racket_mass,
            racket_friction=racket_friction,
            racket_restitution=racket_restitution,
            puck_radius=puck_radius,
            puck_height=puck_height,
            puck_mass=puck_mass,
            puck_friction=puck_friction,
            puck_contact_friction=puck_contact_friction,
            puck_restitution=puck_restitution,
            puck_angular_damping=puck_angular_damping,
            puck_tilt_inertia=puck_tilt_inertia,
            floor_restitution=floor_restitution,
            shooter_start=shooter_start,
            q_start=[0.0] * 7,  # set from the demonstration below
            gravity=gravity,
            time_step=self.control_dt / self.substeps,
            solver_iterations=solver_iterations,
            position_gain=position_gain,
            velocity_gain=velocity_gain,
            joint_margin=joint_margin,
            record_every=self.substeps,
            rest_speed=rest_speed,
            settle_steps=settle_steps,
            handoff_clearance=handoff_clearance,
        )
        self.puck_radius = float(puck_radius)
        self.shooter_start = [float(v) for v in shooter_start]
        self.demo = dict(
            aim=[float(v) for v in demo_aim],
            height=float(demo_height),
            start=float(demo_start),
            backswing=float(demo_backswing),
            backswing_time=float(demo_backswing_time),
            follow=float(demo_follow),
            speed=float(demo_speed),
            duration=float(demo_duration),
        )
        if len(self.demo["aim"]) != 2:
            raise ConfigError(f"demo_aim={list(demo_aim)!r} must be (x, y)")
        if not 0 < self.demo["backswing_time"] < self.demo["duration"] <= hi:
            raise ConfigError(
                f"demo_backswing_time={demo_backswing_time!r} < demo_duration="
                f"{demo_duration!r} <= tau_range max {hi} must hold"
            )
        if len(ik_seed) != 7:
            raise ConfigError(f"ik_seed={list(ik_seed)!r} must hold 7 joint angles")
        self.ik_seed = torch.tensor([float(v) for v in ik_seed], dtype=torch.float64)
        self.ik_iterations = int(ik_iterations)
        self.ik_damping = float(ik_damping)
        self.chain = self.scene.kinematic_chain(torch.float64)
        limits = self.chain.get_joint_limits()
        self.joint_lower = torch.as_tensor(limits[0], dtype=torch.float64)
        self.joint_upper = torch.as_tensor(limits[1], dtype=torch.float64)

        self.dmp = DMP(
            7,
            int(dmp_weights),
            execution_time=self.demo["duration"],
            dt=self.control_dt,
            run_time=self.movement_time,
        )
        # the demonstration, imitated once; its first pose is where every episode starts
        self.demo_q = self.demonstration()
        self.q_start = self.demo_q[0].clone()
        self.scene.q_start = self.q_start.tolist()
        self.weights = self.dmp.imitate(self.demo_q, self.control_dt)
        self.params = DMPParameters(
            self.dmp, free=("goal", "goal_vel", "tau"), defaults={"weights": self.weights}
        )
        bc = self.dmp.boundary_conditions(self.demo_q, self.control_dt)
        self._initial_omega = self.params.to_omega(
            {"goal": bc["goal"], "goal_vel": bc["goal_vel"], "tau": bc["tau"]}
        )

        std = {
            "initial_goal_std": initial_goal_std,
            "initial_goal_vel_std": initial_goal_vel_std,
        }
        for name, v in std.items():
            vals = [float(x) for x in v]
            if len(vals) != 7 or not all(x > 0 and math.isfinite(x) for x in vals):
                raise ConfigError(f"{name}={list(v)!r} must be 7 finite numbers > 0 (one a joint)")
        if not (float(initial_tau_std) > 0):
            raise ConfigError(f"initial_tau_std={initial_tau_std!r} must be > 0 (a fraction)")
        self.initial_std = torch.tensor(
            [*map(float, initial_goal_std), *map(float, initial_goal_vel_std)]
            + [float(initial_tau_std) * self.demo["duration"]],
            dtype=torch.float64,
        )
        self.distance_weight = float(distance_weight)
        self.travel_weight = float(travel_weight)
        self.hit_tolerance = float(hit_tolerance)
        if not 1 <= int(model_stride) <= self.steps:
            raise ConfigError(f"model_stride={model_stride!r} must be in [1, {self.steps}] steps")
        self.model_stride = int(model_stride)
        self.strike_distance = float(strike_distance)
        self.strike_min_speed = float(strike_min_speed)
        if not (float(contact_margin) >= 0 and math.isfinite(float(contact_margin))):
            raise ConfigError(f"contact_margin={contact_margin!r} must be a finite number >= 0 (s)")
        #: samples around a puck-puck contact whose velocities the models do not learn from
        #: (tracked pucks: the smoothing filter spreads the contact's velocity jump over them)
        self.contact_margin_steps = int(round(float(contact_margin) / self.control_dt))
        if not self.strike_distance > 0:
            raise ConfigError(f"strike_distance={strike_distance!r} must be > 0 (m)")
        tr = dict(_TRACKING)
        unknown = set(tracking or {}) - set(tr)
        if unknown:
            raise ConfigError(f"tracking has unknown keys {sorted(unknown)}; known: {sorted(tr)}")
        tr.update(dict(tracking or {}))
        self.tracking = {
            "enabled": bool(tr["enabled"]),
            "rate": float(tr["rate"]),
            "noise": float(tr["noise"]),
            "cutoff": float(tr["cutoff"]),
            "order": int(tr["order"]),
        }
        if self.tracking["enabled"]:
            t = self.tracking
            if not (t["rate"] > 0 and t["noise"] >= 0 and 0 < t["cutoff"] < t["rate"] / 2):
                raise ConfigError(
                    f"tracking={t}: rate > 0, noise >= 0 and 0 < cutoff < rate / 2 must hold"
                )
            if t["noise"] > 0:
                self.batch_execution = False  # noisy: each episode draws its own noise

    # -- sizes -------------------------------------------------------------------------
    @property
    def omega_dim(self) -> int:
        return self.params.omega_dim

    @property
    def omega_names(self) -> list[str]:
        return self.params.names

    # -- contexts ----------------------------------------------------------------------
    def _set_context_distribution(self, shape, centre, radius, journal_box, size) -> None:
        if shape not in CONTEXT_SHAPES:
            raise ConfigError(
                f"context_shape={shape!r} is unknown; allowed: {list(CONTEXT_SHAPES)}"
            )
        self.context_shape = shape
        self.disc_centre = torch.tensor([float(v) for v in centre], dtype=torch.float64)
        self.disc_radius = float(radius)
        lo, hi = self.context_low[:2], self.context_high[:2]
        if self.disc_centre.shape != (2,) or not (self.disc_radius > 0):
            raise ConfigError(
                f"disc_centre={list(centre)!r} must be [b_x, b_y] and disc_radius={radius!r} > 0"
            )
        if bool((self.disc_centre - self.disc_radius < lo - 1e-9).any()) or bool(
            (self.disc_centre + self.disc_radius > hi + 1e-9).any()
        ):
            raise ConfigError(
                f"the disc (centre {list(centre)}, radius {radius}) must lie inside the context "
                f"box's targets [{lo.tolist()}, {hi.tolist()}]"
            )
        jb = torch.tensor([[float(v) for v in row] for row in journal_box], dtype=torch.float64)
        if jb.shape != (2, 3) or bool((jb[0] > jb[1]).any()):
            raise ConfigError(f"journal_box={journal_box!r} must be [[low x3], [high x3]]")
        jb = torch.stack(
            [torch.maximum(jb[0], self.context_low), torch.minimum(jb[1], self.context_high)]
        )
        if bool((jb[0] > jb[1]).any()):
            raise ConfigError(f"journal_box={journal_box!r} does not meet the context box")
        self.journal_box = jb  # clipped to the context box
        if int(size) < 1:
            raise ConfigError(f"eval_set_size={size!r} must be >= 1")
        self.eval_set_size = int(size)

    def _in_disc(self, u: torch.Tensor) -> torch.Tensor:
        """``(n, 3)`` uniform in [0, 1)^3 -> contexts with the target uniform in the disc and
        d* uniform over the box's range."""
        r = self.disc_radius * u[:, 0].sqrt()
        phi = 2 * math.pi * u[:, 1]
        xy = self.disc_centre + torch.stack([r * torch.cos(phi), r * torch.sin(phi)], -1)
        lo, hi = self.context_low[2], self.context_high[2]
        return torch.cat([xy, (lo + u[:, 2] * (hi - lo))[:, None]], -1)

    def sample_contexts(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """mu(s): uniform over the box (``context_shape: box``) or, ``disc``, the target
        uniform within ``disc_radius`` of ``disc_centre`` (the AAAI text's "within 0.5 m of
        [2, 1] m") and d* uniform over its range."""
        if self.context_shape == "box":
            return super().sample_contexts(n, generator)
        return self._in_disc(torch.rand(n, 3, generator=generator, dtype=torch.float64))

    def eval_sets(self) -> dict[str, torch.Tensor]:
        """``disc``: the AAAI text's distribution (target within ``disc_radius`` of
        ``disc_centre``, d* over its range); ``journal``: the journal version's box
        (``journal_box``, clipped to the context box); ``eval_set_size`` fixed contexts each
        (a scrambled Sobol sequence with a fixed seed, the same in every run)."""
        sobol = torch.quasirandom.SobolEngine(3, scramble=True, seed=0)
        u = sobol.draw(self.eval_set_size, dtype=torch.float64)
        lo, hi = self.journal_box
        return {"disc": self._in_disc(u), "journal": lo + u * (hi - lo)}

    def check_contexts(self, contexts: torch.Tensor, name: str = "contexts") -> None:
        """Shape (base class), then the box: a ConfigError naming the first value outside."""
        super().check_contexts(contexts, name)
        c = contexts.detach().to(torch.float64).reshape(-1, self.context_dim)
        lo, hi = self.context_low, self.context_high
        tol = 1e-9 * (1.0 + torch.maximum(lo.abs(), hi.abs()))
        bad = ~torch.isfinite(c) | (c < lo - tol) | (c > hi + tol)
        if bool(bad.any()):
            i, j = (int(v) for v in torch.nonzero(bad)[0])
            raise ConfigError(
                f"{name}[{i}] has {self.context_names[j]}={float(c[i, j])!r} outside the context "
                f"box [{float(lo[j])}, {float(hi[j])}]"
            )

    # -- the demonstration and the initial policy ----------------------------------------
    def aim_direction(self, aim: Sequence[float] | None = None) -> torch.Tensor:
        """The unit vector ``(2,)`` from the shooter puck's start towards ``aim``."""
        aim = self.demo["aim"] if aim is None else aim
        u = torch.tensor(aim, dtype=torch.float64) - torch.tensor(self.shooter_start)
        return u / u.norm()

    def racket_path(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The demonstrated blade-centre path at the control steps of the demonstration:
        positions ``(S + 1, 3)``, velocities ``(S + 1, 3)`` and the blade's rotation ``(3, 3)``
        (columns: face normal = aim direction, blade width, flange axis = down)."""
        d = self.demo
        u = self.aim_direction()
        steps = int(round(d["duration"] / self.control_dt))
        t = torch.arange(steps + 1, dtype=torch.float64) * self.control_dt
        a, b, tb = d["start"], d["backswing"], d["backswing_time"]
        back, back_d = quintic_profile(t, tb, -a, -(a + b), 0.0)
        fwd, fwd_d = quintic_profile(t - tb, d["duration"] - tb, -(a + b), d["follow"], d["speed"])
        s = torch.where(t <= tb, back, fwd)
        sd = torch.where(t <= tb, back_d, fwd_d)
        contact = (
            torch.tensor(self.shooter_start, dtype=torch.float64)
            - (self.puck_radius + self.scene.racket_size[0] / 2) * u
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

    def demonstration(self) -> torch.Tensor:
        """The demonstrated joint trajectory ``(S + 1, 7)`` every ``control_dt`` (IK of
        :meth:`racket_path`). ConfigError if the IK does not reach the path within 1 mm."""
        pos, _, rot = self.racket_path()
        q0, err0 = self.inverse_kinematics(pos[:1], rot, self.ik_seed[None], self.ik_seed)
        q, err = self.inverse_kinematics(pos, rot, q0.expand(pos.shape[0], 7), q0[0])
        worst = float(err.max())
        if not worst < 1e-3:
            raise ConfigError(
                f"the demonstration's racket path is out of reach: inverse kinematics is "
                f"{worst:.3g} off (shooter_start={self.shooter_start}, demo_* in the task YAML)"
            )
        return q

    def initial_omega(self) -> torch.Tensor:
        """The omega ``(15,)`` that reproduces the demonstration."""
        return self._initial_omega.clone()

    def initial_policy(self) -> LinearGaussianPolicy:
        """Mean: the demonstration's omega; std per entry in physical units
        (``initial_goal_std`` rad, ``initial_goal_vel_std`` rad/s, ``initial_tau_std`` a
        fraction of ``demo_duration``)."""
        return LinearGaussianPolicy.isotropic(
            self.initial_omega(), self.initial_std, context_dim=self.context_dim
        )

    # -- the system --------------------------------------------------------------------
    def desired(self, omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """The DMP's desired joint positions and velocities ``(Ta + 1, 7)`` of one omega
        ``(15,)`` (tau clipped to ``tau_range``) and whether tau was clipped."""
        omega = omega.to(torch.float64)
        tau = omega[-1]
        lo, hi = self.tau_range
        clipped = not bool(lo <= float(tau) <= hi)
        omega = torch.cat([omega[:-1], tau.clamp(lo, hi)[None]])
        y, yd, _ = self.params.rollout(omega[None], self.q_start[None])
        return y[0], yd[0], clipped

    def _episode(self, context: torch.Tensor, omega: torch.Tensor) -> dict[str, torch.Tensor]:
        y, yd, tau_clipped = self.desired(omega)
        fine = hermite_upsample(y, yd, self.control_dt, self.substeps)
        res = self.scene.run(
            [float(context[0]), float(context[1])], fine.numpy(), self.steps * self.substeps
        )

        def t(a):
            return torch.as_tensor(a, dtype=torch.float64)

        return {
            "shooter": t(res.shooter),
            "target": t(res.target),
            "contact": t(res.contact),
            "q": t(res.q),
            "qd": t(res.qd),
            "racket": t(res.racket),
            "clipped": t(float(res.clipped or tau_clipped)),
            "tilt": t(res.tilt),
            "blade_low": t(res.blade_low),
        }

    def simulate(
        self, contexts: torch.Tensor, omegas: torch.Tensor, generator: torch.Generator | None = None
    ) -> Outcome:
        """Episodes item by item on the one scene (noise-free: ``generator`` is unused)."""
        self.check_contexts(contexts)
        self.check_omegas(omegas)
        batch = contexts.shape[:-1]
        if omegas.shape[:-1] != batch:
            raise ConfigError(
                f"contexts {tuple(contexts.shape)} and omegas {tuple(omegas.shape)} must have "
                "the same batch shape"
            )
        c = contexts.detach().to("cpu", torch.float64).reshape(-1, self.context_dim)
        w = omegas.detach().to("cpu", torch.float64).reshape(-1, self.omega_dim)
        bad = ~torch.isfinite(w).all(-1)
        if bool(bad.any()):
            raise NonFiniteError(f"omegas[{int(torch.nonzero(bad)[0])}] has non-finite entries")
        items = [self._episode(c[k], w[k]) for k in range(c.shape[0])]
        if self.tracking["enabled"]:
            from gpreps.sim.tracking import track

            t = self.tracking
            for it in items:  # noise drawn item by item, in order, from the generator
                for puck in ("shooter", "target"):
                    it[f"{puck}_true"] = it[puck]
                    it[puck] = track(
                        it[puck],
                        self.control_dt,
                        t["rate"],
                        t["noise"],
                        t["cutoff"],
                        t["order"],
                        generator,
                    )
        return {
            f: torch.stack([it[f] for it in items]).reshape(*batch, *items[0][f].shape)
            for f in items[0]
        }

    # -- scoring -----------------------------------------------------------------------
    def min_distance(self, outcome: Outcome) -> torch.Tensor:
        """The pucks' smallest centre distance (m) during the play ``(B...,)``.

        Between two samples each puck moves on from the first with its velocity (the closest
        approach of the relative motion within the ``control_dt`` interval), so a touch is
        found whatever the sampling phase; the result is clipped from below at ``2
        puck_radius`` (rigid pucks do not overlap: a hit is exactly 2 r, a miss more)."""
        rel = outcome["shooter"] - outcome["target"]  # (B..., T+1, 4)
        p, v = rel[..., :-1, :2], rel[..., :-1, 2:]
        t = (-(p * v).sum(-1) / (v * v).sum(-1).clamp_min(1e-12)).clamp(0.0, self.control_dt)
        d = (p + t[..., None] * v).norm(dim=-1).amin(-1)
        d = torch.minimum(d, rel[..., -1, :2].norm(dim=-1))
        return d.clamp_min(2 * self.puck_radius)

    def travel(self, outcome: Outcome) -> torch.Tensor:
        """The distance d (m) the target puck moved, start to end ``(B...,)``."""
        target = outcome["target"]
        return (target[..., -1, :2] - target[..., 0, :2]).norm(dim=-1)

    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """``|d* - d|`` of the true travel (``target_true`` where the pucks are tracked: the
        robot's real behaviour, not the camera's estimate of it)."""
        true = self.true_pucks(outcome)
        return (contexts[..., 2].to(true["target"]) - self.travel(true)).abs()

    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        """The paper's reward of what is observed (``shooter``, ``target``: the tracked pucks
        where tracking is on, as the real robot's learner sees them)."""
        d_min = self.min_distance(outcome)
        err = (contexts[..., 2].to(outcome["target"]) - self.travel(outcome)).abs()
        return -self.distance_weight * d_min**2 - self.travel_weight * err**2

    def flags(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``hit``: the pucks came within ``2 puck_radius + hit_tolerance``; ``clipped``: the
        DMP left the joint limits or tau its range; ``floor``: the blade went through the floor
        (the robot does not collide with it). An outcome without ``clipped`` or ``blade_low``
        (a prediction) counts 0 for that flag."""
        d_min = self.min_distance(self.true_pucks(outcome))
        hit = (d_min <= 2 * self.puck_radius + self.hit_tolerance).to(d_min.dtype)
        clipped = outcome.get("clipped", torch.zeros_like(d_min)).to(d_min.dtype)
        low = outcome.get("blade_low", torch.ones_like(d_min))
        return {"hit": hit, "clipped": clipped, "floor": (low < 0).to(d_min.dtype)}

    def metrics(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``travel``: d (m); ``min_distance``: the pucks' smallest centre distance (m)."""
        true = self.true_pucks(outcome)
        return {"travel": self.travel(true), "min_distance": self.min_distance(true)}

    @staticmethod
    def true_pucks(outcome: Outcome) -> Outcome:
        """``shooter``/``target`` of the true pucks: ``*_true`` where the pucks are tracked."""
        if "target_true" not in outcome:
            return outcome
        return {"shooter": outcome["shooter_true"], "target": outcome["target_true"]}

    # -- the figure of a policy (TensorBoard and final.png) -------------------------------
    @property
    def figure_contexts(self) -> tuple[tuple[float, float, float], ...]:
        """The figure's two contexts, corners of the context box: the target near the robot
        with d* halfway up its range, and far with the largest d* (the untracked box: d* 0.5
        and 1 m; the tracked one, d* in [0, 0.6] m: 0.3 and 0.6 m)."""
        lo, hi = self.context_low.tolist(), self.context_high.tolist()
        return ((lo[0], lo[1], (lo[2] + hi[2]) / 2), (hi[0], hi[1], hi[2]))

    def figure_frames(self, outcome: Outcome, context: torch.Tensor):
        """Frames of one episode (``outcome`` fields ``(T+1, ...)``, unbatched): the recording
        indices ``(4,)`` (start, the racket's first touch of the shooter, the pucks' first
        touch, the end; the middle ones at 1/3 and 2/3 of the movement, resp. half the
        episode, where that contact did not happen) and the RGB frames ``(4, H, W, 3)`` (the
        true pucks), the first two seen from above the robot, the last two from farther up,
        over the robot and the pucks together (the robot in view gives the scale)."""
        import numpy as np

        true = self.true_pucks(outcome)
        one = {k: v[None] for k, v in outcome.items()}
        strike, touch = (int(self.first_contact(one, c)[0]) for c in (0, 1))
        Ta, T = outcome["q"].shape[0] - 1, self.steps
        ks = [
            0,
            strike + 1 if strike >= 0 else Ta // 3,
            touch + 1 if touch >= 0 else max(T // 2, Ta),
            T,
        ]
        q = outcome["q"].numpy()
        Q = np.stack([q[min(k, Ta)] for k in ks])
        sh, tg = (true[p][ks, :2].numpy() for p in ("shooter", "target"))
        b = [float(context[0]), float(context[1])]
        u = self.aim_direction(b).tolist()
        robot_view = {"target_at": (0.35, -0.15, 0.05), "distance": 1.6, "pitch": -65.0}
        # the pucks' part of the play: the target's start, both pucks in the last frames and the
        # robot's base, so that the robot stays in the picture as the scale
        pts = np.concatenate([np.array([b, [0.0, 0.0]]), sh[2:], tg[2:]])
        lo, hi = pts.min(0), pts.max(0)
        span = float(np.linalg.norm(hi - lo))
        target_view = {
            "target_at": (*((lo + hi) / 2).tolist(), 0.0),
            "distance": min(max(1.0 + 1.2 * span, 2.4), 6.0),
            "pitch": -65.0,
        }
        yaw = math.degrees(math.atan2(u[1], u[0])) - 90.0  # the shot runs up the frame
        frames = np.concatenate(
            [
                self.scene.render(Q[:2], sh[:2], tg[:2], yaw=yaw, **robot_view),
                self.scene.render(Q[2:], sh[2:], tg[2:], yaw=yaw, **target_view),
            ]
        )
        return ks, frames

    def figure(self, policy, contexts: Sequence[Sequence[float]] | None = None):
        """The policy mean's shot for two contexts (``figure_contexts``; the paper's Fig. 5):
        per context a row of four frames (PyBullet's CPU renderer, :meth:`figure_frames`) and
        a top view of the true pucks' paths, the target's start and the circle of radius d*
        around it. The episodes run with :meth:`simulate` (tracked: the noise of a fixed
        generator) and are drawn in the scene's rendering client afterwards: nothing here
        changes the task's state or any later outcome."""
        import matplotlib.pyplot as plt

        ctx = torch.tensor(
            contexts if contexts is not None else self.figure_contexts, dtype=torch.float64
        )
        with torch.no_grad():
            omegas = policy.mean(ctx).to(torch.float64)
        outcome = self.simulate(ctx, omegas, torch.Generator().manual_seed(0))
        true = self.true_pucks(outcome)
        travel, error = self.travel(true), self.error(outcome, ctx)
        hit = self.flags(outcome, ctx)["hit"]
        K = ctx.shape[0]
        fig, axes = plt.subplots(
            K, 5, figsize=(17, 2.9 * K), squeeze=False, gridspec_kw={"width_ratios": [1] * 5}
        )
        for k in range(K):
            c = ctx[k]
            ks, frames = self.figure_frames({f: v[k] for f, v in outcome.items()}, c)
            names = ("start", "strike", "puck contact", "end")
            for j, ax in enumerate(axes[k, :4]):
                ax.imshow(frames[j])
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_title(f"{names[j]}: t = {ks[j] * self.control_dt:.2f} s", fontsize=9)
            axes[k, 0].set_ylabel(
                f"b = ({float(c[0]):.2f}, {float(c[1]):.2f}) m\nd* = {float(c[2]):.2f} m",
                fontsize=9,
            )
            ax = axes[k, 4]
            for puck, colour in (("shooter", "tab:blue"), ("target", "tab:red")):
                xy = true[puck][k, :, :2].numpy()
                ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=1.5, label=puck)
                ax.plot(*xy[-1], "o", color=colour, ms=4)
            ax.add_patch(
                plt.Circle(
                    (float(c[0]), float(c[1])), float(c[2]), fill=False, ls="--", color="0.4"
                )
            )
            ax.plot(float(c[0]), float(c[1]), "x", color="tab:red", ms=7, mew=2)
            ax.plot(0.0, 0.0, "s", color="0.3", ms=6, label="robot base")
            ax.set_aspect("equal")
            ax.set_xlim(-0.3, 3.7)
            ax.set_ylim(-0.7, 2.7)
            ax.tick_params(labelsize=7)
            ax.legend(loc="upper left", fontsize=6)
            ax.set_title(
                f"d = {float(travel[k]):.2f} m vs d* = {float(c[2]):.2f} m "
                f"(error {float(error[k]):.2f}, {'hit' if hit[k] > 0 else 'miss'})",
                fontsize=9,
            )
        fig.tight_layout()
        return fig

    # -- helpers for the forward models ------------------------------------------------
    @staticmethod
    def state_after_travel(
        puck: torch.Tensor, distance: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The first recorded state of a puck ``(B..., T+1, 4)`` at least ``distance`` m from
        its start: ``(state (B..., 4), index (B...,))``; index -1 (and the last state) where it
        never got that far (the paper's racket-puck model predicts the shooter's state after
        20 cm)."""
        far = (puck[..., :2] - puck[..., :1, :2]).norm(dim=-1) >= distance
        idx = far.to(torch.uint8).argmax(-1)
        idx = torch.where(far.any(-1), idx, torch.full_like(idx, puck.shape[-2] - 1))
        state = puck.gather(-2, idx[..., None, None].expand(*idx.shape, 1, 4))[..., 0, :]
        return state, torch.where(far.any(-1), idx, torch.full_like(idx, -1))

    @staticmethod
    def first_contact(outcome: Outcome, column: int) -> torch.Tensor:
        """The first recording interval ``(B...,)`` with contact ``column`` (0: robot-shooter,
        1: puck-puck), -1 where there is none (the contact happened after sample k, by k + 1)."""
        c = outcome["contact"][..., column] > 0
        idx = c.to(torch.uint8).argmax(-1)
        return torch.where(c.any(-1), idx, torch.full_like(idx, -1))

    # -- the forward models (GPREPS) ---------------------------------------------------
    def _touch(
        self, p: torch.Tensor, v: torch.Tensor, horizon: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """When the relative motion ``p + t v`` (``(..., 2)`` each) first reaches ``2
        puck_radius`` within ``[0, horizon]``: ``(t (...), touches (...))``; ``t = 0`` where the
        pucks already overlap, the time of closest approach where they do not touch."""
        R = 2 * self.puck_radius
        a = (v * v).sum(-1).clamp_min(1e-12)
        b = (p * v).sum(-1)
        c = (p * p).sum(-1) - R * R
        disc = b * b - a * c
        t = (-b - disc.clamp_min(0).sqrt()) / a
        t_close = (-b / a).clamp(0.0, horizon)
        t = torch.where(disc >= 0, t, t_close)
        touches = (c <= 0) | ((disc >= 0) & (t >= 0) & (t <= horizon))
        return torch.where(c <= 0, torch.zeros_like(t), t.clamp(0.0, horizon)), touches

    @staticmethod
    def _frame(n: torch.Tensor) -> torch.Tensor:
        """The contact frame ``(..., 2, 2)``: rows the normal ``n`` (target -> shooter) and the
        tangent (n rotated by +90 degrees)."""
        return torch.stack([n, torch.stack([-n[..., 1], n[..., 0]], -1)], -2)

    def collision_events(self, outcome: Outcome) -> dict[str, torch.Tensor]:
        """The first puck-puck contact of recorded episodes ``(N, ...)``: ``hit (N,)`` bool,
        ``X (N, 2)`` (the shooter's velocity relative to the target at the sample before the
        contact, in the contact frame at the moment of touch: normal, tangential) and ``Y (N,
        4)`` (both pucks' velocities at the first sample after the contact, in that frame:
        shooter n, t, target n, t), ``after (N,)`` that sample's index."""
        shooter, target, contact = outcome["shooter"], outcome["target"], outcome["contact"]
        c = self.first_contact(outcome, 1)
        hit = c >= 0
        k = c.clamp_min(0)
        # the first sample after the contact run that starts at interval c
        run = contact[..., 1] > 0
        T = run.shape[-1]
        idx = torch.arange(T, device=run.device)
        free_after = (~run) & (idx >= k[:, None])
        after = torch.where(free_after.any(-1), free_after.to(torch.uint8).argmax(-1), T)
        after = torch.where(hit, after, torch.zeros_like(after))

        def at(x, i):
            return x.gather(-2, i[:, None, None].expand(-1, 1, 4))[:, 0]

        s0, g0, s1, g1 = at(shooter, k), at(target, k), at(shooter, after), at(target, after)
        M = self.contact_margin_steps
        if M:  # tracked pucks: the filter blurs velocities around the contact; read them M
            # samples before / after it and extrapolate linearly (Coulomb friction decelerates
            # a free puck uniformly) back to the contact
            def vel(x, i):
                return at(x, i.clamp(0, T))[:, 2:]

            for x, i, sign, out in (
                (shooter, k, -1, s0),
                (target, k, -1, g0),
                (shooter, after, 1, s1),
                (target, after, 1, g1),
            ):
                a, b = vel(x, i + sign * M), vel(x, i + sign * 2 * M)
                out[:, 2:] = a + (a - b)
        p, v = s0[:, :2] - g0[:, :2], s0[:, 2:] - g0[:, 2:]
        t, _ = self._touch(p, v, self.control_dt)
        touch = p + t[:, None] * v
        F = self._frame(touch / touch.norm(dim=-1, keepdim=True).clamp_min(1e-12))
        X = (F @ v[..., None])[..., 0]
        Y = torch.cat([(F @ s1[:, 2:, None])[..., 0], (F @ g1[:, 2:, None])[..., 0]], -1)
        return {"hit": hit, "X": X, "Y": Y, "after": after}

    def node_data(self, name, contexts, omegas, outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """Training data of node ``name`` from N recorded episodes (fields ``(N, ...)``):

        - ``strike``: omega ``(15)`` -> the shooter's first recorded state at least
          ``strike_distance`` m from its start and that sample's time (x, y, vx, vy, t), from the
          episodes where it got that far (all episodes with their final state and ``t =
          duration`` if none did: the node predicts "no strike" by a speed below
          ``strike_min_speed``);
        - ``slide``: a puck's free motion ``b_k -> b_{k+model_stride}`` (x, y, vx, vy), pairs of
          both pucks: the shooter's from its strike state on, the target's from the first
          sample after the first puck-puck contact on, pairs spanning a contact interval
          (either kind) left out; plus each puck's final pair (at rest: it stays);
        - ``collision``: the first puck-puck contact (:meth:`collision_events`): the shooter's
          velocity relative to the resting target in the contact frame ``(2)`` -> both pucks'
          velocities after it in that frame ``(4)``; with no contact in the episodes, one
          pseudo-observation of a frictionless head-on hit (restitution ``puck_restitution^2``,
          as PyBullet combines it) so that the node can be fitted.
        """
        shooter, target = outcome["shooter"], outcome["target"]
        if name == "strike":
            state, idx = self.state_after_travel(shooter, self.strike_distance)
            t = (idx.to(state.dtype) * self.control_dt)[:, None]
            moved = idx >= 0
            if not bool(moved.any()):
                t = torch.full_like(t, self.episode_duration)
                return omegas.to(state.dtype), torch.cat([state, t], -1)
            return omegas[moved].to(state.dtype), torch.cat([state, t], -1)[moved]
        if name == "slide":
            m = self.model_stride
            T = shooter.shape[-2] - 1
            contact = outcome["contact"].amax(-1) > 0  # (N, T) any contact in interval k
            M = self.contact_margin_steps
            if M:  # tracked: the filter spreads a contact over the samples around it
                contact = (
                    torch.nn.functional.max_pool1d(
                        contact[:, None].float(), 2 * M + 1, stride=1, padding=M
                    )[:, 0]
                    > 0
                )
            # cum[k] = contact intervals before k: a pair (i, i+m) is free if none in [i, i+m)
            cum = torch.cat(
                [torch.zeros_like(contact[:, :1], dtype=torch.long), contact.long().cumsum(-1)],
                -1,
            )
            i = torch.arange(T - m + 1, device=shooter.device)
            free = (cum[:, i + m] - cum[:, i]) == 0  # (N, T-m+1)
            _, s_idx = self.state_after_travel(shooter, self.strike_distance)
            ev = self.collision_events(outcome)
            X, Y = [], []
            for puck, start in (
                (shooter, torch.where(s_idx >= 0, s_idx, torch.full_like(s_idx, T + 1))),
                (
                    target,
                    torch.where(
                        ev["hit"],
                        ev["after"] + self.contact_margin_steps,
                        torch.full_like(s_idx, T + 1),
                    ),
                ),
            ):
                on_grid = (i[None] >= start[:, None]) & ((i[None] - start[:, None]) % m == 0)
                keep = free & on_grid
                keep[:, -1] = True  # the final pair: at rest, a puck stays
                X.append(puck[:, : T - m + 1][keep])
                Y.append(puck[:, m:][keep])
            return torch.cat(X), torch.cat(Y)
        if name == "collision":
            ev = self.collision_events(outcome)
            if not bool(ev["hit"].any()):
                e = self.scene_restitution()
                X = torch.tensor([[-1.0, 0.0]], dtype=shooter.dtype)
                Y = torch.tensor([[-(1 - e) / 2, 0.0, -(1 + e) / 2, 0.0]], dtype=shooter.dtype)
                return X, Y
            return ev["X"][ev["hit"]], ev["Y"][ev["hit"]]
        raise KeyError(f"HockeyTask has no forward-model node {name!r} ({self.model_nodes})")

    def scene_restitution(self) -> float:
        """The puck-puck restitution PyBullet uses (the product of both pucks')."""
        return self.scene.puck_restitution**2

    def rollout(self, graph, contexts, omegas, L: int, generator) -> Outcome:
        """L predicted plays per (context, omega), batched over ``(M, L)``: the ``strike`` node
        gives the shooter's state after ``strike_distance`` m and its time (a speed below
        ``strike_min_speed``: no strike, the shooter stays at rest); the ``slide`` node moves
        both pucks every ``model_stride`` control steps (the target rests at ``(b_x, b_y)``
        until it is hit); the first contact is found geometrically (the shooter's chord within
        the step reaches ``2 puck_radius`` of the target), the ``collision`` node gives both
        velocities after it (in the contact frame at the touch) and the pucks leave the touch
        points with them. The plays are put on the recording grid (``control_dt``): cubic
        Hermite between the model's states, straight lines in the contact's step, the shooter
        at rest at its start before the strike time. Fields ``shooter, target (M, L, T+1,
        4)``."""
        M = omegas.shape[0]
        o = {"dtype": omegas.dtype, "device": omegas.device}
        m, dt = self.model_stride, self.control_dt
        Dt = m * dt
        Ns = -(-self.steps // m)  # model steps: ceil(T / m) covers the episode after any strike
        noise = torch.randn(Ns + 2, 2, M, L, 5, generator=generator, dtype=torch.float64).to(**o)
        # the strike
        y = graph["strike"].sample(omegas[:, None].expand(M, L, -1), noise[0, 0])
        start = torch.tensor([*self.shooter_start, 0.0, 0.0], **o).expand(M, L, 4)
        struck = y[..., 2:4].norm(dim=-1) >= self.strike_min_speed
        s = torch.where(struck[..., None], y[..., :4], start)
        t_strike = torch.where(struck, y[..., 4], torch.zeros_like(y[..., 4]))
        t_strike = t_strike.clamp(0.0, self.episode_duration)
        zero2 = torch.zeros(M, L, 2, **o)
        g = torch.cat([contexts[:, None, :2].to(**o).expand(M, L, 2), zero2], -1)
        hit = torch.zeros(M, L, dtype=torch.bool, device=o["device"])
        jc = torch.full((M, L), -1, dtype=torch.long, device=o["device"])
        tc, v_in = torch.zeros(M, L, **o), zero2.clone()
        touch_s, touch_g, v_s, v_g = zero2.clone(), zero2.clone(), zero2.clone(), zero2.clone()
        S, G = [s], [g]
        slide, collision = graph["slide"], graph["collision"]
        for j in range(Ns):
            nxt = slide.sample(torch.stack([s, g]), noise[j + 1, :, ..., :4])
            s_next, g_next = nxt[0], torch.where(hit[..., None], nxt[1], g)
            s_next = torch.where(struck[..., None], s_next, s)
            # the shooter's chord relative to the resting target
            p = s[..., :2] - g[..., :2]
            v = (s_next[..., :2] - s[..., :2]) / Dt
            t, touches = self._touch(p, v, Dt)
            new = touches & ~hit & struck
            at = s[..., :2] + t[..., None] * v
            n = (at - g[..., :2]) / (at - g[..., :2]).norm(dim=-1, keepdim=True).clamp_min(1e-12)
            F = self._frame(n)
            out = collision.sample((F @ v[..., None])[..., 0], noise[-1, 0, ..., :4])
            Ft = F.transpose(-1, -2)
            vs = (Ft @ out[..., :2, None])[..., 0]
            vg = (Ft @ out[..., 2:, None])[..., 0]
            rest = (Dt - t)[..., None]
            s_hit = torch.cat([at + vs * rest, vs], -1)
            g_hit = torch.cat([g[..., :2] + vg * rest, vg], -1)
            s_next = torch.where(new[..., None], s_hit, s_next)
            g_next = torch.where(new[..., None], g_hit, g_next)
            nn = new[..., None]
            jc = torch.where(new, torch.full_like(jc, j), jc)
            tc = torch.where(new, t, tc)
            v_in = torch.where(nn, v, v_in)
            touch_s, touch_g = torch.where(nn, at, touch_s), torch.where(nn, g[..., :2], touch_g)
            v_s, v_g = torch.where(nn, vs, v_s), torch.where(nn, vg, v_g)
            hit = hit | new
            s, g = s_next, g_next
            S.append(s)
            G.append(g)
        # on the recording grid, relative to the strike sample k0: m samples per model step
        SG = torch.cat([torch.stack(S, -2), torch.stack(G, -2)], -1)  # (M, L, Ns+1, 8)
        x = torch.arange(m, **o) / m
        fine = self._hermite(SG, x, Dt)  # (M, L, Ns, m, 8)
        # the contact's step: straight lines before and after the touch
        q = x * Dt  # (m,) times within the step
        before = (q < tc[..., None])[..., None]  # (M, L, m, 1)
        dq = (q - tc[..., None])[..., None]
        s0 = SG.gather(-2, jc.clamp_min(0)[..., None, None].expand(M, L, 1, 8))[..., 0, :4]
        vin = v_in[..., None, :].expand(M, L, m, 2)
        lin_s = torch.where(
            before,
            torch.cat([s0[..., None, :2] + v_in[..., None, :] * q[:, None], vin], -1),
            torch.cat(
                [touch_s[..., None, :] + v_s[..., None, :] * dq, v_s[..., None, :].expand_as(vin)],
                -1,
            ),
        )
        g_rest = torch.cat([touch_g[..., None, :].expand_as(vin), torch.zeros_like(vin)], -1)
        lin_g = torch.where(
            before,
            g_rest,
            torch.cat(
                [touch_g[..., None, :] + v_g[..., None, :] * dq, v_g[..., None, :].expand_as(vin)],
                -1,
            ),
        )
        steps = torch.arange(Ns, device=o["device"])
        in_step = (steps == jc[..., None])[..., None, None]  # (M, L, Ns, 1, 1)
        fine = torch.where(in_step, torch.cat([lin_s, lin_g], -1)[..., None, :, :], fine)
        fine = torch.cat([fine.reshape(M, L, Ns * m, 8), SG[..., -1:, :]], -2)
        # shift to the episode's time: sample i is sample i - k0 after the strike
        k0 = (t_strike / dt).round().long()
        i = torch.arange(self.steps + 1, device=o["device"]) - k0[..., None]  # (M, L, T+1)
        out = fine.gather(-2, i.clamp(0, Ns * m)[..., None].expand(M, L, self.steps + 1, 8))
        # before the strike the shooter rests at its start
        shooter = torch.where((i < 0)[..., None], start[..., None, :], out[..., :4])
        return {"shooter": shooter, "target": out[..., 4:]}

    @staticmethod
    def _hermite(S: torch.Tensor, x: torch.Tensor, Dt: float) -> torch.Tensor:
        """States ``S (..., Ns+1, 4 P)`` (x, y, vx, vy per puck) every ``Dt`` at the fractions
        ``x (m,)`` of each step: cubic Hermite positions and their derivative ``(..., Ns, m,
        4 P)``."""
        P = S.shape[-1] // 4
        S = S.unflatten(-1, (P, 2, 2))  # (..., Ns+1, P, [pos, vel], 2)
        p0, p1 = S[..., :-1, :, 0, :], S[..., 1:, :, 0, :]
        v0, v1 = S[..., :-1, :, 1, :] * Dt, S[..., 1:, :, 1, :] * Dt
        c2 = 3 * (p1 - p0) - 2 * v0 - v1
        c3 = 2 * (p0 - p1) + v0 + v1
        X = x[:, None, None]  # (m, 1, 1) against (..., Ns, 1, P, 2)
        p0, v0, c2, c3 = (t[..., None, :, :] for t in (p0, v0, c2, c3))
        pos = p0 + X * (v0 + X * (c2 + X * c3))
        vel = (v0 + X * (2 * c2 + 3 * X * c3)) / Dt
        return torch.stack([pos, vel], -2).flatten(-3)  # (..., Ns, m, 4 P)
