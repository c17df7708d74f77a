"""GPREPS's decomposed forward model of robot hockey (``conf/model/hockey.yaml``).

Three nodes: ``strike`` (omega -> the shooter's state after ``strike_distance`` m and its time),
``slide`` (a puck's free motion over ``model_stride`` control steps, both pucks) and
``collision`` (the first puck-puck contact in its contact frame). With ``contact_model:
displacement`` (``conf/model/hockey_displacement.yaml``) the journal version's real-robot node
``displacement`` takes the place of ``collision``: the target's whole displacement from the
shooter's approach (its offset from the target and its speed where it first comes within
``read_distance`` m of it), no contact detected in the recording, no target slide predicted.
:meth:`HockeyForwardModel.node_data` cuts recorded episodes into each node's training data;
:meth:`HockeyForwardModel.rollout` chains the fitted nodes into predicted plays on the
recording grid. The outcome depends on the context (the target starts at (b_x, b_y)).
:class:`~gpreps.tasks.hockey.HockeyTask` hands its ``node_data`` and ``rollout`` to one of
these (``task.forward_model``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from gpreps.errors import ConfigError
from gpreps.sim.hockey_scene import HockeyScene
from gpreps.tasks.base import Outcome

__all__ = ["HockeyForwardModel", "first_contact", "state_after_travel"]


def state_after_travel(puck: torch.Tensor, distance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The first recorded state of a puck ``(B..., T+1, 4)`` at least ``distance`` m from
    its start: ``(state (B..., 4), index (B...,))``; index -1 (and the last state) where it
    never got that far (the paper's racket-puck model predicts the shooter's state after
    20 cm)."""
    far = (puck[..., :2] - puck[..., :1, :2]).norm(dim=-1) >= distance
    idx = far.to(torch.uint8).argmax(-1)
    idx = torch.where(far.any(-1), idx, torch.full_like(idx, puck.shape[-2] - 1))
    state = puck.gather(-2, idx[..., None, None].expand(*idx.shape, 1, 4))[..., 0, :]
    return state, torch.where(far.any(-1), idx, torch.full_like(idx, -1))


def first_contact(outcome: Outcome, column: int) -> torch.Tensor:
    """The first recording interval ``(B...,)`` with contact ``column`` (0: robot-shooter,
    1: puck-puck), -1 where there is none (the contact happened after sample k, by k + 1)."""
    c = outcome["contact"][..., column] > 0
    idx = c.to(torch.uint8).argmax(-1)
    return torch.where(c.any(-1), idx, torch.full_like(idx, -1))


class HockeyForwardModel:
    """The decomposition (module docstring) for episodes of ``steps`` recording intervals of
    ``control_dt`` s in ``scene`` (the pucks' radius and restitution, the shooter's start);
    ``model_stride``, ``strike_distance``, ``strike_min_speed`` and ``contact_margin`` (s) as
    in the task YAML."""

    nodes = ("strike", "slide", "collision")

    #: the puck-puck node: ``collision`` (both velocities after the contact) or
    #: ``displacement`` (the target's displacement from the shooter's approach)
    CONTACT_MODELS = ("collision", "displacement")

    def __init__(
        self,
        scene: HockeyScene,
        control_dt: float,
        steps: int,
        model_stride: int,
        strike_distance: float,
        strike_min_speed: float,
        contact_margin: float,
        contact_model: str = "collision",
        read_distance: float = 0.25,
        strike_inputs: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> None:
        #: the strike node's inputs from omegas ``(B..., 15) -> (B..., k)``; None: omega itself
        #: (the paper's node); :meth:`HockeyTask.strike_features
        #: <gpreps.tasks.hockey.HockeyTask.strike_features>` with ``strike_inputs: racket``
        self.strike_inputs = strike_inputs
        if contact_model not in self.CONTACT_MODELS:
            raise ConfigError(
                f"contact_model={contact_model!r} is unknown: use one of "
                f"{list(self.CONTACT_MODELS)}"
            )
        self.contact_model = contact_model
        self.nodes = ("strike", "slide", contact_model)  # the graph's nodes, in this order
        self.scene = scene
        self.control_dt = float(control_dt)
        self.steps = int(steps)
        self.episode_duration = self.steps * self.control_dt
        self.puck_radius = scene.puck_radius
        self.shooter_start = list(scene.shooter_start)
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
        self.read_distance = float(read_distance)
        if not (math.isfinite(self.read_distance) and self.read_distance > 2 * self.puck_radius):
            raise ConfigError(
                f"read_distance={read_distance!r} must be more than 2 puck_radius = "
                f"{2 * self.puck_radius} m: the approach is read before the pucks can touch"
            )

    def _touch(
        self, p: torch.Tensor, v: torch.Tensor, horizon: float, radius: float | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """When the relative motion ``p + t v`` (``(..., 2)`` each) first reaches ``radius``
        (default ``2 puck_radius``: the pucks touch) within ``[0, horizon]``: ``(t (...),
        touches (...))``; ``t = 0`` where it is already within, the time of closest approach
        where it does not get there."""
        R = 2 * self.puck_radius if radius is None else radius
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

    def strike_x(self, omegas: torch.Tensor) -> torch.Tensor:
        """The strike node's inputs of omegas ``(N, 15)``: ``strike_inputs(omegas)``, or the
        omegas themselves."""
        return omegas if self.strike_inputs is None else self.strike_inputs(omegas)

    def strike_states(self, outcome: Outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """The strike node's answer for each recorded episode ``(N, 5)``: the shooter's first
        state at least ``strike_distance`` m from its start and that sample's time (x, y, vx,
        vy, t); where it never got that far, its last state (at rest) and the episode's
        duration. And ``moved (N,)``: whether it got that far."""
        state, idx = state_after_travel(outcome["shooter"], self.strike_distance)
        moved = idx >= 0
        t = torch.where(moved, idx.to(state.dtype) * self.control_dt, self.episode_duration)
        return torch.cat([state, t[:, None]], -1), moved

    def collision_events(self, outcome: Outcome) -> dict[str, torch.Tensor]:
        """The first puck-puck contact of recorded episodes ``(N, ...)``: ``hit (N,)`` bool,
        ``X (N, 2)`` (the shooter's velocity relative to the target at the sample before the
        contact, in the contact frame at the moment of touch: normal, tangential) and ``Y (N,
        4)`` (both pucks' velocities at the first sample after the contact, in that frame:
        shooter n, t, target n, t), ``after (N,)`` that sample's index."""
        shooter, target, contact = outcome["shooter"], outcome["target"], outcome["contact"]
        c = first_contact(outcome, 1)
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

    @staticmethod
    def _approach_frame(v: torch.Tensor) -> torch.Tensor:
        """The approach frame ``(..., 2, 2)``: rows the direction of ``v`` and its +90 degree
        turn."""
        return HockeyForwardModel._frame(v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12))

    def approach_events(self, contexts, outcome: Outcome) -> dict[str, torch.Tensor]:
        """The displacement node's data of recorded episodes ``(N, ...)``: where the shooter
        first comes within ``read_distance`` of the target's start (the context's (b_x, b_y))
        after its strike, ``read (N,)`` bool, ``X (N, 2)`` (its offset from the target across its
        direction of motion, and its speed, there) and ``Y (N, 2)`` (the target's displacement,
        last recorded position minus start, in that approach frame: along, across). The state
        between two samples moves on from the first with its velocity, as the rollout's chord
        (:meth:`_touch`)."""
        shooter, target = outcome["shooter"], outcome["target"]
        g0 = contexts[..., :2].to(shooter)
        _, s_idx = state_after_travel(shooter, self.strike_distance)
        p = shooter[..., :-1, :2] - g0[:, None]  # (N, T, 2)
        v = shooter[..., :-1, 2:]
        t, crosses = self._touch(p, v, self.control_dt, self.read_distance)
        T = p.shape[-2]
        after = torch.arange(T, device=p.device)[None] >= s_idx.clamp_min(0)[:, None]
        crosses = crosses & after & (s_idx >= 0)[:, None] & (v.norm(dim=-1) > 0)
        read = crosses.any(-1)
        k = crosses.to(torch.uint8).argmax(-1)

        def at(x):
            return x.gather(-2, k[:, None, None].expand(-1, 1, x.shape[-1]))[:, 0]

        tk, pk, vk = at(t[..., None])[:, 0], at(p), at(v)
        F = self._approach_frame(vk)
        offset = (F[:, 1] * (pk + tk[:, None] * vk)).sum(-1)
        X = torch.stack([offset, vk.norm(dim=-1)], -1)
        Y = (F @ (target[:, -1, :2] - g0)[..., None])[..., 0]
        return {"read": read, "X": X, "Y": Y}

    def node_data(self, name, contexts, omegas, outcome) -> tuple[torch.Tensor, torch.Tensor]:
        """Training data of node ``name`` from N recorded episodes (fields ``(N, ...)``):

        - ``strike``: omega ``(15)`` (or its ``strike_inputs``) -> the shooter's first recorded
          state at least ``strike_distance`` m from its start and that sample's time (x, y, vx,
          vy, t), from the episodes where it got that far (all episodes with their final state
          and ``t = duration`` if none did: the node predicts "no strike" by a speed below
          ``strike_min_speed``);
        - ``slide``: a puck's free motion ``b_k -> b_{k+model_stride}`` (x, y, vx, vy), pairs of
          both pucks: the shooter's from its strike state on, the target's from the first
          sample after the first puck-puck contact on, pairs spanning a contact interval
          (either kind) left out; plus each puck's final pair (at rest: it stays);
        - ``collision``: the first puck-puck contact (:meth:`collision_events`): the shooter's
          velocity relative to the resting target in the contact frame ``(2)`` -> both pucks'
          velocities after it in that frame ``(4)``; with no contact in the episodes, one
          pseudo-observation of a frictionless head-on hit (restitution ``puck_restitution^2``,
          as PyBullet combines it) so that the node can be fitted;
        - ``displacement`` (with ``contact_model: displacement``): the shooter's approach ->
          the target's displacement (:meth:`approach_events`), from the episodes where the
          shooter came within ``read_distance`` of the target; with none, one
          pseudo-observation of a pass well wide of it that leaves the target where it is.
        """
        shooter, target = outcome["shooter"], outcome["target"]
        if name == "strike":
            Y, moved = self.strike_states(outcome)
            X = self.strike_x(omegas).to(Y.dtype)
            if not bool(moved.any()):
                return X, Y
            return X[moved], Y[moved]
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
            _, s_idx = state_after_travel(shooter, self.strike_distance)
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
        if name == "displacement" and self.contact_model == "displacement":
            ev = self.approach_events(contexts, outcome)
            if not bool(ev["read"].any()):
                X = torch.tensor([[self.read_distance, 1.0]], dtype=shooter.dtype)
                return X, torch.zeros(1, 2, dtype=shooter.dtype)
            return ev["X"][ev["read"]], ev["Y"][ev["read"]]
        raise KeyError(f"HockeyTask has no forward-model node {name!r} ({self.nodes})")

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
        x = self.strike_x(omegas)
        y = graph["strike"].sample(x[:, None].expand(M, L, -1), noise[0, 0])
        start = torch.tensor([*self.shooter_start, 0.0, 0.0], **o).expand(M, L, 4)
        struck = y[..., 2:4].norm(dim=-1) >= self.strike_min_speed
        s = torch.where(struck[..., None], y[..., :4], start)
        t_strike = torch.where(struck, y[..., 4], torch.zeros_like(y[..., 4]))
        t_strike = t_strike.clamp(0.0, self.episode_duration)
        g = torch.cat(
            [contexts[:, None, :2].to(**o).expand(M, L, 2), torch.zeros(M, L, 2, **o)], -1
        )
        if self.contact_model == "displacement":
            S, G = self._approach(graph, g, s, struck, noise, Dt, Ns)
            contact = None
        else:
            S, G, contact = self._collide(graph, g, s, struck, noise, Dt, Ns)
        # on the recording grid, relative to the strike sample k0: m samples per model step
        SG = torch.cat([torch.stack(S, -2), torch.stack(G, -2)], -1)  # (M, L, Ns+1, 8)
        x = torch.arange(m, **o) / m
        fine = self._hermite(SG, x, Dt)  # (M, L, Ns, m, 8)
        if contact is not None:
            fine = self._contact_lines(SG, fine, contact, x * Dt)
        fine = torch.cat([fine.reshape(M, L, Ns * m, 8), SG[..., -1:, :]], -2)
        # shift to the episode's time: sample i is sample i - k0 after the strike
        k0 = (t_strike / dt).round().long()
        i = torch.arange(self.steps + 1, device=o["device"]) - k0[..., None]  # (M, L, T+1)
        out = fine.gather(-2, i.clamp(0, Ns * m)[..., None].expand(M, L, self.steps + 1, 8))
        # before the strike the shooter rests at its start
        shooter = torch.where((i < 0)[..., None], start[..., None, :], out[..., :4])
        return {"shooter": shooter, "target": out[..., 4:]}

    def _collide(self, graph, g, s, struck, noise, Dt: float, Ns: int):
        """The collision variant's model steps (:meth:`rollout`): the ``slide`` node moves both
        pucks (the target rests until it is hit); the first touch is found on the shooter's
        chord and the ``collision`` node gives both velocities after it. The states ``S, G``
        (lists of ``(M, L, 4)``, the start and one per model step) and the contact: its model
        step ``jc (M, L)`` (-1: none), time within it ``tc``, the shooter's velocity before it
        ``v_in``, both touch points and both velocities after it."""
        M, L = struck.shape
        zero2 = torch.zeros_like(g[..., :2])
        hit = torch.zeros_like(struck)
        jc = torch.full((M, L), -1, dtype=torch.long, device=g.device)
        tc, v_in = torch.zeros_like(zero2[..., 0]), zero2.clone()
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
        return S, G, (jc, tc, v_in, touch_s, touch_g, v_s, v_g)

    @staticmethod
    def _contact_lines(SG: torch.Tensor, fine: torch.Tensor, contact, q: torch.Tensor):
        """``fine`` (the Hermite grid, ``(M, L, Ns, m, 8)``) with the contact's model step
        replaced by straight lines before and after the touch (``contact``: what
        :meth:`_collide` returns; ``q (m,)``: the sample times within a step)."""
        jc, tc, v_in, touch_s, touch_g, v_s, v_g = contact
        M, L, Ns, m, _ = fine.shape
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
        steps = torch.arange(Ns, device=fine.device)
        in_step = (steps == jc[..., None])[..., None, None]  # (M, L, Ns, 1, 1)
        return torch.where(in_step, torch.cat([lin_s, lin_g], -1)[..., None, :, :], fine)

    def _approach(self, graph, g, s, struck, noise, Dt: float, Ns: int):
        """The displacement variant's model steps (:meth:`rollout`): the ``slide`` node moves
        the shooter; where its chord first comes within ``read_distance`` of the resting target,
        the ``displacement`` node gives the target's displacement from its approach (offset
        across its motion, speed), and the target moves there in the model step after the one
        in which the shooter passes its closest approach (or at the end). The states ``S, G``:
        lists of ``(M, L, 4)``, one per model step and the start."""
        slide, disp = graph["slide"], graph["displacement"]
        g0 = g[..., :2]
        read = torch.zeros_like(struck)
        jumped = torch.zeros_like(struck)
        g_final = g0.clone()
        S, G = [s], [g]
        for j in range(Ns):
            s_next = slide.sample(s[None], noise[j + 1, :1, ..., :4])[0]
            s_next = torch.where(struck[..., None], s_next, s)
            p = s[..., :2] - g0
            v = (s_next[..., :2] - s[..., :2]) / Dt
            t, crosses = self._touch(p, v, Dt, self.read_distance)
            new = crosses & ~read & struck & (v.norm(dim=-1) > 0)
            F = self._approach_frame(v)
            offset = (F[..., 1, :] * (p + t[..., None] * v)).sum(-1)
            y = disp.sample(torch.stack([offset, v.norm(dim=-1)], -1), noise[-1, 1, ..., :2])
            moved = g0 + (F.transpose(-1, -2) @ y[..., None])[..., 0]
            g_final = torch.where(new[..., None], moved, g_final)
            read = read | new
            gone = (s_next[..., :2] - g0) * v  # moving away from the target: passed it
            G.append(torch.cat([torch.where(jumped[..., None], g_final, g0), g[..., 2:]], -1))
            jumped = jumped | (read & (gone.sum(-1) >= 0))
            s = s_next
            S.append(s)
        G[-1] = torch.cat([torch.where(read[..., None], g_final, g0), g[..., 2:]], -1)
        return S, G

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
