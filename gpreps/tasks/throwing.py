"""Ball throwing with a 4-link planar robot within human-like joint limits (paper Fig. 2 and 3).

The robot (ankle, knee, hip, shoulder; :class:`gpreps.sim.planar_chain.PlanarChain`) starts
upright at rest. One DMP per joint (``dmp_weights`` basis functions each, goal = upright, goal
velocity 0) gives the desired joint trajectory; a saturated PD controller with inverse-dynamics
feed-forward tracks it at ``control_dt``; the chain is integrated exactly (RK4, ``substeps``
per control step). The ball sits in the hand (tip of link 4) until the release time t_r, then
flies with gravity and quadratic drag for ``flight_time`` s, recorded every ``ball_dt``.

omega (41): the DMP shape weights (joint-major, 4 x 10) and t_r. Context s = target (x, y).

Reward (the journal version of the paper, Kupcsik et al., Artificial Intelligence 247, 2017; the
AAAI text writes the same three terms with the weights unnamed):

    r = -c1 min_t ||b_t - s|| - c2 sum_t f_c(x_t) - c3 sum_t u_t^T u_t

(:meth:`reward_terms`; c1 = ``error_weight``, c2 = ``penalty_weight``, c3 = ``torque_cost``, torques
in N m). The penalty f_c is chosen by ``penalty``:

* ``joint_limits`` (default, the journal's): f_c(x) = (x - x_l)^T I_l (x - x_l) + (x - x_u)^T I_u
  (x - x_u) with x = (q, qd), the lower / upper limits x_l = (``q_lower``, -``qd_limit``), x_u =
  (``q_upper``, ``qd_limit``) and I_l, I_u the 0/1 diagonals of the violated ones: a quadratic
  penalty on leaving a human-like range of joint angles and speeds (:meth:`limit_violation`);
* ``com``, ``capture_point``, ``cop``: the squared distance (m) of a balance point outside the foot
  [-heel, toe] (:meth:`balance_excess`): a harder whole-body variant, our reading of the AAAI
  text's "a punishment term to prevent the robot from falling over" before the journal was at
  hand. ``com`` is the whole-body centre of mass (a function of the state, as f_c(x_t) is);
  ``capture_point`` x_com + xd_com / sqrt(g / y_com) (linear inverted pendulum), stricter for fast
  motions; ``cop`` the centre of pressure from the recorded (q, qd) (accelerations as finite
  differences over ``control_dt``; where the vertical ground force is <= 0 the foot lifts off and
  the CoP counts as ``liftoff_cop`` m beyond the toe): the strictest, a flat foot that must not
  tip.

Two options beyond the journal, both off by default: ``penalty_margin`` (rad, rad/s; or 8
values, each joint's angle then each joint's speed) shrinks the limits f_c charges by that much
(the reward charges a throw that comes within the margin of a limit; the ``limits`` flag and
``limit_excess`` keep the limits themselves; with a balance ``penalty``, which charges no joint
limit, a margin is refused), and
``balance_weight`` > 0 adds a fourth cost, that weight x sum_t of the squared distance (m^2) of
the ``balance`` measure outside the foot, to the joint-limit penalty.

Whatever the penalty, `flags` reports ``limits`` (a joint limit was violated), ``fell`` (the
``balance`` measure, the CoM by default, left the foot) and ``cop_fell`` (the CoP did), and
`metrics` the summed limit violation, the largest excess of the balance measure and of the CoP
(m), and the error of the far targets (``far_region``) apart from the rest. All are functions of
the recorded (q, qd, u) trajectory only, so the reward is the same function of real and of
predicted trajectories. The outcome does not depend on the context (the throw does not know
the target).

Stochastic release (the journal's experiment): ``release_noise`` = alpha adds Gaussian noise of
std alpha (7.5 cm, 7.5 cm, 30 cm/s, 30 cm/s) to the ball's state (x, y, vx, vy) as it leaves the
hand (from the simulation's generator, or item k's from ``generator[k]``: ``item_generators``, so
the Trainer runs noisy throws as batches too; 0, the default, is the noise-free task).

Release: the ball leaves the hand at exactly t_r: the joint state at t_r is interpolated
linearly within its control step (`state_at`), so the landing, and the reward, are continuous
in t_r. The release GP learns from that interpolated state.

Forward models (paper): robot dynamics (q, qd, u)_t -> (q, qd)_{t+1}; release
(q, qd)(t_r) -> ball state b_0 = (x, y, vx, vy); ball flight b_k -> b_{k+1}. The controller
(a known function) is in the loop of every predicted step. ``robot_model: tracking`` learns the
robot differently: the DMP's reference (q_des, qd_des) is an exact function of omega, so the
dynamics node learns only the tracking error around it, (e, u - u_cmd, q)_t -> e_{t+1} with
e = (q, qd) - (q_des, qd_des) and u - u_cmd the part of the commanded torque the saturation cut
off; a predicted throw is the reference plus the predicted error, and away from the data
(the GP's prior mean) it tracks the reference. ``release_model: hand`` does the same for the
release (beyond the paper): the hand's state at t_r is a known function of (q, qd) (the chain's
forward kinematics, :meth:`hand_state`), so the release node learns only the ball's offset from
it (zero without ``release_noise``, the noise with it); the paper's release GP learns the whole
map from one release per throw.

Initial policy: the DMP imitates a hand-made overhand throw (``demo_*``: a backward wind-up bump
and a forward swing bump of the shoulder, with a forward lean of the hip during the swing,
released at ``demo_release``). Exploration (:meth:`initial_policy`) is per joint: a weight's std
moves its joint's desired angle by at most ``initial_weight_std`` rad (one value per joint:
ankle, knee, hip, shoulder; the late basis functions act through a small phase, so their
weights need larger steps for the same motion, see :meth:`weight_response`); the release
time's is ``initial_release_std`` s.

Why the defaults are what they are (the penalty and its limits, the lean, the exploration, the
weights, the oracle that shows which grid targets are reachable), with the measurements:
docs/design/throwing.md.

Symbols: n = 4 joints, T = ``duration / control_dt`` control steps, Tb = ``flight_time /
ball_dt`` ball samples; outcome fields ``q, qd: (B..., T+1, 4)``, ``u: (B..., T, 4)``,
``ball: (B..., Tb+1, 4)``, ``release: (B...,)`` (the continuous control step t_r / control_dt).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from gpreps.errors import ConfigError
from gpreps.policies.controllers import PDController
from gpreps.policies.dmp import DMP, DMPParameters
from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.sim.planar_chain import PlanarChain
from gpreps.tasks.base import (
    ModelBasedTask,
    Outcome,
    ball_path_error,
    before_landing,
    randn_per_item,
)

BALANCE_MEASURES = ("com", "capture_point", "cop")
"""Balance measures (``balance`` in the task YAML: the ``fell`` flag; module docstring)."""

ROBOT_MODELS = ("dynamics", "tracking")
"""What the ``dynamics`` node learns (``robot_model`` in the task YAML; module docstring)."""

RELEASE_MODELS = ("state", "hand")
"""What the ``release`` node learns (``release_model`` in the task YAML; module docstring)."""

RELEASE_NOISE_STD = (0.075, 0.075, 0.3, 0.3)
"""Std of the ball's state (x, y, vx, vy) at release per unit ``release_noise`` (alpha): 7.5 cm
and 30 cm/s (the journal version's stochastic release)."""

PENALTIES = ("joint_limits", *BALANCE_MEASURES)
"""The f_c term of the reward (``penalty`` in the task YAML; module docstring)."""


def _bump(t: torch.Tensor, start: float, end: float) -> torch.Tensor:
    """A smooth 0 -> 1 -> 0 bump on [start, end] (a squared sine), zero outside."""
    s = ((t - start) / (end - start)).clamp(0.0, 1.0)
    return torch.sin(math.pi * s) ** 2


def landing_x(ball: torch.Tensor) -> torch.Tensor:
    """x where the ball path ``(B..., Tb+1, 4)`` first crosses the ground ``(B...,)`` (linear
    between samples; nan where it does not land within the recorded flight)."""
    y = ball[..., 1]
    cross = (y[..., :-1] >= 0) & (y[..., 1:] < 0)
    i = cross.to(torch.uint8).argmax(-1, keepdim=True)
    y0, y1 = y.gather(-1, i)[..., 0], y.gather(-1, i + 1)[..., 0]
    x0, x1 = ball[..., 0].gather(-1, i)[..., 0], ball[..., 0].gather(-1, i + 1)[..., 0]
    x = x0 + y0 / (y0 - y1) * (x1 - x0)
    return torch.where(cross.any(-1), x, torch.full_like(x, float("nan")))


class ThrowingTask(ModelBasedTask):
    outcome_depends_on_context = False
    batch_execution = True  # a batch equals its items, noise included (item_generators)
    item_generators = True  # release noise: item k's from generator[k] (randn_per_item)
    model_nodes = ("dynamics", "release", "flight")

    def __init__(
        self,
        context_names: Sequence[str] = ("target_x", "target_y"),
        context_low: Sequence[float] = (5.0, 0.0),
        context_high: Sequence[float] = (15.0, 4.0),
        eval_grid: Sequence[int] = (5, 5),
        lengths: Sequence[float] = (0.5, 0.5, 1.0, 1.0),
        masses: Sequence[float] = (17.5, 17.5, 26.5, 8.5),
        gravity: float = 9.81,
        duration: float = 2.0,
        control_dt: float = 0.02,
        substeps: int = 3,
        kp: Sequence[float] = (400.0, 400.0, 400.0, 400.0),
        kd: Sequence[float] = (40.0, 40.0, 40.0, 40.0),
        torque_limit: Sequence[float] = (600.0, 600.0, 450.0, 225.0),
        dmp_weights: int = 10,
        heel: float = 0.1,
        toe: float = 0.2,
        liftoff_cop: float = 1.0,
        drag: float = 0.01,
        flight_time: float = 3.0,
        ball_dt: float = 0.05,
        penalty: str = "joint_limits",
        q_lower: Sequence[float] = (-0.35, -0.09, -2.09, -4.19),
        q_upper: Sequence[float] = (0.87, 2.36, 0.52, 2.09),
        qd_limit: Sequence[float] = (15.0, 15.0, 10.0, 20.0),
        error_weight: float = 100.0,
        penalty_weight: float = 1000.0,
        torque_cost: float = 1e-8,
        penalty_margin: Sequence[float] = (0.0, 0.0),
        balance_weight: float = 0.0,
        demo_windup_amplitude: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        demo_swing_amplitude: Sequence[float] = (0.0, 0.0, 0.2, 1.0),
        demo_windup: Sequence[float] = (0.2, 1.0),
        demo_swing: Sequence[float] = (0.7, 1.5),
        demo_release: float = 0.8,
        initial_weight_std: float | Sequence[float] = (0.015, 0.015, 0.06, 0.45),
        initial_release_std: float = 0.14,
        balance: str = "com",
        robot_model: str = "dynamics",
        release_model: str = "state",
        release_noise: float = 0.0,
        far_region: Sequence[float] = (13.0, 3.0),
    ) -> None:
        super().__init__(context_names, context_low, context_high, eval_grid)
        if len(lengths) != 4 or len(masses) != 4:
            raise ConfigError(f"lengths={list(lengths)} and masses={list(masses)} need 4 links")
        self.chain = PlanarChain(lengths, masses, gravity)
        self.gravity = float(gravity)
        self.control_dt = float(control_dt)
        self.steps = int(round(duration / control_dt))
        self.substeps = int(substeps)
        self.controller = PDController(kp, kd)  # in joint-acceleration units (1/s^2, 1/s)
        self.torque_limit = torch.tensor(list(torque_limit), dtype=torch.float64)
        self.dmp = DMP(4, dmp_weights, execution_time=duration, dt=control_dt)
        self.params = DMPParameters(
            self.dmp, free=("weights", "release_time"), extras={"release_time": ()}
        )
        self.heel, self.toe, self.liftoff_cop = float(heel), float(toe), float(liftoff_cop)
        self.drag = float(drag)
        self.ball_dt = float(ball_dt)
        self.ball_steps = int(round(flight_time / ball_dt))
        if penalty not in PENALTIES:
            raise ConfigError(f"penalty={penalty!r} is unknown; allowed: {list(PENALTIES)}")
        self.penalty = penalty
        limits = {"q_lower": q_lower, "q_upper": q_upper, "qd_limit": qd_limit}
        for key, value in limits.items():
            v = [float(x) for x in value]
            if len(v) != 4 or not all(math.isfinite(x) for x in v):
                raise ConfigError(
                    f"{key}={list(value)!r} needs 4 finite values (ankle .. shoulder)"
                )
            limits[key] = torch.tensor(v, dtype=torch.float64)
        if not bool((limits["q_lower"] < limits["q_upper"]).all()) or not bool(
            (limits["q_lower"] <= 0).all() and (limits["q_upper"] >= 0).all()
        ):
            raise ConfigError(
                f"q_lower={list(q_lower)} and q_upper={list(q_upper)} must hold the upright "
                "start q = 0 (q_lower <= 0 <= q_upper, q_lower < q_upper)"
            )
        if not bool((limits["qd_limit"] > 0).all()):
            raise ConfigError(f"qd_limit={list(qd_limit)} must be > 0")
        self.x_lower = torch.cat([limits["q_lower"], -limits["qd_limit"]])  # (8,)
        self.x_upper = torch.cat([limits["q_upper"], limits["qd_limit"]])
        for key, value in (
            ("error_weight", error_weight),
            ("penalty_weight", penalty_weight),
            ("torque_cost", torque_cost),
            ("balance_weight", balance_weight),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{key}={value!r} must be finite and >= 0")
        margin = [float(v) for v in penalty_margin]
        if len(margin) not in (2, 8) or not all(math.isfinite(v) and v >= 0 for v in margin):
            raise ConfigError(
                f"penalty_margin={list(penalty_margin)!r} needs 2 finite values >= 0 (rad, rad/s)"
                " or 8 (each joint's angle, then each joint's speed)"
            )
        if len(margin) == 2:
            margin = [margin[0]] * 4 + [margin[1]] * 4
        self.penalty_margin = torch.tensor(margin, dtype=torch.float64)
        if not bool((self.x_lower + self.penalty_margin <= 0).all()) or not bool(
            (self.x_upper - self.penalty_margin >= 0).all()
        ):
            raise ConfigError(
                f"penalty_margin={margin} shrinks the limits past the upright start q = 0, qd = 0 "
                f"(q_lower={list(q_lower)}, q_upper={list(q_upper)}, qd_limit={list(qd_limit)})"
            )
        if penalty != "joint_limits" and any(margin):
            raise ConfigError(
                f"penalty_margin={margin} shrinks joint limits, but penalty={penalty!r} charges "
                "no joint limit: set penalty_margin=[0, 0] or penalty=joint_limits"
            )
        self.balance_weight = float(balance_weight)
        self.error_weight = float(error_weight)
        self.penalty_weight = float(penalty_weight)
        self.torque_cost = float(torque_cost)
        self.demo = dict(
            windup_amplitude=list(demo_windup_amplitude),
            swing_amplitude=list(demo_swing_amplitude),
            windup=list(demo_windup),
            swing=list(demo_swing),
            release=float(demo_release),
        )
        std = (
            [float(v) for v in initial_weight_std]
            if isinstance(initial_weight_std, Sequence)
            else [float(initial_weight_std)] * 4
        )
        if len(std) != 4 or not all(v > 0 and math.isfinite(v) for v in std):
            raise ConfigError(
                f"initial_weight_std={initial_weight_std!r} must be one value > 0 or four "
                "(ankle, knee, hip, shoulder)"
            )
        if not (initial_release_std > 0):
            raise ConfigError(f"initial_release_std={initial_release_std!r} must be > 0")
        self.initial_weight_std = std
        if len(far_region) != 2:
            raise ConfigError(f"far_region={list(far_region)!r} must be [target_x, target_y]")
        self.far_region = [float(v) for v in far_region]
        self.initial_release_std = float(initial_release_std)
        if balance not in BALANCE_MEASURES:
            raise ConfigError(f"balance={balance!r} is unknown; allowed: {list(BALANCE_MEASURES)}")
        self.balance = balance
        if robot_model not in ROBOT_MODELS:
            raise ConfigError(
                f"robot_model={robot_model!r} is unknown; allowed: {list(ROBOT_MODELS)}"
            )
        self.robot_model = robot_model
        if release_model not in RELEASE_MODELS:
            raise ConfigError(
                f"release_model={release_model!r} is unknown; allowed: {list(RELEASE_MODELS)}"
            )
        self.release_model = release_model
        if not (math.isfinite(release_noise) and release_noise >= 0):
            raise ConfigError(f"release_noise={release_noise!r} must be finite and >= 0")
        self.release_noise = float(release_noise)
        self.episode_duration = float(duration)

    # -- sizes -------------------------------------------------------------------------
    @property
    def omega_dim(self) -> int:
        return self.params.omega_dim

    @property
    def omega_names(self) -> list[str]:
        return self.params.names

    # -- the initial policy ------------------------------------------------------------
    def demonstration(self) -> torch.Tensor:
        """The hand-made throwing motion ``(T+1, 4)``: wind-up back (+), swing forward (-)."""
        t = self.dmp.times()
        a_wind = torch.tensor(self.demo["windup_amplitude"], dtype=torch.float64)
        a_swing = torch.tensor(self.demo["swing_amplitude"], dtype=torch.float64)
        wind = _bump(t, *self.demo["windup"])[:, None]
        swing = _bump(t, *self.demo["swing"])[:, None]
        return wind * a_wind - swing * a_swing

    def initial_omega(self) -> torch.Tensor:
        weights = self.dmp.imitate(self.demonstration(), self.control_dt)
        t_r = torch.tensor(self.demo["release"], dtype=torch.float64)
        return self.params.to_omega({"weights": weights, "release_time": t_r})

    def weight_response(self) -> torch.Tensor:
        """``(K,)``: max |desired joint angle| (rad) that a unit weight on basis function k
        produces (the late basis functions act through a small phase z, so their weights are
        ~100x larger for the same motion)."""
        K = self.dmp.n_weights_per_dim
        w = torch.zeros(K, self.omega_dim, dtype=torch.float64)
        w[:, :K] = torch.eye(K, dtype=torch.float64)  # basis k of joint 1
        y = self.desired(w)[0][..., 0]  # (K, T+1)
        return y.abs().max(-1).values

    def omega_scale(self, weight_rad: float | Sequence[float], release_s: float) -> torch.Tensor:
        """``(W,)`` a per-entry scale of omega: each weight's moves its joint's desired
        trajectory by at most ``weight_rad`` rad (one value, or one per joint: ankle, knee,
        hip, shoulder); the release time's is ``release_s``."""
        n = self.dmp.n_dims
        rad = torch.as_tensor(weight_rad, dtype=torch.float64).reshape(-1).expand(n)
        w = (rad[:, None] / self.weight_response()[None, :]).reshape(-1)  # joint-major
        return torch.cat([w, torch.tensor([release_s], dtype=torch.float64)])

    def initial_policy(self) -> LinearGaussianPolicy:
        """Mean: the demonstration; std per entry from :meth:`omega_scale`
        (``initial_weight_std`` rad, ``initial_release_std`` s)."""
        mean = self.initial_omega()
        std = self.omega_scale(self.initial_weight_std, self.initial_release_std)
        return LinearGaussianPolicy.isotropic(mean, std, context_dim=self.context_dim)

    # -- the system --------------------------------------------------------------------
    def release_step(self, omegas: torch.Tensor) -> torch.Tensor:
        """The release as a continuous control-step index ``(B...,)``: t_r / control_dt,
        clipped to [1, T]. The ball leaves the hand at exactly t_r (`state_at`)."""
        t_r = self.params.from_omega(omegas)["release_time"]
        return (t_r / self.control_dt).clamp(1, self.steps)

    @staticmethod
    def state_at(x: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """A state trajectory ``x (B..., T+1, D)`` at the continuous step ``(B...,)``: linear
        between the control steps floor(step) and floor(step) + 1, so the release state (and
        the reward) is continuous in t_r."""
        T = x.shape[-2] - 1
        k = step.floor().clamp(0, T).long()
        frac = (step - k.to(step.dtype)).clamp(0, 1).to(x.dtype)[..., None]
        k1 = (k + 1).clamp_max(T)
        idx = k[..., None, None].expand(*k.shape, 1, x.shape[-1])
        idx1 = k1[..., None, None].expand(*k.shape, 1, x.shape[-1])
        return (1 - frac) * x.gather(-2, idx)[..., 0, :] + frac * x.gather(-2, idx1)[..., 0, :]

    def desired(self, omegas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """DMP desired positions, velocities, accelerations ``(B..., T+1, 4)`` from upright."""
        y0 = torch.zeros(*omegas.shape[:-1], 4, dtype=omegas.dtype, device=omegas.device)
        return self.params.rollout(omegas, y0)

    def command(self, q, qd, q_des, qd_des, qdd_des) -> torch.Tensor:
        """The lower-level policy's torque before saturation: PD tracking of the DMP with
        inverse-dynamics feed-forward (computed torque: u = M(q) (qdd_des + PD) + C(q, qd) qd +
        g(q))."""
        acc = qdd_des + self.controller(q, qd, q_des, qd_des)
        return self.chain.inverse_dynamics(q, qd, acc)

    def control(self, q, qd, q_des, qd_des, qdd_des) -> torch.Tensor:
        """The lower-level policy: :meth:`command` saturated at the joints' torque limits."""
        u = self.command(q, qd, q_des, qd_des, qdd_des)
        lim = self.torque_limit.to(u)
        return torch.maximum(torch.minimum(u, lim), -lim)

    def hand_state(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Ball state in the hand ``(B..., 4)``: tip position and velocity."""
        return torch.cat([self.chain.tip_position(q), self.chain.tip_velocity(q, qd)], -1)

    def flight_step(self, b: torch.Tensor) -> torch.Tensor:
        """The true flight with drag over one ``ball_dt`` from ``b (B..., 4)`` (5 RK4 steps)."""
        sub = 5
        h = self.ball_dt / sub
        g = torch.tensor([0.0, -self.gravity], dtype=b.dtype, device=b.device)

        def f(b):
            v = b[..., 2:]
            a = g - self.drag * v.norm(dim=-1, keepdim=True) * v
            return torch.cat([v, a], -1)

        for _ in range(sub):
            k1 = f(b)
            k2 = f(b + 0.5 * h * k1)
            k3 = f(b + 0.5 * h * k2)
            k4 = f(b + h * k3)
            b = b + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        return b

    def ball_flight(self, b0: torch.Tensor) -> torch.Tensor:
        """True flight with drag from ``b0 (B..., 4)``: ``(B..., Tb+1, 4)`` every ball_dt."""
        b, path = b0, [b0]
        for _ in range(self.ball_steps):
            b = self.flight_step(b)
            path.append(b)
        return torch.stack(path, -2)

    def simulate(self, contexts, omegas, generator=None) -> Outcome:
        self.check_contexts(contexts)
        self.check_omegas(omegas)
        q_des, qd_des, qdd_des = self.desired(omegas)
        release = self.release_step(omegas)
        q = torch.zeros(*omegas.shape[:-1], 4, dtype=omegas.dtype)
        qd = torch.zeros_like(q)
        qs, qds, us = [q], [qd], []
        for t in range(self.steps):
            u = self.control(q, qd, q_des[..., t, :], qd_des[..., t, :], qdd_des[..., t, :])
            q, qd = self.chain.step(q, qd, u, self.control_dt, substeps=self.substeps)
            qs.append(q)
            qds.append(qd)
            us.append(u)
        x = torch.cat([torch.stack(qs, -2), torch.stack(qds, -2)], -1)
        x_rel = self.state_at(x, release)
        b0 = self.hand_state(x_rel[..., :4], x_rel[..., 4:])
        if self.release_noise > 0:  # alpha (7.5 cm, 7.5 cm, 0.3 m/s, 0.3 m/s) N(0, I)
            std = self.release_noise * torch.tensor(RELEASE_NOISE_STD, dtype=b0.dtype)
            b0 = b0 + std * randn_per_item(generator, b0.shape, b0.dtype)
        return {
            "q": x[..., :4],
            "qd": x[..., 4:],
            "u": torch.stack(us, -2),
            "ball": self.ball_flight(b0),
            "release": release.to(omegas.dtype),
        }

    # -- scoring -----------------------------------------------------------------------
    def ground_reaction(self, outcome: Outcome) -> tuple[torch.Tensor, ...]:
        """The foot's ground reaction ``(F_x, F_y, tau_ankle)``, each ``(B..., T)``, from the
        recorded (q, qd) (accelerations as finite differences over ``control_dt``)."""
        q, qd = outcome["q"], outcome["qd"]
        qdd = (qd[..., 1:, :] - qd[..., :-1, :]) / self.control_dt
        return self.chain.ground_reaction(q[..., :-1, :], qd[..., :-1, :], qdd)

    def centre_of_pressure(self, outcome: Outcome) -> torch.Tensor:
        """CoP x relative to the ankle ``(B..., T)`` from the recorded trajectory; where the
        vertical ground force is <= 0 (lift-off) it is ``liftoff_cop`` beyond the toe."""
        fx, fy, tau = self.ground_reaction(outcome)
        cop = tau / fy.clamp_min(1e-6)
        return torch.where(fy > 0, cop, torch.full_like(cop, self.toe + self.liftoff_cop))

    def centre_of_mass_x(self, outcome: Outcome) -> torch.Tensor:
        """Whole-body CoM x relative to the ankle ``(B..., T)`` (states 1 .. T)."""
        return self.chain.centre_of_mass(outcome["q"][..., 1:, :])[..., 0]

    def capture_point(self, outcome: Outcome) -> torch.Tensor:
        """Capture point x ``(B..., T)``: x_com + xd_com / sqrt(g / y_com), the linear inverted
        pendulum's point where the CoM would come to rest (states 1 .. T)."""
        q, qd = outcome["q"][..., 1:, :], outcome["qd"][..., 1:, :]
        m = self.chain.masses.to(dtype=q.dtype, device=q.device)
        com = self.chain.centre_of_mass(q)
        v = torch.einsum("i,...ia->...a", m, self.chain.com_velocities(q, qd)) / m.sum()
        omega0 = torch.sqrt(self.gravity / com[..., 1].clamp_min(0.05))
        return com[..., 0] + v[..., 0] / omega0

    def _outside_foot(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x - self.toe) + torch.relu(-self.heel - x)

    def cop_excess(self, outcome: Outcome) -> torch.Tensor:
        """Distance (m) of the CoP outside [-heel, toe] per step ``(B..., T)`` (lift-off:
        ``liftoff_cop``), whatever the task's ``balance``."""
        return self.balance_excess(outcome, "cop")

    def balance_point(self, outcome: Outcome, measure: str | None = None) -> torch.Tensor:
        """x (m, from the ankle) per step ``(B..., T)`` of the point that ``measure`` (default:
        the task's ``balance``) keeps over the foot: the CoP (``liftoff_cop`` beyond the toe
        at lift-off), the CoM, or the capture point."""
        measure = self.balance if measure is None else measure
        if measure == "cop":
            return self.centre_of_pressure(outcome)
        if measure == "com":
            return self.centre_of_mass_x(outcome)
        if measure == "capture_point":
            return self.capture_point(outcome)
        raise ConfigError(f"balance={measure!r} is unknown; allowed: {list(BALANCE_MEASURES)}")

    def balance_excess(self, outcome: Outcome, measure: str | None = None) -> torch.Tensor:
        """Distance (m) of the `balance_point` outside the foot [-heel, toe] per step
        ``(B..., T)``, at most ``liftoff_cop``."""
        return self._outside_foot(self.balance_point(outcome, measure)).clamp_max(self.liftoff_cop)

    def balance_violation(self, outcome: Outcome, measure: str | None = None) -> torch.Tensor:
        """The squared `balance_excess` (m^2) per step ``(B..., T)`` of ``measure`` (default:
        the task's ``balance``)."""
        return self.balance_excess(outcome, measure) ** 2

    def limit_distance(self, outcome: Outcome, margin: float | torch.Tensor = 0.0) -> torch.Tensor:
        """The distance of x = (q, qd) beyond its limits shrunk by ``margin`` (rad, rad/s; a
        number or one per entry ``(8,)``) per step and entry ``(B..., T, 8)`` (states 1 .. T; 0
        inside)."""
        if isinstance(margin, torch.Tensor):
            margin = margin.to(outcome["q"])
        x = torch.cat([outcome["q"][..., 1:, :], outcome["qd"][..., 1:, :]], -1)
        lo, hi = self.x_lower.to(x) + margin, self.x_upper.to(x) - margin
        return torch.relu(lo - x) + torch.relu(x - hi)

    def limit_excess(self, outcome: Outcome) -> torch.Tensor:
        """The largest distance beyond a limit ``(B...,)``, over the states 1 .. T and the 8
        entries of (q, qd) (rad or rad/s; 0 inside the limits)."""
        return self.limit_distance(outcome).amax((-1, -2))

    def limit_violation(self, outcome: Outcome, margin: float | torch.Tensor = 0.0) -> torch.Tensor:
        """The journal's f_c per step ``(B..., T)`` (states 1 .. T): sum over the 8 entries of x
        = (q, qd) of the squared distance beyond ``q_lower`` / ``q_upper`` / ``qd_limit`` (rad,
        rad/s; shrunk by ``margin``, as :meth:`limit_distance`), zero inside the limits."""
        return (self.limit_distance(outcome, margin) ** 2).sum(-1)

    def penalty_violation(self, outcome: Outcome) -> torch.Tensor:
        """f_c per step ``(B..., T)`` of the task's ``penalty``: :meth:`limit_violation`, or the
        squared excess (m^2) of a balance measure outside the foot."""
        if self.penalty == "joint_limits":
            return self.limit_violation(outcome, self.penalty_margin)
        return self.balance_violation(outcome, self.penalty)

    def energy(self, outcome: Outcome) -> torch.Tensor:
        """sum_t u_t^T u_t (N^2 m^2): ``(B...,)``."""
        u = outcome["u"]
        return (u * u).sum((-1, -2))

    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        return ball_path_error(outcome["ball"], contexts)

    def reward_terms(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """The reward's three costs ``(B...,)``: ``error`` (c1 min_t ||b_t - s||), ``penalty``
        (c2 sum_t f_c(x_t)) and ``torque`` (c3 sum_t u_t^T u_t); with ``balance_weight`` > 0
        (beyond the journal) a fourth, ``balance`` (that weight x sum_t of the squared distance
        (m^2) of the ``balance`` measure outside the foot). The reward is minus their sum."""
        terms = {
            "error": self.error_weight * self.error(outcome, contexts),
            "penalty": self.penalty_weight * self.penalty_violation(outcome).sum(-1),
            "torque": self.torque_cost * self.energy(outcome),
        }
        if self.balance_weight > 0:
            terms["balance"] = self.balance_weight * self.balance_violation(outcome).sum(-1)
        return terms

    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        return -sum(self.reward_terms(outcome, contexts).values())

    def flags(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``limits``: a joint angle or speed left its limits at some step; ``fell``: the
        ``balance`` measure (CoM by default) left the foot; ``cop_fell``: the centre of pressure
        did (the strictest measure). All three whatever the ``penalty``."""
        dtype = outcome["q"].dtype
        limits = (self.limit_violation(outcome) > 0).any(-1)
        fell = (self.balance_violation(outcome) > 0).any(-1)
        cop_fell = (self.cop_excess(outcome) > 0).any(-1)
        return {"limits": limits.to(dtype), "fell": fell.to(dtype), "cop_fell": cop_fell.to(dtype)}

    def in_far_region(self, contexts: torch.Tensor) -> torch.Tensor:
        """``(B...,)`` bool: the target is at or beyond ``far_region`` in both x and y."""
        return (contexts[..., 0] >= self.far_region[0]) & (contexts[..., 1] >= self.far_region[1])

    def metrics(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``limit_violation``: sum_t of the journal's f_c (unweighted); ``limit_excess``: the
        largest distance beyond a limit (rad or rad/s, :meth:`limit_excess`), ``angle_excess``
        (rad) and ``speed_excess`` (rad/s) the same over the angles and over the speeds;
        ``cop_excess`` and ``balance_excess``: the largest distance (m) outside the foot of the
        CoP and of the ``balance`` measure; ``error_far`` and ``error_near``: the error (m) for
        targets at or beyond ``far_region`` in both x and y (the paper's errors grow above [13,
        3] m) and for the rest (nan for the other region)."""
        error = self.error(outcome, contexts)
        far = self.in_far_region(contexts)
        nan = torch.full_like(error, float("nan"))
        beyond = self.limit_distance(outcome)  # (B..., T, 8): the angles, then the speeds
        return {
            "limit_violation": (beyond**2).sum(-1).sum(-1),  # limit_violation(outcome).sum(-1)
            "limit_excess": beyond.amax((-1, -2)),  # limit_excess(outcome)
            "angle_excess": beyond[..., :4].amax((-1, -2)),
            "speed_excess": beyond[..., 4:].amax((-1, -2)),
            "cop_excess": self.cop_excess(outcome).amax(-1),
            "balance_excess": self.balance_excess(outcome).amax(-1),
            "error_far": torch.where(far.to(error.device), error, nan),
            "error_near": torch.where(far.to(error.device), nan, error),
        }

    # -- forward models (GPREPS) -------------------------------------------------------
    def node_data(self, name, contexts, omegas, outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """``dynamics`` (q, qd, u)_t -> (q, qd)_{t+1} (``robot_model: tracking``: (e, u - u_cmd,
        q)_t -> e_{t+1}, e = (q, qd) - (q_des, qd_des) the DMP tracking error, u_cmd the torque
        before saturation); ``release`` (q, qd)(t_r) -> b_0 (``release_model: hand``: b_0 minus
        the hand's state, :meth:`hand_state`); ``flight`` b_k -> b_{k+1}."""
        out = outcome
        x = torch.cat([out["q"], out["qd"]], -1)  # (N, T+1, 8)
        if name == "dynamics" and self.robot_model == "tracking":
            q_des, qd_des, qdd_des = self.desired(omegas.to(x.dtype))
            e = x - torch.cat([q_des, qd_des], -1)  # the tracking error (N, T+1, 8)
            q, qd = out["q"][:, :-1], out["qd"][:, :-1]
            cmd = self.command(q, qd, q_des[:, :-1], qd_des[:, :-1], qdd_des[:, :-1])
            X = torch.cat([e[:, :-1], out["u"] - cmd, q], -1)  # (e, u - u_cmd, q)_t
            return X.reshape(-1, 16), e[:, 1:].reshape(-1, 8)
        if name == "dynamics":
            X = torch.cat([x[:, :-1], out["u"]], -1)
            return X.reshape(-1, 12), x[:, 1:].reshape(-1, 8)
        if name == "release":  # the state at the true t_r (interpolated within the step)
            x_rel = self.state_at(x, out["release"])
            if self.release_model == "hand":  # the ball's offset from the hand's known state
                return x_rel, out["ball"][:, 0] - self.hand_state(x_rel[:, :4], x_rel[:, 4:])
            return x_rel, out["ball"][:, 0]
        if name == "flight":
            ball = out["ball"]
            keep = before_landing(ball[..., 1])  # the flight until (just past) the landing
            return ball[:, :-1][keep], ball[:, 1:][keep]
        raise KeyError(f"ThrowingTask has no forward-model node {name!r}")

    def true_node(self, name: str):
        """The simulator's answer for ``dynamics`` ((q, qd, u)_t -> (q, qd)_{t+1}: the RK4 step
        of the chain; ``robot_model: dynamics`` only), ``release`` ((q, qd)(t_r) -> the hand's
        state, without ``release_noise``; ``release_model: state`` only) or ``flight`` (b_k ->
        b_{k+1}: one ``ball_dt`` of the drag flight)."""
        from gpreps.models.graph import KnownNode

        task = self

        class TrueNode(KnownNode):
            def function(self, X: torch.Tensor) -> torch.Tensor:
                if name == "dynamics":
                    q, qd = task.chain.step(
                        X[..., :4], X[..., 4:8], X[..., 8:12], task.control_dt, task.substeps
                    )
                    return torch.cat([q, qd], -1)
                if name == "release":
                    return task.hand_state(X[..., :4], X[..., 4:])
                return task.flight_step(X)

        if name not in self.model_nodes:
            raise KeyError(f"ThrowingTask has no forward-model node {name!r}")
        if name == "dynamics" and self.robot_model != "dynamics":
            raise NotImplementedError("true_node('dynamics') needs robot_model: dynamics")
        if name == "release" and self.release_model != "state":
            raise NotImplementedError("true_node('release') needs release_model: state")
        return TrueNode(name)

    def rollout(self, graph, contexts, omegas, L: int, generator) -> Outcome:
        """L predicted throws per (context, omega): the controller in the loop of the
        dynamics GP (or, ``robot_model: tracking``, of the tracking-error GP around the DMP's
        reference), the release GP at t_r (``release_model: hand``: the hand's state plus the GP's
        offset), then the flight GP. Fields ``(M, L, ...)``."""
        M = omegas.shape[0]
        o = {"dtype": omegas.dtype, "device": omegas.device}
        des = [d.to(**o)[:, None] for d in self.desired(omegas.to(torch.float64))]
        q_des, qd_des, qdd_des = des  # (M, 1, T+1, 4)
        release = self.release_step(omegas)[:, None].expand(M, L).to(omegas.dtype)
        noise = torch.randn(self.steps + self.ball_steps + 1, M, L, 8, generator=generator)
        noise = noise.to(**o)
        q = torch.zeros(M, L, 4, **o)
        qd = torch.zeros_like(q)
        qs, qds, us = [q], [qd], []
        dyn = graph["dynamics"]
        tracking = self.robot_model == "tracking"
        lim = self.torque_limit.to(**o)
        for t in range(self.steps):
            cmd = self.command(q, qd, q_des[..., t, :], qd_des[..., t, :], qdd_des[..., t, :])
            u = torch.maximum(torch.minimum(cmd, lim), -lim)
            if tracking:  # the error around the known reference; the reference is exact
                e = torch.cat([q - q_des[..., t, :], qd - qd_des[..., t, :]], -1)
                e = dyn.sample(torch.cat([e, u - cmd, q], -1), noise[t])
                q, qd = q_des[..., t + 1, :] + e[..., :4], qd_des[..., t + 1, :] + e[..., 4:]
            else:
                x = dyn.sample(torch.cat([q, qd, u], -1), noise[t])
                q, qd = x[..., :4], x[..., 4:]
            qs.append(q)
            qds.append(qd)
            us.append(u)
        x_rel = self.state_at(torch.cat([torch.stack(qs, -2), torch.stack(qds, -2)], -1), release)
        b = graph["release"].sample(x_rel, noise[self.steps, ..., :4])
        if self.release_model == "hand":  # the learned offset from the hand's known state
            b = b + self.hand_state(x_rel[..., :4], x_rel[..., 4:])
        path = [b]
        flight = graph["flight"]
        for k in range(self.ball_steps):
            b = flight.sample(b, noise[self.steps + 1 + k, ..., :4])
            path.append(b)
        return {
            "q": torch.stack(qs, -2),
            "qd": torch.stack(qds, -2),
            "u": torch.stack(us, -2),
            "ball": torch.stack(path, -2),
            "release": release.to(omegas.dtype),
        }

    def figure(self, policy, targets: Sequence[Sequence[float]] = ((6.0, 1.1), (14.5, 1.2))):
        """The policy mean's throw for two targets (the paper's Fig. 2 pair)."""
        from gpreps.tasks.figures import throwing_motion_figure

        contexts = torch.tensor(targets, dtype=torch.float64)
        outcome = self.simulate(contexts, policy.mean(contexts).to(torch.float64))
        return throwing_motion_figure(self, outcome, contexts)
