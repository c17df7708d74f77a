"""The robot-hockey task (paper: "Robot Hockey with Simulated Environment").

The robot (the scene, :class:`gpreps.sim.hockey_scene.HockeyScene`: base at the origin, a
racket on the flange) shoots the *shooter* puck, which starts at the scene's ``shooter_start``
in reach, at the *target* puck, out of reach, so that the target moves a desired distance.
Context ``s = [b_x, b_y, d*]``: the target puck's start (within 0.5 m of [2, 1] m in each
coordinate: the box ``context_low``/``context_high``) and the desired travel ``d*`` in [0, 1] m.

The scene is built from the YAML's ``scene:`` node (``_target_: ...HockeyScene``, every
constant of the PyBullet world) and handed to the task, which sets its ``q_start`` (the
demonstration's first pose). Its recording interval is the task's control step: ``control_dt
= scene.time_step * scene.record_every`` (``substeps = record_every`` time steps per step).

Lower-level policy: one DMP per joint (``dmp_weights`` basis functions) whose shape weights are
learned once by imitation of a demonstrated hit (:mod:`gpreps.tasks.hockey.demo`) and then kept
fixed; omega (15) = final joint positions (7, rad), final joint velocities (7, rad/s) and the
time scaling tau (s), so the movement reaches y_f with velocity yd_f at t = tau and then settles
at y_f (the DMP's goal is held after tau). The DMP starts from ``q_start`` at rest and runs for
``movement_time`` s at ``control_dt``; the scene interpolates it to its time step (cubic Hermite
on positions and velocities) and tracks it with joint position/velocity control. tau outside
``tau_range``, or a desired trajectory outside the joint limits, is clipped and flagged
(``clipped``), never an error. The initial policy's mean is the omega that reproduces the
demonstration (its final pose, final velocity and duration).

Exploration (:meth:`HockeyTask.initial_policy`), per omega entry in physical units:
``initial_goal_std`` (rad), ``initial_goal_vel_std`` (rad/s), ``initial_tau_std`` (a fraction
of ``demo_duration``). At the final pose joints 1 and 7 (and 5) turn the blade, i.e. the aim,
joint 2 lifts the blade and joint 1's velocity sets the racket's speed along the aim; the
defaults are scaled to these joints' effect on the blade (docs/design/hockey.md), so that shots
sampled from the initial policy fan out over the directions of the target starts while the
blade stays between the floor and the puck's top and no trajectory is clipped (what sampled
shots, the initial mean and CMA-ES per evaluation context, ``experiments/hockey_oracle.py``,
achieve: docs/design/hockey.md).

Reward (paper): ``r = -distance_weight * min_t ||p_shooter(t) - p_target(t)||^2 -
travel_weight * (d* - d)^2`` (:meth:`HockeyTask.min_distance`: the closest approach between
the recorded samples, at least ``2 puck_radius``) with ``d = ||p_target(T) - p_target(0)||``;
``error = |d* - d|`` (m); flag ``hit``: the minimum centre distance is at most ``2 puck_radius
+ hit_tolerance``; flag ``clipped`` (above). Episode: ``duration`` s (``episode_duration``),
pucks recorded every ``control_dt``.

Forward models (GPREPS, ``conf/model/hockey.yaml``): :meth:`HockeyTask.node_data` and
:meth:`HockeyTask.rollout` are those of
:class:`~gpreps.tasks.hockey.forward_model.HockeyForwardModel` (nodes ``strike``, ``slide``,
``collision``; with ``contact_model: displacement`` and ``model=hockey_displacement`` the
journal's ``displacement`` node in place of ``collision``).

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

import inspect
import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType

import torch

from gpreps.errors import ConfigError, NonFiniteError
from gpreps.policies.dmp import DMP, DMPParameters
from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.sim.hockey_scene import HockeyScene
from gpreps.tasks.base import ModelBasedTask, Outcome
from gpreps.tasks.hockey.demo import Demonstration
from gpreps.tasks.hockey.forward_model import HockeyForwardModel, first_contact, state_after_travel
from gpreps.tasks.hockey.legacy import nest_flat_scene, scene_from_flat

__all__ = ["CONTEXT_SHAPES", "STRIKE_FEATURES", "STRIKE_INPUTS", "HockeyTask", "hermite_upsample"]

#: the tracking option's defaults (off): conf/task/hockey.yaml
_TRACKING = MappingProxyType(
    {"enabled": False, "rate": 30.0, "noise": 0.005, "cutoff": 5.0, "order": 2}
)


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

STRIKE_INPUTS = ("omega", "racket")
"""The strike node's inputs (``strike_inputs``): omega itself (the paper's node), or ``racket``:
the desired blade's contact with the shooter puck (:meth:`HockeyTask.strike_features`)."""

STRIKE_FEATURES = ("t_contact", "blade_z", "offset", "vx", "vy", "nx", "ny")
"""The names of :meth:`HockeyTask.strike_features`' columns."""


def tracking_options(tracking: Mapping | None) -> dict:
    """The ``tracking`` option with the defaults filled in (:data:`_TRACKING`), checked where
    enabled; ConfigError for unknown keys or bad values."""
    tr = dict(_TRACKING)
    unknown = set(tracking or {}) - set(tr)
    if unknown:
        raise ConfigError(f"tracking has unknown keys {sorted(unknown)}; known: {sorted(tr)}")
    tr.update(dict(tracking or {}))
    out = {
        "enabled": bool(tr["enabled"]),
        "rate": float(tr["rate"]),
        "noise": float(tr["noise"]),
        "cutoff": float(tr["cutoff"]),
        "order": int(tr["order"]),
    }
    if out["enabled"] and not (
        out["rate"] > 0 and out["noise"] >= 0 and 0 < out["cutoff"] < out["rate"] / 2
    ):
        raise ConfigError(
            f"tracking={out}: rate > 0, noise >= 0 and 0 < cutoff < rate / 2 must hold"
        )
    return out


class HockeyTask(ModelBasedTask):
    """Robot hockey (module docstring). A noise-free simulator (``batch_execution``) unless
    ``tracking`` is enabled (then the observation noise is drawn from the generator).

    ``scene``: the PyBullet scene (a fresh one, not yet connected: the task sets its
    ``q_start``); default ``HockeyScene()``. The scene's constants given at the task level
    instead (an old run's saved config, :data:`gpreps.tasks.hockey.legacy.FLAT_SCENE_KEYS`) are
    translated with a FutureWarning (:func:`~gpreps.tasks.hockey.legacy.scene_from_flat`)."""

    batch_execution = True
    model_nodes = HockeyForwardModel.nodes

    def __init__(
        self,
        context_names: Sequence[str] = ("target_x", "target_y", "distance"),
        context_low: Sequence[float] = (1.5, 0.5, 0.0),
        context_high: Sequence[float] = (2.5, 1.5, 1.0),
        eval_grid: Sequence[int] = (3, 3, 3),
        scene: HockeyScene | None = None,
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
        floor_weight: float = 0.0,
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
        contact_model: str = "collision",
        read_distance: float = 0.25,
        strike_inputs: str = "omega",
        # the tracked observation (the real-robot pipeline)
        tracking: Mapping = _TRACKING,
        **flat_scene,
    ) -> None:
        super().__init__(context_names, context_low, context_high, eval_grid)
        if self.context_dim != 3:
            raise ConfigError(f"context_names={list(context_names)} must name [b_x, b_y, d*]")
        self._set_context_distribution(
            context_shape, disc_centre, disc_radius, journal_box, eval_set_size
        )
        if strike_inputs not in STRIKE_INPUTS:
            raise ConfigError(
                f"strike_inputs={strike_inputs!r} is unknown: use one of {list(STRIKE_INPUTS)}"
            )
        if flat_scene:  # the config of a run from before the scene: node
            scene = scene_from_flat(flat_scene, scene)
        elif scene is None:
            scene = HockeyScene()
        if not isinstance(scene, HockeyScene):
            raise ConfigError(
                f"scene must be a HockeyScene, not a {type(scene).__name__} (scene: {{_target_: "
                "gpreps.sim.hockey_scene.HockeyScene, ...}} in the task YAML)"
            )
        if scene.connected:
            raise ConfigError("scene is connected already; give the task a fresh HockeyScene")
        self.scene = scene
        self.substeps = scene.record_every
        self.control_dt = scene.time_step * scene.record_every
        if not (float(duration) > 0 and math.isfinite(float(duration))):
            raise ConfigError(f"duration={duration!r} must be a finite number > 0")
        self.steps = int(round(duration / self.control_dt))  # recording intervals T
        self.arm_steps = int(round(movement_time / self.control_dt))  # control steps Ta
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
        self.puck_radius = scene.puck_radius
        self.shooter_start = list(scene.shooter_start)

        self.demonstrator = Demonstration(
            scene,
            self.control_dt,
            hi,
            aim=demo_aim,
            height=demo_height,
            start=demo_start,
            backswing=demo_backswing,
            backswing_time=demo_backswing_time,
            follow=demo_follow,
            speed=demo_speed,
            duration=demo_duration,
            ik_seed=ik_seed,
            ik_iterations=ik_iterations,
            ik_damping=ik_damping,
        )
        self.demo = self.demonstrator.spec
        self.chain = self.demonstrator.chain
        self.joint_lower = self.demonstrator.joint_lower
        self.joint_upper = self.demonstrator.joint_upper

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
        if not (math.isfinite(float(floor_weight)) and float(floor_weight) >= 0):
            raise ConfigError(f"floor_weight={floor_weight!r} must be a finite number >= 0 (per m)")
        self.floor_weight = float(floor_weight)
        self.forward_model = HockeyForwardModel(
            scene,
            self.control_dt,
            self.steps,
            model_stride=model_stride,
            strike_distance=strike_distance,
            strike_min_speed=strike_min_speed,
            contact_margin=contact_margin,
            contact_model=contact_model,
            read_distance=read_distance,
            strike_inputs=self.strike_features if strike_inputs == "racket" else None,
        )
        self.model_nodes = self.forward_model.nodes  # strike, slide and the contact model's
        self.tracking = tracking_options(tracking)
        if self.tracking["enabled"] and self.tracking["noise"] > 0:
            self.batch_execution = False  # noisy: each episode draws its own noise

    @classmethod
    def upgrade_saved_config(cls, task_config: dict) -> dict:
        """A saved config from before the ``scene:`` node with its scene nested as today's
        (:func:`~gpreps.tasks.hockey.legacy.nest_flat_scene`), and one from before
        ``contact_model`` with the collision node it ran with (``read_distance`` unused by it),
        and one from before ``strike_inputs`` with the strike node on omega it ran with, and one
        from before ``floor_weight`` with the paper's reward it ran with (no floor term): such a
        run resumes with today's ``conf/task/hockey.yaml`` where the constants are the same."""
        upgraded = nest_flat_scene(task_config)
        if "contact_model" not in upgraded:
            read = inspect.signature(cls.__init__).parameters["read_distance"].default
            upgraded = {**upgraded, "contact_model": "collision", "read_distance": read}
        if "strike_inputs" not in upgraded:
            upgraded = {**upgraded, "strike_inputs": "omega"}
        if "floor_weight" not in upgraded:
            upgraded = {**upgraded, "floor_weight": 0.0}
        return upgraded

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

    # -- the demonstration (gpreps.tasks.hockey.demo) and the initial policy ------------
    def aim_direction(self, aim: Sequence[float] | None = None) -> torch.Tensor:
        """The unit vector ``(2,)`` from the shooter puck's start towards ``aim`` (default
        ``demo_aim``)."""
        return self.demonstrator.aim_direction(aim)

    def racket_path(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The demonstrated blade-centre path: :meth:`Demonstration.racket_path
        <gpreps.tasks.hockey.demo.Demonstration.racket_path>`."""
        return self.demonstrator.racket_path()

    def forward_kinematics(self, q: torch.Tensor) -> torch.Tensor:
        """Blade-centre poses ``(B..., 4, 4)`` of joint positions ``q (B..., 7)``."""
        return self.demonstrator.forward_kinematics(q)

    def demonstration(self) -> torch.Tensor:
        """The demonstrated joint trajectory ``(S + 1, 7)`` every ``control_dt`` (IK of
        :meth:`racket_path`). ConfigError if the IK does not reach the path within 1 mm."""
        return self.demonstrator.joint_trajectory()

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

    def _desired_paths(self, omegas: torch.Tensor) -> torch.Tensor:
        """The DMP's desired joint paths ``(N, Ta + 1, 7)`` of omegas ``(B..., 15)`` flattened
        to N rows (float64, tau clipped to ``tau_range``, as :meth:`desired` does for one)."""
        w = omegas.detach().reshape(-1, self.omega_dim).to("cpu", torch.float64)
        w = torch.cat([w[:, :-1], w[:, -1:].clamp(*self.tau_range)], -1)
        return self.params.rollout(w, self.q_start.expand(w.shape[0], 7))[0]

    def strike_features(self, omegas: torch.Tensor, stride: int = 4) -> torch.Tensor:
        """How the DMP's desired blade meets the shooter puck, from omega alone (the DMP and the
        arm's forward kinematics, no simulation): ``(B..., 15) -> (B..., 7)``, columns
        :data:`STRIKE_FEATURES`. ``t_contact`` (s) is when the blade's face, moving along its
        horizontal normal, first reaches the resting puck (the blade centre ``puck_radius +
        thickness / 2`` behind the puck's centre along the normal; linear between control
        steps); at that moment ``blade_z`` is the blade centre's height (m), ``offset`` the
        puck centre's offset across the face (along the blade's width, m), ``vx, vy`` the blade
        centre's horizontal velocity (m/s) and ``nx, ny`` its unit horizontal face normal.
        Where the face never gets there, these are taken where it comes closest. This is the
        strike node's input with ``strike_inputs: racket``: the known kinematics reduce the
        15-D omega to the few quantities a strike depends on. The desired path is searched
        every ``stride`` control steps, then step by step in the bracket found."""
        shape = omegas.shape[:-1]
        y = self._desired_paths(omegas)  # (N, Ta + 1, 7)
        N, Ta = y.shape[0], y.shape[1] - 1
        c = torch.tensor(self.shooter_start, dtype=torch.float64)
        R = self.puck_radius + self.scene.racket_size[0] / 2
        rows = torch.arange(N)

        def blade(steps: torch.Tensor):  # steps (N, K) -> centre (N, K, 3), normal (N, K, 2), gap
            q = y[rows[:, None], steps]
            P = self.forward_kinematics(q)
            p, n = P[..., :3, 3], P[..., :2, 0]
            n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            return p, n, (n * (c - p[..., :2])).sum(-1) - R

        coarse = torch.arange(0, Ta + 1, stride)
        if int(coarse[-1]) != Ta:
            coarse = torch.cat([coarse, torch.tensor([Ta])])
        _, _, g = blade(coarse.expand(N, -1))
        ahead = g > 0
        # the first coarse step at or past the face's arrival, after a step short of it
        arrive = ahead[:, :-1] & ~ahead[:, 1:]
        crosses = arrive.any(-1)
        j = torch.where(crosses, arrive.to(torch.uint8).argmax(-1) + 1, g.argmin(-1))
        last = coarse[j]
        f0 = torch.where(crosses, coarse[j - 1], (last - stride).clamp_min(0))
        fine = (f0[:, None] + torch.arange(stride + 1)).clamp_max(Ta)
        p, n, g = blade(fine)
        here = g <= 0
        here[:, 0] = False
        k = torch.where(crosses & here.any(-1), here.to(torch.uint8).argmax(-1), (last - f0))
        k = k.clamp_min(1)
        g0, g1 = g[rows, k - 1], g[rows, k]
        a = torch.where(crosses, (g0 / (g0 - g1).clamp_min(1e-12)).clamp(0, 1), torch.ones(N))
        p0, p1, n0, n1 = p[rows, k - 1], p[rows, k], n[rows, k - 1], n[rows, k]
        pc = p0 + a[:, None] * (p1 - p0)
        nc = n0 + a[:, None] * (n1 - n0)
        nc = nc / nc.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        step = (fine[rows, k] - fine[rows, k - 1]).clamp_min(1).to(torch.float64)
        v = (p1 - p0)[:, :2] / (step[:, None] * self.control_dt)
        t = (fine[rows, k - 1].to(torch.float64) + a * step) * self.control_dt
        across = torch.stack([-nc[:, 1], nc[:, 0]], -1)
        offset = (across * (c - pc[:, :2])).sum(-1)
        out = torch.stack([t, pc[:, 2], offset, v[:, 0], v[:, 1], nc[:, 0], nc[:, 1]], -1)
        return out.reshape(*shape, len(STRIKE_FEATURES)).to(omegas)

    def desired_blade_low(self, omegas: torch.Tensor) -> torch.Tensor:
        """The lowest height (m) of the blade's lowest corner along the DMP's desired path, from
        omega alone (the DMP and the arm's forward kinematics, every control step, tau clipped
        to ``tau_range``): ``(B..., 15) -> (B...,)``. The simulator's ``blade_low`` is the same
        measure on the path the arm tracked. Negative: the desired blade goes through the
        floor."""
        P = self.forward_kinematics(self._desired_paths(omegas))  # (N, Ta + 1, 4, 4)
        half = 0.5 * torch.tensor(self.scene.racket_size, dtype=torch.float64)
        low = P[..., 2, 3] - (P[..., 2, :3].abs() * half).sum(-1)  # centre z - reach below it
        return low.amin(-1).reshape(omegas.shape[:-1]).to(omegas)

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
        r = -self.distance_weight * d_min**2 - self.travel_weight * err**2
        if self.floor_weight > 0:  # beyond the paper: the blade's depth below the floor
            if "blade_low" not in outcome:
                raise ConfigError(
                    f"floor_weight={self.floor_weight} needs the outcome's blade_low (the "
                    "simulator's, or HockeyTask.desired_blade_low(omegas) for a prediction)"
                )
            r = r - self.floor_weight * (-outcome["blade_low"].to(r)).clamp_min(0)
        return r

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

    # -- the forward models (GPREPS: gpreps.tasks.hockey.forward_model) ------------------
    state_after_travel = staticmethod(state_after_travel)
    first_contact = staticmethod(first_contact)

    def node_data(self, name, contexts, omegas, outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """Training data of node ``name``: :meth:`HockeyForwardModel.node_data
        <gpreps.tasks.hockey.forward_model.HockeyForwardModel.node_data>`."""
        return self.forward_model.node_data(name, contexts, omegas, outcome)

    def rollout(self, graph, contexts, omegas, L: int, generator) -> Outcome:
        """Predicted plays: :meth:`HockeyForwardModel.rollout
        <gpreps.tasks.hockey.forward_model.HockeyForwardModel.rollout>`; with ``floor_weight >
        0`` also ``blade_low (M, L)``, the desired path's (:meth:`desired_blade_low`: known,
        not learned), so that the predicted reward has the floor term."""
        out = self.forward_model.rollout(graph, contexts, omegas, L, generator)
        if self.floor_weight > 0:
            low = self.desired_blade_low(omegas)
            out["blade_low"] = low[:, None].expand(-1, out["target"].shape[1])
        return out
