"""The 4-link pendulum (paper Table 2): calibration against discrete LQR, C = 0, bad input.

The reference controller is an independent one: discrete-time LQR (scipy's Riccati solver) on
the linearisation of the task's own step map at upright, taken by autograd. The task's reward
limits are meaningful only if LQR balances with a reward well above -1.5, a controller with
gains a little too small (0.6 LQR) lands between -1.5 and -100, and the random initial policy
falls (below -100).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.config import CONF_DIR
from gpreps.errors import ConfigError
from gpreps.learners.reps import ContextualREPS
from gpreps.tasks.pendulum import PendulumTask

DT = torch.float64


@pytest.fixture(scope="module")
def task() -> PendulumTask:
    return instantiate(OmegaConf.load(f"{CONF_DIR}/task/pendulum.yaml"))


def lqr_omega(task: PendulumTask) -> torch.Tensor:
    """Discrete LQR gains (as omega) for the task's Q and a small torque cost."""
    n = task.n

    def f(x, u):
        q, qd = task.chain.step(x[:n], x[n:], u, task.control_dt, task.substeps)
        return torch.cat([q, qd])

    x0, u0 = torch.zeros(2 * n, dtype=DT), torch.zeros(n, dtype=DT)
    A = torch.autograd.functional.jacobian(lambda x: f(x, u0), x0).numpy()
    B = torch.autograd.functional.jacobian(lambda u: f(x0, u), u0).numpy()
    Q, R = task.Q.numpy(), 1e-4 * np.eye(n)
    P = sl.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    assert np.abs(np.linalg.eigvals(A + B @ K)).max() < 1.0
    return torch.as_tensor(K, dtype=DT).reshape(-1)


def rollout(task, omega, n=20, seed=1):
    c = torch.zeros(n, 0, dtype=DT)
    out = task.simulate(c, omega.expand(n, -1), torch.Generator().manual_seed(seed))
    return out, task.reward(out, c)


def test_the_reward_limits_separate_good_poor_and_falling(task):
    K = lqr_omega(task)
    out, r = rollout(task, K)
    assert out["fell"].sum() == 0 and r.mean() > -1.0  # LQR: -0.38
    out, r = rollout(task, 0.6 * K)
    assert out["fell"].sum() == 0 and -100 < r.mean() < -1.5  # too soft: -2.9
    c = torch.zeros(20, 0, dtype=DT)
    pol = task.initial_policy()
    omegas = pol.sample(c, torch.Generator().manual_seed(0))
    out = task.simulate(c, omegas, torch.Generator().manual_seed(0))
    assert out["fell"].mean() == 1 and task.reward(out, c).max() < -100  # the random policy


def test_upright_is_an_equilibrium_and_the_fall_freezes_the_state():
    t = PendulumTask(start_std=0.0)
    out, r = rollout(t, torch.zeros(t.omega_dim, dtype=DT), n=2)
    assert float(r.abs().max()) < 1e-20 and out["fell"].sum() == 0
    t = PendulumTask(start_std=0.05)
    out, _ = rollout(t, torch.zeros(t.omega_dim, dtype=DT), n=3)
    assert out["fell"].tolist() == [1.0, 1.0, 1.0]
    for b in range(3):
        k = int(out["alive"][b].sum())  # steps before the fall; the state is frozen after
        assert 0 < k < t.steps
        theta = torch.cumsum(out["q"][b], -1).abs().amax(-1)
        assert theta[k] > t.fall_angle and bool((theta[:k] <= t.fall_angle).all())
        torch.testing.assert_close(out["q"][b, k:], out["q"][b, k].expand_as(out["q"][b, k:]))
        assert float(out["qd"][b, k + 1 :].abs().max()) == 0.0
        assert float(out["u"][b, k:].abs().max()) == 0.0
        # the reward: the quadratic cost while upright, fall_cost from the fall on
        x = torch.cat([out["q"][b], out["qd"][b]], -1)
        quad = sum(float(x[j] @ t.Q @ x[j]) for j in range(1, k))
        ref = -(quad + (t.steps - k + 1) * t.fall_cost)
        r = t.reward({f: v[b] for f, v in out.items()}, torch.zeros(0, dtype=DT))
        assert abs(float(r) - ref) <= 1e-9 * abs(ref)


def test_reward_is_minus_the_quadratic_form_summed(task):
    out, r = rollout(task, lqr_omega(task), n=3)
    x = torch.cat([out["q"], out["qd"]], -1)[:, 1:]
    ref = -torch.tensor([sum(float(xt @ task.Q @ xt) for xt in xb) for xb in x])
    torch.testing.assert_close(r, ref.to(DT))


@pytest.mark.parametrize("kind", ["sin", "clip"])
def test_saturation_keeps_torques_within_the_limits(kind):
    t = PendulumTask(saturation=kind)
    v = torch.linspace(-3000, 3000, 101, dtype=DT)[:, None].expand(101, 4)
    u = t.saturate(v)
    assert bool((u.abs() <= t.torque_limit + 1e-9).all())
    small = torch.full((1, 4), 1e-3, dtype=DT)
    torch.testing.assert_close(t.saturate(small), small, rtol=1e-6, atol=0)


def test_the_context_is_empty_and_the_contract_holds(task, short_pendulum_contract):
    assert task.context_dim == 0 and task.omega_dim == 32
    assert tuple(task.eval_contexts().shape) == (20, 0)
    assert tuple(task.sample_contexts(5).shape) == (5, 0)
    # gpreps.testing: shapes, batching, seeds, node data, rollout (a short episode: it is fast);
    # check_task on the shipped pendulum with 0.5 s episodes raises on a broken contract
    report, _ = short_pendulum_contract
    assert "node_data + rollout replay" in report


def test_offset_adds_four_parameters():
    t = PendulumTask(offset=True)
    assert t.omega_dim == 36
    omega = torch.zeros(36, dtype=DT)
    omega[32:] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    K, k = t.gains(omega)
    assert K.abs().sum() == 0 and k.tolist() == [1.0, 2.0, 3.0, 4.0]


def test_node_data_holds_the_steps_before_a_fall_only(task):
    c = torch.zeros(4, 0, dtype=DT)
    omegas = task.initial_policy().sample(c, torch.Generator().manual_seed(3))
    out = task.simulate(c, omegas, torch.Generator().manual_seed(3))
    X, Y = task.node_data("dynamics", c, omegas, out)
    assert X.shape == (int(out["alive"][:, :-1].sum()), 12) and Y.shape == (X.shape[0], 8)
    assert bool(task.upright(X[:, :4]).all())
    with pytest.raises(KeyError, match="release"):
        task.node_data("release", c, omegas, out)


def test_reps_with_an_empty_context_matches_episodic_reps():
    """C = 0: the contextual dual reduces to episodic REPS, w_i ~ exp(R_i / eta) with eta the
    minimiser of eta eps + eta log mean exp(R / eta) (a 1-D scipy solve here)."""
    from scipy.optimize import minimize_scalar
    from scipy.special import logsumexp

    g = torch.Generator().manual_seed(0)
    N, W, eps = 200, 3, 0.5
    omegas = torch.randn(N, W, generator=g, dtype=DT)
    R = -(omegas - torch.tensor([1.0, -0.5, 0.2], dtype=DT)).pow(2).sum(-1)
    r = R.numpy()

    def dual(log_eta):
        eta = np.exp(log_eta)
        return eta * eps + eta * (logsumexp(r / eta) - np.log(N))

    eta = np.exp(minimize_scalar(dual, bounds=(-10, 10), method="bounded").x)
    w = np.exp(r / eta - logsumexp(r / eta))
    from gpreps.policies.upper import LinearGaussianPolicy

    pol = LinearGaussianPolicy.isotropic(torch.zeros(W, dtype=DT), 1.0, context_dim=0)
    stats = ContextualREPS(epsilon=eps, covariance="ml").update(
        pol, torch.zeros(N, 0, dtype=DT), omegas, R
    )
    assert abs(stats["eta"] - eta) / eta < 1e-3
    torch.testing.assert_close(pol.a, torch.as_tensor(w @ omegas.numpy()), atol=1e-4, rtol=0)


@pytest.mark.parametrize(
    ("Q", "match"),
    [
        ([1, 1, 1, 1, 0.1, 0.1, 0.1, -0.1], "positive semi-definite"),
        ([[1.0, 2.0], [2.0, 1.0]], r"shape \(2, 2\)"),
        ([1, 1, 1], r"shape \(3,\)"),
    ],
)
def test_bad_cost_matrix_is_refused(Q, match):
    with pytest.raises(ConfigError, match=match):
        PendulumTask(Q=Q)


def test_asymmetric_or_indefinite_full_q_is_refused():
    Q = np.eye(8)
    Q[0, 1] = 0.5
    with pytest.raises(ConfigError, match="not symmetric"):
        PendulumTask(Q=Q.tolist())
    Q = np.eye(8)
    Q[0, 1] = Q[1, 0] = 2.0  # eigenvalues 3 and -1
    with pytest.raises(ConfigError, match="smallest eigenvalue -1"):
        PendulumTask(Q=Q.tolist())


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"saturation": "tanh"}, "saturation='tanh'"),
        ({"torque_limit": [1.0, 2.0]}, "torque_limit"),
        ({"fall_angle": 0.0}, "fall_angle"),
        ({"initial_gain_std": [1.0]}, "initial_gain_std"),
        ({"eval_starts": 0}, "eval_starts"),
    ],
)
def test_bad_constants_name_the_key(kw, match):
    with pytest.raises(ConfigError, match=match):
        PendulumTask(**kw)


def test_an_unstable_unsaturated_controller_is_stored_flagged_and_excluded(tmp_path):
    """With ``saturation: none`` huge gains blow up within a step: the outcome is non-finite;
    the Trainer stores the episode, marks it failed and leaves it out of the updates."""
    from gpreps.policies.upper import LinearGaussianPolicy
    from gpreps.sources import RealEpisodes
    from gpreps.trainer import Trainer

    class Unstable(PendulumTask):
        def initial_policy(self):
            return LinearGaussianPolicy.isotropic(
                torch.full((32,), 1e9, dtype=DT), 1.0, context_dim=0
            )

    t = Unstable(saturation="none")
    out, r = rollout(t, torch.full((32,), 1e9, dtype=DT), n=2)
    assert not bool(torch.isfinite(out["q"]).all())
    trainer = Trainer(
        t, ContextualREPS(), RealEpisodes(), tmp_path, max_episodes=2, initial_episodes=2
    )
    eps = trainer.collect(range(2))
    assert [e.failed for e in eps] == [True, True]
    assert len(trainer.store) == 2 and trainer.store.usable() == []


def test_an_episode_lasts_until_the_fall(task):
    """``execute``'s seconds: the steps that started upright times control_dt."""
    g = torch.Generator().manual_seed(4)
    out, seconds = task.execute(torch.zeros(0, dtype=DT), torch.zeros(32, dtype=DT), g)
    k = int(out["alive"].sum())  # states 0..k-1 upright: steps 0..k-1 ran
    assert out["fell"] == 1 and 0 < k < task.steps
    assert seconds == pytest.approx(k * task.control_dt)
    _, seconds = task.execute(torch.zeros(0, dtype=DT), lqr_omega(task), g)
    assert seconds == pytest.approx(task.episode_duration)
