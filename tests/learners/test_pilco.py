"""PILCO (gpreps.learners.pilco, its source gpreps.sources.pilco): the chained prediction
against Monte Carlo through the same GP, the cost gradient against finite differences, the task
checks, and a run through the CLI.

The moment matching itself is tested in tests/models/test_moment_matching.py.
"""

from __future__ import annotations

import csv

import pytest
import torch

from gpreps.data import Episode, stack_outcomes
from gpreps.errors import ConfigError, NonFiniteError
from gpreps.learners.pilco import PILCO
from gpreps.models.moment_matching import SEGP
from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.sources.pilco import PilcoDynamics, PilcoModel, check_task
from gpreps.tasks.cannon import CannonTask
from gpreps.tasks.pendulum import PendulumTask
from tests.helpers import rollouts, train_in_process

DT = torch.float64


def short_task(**kw) -> PendulumTask:
    kw = {"duration": 0.25, "start_std": 0.05, "initial_gain_std": [20.0, 2.0]} | kw
    return PendulumTask(**kw)


def episodes(task, n=3, seed=0) -> list[Episode]:
    """``n`` episodes of the initial controller, simulated in one batch (no context); their
    reward and error are left 0."""
    c, w, out = rollouts(task, n, seed, contexts=torch.zeros(n, 0, dtype=DT))
    return [
        Episode(i, c[i], w[i], 0.0, {k: v[i] for k, v in out.items()}, 0.0, {}, False, 0.25)
        for i in range(n)
    ]


@pytest.fixture(scope="module")
def fitted():
    """A GP fitted on the short task's transitions (as the source fits it)."""
    task = short_task(saturation="none")
    src = PilcoDynamics(max_points=60, iterations=30)
    eps = episodes(task)
    sample = src.draw(eps, task.initial_policy(), task, torch.Generator().manual_seed(0))
    return task, sample.model


def test_one_step_prediction_equals_monte_carlo_through_the_same_gp(fitted, monkeypatch):
    """Without saturation the (x, u) input of the first step is exactly Gaussian, so the
    predicted x_1 moments are exact: compare with samples x_0 ~ N, u = K x_0, x_1 = x_0 +
    Delta, Delta ~ the GP's predictive (latent + noise) at (x_0, u)."""
    task, model = fitted
    g = torch.Generator().manual_seed(1)
    omega = 5.0 * torch.randn(task.omega_dim, generator=g, dtype=DT)
    n = 50_000  # the tolerances are in standard errors of this n
    S0 = task.start_cov + 1e-4 * torch.eye(8, dtype=DT)  # velocities get a small spread too
    monkeypatch.setattr(PendulumTask, "start_cov", property(lambda self: S0))
    means, covs = model.predict(omega, steps=1)
    x0 = torch.distributions.MultivariateNormal(torch.zeros(8, dtype=DT), S0).sample((n,))
    K, k = task.gains(omega)
    u = x0 @ K.T + k
    mu, var = model.gp.predict(torch.cat([x0, u], -1), noise=True)
    x1 = x0 + mu + var.sqrt() * torch.randn(n, 8, generator=g, dtype=DT)
    mc_mean, mc_cov = x1.mean(0), torch.cov(x1.T)
    se_mean = (mc_cov.diagonal() / n).sqrt()
    assert ((mc_mean - means[1]).abs() / se_mean).max() < 5
    sd = mc_cov.diagonal().sqrt()
    se_cov = (sd[:, None] * sd[None, :] + mc_cov.abs()) / n**0.5  # ~ sd(x_i x_j) / sqrt(n)
    assert ((mc_cov - covs[1]).abs() / se_cov).max() < 5


@pytest.mark.parametrize("cost", ["quadratic", "saturating"])
def test_expected_cost_gradient_equals_finite_differences(cost):
    task = short_task(saturation="sin")  # damping 10 as in the YAML
    src = PilcoDynamics(max_points=40, iterations=20)
    model = src.draw(episodes(task), task.initial_policy(), task, None).model
    g = torch.Generator().manual_seed(2)
    omega = (3.0 * torch.randn(task.omega_dim, generator=g, dtype=DT)).requires_grad_(True)
    J = model.expected_cost(omega, cost)
    (grad,) = torch.autograd.grad(J, omega)
    # The tolerance is what finite differences can promise, not what one CPU happens to give.
    # The prediction's round-off is eps ~ 2e-7 of J (K + sn2 I is ill-conditioned at the noise
    # floor, and the BLAS decides the last bits), so a central difference with step h carries a
    # round-off error of ~eps |J| / h. Its truncation error (h^2 f'''(x) / 6) is removed by
    # Richardson extrapolation over h and h / 2, which leaves O(h^4) and ~3 eps |J| / h. Along
    # random unit directions v with h = 0.05, EPS = 1e-6 (5x the round-off measured here) and a
    # factor 10, the bound is 10 * 1e-6 * |J| / 0.025: under 1% of |grad| here (asserted), so a
    # wrong term in the gradient fails.
    EPS, h = 1e-6, 0.05

    def central(v, step):
        with torch.no_grad():
            up = model.expected_cost(omega + step * v, cost)
            down = model.expected_cost(omega - step * v, cost)
        return float(up - down) / (2 * step)

    tol = 10 * EPS * abs(float(J)) / (h / 2)
    assert tol < 0.01 * float(grad.norm()), (tol, float(grad.norm()))
    for _ in range(6):
        v = torch.randn(task.omega_dim, generator=g, dtype=DT)
        v = v / v.norm()
        richardson = (4 * central(v, h / 2) - central(v, h)) / 3
        assert abs(richardson - float(grad @ v)) <= tol, (richardson, float(grad @ v), tol)


def test_update_lowers_the_predicted_cost_and_makes_the_controller_deterministic(fitted):
    task, model = fitted
    pilco = PILCO(iterations=10, exploration_std=1e-3)
    policy = pilco.init_policy(task.initial_policy())
    stats = pilco.update(policy, None, None, None, model=model)
    assert stats["predicted_cost"] < stats["predicted_cost_before"]
    torch.testing.assert_close(
        float(model.expected_cost(policy.a.to(DT), pilco.cost)),
        stats["predicted_cost"],
        rtol=1e-9,
        atol=0,
    )
    torch.testing.assert_close(policy.Sigma, 1e-6 * torch.eye(task.omega_dim, dtype=DT))
    with pytest.raises(ConfigError, match="PilcoDynamics"):
        pilco.update(policy, None, None, None)


def test_last_and_random_keeps_the_last_episodes_transitions():
    """subset last_and_random: max_points rows, all of the last episode's (it has fewer than
    half of them) and the rest drawn from the earlier rows; a bad subset names the options."""
    task = short_task(saturation="none")
    eps = episodes(task, n=8)
    src = PilcoDynamics(max_points=20, iterations=1, subset="last_and_random")
    gp = src.draw(eps, task.initial_policy(), task, torch.Generator().manual_seed(0)).model.gp
    ctx, omegas = torch.stack([e.context for e in eps]), torch.stack([e.omega for e in eps])
    X, _ = task.node_data("dynamics", ctx, omegas, stack_outcomes(eps))
    last = task.node_data("dynamics", ctx[-1:], omegas[-1:], stack_outcomes(eps[-1:]))
    n_last = last[0].shape[0]
    assert 0 < n_last < 10 and X.shape[0] > 20
    assert gp.X.shape[0] == 20
    torch.testing.assert_close(gp.X[-n_last:], X[-n_last:].to(DT), rtol=0, atol=0)
    earlier = {tuple(r) for r in X[:-n_last].to(DT).tolist()}
    assert all(tuple(r) in earlier for r in gp.X[:-n_last].tolist())
    with pytest.raises(ConfigError, match="last_and_random"):
        PilcoDynamics(subset="newest")


def test_max_snr_reaches_the_dynamics_gp():
    """algorithm.source.max_snr bounds the dynamics GP's sf / sn (the simulator's transitions
    are noise-free: without it the evidence takes sf / sn far beyond); a bad value is named."""
    task = short_task(saturation="none")
    eps = episodes(task, n=4)
    gen = torch.Generator().manual_seed(0)
    snr = {}
    for cap in (None, 50.0):
        gp = (
            PilcoDynamics(max_points=60, iterations=30, max_snr=cap)
            .draw(eps, task.initial_policy(), task, gen)
            .model.gp
        )
        snr[cap] = (gp.sf2 / gp.sn2).sqrt()
    assert (snr[50.0] < 100).all() and float(snr[None].max()) > 200, snr
    with pytest.raises(ConfigError, match="algorithm.source.max_snr=0.5"):
        PilcoDynamics(max_snr=0.5)


class BreaksAtTheStart:
    """A stand-in model: the expected cost ``|theta - target|^2``, except that the prediction
    breaks down (NonFiniteError, as PilcoModel.predict raises it) at ``start`` itself."""

    def __init__(self, start: torch.Tensor, target: torch.Tensor) -> None:
        self.start, self.target = start.to(DT), target.to(DT)

    def expected_cost(self, theta: torch.Tensor, cost: str) -> torch.Tensor:
        if torch.equal(theta.detach(), self.start):
            raise NonFiniteError("predicted state covariance has negative variances")
        return ((theta - self.target) ** 2).sum()


def test_a_controller_the_refit_model_cannot_predict_is_kept_the_initial_one_restarts():
    """PILCO's own controller (covariance exploration_std^2 I) whose prediction breaks down
    under the refit model stays as it is (no start over from zero gains); the task's initial
    policy in the same case is optimised from zero gains."""
    task = short_task()
    pilco = PILCO(iterations=20, exploration_std=1e-3)
    initial = pilco.init_policy(task.initial_policy())
    W = task.omega_dim
    start = torch.full((W,), 5.0, dtype=DT)
    model = BreaksAtTheStart(start, target=torch.ones(W, dtype=DT))
    own = LinearGaussianPolicy(
        start.clone(), torch.zeros(W, 0, dtype=DT), 1e-6 * torch.eye(W, dtype=DT)
    )
    stats = pilco.update(own, None, None, None, model=model)
    assert stats["kept_unpredictable"] == 1.0 and stats["omega_step"] == 0.0
    assert stats["predicted_cost_before"] == float("inf")
    torch.testing.assert_close(own.a, start, rtol=0, atol=0)
    initial._set(start.clone(), initial.A, initial.Sigma)
    stats = pilco.update(initial, None, None, None, model=model)
    assert stats["kept_unpredictable"] == 0.0
    torch.testing.assert_close(initial.a, torch.ones(W, dtype=DT), rtol=0, atol=1e-4)


class Quadratic:
    """A stand-in model: the expected cost ``|theta - target|^2`` and the last real episode's
    cost ``last_cost``."""

    def __init__(self, target: torch.Tensor, last_cost: float) -> None:
        self.target, self.last_cost = target.to(DT), last_cost

    def expected_cost(self, theta: torch.Tensor, cost: str) -> torch.Tensor:
        return ((theta - self.target) ** 2).sum()


def test_a_controller_the_refit_model_disputes_is_kept_with_keep_if_disputed():
    """keep_if_disputed = 1: PILCO's own controller whose last real episode cost less than 1,
    predicted to cost more than that + 1, stays (kept_disputed 1); within that margin, after an
    episode that cost 1 or more (it fell), without the option, or for the task's initial policy,
    it is optimised; the source hands the last episode's cost over."""
    task = short_task()
    W = task.omega_dim
    target = torch.ones(W, dtype=DT)
    start = target + (2.0 / W) ** 0.5  # predicted cost 2
    J = float(((start - target) ** 2).sum())  # the start's predicted cost
    assert 1.5 < J < 2.5

    def own():
        return LinearGaussianPolicy(
            start.clone(), torch.zeros(W, 0, dtype=DT), 1e-6 * torch.eye(W, dtype=DT)
        )

    pilco = PILCO(iterations=20, exploration_std=1e-3, keep_if_disputed=1.0)
    pilco.init_policy(task.initial_policy())
    for last, kept in ((J - 1.5, True), (J - 0.5, False), (J + 5.0, False)):
        policy = own()
        stats = pilco.update(policy, None, None, None, model=Quadratic(target, last))
        assert stats["kept_disputed"] == float(kept), last
        assert stats["predicted_cost_before"] == pytest.approx(J)
        torch.testing.assert_close(policy.a, start if kept else target, rtol=0, atol=1e-4)
    plain = PILCO(iterations=20, exploration_std=1e-3)
    plain.init_policy(task.initial_policy())
    policy = own()
    assert (
        plain.update(policy, None, None, None, model=Quadratic(target, 0.0))["kept_disputed"] == 0
    )
    torch.testing.assert_close(policy.a, target, rtol=0, atol=1e-4)
    initial = pilco.init_policy(task.initial_policy())
    initial._set(start.clone(), initial.A, initial.Sigma)  # not PILCO's own: optimised
    assert (
        pilco.update(initial, None, None, None, model=Quadratic(target, 0.0))["kept_disputed"] == 0
    )
    with pytest.raises(ConfigError, match="keep_if_disputed"):
        PILCO(keep_if_disputed=-1.0)
    eps = episodes(short_task(saturation="none"), n=3)
    model = (
        PilcoDynamics(max_points=30, iterations=1)
        .draw(
            eps,
            task.initial_policy(),
            short_task(saturation="none"),
            torch.Generator().manual_seed(0),
        )
        .model
    )
    assert model.last_cost == pytest.approx(-eps[-1].reward)


def test_pilco_refuses_a_contextual_task_and_a_clipping_saturation():
    with pytest.raises(ConfigError, match="single-context.*2 context dimensions"):
        check_task(CannonTask())
    with pytest.raises(ConfigError, match="saturation='clip'"):
        check_task(PendulumTask(saturation="clip"))
    check_task(PendulumTask())  # sin: fine


def test_model_predicts_the_start_distribution_first(fitted):
    task, model = fitted
    means, covs = model.predict(torch.zeros(task.omega_dim, dtype=DT))
    assert means.shape == (task.steps + 1, 8) and covs.shape == (task.steps + 1, 8, 8)
    torch.testing.assert_close(covs[0], task.start_cov)
    assert isinstance(model, PilcoModel) and isinstance(model.gp, SEGP)


def test_train_pilco_through_the_cli(tmp_path, capsys):
    """gpreps-train (in this process: :func:`tests.helpers.train_in_process`) on PILCO."""
    d = tmp_path / "run"
    out = train_in_process(
        capsys,
        "task=pendulum",
        "algorithm=pilco",
        "task.duration=0.5",
        "trainer.max_episodes=4",
        "algorithm.initial_episodes=2",
        "algorithm.learner.iterations=3",
        "algorithm.source.max_points=30",
        "algorithm.source.iterations=10",
        "trainer.progress=false",
        f"hydra.run.dir={d}",
    )
    assert out.returncode == 0, out.stderr
    rows = list(csv.DictReader(open(d / "metrics.csv")))
    assert [int(r["episode"]) for r in rows] == [0, 2, 3, 4]
    # experience: the seconds until each episode's fall (at most the 0.5 s of an episode)
    seconds = [float(r["experience_s"]) for r in rows]
    assert seconds[0] == 0 and all(0 < b - a <= 0.5 for a, b in zip(seconds[1:], seconds[2:]))
    assert seconds[1] <= 1.0
    assert all(float(r["predicted_cost"]) <= float(r["predicted_cost_before"]) for r in rows[1:])
    assert "gpreps: after 4 real episodes" in out.stdout
