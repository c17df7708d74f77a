"""gpreps.testing catches the bugs task authors make: a correct toy task passes, and each
planted bug (one subclass per bug) fails with a message naming the broken rule."""

from __future__ import annotations

import pytest
import torch

from gpreps.models.graph import ForwardModelGraph, KnownNode
from gpreps.policies.upper import LinearGaussianPolicy
from gpreps.tasks.base import ModelBasedTask, Task
from gpreps.testing import TaskTestCase, check_model, check_node, check_task

DT = torch.float64


class Slide(ModelBasedTask):
    """A puck pushed with velocity omega in a wind given by the context s, then slowing down:
    ``y_0 = omega + WIND s + noise``, ``y_{t+1} = DECAY y_t``; the target is s itself.

    Contextual (the outcome depends on s), noisy (``noise`` std per item), model-based: nodes
    ``push`` ``(s, omega) -> y_0`` and ``decay`` ``y_t -> y_{t+1}``; ``path (B..., T+1, 2)``.
    """

    WIND, DECAY, T = 0.5, 0.8, 3
    model_nodes = ("push", "decay")

    def __init__(self, noise: float = 0.05) -> None:
        super().__init__(["sx", "sy"], [-1.0, -1.0], [1.0, 1.0])
        self.noise = noise

    @property
    def omega_dim(self) -> int:
        return 2

    def initial_policy(self) -> LinearGaussianPolicy:
        return LinearGaussianPolicy.isotropic(torch.zeros(2, dtype=DT), 0.3, context_dim=2)

    def draw_noise(self, omegas, generator):
        return self.noise * torch.randn(omegas.shape, generator=generator, dtype=omegas.dtype)

    def simulate(self, contexts, omegas, generator=None):
        self.check_contexts(contexts)
        self.check_omegas(omegas)
        y0 = omegas + self.WIND * contexts + self.draw_noise(omegas, generator)
        decay = self.DECAY ** torch.arange(self.T + 1, dtype=omegas.dtype)
        return {"path": y0[..., None, :] * decay[:, None]}

    def error(self, outcome, contexts):
        return (outcome["path"][..., -1, :] - contexts).norm(dim=-1)

    def reward(self, outcome, contexts):
        return -(self.error(outcome, contexts) ** 2)

    def node_data(self, name, contexts, omegas, outcome):
        path = outcome["path"]
        if name == "push":
            return torch.cat([contexts, omegas], -1), path[:, 0]
        if name == "decay":
            return path[:, :-1].reshape(-1, 2), path[:, 1:].reshape(-1, 2)
        raise KeyError(name)

    def rollout_inputs(self, contexts, omegas, L):
        M = omegas.shape[0]
        return torch.cat([contexts, omegas], -1)[:, None].expand(M, L, 4)

    def rollout(self, graph, contexts, omegas, L, generator):
        M = omegas.shape[0]
        noise = torch.randn(self.T + 1, M, L, 2, generator=generator, dtype=omegas.dtype)
        y = graph["push"].sample(self.rollout_inputs(contexts, omegas, L), noise[0])
        path = [y]
        for t in range(self.T):
            y = graph["decay"].sample(y, noise[t + 1])
            path.append(y)
        return {"path": torch.stack(path, -2)}


class Push(KnownNode):
    def function(self, X):
        return X[..., 2:] + Slide.WIND * X[..., :2]


class Decay(KnownNode):
    def function(self, X):
        return Slide.DECAY * X


def cases(*pairs):
    """pytest params ``(task, rule)`` named after the task's class."""
    return [pytest.param(task, rule, id=type(task).__name__) for task, rule in pairs]


def tiny_graph() -> ForwardModelGraph:
    """The exact model of :class:`Slide` (known nodes, the push's noise variance)."""
    return ForwardModelGraph({"push": Push(noise_var=0.05**2), "decay": Decay()})


def test_the_correct_task_passes():
    check_task(Slide())  # with the default least-squares graph
    check_task(Slide(), graph=tiny_graph())
    check_task(Slide(noise=0.0))  # the noise-free path: batched == per item exactly
    check_model(Slide(), tiny_graph())


def test_cannon_passes_check_model():
    from gpreps.tasks.cannon import CannonTask

    check_model(CannonTask())


class TestSlideContract(TaskTestCase):
    make_task = Slide
    make_graph = tiny_graph


# -- the bugs check_task caught before ---------------------------------------------------
class WrongRewardShape(Slide):
    def reward(self, outcome, contexts):
        return super().reward(outcome, contexts)[..., None]


class RewardAveragedOverTheBatch(Slide):
    def reward(self, outcome, contexts):
        r = super().reward(outcome, contexts)
        return r.mean().expand_as(r)


class WrongIndexInError(Slide):
    def error(self, outcome, contexts):
        return (outcome["path"][:, -1] - contexts).norm(dim=-1)  # [:, -1] is not [..., -1, :]


class UnseededSimulator(Slide):
    def draw_noise(self, omegas, generator):
        return self.noise * torch.randn(omegas.shape, dtype=omegas.dtype)


@pytest.mark.parametrize(
    "task,rule",
    cases(
        (WrongRewardShape(), r"reward gave \(4, 1\), expected \(4,\)"),
        (RewardAveragedOverTheBatch(), "reward must score each item on its own"),
        (WrongIndexInError(), r"error over leading shape \(2, 2\)"),
        (UnseededSimulator(), r"Randomness: simulate drew from the global RNG \(torch.random\)"),
    ),
)
def test_the_bugs_caught_before_stay_caught(task, rule):
    with pytest.raises(AssertionError, match=rule):
        check_task(task)


# -- the bugs it missed --------------------------------------------------------------------
class BatchedSimulateDiffers(Slide):
    """The vectorised simulator pushes every item with the first item's wind."""

    def simulate(self, contexts, omegas, generator=None):
        return super().simulate(contexts[:1].expand_as(contexts), omegas, generator)


@pytest.mark.parametrize("noise", [0.05, 0.0], ids=["noisy", "noise-free"])
def test_batched_simulate_that_differs_from_per_item_execute(noise):
    rule = "batched simulate must equal per-item execute"
    with pytest.raises(AssertionError, match=rule):
        check_task(BatchedSimulateDiffers(noise))


class NoiseSharedByTheBatch(Slide):
    def draw_noise(self, omegas, generator):
        one = torch.randn(omegas.shape[-1], generator=generator, dtype=omegas.dtype)
        return self.noise * one.expand_as(omegas)


def test_one_noise_draw_shared_by_the_batch():
    with pytest.raises(AssertionError, match="noise must be drawn per item, not shared"):
        check_task(NoiseSharedByTheBatch())


class WrongContextFlag(Slide):
    outcome_depends_on_context = False  # but the wind is the context


def test_wrong_outcome_depends_on_context_flag():
    with pytest.raises(AssertionError, match="outcome_depends_on_context=False, but the outcome"):
        check_task(WrongContextFlag())


class RolloutReshapesContexts(Slide):
    """(L, M) expanded and reshaped as (M, L): trajectory l of sample j gets another context."""

    def rollout_inputs(self, contexts, omegas, L):
        M = omegas.shape[0]
        c = contexts[None].expand(L, M, 2).reshape(M, L, 2)
        return torch.cat([c, omegas[:, None].expand(M, L, 2)], -1)


class RolloutFlipsContexts(Slide):
    def rollout_inputs(self, contexts, omegas, L):
        return super().rollout_inputs(contexts.flip(0), omegas, L)


@pytest.mark.parametrize(
    "task", [RolloutReshapesContexts(), RolloutFlipsContexts()], ids=lambda t: type(t).__name__
)
@pytest.mark.parametrize("graph", [None, tiny_graph], ids=["default-graph", "tiny-graph"])
def test_rollout_that_mixes_up_the_samples_contexts(task, graph):
    with pytest.raises(AssertionError, match="rollout mixes up the samples"):
        check_task(task, graph=graph() if graph else None)


class NoModel(Task):
    """The same system written as a plain Task: no model_nodes, node_data or rollout."""

    def __init__(self):
        self.slide = Slide()
        super().__init__(["sx", "sy"], [-1.0, -1.0], [1.0, 1.0])

    omega_dim = 2

    def initial_policy(self):
        return self.slide.initial_policy()

    def simulate(self, contexts, omegas, generator=None):
        return self.slide.simulate(contexts, omegas, generator)

    def reward(self, outcome, contexts):
        return self.slide.reward(outcome, contexts)

    def error(self, outcome, contexts):
        return self.slide.error(outcome, contexts)


class RolloutOnly(NoModel):
    """Half a model-based task on a plain Task: rollout written, node_data missing."""

    model_nodes = Slide.model_nodes

    def rollout(self, graph, contexts, omegas, L, generator):
        return self.slide.rollout(graph, contexts, omegas, L, generator)


def test_missing_node_data_and_rollout():
    check_task(NoModel())  # a valid model-free task
    rule = "is a plain Task, not a ModelBasedTask"
    with pytest.raises(AssertionError, match=rule):
        check_task(NoModel(), graph=tiny_graph())
    with pytest.raises(AssertionError, match=rule):
        check_model(NoModel(), tiny_graph())
    with pytest.raises(AssertionError, match="defines model_nodes, rollout, but is a plain Task"):
        check_task(RolloutOnly())


class StubNodeData(Slide):
    def node_data(self, name, contexts, omegas, outcome):
        pass  # "to do"


class StubRollout(Slide):
    def rollout(self, graph, contexts, omegas, L, generator):
        raise NotImplementedError


class NoModelNodes(Slide):
    model_nodes = ()


@pytest.mark.parametrize(
    "task,rule",
    cases(
        (StubNodeData(), r"node_data\('push', .*\) returned NoneType, expected \(X, Y\)"),
        (StubRollout(), "rollout raised NotImplementedError"),
        (NoModelNodes(), "model_nodes is empty"),
    ),
)
def test_stub_node_data_rollout_and_model_nodes(task, rule):
    with pytest.raises(AssertionError, match=rule):
        check_task(task)


# -- further rules ---------------------------------------------------------------------
class NoisyBatchExecution(Slide):
    batch_execution = True


class RolloutUnseeded(Slide):
    def rollout(self, graph, contexts, omegas, L, generator):
        return super().rollout(graph, contexts, omegas, L, None)


class RolloutSharesNoiseAcrossTrajectories(Slide):
    def rollout(self, graph, contexts, omegas, L, generator):
        out = super().rollout(graph, contexts, omegas, 1, generator)
        return {k: v.expand(-1, L, *v.shape[2:]) for k, v in out.items()}


class RolloutWrongShape(Slide):
    def rollout(self, graph, contexts, omegas, L, generator):
        out = super().rollout(graph, contexts, omegas, L, generator)
        return {k: v.flatten(0, 1) for k, v in out.items()}


class NodeDataWrongColumns(Slide):
    def node_data(self, name, contexts, omegas, outcome):
        X, Y = super().node_data(name, contexts, omegas, outcome)
        return (X[:, 2:], Y) if name == "push" else (X, Y)  # the rollout feeds (s, omega)


@pytest.mark.parametrize(
    "task,rule",
    cases(
        (NoisyBatchExecution(), "batch_execution=True needs a noise-free simulator"),
        (RolloutUnseeded(), "seeded rollout must repeat"),
        (RolloutSharesNoiseAcrossTrajectories(), "rollout must draw noise per trajectory"),
        (RolloutWrongShape(), r"rollout's field 'path' is \(12, 4, 2\), expected \(M, L, \.\.\.\)"),
    ),
)
@pytest.mark.parametrize("graph", [None, tiny_graph], ids=["default-graph", "tiny-graph"])
def test_further_rules(task, rule, graph):
    with pytest.raises(AssertionError, match=rule):
        check_task(task, graph=graph() if graph else None)


def test_node_data_columns_that_the_rollout_does_not_feed():
    rule = r"rollout feeds node 'push' inputs \(4, 3, 4\), but its node_data X has d = 2"
    with pytest.raises(AssertionError, match=rule):
        check_task(NodeDataWrongColumns())  # the default graph fits any d


class UnusedNode(Slide):
    model_nodes = ("push", "decay", "friction")

    def node_data(self, name, contexts, omegas, outcome):
        return super().node_data("decay" if name == "friction" else name, contexts, omegas, outcome)


def test_a_model_node_the_rollout_never_uses():
    with pytest.raises(AssertionError, match="rollout never uses node 'friction'"):
        check_task(UnusedNode())


def test_node_data_of_the_wrong_shape_is_named():
    class Flat(Slide):
        def node_data(self, name, contexts, omegas, outcome):
            X, Y = super().node_data(name, contexts, omegas, outcome)
            return X, Y.reshape(-1)

    with pytest.raises(AssertionError, match=r"node_data\('push'.*expected X \(n, d\) and Y"):
        check_task(Flat())


# -- nodes ------------------------------------------------------------------------------
def test_check_node():
    X = torch.randn(8, 4, generator=torch.Generator().manual_seed(0), dtype=DT)
    check_node(Push(noise_var=0.1), X, Push().function(X))

    class FlatVariance(Push):
        def predict(self, X):
            mean, var = super().predict(X)
            return mean, var[..., 0]

    with pytest.raises(AssertionError, match=r"node 'known': predict's variance .* \(6, 2\)"):
        check_node(FlatVariance(), X, Push().function(X))
