"""The rollout sampler against the true simulator (known nodes), shapes, seeds, drops."""

import pytest
import torch

from gpreps.errors import ConfigError
from gpreps.models.graph import ForwardModelGraph, GPNode, KnownNode
from gpreps.sources import GaussianContexts, ModelRollouts
from gpreps.tasks.cannon import CannonTask
from tests.helpers import episodes


class TrueRelease(KnownNode):
    def __init__(self, task):
        super().__init__("release")
        self.task = task

    def function(self, X):
        return self.task.launch_state(X)


class TrueFlight(KnownNode):
    def __init__(self, task):
        super().__init__("flight")
        self.task = task

    def function(self, X):
        return self.task.flight(X)[..., 1, :]


def test_known_nodes_reproduce_the_true_expected_reward():
    task = CannonTask(angle_noise=0.0, speed_noise=0.0)
    graph = ForwardModelGraph({"release": TrueRelease(task), "flight": TrueFlight(task)})
    src = ModelRollouts(graph, num_samples=6, num_trajectories=3, dtype="float64")
    g = torch.Generator().manual_seed(1)
    contexts = task.sample_contexts(6, g)
    omegas = task.initial_policy().sample(contexts, g)
    returns, dropped = src.expected_returns(task, contexts, omegas, g)
    truth = task.reward(task.simulate(contexts, omegas), contexts)
    torch.testing.assert_close(returns, truth, atol=1e-9, rtol=0)
    assert dropped == 0


def test_rollout_shapes_and_seeded_repeat():
    task = CannonTask()
    graph = ForwardModelGraph(
        {
            "release": GPNode(gp={"num_inducing": 10, "iterations": 20}),
            "flight": GPNode(delta=True, max_points=200, gp={"num_inducing": 10, "iterations": 20}),
        }
    )
    eps = episodes(task, n=8)
    src = ModelRollouts(graph, num_samples=7, num_trajectories=4)
    policy = task.initial_policy()
    a = src.draw(eps, policy, task, torch.Generator().manual_seed(3))
    b = src.draw(eps, policy, task, torch.Generator().manual_seed(3))
    assert a.contexts.shape == (7, 2) and a.omegas.shape == (7, 2) and a.returns.shape == (7,)
    torch.testing.assert_close(a.returns, b.returns)
    out = task.rollout(
        graph.to(dtype=torch.float32),
        a.contexts.float(),
        a.omegas.float(),
        4,
        torch.Generator().manual_seed(0),
    )
    assert out["ball"].shape == (7, 4, task.steps + 1, 4)
    assert out["ball"].dtype == torch.float32


def test_non_finite_trajectories_are_dropped_and_counted():
    task = CannonTask(angle_noise=0.0, speed_noise=0.0)

    class Exploding(TrueFlight):
        def function(self, X):
            y = super().function(X)
            return torch.where(X[..., :1] > 2.0, torch.full_like(y, float("nan")), y)

    graph = ForwardModelGraph({"release": TrueRelease(task), "flight": Exploding(task)})
    src = ModelRollouts(graph, num_samples=4, num_trajectories=2, dtype="float64")
    contexts = torch.tensor([[4.0, 0.0]] * 4, dtype=torch.float64)
    omegas = torch.tensor([[0.6, 2.0], [0.6, 2.0], [0.6, 9.0], [0.6, 9.0]], dtype=torch.float64)
    returns, dropped = src.expected_returns(task, contexts, omegas, torch.Generator())
    assert dropped == 4  # both trajectories of the two fast shots pass x = 2 m
    assert torch.isfinite(returns[:2]).all() and torch.isnan(returns[2:]).all()


def test_gaussian_context_model_matches_moments():
    g = torch.Generator().manual_seed(0)
    c = torch.randn(5000, 2, generator=g, dtype=torch.float64) * torch.tensor([2.0, 0.5]) + 3
    m = GaussianContexts().fit(c, None)
    s = m.sample(20000, g)
    torch.testing.assert_close(s.mean(0), c.mean(0), atol=0.05, rtol=0)
    torch.testing.assert_close(s.std(0), c.std(0), atol=0.05, rtol=0)


def test_sample_scale_tempers_the_draws_around_the_mean():
    import pytest

    g = torch.Generator().manual_seed(0)
    X = torch.rand(60, 2, generator=g, dtype=torch.float64)
    Y = torch.sin(3 * X) + 0.1 * torch.randn(60, 2, generator=g, dtype=torch.float64)
    Xs = torch.rand(7, 2, generator=g, dtype=torch.float64)
    noise = torch.randn(7, 2, generator=g, dtype=torch.float64)
    gp = {"num_inducing": 10, "iterations": 20}
    full = GPNode("a", gp=gp).fit(X, Y)
    half = GPNode("b", gp=gp, sample_scale=0.5).fit(X, Y)
    zero = GPNode("c", gp=gp, sample_scale=0.0).fit(X, Y)
    mean, var = full.predict(Xs)
    torch.testing.assert_close(full.sample(Xs, noise), mean + var.sqrt() * noise)
    torch.testing.assert_close(half.sample(Xs, noise), mean + 0.5 * var.sqrt() * noise)
    torch.testing.assert_close(zero.sample(Xs, noise), mean)  # the mean-only path
    from gpreps.errors import ShapeError

    for node in (full, zero):
        with pytest.raises(ShapeError, match="noise has shape"):
            node.sample(Xs, noise[:, :1])
    with pytest.raises(ConfigError, match="sample_scale"):
        GPNode("d", sample_scale=-1.0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_rollout_on_cuda_matches_the_cpu():
    """device: cuda (float32) gives the CPU's expected returns for the same fitted graph and
    noise (the noise is drawn on the CPU and moved): returns within 1e-3 relative."""
    task = CannonTask()
    graph = ForwardModelGraph(
        {
            "release": GPNode(gp={"num_inducing": 10, "iterations": 20}),
            "flight": GPNode(delta=True, max_points=200, gp={"num_inducing": 10, "iterations": 20}),
        }
    )
    eps = episodes(task, n=10)
    g = torch.Generator().manual_seed(0)
    cpu = ModelRollouts(graph, num_samples=50, num_trajectories=4)
    cpu.draw(eps, task.initial_policy(), task, g)  # fits the graph
    contexts = task.sample_contexts(50, g)
    omegas = task.initial_policy().sample(contexts, g)
    gpu = ModelRollouts(graph, num_samples=50, num_trajectories=4, device="cuda")
    r_cpu, _ = cpu.expected_returns(task, contexts, omegas, torch.Generator().manual_seed(3))
    r_gpu, _ = gpu.expected_returns(task, contexts, omegas, torch.Generator().manual_seed(3))
    torch.testing.assert_close(r_gpu, r_cpu, rtol=1e-3, atol=1e-4)


def test_held_out_reward_bias_against_the_simulator(monkeypatch):
    """model_reward_bias: predicted minus true reward of the episodes the last fit never saw,
    rolled out through that fit. True nodes: zero. A release node that launches 0.1 rad too
    steep: the simulator's reward of the steeper shots minus the recorded one. The update's
    own samples do not depend on it."""
    task = CannonTask(angle_noise=0.0, speed_noise=0.0)
    eps = episodes(task, n=6)
    policy = task.initial_policy()

    def draw(graph, split=4):
        src = ModelRollouts(graph, num_samples=5, num_trajectories=3, dtype="float64")
        src.draw(eps[:split], policy, task, torch.Generator().manual_seed(0))
        return src.draw(eps, policy, task, torch.Generator().manual_seed(1))

    true = ForwardModelGraph({"release": TrueRelease(task), "flight": TrueFlight(task)})
    info = draw(true).info
    recorded = sum(e.reward for e in eps[4:]) / 2
    assert abs(info["model_reward_true"] - recorded) < 1e-12
    assert abs(info["model_reward_bias"]) < 1e-9

    class Steep(TrueRelease):
        def function(self, X):
            return self.task.launch_state(X + torch.tensor([0.1, 0.0], dtype=X.dtype))

    steep = ForwardModelGraph({"release": Steep(task), "flight": TrueFlight(task)})
    samples = draw(steep)
    held = eps[4:]
    c = torch.stack([e.context for e in held])
    w = torch.stack([e.omega for e in held]) + torch.tensor([0.1, 0.0], dtype=torch.float64)
    expected = float(task.reward(task.simulate(c, w), c).mean()) - recorded
    assert abs(expected) > 0.01  # the planted bias shows
    assert abs(samples.info["model_reward_bias"] - expected) < 1e-9
    monkeypatch.setattr(ModelRollouts, "reward_bias", lambda self, task, episodes: {})
    without = draw(steep)
    torch.testing.assert_close(without.returns, samples.returns, rtol=0, atol=0)
    assert "model_reward_bias" not in without.info


def test_reward_decomposition_learns_each_term_and_scores_minus_their_sum():
    """One GP per reward term on (s, omega): a task whose terms are known functions of omega
    is predicted back (the sum of the learned terms ~ the reward); a task without terms, or
    whose terms do not sum to its reward, is refused."""
    from gpreps.sources import RewardDecomposition
    from gpreps.tasks.base import Task

    task = CannonTask(angle_noise=0.0, speed_noise=0.0)  # terms: error, speed cost
    src = RewardDecomposition(num_samples=50, gp={"num_inducing": 20, "iterations": 100})
    src.check(task)
    eps = episodes(task, n=30)
    samples = src.draw(eps, task.initial_policy(), task, torch.Generator().manual_seed(0))
    truth = task.reward(task.simulate(samples.contexts, samples.omegas), samples.contexts)
    corr = float(torch.corrcoef(torch.stack([samples.returns, truth]))[0, 1])
    assert corr > 0.9, corr
    assert samples.returns.shape == (50,)

    class NoTerms(CannonTask):
        reward_terms = Task.reward_terms

    with pytest.raises(ConfigError, match="reward_terms"):
        RewardDecomposition().check(NoTerms())

    class Wrong(CannonTask):
        def reward_terms(self, outcome, contexts):
            return {"error": self.error(outcome, contexts)}  # the speed cost left out

    with pytest.raises(ConfigError, match="do not sum to minus its reward"):
        RewardDecomposition(num_samples=5).draw(eps, task.initial_policy(), Wrong(), None)


def test_omegas_per_context_repeats_each_context():
    task = CannonTask()
    graph = ForwardModelGraph(
        {
            "release": GPNode(gp={"num_inducing": 10, "iterations": 20}),
            "flight": GPNode(delta=True, max_points=200, gp={"num_inducing": 10, "iterations": 20}),
        }
    )
    src = ModelRollouts(graph, num_samples=12, num_trajectories=2, omegas_per_context=4)
    a = src.draw(episodes(task, n=8), task.initial_policy(), task, torch.Generator().manual_seed(3))
    assert a.contexts.shape == (12, 2)
    distinct, counts = torch.unique(a.contexts, dim=0, return_counts=True)
    assert len(distinct) == 3 and bool((counts == 4).all())
    assert len(torch.unique(a.omegas, dim=0)) == 12  # a fresh omega for each sample
    for bad in (5, 0, 2.5, True):
        with pytest.raises(ConfigError, match="omegas_per_context"):
            ModelRollouts(graph, num_samples=12, omegas_per_context=bad)
