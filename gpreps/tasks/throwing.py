"""Ball throwing with a 4-link planar robot that must keep its balance (paper Fig. 2 and 3).

The robot (ankle, knee, hip, shoulder; :class:`gpreps.sim.planar_chain.PlanarChain`) starts
upright at rest. One DMP per joint (``dmp_weights`` basis functions each, goal = upright, goal
velocity 0) gives the desired joint trajectory; a saturated PD controller with inverse-dynamics
feed-forward tracks it at ``control_dt``; the chain is integrated exactly (RK4, ``substeps``
per control step). The ball sits in the hand (tip of link 4) until the release time t_r, then
flies with gravity and quadratic drag for ``flight_time`` s, recorded every ``ball_dt``.

omega (41): the DMP shape weights (joint-major, 4 x 10) and t_r. Context s = target (x, y).

Reward (paper):  r = -min_t ||b_t - s|| - c1 sum_t f_c(x_t) - c2 sum_t u_t^T H u_t
(:meth:`reward_terms`) with H = diag(1 / torque_limit^2) (``energy_cost`` = c2) and f_c the
squared distance (m) of a balance point outside the foot [-heel, toe] (``fall_penalty`` = c1),
chosen by ``balance``:

* ``com`` (default): the whole-body centre of mass, a function of the robot's state as the
  paper's f_c(x_t) is (the CoP is not: it needs the accelerations);
* ``capture_point``: x_com + xd_com / sqrt(g / y_com) (linear inverted pendulum), state-only
  too, stricter than the CoM for fast motions;
* ``cop``: the centre of pressure from the recorded (q, qd) (accelerations as finite
  differences over ``control_dt``; where the vertical ground force is <= 0 the foot lifts off and
  the CoP counts as ``liftoff_cop`` m beyond the toe): the strictest, a flat foot that must not
  tip.

Whatever the measure, `flags` reports ``fell`` (the chosen measure left the foot) and
``cop_fell`` (the CoP did), and `metrics` the largest excess of both (m) and the error of the
far targets (``far_region``) apart from the rest. All measures are functions of the recorded
(q, qd) trajectory only, so the reward is the same function of real and of predicted
trajectories. The outcome does not depend on the context (the throw does not know the target).

Release: the ball leaves the hand at exactly t_r: the joint state at t_r is interpolated
linearly within its control step (`state_at`), so the landing, and the reward, are continuous
in t_r. The release GP learns from that interpolated state.

Forward models (paper): robot dynamics (q, qd, u)_t -> (q, qd)_{t+1}; release
(q, qd)(t_r) -> ball state b_0 = (x, y, vx, vy); ball flight b_k -> b_{k+1}. The controller
(a known function) is in the loop of every predicted step.

Initial policy: the DMP imitates a hand-made overhand throw (``demo_*``: a backward wind-up bump
and a forward swing bump of the shoulder, with a forward lean of the hip during the swing,
released at ``demo_release``). Exploration (:meth:`initial_policy`) is per joint: a weight's std
moves its joint's desired angle by at most ``initial_weight_std`` rad (one value per joint:
ankle, knee, hip, shoulder; the late basis functions act through a small phase, so their
weights need larger steps for the same motion, see :meth:`weight_response`); the release
time's is ``initial_release_std`` s.

Why the defaults are what they are (the balance measure, the lean, the exploration, c1, c2,
the oracle that shows every grid target is reachable), with the measurements: docs/throwing.md.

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
from gpreps.tasks.base import ModelBasedTask, Outcome, ball_path_error, before_landing

BALANCE_MEASURES = ("com", "capture_point", "cop")
"""Balance measures of the f_c term (``balance`` in the task YAML; module docstring)."""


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
    batch_execution = True  # a noise-free simulator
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
        torque_limit: Sequence[float] = (400.0, 400.0, 300.0, 150.0),
        dmp_weights: int = 10,
        heel: float = 0.1,
        toe: float = 0.2,
        liftoff_cop: float = 1.0,
        drag: float = 0.01,
        flight_time: float = 3.0,
        ball_dt: float = 0.05,
        fall_penalty: float = 100.0,
        energy_cost: float = 0.004,
        demo_windup_amplitude: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        demo_swing_amplitude: Sequence[float] = (0.0, 0.0, 0.15, 1.0),
        demo_windup: Sequence[float] = (0.2, 1.0),
        demo_swing: Sequence[float] = (0.7, 1.5),
        demo_release: float = 0.8,
        initial_weight_std: float | Sequence[float] = (0.005, 0.005, 0.02, 0.15),
        initial_release_std: float = 0.07,
        balance: str = "com",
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
        self.fall_penalty = float(fall_penalty)
        self.energy_cost = float(energy_cost)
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

    def control(self, q, qd, q_des, qd_des, qdd_des) -> torch.Tensor:
        """The lower-level policy: PD tracking of the DMP with inverse-dynamics feed-forward
        (computed torque: u = M(q) (qdd_des + PD) + C(q, qd) qd + g(q)), saturated at the
        joints' torque limits."""
        acc = qdd_des + self.controller(q, qd, q_des, qd_des)
        u = self.chain.inverse_dynamics(q, qd, acc)
        lim = self.torque_limit.to(u)
        return torch.maximum(torch.minimum(u, lim), -lim)

    def hand_state(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Ball state in the hand ``(B..., 4)``: tip position and velocity."""
        return torch.cat([self.chain.tip_position(q), self.chain.tip_velocity(q, qd)], -1)

    def ball_flight(self, b0: torch.Tensor) -> torch.Tensor:
        """True flight with drag from ``b0 (B..., 4)``: ``(B..., Tb+1, 4)`` every ball_dt."""
        sub = 5
        h = self.ball_dt / sub
        g = torch.tensor([0.0, -self.gravity], dtype=b0.dtype, device=b0.device)

        def f(b):
            v = b[..., 2:]
            a = g - self.drag * v.norm(dim=-1, keepdim=True) * v
            return torch.cat([v, a], -1)

        b, path = b0, [b0]
        for _ in range(self.ball_steps):
            for _ in range(sub):
                k1 = f(b)
                k2 = f(b + 0.5 * h * k1)
                k3 = f(b + 0.5 * h * k2)
                k4 = f(b + h * k3)
                b = b + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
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

    def balance_violation(self, outcome: Outcome) -> torch.Tensor:
        """f_c per step ``(B..., T)``: the squared `balance_excess` of the task's measure."""
        return self.balance_excess(outcome) ** 2

    def energy(self, outcome: Outcome) -> torch.Tensor:
        """sum_t u_t^T H u_t with H = diag(1 / torque_limit^2): ``(B...,)``."""
        u = outcome["u"] / self.torque_limit.to(outcome["u"])
        return (u * u).sum((-1, -2))

    def error(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        return ball_path_error(outcome["ball"], contexts)

    def reward_terms(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """The reward's three costs ``(B...,)``: ``error`` (m), ``balance`` (c1 sum_t f_c(x_t))
        and ``energy`` (c2 sum_t u^T H u); the reward is minus their sum."""
        return {
            "error": self.error(outcome, contexts),
            "balance": self.fall_penalty * self.balance_violation(outcome).sum(-1),
            "energy": self.energy_cost * self.energy(outcome),
        }

    def reward(self, outcome: Outcome, contexts: torch.Tensor) -> torch.Tensor:
        t = self.reward_terms(outcome, contexts)
        return -t["error"] - t["balance"] - t["energy"]

    def flags(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``fell``: the task's balance measure left the foot at some step; ``cop_fell``: the
        centre of pressure did (the strictest measure, reported whatever ``balance`` is)."""
        dtype = outcome["q"].dtype
        fell = (self.balance_violation(outcome) > 0).any(-1)
        cop_fell = (self.cop_excess(outcome) > 0).any(-1)
        return {"fell": fell.to(dtype), "cop_fell": cop_fell.to(dtype)}

    def metrics(self, outcome: Outcome, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        """``cop_excess``: the largest CoP distance outside the foot (m) of each throw;
        ``balance_excess``: the same for the task's balance measure; ``error_far`` and
        ``error_near``: the error (m) for targets at or beyond ``far_region`` in both x and y (the
        paper's errors grow above [13, 3] m) and for the rest (nan for the other region)."""
        error = self.error(outcome, contexts)
        far = (contexts[..., 0] >= self.far_region[0]) & (contexts[..., 1] >= self.far_region[1])
        nan = torch.full_like(error, float("nan"))
        return {
            "cop_excess": self.cop_excess(outcome).amax(-1),
            "balance_excess": self.balance_excess(outcome).amax(-1),
            "error_far": torch.where(far.to(error.device), error, nan),
            "error_near": torch.where(far.to(error.device), nan, error),
        }

    # -- forward models (GPREPS) -------------------------------------------------------
    def node_data(self, name, contexts, omegas, outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """``dynamics`` (q, qd, u)_t -> (q, qd)_{t+1}; ``release`` (q, qd)(t_r) -> b_0;
        ``flight`` b_k -> b_{k+1}."""
        out = outcome
        x = torch.cat([out["q"], out["qd"]], -1)  # (N, T+1, 8)
        if name == "dynamics":
            X = torch.cat([x[:, :-1], out["u"]], -1)
            return X.reshape(-1, 12), x[:, 1:].reshape(-1, 8)
        if name == "release":  # the state at the true t_r (interpolated within the step)
            return self.state_at(x, out["release"]), out["ball"][:, 0]
        if name == "flight":
            ball = out["ball"]
            keep = before_landing(ball[..., 1])  # the flight until (just past) the landing
            return ball[:, :-1][keep], ball[:, 1:][keep]
        raise KeyError(f"ThrowingTask has no forward-model node {name!r}")

    def rollout(self, graph, contexts, omegas, L: int, generator) -> Outcome:
        """L predicted throws per (context, omega): the controller in the loop of the
        dynamics GP, the release GP at t_r, then the flight GP. Fields ``(M, L, ...)``."""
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
        for t in range(self.steps):
            u = self.control(q, qd, q_des[..., t, :], qd_des[..., t, :], qdd_des[..., t, :])
            x = dyn.sample(torch.cat([q, qd, u], -1), noise[t])
            q, qd = x[..., :4], x[..., 4:]
            qs.append(q)
            qds.append(qd)
            us.append(u)
        x_rel = self.state_at(torch.cat([torch.stack(qs, -2), torch.stack(qds, -2)], -1), release)
        b = graph["release"].sample(x_rel, noise[self.steps, ..., :4])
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
        from gpreps.plots import throwing_motion_figure

        contexts = torch.tensor(targets, dtype=torch.float64)
        outcome = self.simulate(contexts, policy.mean(contexts).to(torch.float64))
        return throwing_motion_figure(self, outcome, contexts)
